"""The stepped-sine FRF estimator: one step's samples in, its FRF points with uncertainty out.

The orchestration of the estimate, each part in its own module:

1. the regression (:mod:`.regression`): the command and outputs are fitted by
   least squares on a polynomial drift and the harmonics 1..H of the step's
   known frequency; FRF = output phasor / command phasor;
2. the steady-state test (:mod:`.steady`): where the response has settled,
   and the transient test (:mod:`.transient`): a lightly damped mode's
   ringing near f, which the nested windows miss;
3. the noise model (:mod:`.noise`): a prewhitened spectral estimate from the
   window's residual, and the covariance it implies for the phasors, by the
   sandwich; propagated here to the FRF's joint covariance (real and
   imaginary parts of every output);
4. the flags (:mod:`.flags`), per output.

Time stamps within a milliradian (at the highest harmonic) of a regular grid
are taken as that grid, and the steady-state test runs; otherwise, and when
samples are missing, the whole window is fitted at the stamps as they are.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Generator, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from . import steady
from .depletion import kept_exact, kept_uniform
from .flags import clipped_rows, distortion
from .noise import NoiseRequest, local_noise_many, noise_band_hz, phasor_covariance, weights_gram
from .regression import fit, make_basis, phasors, residual
from .settings import EstimatorSettings
from .transient import ringing_start

__all__ = [
    "EstimatorSettings",
    "StepEstimate",
    "clear_plans",
    "estimate_step",
    "estimate_steps",
    "prepare_plans",
]


#: A step's estimate, written as one sequence: it yields each residual whose noise it
#: needs (:class:`.noise.NoiseRequest`) and is sent back the judgement.
_Judging = Generator[NoiseRequest, list, "StepEstimate"]
#: Steps estimated together: their noise judged in one pass (:func:`_drive`); more hold
#: more residuals in memory at once for little gain.
BATCH_STEPS = 32


@dataclass(frozen=True)
class StepEstimate:
    """FRF estimates of one step, for each output.

    Attributes
    ----------
    frequency_hz : float
    values : dict
        Output name -> complex FRF estimate.
    sigma : dict
        Output name -> standard deviation of the complex estimate,
        ``sqrt(E|H_hat - H|^2)``.
    snr_db, thd_pct : dict
        Output name -> 20 log10(|H| / sigma), and THD of harmonics 2-5 [%].
    n_used : int
        Samples in the window.
    window_start_s, window_stop_s : float
        The window used [s].
    flags : dict
        Output name -> its flags (sorted tuple of str).
    covariance : ndarray
        (2 m, 2 m) for m outputs, in the order of ``values``: the joint
        covariance of (Re, Im) of every output's estimate.
    """

    frequency_hz: float
    values: dict[str, complex]
    sigma: dict[str, float]
    snr_db: dict[str, float]
    thd_pct: dict[str, float]
    n_used: int
    window_start_s: float
    window_stop_s: float
    flags: dict[str, tuple[str, ...]] = field(default_factory=dict)
    covariance: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 0)))


def _rate_key(fs: float) -> float:
    """Round a sample rate for the plans' keys: time stamps vary it in its last digits."""
    return float(f"{fs:.12g}")


class _Step:
    """One step's samples, and what is known of them before any fit."""

    __slots__ = ("names", "rows", "t", "fs", "fs_key", "f", "rig_flags", "uniform", "needed")

    def __init__(self, time_s, command, outputs, frequency_hz, planned, rig_flags, s):
        self.names = list(outputs)
        t_all = np.asarray(time_s, dtype=float)
        a, b = planned if planned is not None else (0, t_all.size)
        self.t = t = t_all[a:b]
        rows = [
            np.asarray(v, dtype=float)[a:b] for v in (command, *(outputs[k] for k in self.names))
        ]
        n = t.size
        if any(row.shape != t.shape for row in rows):
            raise ValueError("estimate_step: the command and outputs need a sample per time stamp")
        self.rows = np.stack(rows)  # (channels, samples)
        # the rate from the first and last finite stamps (a stamp may be missing)
        if n > 1 and math.isfinite(t[0]) and math.isfinite(t[-1]):
            first, last = 0, n - 1
        else:
            stamped = np.flatnonzero(np.isfinite(t))
            first, last = (stamped[0], stamped[-1]) if stamped.size > 1 else (0, 0)
        span = float(t[last] - t[first]) if last > first else 0.0
        self.fs = fs = (last - first) / span if span > 0 else 1.0
        self.fs_key = _rate_key(fs)
        self.f = f = float(frequency_hz)
        self.rig_flags = {fl for fl in rig_flags if fl in ("slack", "clipped")}
        self.needed = max(4 * s.harmonics + 4, 2 * (fs / f))  # samples
        # Uniform: every time stamp within a milliradian of the highest harmonic of
        # the grid t0 + k dt, or within the stamps' own float resolution (late or
        # absolute clocks). A missing stamp (NaN) makes the deviation NaN: not uniform.
        self.uniform = False
        if n > 2 and n >= self.needed:
            resolution = 8.0 * float(np.spacing(max(abs(float(t[0])), abs(float(t[-1])))))
            tolerance = max(1e-3 / (2.0 * math.pi * f * s.harmonics), resolution)
            d = np.diff(t)
            if (float(d.max()) - float(d.min())) * n <= tolerance:
                self.uniform = True
            else:
                grid = np.linspace(float(t[0]), float(t[-1]), n)
                self.uniform = float(np.max(np.abs(t - grid))) <= tolerance


