"""The nonlinear elbow against independent oracles: its own equations, the paper's model, statics.

The oracle of the linearisation is the test's own nonlinear equations of motion (written
here from the physics, with numpy's Polynomial for the moment arms), differentiated by
central differences; the paper's eqs. (1)-(2) are written out here as matrices.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.optimize

from sysid_jms.exceptions import ParameterError
from sysid_jms.model import (
    ElbowGeometry,
    draw_geometry,
    frequency_response,
    ideal_alpha_physical,
    linearise,
    operating_point,
    preset,
    reference_geometry,
)
from sysid_jms.model.elbow_check import (
    Motion,
    best_fixed_alpha,
    ideal_schedule,
    motion_disturbances,
)
from sysid_jms.model.elbow_sim import simulate_batch


class Elbow:
    """The test's own nonlinear elbow: state (theta, rate, x_lc, v_lc), inputs (x, v) of each."""

    def __init__(self, g: ElbowGeometry) -> None:
        self.g = g
        P = np.polynomial.Polynomial
        self.r_ant, self.r_ag = P(g.arm_ant.coefficients_m), P(g.arm_ag.coefficients_m)
        ref = g.arm_ant.reference_rad
        self.p_ant = self.r_ant.integ(lbnd=ref)  # path excursions from the reference angle
        self.p_ag = self.r_ag.integ(lbnd=ref)

    def tensions(self, y, u):
        g = self.g
        th, om, x_lc, v_lc = y
        x_ant, v_ant, x_ag, v_ag = u
        f_m = g.k_lc * (x_ant - x_lc) + g.c_lc * (v_ant - v_lc)
        f_ant = g.k_ant_s * (x_lc + self.p_ant(th)) + g.c_ant_s * (v_lc + self.r_ant(th) * om)
        f_ag = g.k_ag_s * (x_ag - self.p_ag(th)) + g.c_ag_s * (v_ag - self.r_ag(th) * om)
        return f_m, f_ant, f_ag

    def f(self, y, u):
        g = self.g
        th, om, _, _ = y
        f_m, f_ant, f_ag = self.tensions(y, u)
        gravity = g.forearm_mass_kg * g.gravity_mps2 * g.com_m * math.sin(th)
        moment = (
            self.r_ag(th) * f_ag
            - self.r_ant(th) * f_ant
            - g.k_joint * (th - g.joint_rest_rad)
            - g.c_joint * om
            - gravity
        )
        return np.array([om, moment / g.inertia_kgm2, y[3], (f_m - f_ant) / g.m_lc])

    def statics(self, x_ant, x_ag, theta_guess):
        """Solve the static balance for fixed actuator positions: the angle, by bisection."""
        g = self.g

        def x_lc(th):  # the load cell's balance, k_lc (x_ant - x_lc) = k_ant (x_lc + p_ant)
            return (g.k_lc * x_ant - g.k_ant_s * self.p_ant(th)) / (g.k_lc + g.k_ant_s)

        def moment(th):
            y = np.array([th, 0.0, x_lc(th), 0.0])
            return self.f(y, np.array([x_ant, 0.0, x_ag, 0.0]))[1]

        return scipy.optimize.brentq(moment, theta_guess - 0.2, theta_guess + 0.2, xtol=1e-15)


def paper_matrices(p, alpha_model=None):
    """Paper eqs. (1)-(2) as x' = A x + B u, x = (x_el, v_el, x_lc, v_lc), u = (x, v) inputs."""
    a = np.zeros((4, 4))
    b = np.zeros((4, 4))  # inputs (x_ant, v_ant, x_AG, v_AG)
    a[0, 1] = a[2, 3] = 1.0
    # m_el x_el'' = -K_ant (x_lc + x_el) - K_th x_el + K_ag (x_AG - x_el)
    a[1] = np.array([-p.k_ant - p.k_theta - p.k_ag, -p.c_ant - p.c_el - p.c_ag, -p.k_ant, -p.c_ant])
    b[1, 2:] = [p.k_ag, p.c_ag]
    a[1] /= p.m_el
    b[1] /= p.m_el
    # m_lc x_lc'' = K_lc (x_ant - x_lc) - K_ant (x_lc + x_el)
    a[3] = np.array([-p.k_ant, -p.c_ant, -p.k_lc - p.k_ant, -p.c_lc - p.c_ant]) / p.m_lc
    b[3, :2] = np.array([p.k_lc, p.c_lc]) / p.m_lc
    return a, b


