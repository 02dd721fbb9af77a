"""The simulated nonlinear elbow as a rig (kind ``"sim-elbow"``): moves between angles, holds.

At each held angle the rig measures the moment arms by tendon excursion (Kuxhaus et al.
2009, the paper's ref. [4]) and plays the stepped sine exactly like
:class:`~sysid_jms.acquisition.SimulatedRig`, on the elbow's exact linearisation at that
angle (the sweep's amplitude is small: tests/test_sim_elbow.py bounds that error against
the nonlinear simulation). Moves between angles are minimum-jerk, quasi-static at the
protocol's pretension, and simulated with the nonlinear model before they are made: a
move that would break a limit on any sample is refused. See docs/elbow.md.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..exceptions import ParameterError, StepRefused
from ..excitation import StepSequence
from ..model import Parameters
from ..model.elbow import (
    REFERENCE_ANGLE_DEG,
    ElbowGeometry,
    OperatingPoint,
    hold_positions,
    linearise,
    reference_geometry,
)
from ..model.elbow_sim import QuasiStatic, minimum_jerk, simulate_batch, state_of
from .base import DwellCallback, Recording, Rig
from .sim import SensorModel, SimulatedRig, _Plan

__all__ = ["AngleHold", "ExcursionSensors", "SimElbowRig"]


@dataclass(frozen=True)
class ExcursionSensors:
    """Sensors of the tendon-excursion measurement of the moment arms, and its motion.

    Attributes
    ----------
    angle_noise_rad : float
        White noise of the joint angle sensor, standard deviation [rad] (0.01 deg).
    excursion_noise_m : float
        White noise of each actuator's position (its encoder), standard deviation [m].
    amplitude_rad : float
        Half range of the slow rotation about the held angle [rad] (2 deg).
    n_samples : int
        Samples of the rotation (one sinusoidal period).
    duration_s : float
        Duration of the rotation [s].
    """

    angle_noise_rad: float = math.radians(0.01)
    excursion_noise_m: float = 1e-6
    amplitude_rad: float = math.radians(2.0)
    n_samples: int = 400
    duration_s: float = 4.0

    def __post_init__(self) -> None:
        for name in ("angle_noise_rad", "excursion_noise_m"):
            if not getattr(self, name) >= 0:
                raise ParameterError(f"ExcursionSensors.{name} must be >= 0")
        if not (0 < self.amplitude_rad <= math.radians(10) and self.duration_s > 0):
            raise ParameterError("ExcursionSensors: amplitude_rad must be in (0, 10 deg]")
        if not (isinstance(self.n_samples, int) and self.n_samples >= 10):
            raise ParameterError("ExcursionSensors.n_samples must be an integer >= 10")


@dataclass(frozen=True)
class AngleHold:
    """The angle a :class:`SimElbowRig` holds, with the moment arms it measured there.

    Attributes
    ----------
    angle_deg : float
        Held joint angle [deg] (the target; the elbow settles there to within
        ``settled_error_deg``).
    r_ant_m, r_ag_m : float
        Moment arms measured by tendon excursion [m].
    r_ant_sigma_m, r_ag_sigma_m : float
        Their standard errors from the least-squares fit [m].
    rho : float
        r_ag / r_ant as measured.
    rho_sigma : float
        Standard error of rho (first-order propagation, the two fits independent).
    move_duration_s : float
        Duration of the move that reached the angle [s] (0: the rig started there).
    settled_error_deg : float
        Simulated angle at the end of the move minus the target [deg].
    move_tension_min_n, move_tension_max_n : float
        Lowest and highest measured (antagonist) tension during the move [N] (NaN: none).
    move_agonist_min_n, move_agonist_max_n : float
        Lowest and highest agonist tension during the move [N] (NaN: none).
    """

    angle_deg: float
    r_ant_m: float
    r_ag_m: float
    r_ant_sigma_m: float
    r_ag_sigma_m: float
    rho: float
    rho_sigma: float
    move_duration_s: float = 0.0
    settled_error_deg: float = 0.0
    move_tension_min_n: float = math.nan
    move_tension_max_n: float = math.nan
    move_agonist_min_n: float = math.nan
    move_agonist_max_n: float = math.nan

    def to_dict(self) -> dict[str, float]:
        """Return the hold as plain numbers, by field name (a Recording's ``hold``)."""
        return {k: float(v) for k, v in dataclasses.asdict(self).items()}


class _AtAngle(SimulatedRig):
    """A SimulatedRig of the linearised elbow whose model sees the paper's alpha_phys / rho."""

    def __init__(self, specimen: Parameters, rho: float, agonist_n: float, **kwargs: Any) -> None:
        super().__init__(specimen=specimen, **kwargs)
        self.rho = rho
        self.agonist_n = agonist_n

    def _model_alpha(self, sequence: StepSequence) -> float:
        return sequence.alpha / self.rho  # the model's agonist input is x_ag / rho

    def _measure(self, plan: _Plan, sequence: StepSequence, *args: Any, **kwargs: Any) -> Any:
        # The agonist's slack is judged on its own static tension, not the antagonist's.
        shifted = _AgonistOffset(plan, self.agonist_n - sequence.protocol.pretension_n)
        return super()._measure(shifted, sequence, *args, **kwargs)  # type: ignore[arg-type]


class _AgonistOffset:
    """A plan whose agonist tension output is shifted (what SensorModel.read checks for slack)."""

    def __init__(self, plan: _Plan, offset_n: float) -> None:
        self.plan = plan
        self.offset_n = offset_n
        self.segments = plan.segments

    def outputs(self, times_s: NDArray[np.float64]) -> NDArray[np.float64]:
        out = self.plan.outputs(times_s)
        out[3] += self.offset_n
        return out


class SimElbowRig(Rig):
    """The simulated nonlinear elbow: holds an angle, moves safely between angles.

    Parameters
    ----------
    geometry : ElbowGeometry, optional
        The elbow's true (hidden) geometry; default the reference geometry.
    seed : int, optional
        Seed of the sensor noise (each step and each hold from its own stream).
    speed : float or None, optional
        Play steps at most this many times real time (moves are not paced).
    sensors : SensorModel, optional
        Load-cell and position sensors of the steps (as :class:`SimulatedRig`).
    excursion : ExcursionSensors, optional
        The moment-arm measurement.

    Attributes
    ----------
    holds : dict of int to AngleHold
        The hold under which each step played was recorded, by step index.
    hold : AngleHold or None
        The current hold.
    agonist_tension_n : ndarray or None
        The agonist's true tension [N] on each sample of the last step played, as the
        guard checked it against ``max_agonist_tension_n`` (not a recorded channel).
    agonist_step : int or None
        The step ``agonist_tension_n`` belongs to.
    """

    kind = "sim-elbow"
    extends = True
    moves = True

    def __init__(
        self,
        geometry: ElbowGeometry | None = None,
        *,
        seed: int = 0,
        speed: float | None = None,
        sensors: SensorModel | None = None,
        excursion: ExcursionSensors | None = None,
    ) -> None:
        self.geometry = geometry if geometry is not None else reference_geometry()
        if not (isinstance(seed, int) and seed >= 0):
            raise ParameterError(f"seed must be a whole number >= 0, got {seed!r}")
        if speed is not None and not speed > 0:
            raise ParameterError(f"speed must be > 0, got {speed!r}")
        self.seed = seed
        self.speed = speed
        self.sensors = sensors or SensorModel()
        self.excursion = excursion or ExcursionSensors()
        self.hold: AngleHold | None = None
        self.holds: dict[int, AngleHold] = {}
        self._op: OperatingPoint | None = None
        self._rigs: dict[float, _AtAngle] = {}
        self._moves = 0
        self.agonist_tension_n: NDArray[np.float64] | None = None
        self.agonist_step: int | None = None

    def describe(self) -> dict[str, Any]:
        """Return the rig, its true geometry and sensors (plain JSON)."""
        return {
            "kind": self.kind,
            "geometry": self.geometry.to_dict(),
            "sensors": {
                k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(self.sensors).items()
            },
            "excursion": dataclasses.asdict(self.excursion),
            "seed": self.seed,
            "holds": {str(k): v.to_dict() for k, v in sorted(self.holds.items())},
        }

    # -- angles ------------------------------------------------------------------------------

    def start(self, sequence: StepSequence) -> None:
        """Hold the sweep's first angle (or the reference angle) and measure its moment arms."""
        if self.hold is None:
            self._arrive(sequence, _first_angle(sequence), move=None)

    def operating_point(
        self, sequence: StepSequence, angle_deg: float, *, step: int = 0
    ) -> OperatingPoint:
        """Return the true operating point at an angle under the protocol, or refuse.

        Raises
        ------
        StepRefused
            If the angle cannot be held within the protocol's limits: outside the range
            of motion, a slack agonist or one below the slack margin, an agonist tension
            above ``max_agonist_tension_n``, or unstable.
        """
        limits = sequence.protocol.limits
        pretension = sequence.protocol.pretension_n
        try:
            _, op = linearise(self.geometry, angle_deg, pretension)
        except ParameterError as exc:
            raise StepRefused(f"cannot hold {angle_deg:g} deg: {exc}", step) from None
        if op.tension_ag_n < limits.min_tension_n:
            raise StepRefused(
                f"cannot hold {angle_deg:g} deg: agonist tension {op.tension_ag_n:.3g} N "
                f"would be below the slack margin {limits.min_tension_n:g} N",
                step,
            )
        if not op.tension_ag_n <= limits.agonist_max_n:
            raise StepRefused(
                f"cannot hold {angle_deg:g} deg: agonist tension {op.tension_ag_n:.4g} N "
                f"would be above max_agonist_tension_n {limits.agonist_max_n:g} N",
                step,
            )
        return op

    def move_to(self, angle_deg: float, sequence: StepSequence, *, step: int = 0) -> AngleHold:
        """Move safely from the held angle to ``angle_deg``, hold it, measure the moment arms.

        The move is minimum-jerk in the angle, the actuators following the quasi-static
        path at the protocol's pretension, slow enough that each actuator's commanded
        velocity stays below half the protocol's ``max_velocity_mps``. It is simulated
        with the nonlinear model first (and settles for 0.5 s); it is made only if the
        measured tension stays within ``[min_tension_n, max_tension_n]`` and the agonist's
        within ``[min_tension_n, max_agonist_tension_n]`` on every sample.

        Raises
        ------
        StepRefused
            If the target or the move would break a limit; the rig stays where it was.
        """
        if self.hold is None:
            self.start(sequence)
        assert self._op is not None
        angle_deg = float(angle_deg)
        if math.isclose(angle_deg, self._op.angle_deg, abs_tol=1e-9):
            assert self.hold is not None
            return self.hold
        target = self.operating_point(sequence, angle_deg, step=step)
        move = self._simulate_move(sequence, self._op, target, step)
        return self._arrive(sequence, angle_deg, move=move)

    def _simulate_move(
        self, sequence: StepSequence, start: OperatingPoint, target: OperatingPoint, step: int
    ) -> dict[str, Any]:
        proto = sequence.protocol
        limits = proto.limits
        geom = self.geometry
        grid = np.linspace(start.theta_rad, target.theta_rad, 201)
        for th in grid:  # every angle on the way must be holdable
            self.operating_point(sequence, math.degrees(th), step=step)
        _, dxa, _, dxg = hold_positions(geom, grid, proto.pretension_n)
        slope = float(max(np.abs(dxa).max(), np.abs(dxg).max()))  # [m/rad]
        span = abs(target.theta_rad - start.theta_rad)
        duration = max(0.5, 1.875 * span * slope / (0.5 * limits.max_velocity_mps))
        settle = 0.5
        t_plan = np.linspace(0.0, duration, 401)
        th, om = minimum_jerk(t_plan, start.theta_rad, target.theta_rad, duration)
        _, dxa, _, dxg = hold_positions(geom, th, proto.pretension_n)

        def angle_of_t(ti: float) -> tuple[float, float]:
            a, rate = minimum_jerk(ti, start.theta_rad, target.theta_rad, duration)
            return float(a), float(rate)

        commands = QuasiStatic(geom, proto.pretension_n, angle_of_t)
        fs = min(proto.sample_rate_hz, 2000.0)
        t = np.arange(0.0, duration + settle, 1.0 / fs)
        run = simulate_batch(
            geom,
            t,
            lambda ti: np.array(commands(ti)).reshape(4, 1),
            states0=[state_of(start)],
            rtol=1e-5,
        )[0]
        f_m, f_ag = run["tension_measured_n"], run["tension_ag_n"]
        where = f"moving {start.angle_deg:g} -> {target.angle_deg:g} deg"
        if np.any(run["slack"]) or f_ag.min() < limits.min_tension_n:
            raise StepRefused(f"{where}: agonist tension would fall to {f_ag.min():.3g} N", step)
        if not f_ag.max() <= limits.agonist_max_n:
            raise StepRefused(
                f"{where}: agonist tension would rise to {f_ag.max():.4g} N, above "
                f"max_agonist_tension_n {limits.agonist_max_n:g} N",
                step,
            )
        if f_m.min() < limits.min_tension_n or f_m.max() > limits.max_tension_n:
            raise StepRefused(
                f"{where}: measured tension would leave {limits.min_tension_n:g}-"
                f"{limits.max_tension_n:g} N ({f_m.min():.3g}-{f_m.max():.3g} N)",
                step,
            )
        peak = max(float(np.abs(dxa * om).max()), float(np.abs(dxg * om).max()))
        if peak > limits.max_velocity_mps:  # not reached by construction; checked all the same
            raise StepRefused(f"{where}: actuator velocity {peak:.3g} m/s above the limit", step)
        run["duration_s"] = duration
        return run

    def _arrive(
        self, sequence: StepSequence, angle_deg: float, move: dict[str, Any] | None
    ) -> AngleHold:
        op = self.operating_point(sequence, angle_deg)
        r_ant, s_ant, r_ag, s_ag = self._measure_arms(op, sequence.protocol.pretension_n)
        rho = r_ag / r_ant
        rho_sigma = rho * math.hypot(s_ant / r_ant, s_ag / r_ag)
        extra: dict[str, Any] = {}
        if move is not None:
            extra = {
                "move_duration_s": float(move["duration_s"]),
                "settled_error_deg": math.degrees(float(move["theta_rad"][-1]) - op.theta_rad),
                "move_tension_min_n": float(move["tension_measured_n"].min()),
                "move_tension_max_n": float(move["tension_measured_n"].max()),
                "move_agonist_min_n": float(move["tension_ag_n"].min()),
                "move_agonist_max_n": float(move["tension_ag_n"].max()),
            }
        self.hold = AngleHold(angle_deg, r_ant, r_ag, s_ant, s_ag, rho, rho_sigma, **extra)
        self._op = op
        self._moves += 1
        return self.hold

    def _measure_arms(self, op: OperatingPoint, pretension_n: float) -> tuple[float, ...]:
        """Tendon excursion: a slow +-2 deg rotation at constant tensions, least squares.

        An external fixture rotates the forearm while each tendon's tension is held, so
        each actuator's excursion is its tendon path's: slope -r_ant and +r_ag against the
        joint angle sensor. Returns r_ant, its sigma, r_ag, its sigma [m].
        """
        ex = self.excursion
        rng = np.random.default_rng([self.seed, 1 << 20, self._moves])
        phase = 2 * np.pi * np.arange(ex.n_samples) / ex.n_samples
        theta = op.theta_rad + ex.amplitude_rad * np.sin(phase)
        geom = self.geometry
        measured = theta + ex.angle_noise_rad * rng.standard_normal(theta.size)
        d = measured - op.theta_rad
        # A cubic in the angle absorbs the arms' change over the rotation. The angle sensor's
        # noise (known) would bias an ordinary fit (errors in the regressor): the moments
        # of the angle are replaced by their unbiased estimates from the measured one
        # (corrected least squares, the Hermite polynomials t_k of d with E[t_k(w)] = d^k).
        t = _hermite_moments(d, ex.angle_noise_rad)  # (7, n): t_0 .. t_6
        gram = np.array([[t[j + k].mean() for k in range(4)] for j in range(4)])
        basis = np.column_stack([np.ones_like(d), d, d**2, d**3])
        out: list[float] = []
        for path, sign in ((geom.arm_ant.integral, -1.0), (geom.arm_ag.integral, 1.0)):
            x = sign * path(theta) + ex.excursion_noise_m * rng.standard_normal(theta.size)
            coef = np.linalg.solve(gram, t[:4] @ x / d.size)
            resid = x - basis @ coef
            s2 = float(resid @ resid) / (d.size - 4)
            cov = s2 * np.linalg.inv(basis.T @ basis)
            out += [abs(float(coef[1])), math.sqrt(cov[1, 1])]
        return tuple(out)

    # -- steps -------------------------------------------------------------------------------

    def _rig_at(self, sequence: StepSequence) -> _AtAngle:
        assert self._op is not None
        key = self._op.angle_deg
        if key not in self._rigs:
            params, op = linearise(self.geometry, key, sequence.protocol.pretension_n)
            self._rigs[key] = _AtAngle(
                params,
                op.rho,
                op.tension_ag_n,
                sensors=self.sensors,
                seed=self.seed,
                speed=self.speed,
            )
        return self._rigs[key]

    def play(
        self, sequence: StepSequence, index: int, *, dwell: DwellCallback | None = None
    ) -> Recording:
        """Play step ``index`` at its angle (moving there first if needed), as SimulatedRig does.

        A step without an ``angle_deg`` (a single-angle protocol) plays at the held angle.
        The position channel is the joint angle sensor scaled to the antagonist path by the
        measured moment arm, ``r_ant_hat (theta - theta*)``. The Recording carries the
        hold (:attr:`Recording.hold`, the archive's ``hold_*`` attributes), and so does
        what an adaptive dwell's callback sees; :attr:`holds` keeps it by step.

        Raises
        ------
        StepRefused
            If the step's angle cannot be reached safely (nothing of the step is played).
        """
        angle = getattr(sequence.steps[index], "angle_deg", None)
        if self.hold is None:
            self.start(sequence)
        assert self._op is not None and self.hold is not None
        if angle is not None and not math.isclose(angle, self._op.angle_deg, abs_tol=1e-9):
            self.move_to(angle, sequence, step=index)
        rig = self._rig_at(sequence)
        hold = self.hold
        scale = hold.r_ant_m / self._op.r_ant_m  # the sensor reads r_ant_hat * d theta
        record = hold.to_dict()

        def sensed(rec: Recording) -> Recording:
            return dataclasses.replace(rec, position_m=rec.position_m * scale, hold=record)

        inner = None if dwell is None else (lambda step, rec: dwell(step, sensed(rec)))
        rec = rig.play(sequence, index, dwell=inner)
        self.agonist_tension_n, self.agonist_step = rig.agonist_tension_n, index
        self.holds[index] = hold
        return sensed(rec)


def _first_angle(sequence: StepSequence) -> float:
    """Return the first step's ``angle_deg``, else the protocol's first, else the reference."""
    angle = getattr(sequence.steps[0], "angle_deg", None)
    if angle is None:
        angles = getattr(sequence.protocol, "angles_deg", None)
        angle = angles[0] if angles else REFERENCE_ANGLE_DEG
    return float(angle)


def _hermite_moments(w: NDArray[np.float64], sigma: float) -> NDArray[np.float64]:
    """Return t_k(w), k = 0..6: unbiased for d^k when w = d + N(0, sigma^2) noise."""
    v = sigma**2
    return np.array(
        [
            np.ones_like(w),
            w,
            w**2 - v,
            w**3 - 3 * v * w,
            w**4 - 6 * v * w**2 + 3 * v**2,
            w**5 - 10 * v * w**3 + 15 * v**2 * w,
            w**6 - 15 * v * w**4 + 45 * v**2 * w**2 - 15 * v**3,
        ]
    )