def _short(step: _Step, n_finite: int, flags: set[str]) -> StepEstimate:
    t, nan = step.t, {k: math.nan for k in step.names}
    flags = tuple(sorted(flags | {"short"}))
    m = len(step.names)
    return StepEstimate(
        step.f,
        {k: complex(math.nan, math.nan) for k in step.names},
        {k: math.inf for k in step.names},
        nan,
        dict(nan),
        n_finite,
        float(t[0]) if t.size else math.nan,
        float(t[-1]) if t.size else math.nan,
        {k: flags for k in step.names},
        np.full((2 * m, 2 * m), math.nan),
    )


def _quiet(residual: NDArray[np.float64], coef_power: float) -> NDArray[np.bool_]:
    """Channels with no noise: the command's residual at rounding level (a command as sent)."""
    quiet = np.zeros(residual.shape[0], dtype=bool)
    # (einsum: BLAS's dot threads a vector this long, which is slower)
    square = float(np.einsum("i,i->", residual[0], residual[0])) / max(residual.shape[1], 1)
    quiet[0] = square <= 1e-18 * coef_power
    return quiet


def _frf_covariance(ph: NDArray[np.complex128], cov: NDArray[np.float64]):
    """FRF of each output and the joint covariance of (Re, Im) of all of them.

    ``ph`` holds the fundamental phasors (command first), ``cov`` the
    covariance of their (a, b) coefficients, channel by channel. To first
    order ``dH_i = (dY_i - H_i dU) / U``, and ``g (da - j db)`` has the real
    part ``Re g da + Im g db`` and the imaginary part ``Im g da - Re g db``.
    The result is made exactly symmetric and positive semi-definite (it is so
    but for rounding, which at denormal scales is not small).
    """
    u, y = ph[0], ph[1:]
    h = y / u
    m = y.size
    jac = np.zeros((2 * m, cov.shape[0]))
    for i in range(m):
        for col, g in ((2 * (i + 1), 1.0 / u), (0, -h[i] / u)):
            jac[2 * i, col : col + 2] = g.real, g.imag
            jac[2 * i + 1, col : col + 2] = g.imag, -g.real
    joint = jac @ cov @ jac.T
    joint = (joint + joint.T) / 2.0
    if np.isfinite(joint).all():
        values, vectors = np.linalg.eigh(joint)
        if values.min() < 0.0:
            joint = (vectors * np.maximum(values, 0.0)) @ vectors.T
            joint = (joint + joint.T) / 2.0
    return h, joint


def _uniform_kept(p: steady.Plan, step: _Step, s: EstimatorSettings, index: int):
    """Give the depletion of tested window ``index``'s spectrum, uniform grid (kept in the plan)."""
    n, cycles = p.basis.x.shape[1], step.f / step.fs_key

    def kept(m: int) -> NDArray[np.float64]:
        return p.memoized(
            ("kept", index, m),
            lambda: kept_uniform(n, cycles, s.harmonics, s.drift_order, p.inverse[index], m),
        )

    return kept


def _fundamental_gram(basis, inverse, x) -> NDArray[np.complex128]:
    """:func:`.noise.weights_gram` of the fundamental's weights (``inverse @ x``'s rows)."""
    c = basis.cos(1)
    return weights_gram(inverse[c : c + 2] @ x)