def test_reference_geometry_at_90_deg_is_the_damped_preset():
    params, op = linearise(reference_geometry(), 90.0, 40.0)
    want = preset("damped").to_dict()
    for name, value in params.to_dict().items():
        assert value == pytest.approx(want[name], rel=1e-12, abs=1e-15), name
    assert op.tension_ant_n == 40.0 and op.tension_ag_n > 0


@pytest.mark.parametrize("angle", [35.0, 75.0, 112.0])
def test_linearise_equals_the_finite_difference_jacobian_of_the_nonlinear_equations(angle):
    geom = draw_geometry(np.random.default_rng(int(angle)))
    model = Elbow(geom)
    params, op = linearise(geom, angle, 40.0)
    y0 = np.array([op.theta_rad, 0.0, op.x_lc_m, 0.0])
    u0 = np.array([op.x_ant_m, 0.0, op.x_ag_m, 0.0])
    # The operating point is an equilibrium of the test's equations, with the tensions claimed.
    acc = model.f(y0, u0)
    assert abs(acc[1]) * geom.inertia_kgm2 < 1e-9 and abs(acc[3]) * geom.m_lc < 1e-6
    f_m, f_ant, f_ag = model.tensions(y0, u0)
    assert (f_m, f_ant, f_ag) == pytest.approx((40.0, 40.0, op.tension_ag_n), rel=1e-9)
    steps_y = np.array([1e-6, 1e-4, 1e-9, 1e-6])
    steps_u = np.array([1e-9, 1e-6, 1e-9, 1e-6])
    jac_y = np.column_stack(
        [
            (model.f(y0 + h * e, u0) - model.f(y0 - h * e, u0)) / (2 * h)
            for h, e in zip(steps_y, np.eye(4), strict=True)
        ]
    )
    jac_u = np.column_stack(
        [
            (model.f(y0, u0 + h * e) - model.f(y0, u0 - h * e)) / (2 * h)
            for h, e in zip(steps_u, np.eye(4), strict=True)
        ]
    )
    # To the paper's coordinates: x_el = r_ant* d theta, x_AG = d x_ag / rho.
    t = np.diag([op.r_ant_m, op.r_ant_m, 1.0, 1.0])
    a_fd = t @ jac_y @ np.linalg.inv(t)
    b_fd = t @ jac_u @ np.diag([1.0, 1.0, op.rho, op.rho])
    a, b = paper_matrices(params)
    for got, want in ((a_fd, a), (b_fd, b)):
        scale = np.maximum(np.abs(want).max(axis=1, keepdims=True), 1.0)  # per row
        np.testing.assert_allclose(got / scale, want / scale, atol=1e-6)


def test_ideal_physical_alpha_leaves_the_nonlinear_statics_still():
    """Static balance of the test's own equations after an antagonist pull of 0.5 mm."""
    geom = draw_geometry(np.random.default_rng(7))
    model = Elbow(geom)
    for angle in (40.0, 90.0, 115.0):
        op = operating_point(geom, angle, 40.0)
        guess = op.theta_rad
        assert model.statics(op.x_ant_m, op.x_ag_m, guess) == pytest.approx(guess, abs=1e-10)
        pull = 5e-4
        moved = {}
        for name, alpha in (("dedicated", 0.0), ("ideal", ideal_alpha_physical(geom, angle, 40.0))):
            moved[name] = model.statics(op.x_ant_m + pull, op.x_ag_m + alpha * pull, guess)
        dedicated = moved["dedicated"] - op.theta_rad
        assert abs(dedicated) > 1e-3  # the pull does move the joint under dedicated control
        # second order in the pull remains: |d theta| ~ (pull / r)^2 ~ 1e-3 of the first order
        assert abs(moved["ideal"] - op.theta_rad) < 5e-3 * abs(dedicated)


