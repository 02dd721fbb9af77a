"""The noise model of a candidate step: how precise a point would be at a frequency and dwell.

Assumption (docs/design.md): a point's FRF error comes from output noise that
does not depend on the excitation, so its standard deviation is
``sigma = level(f) / (|U| sqrt(T))`` for a command amplitude ``|U|`` [m/s] and
a measurement window (dwell) ``T`` [s]. The level of each output, in output
units times sqrt(s), is read off the measured points (``sigma |U| sqrt(T)``)
and interpolated in log level over log frequency (held constant beyond the
measured band). For a candidate played with the amplitude the measured
points had, this is the rule "sigma scales as 1/sqrt(dwell) from the
measured sigma times sqrt of their dwell"; dividing by ``|U|`` carries it
to another alpha or amplitude.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ...exceptions import FitError
from ...excitation import Protocol
from ...model import frequency_response
from ..result import FitResult

__all__ = ["NoiseModel", "scheduled_command"]


@dataclass(frozen=True, eq=False)
class NoiseModel:
    """Output noise levels over frequency, per output.

    Attributes
    ----------
    levels : mapping
        Output (``tension``, ``position``) -> (frequency_hz, level): increasing
        frequencies [Hz] and the noise level there [output unit x m/s x sqrt(s)
        per unit FRF, i.e. N sqrt(s) for tension, m sqrt(s) for position].
    """

    levels: Mapping[str, tuple[NDArray[np.float64], NDArray[np.float64]]]

    def __post_init__(self) -> None:
        clean = {}
        if not self.levels:
            raise ValueError("NoiseModel: no output has a noise level")
        for name, (f, level) in self.levels.items():
            f = np.array(f, dtype=float, copy=True)
            level = np.array(level, dtype=float, copy=True)
            if f.ndim != 1 or f.shape != level.shape or f.size == 0:
                raise ValueError(f"NoiseModel[{name}]: frequency and level must be 1-D, same shape")
            ok = np.all(np.isfinite(f) & (f > 0)) and np.all(np.isfinite(level) & (level > 0))
            if not ok or np.any(np.diff(f) <= 0):
                raise ValueError(
                    f"NoiseModel[{name}]: frequencies must increase, levels be finite and > 0"
                )
            f.flags.writeable = False
            level.flags.writeable = False
            clean[name] = (f, level)
        object.__setattr__(self, "levels", clean)

    @property
    def outputs(self) -> tuple[str, ...]:
        """The outputs with a noise level."""
        return tuple(self.levels)

    def level(self, output: str, frequency_hz: ArrayLike) -> NDArray[np.float64]:
        """Return the noise level of ``output`` at these frequencies (log-log interpolation)."""
        f, level = self.levels[output]
        x = np.log(np.asarray(frequency_hz, dtype=float))
        return np.exp(np.interp(x, np.log(f), np.log(level)))

    def sigma(
        self, output: str, frequency_hz: ArrayLike, command_mps: ArrayLike, dwell_s: ArrayLike
    ) -> NDArray[np.float64]:
        """Return the expected sigma of a point [FRF unit]: ``level / (|U| sqrt(T))``."""
        u = np.asarray(command_mps, dtype=float)
        t = np.asarray(dwell_s, dtype=float)
        return self.level(output, frequency_hz) / (u * np.sqrt(t))

    @classmethod
    def from_points(
        cls,
        output: Sequence[str],
        frequency_hz: ArrayLike,
        sigma: ArrayLike,
        command_mps: ArrayLike,
        dwell_s: ArrayLike,
    ) -> NoiseModel:
        """Build the model from measured points (one entry per point, any outputs mixed).

        Points at the same frequency (to 1e-6 relative) are pooled: their
        levels' root mean square. Points with a sigma, amplitude or dwell that
        is not finite and positive are left out.

        Raises
        ------
        FitError
            If no point is usable.
        """
        names = np.asarray(output, dtype=str)
        f = np.asarray(frequency_hz, dtype=float)
        level = (
            np.asarray(sigma, dtype=float)
            * np.asarray(command_mps, dtype=float)
            * np.sqrt(np.asarray(dwell_s, dtype=float))
        )
        good = np.isfinite(f) & (f > 0) & np.isfinite(level) & (level > 0)
        levels = {}
        for name in dict.fromkeys(names[good].tolist()):
            sel = good & (names == name)
            key = np.round(np.log(f[sel]) * 1e6)
            _, inverse = np.unique(key, return_inverse=True)  # sorted: frequencies increase
            power = np.bincount(inverse, level[sel] ** 2) / np.bincount(inverse)
            freq = np.exp(np.bincount(inverse, np.log(f[sel])) / np.bincount(inverse))
            levels[name] = (freq, np.sqrt(power))
        if not levels:
            checks = (
                ("sigma", sigma),
                ("command amplitude", command_mps),
                ("dwell (samples used)", dwell_s),
            )
            bad = [
                what
                for what, v in checks
                if not np.any(
                    np.isfinite(np.asarray(v, dtype=float)) & (np.asarray(v, dtype=float) > 0)
                )
            ]
            which = " or ".join(bad) if bad else "sigma, command amplitude and dwell together"
            raise FitError(f"NoiseModel: no measured point has a finite, positive {which}")
        return cls(levels)

    @classmethod
    def from_fit(
        cls,
        result: FitResult,
        protocol: Protocol,
        command_mps: Mapping[tuple[str, int], float] | None = None,
    ) -> NoiseModel:
        """Build the model from the points a fit used.

        Parameters
        ----------
        result : FitResult
        protocol : Protocol
            Its sample rate turns each point's samples used into its dwell.
        command_mps : mapping, optional
            (dataset, step) -> the command amplitude that step played [m/s].
            Default: the protocol's amplitude schedule through its nominal
            model at the point's frequency and alpha (true of data recorded
            with the protocol's ``[amplitude]`` and ``[nominal]``, e.g. the
            shipped protocols).
        """
        out, f, sig, amp, dwell = [], [], [], [], []
        for d in result.datasets:
            p = d.points
            use = p.used & np.isfinite(p.sigma)
            if not use.any():
                continue
            fi = p.frequency_hz[use]
            if command_mps is not None:
                a = np.array([command_mps.get((d.dataset, int(s)), math.nan) for s in p.step[use]])
            else:
                a = scheduled_command(protocol, fi, d.alpha)
            out += [d.output] * int(use.sum())
            f.append(fi)
            sig.append(p.sigma[use])
            amp.append(a)
            dwell.append(p.n_used[use] / protocol.sample_rate_hz)
        if not f:
            raise FitError("NoiseModel: the fit used no point")
        return cls.from_points(
            out, np.concatenate(f), np.concatenate(sig), np.concatenate(amp), np.concatenate(dwell)
        )


def scheduled_command(
    protocol: Protocol, frequency_hz: ArrayLike, alpha: float, model: object = None
) -> NDArray[np.float64]:
    """Return the command amplitude [m/s] the protocol's schedule gives at these frequencies.

    ``command`` mode: the fixed amplitude; ``tension`` mode: the target
    tension over the model's tension gain (``model``, default the protocol's
    nominal), capped at ``max_command_mps``.
    """
    f = np.atleast_1d(np.asarray(frequency_hz, dtype=float))
    amp = protocol.amplitude
    if amp.mode == "command":
        return np.full(f.shape, float(amp.command_mps))  # type: ignore[arg-type]
    params = protocol.nominal if model is None else model
    gain = np.abs(frequency_response(params, f, alpha=alpha).tension)  # type: ignore[arg-type]
    velocity = float(amp.tension_n) / gain  # type: ignore[arg-type]
    if amp.max_command_mps is not None:
        velocity = np.minimum(velocity, amp.max_command_mps)
    return velocity