def _band(step: _Step, s: EstimatorSettings, n: int) -> float:
    """Give the band a step's windows judge their noise in (the shortest window ``n``'s)."""
    return noise_band_hz([max(1, min(5, s.harmonics)) * step.f], n, step.fs, s.noise_bins)


def _fit_window(step: _Step, s: EstimatorSettings, out_flags: dict[str, set[str]]) -> _Judging:
    """Fit the step's window (a generator: it yields its noise request, see :func:`_drive`).

    On a uniform grid with every sample finite, the steady-state test picks
    the window; else the whole window is fitted at the stamps, missing
    samples left out (zeros in the residual's grid). Returns ``(basis, coef,
    inverse, start, x, residual, finite fraction, kept, gram)``, ``x`` the
    basis over the residual's grid, ``kept`` the depletion of its spectrum (a
    function of the spectrum's length, :mod:`.depletion`), ``gram`` the
    fundamental's weights' spectral Gram (:func:`.noise.weights_gram`); or
    the number of finite samples when too few are; and the AR filters of
    the noise's shape fitted to the last third, its AR filters and long
    memory (:attr:`.noise.LocalNoise.ar`, :attr:`.noise.LocalNoise.memory`;
    None where none is fitted); and the band its noise is judged in
    (:func:`.noise.noise_band_hz`, the same for every window of the step).
    """
    y = step.rows
    omega = 2.0 * math.pi * step.f
    t = step.t
    # every sample finite: the extremes are (a NaN or an infinity is an extreme); a
    # uniform grid has finite stamps
    if step.uniform and math.isfinite(float(y.max())) and math.isfinite(float(y.min())):
        p = steady.plan(t.size, step.fs_key, step.f, s)
        if p.testable:
            coefs = steady.nested_fits(p, y)
            last = p.bounds[p.last]
            x = p.basis.x[:, last:]
            resid = residual(y[:, last:], coefs[p.last], x)
            power = 0.5 * abs(complex(phasors(p.basis, coefs[p.last])[0, 0])) ** 2
            quiet = _quiet(resid, power)
            kept = _uniform_kept(p, step, s, p.last)
            band = _band(step, s, resid.shape[1])
            (noise,) = yield NoiseRequest(
                resid, kept, x.shape[0], [step.f], step.fs, s.noise_bins, quiet, band_hz=band
            )
            frf = steady.nested_frf(p, coefs, noise.spectrum)  # both tests read it
            first, settled = steady.accepted_start(p, frf[0], frf[2], s, noise.dof)
            first, ringing = ringing_start(
                p,
                y,
                coefs,
                first,
                noise.spectrum,
                step.fs,
                s,
                lambda d_hz, noise=noise, f=step.f: noise.colour_at(f + d_hz),
                noise.dof,
                frf=frf,
            )
            settled &= ~ringing
            ar = noise.ar, noise.memory
            for name, ok in zip(step.names, settled, strict=True):
                if not ok:
                    out_flags[name].add("unsettled")
            start = p.bounds[first]
            coef, inverse = coefs[first], p.inverse[first]
        else:
            first = start = 0
            ar = None, None
            band = _band(step, s, t.size)
            inverse = p.inverse[0]
            coef = inverse @ (p.basis.x @ y.T)
        x = p.basis.x[:, start:]
        resid = residual(y[:, start:], coef, x)
        gram = p.memoized(("gram", first, 0), lambda: _fundamental_gram(p.basis, inverse, x))
        kept = _uniform_kept(p, step, s, first)
        return p.basis, coef, inverse, start, x, resid, 1.0, kept, gram, ar, band
    finite = np.isfinite(y) & np.isfinite(t)
    every = finite.all(axis=0)
    if not every.all():
        bad_rows = ~finite.all(axis=1)
        if bad_rows[0] or not np.isfinite(t).all():
            for flags in out_flags.values():
                flags.add("nan")
        for name, bad in zip(step.names, bad_rows[1:], strict=True):
            if bad:
                out_flags[name].add("nan")
    if int(every.sum()) < step.needed:
        return int(every.sum())
    grid = np.flatnonzero(every)
    tf, yf = t[grid], y[:, grid]
    tau = (grid - grid[0]) / step.fs if step.uniform else tf - tf[0]
    basis = make_basis(tau, omega, s.harmonics, s.drift_order)
    coef, inverse, residual_f = fit(basis, yf)
    at = grid - grid[0]
    n_grid = int(at[-1]) + 1
    resid = np.zeros((y.shape[0], n_grid))
    resid[:, at] = residual_f
    x = np.zeros((basis.x.shape[0], n_grid))
    x[:, at] = basis.x
    step.t, step.rows = tf, yf
    kept = functools.partial(kept_exact, x, inverse)
    gram = _fundamental_gram(basis, inverse, x)
    band = _band(step, s, n_grid)
    return basis, coef, inverse, 0, x, resid, grid.size / n_grid, kept, gram, (None, None), band


