"""FrequencyResponse: measured FRF points with per-point uncertainty and quality flags.

One record holds one output of one dataset: frequencies in Hz, the complex
values, the standard deviation ``sigma`` of each complex estimate
(``sqrt(E|H_hat - H|^2)``), the joint covariance of each estimate's real and
imaginary parts, and their covariance with the other outputs of the same step
(``cross_covariance``: one step's tension and position errors correlate, up to
nearly 1 when the command is measured with noise), quality measures and flags.
Magnitude, phase and their 95 % intervals are derived properties. It converts
at the edges: :meth:`FrequencyResponse.to_pandas` and
:meth:`FrequencyResponse.to_frd`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    import control
    import pandas as pd

__all__ = [
    "ANGLE_COLUMNS",
    "CSV_COLUMNS",
    "FLAGS",
    "OUTPUT_UNITS",
    "FrequencyResponse",
    "MeasuredOutput",
]

MeasuredOutput = Literal["tension", "position"]
#: Units of the measured transfer functions from U_F [m/s].
OUTPUT_UNITS: dict[str, str] = {"tension": "N s/m", "position": "s", "applied": "N s/m"}
#: Quality flags a point may carry; any flag excludes the point from fits by default.
FLAGS: dict[str, str] = {
    "unsettled": "the response never settled: phasors kept drifting to the end of the step",
    "clipped": "a channel hit its ADC range (flat tops) or the rig reported clipping",
    "slack": "tension near or below zero: a tendon went slack",
    "nan": "the window had missing (NaN) samples; the estimate uses the others",
    "short": "too few samples or periods for an estimate",
    "distorted": "harmonics above the noise imply a bias on the fundamental beyond its sigma",
}
#: CSV columns, in order (more may follow).
CSV_COLUMNS: tuple[str, ...] = (
    "dataset",
    "alpha",
    "output",
    "frequency_hz",
    "re",
    "im",
    "magnitude",
    "phase_deg",
    "sigma",
    "snr_db",
    "thd_pct",
    "n_used",
    "flags",
)
_EXTRA_COLUMNS: tuple[str, ...] = (
    "unit",
    "step",
    "magnitude_ci95_lo",
    "magnitude_ci95_hi",
    "phase_ci95_lo_deg",
    "phase_ci95_hi_deg",
    "window_start_s",
    "window_stop_s",
    "cov_re_re",
    "cov_re_im",
    "cov_im_im",
)

#: The operating point's columns, written only by FRFs measured at an angle (a sweep
#: across angles): one value per FRF, repeated on each of its rows.
ANGLE_COLUMNS: tuple[str, ...] = ("angle_deg", "rho", "rho_sigma", "r_ant_m", "alpha_physical")

_Z95 = 1.959963984540054


@dataclass(frozen=True)
class FrequencyResponse:
    """Measured frequency response of one output of one dataset.

    Attributes
    ----------
    dataset : str
        Name of the dataset (e.g. the archive's file stem).
    alpha : float
        Decoupling gain of the sweep.
    output : {"tension", "position"}
        F_M / U_F [N s/m] or X_EL / U_F [s].
    frequency_hz : ndarray
        Frequencies [Hz], shape (n,).
    value : ndarray
        Complex FRF estimates, shape (n,).
    sigma : ndarray
        Standard deviation of each complex estimate, sqrt(E|H_hat - H|^2), (n,).
    snr_db : ndarray
        20 log10(|H_hat| / sigma) [dB], (n,).
    thd_pct : ndarray
        Harmonics 2-5 of the output relative to its fundamental [%], (n,).
    n_used : ndarray
        Samples used for each point, (n,).
    flags : tuple of tuple of str
        Quality flags of each point (see :data:`FLAGS`).
    step : ndarray
        Step index of each point, (n,).
    window_start_s, window_stop_s : ndarray
        Time window used for each point [s], (n,).
    covariance : ndarray, optional
        (n, 2, 2): the covariance of (Re, Im) of each estimate [unit^2]; its
        trace is ``sigma**2``. Default: no correlation between the parts,
        ``diag(sigma**2 / 2, sigma**2 / 2)`` (what schema-1 files imply).
    cross_covariance : mapping, optional
        Other output of the same dataset -> (n, 2, 2): element ``[k, a, b]``
        is the covariance of part ``a`` (Re, Im) of this point ``k`` with part
        ``b`` of that output's point of the same step [unit x its unit].
        NaN where that output has no point of this step. Default: none.
    angle_deg : float or None
        Joint angle [deg] the points were measured at (a sweep across
        angles); None, and the four below None, at one operating point.
    rho : float or None
        The moment-arm ratio r_ag / r_ant the rig measured at that angle;
        ``alpha`` is then the paper's gain, ``alpha_physical / rho``.
    rho_sigma : float or None
        Standard uncertainty of ``rho`` (not carried into a fit's
        intervals: it goes to the gain schedule); None when the rig gave none.
    r_ant_m : float or None
        The antagonist's moment arm measured there [m]; None when not given.
    alpha_physical : float or None
        The actuators' gain of the sweep, agonist velocity over antagonist's.
    """

    dataset: str
    alpha: float
    output: str
    frequency_hz: NDArray[np.float64]
    value: NDArray[np.complex128]
    sigma: NDArray[np.float64]
    snr_db: NDArray[np.float64]
    thd_pct: NDArray[np.float64]
    n_used: NDArray[np.int64]
    flags: tuple[tuple[str, ...], ...]
    step: NDArray[np.int64]
    window_start_s: NDArray[np.float64]
    window_stop_s: NDArray[np.float64]
    covariance: NDArray[np.float64] | None = None
    cross_covariance: Mapping[str, NDArray[np.float64]] = field(default_factory=dict)
    angle_deg: float | None = None
    rho: float | None = None
    rho_sigma: float | None = None
    r_ant_m: float | None = None
    alpha_physical: float | None = None

    def __post_init__(self) -> None:
        self._check_angle()
        conv = {
            "frequency_hz": np.float64,
            "value": np.complex128,
            "sigma": np.float64,
            "snr_db": np.float64,
            "thd_pct": np.float64,
            "n_used": np.int64,
            "step": np.int64,
            "window_start_s": np.float64,
            "window_stop_s": np.float64,
        }
        f = np.asarray(self.frequency_hz, dtype=np.float64)
        if f.ndim != 1:
            raise ValueError(f"FrequencyResponse.frequency_hz must be 1-D, got shape {f.shape}")
        for name, dtype in conv.items():
            arr = np.asarray(getattr(self, name), dtype=dtype)
            if arr.shape != f.shape:
                raise ValueError(
                    f"FrequencyResponse.{name} has shape {arr.shape}, expected {f.shape} "
                    "like frequency_hz"
                )
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        if len(self.flags) != f.shape[0]:
            raise ValueError(
                f"FrequencyResponse.flags has {len(self.flags)} entries, expected {f.shape[0]}"
            )
        object.__setattr__(self, "flags", tuple(tuple(fl) for fl in self.flags))
        if self.output not in OUTPUT_UNITS:
            raise ValueError(f"unknown output {self.output!r}; known: {', '.join(OUTPUT_UNITS)}")
        if np.any(~(self.sigma >= 0)):
            raise ValueError("FrequencyResponse.sigma must be >= 0 (NaN is not allowed)")
        object.__setattr__(self, "covariance", self._own_covariance())
        cross = {}
        for other, matrix in dict(self.cross_covariance).items():
            if other not in OUTPUT_UNITS or other == self.output:
                raise ValueError(f"FrequencyResponse.cross_covariance: no output {other!r} to pair")
            arr = np.array(matrix, dtype=np.float64)
            if arr.shape != (f.shape[0], 2, 2):
                raise ValueError(
                    f"FrequencyResponse.cross_covariance[{other!r}] has shape {arr.shape}, "
                    f"expected {(f.shape[0], 2, 2)}"
                )
            arr.setflags(write=False)
            cross[other] = arr
        object.__setattr__(self, "cross_covariance", cross)

    def _check_angle(self) -> None:
        """Check the operating point's fields: all None, or an angle (with rho when known)."""
        values = {name: getattr(self, name) for name in ANGLE_COLUMNS}
        if self.angle_deg is None:
            named = [k for k, v in values.items() if v is not None]
            if named:
                raise ValueError(f"FrequencyResponse.{named[0]} needs angle_deg")
            return
        for name, value in values.items():  # NaN (a file's empty cell) is not known: None
            value = None if value is None or math.isnan(float(value)) else float(value)
            object.__setattr__(self, name, value)
        if self.angle_deg is None:
            raise ValueError("FrequencyResponse.angle_deg must be finite, got nan")
        if not math.isfinite(self.angle_deg):  # type: ignore[arg-type]
            raise ValueError(f"FrequencyResponse.angle_deg must be finite, got {self.angle_deg}")
        if self.rho is not None and not (math.isfinite(self.rho) and self.rho > 0):
            raise ValueError(f"FrequencyResponse.rho must be > 0, got {self.rho}")
        for name in ("rho_sigma", "r_ant_m", "alpha_physical"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value >= 0):
                raise ValueError(f"FrequencyResponse.{name} must be >= 0, got {value}")

    def operating_point(self) -> dict[str, float | None]:
        """Return the operating point's fields by name (:data:`ANGLE_COLUMNS`), None included."""
        return {name: getattr(self, name) for name in ANGLE_COLUMNS}

    def _own_covariance(self) -> NDArray[np.float64]:
        """Check the (n, 2, 2) covariance against sigma, or make it from sigma."""
        n = self.frequency_hz.shape[0]
        if self.covariance is None:
            cov = np.zeros((n, 2, 2))
            cov[:, 0, 0] = cov[:, 1, 1] = self.sigma**2 / 2.0
        else:
            cov = np.array(self.covariance, dtype=np.float64)
            if cov.shape != (n, 2, 2):
                raise ValueError(
                    f"FrequencyResponse.covariance has shape {cov.shape}, expected {(n, 2, 2)}"
                )
            finite = np.isfinite(self.sigma)
            c = cov[finite]
            var = self.sigma[finite] ** 2
            trace = c[:, 0, 0] + c[:, 1, 1]
            # rounding: relative to the block's scale
            tol = 1e-6 * (var + np.abs(c[:, 0, 0]) + np.abs(c[:, 1, 1])) + 1e-300
            if not (
                np.isfinite(c).all()
                and np.all(c[:, 0, 0] >= -tol)
                and np.all(c[:, 1, 1] >= -tol)
                and np.all(np.abs(c[:, 0, 1] - c[:, 1, 0]) <= tol)
                and np.all(c[:, 0, 1] ** 2 <= c[:, 0, 0] * c[:, 1, 1] + tol**2)
                and np.all(np.abs(trace - var) <= tol)
            ):
                raise ValueError(
                    "FrequencyResponse.covariance must be symmetric, positive semi-definite "
                    "and of trace sigma**2 at every point of finite sigma"
                )
        cov.setflags(write=False)
        return cov

    def __len__(self) -> int:
        return int(self.frequency_hz.shape[0])

    @property
    def unit(self) -> str:
        """Unit of the values."""
        return OUTPUT_UNITS[self.output]

    @property
    def omega(self) -> NDArray[np.float64]:
        """Angular frequencies [rad/s]."""
        return 2.0 * np.pi * self.frequency_hz

    @property
    def magnitude(self) -> NDArray[np.float64]:
        """|H|."""
        return np.abs(self.value)

    @property
    def phase_deg(self) -> NDArray[np.float64]:
        """Phase of H in degrees, in (-180, 180]."""
        return np.degrees(np.angle(self.value))

    @property
    def ok(self) -> NDArray[np.bool_]:
        """True for points without flags (the ones a fit uses by default)."""
        return np.array([not fl for fl in self.flags], dtype=bool)

    @property
    def magnitude_ci95(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """95 % interval of the magnitude (the component of the error along H, sigma / sqrt 2)."""
        half = _Z95 * self.sigma / np.sqrt(2.0)
        return np.maximum(self.magnitude - half, 0.0), self.magnitude + half

    @property
    def phase_ci95_deg(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """95 % interval of the phase [deg]; +-180 deg where sigma exceeds |H|."""
        ratio = self.sigma / np.sqrt(2.0) / np.maximum(self.magnitude, 1e-300)
        half = np.where(
            _Z95 * ratio < 1.0, np.degrees(np.arcsin(np.minimum(_Z95 * ratio, 1.0))), 180.0
        )
        return self.phase_deg - half, self.phase_deg + half

    def select(self, mask: NDArray[np.bool_]) -> FrequencyResponse:
        """Return the points where ``mask`` is true."""
        mask = np.asarray(mask, dtype=bool)
        return FrequencyResponse(
            dataset=self.dataset,
            alpha=self.alpha,
            output=self.output,
            frequency_hz=self.frequency_hz[mask],
            value=self.value[mask],
            sigma=self.sigma[mask],
            snr_db=self.snr_db[mask],
            thd_pct=self.thd_pct[mask],
            n_used=self.n_used[mask],
            flags=tuple(fl for fl, m in zip(self.flags, mask, strict=True) if m),
            step=self.step[mask],
            window_start_s=self.window_start_s[mask],
            window_stop_s=self.window_stop_s[mask],
            covariance=self.covariance[mask],
            cross_covariance={k: v[mask] for k, v in self.cross_covariance.items()},
            **self.operating_point(),
        )

    def to_pandas(self) -> pd.DataFrame:
        """Return one row per point with the CSV columns (:data:`CSV_COLUMNS` first)."""
        import pandas as pd

        mlo, mhi = self.magnitude_ci95
        plo, phi = self.phase_ci95_deg
        n = len(self)
        data = {
            "dataset": [self.dataset] * n,
            "alpha": np.full(n, self.alpha),
            "output": [self.output] * n,
            "frequency_hz": self.frequency_hz,
            "re": self.value.real,
            "im": self.value.imag,
            "magnitude": self.magnitude,
            "phase_deg": self.phase_deg,
            "sigma": self.sigma,
            "snr_db": self.snr_db,
            "thd_pct": self.thd_pct,
            "n_used": self.n_used,
            "flags": [";".join(fl) for fl in self.flags],
            "unit": [self.unit] * n,
            "step": self.step,
            "magnitude_ci95_lo": mlo,
            "magnitude_ci95_hi": mhi,
            "phase_ci95_lo_deg": plo,
            "phase_ci95_hi_deg": phi,
            "window_start_s": self.window_start_s,
            "window_stop_s": self.window_stop_s,
            **self.covariance_columns(),
        }
        cross = [k for k in data if k.startswith("xcov_")]
        angle: list[str] = []
        if self.angle_deg is not None:  # a sweep across angles: the operating point's columns
            angle = list(ANGLE_COLUMNS)
            for name, value in self.operating_point().items():
                data[name] = np.full(n, math.nan if value is None else value)
        return pd.DataFrame(data, columns=[*CSV_COLUMNS, *_EXTRA_COLUMNS, *angle, *cross])

    def covariance_columns(self) -> dict[str, NDArray[np.float64]]:
        """Return the covariances as the files' columns.

        ``cov_re_re``, ``cov_re_im``, ``cov_im_im``, then for each other
        output ``xcov_<other>_<a>_<b>`` (part ``a`` of this point with part
        ``b`` of the other's; parts ``re``, ``im``).
        """
        c = self.covariance
        out = {"cov_re_re": c[:, 0, 0], "cov_re_im": c[:, 0, 1], "cov_im_im": c[:, 1, 1]}
        for other, matrix in self.cross_covariance.items():
            for a, pa in enumerate(("re", "im")):
                for b, pb in enumerate(("re", "im")):
                    out[f"xcov_{other}_{pa}_{pb}"] = matrix[:, a, b]
        return out

    def to_frd(self, *, only_ok: bool = False) -> control.FrequencyResponseData:
        """Return a python-control FrequencyResponseData (omega in rad/s, as control expects).

        Parameters
        ----------
        only_ok : bool, optional
            Keep only unflagged points.
        """
        import control

        frf = self.select(self.ok) if only_ok else self
        return control.frd(frf.value, frf.omega, name=f"{self.dataset}:{self.output}")
