"""Time-domain simulation of the nonlinear elbow (:mod:`sysid_jms.model.elbow`) for large motions.

States: joint angle ``theta`` [rad], its rate [rad/s], the load-cell spring force
``f_lc = k_lc (x_ant - x_lc)`` [N] (a force state, as in the linear state space, so that
the measured tension carries no cancellation) and the load-cell velocity [m/s]. The
actuator positions are given functions of time, delayed by ``tau``. The load-cell mode
(~2.3 kHz) makes the system stiff: scipy's Radau with the analytic Jacobian integrates it.
Tendons cannot push: a tendon whose tension would be negative carries none (flagged).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import ParameterError
from .elbow import ElbowGeometry, OperatingPoint

__all__ = [
    "Commands",
    "QuasiStatic",
    "equilibrium_state",
    "minimum_jerk",
    "rhs",
    "simulate",
    "simulate_batch",
    "state_of",
]

#: Step of the central difference that gives an actuator velocity when none is given [s].
VELOCITY_STEP_S = 1e-6
#: Absolute tolerances of the states: theta [rad], rate [rad/s], f_lc [N], v_lc [m/s].
ATOL = (1e-9, 1e-7, 1e-4, 1e-7)
#: The integrator (scipy.integrate.solve_ivp method).
METHOD = "Radau"


def state_of(op: OperatingPoint) -> NDArray[np.float64]:
    """Return the state at rest at a static operating point."""
    return np.array([op.theta_rad, 0.0, op.tension_ant_n, 0.0])


def _horner(coef: tuple[float, ...], x: float) -> float:
    out = 0.0
    for c in reversed(coef):
        out = out * x + c
    return out


class _Batch:
    """The equations of motion of ``n`` independent copies (states stacked copy by copy).

    Written on numpy arrays of shape (n,), with the six polynomials (moment arms, their
    slopes and path excursions) evaluated together as one matrix product with the powers
    of the angle: this is what the integrator calls, so it avoids numpy's polynomial
    machinery and per-coefficient array operations. Copies integrated together share
    their steps, so the difference of two of them carries far less integration error
    than two separate runs would.
    """

    def __init__(self, geom: ElbowGeometry) -> None:
        self.g = geom
        self.arms = []
        for arm in (geom.arm_ant, geom.arm_ag):
            r = arm.coefficients_m
            dr = tuple(k * c for k, c in enumerate(r))[1:] or (0.0,)
            p = (0.0, *(c / (k + 1) for k, c in enumerate(r)))
            p = (p[0] - _horner(p, arm.reference_rad), *p[1:])
            self.arms.append((r, dr, p))
        rows = [c for arm in self.arms for c in arm]  # r_ant, dr_ant, p_ant, r_ag, dr_ag, p_ag
        self.powers = np.arange(max(len(c) for c in rows))
        self.matrix = np.zeros((6, self.powers.size))
        for i, c in enumerate(rows):
            self.matrix[i, : len(c)] = c
        self.gravity = geom.forearm_mass_kg * geom.gravity_mps2 * geom.com_m

    def terms(self, y: Any, u: Any) -> tuple[Any, ...]:
        """Return F_M, F_ant and F_ag (unclipped), r_ant, r_ag, r_ant', r_ag'."""
        g = self.g
        th, om, f_lc, v_lc = y
        x_ant, v_ant, x_ag, v_ag = u
        r_ant, d_ant, p_ant, r_ag, d_ag, p_ag = self.matrix @ (
            np.asarray(th)[np.newaxis, ...] ** self.powers.reshape(-1, *np.ones(np.ndim(th), int))
        )
        f_m = f_lc + g.c_lc * (v_ant - v_lc)
        x_lc = x_ant - f_lc / g.k_lc
        f_ant = g.k_ant_s * (x_lc + p_ant) + g.c_ant_s * (v_lc + r_ant * om)
        f_ag = g.k_ag_s * (x_ag - p_ag) + g.c_ag_s * (v_ag - r_ag * om)
        return f_m, f_ant, f_ag, r_ant, r_ag, d_ant, d_ag

    def rhs(self, y: Any, u: Any) -> Any:
        """Return dy/dt for states ``y`` (4, n) and inputs ``u`` (4, n)."""
        g = self.g
        th, om, _, v_lc = y
        f_m, f_ant, f_ag, r_ant, r_ag, _, _ = self.terms(y, u)
        f_ant, f_ag = np.maximum(f_ant, 0.0), np.maximum(f_ag, 0.0)
        passive = g.k_joint * (th - g.joint_rest_rad) + self.gravity * np.sin(th)
        moment = r_ag * f_ag - r_ant * f_ant - passive - g.c_joint * om
        return np.array(
            [om, moment / g.inertia_kgm2, g.k_lc * (u[1] - v_lc), (f_m - f_ant) / g.m_lc]
        )

    def jacobian(self, y: Any, u: Any) -> NDArray[np.float64]:
        """Return d(rhs)/dy as (n, 4, 4) blocks."""
        g = self.g
        th, om, _, _ = y
        _, f_ant, f_ag, r_ant, r_ag, d_ant, d_ag = self.terms(y, u)
        on_ant, on_ag = (f_ant > 0).astype(float), (f_ag > 0).astype(float)
        # Partial derivatives of the tensions by (theta, rate, f_lc, v_lc).
        a0 = on_ant * (g.k_ant_s * r_ant + g.c_ant_s * d_ant * om)
        a1, a2, a3 = on_ant * g.c_ant_s * r_ant, -on_ant * g.k_ant_s / g.k_lc, on_ant * g.c_ant_s
        b0 = on_ag * (-g.k_ag_s * r_ag - g.c_ag_s * d_ag * om)
        b1 = -on_ag * g.c_ag_s * r_ag
        m0 = r_ag * b0 - r_ant * a0 + d_ag * np.maximum(f_ag, 0.0) - d_ant * np.maximum(f_ant, 0.0)
        m0 = m0 - g.k_joint - self.gravity * np.cos(th)
        m1 = r_ag * b1 - r_ant * a1 - g.c_joint
        i, m = g.inertia_kgm2, g.m_lc
        jac = np.zeros((th.size, 4, 4))
        jac[:, 0, 1] = 1.0
        jac[:, 1] = np.column_stack([m0, m1, -r_ant * a2, -r_ant * a3]) / i
        jac[:, 2, 3] = -g.k_lc
        jac[:, 3] = np.column_stack([-a0, -a1, 1.0 - a2, -g.c_lc - a3]) / m
        return jac


def rhs(geom: ElbowGeometry, y: ArrayLike, u: ArrayLike) -> NDArray[np.float64]:
    """Return dy/dt of the nonlinear equations of motion (slack tendons carry no tension).

    Parameters
    ----------
    geom : ElbowGeometry
    y : array_like
        State (theta, rate, f_lc, v_lc).
    u : array_like
        Delayed actuator commands (x_ant, v_ant, x_ag, v_ag).
    """
    y = np.asarray(y, dtype=float).reshape(4, 1)
    return _Batch(geom).rhs(y, np.asarray(u, dtype=float).reshape(4, 1))[:, 0]


Trajectory = Callable[[float], float]


def _velocity(x_of_t: Trajectory, v_of_t: Trajectory | None) -> Trajectory:
    if v_of_t is not None:
        return v_of_t
    h = VELOCITY_STEP_S
    return lambda t: (x_of_t(t + h) - x_of_t(t - h)) / (2 * h)


def equilibrium_state(geom: ElbowGeometry, x_ant_m: float, x_ag_m: float) -> NDArray[np.float64]:
    """Return the state at rest for fixed actuator positions (both tendons taut).

    Solves the static balance for the angle on the range of motion (widened by 10 deg):
    the load cell's force balance gives ``x_lc`` for each angle, the moment balance the angle.

    Raises
    ------
    ParameterError
        If no equilibrium with taut tendons lies there.
    """
    import scipy.optimize

    k_ser = geom.k_lc * geom.k_ant_s / (geom.k_lc + geom.k_ant_s)  # load cell and tendon in series

    def tensions(th: float) -> tuple[float, float]:
        t_ant = k_ser * (x_ant_m + float(geom.arm_ant.integral(th)))
        t_ag = geom.k_ag_s * (x_ag_m - float(geom.arm_ag.integral(th)))
        return t_ant, t_ag

    def residual(th: float) -> float:
        t_ant, t_ag = tensions(th)
        return float(geom.arm_ag(th) * t_ag - geom.arm_ant(th) * t_ant - geom.passive_moment(th))

    lo, hi = geom.range_rad
    grid = np.linspace(max(lo - math.radians(10), 0.0), min(hi + math.radians(10), math.pi), 60)
    values = [residual(th) for th in grid]
    for a, b, fa, fb in zip(grid[:-1], grid[1:], values[:-1], values[1:], strict=True):
        if fa > 0 >= fb:  # a stable equilibrium: the net moment falls through zero
            th = scipy.optimize.brentq(residual, a, b, xtol=1e-14)
            t_ant, t_ag = tensions(th)
            if t_ant > 0 and t_ag > 0:
                return np.array([th, 0.0, t_ant, 0.0])
    raise ParameterError("no static equilibrium with taut tendons for these actuator positions")


@dataclass(frozen=True)
class Commands:
    """Actuator commands of one simulation: positions [m] (and velocities [m/s]) of time [s].

    Attributes
    ----------
    x_ant, x_ag : callable
        Commanded antagonist and agonist actuator positions [m] (zero as in
        :class:`~sysid_jms.model.elbow.OperatingPoint`).
    v_ant, v_ag : callable or None
        Their velocities [m/s] (for the dampers); None: central differences of the
        positions with step :data:`VELOCITY_STEP_S`.
    """

    x_ant: Trajectory
    x_ag: Trajectory
    v_ant: Trajectory | None = None
    v_ag: Trajectory | None = None

    def at(self, t: float) -> tuple[float, float, float, float]:
        """Return (x_ant, v_ant, x_ag, v_ag) at time ``t``."""
        v_ant, v_ag = _velocity(self.x_ant, self.v_ant), _velocity(self.x_ag, self.v_ag)
        return (self.x_ant(t), v_ant(t), self.x_ag(t), v_ag(t))


def simulate_batch(
    geom: ElbowGeometry,
    t_s: ArrayLike,
    commands: Sequence[Commands] | Callable[[float], NDArray[np.float64]],
    *,
    states0: Sequence[ArrayLike | None] | None = None,
    rtol: float = 1e-8,
    max_step_s: float = np.inf,
) -> list[dict[str, NDArray[Any]]]:
    """Simulate several copies of the elbow together, each with its own commands.

    The copies share the integrator's steps, so differences between them (e.g. with and
    without a test signal) are free of most of the integration error. See :func:`simulate`.
    ``commands`` is one :class:`Commands` per copy, or a function of the (delayed) time
    returning all commands at once as a (4, n) array of (x_ant, v_ant, x_ag, v_ag) rows:
    smooth analytic commands let the integrator take long steps (tabulated ones have a
    kink at every sample, which holds the steps to the tabulation's spacing).
    """
    import scipy.integrate

    t = np.asarray(t_s, dtype=float)
    if t.ndim != 1 or t.size < 2 or not np.all(np.diff(t) > 0):
        raise ParameterError("t_s must be 1-D and increasing, with at least 2 times")
    tau = geom.tau
    if callable(commands):
        stacked = commands

        def inputs(ti: float) -> NDArray[np.float64]:
            return np.asarray(stacked(ti - tau), dtype=float)

        n = inputs(t[0]).shape[1]
    else:
        n = len(commands)
        funcs = [
            (c.x_ant, _velocity(c.x_ant, c.v_ant), c.x_ag, _velocity(c.x_ag, c.v_ag))
            for c in commands
        ]

        def inputs(ti: float) -> NDArray[np.float64]:
            td = ti - tau
            return np.array([[f(td) for f in fs] for fs in funcs]).T  # (4, n)

    if n == 0:
        raise ParameterError("simulate_batch needs at least one set of commands")
    u0 = inputs(t[0])
    starts = list(states0) if states0 is not None else [None] * n
    if len(starts) != n:
        raise ParameterError(f"states0 has {len(starts)} states for {n} sets of commands")
    y0 = np.concatenate(
        [
            equilibrium_state(geom, u0[0, j], u0[2, j]) if s0 is None else np.asarray(s0, float)
            for j, s0 in enumerate(starts)
        ]
    )
    eom = _Batch(geom)

    def fun(ti: float, y: NDArray[np.float64]) -> NDArray[np.float64]:
        return eom.rhs(y.reshape(n, 4).T, inputs(ti)).T.ravel()

    def jac(ti: float, y: NDArray[np.float64]) -> NDArray[np.float64]:
        blocks = eom.jacobian(y.reshape(n, 4).T, inputs(ti))
        out = np.zeros((4 * n, 4 * n))
        for j in range(n):
            out[4 * j : 4 * j + 4, 4 * j : 4 * j + 4] = blocks[j]
        return out

    sol = scipy.integrate.solve_ivp(
        fun,
        (t[0], t[-1]),
        y0,
        method=METHOD,
        t_eval=t,
        jac=jac,
        rtol=rtol,
        atol=np.tile(ATOL, n),
        max_step=max_step_s,
    )
    if not sol.success:
        raise ParameterError(f"elbow simulation failed: {sol.message}")
    u_all = np.array([inputs(ti) for ti in t])  # (m, 4, n)
    out = []
    for j in range(n):
        y = sol.y[4 * j : 4 * j + 4]
        u = u_all[:, :, j].T
        f_m, f_ant, f_ag, *_ = eom.terms(y, u)
        out.append(
            {
                "t_s": t,
                "theta_rad": y[0],
                "rate_rad_s": y[1],
                "tension_measured_n": f_m,
                "tension_ant_n": np.maximum(f_ant, 0.0),
                "tension_ag_n": np.maximum(f_ag, 0.0),
                "slack": (f_ant < 0) | (f_ag < 0),
                "x_ant_m": u[0],
                "x_ag_m": u[2],
                "x_lc_m": u[0] - y[2] / geom.k_lc,
            }
        )
    return out


def simulate(
    geom: ElbowGeometry,
    t_s: ArrayLike,
    x_ant_of_t: Trajectory,
    x_ag_of_t: Trajectory,
    *,
    state0: ArrayLike | None = None,
    v_ant_of_t: Trajectory | None = None,
    v_ag_of_t: Trajectory | None = None,
    rtol: float = 1e-8,
    max_step_s: float = np.inf,
) -> dict[str, NDArray[Any]]:
    """Simulate the nonlinear elbow for given actuator trajectories.

    Each actuator follows its command with the delay ``geom.tau``: the command functions
    are evaluated at ``t - tau`` (so also before ``t_s[0]``; make them constant there for
    a start at rest).

    Parameters
    ----------
    geom : ElbowGeometry
    t_s : array_like
        Increasing output times [s]; the simulation starts at ``t_s[0]``.
    x_ant_of_t, x_ag_of_t : callable
        Commanded antagonist and agonist actuator positions [m] as functions of time [s]
        (zero as in :class:`~sysid_jms.model.elbow.OperatingPoint`).
    state0 : array_like, optional
        Initial state (theta, rate, f_lc, v_lc); default: the equilibrium at rest for the
        actuator positions at ``t_s[0] - tau`` (:func:`equilibrium_state`).
    v_ant_of_t, v_ag_of_t : callable, optional
        The commands' velocities [m/s] (for the dampers); default: central differences of
        the positions with step :data:`VELOCITY_STEP_S`.
    rtol : float, optional
        Relative tolerance of the Radau integrator (absolute ones: :data:`ATOL`).
    max_step_s : float, optional
        Largest integration step [s] (limit it for inputs with sharp features).

    Returns
    -------
    dict of ndarray
        At ``t_s``: ``t_s``, ``theta_rad``, ``rate_rad_s``, ``tension_measured_n`` (the
        antagonist load cell), ``tension_ant_n`` and ``tension_ag_n`` (tendon tensions, 0
        when slack), ``slack`` (bool: a tendon would have had to push), ``x_ant_m`` and
        ``x_ag_m`` (delayed actuator positions), ``x_lc_m``.

    Raises
    ------
    ParameterError
        If the times are not increasing, there is no equilibrium to start from, or the
        integration fails.
    """
    commands = Commands(x_ant_of_t, x_ag_of_t, v_ant_of_t, v_ag_of_t)
    return simulate_batch(
        geom, t_s, [commands], states0=[state0], rtol=rtol, max_step_s=max_step_s
    )[0]


def minimum_jerk(t_s: ArrayLike, start: float, stop: float, duration_s: float) -> tuple[Any, Any]:
    """Return a minimum-jerk move from ``start`` to ``stop`` in ``duration_s`` and its rate.

    ``start + (stop - start) (10 s^3 - 15 s^4 + 6 s^5)``, ``s = t / duration`` clipped to
    [0, 1]: at rest at both ends; the peak rate is 1.875 (stop - start) / duration.
    """
    s = np.clip(np.asarray(t_s, dtype=float) / duration_s, 0.0, 1.0)
    shape = s**3 * (10 - 15 * s + 6 * s**2)
    rate = 30 * s**2 * (1 - s) ** 2 / duration_s
    return start + (stop - start) * shape, (stop - start) * rate


class QuasiStatic:
    """Analytic commands that hold the operating points along a planned angle.

    Calling it at a time gives the actuator positions and velocities
    (:func:`~sysid_jms.model.elbow.hold_positions` along ``angle_of_t``, by the chain
    rule), smooth wherever the plan is: what lets the integrator take long steps.

    Parameters
    ----------
    geom : ElbowGeometry
    pretension_n : float
        Antagonist tension held [N].
    angle_of_t : callable
        ``t -> (theta [rad], rate [rad/s])``, the planned angle.
    """

    def __init__(
        self,
        geom: ElbowGeometry,
        pretension_n: float,
        angle_of_t: Callable[[float], tuple[float, float]],
    ) -> None:
        self.eom = _Batch(geom)
        self.geom = geom
        self.tension = float(pretension_n)
        self.angle_of_t = angle_of_t

    def hold(self, theta: float) -> tuple[float, float, float, float]:
        """Return x_ant, dx_ant/dtheta, x_ag, dx_ag/dtheta [m, m/rad] at ``theta`` [rad]."""
        g, t = self.geom, self.tension
        (ra, dra, pa), (rg, drg, pg) = self.eom.arms
        r_ant, r_ag = _horner(ra, theta), _horner(rg, theta)
        d_ant, d_ag = _horner(dra, theta), _horner(drg, theta)
        gravity = self.eom.gravity
        moment = r_ant * t + g.k_joint * (theta - g.joint_rest_rad) + gravity * math.sin(theta)
        moment_rate = d_ant * t + g.k_joint + gravity * math.cos(theta)
        t_ag = moment / r_ag
        t_ag_rate = (moment_rate * r_ag - moment * d_ag) / r_ag**2
        x_ant = t / g.k_lc + t / g.k_ant_s - _horner(pa, theta)
        x_ag = t_ag / g.k_ag_s + _horner(pg, theta)
        return x_ant, -r_ant, x_ag, t_ag_rate / g.k_ag_s + r_ag

    def __call__(self, t_s: float) -> tuple[float, float, float, float]:
        """Return (x_ant, v_ant, x_ag, v_ag) at time ``t_s``."""
        theta, rate = self.angle_of_t(t_s)
        x_ant, dx_ant, x_ag, dx_ag = self.hold(theta)
        return x_ant, dx_ant * rate, x_ag, dx_ag * rate
