"""Truth of platforms that are not flown by the multicopter model: a path, a speed profile, an attitude.

A path is a list of legs (:class:`Leg`): a straight or an arc of given length, driven
forwards or backwards at a cruise speed, with smooth speed ramps (continuous acceleration)
from and to rest, and a stop after it. The body's attitude comes from the platform:

- ground vehicle: yaw along the direction of travel (reversed when reversing), roll from
  the lateral acceleration (body roll on its springs), no lateral or vertical velocity at
  the body origin: the non-holonomic constraint holds exactly;
- hand-held: the device held at an angle to the walking direction (yaw offset, pitch,
  roll), with the gait's bobbing, sway and wobble while walking, and during each stop held
  still, turned to a new angle, held still again.

Everything is sampled on the simulation grid (1 ms); velocity from the speed profile,
accelerations and angular rates by central differences of smooth signals, positions by
trapezoidal integration of the velocity: the :class:`~aeromap.sim.flight.FlightTruth` the
virtual sensors sample, as for a flown mission.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aeromap import frames


@dataclass(frozen=True)
class Leg:
    length: float  # m along the path
    speed: float  # m/s, > 0
    turn_deg: float = 0.0  # change of the body's heading over the leg (an arc), + to the right
    reverse: bool = False  # driven backwards: the velocity points behind the body
    stop_s: float = 0.0  # at rest after the leg
    ramp_s: float = 2.0  # time to reach the cruise speed from rest (and back)


@dataclass(frozen=True)
class Motion:
    """How the body is held on the path (see the module docstring)."""

    kind: str  # "ground_vehicle" | "handheld"
    yaw_offset_deg: float = 0.0  # body yaw minus the direction of travel
    pitch_deg: float = 0.0
    roll_deg: float = 0.0
    height_m: float = 0.0  # body origin above the ground (positive up)
    stop_turn_deg: float = 0.0  # hand-held: the device turned by this much during each stop
    gait_hz: float = 1.9  # hand-held: steps per second


def leg_time(leg: Leg) -> float:
    v, ramp = _cruise(leg)
    return ramp + (leg.length - v * ramp) / v + ramp


def _cruise(leg: Leg) -> tuple[float, float]:
    """(cruise speed, ramp time): a leg too short for its cruise speed keeps its ramps and goes slower."""
    v = min(leg.speed, leg.length / leg.ramp_s)
    return v, leg.ramp_s


def path_duration(legs, hold_s: float) -> float:
    return hold_s + sum(leg_time(g) + g.stop_s for g in legs)


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _speed_profile(t, legs, hold_s):
    """Per time: speed along the path (m/s, signed: negative reversing), curvature (rad/m), leg index, at rest."""
    speed = np.zeros(len(t))
    curvature = np.zeros(len(t))
    moving = np.zeros(len(t), bool)
    start = hold_s
    for g in legs:
        dur = leg_time(g)
        v, ramp = _cruise(g)
        sel = (t >= start) & (t < start + dur)
        tau = t[sel] - start
        up, down = _smoothstep(tau / ramp), _smoothstep((dur - tau) / ramp)
        speed[sel] = v * np.minimum(up, down) * (-1.0 if g.reverse else 1.0)
        curvature[sel] = np.radians(g.turn_deg) / g.length
        moving[sel] = True
        start += dur + g.stop_s
    return speed, curvature, moving


def kinematic_state(motion: Motion, legs, hold_s: float, t: np.ndarray, course0_deg: float = 0.0):
    """(pos_ned, vel_ned, roll, pitch, yaw) at times ``t`` (s from the start)."""
    dt = float(t[1] - t[0])
    speed, curvature, _ = _speed_profile(t, legs, hold_s)
    rate = np.abs(speed) * curvature
    heading = np.radians(course0_deg) + np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * dt)])
    vel = np.zeros((len(t), 3))
    vel[:, 0] = speed * np.cos(heading)  # reversing: speed < 0, the velocity points behind the body
    vel[:, 1] = speed * np.sin(heading)
    course = heading
    yaw = heading + np.radians(motion.yaw_offset_deg)
    roll = np.full(len(t), np.radians(motion.roll_deg))
    pitch = np.full(len(t), np.radians(motion.pitch_deg))
    down = np.full(len(t), -motion.height_m)
    if motion.kind == "ground_vehicle":
        lateral = speed * rate  # centripetal acceleration, + to the right of the body
        roll = roll + 0.03 * lateral / 9.81
    elif motion.kind == "handheld":
        walking = np.abs(speed) / max(max(g.speed for g in legs), 1e-9)
        phase = 2 * np.pi * np.cumsum(motion.gait_hz * walking) * dt
        down = down + 0.02 * walking * np.sin(phase)
        yaw = yaw + np.radians(2.0) * walking * np.sin(0.5 * phase)
        pitch = pitch + np.radians(1.5) * walking * np.sin(phase + 0.6)
        roll = roll + np.radians(1.0) * walking * np.sin(0.5 * phase + 1.1)
        sway = 0.015 * walking * np.sin(0.5 * phase)
        vel[:, 0] += np.gradient(-sway * np.sin(course), dt)
        vel[:, 1] += np.gradient(sway * np.cos(course), dt)
        yaw = yaw + _stop_turns(motion, legs, hold_s, t)
    else:
        raise ValueError(f"kinematic motion {motion.kind!r}: ground_vehicle or handheld")
    vel[:, 2] = np.gradient(down, dt)
    pos = np.concatenate([[np.zeros(3)], np.cumsum(0.5 * (vel[1:] + vel[:-1]) * dt, axis=0)])
    pos[:, 2] += down[0]
    return pos, vel, roll, pitch, np.unwrap(yaw)


def _stop_turns(motion: Motion, legs, hold_s, t):
    """Hand-held: during each stop, still for 1 s, turned smoothly by ``stop_turn_deg`` over 2 s, still again."""
    out = np.zeros(len(t))
    start = hold_s
    for g in legs:
        start += leg_time(g)
        if g.stop_s >= 4.0 and motion.stop_turn_deg:
            out += np.radians(motion.stop_turn_deg) * _smoothstep((t - start - 1.0) / 2.0)
        start += g.stop_s
    return out


def truth_arrays(pos, vel, roll, pitch, yaw, dt: float, g: float):
    """The 13-state truth (pos NED, velocity body, quaternion, angular rate body), specific force and
    angular acceleration (body) of a kinematic trajectory."""
    C = frames.euler_to_dcm(roll, pitch, yaw)
    Ct = np.swapaxes(C, 1, 2)
    accel = np.gradient(vel, dt, axis=0)
    droll, dpitch, dyaw = (np.gradient(a, dt) for a in (roll, pitch, yaw))
    sr, cr, sp, cp = np.sin(roll), np.cos(roll), np.sin(pitch), np.cos(pitch)
    omega = np.stack([droll - dyaw * sp, dpitch * cr + dyaw * cp * sr, -dpitch * sr + dyaw * cp * cr], 1)
    alpha = np.gradient(omega, dt, axis=0)
    f_body = np.einsum("nij,nj->ni", Ct, accel - np.array([0.0, 0.0, g]))
    state = np.empty((len(pos), 13))
    state[:, 0:3] = pos
    state[:, 3:6] = np.einsum("nij,nj->ni", Ct, vel)
    state[:, 6:10] = frames.euler_to_quat(roll, pitch, yaw)
    state[:, 10:13] = omega
    return state, f_body, alpha