def test_linear_frf_matches_the_nonlinear_response_to_a_small_sine():
    """At 60 deg the nonlinear elbow's fundamental equals the linearisation's FRF.

    The joint damping is raised (c_joint x 20) so the start's transient dies within the
    first 0.3 s. The test sine's displacement (1 - cos) has a mean of amp / omega, which
    moves the operating point by up to ~1e-3 rad at 4 Hz; k_theta changes by ~3 per rad
    there, so the position response may differ by a few 1e-3 at the lowest frequency and
    the tension by a few 1e-4: tolerances 4e-3 and 1e-3, 5 to 50 times the misfit of a
    wrong coordinate (rho or r_ant off by 1 %, which changes the FRF by ~1e-2).
    """
    geom = reference_geometry()
    geom = geom.replace(c_joint=20 * geom.c_joint)
    params, op = linearise(geom, 60.0, 40.0)
    alpha_phys = 1.2
    freqs = np.array([4.0, 60.0])
    w = 2 * np.pi * freqs
    amp = 1e-3

    def commands(t):
        on = t > 0
        x = np.where(on, amp / w * (1 - np.cos(w * t)), 0.0)
        v = np.where(on, amp * np.sin(w * t), 0.0)
        return np.array([op.x_ant_m + x, v, op.x_ag_m + alpha_phys * x, alpha_phys * v])

    t = np.arange(0.0, 0.55, 1 / 4000)
    y0 = [op.theta_rad, 0.0, 40.0, 0.0]
    runs = simulate_batch(geom, t, commands, states0=[y0] * 2, rtol=1e-6)
    truth = frequency_response(params, freqs, alpha=alpha_phys / op.rho)
    for k, run in enumerate(runs):
        sel = t >= 0.3
        ts = t[sel]
        basis = np.column_stack([np.sin(w[k] * ts), np.cos(w[k] * ts), np.ones_like(ts), ts])

        def fundamental(y, basis=basis, sel=sel):
            c = np.linalg.lstsq(basis, y[sel], rcond=None)[0]
            return (c[0] + 1j * c[1]) / amp  # y = Im(H amp e^{jwt})

        h_t = fundamental(run["tension_measured_n"])
        h_x = fundamental(op.r_ant_m * (run["theta_rad"] - op.theta_rad))
        assert abs(h_t / truth.tension[k] - 1) < 1e-3, freqs[k]
        assert abs(h_x / truth.position[k] - 1) < 4e-3, freqs[k]


def test_drawn_geometries_stay_valid_over_the_range_of_motion():
    rng = np.random.default_rng(2024)
    ref = reference_geometry()
    rhos = []
    for _ in range(25):
        geom = draw_geometry(rng)
        assert 0.85 - 1e-12 <= geom.arm_ag.coefficients_m[0] / ref.arm_ag.coefficients_m[0] <= 1.15
        assert 0.85 <= geom.k_joint / ref.k_joint <= 1.15
        for angle in np.linspace(*geom.range_deg, 15):
            params, op = linearise(geom, angle, 40.0)
            assert params.k_theta > 0 and op.tension_ag_n > 0
        rhos.append(linearise(geom, 90.0, 40.0)[1].rho)
    assert np.std(rhos) > 0.05  # the draws do differ


def test_bad_geometry_and_operating_points_are_refused():
    ref = reference_geometry()
    with pytest.raises(ParameterError, match="k_ag_s"):
        ref.replace(k_ag_s=-1.0)
    with pytest.raises(ParameterError, match="range of motion"):
        operating_point(ref, 150.0, 40.0)
    with pytest.raises(ParameterError, match="slack"):  # the joint spring pulls harder
        operating_point(ref.replace(joint_rest_rad=math.radians(60)), 20.0, 40.0)


def test_motion_disturbance_with_the_ideal_gain_at_a_constant_angle_is_near_zero():
    """Held at 90 deg, the ideal gain cancels the test signal's effect but for a few percent."""
    geom = reference_geometry()
    motion = Motion(
        start_deg=90.0,
        stop_deg=90.0,
        duration_s=0.1,
        hold_s=0.1,
        test_frequencies_hz=(5.0,),
        sample_rate_hz=500.0,
    )
    ideal = ideal_alpha_physical(geom, 90.0, 40.0)
    dedicated, at_ideal = motion_disturbances(geom, [0.0, ideal], motion)
    assert dedicated.rms_deg > 0.05
    # what remains: the dampers' and the load cell's dynamic coupling (~2 % at 5 Hz)
    assert at_ideal.rms_deg < 0.06 * dedicated.rms_deg
    assert at_ideal.tension_rms_n > 0.5  # the test signal does work the tension


def test_best_fixed_alpha_lies_between_the_ideal_gains_at_the_ends_and_beats_them():
    geom = reference_geometry()
    motion = Motion(
        start_deg=75.0,
        stop_deg=110.0,
        duration_s=0.25,
        hold_s=0.05,
        test_frequencies_hz=(5.0,),
        sample_rate_hz=500.0,
    )
    ends = sorted(ideal_alpha_physical(geom, a, 40.0) for a in (75.0, 110.0))
    alpha, record = best_fixed_alpha(geom, motion)
    assert ends[0] < alpha < ends[1]
    low, high, schedule = motion_disturbances(geom, [*ends, ideal_schedule(geom)], motion)
    assert record.rms_deg < min(low.rms_deg, high.rms_deg)
    assert schedule.rms_deg < record.rms_deg  # the true schedule beats any fixed gain
