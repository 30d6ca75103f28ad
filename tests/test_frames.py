import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from aeromap import frames as fr


def test_geodetic_to_ecef_known_points():
    assert np.allclose(fr.geodetic_to_ecef(0.0, 0.0, 0.0), [fr.WGS84_A, 0, 0])
    b = fr.WGS84_A * (1 - fr.WGS84_F)
    assert np.allclose(fr.geodetic_to_ecef(np.pi / 2, 0.0, 10.0), [0, 0, b + 10], atol=1e-6)
    assert np.allclose(fr.geodetic_to_ecef(0.0, np.pi / 2, 0.0), [0, fr.WGS84_A, 0], atol=1e-6)


@given(st.floats(-1.5, 1.5), st.floats(-3.1, 3.1), st.floats(-500, 9000))
def test_geodetic_ecef_round_trip(lat, lon, h):
    lat2, lon2, h2 = fr.ecef_to_geodetic(fr.geodetic_to_ecef(lat, lon, h))
    assert lat2 == pytest.approx(lat, abs=1e-10) and h2 == pytest.approx(h, abs=1e-4)
    assert fr.wrap_angle(lon2 - lon) == pytest.approx(0, abs=1e-10)


def test_ned_axes():
    lat0, lon0, h0 = np.radians(50.0), np.radians(14.0), 300.0
    north = fr.geodetic_to_ned(lat0 + 1e-6, lon0, h0, lat0, lon0, h0)
    east = fr.geodetic_to_ned(lat0, lon0 + 1e-6, h0, lat0, lon0, h0)
    up = fr.geodetic_to_ned(lat0, lon0, h0 + 5, lat0, lon0, h0)
    assert north[0] > 6 and abs(north[1]) < 1e-6
    assert east[1] > 4 and abs(east[0]) < 1e-5  # a parallel bends north of the tangent plane
    assert np.allclose(up, [0, 0, -5], atol=1e-6)
    p = np.array([[10.0, -20.0, 3.0]])
    assert np.allclose(fr.geodetic_to_ned(*fr.ned_to_geodetic(p, lat0, lon0, h0), lat0, lon0, h0), p, atol=1e-6)


angles = st.tuples(st.floats(-3.1, 3.1), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1))


@given(angles)
def test_euler_dcm_matches_scipy_and_round_trips(rpy):
    roll, pitch, yaw = rpy
    C = fr.euler_to_dcm(roll, pitch, yaw)
    assert np.allclose(C, Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix(), atol=1e-12)
    assert np.allclose(fr.quat_to_dcm(fr.euler_to_quat(roll, pitch, yaw)), C, atol=1e-12)
    r2, p2, y2 = fr.dcm_to_euler(C)
    assert np.allclose(fr.euler_to_dcm(r2, p2, y2), C, atol=1e-9)
    q = fr.dcm_to_quat(C)
    assert np.allclose(fr.quat_to_dcm(q), C, atol=1e-9)


@given(angles, angles)
def test_quaternion_product_composes_rotations(a, b):
    qa, qb = fr.euler_to_quat(*a), fr.euler_to_quat(*b)
    assert np.allclose(fr.quat_to_dcm(fr.quat_multiply(qa, qb)),
                       fr.quat_to_dcm(qa) @ fr.quat_to_dcm(qb), atol=1e-12)
    assert np.allclose(fr.quat_multiply(qa, fr.quat_conjugate(qa)), [1, 0, 0, 0], atol=1e-12)


def test_rotvec_to_quat_small_and_large():
    assert np.allclose(fr.rotvec_to_quat(np.zeros(3)), [1, 0, 0, 0])
    v = np.array([0.3, -0.2, 0.9])
    assert np.allclose(fr.quat_to_dcm(fr.rotvec_to_quat(v)), Rotation.from_rotvec(v).as_matrix(), atol=1e-12)


def test_yaw_90_maps_body_forward_to_east():
    assert np.allclose(fr.euler_to_dcm(0.0, 0.0, np.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
