"""Wind and disturbance torque (thesis 5.2.2): a mean plus a gusting part held per sample."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Environment:
    wind_mean_ned: tuple = (-5.0, 3.0, 0.0)  # m/s
    wind_var: tuple = (1.0, 1.0, 1.0 / 16.0)  # (m/s)²
    gust_hold_s: float = 0.1  # the thesis's garbled "[0, 1] s" read as 0.1 s
    torque_var: float = 1e-4  # (N m)² per axis
    site_height: float = 150.0  # m above sea level, for air density


def wind_samples(env: Environment, duration: float, rng: np.random.Generator):
    """(wind_ned (k, 3), torque_body (k, 3)) held for ``gust_hold_s`` each."""
    k = int(np.ceil(duration / env.gust_hold_s)) + 2
    wind = np.asarray(env.wind_mean_ned) + rng.normal(size=(k, 3)) * np.sqrt(env.wind_var)
    torque = rng.normal(size=(k, 3)) * np.sqrt(env.torque_var)
    return wind, torque


CALM = Environment(wind_mean_ned=(0.0, 0.0, 0.0), wind_var=(0.0, 0.0, 0.0), torque_var=0.0)
