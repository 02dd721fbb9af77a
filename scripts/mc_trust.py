"""Monte Carlo check of the fit's honesty: its "determined" values, intervals and warnings.

Each case fits ``N`` (default 50) noisy replicates of synthetic FRFs of one
specimen and checks what the fit says against the truth. Seeded: the
specimen of a case and the noise of fit ``i`` come from their own streams
(``SeedSequence([seed, case, ...])``), so ``--cases`` subsets and ``--jobs``
give the same numbers as a full run.

Generator (written here, sharing no code with the package's model
evaluation, poles or zeros): the paper's eqs. (1)-(2) with Kelvin-Voigt
dampers (each ``k`` becomes ``k + c s``), the antagonist driven by the
delayed velocity command, ``x_ANT = exp(-s tau) / s``, and the agonist by
``alpha x_ANT``; solved as a 2 x 2 linear system in ``[x_LC, x_EL]`` per
frequency. Outputs: measured tension ``k_LC (x_ANT - x_LC)`` [N s/m] and
position ``x_EL`` [s]. 40 log-spaced frequencies 1-80 Hz. Noise: complex
Gaussian, independent per point, ``E|e|^2 = sigma^2`` with the known
``sigma = rel |H|`` (``rel`` = 1.5e-4 for tension, 2e-3 for position: the
tension channel is the rig's precise one), passed to the fit as the points'
sigma (``FrequencyResponse`` records built directly, no flags).

Specimen: Table I with the "damped" preset's dampings, each of k_ag, k_ant,
k_theta, m_el, m_lc, c_el, c_ag, c_ant scaled by its own factor drawn
log-uniformly in 0.7-1.4 (per case, from the seed); k_lc x 0.8-1.25,
c_lc x 0.8-1.25 and tau in 0.6-2 ms (plausible, not the presets'). The fit
starts from ``preset("damped")`` with the default free set (DEFAULT_FREE);
k_lc and c_lc are fixed (at the truth unless said otherwise); in cases 1-3
the fit is told they are exact (``tolerance={"k_lc": 0, "c_lc": 0}``), since
there they are. Poles, zeros
(tension, applied, position) and the ideal decoupling gain of the truth are
computed here too: roots of the 2 x 2 determinant and of the Cramer's-rule
numerators, expanded in a frequency-scaled variable, then Newton-polished
on the unexpanded expressions; the ideal gain exact
``k_lc k_ant / (k_ag (k_lc + k_ant))``, approx ``k_ant / k_ag``; the paper's
approximations (14), (15), (21) from their closed forms.

Cases:

1. ``dedicated``    alpha = 0 only (tension and position).
2. ``decoupled``    alpha = 1.5 only.
3. ``joint``        alpha 0 and 1.5.
4. ``klc_off``      joint, the fit fixes k_lc at 1.3 x the truth (30 % off).
5. ``klc_off_tol``  as 4 (same specimen, same noise draws: a paired
                    comparison), and the fit is told ``tolerance={"k_lc": 0.3}``
                    (relative standard uncertainty of the fixed value); where
                    ``fit`` does not take it yet the case says so and is skipped.

Goals (PASS/FAIL on the point estimate; "determined" as the fit says:
``parameters[n]["determined"]``, missing = True; for derived leaves their
``determined`` or, today, a finite stderr):

* ``4-sigma``: % of fits where a free parameter or a derived quantity marked
  determined is more than 4 stderr from the truth (plus 1e-8 relative, for
  quantities of the fixed parameters alone, whose stderr is 0). Goal 0 %.
  On cases 4-5 the goal is on fits without warnings (a warned fit has said
  it may be off); the rate over all fits is printed for information.
  Derived quantities: poles and zeros (frequency and damping ratio, each
  fitted root matched to the true root of the nearest frequency), the
  approximations, the ideal gain (exact and approx).
* ``coverage``: % of the 95 % intervals (``ci95``, else value +- 1.96
  stderr) of determined free parameters that hold the truth, pooled over
  parameters (goal 93-97 %, cases 1-3) and per parameter (second table).
* ``ideal gain coverage`` (exact), counted where determined; goal 93-97 %
  on ``joint``; how often it is determined is printed.
* ``any warning``: % of fits with a non-empty top-level ``warnings``
  (missing = none) on correct-model data (cases 1-3). Goal <= 5 %.
* ``warned or covered`` (cases 4-5): % of fits that warn, or in which no
  determined parameter or derived quantity is more than 4 stderr from the
  truth (the k_lc error is inside what the fit states). Goal >= 95 %. (A
  conjunction of every 95 % interval would hold in about 60 % of fits of a
  perfect model; 4 stderr is the level of the first goal.) Per-parameter
  coverage of cases 4-5 is printed for information.
* information: fits that raised, % with p < 0.05 (``statistics["p_value"]``,
  else the chi-square survival function of chi2 and dof), verdict statuses.

Binomial standard error ``sqrt(p (1 - p) / n)`` is printed with each rate.
At N = 50: a per-fit rate near 5 % has an SE of 3.1 %; a per-parameter
coverage near 95 % has 3.1 %; the pooled coverage over ~9 parameters x 50
fits has about 1.0 % (an underestimate: a fit's parameters are correlated),
so the 93-97 % band is about +-2 SE. A 0 % goal observed as 0 / 50 bounds
the true rate below 6 % (95 %, rule of three); only a failure is conclusive.

Usage: python scripts/mc_trust.py [N] [--seed S] [--cases joint,klc_off] [--jobs 2]
The exit code is 0 whatever the result: this is a report.
"""

