"""The information about the parameters: from the data so far, from a candidate step, and after.

The Fisher information of a set of FRF points is ``J^T J`` of their whitened
Jacobian: the real and imaginary parts of each complex point, each divided
by ``sigma / sqrt 2`` (uncorrelated parts of equal variance, as the fit's
weighting for a lone point; tension and position taken as independent), and
differentiated by central differences with each parameter stepped by 1e-6
of its reference scale (:func:`~sysid_jms.fit.identifiability.reference_scales`,
as the fit does). The data so far are kept as a square-root information
(the R of a QR factorisation of their whitened Jacobian), so adding a
candidate is stacking its few rows under it.

The information after a candidate is turned into the fit's own
:class:`~sysid_jms.fit.identifiability.Information` (singular directions,
the chi-square inflation, the consider covariance of fixed parameters with a
tolerance), so a target's expected variance is judged exactly as the fit
judges a derived quantity (:meth:`Information.assess`): a direction the data
do not determine counts with an excursion of at least 100 % of its scale,
one they do not see at all as unbounded. Nothing undetermined is silently
conditioned on.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ...exceptions import FitError
from ...model import PARAMETER_SPECS, Parameters, frequency_response
from ..derived import derived_values, gradients
from ..identifiability import Information, analyse, reference_scales
from ..result import FitResult
from ..solve import lower_bound

__all__ = [
    "Prior",
    "criterion",
    "frf_jacobian",
    "posterior",
    "target_gradient",
    "target_key",
    "whitened_rows",
]

#: Relative step of the central differences, in units of each parameter's reference scale.
STEP_REL = 1e-6
#: Eigenvalues of a scaled covariance below this fraction of the largest are a null direction.
_NULL_EIG = 1e-12


def frf_jacobian(
    values: Parameters,
    names: Sequence[str],
    frequency_hz: ArrayLike,
    alpha: float,
    outputs: Sequence[str],
    reference: Mapping[str, float] | None = None,
) -> dict[str, NDArray[np.complex128]]:
    """Return d H / d parameter of each output at these frequencies: output -> (n_f, n_names)."""
    f = np.atleast_1d(np.asarray(frequency_hz, dtype=float))
    base = values.to_dict()
    scale = reference_scales(base, names, reference)
    out = {o: np.zeros((f.size, len(names)), dtype=complex) for o in outputs}
    for j, (name, sc) in enumerate(zip(names, scale, strict=True)):
        x = base[name]
        up = min(x + STEP_REL * sc, PARAMETER_SPECS[name].maximum)
        down = max(x - STEP_REL * sc, lower_bound(name))
        r_up = frequency_response(values.replace(**{name: up}), f, alpha=alpha)
        r_down = frequency_response(values.replace(**{name: down}), f, alpha=alpha)
        for o in outputs:
            out[o][:, j] = (r_up.output(o) - r_down.output(o)) / (up - down)  # type: ignore[arg-type]
    return out


def whitened_rows(
    jacobian: Mapping[str, NDArray[np.complex128]], sigma: Mapping[str, ArrayLike]
) -> NDArray[np.float64]:
    """Return the whitened real rows of complex points: [Re; Im] of each output / (sigma/sqrt 2)."""
    rows = []
    for o, jac in jacobian.items():
        w = (math.sqrt(2.0) / np.asarray(sigma[o], dtype=float))[:, None]
        rows += [jac.real * w, jac.imag * w]
    return np.vstack(rows)


@dataclass(frozen=True, eq=False)
class Prior:
    """What the data so far say about the parameters, as a square-root information.

    Attributes
    ----------
    values : Parameters
        The current estimate (where the model is linearised).
    names : tuple of str
        The free parameters.
    consider_names : tuple of str
        Fixed parameters with a stated tolerance (a consider covariance).
    consider_var : ndarray
        Their variances [unit^2].
    root : ndarray
        (m, n_free + n_consider): ``root^T root`` is the information of the
        data so far, free columns then considered ones [absolute units].
    inflate : float
        ``max(1, reduced chi-square)`` of the fit, carried to the covariance.
    reference : mapping
        The values the reference scales are floored by (the fit's start).
    """

    values: Parameters
    names: tuple[str, ...]
    consider_names: tuple[str, ...]
    consider_var: NDArray[np.float64]
    root: NDArray[np.float64]
    inflate: float
    reference: Mapping[str, float]

    def __post_init__(self) -> None:
        n = len(self.names) + len(self.consider_names)
        root = np.array(self.root, dtype=float, copy=True)
        if root.ndim != 2 or root.shape[1] != n or not np.all(np.isfinite(root)):
            raise ValueError(f"Prior.root must be a finite (m, {n}) matrix, got {root.shape}")
        if len(self.consider_var) != len(self.consider_names):
            raise ValueError("Prior.consider_var: one variance per considered parameter")
        if not (math.isfinite(self.inflate) and self.inflate >= 1.0):
            raise ValueError(f"Prior.inflate must be >= 1, got {self.inflate}")
        if root.shape[0] < n:  # directions the data do not see: rows of zeros keep them in view
            root = np.vstack([root, np.zeros((n - root.shape[0], n))])
        root.flags.writeable = False
        object.__setattr__(self, "root", root)
        object.__setattr__(self, "names", tuple(self.names))
        object.__setattr__(self, "consider_names", tuple(self.consider_names))
        object.__setattr__(self, "consider_var", np.asarray(self.consider_var, dtype=float))

    @property
    def columns(self) -> tuple[str, ...]:
        """Every column of :attr:`root`: the free parameters, then the considered ones."""
        return self.names + self.consider_names

    @classmethod
    def from_fit(cls, result: FitResult) -> Prior:
        """Return the information of the points a fit used, at its estimate.

        Each used point's sigma weights it; a parameter the fit could not
        determine keeps the (small or null) information its data hold.
        """
        values = result.values
        names = tuple(result.correlation.names)
        consider = tuple(
            n
            for n, p in result.parameters.items()
            if not p.vary and p.stderr is not None and math.isfinite(p.stderr) and p.stderr > 0
        )
        var = np.array([float(result.parameters[n].stderr) ** 2 for n in consider])  # type: ignore[arg-type]
        reference = result.nominal.to_dict()
        blocks = []
        for d in result.datasets:
            p = d.points
            use = p.used & np.isfinite(p.sigma) & (p.sigma > 0)
            if not use.any():
                continue
            jac = frf_jacobian(
                values, names + consider, p.frequency_hz[use], d.alpha, [d.output], reference
            )
            blocks.append(whitened_rows(jac, {d.output: p.sigma[use]}))
        if not blocks:
            raise FitError("Prior.from_fit: the fit used no point")
        root = np.linalg.qr(np.vstack(blocks), mode="r")
        return cls(
            values,
            names,
            consider,
            var,
            root,
            max(1.0, float(result.statistics.redchi)),
            reference,
        )

    @classmethod
    def from_covariance(
        cls, values: Parameters, names: Sequence[str], covariance: ArrayLike
    ) -> Prior:
        """Return the information ``covariance^+`` of the named free parameters (no consider part).

        The pseudo-inverse is taken in units of each parameter's reference
        scale (:func:`~sysid_jms.fit.identifiability.reference_scales`, as the
        fit does): an eigenvalue below 1e-12 of the largest there is a null
        direction, left out of the information. A covariance with an
        infinite or NaN entry is refused (give the information instead).
        """
        cov = np.asarray(covariance, dtype=float)
        if cov.shape != (len(names), len(names)) or not np.all(np.isfinite(cov)):
            raise FitError(f"covariance must be a finite {len(names)} x {len(names)} matrix")
        reference = values.to_dict()
        scale = reference_scales(reference, names, reference)
        # in units of the reference scales, so a small parameter's direction (tau's ~1e-10 s^2
        # beside a stiffness's ~1e4 (N/m)^2) is not taken for a null one
        scaled = cov / np.outer(scale, scale)
        lam, vec = np.linalg.eigh(0.5 * (scaled + scaled.T))
        keep = lam > _NULL_EIG * max(float(lam.max()), 1e-300)
        root = (vec[:, keep] / np.sqrt(lam[keep])).T / scale[None, :]
        return cls(values, tuple(names), (), np.zeros(0), root, 1.0, reference)


def posterior(prior: Prior, rows: NDArray[np.float64] | None = None) -> Information:
    """Return the fit's Information after adding whitened ``rows`` (``prior.columns`` order)."""
    stack = prior.root if rows is None or rows.size == 0 else np.vstack([prior.root, rows])
    n = len(prior.names)
    values = prior.values.to_dict()
    info = analyse(stack[:, :n], prior.names, values, prior.inflate, reference=prior.reference)
    if not prior.consider_names:
        return info
    sensitivity = -np.linalg.lstsq(stack[:, :n] * info.scale, stack[:, n:], rcond=1e-8)[0]
    return dataclasses.replace(
        info,
        consider=sensitivity * info.scale[:, None],
        consider_var=prior.consider_var,
        consider_names=prior.consider_names,
    )


def target_key(target: str, alpha: float) -> tuple:
    """Where a target sits among :func:`~sysid_jms.fit.derived.derived_values`' keys."""
    if target == "ideal_alpha":
        return ("ideal_alpha", "exact")
    return (alpha, "exact_roots", target, "frequency_hz")


def target_gradient(prior: Prior, target: str, alpha: float) -> tuple[float, NDArray, NDArray]:
    """Return the target's value and its gradient (free, considered) at the prior's estimate.

    The target is defined as in :mod:`..derived` (the exact ideal gain; the
    exact root each of the paper's approximations stands for), and
    differentiated by the same central differences.

    Raises
    ------
    FitError
        If the model has no such root at the estimate, or it moves out of
        existence under a step.
    """
    key = target_key(target, alpha)
    p = prior.values
    base = derived_values(p, [alpha])
    if key not in base:
        raise FitError(f"the model has no {target} at alpha = {alpha:g} at the current estimate")
    names = list(prior.columns)
    values = p.to_dict()
    scale = list(reference_scales(values, prior.names, prior.reference)) + [
        max(abs(values[n]), 1e-300) for n in prior.consider_names
    ]
    grad = gradients(p, names, [alpha], {key: base[key]}, scale)[key]
    if not np.all(np.isfinite(grad)):
        raise FitError(f"{target} at alpha = {alpha:g} has no gradient at the current estimate")
    n = len(prior.names)
    return float(base[key]), grad[:n], grad[n:]


def criterion(info: Information, target: str, gradient: tuple[NDArray, NDArray] | None) -> float:
    """Return the design criterion: the target's variance, or for ``parameters`` a log det.

    A scalar target: its variance by :meth:`Information.assess` (inf when a
    direction the data do not see moves it). ``parameters``: the log
    determinant of the free parameters' covariance in units of their
    reference scales, each singular direction's variance capped at 1 (an
    excursion of 100 %: a direction the data do not determine counts as
    that, never as infinite), plus the consider covariance.
    """
    if target != "parameters":
        assert gradient is not None
        err, _ = info.assess(gradient[0], gradient[1] if gradient[1].size else None)
        return err**2 if math.isfinite(err) else math.inf
    spread = np.minimum(info.spread, 1.0)
    n = len(info.names)
    # directions outside vt's rows (fewer rows than parameters) are unseen: variance 1
    cov = np.eye(n) - info.vt.T @ info.vt + (info.vt.T * spread**2) @ info.vt
    if info.consider_var.size:
        c = info.consider / info.scale[:, None]
        cov = cov + (c * info.consider_var) @ c.T
    sign, logdet = np.linalg.slogdet(cov)
    return float(logdet) if sign > 0 else math.nan  # not positive definite: never ranked
