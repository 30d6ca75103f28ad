"""State feedback with integral action on north, east, down and yaw (thesis 4.4.2).

Augmented system (eq. 4.30): x_I' = r - C x with C picking n, e, d, yaw; gains by pole
placement (scipy) on (A_f, B_f). The thesis lists 15 poles for the 16 states
(-1, -1.5, -2, -2.5, -3, three times each); we add a fourth pole at -3, allowed since
rank(B) = 4 permits multiplicity 4. Unlike the thesis, thrusts are saturated and the
integrators frozen while any rotor saturates (conditional-integration anti-windup), and
the total thrust is divided by cos(roll) cos(pitch) (tilt compensation).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy.signal import place_poles

from aeromap.model.linear import N_STATES, controllability_rank, hover_model
from aeromap.model.params import MulticopterParams

THESIS_POLES = (-1, -1, -1, -1.5, -1.5, -1.5, -2, -2, -2, -2.5, -2.5, -2.5, -3, -3, -3)
DEFAULT_POLES = THESIS_POLES + (-3,)


@dataclass(frozen=True)
class Regulator:
    K_state: np.ndarray  # (4, 12)
    K_int: np.ndarray  # (4, 4)
    poles: tuple


def output_matrix() -> np.ndarray:
    """C (4, 12): north, east, down, yaw (eq. 4.29)."""
    C = np.zeros((4, N_STATES))
    C[0, 9], C[1, 10], C[2, 11], C[3, 8] = 1, 1, 1, 1
    return C


def design(params: MulticopterParams, poles=DEFAULT_POLES) -> Regulator:
    """Pole placement for the integral-augmented hover model."""
    A, B = hover_model(params)
    C = output_matrix()
    n, s = N_STATES, C.shape[0]
    A_f = np.block([[A, np.zeros((n, s))], [-C, np.zeros((s, s))]])
    B_f = np.vstack([B, np.zeros((s, B.shape[1]))])
    if len(poles) != n + s:
        raise ValueError(f"{n + s} poles needed for the augmented system, got {len(poles)}")
    if controllability_rank(A_f, B_f) != n + s:
        raise ValueError("the augmented hover model is not controllable")
    with warnings.catch_warnings():  # YT's robustness iterations may stop early; the poles are exact
        warnings.filterwarnings("ignore", message="Convergence was not reached")
        K = place_poles(A_f, B_f, np.asarray(poles, np.float64), method="YT").gain_matrix
    return Regulator(K[:, :n], K[:, n:], tuple(poles))
