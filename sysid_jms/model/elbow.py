"""The nonlinear elbow: geometry, static operating points, linearisation to the AA model.

One agonist/antagonist pair about the flexion/extension axis (paper Fig. 1): the
agonist is a flexor whose moment arm follows the biceps curve of Pigeon, Yahia &
Feldman (1996), the antagonist the triceps, carrying the load cell. Linearised
about a static equilibrium in the antagonist coordinate ``x_EL = r_ant* d theta``,
the joint's equations become exactly the paper's eqs. (1)-(2) with the
:class:`~sysid_jms.model.Parameters` of :func:`linearise`. The time-domain
simulation of large motions is :mod:`sysid_jms.model.elbow_sim`. See docs/elbow.md.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import ParameterError
from .parameters import Parameters, preset

__all__ = [
    "DRAW_REST_SPREAD_DEG",
    "DRAW_SPREAD",
    "ElbowGeometry",
    "MomentArm",
    "RANGE_OF_MOTION_DEG",
    "REFERENCE_ANGLE_DEG",
    "REFERENCE_PRETENSION_N",
    "OperatingPoint",
    "check_range",
    "draw_geometry",
    "hold_positions",
    "ideal_alpha_physical",
    "linearise",
    "operating_point",
    "reference_geometry",
]

#: Standard gravity [m/s^2].
G_N_PER_KG = 9.80665
#: Angle of the reference linearisation [deg], where the reference geometry is ``damped``.
REFERENCE_ANGLE_DEG = 90.0
#: Antagonist pretension of the reference linearisation [N] (the protocols' pretension).
REFERENCE_PRETENSION_N = 40.0
#: Range of motion over which a geometry is valid [deg].
RANGE_OF_MOTION_DEG = (20.0, 120.0)

# Pigeon, Yahia & Feldman (1996), J. Biomech. 29(10):1365-1370: elbow moment arms [cm] as
# polynomials in the elbow flexion angle [rad] (0 = full extension), lowest power first.
_PIGEON_BICEPS_CM = (1.963, -1.44, 3.031, 0.887, -1.418, 0.285)
_PIGEON_TRICEPS_CM = (-2.365, -1.015, 1.92, -1.035, 0.257, -0.0262)  # extensor: negative


@dataclass(frozen=True)
class MomentArm:
    """A tendon's moment arm about the elbow as a polynomial in the joint angle.

    Attributes
    ----------
    coefficients_m : tuple of float
        ``c_k`` [m / rad^k], lowest power first: ``r(theta) = sum c_k theta^k`` [m].
    reference_rad : float
        Angle [rad] from which :meth:`integral` (the tendon path excursion) is taken.
    """

    coefficients_m: tuple[float, ...]
    reference_rad: float = math.radians(REFERENCE_ANGLE_DEG)

    def __post_init__(self) -> None:
        coef = tuple(float(c) for c in self.coefficients_m)
        if not coef or not all(math.isfinite(c) for c in coef):
            raise ParameterError("MomentArm.coefficients_m must be finite numbers, at least one")
        if not math.isfinite(self.reference_rad):
            raise ParameterError("MomentArm.reference_rad must be finite")
        object.__setattr__(self, "coefficients_m", coef)
        object.__setattr__(self, "reference_rad", float(self.reference_rad))

    @classmethod
    def from_cm(cls, coefficients_cm: tuple[float, ...], scale: float = 1.0) -> MomentArm:
        """Build from coefficients in cm (as published), times a scale factor."""
        return cls(tuple(0.01 * scale * c for c in coefficients_cm))

    def scaled(self, factor: float) -> MomentArm:
        """Return the moment arm times ``factor`` (same shape)."""
        return dataclasses.replace(
            self, coefficients_m=tuple(factor * c for c in self.coefficients_m)
        )

    def __call__(self, theta_rad: ArrayLike) -> Any:
        """Moment arm [m] at ``theta_rad`` [rad]."""
        return np.polynomial.polynomial.polyval(theta_rad, self.coefficients_m)

    def derivative(self, theta_rad: ArrayLike) -> Any:
        """Return dr/dtheta [m/rad] at ``theta_rad``."""
        return np.polynomial.polynomial.polyval(
            theta_rad, np.polynomial.polynomial.polyder(self.coefficients_m)
        )

    def integral(self, theta_rad: ArrayLike) -> Any:
        """Path excursion ``integral of r from reference_rad to theta_rad`` [m]."""
        antider = np.polynomial.polynomial.polyint(self.coefficients_m)
        return np.polynomial.polynomial.polyval(
            theta_rad, antider
        ) - np.polynomial.polynomial.polyval(self.reference_rad, antider)


@dataclass(frozen=True)
class ElbowGeometry:
    """The nonlinear elbow with one agonist/antagonist pair (SI units, angles in rad).

    Flexion is positive. Flexing by ``d theta`` shortens the agonist path by
    ``r_ag d theta`` and lengthens the antagonist path by ``r_ant d theta``. Both
    actuators are ideal velocity sources; positive actuator position pulls the tendon in.

    Attributes
    ----------
    arm_ag, arm_ant : MomentArm
        Agonist (flexor) and antagonist (extensor) moment arms, both > 0 on the range [m].
    k_ag_s, c_ag_s : float
        Agonist series stiffness [N/m] and damping [N s/m] (actuator, agonist load cell and
        tendon in series, massless).
    k_ant_s, c_ant_s : float
        Antagonist tendon stiffness [N/m] and damping [N s/m], load cell to insertion.
    k_lc, c_lc : float
        Antagonist load-cell stiffness [N/m] and damping [N s/m].
    m_lc : float
        Load-cell mass [kg].
    inertia_kgm2 : float
        Forearm (and fixture) moment of inertia about the joint axis [kg m^2].
    k_joint, c_joint : float
        Passive joint (the mechanical elbow's spring) stiffness [N m/rad] and damping
        [N m s/rad].
    joint_rest_rad : float
        Angle at which the joint spring exerts no moment [rad].
    forearm_mass_kg, com_m : float
        Forearm mass [kg] and distance of its centre of mass from the axis [m].
    gravity_mps2 : float
        Gravity [m/s^2] acting with the humerus vertical, hanging: gravity moment
        ``G = m g l sin(theta)`` resisting flexion; 0 for a horizontal-plane rig.
    tau : float
        Pure delay of both actuator commands [s].
    range_rad : tuple of float
        Range of motion (low, high) [rad] over which the geometry is valid.
    """

    arm_ag: MomentArm
    arm_ant: MomentArm
    k_ag_s: float
    c_ag_s: float
    k_ant_s: float
    c_ant_s: float
    k_lc: float
    c_lc: float
    m_lc: float
    inertia_kgm2: float
    k_joint: float
    c_joint: float
    joint_rest_rad: float
    forearm_mass_kg: float
    com_m: float
    gravity_mps2: float = G_N_PER_KG
    tau: float = 0.0
    range_rad: tuple[float, float] = tuple(math.radians(a) for a in RANGE_OF_MOTION_DEG)

    def __post_init__(self) -> None:
        positive = ("k_ag_s", "k_ant_s", "k_lc", "m_lc", "inertia_kgm2", "k_joint")
        nonneg = ("c_ag_s", "c_ant_s", "c_lc", "c_joint", "forearm_mass_kg", "com_m")
        nonneg += ("gravity_mps2", "tau")
        for name in (*positive, *nonneg, "joint_rest_rad"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ParameterError(f"ElbowGeometry.{name}: expected a number, got {value!r}")
            if not math.isfinite(value):
                raise ParameterError(f"ElbowGeometry.{name} must be finite, got {value!r}")
            if name in positive and value <= 0:
                raise ParameterError(f"ElbowGeometry.{name} must be > 0, got {value!r}")
            if name in nonneg and value < 0:
                raise ParameterError(f"ElbowGeometry.{name} must be >= 0, got {value!r}")
            object.__setattr__(self, name, float(value))
        lo, hi = (float(a) for a in self.range_rad)
        if not (0.0 <= lo < hi <= math.pi):
            raise ParameterError("ElbowGeometry.range_rad must lie in [0, pi], low < high")
        object.__setattr__(self, "range_rad", (lo, hi))
        grid = np.linspace(lo, hi, 201)
        for name in ("arm_ag", "arm_ant"):
            if not np.all(getattr(self, name)(grid) > 0):
                raise ParameterError(f"ElbowGeometry.{name} must be > 0 over the range of motion")

    @property
    def range_deg(self) -> tuple[float, float]:
        """Range of motion [deg]."""
        return (math.degrees(self.range_rad[0]), math.degrees(self.range_rad[1]))

    def replace(self, **changes: Any) -> ElbowGeometry:
        """Return a copy with some fields changed (validated)."""
        return dataclasses.replace(self, **changes)

    def gravity_moment(self, theta_rad: ArrayLike) -> Any:
        """Gravity moment G(theta) [N m], resisting flexion."""
        return self.forearm_mass_kg * self.gravity_mps2 * self.com_m * np.sin(theta_rad)

    def gravity_stiffness(self, theta_rad: ArrayLike) -> Any:
        """dG/dtheta [N m/rad]."""
        return self.forearm_mass_kg * self.gravity_mps2 * self.com_m * np.cos(theta_rad)

    def passive_moment(self, theta_rad: ArrayLike) -> Any:
        """Joint spring plus gravity moment resisting flexion, k_j (theta - theta_j0) + G [N m]."""
        return self.k_joint * (np.asarray(theta_rad) - self.joint_rest_rad) + self.gravity_moment(
            theta_rad
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON description (angles in rad, moment arms as coefficient lists)."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, MomentArm):
                value = {
                    "coefficients_m": list(value.coefficients_m),
                    "reference_rad": value.reference_rad,
                }
            elif isinstance(value, tuple):
                value = list(value)
            out[f.name] = value
        return out


@dataclass(frozen=True)
class OperatingPoint:
    """A static equilibrium of the elbow at constant antagonist tension.

    Actuator positions are measured from the zero at which, at the reference angle
    (:data:`REFERENCE_ANGLE_DEG`), both tendons are just taut (no stretch, no tension).

    Attributes
    ----------
    theta_rad, angle_deg : float
        Joint angle [rad] and [deg].
    tension_ant_n, tension_ag_n : float
        Antagonist (measured, the pretension) and agonist tensions [N].
    r_ant_m, r_ag_m : float
        Moment arms at the angle [m].
    rho : float
        r_ag / r_ant.
    x_ant_m, x_ag_m : float
        Actuator positions that hold the equilibrium [m].
    x_lc_m : float
        Load-cell position [m] (x_ant - tension / k_lc).
    k_theta : float
        The linearised moment-arm stiffness along the antagonist path [N/m].
    moment_stiffness_nm_per_rad : float
        ``k_j + G' + r_ant' T_ant - r_ag' T_ag`` [N m/rad] (= k_theta r_ant^2).
    """

    theta_rad: float
    angle_deg: float
    tension_ant_n: float
    tension_ag_n: float
    r_ant_m: float
    r_ag_m: float
    rho: float
    x_ant_m: float
    x_ag_m: float
    x_lc_m: float
    k_theta: float
    moment_stiffness_nm_per_rad: float


def operating_point(geom: ElbowGeometry, angle_deg: float, pretension_n: float) -> OperatingPoint:
    """Return the static equilibrium at ``angle_deg`` with antagonist tension ``pretension_n``.

    The agonist tension follows from the moment balance
    ``r_ag T_ag = r_ant T_ant + k_j (theta - theta_j0) + G(theta)``.

    Parameters
    ----------
    geom : ElbowGeometry
    angle_deg : float
        Joint angle [deg], within the geometry's range of motion.
    pretension_n : float
        Antagonist tension [N], > 0.

    Returns
    -------
    OperatingPoint

    Raises
    ------
    ParameterError
        If the angle is outside the range of motion, the pretension is not > 0, or the
        agonist would have to push (tension <= 0: slack).
    """
    angle_deg = float(angle_deg)
    lo, hi = geom.range_deg
    if not (math.isfinite(angle_deg) and lo - 1e-9 <= angle_deg <= hi + 1e-9):
        raise ParameterError(
            f"angle {angle_deg:g} deg is outside the elbow's range of motion {lo:g}-{hi:g} deg"
        )
    pretension_n = float(pretension_n)
    if not (math.isfinite(pretension_n) and pretension_n > 0):
        raise ParameterError(f"pretension must be > 0 N, got {pretension_n!r}")
    th = math.radians(angle_deg)
    r_ant, r_ag = float(geom.arm_ant(th)), float(geom.arm_ag(th))
    t_ag = (r_ant * pretension_n + float(geom.passive_moment(th))) / r_ag
    if t_ag <= 0:
        raise ParameterError(
            f"at {angle_deg:g} deg and {pretension_n:g} N the agonist would be slack "
            f"(tension {t_ag:.3g} N)"
        )
    stiff = (
        geom.k_joint
        + float(geom.gravity_stiffness(th))
        + float(geom.arm_ant.derivative(th)) * pretension_n
        - float(geom.arm_ag.derivative(th)) * t_ag
    )
    x_lc = pretension_n / geom.k_ant_s - float(geom.arm_ant.integral(th))
    return OperatingPoint(
        theta_rad=th,
        angle_deg=angle_deg,
        tension_ant_n=pretension_n,
        tension_ag_n=t_ag,
        r_ant_m=r_ant,
        r_ag_m=r_ag,
        rho=r_ag / r_ant,
        x_ant_m=x_lc + pretension_n / geom.k_lc,
        x_ag_m=t_ag / geom.k_ag_s + float(geom.arm_ag.integral(th)),
        x_lc_m=x_lc,
        k_theta=stiff / r_ant**2,
        moment_stiffness_nm_per_rad=stiff,
    )


def linearise(
    geom: ElbowGeometry, angle_deg: float, pretension_n: float
) -> tuple[Parameters, OperatingPoint]:
    """Linearise the elbow about a static equilibrium to the paper's AA model.

    In the antagonist coordinate ``x_EL = r_ant* d theta``, with ``rho = r_ag*/r_ant*``:
    ``m_el = I / r_ant*^2``, ``k_ant = k_ant_s``, ``k_ag = rho^2 k_ag_s`` (and the same
    for the dampings), ``k_theta = (k_j + G' + r_ant' T_ant - r_ag' T_ag) / r_ant*^2``,
    ``c_el = c_j / r_ant*^2``; ``k_lc``, ``m_lc``, ``c_lc`` and ``tau`` unchanged. The
    paper's agonist input is ``x_AG = d x_ag / rho``, so a physical gain alpha_phys (agonist
    actuator velocity over the antagonist's) is the model's ``alpha = alpha_phys / rho``.

    Parameters
    ----------
    geom : ElbowGeometry
    angle_deg : float
        Joint angle [deg].
    pretension_n : float
        Antagonist tension [N].

    Returns
    -------
    params : Parameters
    op : OperatingPoint

    Raises
    ------
    ParameterError
        If the operating point does not exist (see :func:`operating_point`) or
        ``k_theta <= 0`` (the joint is statically unstable there).

    Examples
    --------
    >>> p, op = linearise(reference_geometry(), 90.0, 40.0)
    >>> round(p.k_theta), round(op.rho, 3)
    (8190, 2.454)
    """
    op = operating_point(geom, angle_deg, pretension_n)
    if op.k_theta <= 0:
        raise ParameterError(
            f"at {op.angle_deg:g} deg the elbow is statically unstable "
            f"(k_theta {op.k_theta:.3g} N/m)"
        )
    r2 = op.r_ant_m**2
    rho2 = op.rho**2
    params = Parameters(
        k_ag=rho2 * geom.k_ag_s,
        k_ant=geom.k_ant_s,
        k_lc=geom.k_lc,
        k_theta=op.k_theta,
        m_el=geom.inertia_kgm2 / r2,
        m_lc=geom.m_lc,
        c_el=geom.c_joint / r2,
        c_ag=rho2 * geom.c_ag_s,
        c_ant=geom.c_ant_s,
        c_lc=geom.c_lc,
        tau=geom.tau,
    )
    return params, op


def ideal_alpha_physical(geom: ElbowGeometry, angle_deg: float, pretension_n: float) -> float:
    """Return the physical decoupling gain that makes the static position response zero.

    ``alpha_phys* = rho alpha_model* = r_ant* k_ant_s k_lc / (r_ag* k_ag_s (k_lc + k_ant_s))``:
    the agonist actuator velocity over the antagonist's that leaves the joint still at DC.

    Raises
    ------
    ParameterError
        If the operating point does not exist.
    """
    op = operating_point(geom, angle_deg, pretension_n)
    return (
        op.r_ant_m
        * geom.k_ant_s
        * geom.k_lc
        / (op.r_ag_m * geom.k_ag_s * (geom.k_lc + geom.k_ant_s))
    )


#: The reference forearm: a uniform 0.25 m rod (centre of mass at 0.125 m) whose mass
#: gives the preset's inertia, I = m L^2 / 3.
_FOREARM_LENGTH_M = 0.25
#: Joint spring rest angle of the reference geometry [deg]: just below the range of motion,
#: so that the agonist holds every angle of the range with tension to spare.
_REFERENCE_JOINT_REST_DEG = 20.0


def reference_geometry(*, gravity: bool = True) -> ElbowGeometry:
    """Return the geometry whose linearisation at 90 deg, 40 N is exactly the ``damped`` preset.

    Moment arms are Pigeon et al.'s biceps (agonist) and triceps (antagonist) curves,
    unscaled. The inertia, series stiffnesses, dampings and the joint stiffness are
    solved from the preset at :data:`REFERENCE_ANGLE_DEG`, :data:`REFERENCE_PRETENSION_N`.

    Parameters
    ----------
    gravity : bool, optional
        Humerus vertical (True, default) or a horizontal-plane rig (no gravity moment).
    """
    p = preset("damped")
    arm_ag = MomentArm.from_cm(_PIGEON_BICEPS_CM)
    arm_ant = MomentArm.from_cm(_PIGEON_TRICEPS_CM, scale=-1.0)
    th = math.radians(REFERENCE_ANGLE_DEG)
    t_ant = REFERENCE_PRETENSION_N
    r_ant, r_ag = float(arm_ant(th)), float(arm_ag(th))
    rho2 = (r_ag / r_ant) ** 2
    inertia = p.m_el * r_ant**2
    mass = 3.0 * inertia / _FOREARM_LENGTH_M**2
    g = G_N_PER_KG if gravity else 0.0
    com = _FOREARM_LENGTH_M / 2
    rest = math.radians(_REFERENCE_JOINT_REST_DEG)
    # k_theta r_ant^2 = k_j + G' + r_ant' T_ant - r_ag' T_ag, T_ag = (r_ant T_ant + k_j
    # (th - rest) + G) / r_ag: linear in k_j.
    gm, gs = mass * g * com * math.sin(th), mass * g * com * math.cos(th)
    d_ag, d_ant = float(arm_ag.derivative(th)), float(arm_ant.derivative(th))
    t_ag0 = (r_ant * t_ant + gm) / r_ag
    t_ag1 = (th - rest) / r_ag
    k_joint = (p.k_theta * r_ant**2 - gs - d_ant * t_ant + d_ag * t_ag0) / (1.0 - d_ag * t_ag1)
    return ElbowGeometry(
        arm_ag=arm_ag,
        arm_ant=arm_ant,
        k_ag_s=p.k_ag / rho2,
        c_ag_s=p.c_ag / rho2,
        k_ant_s=p.k_ant,
        c_ant_s=p.c_ant,
        k_lc=p.k_lc,
        c_lc=p.c_lc,
        m_lc=p.m_lc,
        inertia_kgm2=inertia,
        k_joint=k_joint,
        c_joint=p.c_el * r_ant**2,
        joint_rest_rad=rest,
        forearm_mass_kg=mass,
        com_m=com,
        gravity_mps2=g,
        tau=p.tau,
    )


#: Relative spread (uniform, +-) of each drawn quantity in :func:`draw_geometry`.
DRAW_SPREAD: dict[str, float] = {
    "arm_ag": 0.15,
    "arm_ant": 0.15,
    "k_ag_s": 0.15,
    "k_ant_s": 0.15,
    "k_lc": 0.05,
    "m_lc": 0.05,
    "inertia_kgm2": 0.15,
    "k_joint": 0.15,
    "c_ag_s": 0.3,
    "c_ant_s": 0.3,
    "c_lc": 0.3,
    "c_joint": 0.3,
    "forearm_mass_kg": 0.15,
    "tau": 0.3,
}
#: Spread of the joint spring's rest angle (uniform, +-) [deg].
DRAW_REST_SPREAD_DEG = 5.0


def check_range(
    geom: ElbowGeometry, pretension_n: float = REFERENCE_PRETENSION_N, n: int = 101
) -> NDArray[np.float64]:
    """Check that every angle of the range of motion linearises; return k_theta on the grid.

    Raises
    ------
    ParameterError
        If somewhere on the range the agonist would be slack or k_theta <= 0.
    """
    angles = np.linspace(*geom.range_deg, n)
    return np.array([linearise(geom, a, pretension_n)[0].k_theta for a in angles])


def draw_geometry(
    rng: np.random.Generator,
    *,
    base: ElbowGeometry | None = None,
    pretension_n: float = REFERENCE_PRETENSION_N,
    max_tries: int = 100,
) -> ElbowGeometry:
    """Draw a hidden geometry about ``base`` (the reference) within :data:`DRAW_SPREAD`.

    Each quantity is multiplied by an independent uniform factor ``1 +- spread`` (the
    moment arms as whole curves); the joint spring's rest angle moves by up to
    :data:`DRAW_REST_SPREAD_DEG`. A draw that leaves a slack agonist or ``k_theta <= 0``
    anywhere on the range of motion at ``pretension_n`` is rejected and drawn again.

    Raises
    ------
    ParameterError
        If ``max_tries`` draws in a row were rejected.
    """
    base = base if base is not None else reference_geometry()
    for _ in range(max_tries):
        factors = {k: 1.0 + rng.uniform(-s, s) for k, s in DRAW_SPREAD.items()}
        changes: dict[str, Any] = {
            k: (getattr(base, k).scaled(f) if k.startswith("arm_") else getattr(base, k) * f)
            for k, f in factors.items()
        }
        changes["joint_rest_rad"] = base.joint_rest_rad + math.radians(
            rng.uniform(-DRAW_REST_SPREAD_DEG, DRAW_REST_SPREAD_DEG)
        )
        try:
            geom = base.replace(**changes)
            check_range(geom, pretension_n, n=41)
        except ParameterError:
            continue
        return geom
    raise ParameterError(f"no valid elbow geometry in {max_tries} draws")


def hold_positions(
    geom: ElbowGeometry, theta_rad: ArrayLike, pretension_n: float
) -> tuple[Any, Any, Any, Any]:
    """Return the actuator positions that hold angles at constant antagonist tension.

    Vectorised form of :attr:`OperatingPoint.x_ant_m` and ``x_ag_m`` with their slopes
    along the angle: the quasi-static path of a motion at constant antagonist tension.

    Parameters
    ----------
    geom : ElbowGeometry
    theta_rad : array_like
        Joint angles [rad].
    pretension_n : float
        Antagonist tension [N].

    Returns
    -------
    x_ant, dx_ant, x_ag, dx_ag : ndarray
        Positions [m] and their derivatives by the angle [m/rad]. The agonist's tension
        is not checked here (see :func:`check_range`).
    """
    th = np.asarray(theta_rad, dtype=float)
    t = float(pretension_n)
    r_ant, r_ag = geom.arm_ant(th), geom.arm_ag(th)
    d_ant, d_ag = geom.arm_ant.derivative(th), geom.arm_ag.derivative(th)
    moment = r_ant * t + geom.passive_moment(th)
    moment_rate = d_ant * t + geom.k_joint + geom.gravity_stiffness(th)
    t_ag = moment / r_ag
    t_ag_rate = (moment_rate * r_ag - moment * d_ag) / r_ag**2
    x_ant = t / geom.k_lc + t / geom.k_ant_s - geom.arm_ant.integral(th)
    x_ag = t_ag / geom.k_ag_s + geom.arm_ag.integral(th)
    return x_ant, -r_ant, x_ag, t_ag_rate / geom.k_ag_s + r_ag
