"""A SPAN receiver's port captured in a pcapng: reported as NovAtel, INS logs decoded, a reference
trajectory written; and the lidar captures at the edge (one packet, only a position packet)."""

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from aeromap import frames
from aeromap.cli.main import app
from aeromap.errors import Vlp16Error
from aeromap.formats import novatel as nv
from aeromap.formats import pcap, vlp16
from aeromap.pipeline.inspect import inspect_file
from aeromap.pipeline.lidar import LidarCapture, decode_capture
from aeromap.pipeline.span import read_stream
from aeromap.pipeline.tables import read_table, read_table_metadata

runner = CliRunner()
SPAN = "novatel/novatel_gps_driver_corrimudata.pcapng"


def test_a_receiver_port_capture_is_reported_as_novatel_first(data_dir):
    s = inspect_file(data_dir / SPAN)
    assert list(s)[:3] == ["file", "bytes", "format"] and s["format"] == "novatel"
    assert s["container"]["format"] == "pcapng" and s["container"]["packets"] == 100
    assert s["container"]["novatel_flow"] == {"transport": "tcp", "src_port": 3001, "dst_port": 35711}
    assert s["messages"] == {"BESTPOS": 28, "TIME": 2, "INSCOV": 2, "CORRIMUDATA": 29, "INSPVAX": 28}
    assert s["inspvax"]["ins_status"] == {"INS_SOLUTION_GOOD": 28} and s["inspvax"]["rate_hz"] == pytest.approx(20)
    assert "pps_locked_fraction" not in s and "gprmc_valid_fraction" not in s
    assert s["t_start_gps"] == pytest.approx(1820 * 604800 + 160205.9)


def test_span_logs_decode_as_the_driver_and_edie_do(data_dir):
    logs = read_stream(data_dir / SPAN).logs
    c = logs["corrimudata"]
    # swri-robotics/novatel_gps_driver's own test of this capture (first CORRIMUDATA)
    assert c["week"][0] == 1820 and c["seconds"][0] == 160205.9
    assert c["pitch_rate"][0] == 0.0000039572689929003956 and c["roll_rate"][0] == 0.0000028926313702935847
    assert c["vertical_acc"][0] == -0.0000051257464089797534
    iv = logs["inspvax"]
    assert len(iv["t_gps"]) == 28 and (iv["pos_type"] == 74).all() and (iv["ins_status"] == 3).all()
    assert iv["h"][0] == pytest.approx(326.2121383836493 - 36.5)
    assert logs["inscov"]["pos_cov"].shape == (2, 9)
    edie = pytest.importorskip("novatel_edie")
    buf = np.frombuffer((data_dir / SPAN).read_bytes(), np.uint8)
    packets, _ = pcap.read_all(buf)
    parser = edie.oem.Parser()
    parser.write(pcap.flow_streams(buf, packets)[0][1])
    theirs = {}
    for msg in parser:
        if hasattr(msg, "to_dict"):
            theirs.setdefault(msg.header.message_id, []).append(msg.to_dict())
    pairs = {nv.ID_INSPVAX: ("inspvax", {"lat_deg": "latitude", "lon_deg": "longitude", "h_msl": "height",
                                         "up_vel": "up_vel", "roll_deg": "roll", "pitch_deg": "pitch",
                                         "azimuth_deg": "azimuth", "sd_azimuth_deg": "azimuth_std_dev",
                                         "ext_sol_status": "extended_sol_stat", "ins_status": "ins_solution_status"}),
             nv.ID_CORRIMUDATA: ("corrimudata", {"yaw_rate": "azimuth", "lateral_acc": "lateral",
                                                 "longitudinal_acc": "longitudinal", "seconds": "seconds"}),
             nv.ID_INSCOV: ("inscov", {"pos_cov": "elements", "att_cov": "elements_1", "vel_cov": "elements_2"})}
    for mid, (name, fields) in pairs.items():
        assert len(theirs[mid]) == len(logs[name]["t_gps"])
        for ours, key in fields.items():
            assert np.array_equal(np.asarray(logs[name][ours], np.float64),
                                  np.array([[float(v) for v in np.ravel(m[key])] for m in theirs[mid]]).reshape(
                                      np.shape(logs[name][ours]))), (name, ours)


