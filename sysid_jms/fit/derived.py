"""Derived dynamics of a fit: poles, zeros, the paper's approximations and the ideal gain.

Each quantity carries a standard error propagated through the fit's
covariance (central differences), and ``determined``: true only when the
directions the data do not determine hold at most a quarter of its variance
and its relative standard error is below 50 %, in the same unit-free scale
as the parameters' (:meth:`.identifiability.Information.assess`). So the
low-frequency zero of dedicated data, which depends only on the determined
sum ``k_ag + k_theta``, is determined, and the ideal gain, which needs
``k_ag`` alone, is not. An undetermined quantity has no standard error, and
says what to measure instead.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from ..model import OUTPUTS, PARAMETER_SPECS, Parameters, analyse, ideal_alpha
from .identifiability import UNDETERMINED_REL, Information
from .records import AlphaDynamics, Derived, IdealGain, Quantity, Root

__all__ = ["derived", "derived_values", "gradients", "what_to_measure"]


#: Where a quantity sits: (alpha, "poles", i, "frequency_hz"), ("ideal_alpha", "exact"), ...
Key = tuple


def derived_values(p: Parameters, alphas: Sequence[float]) -> dict[Key, float]:
    """Every derived quantity at ``p``, keyed by where it sits in :class:`.records.Derived`.

    Keys: ``(alpha, "poles", i, field)``, ``(alpha, "zeros", output, i, field)``
    with ``field`` ``frequency_hz`` or ``damping_ratio``; ``(alpha, "approx_hz",
    name)`` and ``(alpha, "exact_roots", name, field)`` for ``lfp``, ``lfz``, ``mrz`` (the
    exact pole, or zero of the measured tension, that an approximation stands
    for, as :func:`~sysid_jms.model.analyse` pairs them); ``("ideal_alpha",
    "exact" | "approx")``.
    """
    out: dict[Key, float] = {}
    for a in alphas:
        an = analyse(p, alpha=a)
        for i, r in enumerate(an.poles):
            out[(a, "poles", i, "frequency_hz")] = r.frequency_hz
            out[(a, "poles", i, "damping_ratio")] = r.damping_ratio
        for name in OUTPUTS:
            for i, r in enumerate(an.zeros[name]):
                out[(a, "zeros", name, i, "frequency_hz")] = r.frequency_hz
                out[(a, "zeros", name, i, "damping_ratio")] = r.damping_ratio
        for name, v in an.approx_hz.items():
            out[(a, "approx_hz", name)] = v
        for e in an.approx_errors:  # the measured tension's (lfz also pairs with F_A's)
            if e["of"] in ("poles", "tension"):
                roots = an.poles if e["of"] == "poles" else an.zeros["tension"]
                paired = next(r for r in roots if r.frequency_hz == e["exact_hz"])
                out[(a, "exact_roots", e["name"], "frequency_hz")] = paired.frequency_hz
                out[(a, "exact_roots", e["name"], "damping_ratio")] = paired.damping_ratio
    for name, v in ideal_alpha(p).items():
        out[("ideal_alpha", name)] = v
    return out


def what_to_measure(alphas: Sequence[float], outputs: Sequence[str]) -> str:
    """Plain advice: the experiment that would determine what these data leave open."""
    if all(a == 0 for a in alphas):
        return "run a decoupled sweep (alpha > 0) as well"
    if all(a != 0 for a in alphas):
        return "run a dedicated sweep (alpha = 0) as well"
    if "position" not in outputs:
        return "measure the joint position as well"
    if "tension" not in outputs:
        return "measure the tension as well"
    return "dwell longer, or add frequencies near where it acts"


def gradients(
    p: Parameters,
    names: Sequence[str],
    alphas: Sequence[float],
    base: dict[Key, float],
    scale: Sequence[float],
) -> dict[Key, np.ndarray]:
    """Return the gradient of each derived quantity in ``base`` by the named parameters.

    Central differences, each parameter stepped by 1e-6 of its ``scale``
    (the downward step stopped at the parameter's lower bound); a quantity
    that does not exist on both sides of a step gets NaN there.

    Parameters
    ----------
    p : Parameters
        Where to differentiate.
    names : sequence of str
        The parameters, in the gradients' order.
    alphas : sequence of float
        The alphas of the quantities (as for :func:`derived_values`).
    base : dict
        The quantities to differentiate, keyed as :func:`derived_values` keys them.
    scale : sequence of float
        Each parameter's reference scale.

    Returns
    -------
    dict
        Key -> ndarray of ``len(names)``.
    """
    grads = {k: np.zeros(len(names)) for k in base}
    for j, name in enumerate(names):
        x = getattr(p, name)
        spec = PARAMETER_SPECS[name]
        h = 1e-6 * scale[j]
        up = derived_values(p.replace(**{name: x + h}), alphas)
        low = max(x - h, spec.minimum if spec.strictly_positive else 0.0)
        down = derived_values(p.replace(**{name: low}), alphas)
        for k in base:
            if k in up and k in down:
                grads[k][j] = (up[k] - down[k]) / (x + h - low)
            else:
                grads[k][j] = np.nan
    return grads


def derived(
    p: Parameters,
    info: Information,
    alphas: Sequence[float],
    advice: str,
    probes: Sequence[Mapping[str, float]] = (),
) -> Derived:
    """Return the derived record: each quantity's value, stderr, determined and advice."""
    base = derived_values(p, alphas)
    names = list(info.names) + list(info.consider_names)
    fixed_scale = [max(abs(getattr(p, n)), 1e-300) for n in info.consider_names]
    grads = gradients(p, names, alphas, base, list(info.scale) + fixed_scale)
    probed = []
    for probe in probes:
        try:
            probed.append(derived_values(Parameters(**probe), alphas))
        except (ValueError, ArithmeticError):  # a probe the model cannot take: no evidence
            continue
    n_free = len(info.names)
    quantities: dict[Key, Quantity] = {}
    for k, v in base.items():
        g = grads[k]
        err, seen = info.assess(g[:n_free], g[n_free:] if len(names) > n_free else None)
        ok = bool(seen and math.isfinite(err) and abs(v) > 0 and err / abs(v) < UNDETERMINED_REL)
        if ok and any(abs(pr.get(k, math.inf) - v) > 0.5 * err for pr in probed):
            ok = False  # it moves along a blind direction (see blind_probes)
        quantities[k] = Quantity(
            value=v,
            stderr=err if ok else None,
            determined=ok,
            advice=None if ok else f"not determined from these data: {advice}",
        )
    return _record(quantities, alphas)


def _record(q: dict[Key, Quantity], alphas: Sequence[float]) -> Derived:
    """Assemble the quantities into the :class:`.records.Derived` record."""

    def roots(prefix: Key) -> tuple[Root, ...]:
        n = sum(1 for k in q if k[: len(prefix)] == prefix and k[-1] == "frequency_hz")
        return tuple(
            Root(q[(*prefix, i, "frequency_hz")], q[(*prefix, i, "damping_ratio")])
            for i in range(n)
        )

    def named(a: float, group: str) -> dict[str, Quantity]:
        return {k[2]: v for k, v in q.items() if k[:2] == (a, group)}

    def paired(a: float) -> dict[str, Root]:
        names = [k[2] for k in q if k[:2] == (a, "exact_roots") and k[3] == "frequency_hz"]
        return {
            n: Root(
                q[(a, "exact_roots", n, "frequency_hz")], q[(a, "exact_roots", n, "damping_ratio")]
            )
            for n in names
        }

    dynamics = tuple(
        AlphaDynamics(
            alpha=a,
            poles=roots((a, "poles")),
            zeros={name: roots((a, "zeros", name)) for name in OUTPUTS},
            approx_hz=named(a, "approx_hz"),
            exact_roots=paired(a),
        )
        for a in sorted(alphas)
    )
    gain = IdealGain(exact=q[("ideal_alpha", "exact")], approx=q[("ideal_alpha", "approx")])
    return Derived(dynamics, gain)