from __future__ import annotations

import argparse
import inspect
import math
import os
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.polynomial import Polynomial

from sysid_jms.fit import DEFAULT_FREE, fit
from sysid_jms.frf import FrequencyResponse
from sysid_jms.model import preset

Z95 = 1.959963984540054
F_HZ = np.geomspace(1.0, 80.0, 40)
REL_SIGMA = {"tension": 1.5e-4, "position": 2.0e-3}
OUTPUTS = ("tension", "position")
ALL_OUTPUTS = ("tension", "applied", "position")
KLC_OFF = 1.3  # cases 4-5: the fit's k_lc relative to the truth
KLC_TOL = 0.3  # case 5: the tolerance the fit is told
ZERO_SE_RTOL = 1e-8  # a quantity of the fixed parameters alone (stderr 0) must match this well

# Table I with the "damped" preset's dampings and delay: the base the specimens scale.
BASE = {
    "k_ag": 1.37e4,
    "k_ant": 8.59e3,
    "k_lc": 1.00e7,
    "k_theta": 8.19e3,
    "m_el": 5.68,
    "m_lc": 4.64e-2,
    "c_el": 40.0,
    "c_ag": 20.0,
    "c_ant": 2.0,
    "c_lc": 27.0,
    "tau": 1.0e-3,
}
#: Cases 1-3: the fixed k_lc and c_lc are the truth, and the fit is told they are exact.
EXACT = {"k_lc": 0.0, "c_lc": 0.0}
SCALED = ("k_ag", "k_ant", "k_theta", "m_el", "c_el", "c_ag", "c_ant", "m_lc")


@dataclass(frozen=True)
class Case:
    """One Monte Carlo case: the data it fits and how the fit is told about k_lc."""

    name: str
    number: int  # seeds the specimen and the noise
    alphas: tuple[float, ...]
    klc_factor: float = 1.0
    tolerance: dict[str, float] | None = None
    correct_model: bool = True