def _estimate(step: _Step, s: EstimatorSettings, tension_key: str | None) -> _Judging:
    """Estimate one prepared step (a generator: it yields its noise requests, :func:`_drive`)."""
    names = step.names
    out_flags: dict[str, set[str]] = {name: set() for name in names}
    step_flags = set(step.rig_flags)
    if step.t.size < step.needed:
        return _short(step, step.t.size, step_flags)
    fitted = yield from _fit_window(step, s, out_flags)
    if isinstance(fitted, int):
        return _short(step, fitted, step_flags | set().union(*out_flags.values()))
    basis, coef, inverse, start, x, residual, fraction, kept, gram, ar, band = fitted
    ph = phasors(basis, coef)  # (harmonics, channels)
    quiet = _quiet(residual, 0.5 * abs(complex(ph[0, 0])) ** 2)
    top = min(5, s.harmonics)
    noises = yield NoiseRequest(
        residual,
        kept,
        x.shape[0],
        [h * step.f for h in range(1, top + 1)],
        step.fs,
        s.noise_bins,
        quiet,
        fraction,
        *ar,
        band_hz=band,
    )
    spectrum = noises[0].spectrum
    cov = phasor_covariance(spectrum, gram)
    h, cov_h = _frf_covariance(ph[0], cov)
    var = cov_h.diagonal()
    sigma = np.sqrt(np.maximum(var[0::2] + var[1::2], 0.0))
    # the distortion test and THD, on harmonics 2..5
    y_var = cov.diagonal()
    y_sigma = np.sqrt(np.maximum(y_var[2::2] + y_var[3::2], 0.0))
    harm_var = np.empty((top - 1, len(names)))
    for j, hh in enumerate(range(2, top + 1)):
        ch = basis.cos(hh)
        level = noises[hh - 1].spectrum.diagonal().real[1:]
        harm_var[j] = (inverse[ch, ch] + inverse[ch + 1, ch + 1]) * level
    distorted, thd = distortion(
        ph[1:top, 1:], harm_var, y_sigma, ph[0, 1:], s.distortion_false_alarm
    )
    rows = step.rows[:, start:]
    t = step.t[start:]
    clipped = clipped_rows(rows, 2.0 * math.pi * step.f, step.fs)
    if "clipped" in step.rig_flags or clipped[0]:
        for flags in out_flags.values():
            flags.add("clipped")
    for i, name in enumerate(names):
        if clipped[i + 1]:
            out_flags[name].add("clipped")
        if distorted[i]:
            out_flags[name].add("distorted")
    if tension_key in names and float(rows[1 + names.index(tension_key)].min()) < (
        s.slack_threshold_n
    ):
        step_flags.add("slack")
    snr = 20.0 * np.log10(np.maximum(np.abs(h), 1e-300) / np.maximum(sigma, 1e-300))
    return StepEstimate(
        frequency_hz=step.f,
        values=dict(zip(names, h.tolist(), strict=True)),
        sigma=dict(zip(names, sigma.tolist(), strict=True)),
        snr_db=dict(zip(names, snr.tolist(), strict=True)),
        thd_pct=dict(zip(names, thd.tolist(), strict=True)),
        n_used=int(t.size),
        window_start_s=float(t[0]),
        window_stop_s=float(t[-1]),
        flags={k: tuple(sorted(out_flags[k] | step_flags)) for k in names},
        covariance=cov_h,
    )


