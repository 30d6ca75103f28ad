"""Fly a mission: the regulated nonlinear model integrated with fixed-step RK4 (compiled).

The result is the truth every virtual sensor samples: body-origin state at every step,
specific force and angular acceleration (for the IMU), rotor thrusts and saturation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from aeromap.model import dynamics
from aeromap.model.params import MulticopterParams
from aeromap.model.regulator import Regulator, design
from aeromap.sim.environment import Environment, wind_samples
from aeromap.sim.missions import Mission, reference


@dataclass
class FlightTruth:
    """Truth at every simulation step: ``t`` (s from start), ``state`` (n, 13) in the
    :mod:`aeromap.model.dynamics` layout, ``specific_force_body`` and ``angular_accel_body``
    (n, 3), ``thrusts`` (n, rotors), ``saturated`` (n,), ``wind_ned`` (n, 3)."""

    t: np.ndarray
    state: np.ndarray
    specific_force_body: np.ndarray
    angular_accel_body: np.ndarray
    thrusts: np.ndarray
    saturated: np.ndarray
    wind_ned: np.ndarray
    pos_ref_ned: np.ndarray

    @property
    def dt(self) -> float:
        return float(self.t[1] - self.t[0])


@nb.njit(cache=True)
def _euler_of(C):
    return np.arctan2(C[2, 1], C[2, 2]), -np.arcsin(min(1.0, max(-1.0, C[2, 0]))), np.arctan2(C[1, 0], C[0, 0])


@nb.njit(cache=True)
def _fly(s0, dt, n, p, K_s, K_I, mix_pinv, tmin, tmax, pos_ref, vel_ref, yaw_ref, wind, torque, hold,
         o_state, o_f, o_alpha, o_thrust, o_sat, o_wind):
    s = s0.copy()
    x_int = np.zeros(4)
    m, g = p[0], p[1]
    x12 = np.zeros(12)
    scratch = np.empty(dynamics.STATE_SIZE)
    for k in range(n):
        C = dynamics.quat_dcm(s[6:10])
        roll, pitch, yaw = _euler_of(C)
        cy, sy = np.cos(yaw_ref[k]), np.sin(yaw_ref[k])
        e0, e1, e2 = s[0] - pos_ref[k, 0], s[1] - pos_ref[k, 1], s[2] - pos_ref[k, 2]
        v_ref_b = C.T @ vel_ref[k]
        yaw_err = (yaw - yaw_ref[k] + np.pi) % (2 * np.pi) - np.pi
        x12[0:3] = s[10:13]
        x12[3:6] = s[3:6] - v_ref_b
        x12[6], x12[7], x12[8] = roll, pitch, yaw_err
        x12[9] = cy * e0 + sy * e1
        x12[10] = -sy * e0 + cy * e1
        x12[11] = e2
        u = -(K_s @ x12) - (K_I @ x_int)
        tilt = max(np.cos(roll) * np.cos(pitch), 0.5)
        virt = np.array([(m * g + u[0]) / tilt, u[1], u[2], u[3]])
        thr = mix_pinv @ virt
        sat = False
        for i in range(len(thr)):
            if thr[i] < tmin:
                thr[i] = tmin
                sat = True
            elif thr[i] > tmax:
                thr[i] = tmax
                sat = True
        if not sat:  # x_I' = r - y; frozen while a rotor saturates (anti-windup)
            x_int[0] -= dt * x12[9]
            x_int[1] -= dt * x12[10]
            x_int[2] -= dt * x12[11]
            x_int[3] -= dt * yaw_err
        w = wind[k // hold]
        tq = torque[k // hold]
        f, alpha = dynamics.derivative(s, thr, w, tq, p, scratch)
        o_state[k] = s
        o_f[k] = f
        o_alpha[k] = alpha
        o_thrust[k] = thr
        o_sat[k] = sat
        o_wind[k] = w
        s = dynamics.rk4_step(s, dt, thr, w, tq, p)


def fly(mission: Mission, duration: float, *, params: MulticopterParams | None = None,
        env: Environment | None = None, regulator: Regulator | None = None, dt: float = 1e-3,
        seed: int = 0) -> FlightTruth:
    """Simulate ``duration`` s of ``mission`` at step ``dt`` (s)."""
    params = params or MulticopterParams()
    env = env or Environment()
    rng = np.random.default_rng(seed)
    n = int(round(duration / dt)) + 1
    t = np.arange(n) * dt
    if mission.motion is not None:
        return _kinematic(mission, t, params)
    pos_ref, vel_ref, yaw_ref = reference(mission, t)
    if mission.motors_off:
        return _on_ground(t, pos_ref, yaw_ref, params, rng)
    regulator = regulator or design(params)
    wind, torque = wind_samples(env, duration + 1.0, rng)
    hold = max(1, int(round(env.gust_hold_s / dt)))
    s0 = dynamics.hover_state(pos_ref[0], yaw_ref[0])
    n_rot = len(params.rotor_xy)
    out = dict(o_state=np.empty((n, 13)), o_f=np.empty((n, 3)), o_alpha=np.empty((n, 3)),
               o_thrust=np.empty((n, n_rot)), o_sat=np.empty(n, np.bool_), o_wind=np.empty((n, 3)))
    _fly(s0, dt, n, dynamics.pack(params, env.site_height), np.ascontiguousarray(regulator.K_state),
         np.ascontiguousarray(regulator.K_int),
         np.linalg.pinv(params.mixer()), params.thrust_min, params.thrust_max, pos_ref, vel_ref, yaw_ref,
         wind, torque, hold, *out.values())
    return FlightTruth(t, out["o_state"], out["o_f"], out["o_alpha"], out["o_thrust"], out["o_sat"],
                       out["o_wind"], pos_ref)


def _on_ground(t, pos_ref, yaw_ref, params: MulticopterParams, rng) -> FlightTruth:
    """Motors off, resting on the ground with a small fixed tilt: the IMU feels only gravity."""
    from aeromap.frames import euler_to_dcm, euler_to_quat

    n = len(t)
    roll, pitch = rng.normal(0, np.radians(1.0), 2)
    state = np.zeros((n, 13))
    state[:, 0:3] = pos_ref[0]
    state[:, 6:10] = euler_to_quat(roll, pitch, yaw_ref[0])
    C = euler_to_dcm(roll, pitch, yaw_ref[0])
    f = np.tile(C.T @ np.array([0.0, 0.0, -params.g]), (n, 1))
    zeros = np.zeros((n, 3))
    return FlightTruth(t, state, f, zeros, np.zeros((n, len(params.rotor_xy))), np.zeros(n, bool), zeros, pos_ref)


def _kinematic(mission: Mission, t, params: MulticopterParams) -> FlightTruth:
    """A platform that follows its path exactly (:mod:`aeromap.sim.kinematic`)."""
    from aeromap.sim.kinematic import kinematic_state, truth_arrays

    pos, vel, roll, pitch, yaw = kinematic_state(mission.motion, mission.legs, mission.hold_s, t)
    state, f_body, alpha = truth_arrays(pos, vel, roll, pitch, yaw, float(t[1] - t[0]), params.g)
    n = len(t)
    zeros = np.zeros((n, 3))
    return FlightTruth(t, state, f_body, alpha, np.zeros((n, len(params.rotor_xy))), np.zeros(n, bool), zeros, pos)
