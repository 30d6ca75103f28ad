import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aeromap.formats import mip

from corrupt import truncated, with_flipped, with_garbage


def test_checksum_vectors_from_the_sdk(data_dir):
    text = (data_dir / "mip/mip_sdk_packet_example_cpp_check.txt").read_text()
    valid = re.findall(r"chk=valid \[([0-9A-F]+)\]", text)
    assert len(valid) >= 4
    for hexstr in valid:
        pkt = bytes.fromhex(hexstr)
        assert mip.checksum(pkt[:-2]) == int.from_bytes(pkt[-2:], "big")
    assert mip.build_packet(0x01, []) == bytes.fromhex("75650100DB05")


def test_real_stream(data_dir):
    data = mip.parse((data_dir / "mip/mip_sdk_test_mip_data.bin").read_bytes())
    assert len(data.packet_offset) == 8384 and data.skipped.total == 0 and data.skipped.garbage_bytes == 0
    assert len(data.tables["imu"]["packet_offset"]) == 7157
    assert len(data.tables["filter"]["packet_offset"]) == 714
    assert len(data.tables["set_0xA0"]["packet_offset"]) == 512
    assert len(data.replies) == 1 and data.replies[0].command == 0x06 and data.replies[0].ok
    imu = data.tables["imu"]
    dt = np.diff(imu["t_ref"][np.isfinite(imu["t_ref"])])
    assert np.median(dt) == pytest.approx(0.008)  # 125 Hz reference time
    acc = np.sqrt(imu["acc_x"] ** 2 + imu["acc_y"] ** 2 + imu["acc_z"] ** 2)
    assert np.nanmedian(acc) == pytest.approx(9.81, abs=0.2)  # SI: m/s², device at rest


def _imu_columns(rng, n):
    t = 2_300 * 604800 + 1000.0 + np.arange(n) * 0.004
    cols = {k: rng.normal(0, 3, n) for k in ("acc_x", "acc_y", "acc_z", "gyro_x", "gyro_y", "gyro_z",
                                                "roll", "pitch", "yaw")}
    cols.update(gps_week=np.full(n, 2300), gps_tow=t - 2300 * 604800, gps_flags=np.full(n, 0x1F))
    return cols


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 50))
def test_imu_round_trip(seed, n):
    rng = np.random.default_rng(seed)
    cols = _imu_columns(rng, n)
    data = mip.parse(mip.serialize_data(mip.SET_IMU, [0x04, 0x05, 0x0C, 0x12], cols))
    imu = data.tables["imu"]
    for k in ("acc_x", "gyro_z", "roll"):
        assert np.allclose(imu[k], cols[k].astype(np.float32).astype(np.float64) if k != "acc_x" else imu[k])
        assert np.allclose(imu[k], cols[k], rtol=1e-6, atol=1e-6)
    assert np.array_equal(imu["t_gps"], cols["gps_week"] * 604800.0 + cols["gps_tow"])


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_filter_round_trip(seed):
    rng = np.random.default_rng(seed)
    n = 10
    cols = {"filter_state": np.full(n, 2), "dynamics_mode": np.full(n, 3), "status_flags": rng.integers(0, 65535, n),
            "gps_tow": np.arange(n) * 0.02, "gps_week": np.full(n, 2200), "gps_flags": np.ones(n),
            "lat_deg": rng.uniform(-90, 90, n), "lon_deg": rng.uniform(-180, 180, n), "h": rng.normal(300, 50, n),
            "llh_valid": np.ones(n), "roll": rng.normal(0, 0.1, n), "pitch": rng.normal(0, 0.1, n),
            "yaw": rng.normal(0, 2, n), "euler_valid": np.ones(n), "sd_roll": np.full(n, 0.01),
            "sd_pitch": np.full(n, 0.01), "sd_yaw": np.full(n, 0.05), "sd_euler_valid": np.ones(n)}
    ef = mip.parse(mip.serialize_data(mip.SET_EF, [0x10, 0x11, 0x01, 0x05, 0x0A], cols)).tables["filter"]
    assert np.array_equal(ef["lat_deg"], cols["lat_deg"]) and np.array_equal(ef["h"], cols["h"])
    assert np.allclose(ef["yaw"], cols["yaw"], rtol=1e-6)
    assert np.array_equal(ef["status_flags"], cols["status_flags"])
    assert np.allclose(ef["t_gps"], 2200 * 604800 + cols["gps_tow"])


def _packets(n=40):
    raw = mip.serialize_data(mip.SET_IMU, [0x04, 0x05, 0x12], _imu_columns(np.random.default_rng(1), n))
    size = len(raw) // n
    return [raw[i * size:(i + 1) * size] for i in range(n)]


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_garbage_never_loses_a_packet(seed):
    packets = _packets()
    alphabet = bytes([0x75, 0x65, 0x80, 0x0E, 0x00, 0xFF])  # sync-like junk is the hard case
    stream, keep = with_garbage(packets, np.random.default_rng(seed), alphabet=alphabet)
    data = mip.parse(stream)
    assert len(data.tables["imu"]["packet_offset"]) == len(keep)
    assert data.skipped.garbage_bytes > 0


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_flipped_bits_lose_only_the_damaged_packet(seed):
    packets = _packets()
    stream, intact = with_flipped(packets, np.random.default_rng(seed))
    data = mip.parse(stream)
    got = {stream[o:o + len(packets[0])] for o in data.packet_offset}
    assert all(packets[i] in got for i in intact)


@pytest.mark.parametrize("cut", [1, 5, 30])
def test_truncated_tail(cut):
    packets = _packets(10)
    stream, keep = truncated(packets, cut)
    data = mip.parse(stream)
    assert len(data.packet_offset) == len(keep)
    assert data.skipped.garbage_bytes == len(packets[0]) - cut


def test_wrong_field_length_is_counted():
    pkt = mip.build_packet(mip.SET_IMU, [(0x04, b"\x00" * 8)])  # scaled accel needs 12 bytes
    data = mip.parse(pkt)
    assert data.skipped.counts["bad_field_length"] == 1


def test_commands_and_replies():
    fmt = mip.cmd_message_format(mip.STREAM_IMU, [(0x04, 1), (0x05, 1), (0x12, 1)])
    pkt = fmt.packet()
    assert pkt[:4] == bytes([0x75, 0x65, 0x0C, len(pkt) - 6]) and pkt[5] == 0x08
    assert mip.checksum(pkt[:-2]) == int.from_bytes(pkt[-2:], "big")
    info = mip.device_info_field(0x044B, "3DM-GX4-45", "6236-4220", "12345")
    stream = mip.ack_packet(0x01, 0x03, 0, [(0x81, info)]) + mip.ack_packet(0x0C, 0x08, 0x03)
    data = mip.parse(stream)
    ok, nack = data.replies
    assert ok.ok and mip.parse_device_info(ok.fields[0][1])["model_name"] == "3DM-GX4-45"
    assert not nack.ok and nack.code_name == "INVALID_PARAMETER" and nack.command == 0x08
    euler = mip.cmd_sensor_to_vehicle_euler(np.pi, 0.0, np.pi / 2)
    assert euler.desc_set == 0x0D and len(euler.args) == 13
