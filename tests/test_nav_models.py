"""The INS's models, each against a case whose answer is known: pseudo-measurements where the data
say so, the GNSS error model (white + Gauss-Markov), noise found from the data per channel."""

import numpy as np

from aeromap.nav import ins
from aeromap.nav.config import InsConfig
from aeromap.nav.states import GYRO_BIAS, VEL, initial_covariance
from aeromap.nav.strapdown import OMEGA_IE, gravity

LAT, LON, H = np.radians(47.0), np.radians(8.0), 400.0


def _static(seconds, imu_rate=100.0, gnss_rate=5.0, gnss_sd=2.0, seed=0):
    """An IMU at rest (level, facing north) and GNSS epochs of white noise about its position."""
    rng = np.random.default_rng(seed)
    n, m = int(seconds * imu_rate), int(seconds * gnss_rate)
    t = 1.3e9 + np.arange(n) / imu_rate
    w_ie = OMEGA_IE * np.array([np.cos(LAT), 0.0, -np.sin(LAT)])
    gyro = w_ie + rng.normal(0, 1e-3, (n, 3))
    accel = np.array([0.0, 0.0, -gravity(LAT, H)]) + rng.normal(0, 1e-2, (n, 3))
    tg = t[0] + (np.arange(m) + 0.5) / gnss_rate
    scale = np.array([1 / 6.37e6, 1 / (6.39e6 * np.cos(LAT)), 1.0])
    llh = np.array([LAT, LON, H]) + rng.normal(0, gnss_sd, (m, 3)) * scale
    var = np.full((m, 3), gnss_sd ** 2)
    gnss = ins.GnssArrays(tg, llh, var, var, np.ones(m), np.ones(m, bool), np.full((m, 3), np.nan),
                          np.full((m, 3), 1.0))
    return t, gyro, accel, gnss


def _start(P=None):
    P = initial_covariance(2.0, 0.3, np.radians(2), np.radians(5), 1e-3, 0.05, 0.0, 0.0) if P is None else P
    return ins.InsInit(0, np.array([LAT, LON, H]), np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3), 0.0, 0.0, P, {})


def test_rest_updates_happen_where_the_data_show_rest_and_nowhere_else():
    """Given 60 s of an IMU at rest and GNSS of 2 m noise, when the rest mask says so, then the
    zero-velocity update holds the velocity sd under 1 cm/s and the zero-rate update learns the gyro
    bias; when the mask says moving, the velocity is only as good as the GNSS makes it (an old bug
    applied the rest updates only at nodes where a reset happened)."""
    t, gyro, accel, gnss = _static(60.0)
    kcfg = InsConfig(gyro_arw=1e-4, accel_vrw=1e-3).kernel(0, 0.01)
    sd = {}
    for still in (True, False):
        imu = ins.ImuArrays(t, gyro, accel, np.full(len(t), still), np.zeros((0, 3)))
        fp = ins.ForwardPass(kcfg, imu, gnss, _start(), np.zeros(len(gnss.t), np.int64), keep_nodes=False)
        fp.advance()
        P = fp.state.P
        sd[still] = (np.sqrt(P[VEL, VEL]), np.sqrt(P[GYRO_BIAS + 2, GYRO_BIAS + 2]))
    assert sd[True][0] < 0.01 and sd[False][0] > 0.03
    assert sd[True][1] < 0.2 * sd[False][1]
