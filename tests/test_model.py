"""Physics of the multicopter model, its linearization and the regulator."""

import numpy as np
import pytest

from aeromap.frames import quat_to_dcm
from aeromap.model import dynamics, linear, regulator
from aeromap.model.params import BRUS, MulticopterParams
from aeromap.sim import flight, missions
from aeromap.sim.environment import CALM, Environment


def test_hover_equilibrium_holds():
    hover = BRUS.hover_thrusts()
    assert np.allclose(hover, BRUS.mass * BRUS.g / 6)  # equal thrusts balance every torque
    d = np.empty(13)
    dynamics.derivative(dynamics.hover_state(), hover, np.zeros(3), np.zeros(3), dynamics.pack(BRUS, 150.0), d)
    assert np.abs(d).max() < 1e-12


def test_free_rotation_conserves_energy_and_angular_momentum():
    p = MulticopterParams(drag_area=(0.0, 0.0, 0.0))
    packed = dynamics.pack(p, 150.0)
    s = dynamics.hover_state()
    s[10:13] = [1.2, -0.7, 2.0]
    I = p.inertia_matrix

    def invariants(state):
        w = state[10:13]
        L_ned = quat_to_dcm(state[6:10]) @ (I @ w)
        return 0.5 * w @ I @ w, L_ned

    e0, l0 = invariants(s)
    zero_thrust = np.zeros(6)
    for _ in range(10_000):  # 10 s at 1 ms
        s = dynamics.rk4_step(s, 1e-3, zero_thrust, np.zeros(3), np.zeros(3), packed)
    e1, l1 = invariants(s)
    assert e1 == pytest.approx(e0, rel=1e-7)
    assert np.allclose(l1, l0, rtol=1e-7, atol=1e-9)
    assert s[5] == pytest.approx(BRUS.g * 10.0, rel=1e-6) or abs(np.linalg.norm(s[3:6]) - BRUS.g * 10) < 1e-6


def test_drag_opposes_airspeed_and_density_falls_with_height():
    packed = dynamics.pack(BRUS, 150.0)
    s = dynamics.hover_state((0.0, 0.0, 0.0))
    d = np.empty(13)
    f_low, _ = dynamics.derivative(s, np.zeros(6), np.array([-10.0, 0, 0]), np.zeros(3), packed, d)
    s_high = dynamics.hover_state((0.0, 0.0, -2000.0))
    f_high, _ = dynamics.derivative(s_high, np.zeros(6), np.array([-10.0, 0, 0]), np.zeros(3), packed, d)
    # wind from the north-going... blowing towards -north pushes the body towards -x
    assert f_low[0] < 0 and f_high[0] < 0 and abs(f_high[0]) < abs(f_low[0])
    expected = 0.5 * BRUS.rho0 * np.exp(-1e-4 * 150) * BRUS.drag_area[0] * 100 / BRUS.mass
    assert -f_low[0] == pytest.approx(expected, rel=1e-9)


def test_linearization_matches_finite_differences():
    A, B = linear.hover_model(BRUS)
    An, Bn = linear.numeric_jacobians(BRUS)
    assert np.allclose(A, An, atol=1e-6) and np.allclose(B, Bn, atol=1e-6)
    assert A[3, 7] == -BRUS.g and A[4, 6] == BRUS.g  # gravity acts through the attitude columns


def test_regulator_places_the_poles():
    reg = regulator.design(BRUS)
    A, B = linear.hover_model(BRUS)
    C = regulator.output_matrix()
    A_f = np.block([[A, np.zeros((12, 4))], [-C, np.zeros((4, 4))]])
    B_f = np.vstack([B, np.zeros((4, 4))])
    assert linear.controllability_rank(A_f, B_f) == 16
    eig = np.sort(np.linalg.eigvals(A_f - B_f @ np.hstack([reg.K_state, reg.K_int])).real)
    assert np.allclose(eig, np.sort(regulator.DEFAULT_POLES), atol=1e-6)
    with pytest.raises(ValueError):
        regulator.design(BRUS, regulator.THESIS_POLES)  # 15 poles for 16 states


def test_survey_is_flown_within_tolerance_in_wind():
    m = missions.survey()
    truth = flight.fly(m, missions.natural_duration(m), env=Environment(), seed=3)
    err = truth.state[:, 0:3] - truth.pos_ref_ned
    horizontal = np.hypot(err[:, 0], err[:, 1])
    assert np.sqrt(np.mean(horizontal**2)) < 0.6 and horizontal.max() < 2.0
    assert np.abs(err[:, 2]).max() < 0.2
    C = quat_to_dcm(truth.state[:, 6:10])
    tilt = np.degrees(np.arccos(np.clip(C[:, 2, 2], -1, 1)))
    assert tilt.max() < 20.0
    assert not truth.saturated.any()


def test_hover_in_calm_air_is_exact():
    truth = flight.fly(missions.hover(), 10.0, env=CALM)
    assert np.abs(truth.state[:, 0:3] - truth.pos_ref_ned).max() < 1e-9


def test_saturation_with_anti_windup_stays_stable():
    weak = MulticopterParams(thrust_max=11.8)  # 3 % above hover thrust: rotors saturate in gusts
    m = missions.survey(speed=6.0)
    truth = flight.fly(m, 80.0, params=weak, env=Environment(), seed=1)
    assert truth.saturated.any()
    err = truth.state[:, 0:3] - truth.pos_ref_ned
    assert np.isfinite(err).all() and np.abs(err).max() < 10.0
    assert np.abs(err[-2000:]).max() < 3.0  # recovers