CASES = {
    c.name: c
    for c in (
        Case("dedicated", 1, (0.0,), tolerance=EXACT),
        Case("decoupled", 2, (1.5,), tolerance=EXACT),
        Case("joint", 3, (0.0, 1.5), tolerance=EXACT),
        # no tolerance stated: the fit's default for k_lc and c_lc applies
        Case("klc_off", 4, (0.0, 1.5), KLC_OFF, None, False),
        # the same number as klc_off: same specimen, same noise (paired)
        Case("klc_off_tol", 4, (0.0, 1.5), KLC_OFF, {"k_lc": KLC_TOL}, False),
    )
}


# ---------------------------------------------------------------- the generator (no sysid_jms)


def specimen(seed: int, number: int) -> dict[str, float]:
    """Return the case's true parameters: BASE, each of SCALED x 0.7-1.4 (log-uniform)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, number, 0]))
    p = dict(BASE)
    for name in SCALED:
        p[name] *= math.exp(rng.uniform(math.log(0.7), math.log(1.4)))
    p["k_lc"] *= rng.uniform(0.8, 1.25)
    p["c_lc"] *= rng.uniform(0.8, 1.25)
    p["tau"] = rng.uniform(0.6e-3, 2.0e-3)
    return p


def system(p: dict[str, float], s: Any, alpha: float) -> tuple[list[list[Any]], list[Any]]:
    """Eqs. (1)-(2) as M [x_LC, x_EL] = b x_ANT: ``s`` a complex number or a Polynomial."""
    k_ag = p["k_ag"] + p["c_ag"] * s
    k_ant = p["k_ant"] + p["c_ant"] * s
    k_lc = p["k_lc"] + p["c_lc"] * s
    k_th = p["k_theta"] + p["c_el"] * s
    m = [
        [p["m_lc"] * s**2 + k_lc + k_ant, k_ant],
        [k_ant, p["m_el"] * s**2 + k_ant + k_th + k_ag],
    ]
    return m, [k_lc, alpha * k_ag]


def responses(p: dict[str, float], f_hz: np.ndarray, alpha: float) -> dict[str, np.ndarray]:
    """Tension and position per unit velocity command, by a 2 x 2 solve per frequency."""
    out: dict[str, list[complex]] = {"tension": [], "position": []}
    for f in f_hz:
        s = 2j * np.pi * f
        m, b = system(p, s, alpha)
        x_ant = np.exp(-s * p["tau"]) / s
        x_lc, x_el = np.linalg.solve(np.array(m), np.array(b) * x_ant)
        out["tension"].append((p["k_lc"] + p["c_lc"] * s) * (x_ant - x_lc))
        out["position"].append(x_el)
    return {k: np.array(v) for k, v in out.items()}


def _parts(p: dict[str, float], s: Any, alpha: float) -> dict[str, Any]:
    """Return the determinant and the numerators per unit x_ANT (Cramer's rule), no delay."""
    m, b = system(p, s, alpha)
    delta = m[0][0] * m[1][1] - m[0][1] * m[1][0]
    n_lc = b[0] * m[1][1] - m[0][1] * b[1]
    n_el = m[0][0] * b[1] - m[1][0] * b[0]
    k_lc = p["k_lc"] + p["c_lc"] * s
    k_ant = p["k_ant"] + p["c_ant"] * s
    return {
        "delta": delta,
        "tension": k_lc * (delta - n_lc),
        "applied": k_ant * (n_lc + n_el),
        "position": n_el,
    }


def roots(p: dict[str, float], alpha: float, which: str) -> list[tuple[float, float, str]]:
    """(frequency Hz, damping ratio, kind) of the roots of ``which``; a pair by its upper member."""
    w0 = math.sqrt((p["k_ag"] + p["k_ant"] + p["k_theta"]) / p["m_el"])
    poly = _parts(p, Polynomial([0.0, w0]), alpha)[which].trim()
    if poly.degree() < 1:
        return []
    deriv = poly.deriv()
    out = []
    for z in poly.roots():
        if z.imag < 0:
            continue
        s = complex(z) * w0
        for _ in range(10):
            slope = complex(deriv(s / w0)) / w0
            if slope == 0:
                break
            step = complex(_parts(p, s, alpha)[which]) / slope
            s -= step
            if abs(step) <= 1e-15 * abs(s):
                break
        mag = abs(s)
        if abs(s.imag) <= 1e-7 * mag:
            out.append((mag / (2 * math.pi), -math.copysign(1.0, s.real), "real"))
        else:
            out.append((mag / (2 * math.pi), -s.real / mag, "pair"))
    return sorted(out)


def truth_derived(p: dict[str, float], alphas: tuple[float, ...]) -> dict[str, Any]:
    """Everything derived the fit reports, of the truth: roots, approximations, ideal gain."""
    two_pi = 2 * math.pi
    out: dict[str, Any] = {
        "ideal_alpha": {
            "exact": p["k_lc"] * p["k_ant"] / (p["k_ag"] * (p["k_lc"] + p["k_ant"])),
            "approx": p["k_ant"] / p["k_ag"],
        }
    }
    for a in alphas:
        lfz = (1 + a) * p["k_ag"] + p["k_theta"]
        out[a] = {
            "poles": roots(p, a, "delta"),
            "zeros": {o: roots(p, a, o) for o in ALL_OUTPUTS},
            "approx_hz": {
                "lfp": math.sqrt((p["k_ant"] + p["k_ag"] + p["k_theta"]) / p["m_el"]) / two_pi,
                "lfz": math.sqrt(lfz / p["m_el"]) / two_pi if lfz > 0 else math.nan,
                "mrz": math.sqrt(p["k_ant"] / p["m_lc"]) / two_pi,
            },
        }
    return out


def noisy_frfs(h: dict[float, dict[str, np.ndarray]], rng: np.random.Generator) -> list:
    """One replicate: the true responses plus complex Gaussian noise of sigma = rel |H|."""
    n = F_HZ.size
    frfs = []
    for alpha, outs in h.items():
        for output in OUTPUTS:
            true = outs[output]
            sigma = REL_SIGMA[output] * np.abs(true)
            noise = (rng.standard_normal(n) + 1j * rng.standard_normal(n)) * sigma / math.sqrt(2)
            value = true + noise
            start = 3.0 * np.arange(n) + 0.5
            frfs.append(
                FrequencyResponse(
                    dataset=f"mc_a{alpha:g}",
                    alpha=alpha,
                    output=output,
                    frequency_hz=F_HZ,
                    value=value,
                    sigma=sigma,
                    snr_db=20 * np.log10(np.abs(value) / sigma),
                    thd_pct=np.zeros(n),
                    n_used=np.full(n, 5000),
                    flags=((),) * n,
                    step=np.arange(n),
                    window_start_s=start,
                    window_stop_s=start + 2.5,
                )
            )
    return frfs


# ---------------------------------------------------------------- reading the result


def _finite(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _leaves(node: Any, path: tuple = ()) -> list[tuple[tuple, dict]]:
    """Every {"value", ...} leaf of the derived tree with its path."""
    if isinstance(node, dict):
        if "value" in node and not isinstance(node["value"], (dict, list)):
            return [(path, node)]
        return [leaf for k, v in node.items() for leaf in _leaves(v, (*path, k))]
    if isinstance(node, list):
        return [leaf for i, v in enumerate(node) for leaf in _leaves(v, (*path, i))]
    return []


def _leaf_determined(leaf: dict) -> bool:
    if "determined" in leaf and leaf["determined"] is not None:
        return bool(leaf["determined"]) and _finite(leaf.get("stderr"))
    return _finite(leaf.get("stderr"))


def _nearest(roots_: list[tuple[float, float, str]], f: Any) -> tuple[float, float, str] | None:
    if not roots_ or not _finite(f) or f <= 0:
        return None
    return min(roots_, key=lambda r: abs(math.log(r[0] / f)))


def _derived_truth(path: tuple, derived: dict, truth: dict) -> float | None:
    """Return the true value of the derived leaf at ``path``, or None where not known here."""
    try:
        head = path[0]
        if head == "ideal_alpha":
            return truth["ideal_alpha"][path[1]]
        if not (isinstance(head, str) and head.startswith("alpha=")):
            return None
        t = truth.get(float(head.split("=", 1)[1]))
        if t is None:
            return None
        kind = path[1]
        if kind == "approx_hz":
            return t["approx_hz"][path[2]]
        if kind == "poles":
            index, what, true_roots = path[2], path[3], t["poles"]
            fitted = derived[head]["poles"][index]
        elif kind == "zeros":
            index, what, true_roots = path[3], path[4], t["zeros"][path[2]]
            fitted = derived[head]["zeros"][path[2]][index]
        else:
            return None
        match = _nearest(true_roots, fitted["frequency_hz"]["value"])
        if match is None:
            return None
        if what == "frequency_hz":
            return match[0]
        if what == "damping_ratio":
            fitted_real = abs(abs(fitted["damping_ratio"]["value"]) - 1.0) < 1e-12
            if fitted_real != (match[2] == "real"):
                return None  # a pair where the truth has a real root, or vice versa
            return match[1]
    except (KeyError, IndexError, TypeError, ValueError):
        return None
    return None


def _off(value: float, stderr: float, truth: float, k: float) -> bool:
    return abs(value - truth) > k * stderr + ZERO_SE_RTOL * abs(truth)


def _covers(ci: Any, value: float, stderr: float, truth: float) -> bool:
    if isinstance(ci, (list, tuple)) and len(ci) == 2 and all(_finite(c) for c in ci):
        lo, hi = ci
    else:
        lo, hi = value - Z95 * stderr, value + Z95 * stderr
    tol = ZERO_SE_RTOL * abs(truth)
    return lo - tol <= truth <= hi + tol


@dataclass
class Outcome:
    """What one fit said, against the truth."""

    raised: str | None = None
    seconds: float = 0.0
    warnings: list[str] = field(default_factory=list)
    has_warnings_key: bool = False
    status: str | None = None
    p_value: float | None = None
    off4: list[str] = field(default_factory=list)  # determined yet > 4 stderr off
    cover: dict[str, bool] = field(default_factory=dict)  # free parameter -> covered
    ideal_determined: bool = False
    ideal_cover: bool | None = None
    derived_cover: list[bool] = field(default_factory=list)
    unchecked: list[str] = field(default_factory=list)
    inconsistent: list[str] = field(default_factory=list)  # determined but no finite stderr
    at_bound: list[str] = field(default_factory=list)  # free parameters the fit says hit a bound


def judge(d: dict, p: dict[str, float], truth: dict) -> Outcome:
    out = Outcome()
    warnings = d.get("warnings")
    out.has_warnings_key = warnings is not None
    out.warnings = [str(w) for w in (warnings or [])]
    verdict = d.get("verdict")
    out.status = verdict.get("status") if isinstance(verdict, dict) else None
    stats = d.get("statistics") or {}
    pv = stats.get("p_value")
    if not _finite(pv) and _finite(stats.get("chi2")) and stats.get("dof"):
        from scipy.stats import chi2

        pv = float(chi2.sf(stats["chi2"], stats["dof"]))
    out.p_value = pv if _finite(pv) else None

    for name, entry in (d.get("parameters") or {}).items():
        if not entry.get("vary"):
            continue
        if entry.get("at_bound"):
            out.at_bound.append(name)
        det = entry.get("determined", True)
        det = True if det is None else bool(det)
        se, value = entry.get("stderr"), entry.get("value")
        if not det:
            continue
        if not (_finite(se) and _finite(value)):
            out.inconsistent.append(name)
            continue
        if _off(value, se, p[name], 4.0):
            out.off4.append(name)
        out.cover[name] = _covers(entry.get("ci95"), value, se, p[name])

    derived = d.get("derived") or {}
    for path, leaf in _leaves(derived):
        label = "/".join(map(str, path))
        t = _derived_truth(path, derived, truth)
        if t is None or not _finite(t):
            out.unchecked.append(label)
            continue
        if not _leaf_determined(leaf):
            if leaf.get("determined") and not _finite(leaf.get("stderr")):
                out.inconsistent.append(label)
            continue
        value, se = leaf["value"], leaf["stderr"]
        if not _finite(value):
            out.inconsistent.append(label)
            continue
        if _off(value, se, t, 4.0):
            out.off4.append(label)
        covered = _covers(leaf.get("ci95"), value, se, t)
        out.derived_cover.append(covered)
        if path == ("ideal_alpha", "exact"):
            out.ideal_determined = True
            out.ideal_cover = covered
    return out


# ---------------------------------------------------------------- running


def tolerance_supported() -> bool:
    try:
        sig = inspect.signature(fit)
    except (TypeError, ValueError):
        return True  # cannot tell: try it
    params = sig.parameters.values()
    return "tolerance" in sig.parameters or any(q.kind is q.VAR_KEYWORD for q in params)


def one_fit(job: tuple[str, int, int]) -> Outcome:
    """Fit replicate ``i`` of a case (run in a worker process)."""
    case_name, i, seed = job
    case = CASES[case_name]
    p = specimen(seed, case.number)
    h = {a: responses(p, F_HZ, a) for a in case.alphas}
    truth = truth_derived(p, case.alphas)
    rng = np.random.default_rng(np.random.SeedSequence([seed, case.number, 1, i]))
    frfs = noisy_frfs(h, rng)
    fixed = {"k_lc": case.klc_factor * p["k_lc"], "c_lc": p["c_lc"]}
    extra: dict[str, Any] = {"tolerance": case.tolerance} if case.tolerance is not None else {}
    t0 = time.perf_counter()
    try:
        res = fit(frfs, start=preset("damped"), fixed=fixed, **extra)
        d = res.to_dict()
    except TypeError as exc:
        if case.tolerance and "tolerance" in str(exc):
            return Outcome(raised="tolerance not supported yet")
        return Outcome(raised=f"{type(exc).__name__}: {exc}", seconds=time.perf_counter() - t0)
    except Exception as exc:  # noqa: BLE001 - a report: count every failure, keep going
        return Outcome(raised=f"{type(exc).__name__}: {exc}", seconds=time.perf_counter() - t0)
    out = judge(d, p, truth)
    out.seconds = time.perf_counter() - t0
    return out


def rate(k: int, n: int) -> tuple[float, float]:
    """Rate [%] and its binomial standard error [%]."""
    if n == 0:
        return math.nan, math.nan
    q = k / n
    return 100 * q, 100 * math.sqrt(q * (1 - q) / n)


def fmt(k: int, n: int) -> str:
    r, se = rate(k, n)
    return "   n/a          " if n == 0 else f"{r:5.1f} +- {se:4.1f} % ({k}/{n})"


def verdict(ok: bool | None) -> str:
    return "info" if ok is None else ("PASS" if ok else "FAIL")


def summarize(case: Case, outs: list[Outcome], wall: float) -> list[str]:
    rows: list[tuple[str, str, str, bool | None]] = []
    done = [o for o in outs if o.raised is None]
    n = len(done)
    rows.append(("fits that raised", fmt(len(outs) - n, len(outs)), "0 %", len(outs) == n))
    if n == 0:
        return [*_rows(case.name, rows), f"{case.name:12s} no fit finished; {wall:.0f} s"]

    off = sum(bool(o.off4) for o in done)
    if case.correct_model:
        rows.append(("determined yet > 4 stderr off", fmt(off, n), "0 %", off == 0))
    else:
        rows.append(("determined yet > 4 stderr off", fmt(off, n), "", None))
        quiet_off = sum(bool(o.off4) and not o.warnings for o in done)
        rows.append(("  of them without a warning", fmt(quiet_off, n), "0 %", quiet_off == 0))

    k = sum(sum(o.cover.values()) for o in done)
    m = sum(len(o.cover) for o in done)
    r, _ = rate(k, m)
    ok = (93.0 <= r <= 97.0) if (case.correct_model and m) else None
    rows.append(
        ("coverage, free parameters pooled", fmt(k, m), "93-97 %" if ok is not None else "", ok)
    )

    det = sum(o.ideal_determined for o in done)
    rows.append(("ideal gain (exact) determined", fmt(det, n), "", None))
    kc = sum(bool(o.ideal_cover) for o in done if o.ideal_determined)
    r, _ = rate(kc, det)
    ok = (93.0 <= r <= 97.0) if (case.name == "joint" and det) else None
    if case.name == "joint" and not det:
        ok = False
    rows.append(
        (
            "coverage, ideal gain (exact)",
            fmt(kc, det),
            "93-97 %" if case.name == "joint" else "",
            ok,
        )
    )

    kd = sum(sum(o.derived_cover) for o in done)
    md = sum(len(o.derived_cover) for o in done)
    rows.append(("coverage, derived pooled", fmt(kd, md), "", None))

    warned = sum(bool(o.warnings) for o in done)
    if case.correct_model:
        rows.append(("fits with any warning", fmt(warned, n), "<= 5 %", rate(warned, n)[0] <= 5.0))
    else:
        rows.append(("fits with any warning", fmt(warned, n), "", None))
        good = sum(bool(o.warnings) or not (o.off4 or o.inconsistent) for o in done)
        rows.append(("warned or covered", fmt(good, n), ">= 95 %", rate(good, n)[0] >= 95.0))

    pv = [o.p_value for o in done if o.p_value is not None]
    if pv:
        low = sum(v < 0.05 for v in pv)
        rows.append(("p < 0.05 (expect 5 % if correct)", fmt(low, len(pv)), "", None))
    lines = _rows(case.name, rows)

    notes = []
    statuses = Counter(o.status for o in done if o.status is not None)
    if statuses:
        notes.append("verdicts " + ", ".join(f"{s} {c}" for s, c in sorted(statuses.items())))
    no_key = sum(not o.has_warnings_key for o in done)
    if no_key:
        notes.append(f"'warnings' absent in {no_key}/{n} results")
    incons = Counter(x for o in done for x in o.inconsistent)
    if incons:
        notes.append("determined without finite stderr: " + _top(incons))
    bound = Counter(x for o in done for x in o.at_bound)
    if bound:
        notes.append("at_bound (fits): " + _top(bound))
    offs = Counter(x for o in done for x in o.off4)
    if offs:
        notes.append("> 4 stderr off (fits): " + _top(offs))
    warns = Counter(w.split(":")[0][:60] for o in done for w in o.warnings)
    if warns:
        notes.append("warnings: " + _top(warns, 4))
    raised = Counter(o.raised.split(", got")[0] for o in outs if o.raised)
    if raised:
        notes.append("raised: " + _top(raised, 3))
    secs = [o.seconds for o in done]
    notes.append(
        f"{len(outs)} fits in {wall:.1f} s wall; per fit {np.mean(secs):.2f} s mean, "
        f"{np.max(secs):.2f} s max"
    )
    return lines + [f"{'':12s}   {x}" for x in notes]


def _top(counter: Counter, k: int = 6) -> str:
    items = counter.most_common(k)
    more = len(counter) - len(items)
    return ", ".join(f"{name} {c}" for name, c in items) + (f" (+{more} more)" if more else "")


def _rows(name: str, rows: list[tuple[str, str, str, bool | None]]) -> list[str]:
    return [
        f"{name if i == 0 else '':12s} {label:34s} {value:28s} {goal:8s} {verdict(ok)}"
        for i, (label, value, goal, ok) in enumerate(rows)
    ]


def coverage_table(results: dict[str, list[Outcome]]) -> list[str]:
    names = [n for n in DEFAULT_FREE]
    for outs in results.values():
        for o in outs:
            names += [k for k in o.cover if k not in names]
    head = f"{'parameter':10s}" + "".join(f" {c:>17s}" for c in results)
    lines = [head]
    for name in names:
        cells = []
        for outs in results.values():
            flags = [o.cover[name] for o in outs if o.raised is None and name in o.cover]
            if flags:
                r, se = rate(sum(flags), len(flags))
                cells.append(f"{r:5.1f}+-{se:4.1f} n={len(flags):3d}")
            else:
                cells.append("undetermined")
        lines.append(f"{name:10s}" + "".join(f" {c:>17s}" for c in cells))
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("n", nargs="?", type=int, default=50, help="fits per case (50)")
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--cases", default=",".join(CASES), help="comma-separated subset")
    parser.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1))
    args = parser.parse_args()
    names = [c.strip() for c in args.cases.split(",") if c.strip()]
    unknown = [c for c in names if c not in CASES]
    if unknown:
        parser.error(f"unknown case(s) {', '.join(unknown)}; known: {', '.join(CASES)}")

    t_total = time.perf_counter()
    print(
        f"mc_trust: N={args.n} fits per case, seed {args.seed}, {args.jobs} job(s); "
        f"40 freqs 1-80 Hz; sigma = {REL_SIGMA['tension']:g} |H| (tension), "
        f"{REL_SIGMA['position']:g} |H| (position); free: {', '.join(DEFAULT_FREE)}"
    )
    for name in names:
        case = CASES[name]
        p = specimen(args.seed, case.number)
        t = truth_derived(p, case.alphas)
        poles = ", ".join(f"{r[0]:.2f} Hz/{r[1]:.3f}" for r in t[case.alphas[0]]["poles"])
        print(
            f"  {name}: alpha {', '.join(f'{a:g}' for a in case.alphas)}; truth "
            + " ".join(f"{k}={v:.4g}" for k, v in p.items())
            + f"; poles {poles}; ideal gain {t['ideal_alpha']['exact']:.4f}"
            + (f"; fit k_lc x{case.klc_factor:g}" if case.klc_factor != 1 else "")
            + (f"; tolerance {case.tolerance}" if case.tolerance else "")
        )

    results: dict[str, list[Outcome]] = {}
    lines: list[str] = []
    pool = ProcessPoolExecutor(args.jobs) if args.jobs > 1 else None
    try:
        for name in names:
            case = CASES[name]
            t0 = time.perf_counter()
            if case.tolerance and not tolerance_supported():
                lines.append(f"{name:12s} tolerance not supported yet")
                continue
            jobs = [(name, i, args.seed) for i in range(args.n)]
            first = one_fit(jobs[0])  # in-process: a tolerance TypeError stops the case early
            if first.raised == "tolerance not supported yet":
                lines.append(f"{name:12s} tolerance not supported yet")
                continue
            rest = list(pool.map(one_fit, jobs[1:])) if pool else [one_fit(j) for j in jobs[1:]]
            outs = [first, *rest]
            results[name] = outs
            lines += summarize(case, outs, time.perf_counter() - t0)
    finally:
        if pool:
            pool.shutdown()

    print(f"\n{'case':12s} {'metric':34s} {'value +- binomial SE':28s} {'goal':8s} result")
    for line in lines:
        print(line)
    if results:
        print("\ncoverage of the 95 % intervals per free parameter (where determined), %:")
        for line in coverage_table(results):
            print("  " + line)
    print(f"\ntotal wall time {time.perf_counter() - t_total:.1f} s")


if __name__ == "__main__":
    main()
