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
from typing import Any

import numpy as np

from ..model import OUTPUTS, PARAMETER_SPECS, Parameters, approximations, ideal_alpha, poles, zeros
from .identifiability import UNDETERMINED_REL, Information

__all__ = ["derived", "derived_values", "what_to_measure"]


def derived_values(p: Parameters, alphas: Sequence[float]) -> dict[str, float]:
    """Every derived quantity at ``p``, keyed by its path (``alpha=1.5/poles/0/frequency_hz``)."""
    out: dict[str, float] = {}
    roots = poles(p)  # they do not depend on alpha
    for a in alphas:
        key = f"alpha={a:g}"
        for i, r in enumerate(roots):
            out[f"{key}/poles/{i}/frequency_hz"] = r.frequency_hz
            out[f"{key}/poles/{i}/damping_ratio"] = r.damping_ratio
        for name in OUTPUTS:
            for i, r in enumerate(zeros(p, name, alpha=a)):
                out[f"{key}/zeros/{name}/{i}/frequency_hz"] = r.frequency_hz
                out[f"{key}/zeros/{name}/{i}/damping_ratio"] = r.damping_ratio
        for name, v in approximations(p, alpha=a).items():
            out[f"{key}/approx_hz/{name}"] = v
    for name, v in ideal_alpha(p).items():
        out[f"ideal_alpha/{name}"] = v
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


def _gradients(
    p: Parameters,
    names: Sequence[str],
    alphas: Sequence[float],
    base: dict[str, float],
    scale: Sequence[float],
) -> dict[str, np.ndarray]:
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
) -> dict[str, Any]:
    """Return the ``derived`` record of FIT.json: value, stderr, determined and advice."""
    base = derived_values(p, alphas)
    names = list(info.names) + list(info.consider_names)
    fixed_scale = [max(abs(getattr(p, n)), 1e-300) for n in info.consider_names]
    grads = _gradients(p, names, alphas, base, list(info.scale) + fixed_scale)
    probed = []
    for q in probes:
        try:
            probed.append(derived_values(Parameters(**q), alphas))
        except (ValueError, ArithmeticError):  # a probe the model cannot take: no evidence
            continue
    n_free = len(info.names)
    out: dict[str, Any] = {}
    for k, v in base.items():
        g = grads[k]
        err, seen = info.assess(g[:n_free], g[n_free:] if len(names) > n_free else None)
        ok = bool(seen and math.isfinite(err) and abs(v) > 0 and err / abs(v) < UNDETERMINED_REL)
        if ok and any(abs(q.get(k, math.inf) - v) > 0.5 * err for q in probed):
            ok = False  # it moves along a blind direction (see blind_probes)
        node = out
        parts = k.split("/")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = {
            "value": v,
            "stderr": err if ok else None,
            "determined": ok,
            "advice": None if ok else f"not determined from these data: {advice}",
        }
    return _lists(out)


def _lists(node: Any) -> Any:
    """Turn dicts keyed "0", "1", ... into lists."""
    if isinstance(node, dict):
        node = {k: _lists(v) for k, v in node.items()}
        if node and all(k.isdigit() for k in node):
            return [node[str(i)] for i in range(len(node))]
    return node