def test_span_attitude_is_aeromaps_euler():
    """SPAN: body x right, y forward, z up in ENU, C = Rz(-azimuth) Rx(pitch) Ry(roll); as FRD in
    NED the same matrix has ZYX Euler angles (roll, pitch, azimuth)."""
    def rot(axis, a):
        c, s = np.cos(a), np.sin(a)
        i, j = [(1, 2), (2, 0), (0, 1)][axis]
        R = np.eye(3)
        R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
        return R

    swap = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])  # ENU <-> NED and RFU <-> FRD
    rng = np.random.default_rng(1)
    for roll, pitch, azimuth in np.radians(rng.uniform([-80, -80, 0], [80, 80, 360], (20, 3))):
        C = swap @ rot(2, -azimuth) @ rot(0, pitch) @ rot(1, roll) @ swap
        assert np.allclose(frames.dcm_to_euler(C), [roll, pitch, frames.wrap_angle(azimuth)], atol=1e-12)


def test_reference_trajectory_from_the_capture(data_dir, tmp_path):
    out = tmp_path / "ref.parquet"
    r = runner.invoke(app, ["import", "novatel-ins", str(data_dir / SPAN), "--out", str(out)])
    assert r.exit_code == 0, r.output
    ref = read_table(out)
    assert len(ref["t_gps"]) == 28 and np.degrees(ref["lat"][0]) == pytest.approx(43.404089457666146, abs=1e-12)
    assert np.degrees(ref["yaw"][0]) == pytest.approx(94.20355038442736)
    assert ref["vd"][0] == pytest.approx(-0.00150227259376945) and ref["n"][0] == 0.0
    m = read_table_metadata(out)
    assert m["fields"]["ins_status"]["values"]["3"] == "INS_SOLUTION_GOOD" and m["fields"]["yaw"]["unit"] == "rad"
    imu = read_table(tmp_path / "ref.imu.parquet")
    assert imu["dtheta_x"][0] == 0.0000028926313702935847 and imu["dvel_z"][0] == 0.0000051257464089797534
    cov = read_table(tmp_path / "ref.cov.parquet")
    assert cov["pos_cov_nn"][0] == 0.00047875135530861 and cov["pos_cov_ee"][0] == 0.0005174033643440713
    assert cov["pos_cov_nd"][0] == -0.0001320350886789886  # north-up -> north-down changes sign
    r = runner.invoke(app, ["evaluate", "trajectory", str(out), "--truth", str(out), "--json"])
    assert r.exit_code == 0 and json.loads(r.output)["pos_rmse_3d_m"] == 0.0
    # the lever arm moves the position by the rotated lever: 1 m forward at azimuth 94° is ~1 m east
    out2 = tmp_path / "lever.parquet"
    assert runner.invoke(app, ["import", "novatel-ins", str(data_dir / SPAN), "--out", str(out2),
                               "--lever-arm", "1,0,0"]).exit_code == 0
    moved = read_table(out2)
    assert moved["e"][0] == pytest.approx(-np.sin(ref["yaw"][0]) * np.cos(ref["pitch"][0]), abs=1e-6)
    r = runner.invoke(app, ["import", "novatel-ins", str(data_dir / "novatel/rtklib_oemv_200911218.gps"),
                            "--out", str(tmp_path / "x.parquet")])
    assert r.exit_code == 2 and "INSPVAX" in r.output