def estimate_steps(
    time_s: Sequence[NDArray[np.float64]],
    command: Sequence[NDArray[np.float64]],
    outputs: Sequence[Mapping[str, NDArray[np.float64]]],
    frequency_hz: Sequence[float],
    *,
    planned: Sequence[tuple[int, int] | None] | None = None,
    rig_flags: Sequence[Sequence[str]] | None = None,
    tension_key: str | None = "tension",
    settings: EstimatorSettings | None = None,
) -> list[StepEstimate]:
    """Estimate the FRFs of many steps (a sweep), one by one.

    Each argument holds one entry per step, as :func:`estimate_step` takes
    it; every step has the same outputs.

    Returns
    -------
    list of StepEstimate
    """
    s = settings or EstimatorSettings()
    count = len(time_s)
    planned = [None] * count if planned is None else list(planned)
    rig_flags = [()] * count if rig_flags is None else list(rig_flags)
    columns = (command, outputs, frequency_hz, planned, rig_flags)
    if any(len(c) != count for c in columns):
        raise ValueError("estimate_steps: one entry per step in every argument")
    steps = [_Step(*args, s) for args in zip(time_s, *columns, strict=True)]
    if len({tuple(step.names) for step in steps}) > 1:
        raise ValueError("estimate_steps: every step must have the same outputs")
    if steps and not steps[0].names:
        raise ValueError("estimate_steps: no output to estimate")
    out: list[StepEstimate] = []
    for first in range(0, len(steps), BATCH_STEPS):
        out += _drive(
            [_estimate(step, s, tension_key) for step in steps[first : first + BATCH_STEPS]]
        )
    return out


def _drive(estimates: list[_Judging]) -> list[StepEstimate]:
    """Run steps' estimates side by side, judging the noise they ask for together.

    Each estimate runs until it needs a residual's noise; the requests of all
    the steps are judged in one call of :func:`.noise.local_noise_many`
    (exactly as one by one, in far fewer numpy calls), and each step goes on
    with its answer, until every step has its estimate.
    """
    out: list[StepEstimate | None] = [None] * len(estimates)
    asked: dict[int, NoiseRequest] = {}

    def advance(i: int, answer: list | None) -> None:
        try:
            asked[i] = estimates[i].send(answer)  # type: ignore[arg-type]
        except StopIteration as done:
            out[i] = done.value

    for i in range(len(estimates)):
        advance(i, None)
    while asked:
        which, requests = list(asked), list(asked.values())
        asked.clear()
        for i, answer in zip(which, local_noise_many(requests), strict=True):
            advance(i, answer)
    return out  # type: ignore[return-value]


def estimate_step(
    time_s: NDArray[np.float64],
    command: NDArray[np.float64],
    outputs: Mapping[str, NDArray[np.float64]],
    frequency_hz: float,
    *,
    planned: tuple[int, int] | None = None,
    rig_flags: Sequence[str] = (),
    tension_key: str | None = "tension",
    settings: EstimatorSettings | None = None,
) -> StepEstimate:
    """Estimate the FRF of one step from its samples.

    Parameters
    ----------
    time_s : ndarray
        Sample times [s], increasing.
    command : ndarray
        The input U_F [m/s] (as sent, or as measured).
    outputs : mapping
        Output name -> samples, e.g. ``{"tension": ..., "position": ...}``.
    frequency_hz : float
        The step's excitation frequency [Hz].
    planned : (int, int), optional
        Sample range planned for measurement (after ramp and settling); default
        all. The steady-state test may start the window later, never earlier.
    rig_flags : sequence of str, optional
        Flags the rig reported for the step (``slack``, ``clipped`` carry over
        to every output).
    tension_key : str or None, optional
        Which output is the tension, for the slack check.
    settings : EstimatorSettings, optional

    Returns
    -------
    StepEstimate
    """
    return estimate_steps(
        [time_s],
        [command],
        [outputs],
        [frequency_hz],
        planned=[planned],
        rig_flags=[rig_flags],
        tension_key=tension_key,
        settings=settings,
    )[0]


def prepare_plans(
    steps: Iterable[tuple[int, float, float]], settings: EstimatorSettings | None = None
) -> None:
    """Build the plans of steps ``(samples, rate [Hz], frequency [Hz])`` ahead.

    A plan is the data-independent part of a step's analysis (basis, segments,
    inverse normal equations of the tested windows); the estimates are the
    same with or without it.
    """
    s = settings or EstimatorSettings()
    for n, fs, f in steps:
        steady.plan(int(n), _rate_key(fs), float(f), s)


def clear_plans() -> None:
    """Forget the cached step plans (at most 48 are kept)."""
    steady.clear()
