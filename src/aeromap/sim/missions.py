"""Missions: reference trajectories (NED position, velocity, yaw) at the simulation rate.

Each leg between waypoints is flown with a trapezoidal speed profile (accelerate,
cruise, decelerate to a stop), so a survey's corners are turned from rest, as a survey
autopilot does. Missions start in hover at the first waypoint; the circuit closes with a
leg back to it, so a flight longer than one circuit repeats it without a jump. The heading
is held for the whole mission, or given per waypoint (``waypoint_yaw``) and turned along
each leg in proportion to the distance flown.

Platforms other than the multicopter (a hand-held walk, a ground vehicle) are not flown
by the model: their missions carry a path and a way of holding the body on it
(:mod:`aeromap.sim.kinematic`), and their truth follows it exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from aeromap.errors import ConfigError
from aeromap.sim.kinematic import Leg, Motion, path_duration


@dataclass(frozen=True)
class Mission:
    name: str
    waypoints_ned: np.ndarray  # (k, 3) m
    yaw: float  # rad, held for the whole mission
    speed: float = 5.0  # m/s
    accel: float = 1.0  # m/s²
    hold_s: float = 2.0  # hover before the first leg and after the last
    motors_off: bool = False
    platform: str = "multicopter"  # the rig's platform kind it simulates
    legs: tuple = ()  # kinematic platforms: the path (:class:`aeromap.sim.kinematic.Leg`)
    motion: Motion | None = None  # kinematic platforms: how the body is held on it
    waypoint_yaw: tuple | None = None  # rad, one per waypoint (None: ``yaw`` throughout)


def survey(width: float = 60.0, length: float = 80.0, spacing: float = 15.0, altitude: float = 30.0,
           speed: float = 5.0, yaw_deg: float = 0.0) -> Mission:
    """Lawnmower pattern at constant heading, lines along north (thesis fig. 5.7)."""
    east = np.arange(0.0, width + 1e-9, spacing) - width / 2
    pts = []
    for i, e in enumerate(east):
        n0, n1 = (-length / 2, length / 2) if i % 2 == 0 else (length / 2, -length / 2)
        pts += [(n0, e, -altitude), (n1, e, -altitude)]
    return Mission("survey", np.asarray(pts), np.radians(yaw_deg), speed)


def cross_survey(width: float = 60.0, length: float = 80.0, spacing: float = 20.0, altitudes=(30.0, 45.0),
                 speed: float = 5.0) -> Mission:
    """Boresight calibration flight: a lawnmower of lines along north at heading 0 (every other
    line flown backwards, so the along-track direction of motion alternates in the body frame),
    then a cross pass of lines along east at heading 90 deg at a second height. Cross headings
    turn the boresight's along-track effects into across-track ones and the two heights separate
    the lever arm from the angles (docs/calibration.md)."""
    pts, yaw = [], []
    for i, e in enumerate(np.arange(0.0, width + 1e-9, spacing) - width / 2):
        n0, n1 = (-length / 2, length / 2) if i % 2 == 0 else (length / 2, -length / 2)
        pts += [(n0, e, -altitudes[0]), (n1, e, -altitudes[0])]
        yaw += [0.0, 0.0]
    for i, n in enumerate(np.arange(0.0, width + 1e-9, spacing) - width / 2):
        e0, e1 = (-length / 2, length / 2) if i % 2 == 0 else (length / 2, -length / 2)
        pts += [(n, e0, -altitudes[-1]), (n, e1, -altitudes[-1])]
        yaw += [np.pi / 2, np.pi / 2]
    return Mission("cross-survey", np.asarray(pts), 0.0, speed, waypoint_yaw=tuple(yaw))


def hover(altitude: float = 30.0) -> Mission:
    return Mission("hover", np.array([[0.0, 0.0, -altitude]]), 0.0)


def static() -> Mission:
    """On the ground, motors off (noise identification, thesis 5.3.2)."""
    return Mission("static", np.array([[0.0, 0.0, 0.0]]), 0.0, motors_off=True)


def from_file(path) -> Mission:
    """Waypoints from a CSV (columns n, e, d in m and optionally the heading yaw_deg there; optional
    header; ``# yaw_deg=..``, ``# speed=..`` comments)."""
    path = Path(path)
    yaw, speed, rows = 0.0, 5.0, []
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file; expected waypoint lines 'n,e,d' (m, NED)") from None
    for line in text.splitlines():
        line = line.strip()
        if not line:
            continue
        if line.startswith("#"):
            for key, value in (kv.split("=", 1) for kv in line[1:].replace(" ", "").split(",") if "=" in kv):
                if key not in ("yaw_deg", "speed"):
                    continue
                try:
                    number = float(value)
                except ValueError:
                    raise ConfigError(f"{path}: '# {key}={value}' is not a number") from None
                if key == "yaw_deg":
                    yaw = np.radians(number)
                else:
                    speed = number
            continue
        try:
            rows.append([float(v) for v in line.replace(";", ",").split(",")[:4]])
        except ValueError:
            if rows:
                raise ConfigError(f"{path}: waypoint line {line!r} is not numbers n,e,d[,yaw_deg]") from None
    if (not rows or any(len(r) not in (3, 4) for r in rows) or len({len(r) for r in rows}) > 1
            or not np.isfinite(rows).all()):
        raise ConfigError(f"{path}: expected waypoint lines 'n,e,d' (m, NED) or 'n,e,d,yaw_deg', all alike, "
                          "finite numbers")
    if not (np.isfinite(speed) and speed > 0 and np.isfinite(yaw)):
        raise ConfigError(f"{path}: '# speed={speed:g}' or the yaw is not allowed; allowed: speed > 0 m/s, a finite yaw")
    wp = np.asarray(rows)
    per_waypoint = tuple(np.radians(wp[:, 3]).tolist()) if wp.shape[1] == 4 else None
    return Mission(path.stem, wp[:, :3], yaw, speed, waypoint_yaw=per_waypoint)


def by_name(name: str) -> Mission:
    if name in KINEMATIC_MISSIONS:
        return KINEMATIC_MISSIONS[name]()
    if name == "survey":
        return survey()
    if name == "cross-survey":
        return cross_survey()
    if name == "hover":
        return hover()
    if name == "static":
        return static()
    if Path(name).is_file():
        return from_file(name)
    raise ConfigError(f"--mission {name!r}: allowed: survey, cross-survey, hover, static, "
                      f"{', '.join(KINEMATIC_MISSIONS)} or a waypoint file")


def circuit(m: Mission) -> np.ndarray:
    """The waypoints flown, closed back to the first one."""
    wp = np.asarray(m.waypoints_ned, np.float64)
    return np.vstack([wp, wp[:1]]) if len(wp) > 1 else wp


def circuit_yaw(m: Mission) -> np.ndarray:
    """The heading at each waypoint of :func:`circuit` (rad, unwrapped so each leg turns the short way)."""
    yaw = np.full(len(m.waypoints_ned), m.yaw) if m.waypoint_yaw is None else np.asarray(m.waypoint_yaw, np.float64)
    if len(yaw) != len(m.waypoints_ned):
        raise ConfigError(f"mission {m.name}: {len(yaw)} headings for {len(m.waypoints_ned)} waypoints")
    yaw = np.append(yaw, yaw[:1]) if len(yaw) > 1 else yaw
    return np.unwrap(yaw)


def natural_duration(m: Mission) -> float:
    """Time to fly the circuit once, holds included (s)."""
    if m.motion is not None:
        return path_duration(m.legs, m.hold_s) + m.hold_s
    wp = circuit(m)
    return 2 * m.hold_s + sum(_leg_time(np.linalg.norm(b - a), m.speed, m.accel) for a, b in zip(wp[:-1], wp[1:]))


def _leg_time(length: float, v: float, a: float) -> float:
    if length <= v * v / a:
        return 2 * np.sqrt(length / a)
    return length / v + v / a


def _leg_profile(t, length, v, a):
    """Distance along a leg and speed at times t from the leg start."""
    if length <= v * v / a:
        v = np.sqrt(length * a)
    ta = v / a
    total = _leg_time(length, v, a) if length > v * v / a else 2 * ta
    t = np.clip(t, 0, total)
    s = np.where(t < ta, 0.5 * a * t**2,
                 np.where(t < total - ta, 0.5 * a * ta**2 + v * (t - ta),
                          length - 0.5 * a * (total - t) ** 2))
    sp = np.where(t < ta, a * t, np.where(t < total - ta, v, a * (total - t)))
    return s, sp


def reference(m: Mission, t: np.ndarray):
    """(pos_ned (n, 3), vel_ned (n, 3), yaw (n,)) at times t (s from the mission start); the pattern repeats."""
    t = np.asarray(t, np.float64)
    wp = circuit(m)
    wp_yaw = circuit_yaw(m)
    pos = np.repeat(wp[:1], len(t), axis=0).astype(np.float64)
    vel = np.zeros((len(t), 3))
    yaw = np.full(len(t), wp_yaw[0])
    if len(wp) > 1:
        period = natural_duration(m)
        tau = np.mod(t, period) - m.hold_s
        last_leg_end = period - 2 * m.hold_s
        start = 0.0
        for k, (a, b) in enumerate(zip(wp[:-1], wp[1:])):
            length = float(np.linalg.norm(b - a))
            dur = _leg_time(length, m.speed, m.accel)
            sel = tau >= start
            s, sp = _leg_profile(tau[sel] - start, length, m.speed, m.accel)
            u = (b - a) / max(length, 1e-9)
            pos[sel] = a + s[:, None] * u
            vel[sel] = sp[:, None] * u
            yaw[sel] = wp_yaw[k] + (wp_yaw[k + 1] - wp_yaw[k]) * (s / length if length > 0 else 1.0)
            start += dur
        pos[tau >= last_leg_end] = wp[-1]
        vel[tau >= last_leg_end] = 0.0
        yaw[tau >= last_leg_end] = wp_yaw[-1]
    return pos, vel, yaw


# --------------------------------------------------------------------------- platforms that point elsewhere


def crab_survey() -> Mission:
    """The survey flown with the heading 90° off its lines: every line flown sideways (crab)."""
    return replace(survey(yaw_deg=90.0), name="crab")


def walk() -> Mission:
    """A hand-held device carried at walking pace (1.2 m/s) round three sides of a rectangle,
    held 40° off the walking direction and tilted (pitch −25°, roll 5°), stopping at each
    corner, where it is turned by 30° and held still."""
    legs = (Leg(25.0, 1.2, stop_s=6.0, ramp_s=3.0), Leg(np.pi, 1.0, turn_deg=90.0, ramp_s=2.0),
            Leg(12.0, 1.2, stop_s=6.0, ramp_s=3.0), Leg(np.pi, 1.0, turn_deg=90.0, ramp_s=2.0),
            Leg(25.0, 1.2, stop_s=6.0, ramp_s=3.0))
    return Mission("walk", np.zeros((1, 3)), 0.0, hold_s=8.0, platform="handheld", legs=legs,
                   motion=Motion("handheld", yaw_offset_deg=40.0, pitch_deg=-25.0, roll_deg=5.0, height_m=1.2,
                                 stop_turn_deg=30.0))


def vehicle() -> Mission:
    """A car: parked, off along a road with a left turn, a stop, 15 m reversing with a turn of the
    wheel (a parking manoeuvre), a stop, then away to the right and along a straight."""
    legs = (Leg(40.0, 8.0, ramp_s=4.0), Leg(10 * np.pi, 6.0, turn_deg=-90.0, ramp_s=2.0),
            Leg(30.0, 8.0, stop_s=3.0, ramp_s=3.0), Leg(15.0, 2.0, turn_deg=-20.0, reverse=True, stop_s=3.0),
            Leg(7.5 * np.pi, 6.0, turn_deg=90.0, ramp_s=2.0), Leg(60.0, 10.0, stop_s=5.0, ramp_s=4.0))
    return Mission("vehicle", np.zeros((1, 3)), 0.0, hold_s=10.0, platform="ground_vehicle", legs=legs,
                   motion=Motion("ground_vehicle", height_m=0.5))


KINEMATIC_MISSIONS = {"crab": crab_survey, "walk": walk, "vehicle": vehicle}