INS_IDS = (nv.ID_INSPVAX, nv.ID_CORRIMUDATA, nv.ID_INSCOV)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(INS_IDS))
def test_ins_logs_round_trip_binary_and_ascii(seed, mid):
    rng = np.random.default_rng(seed)
    dtype = nv.BODIES[mid]
    rec = np.zeros(3, dtype)
    for name in dtype.names:
        kind = dtype[name]
        if kind.kind == "f":
            rec[name] = rng.normal(0, 100, rec[name].shape).astype(kind.base)
        elif name == "ins_status":
            rec[name] = rng.choice(list(nv.INS_STATUS), 3)
        elif name == "pos_type":
            rec[name] = rng.choice(list(nv.POSITION_TYPE), 3)
        else:
            rec[name] = rng.integers(0, 2 ** min(8 * kind.itemsize, 31), rec[name].shape)
    t = 1e9 + np.arange(3) * 0.05
    name = {nv.ID_INSPVAX: "inspvax", nv.ID_CORRIMUDATA: "corrimudata", nv.ID_INSCOV: "inscov"}[mid]
    binary = nv.parse(nv.serialize_binary(mid, t, rec)).logs[name]
    ascii_ = nv.parse(b"".join(nv.serialize_ascii(mid, float(ti), r) for ti, r in zip(t, rec))).logs[name]
    for got in (binary, ascii_):
        for field in dtype.names:
            assert np.array_equal(np.asarray(got[field]).astype(dtype[field].base), rec[field]), field


def test_a_one_packet_capture_decodes(data_dir, tmp_path):
    buf = np.frombuffer((data_dir / "vlp16/rlu_vlp16_100pkts_with_pos.pcap").read_bytes(), np.uint8)
    packets, _ = pcap.read_all(buf)
    first = int(np.flatnonzero(packets.dst_port == vlp16.DATA_PORT)[0])
    one = tmp_path / "one.pcap"
    one.write_bytes(pcap.serialize_udp(packets.ts_ns[first:first + 1], pcap.payloads(buf, packets)[first:first + 1],
                                       vlp16.DATA_PORT, vlp16.DATA_PORT))
    cols = next(decode_capture(LidarCapture(one)))[0]
    whole = next(decode_capture(LidarCapture(data_dir / "vlp16/rlu_vlp16_100pkts_with_pos.pcap"), time_ref="none",
                                with_packet=True))[0]
    assert len(cols["x"]) == (whole["packet"] == 0).sum() > 100
    assert np.array_equal(cols["x"], whole["x"][whole["packet"] == 0])
    s = inspect_file(one)
    assert s["data_packets"] == 1 and s["model"] == "VLP-16"  # product id 0x21, told by its 0.4° block step
    # a step both models can make (0.25°: VLP-16 at 6 Hz, HDL-32E at 15 Hz) needs --model
    az = (np.arange(12) * 25)[None]
    pkt = vlp16.serialize_data(az, np.full((1, 12, 32), 500), np.zeros((1, 12, 32)), [0])
    pkt[0, 1205] = 0x21
    amb = tmp_path / "ambiguous.pcap"
    amb.write_bytes(pcap.serialize_udp([10**18], pkt, vlp16.DATA_PORT, vlp16.DATA_PORT))
    with pytest.raises(Vlp16Error, match="--model"):
        next(decode_capture(LidarCapture(amb)))
    assert len(next(decode_capture(LidarCapture(amb), model="VLP-16"))[0]["x"]) == 384


def test_a_capture_of_one_locked_position_packet_reports_its_gprmc_time(tmp_path):
    sentence = b"$GPRMC,214106,A,3707.8178,N,12139.2690,W,010.3,188.2,230715,013.8,E,D*05"
    rows = vlp16.serialize_position(np.array([2_467_110_195]), np.array([vlp16.PPS_LOCKED]), [sentence])
    path = tmp_path / "pos.pcap"
    path.write_bytes(pcap.serialize_udp([1_437_687_667_000_000_000], rows, vlp16.POSITION_PORT, vlp16.POSITION_PORT))
    s = inspect_file(path)
    # 2015-07-23 21:41 UTC from the RMC, 07.110195 s from the lidar clock, + 17 leap seconds
    utc = np.datetime64("2015-07-23T21:41:07.110195").astype("datetime64[us]").astype(np.int64) / 1e6
    assert s["time_source"] == "gprmc" and s["t_start_gps"] == pytest.approx(utc - 315964800 + 17, abs=1e-6)
