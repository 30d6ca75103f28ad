"""Boresight self-calibration and strip adjustment: the math on known answers (synthetic points on
known planes, exact trajectories), separability of what a geometry cannot tell, and the command
end to end on a short simulated flight with cross lines."""

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import synthetic_lidar as S
from aeromap import frames
from aeromap.cli.main import app
from aeromap.cloud import plane_adjustment
from aeromap.cloud.boresight import MountingModel, attitude_correlation_time, calibrate_mounting, euler_derivatives
from aeromap.cloud.planes import find_planes
from aeromap.cloud.strips import StripCorrections, adjust_strips, offset_summary, strip_offsets
from aeromap.pipeline.cloud_accuracy import evaluate_cloud
from aeromap.rig import SIDE_SCAN, Mounting, load_flight_toml
from aeromap.sim import missions
from aeromap.sim.scene import Scene, distance_to_scene, gable_house

runner = CliRunner()


def _calibrate(lines, err=(0.0,) * 6, time_offset=0.0, estimate=("boresight",), attitude_correlation_s=None, **kw):
    t, s, line, traj, spans, rig = S.points(lines, mount_error=err, time_offset=time_offset, **kw)
    cal = calibrate_mounting(t, s, line, traj, rig.C_sensor_to_body, np.asarray(rig.lever_arm_m), point_noise_m=0.02,
                             estimate=estimate, max_horizontal_planes=300, max_rounds=2,
                             attitude_correlation_s=attitude_correlation_s)
    return cal, np.r_[np.radians(err[:3]), err[3:], time_offset]


def test_euler_derivatives_and_mounting_jacobian_match_finite_differences():
    rpy = np.array([0.1, -0.2, 0.3])
    D = euler_derivatives(rpy)
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1e-6
        num = (frames.euler_to_dcm(*(rpy + e)) - frames.euler_to_dcm(*(rpy - e))) / 2e-6
        assert np.abs(num - D[k]).max() < 1e-8
    t, s, line, traj, spans, rig = S.points(S.CROSS[:2], per_m2=0.5)
    model = MountingModel(t, s, traj, rig.C_sensor_to_body, np.asarray(rig.lever_arm_m), dt_step=1e-3)
    x = np.array([0.01, -0.02, 0.03, 0.05, -0.02, 0.1, 0.004])
    normal = np.random.default_rng(0).normal(size=(len(t), 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    p, J = model(x, normal)
    assert np.allclose(p, model.points(x), atol=1e-9)
    for j, h in enumerate([1e-6] * 3 + [1e-4] * 3 + [1e-4]):
        e = np.zeros(7)
        e[j] = h
        num = np.einsum("ij,ij->i", normal, model.points(x + e) - model.points(x - e)) / (2 * h)
        tol = 1e-2 if j == 6 else 1e-6  # time: a central difference along a linearly interpolated trajectory
        assert np.abs(num - J[:, j]).max() < tol * max(1.0, np.abs(num).max()), j


def test_mounting_error_convention_is_the_simulators():
    """turned(): a body-frame rotation applied to the rig's mounting; the simulator's flown rig is that."""
    from aeromap.pipeline.simulate import SimulationSpec

    m = Mounting(SIDE_SCAN, (0.15, 0.0, 0.1))
    rpy = np.radians([0.5, -0.3, 1.0])
    turned = m.turned(rpy, (0.01, 0.02, 0.03))
    assert np.allclose(turned.C_sensor_to_body, frames.euler_to_dcm(*rpy) @ m.C_sensor_to_body)
    assert np.allclose(turned.lever_arm_m, (0.16, 0.02, 0.13))
    flown = SimulationSpec(lidar_mount_error=(0.5, -0.3, 1.0, 0.01, 0.02, 0.03), lidar_time_offset_s=0.004).flown_rig()
    assert np.allclose(flown.lidar.mounting.C_sensor_to_body, turned.C_sensor_to_body)
    assert flown.lidar.time_offset_s == pytest.approx(0.004)


def test_boresight_recovered_from_cross_lines():
    """A 1-degree class error is found to better than 0.01 degree, inside 3 standard deviations."""
    cal, truth = _calibrate(S.CROSS, (0.5, -0.3, 1.0, 0, 0, 0))
    err = cal.x[:3] - truth[:3]
    assert cal.estimated[:3].all() and not cal.not_determined
    assert np.all(np.abs(np.degrees(err)) < 0.01)
    assert np.all(np.abs(err) <= 3 * cal.sd[:3])
    assert np.all(cal.sd[:3] > 0)


def test_no_error_changes_nothing_beyond_its_sd():
    cal, _ = _calibrate(S.CROSS, seed=3, traj_seed=4)
    assert np.all(np.abs(cal.x[:3]) <= 3 * cal.sd[:3])


def test_an_attitude_error_the_trajectory_keeps_is_not_written_into_the_rig():
    """The trajectory's roll and pitch are off by 0.02 deg for the whole flight (its stated attitude
    sd: 0.02 deg), the mounting is right. The points cannot tell that from a boresight error: the
    adjustment alone finds it many of its own sds away from zero; the angles' sd, with the
    trajectory's attitude error shared by the lines, covers it, and the rig keeps its values."""
    t, s, line, traj, spans, rig = S.points(S.CROSS, seed=3, traj_seed=4)
    traj.rpy[:, :2] += np.radians(0.02)
    cal = calibrate_mounting(t, s, line, traj, rig.C_sensor_to_body, np.asarray(rig.lever_arm_m), point_noise_m=0.02,
                             max_horizontal_planes=300, max_rounds=2)
    found = np.degrees(cal.estimate[:2])
    assert np.all((found < -0.01) & (found > -0.025)), found  # the adjustment takes the trajectory's error up
    assert np.all(np.abs(cal.estimate[:2]) > 3 * cal.sd_adjustment[:2])  # beyond the adjustment's own sd
    assert np.all(np.abs(cal.estimate[:2]) <= 3 * cal.sd[:2])  # not beyond the sd with the trajectory's error
    assert np.all(cal.sd[:3] > cal.sd_adjustment[:3]) and np.all(cal.attitude_variance > 0)
    assert {"roll", "pitch"} <= set(cal.not_significant) and np.all(cal.x[:2] == 0.0)
    # a mounting error the same size as the trajectory's sd shared by six lines is kept
    big, truth = _calibrate(S.CROSS, (0.06, -0.06, 0.1, 0, 0, 0), seed=3, traj_seed=4)
    assert not big.not_significant and np.all(np.abs(big.x[:3] - truth[:3]) <= 3 * big.sd[:3])


def test_attitude_error_shared_between_the_bounds_its_correlation_time_sets():
    """One attitude error for the whole flight (tau = inf): the angles carry the trajectory's sd itself;
    lines independent (tau = 0): the information-weighted mean over six lines, between sd^2 / 6 and
    sd^2; the trajectory's own sd series gives a time in between."""
    sd2 = np.radians(0.02) ** 2  # synthetic_lidar's stated attitude sd
    shared, _ = _calibrate(S.CROSS, (0.5, -0.3, 1.0, 0, 0, 0), attitude_correlation_s=np.inf)
    independent, _ = _calibrate(S.CROSS, (0.5, -0.3, 1.0, 0, 0, 0), attitude_correlation_s=0.0)
    assert np.allclose(shared.attitude_variance, sd2, rtol=1e-9)
    assert np.all(independent.attitude_variance >= sd2 / 6 * (1 - 1e-9)) and \
        np.all(independent.attitude_variance < 0.5 * sd2)
    assert np.allclose(shared.sd ** 2 - shared.sd_adjustment ** 2, np.r_[shared.attitude_variance, np.zeros(4)])


def test_attitude_correlation_time_from_the_sd_series():
    """An sd that fluctuates as a first-order process of 5-s time constant gives about 5 s; one that
    does not vary gives nothing to tell (0)."""
    rng = np.random.default_rng(0)
    n, dt, tau = 20000, 0.1, 5.0
    a = np.exp(-dt / tau)
    x = np.zeros((n, 3))
    e = rng.normal(size=(n, 3)) * np.sqrt(1 - a * a)
    for i in range(1, n):
        x[i] = a * x[i - 1] + e[i]
    t = 1000.0 + dt * np.arange(n)
    found = attitude_correlation_time(t, np.radians(0.02) * (1 + 0.1 * x))
    assert np.all(np.abs(found - tau) < 0.25 * tau), found
    assert np.all(attitude_correlation_time(t, np.full((n, 3), 1e-4)) == 0.0)


def test_lever_arm_and_time_offset_from_cross_lines_at_two_heights():
    """Cross headings separate the horizontal lever arm from the angles, lines flown both ways the time
    offset from the lever arm. The vertical lever arm shifts level lines alike: only the aircraft's tilt
    tells it, so it may come out or be reported as not determined, never wrong beyond its sd."""
    cal, truth = _calibrate(S.CROSS, (0.5, -0.3, 1.0, 0.05, -0.03, 0.08), 0.01, ("boresight", "lever", "time"))
    assert cal.estimated[[0, 1, 2, 3, 4, 6]].all(), cal.not_determined
    assert set(cal.not_determined) <= {"lever_z"}
    err = np.where(cal.estimated, cal.x - truth, 0.0)
    assert np.all(np.abs(err) <= 3 * cal.sd + 1e-12)
    assert np.all(np.abs(err[3:5]) < 0.01) and abs(err[6]) < 1e-3


def test_parallel_level_lines_cannot_tell_the_lever_arm():
    """Lines of one heading at one height, flown level: a lever-arm error moves every point alike, so
    the planes absorb it. The calibration says so instead of returning a number."""
    cal, _ = _calibrate(S.PARALLEL, (0.5, -0.3, 1.0, 0.05, -0.03, 0.08), estimate=("boresight", "lever"),
                        wobble_deg=0.0)
    for name in ("lever_x", "lever_y", "lever_z"):
        assert name in cal.not_determined and "not determined" in cal.not_determined[name]
    assert not cal.estimated[3:6].any() and np.all(cal.x[3:6] == 0.0)
    assert cal.estimated[1:3].all()  # pitch and yaw still come out


def test_plane_adjustment_weights_are_the_closed_form_inverse():
    """Per group Sigma = diag(s^2 / w) + g^2 11^T: the kernel's Sherman-Morrison terms equal the
    explicit inverse (one plane, two groups, one global parameter)."""
    rng = np.random.default_rng(0)
    n = 12
    Jp, Jg, r = rng.normal(size=(n, 3)), rng.normal(size=(n, 1)), rng.normal(size=n)
    a = rng.uniform(0.5, 2.0, n)
    starts = np.array([0, 5, n])
    g2 = np.array([0.3, 0.7])
    Npp, Npg, bp = np.zeros((1, 3, 3)), np.zeros((1, 3, 1)), np.zeros((1, 3))
    Ngg, bg, gb = np.zeros((1, 1)), np.zeros(1), np.zeros((2, 4))
    cost = plane_adjustment._normal_equations(starts, np.zeros(2, np.int64), np.zeros((2, 1), np.int64), r, a, Jp,
                                              Jg, np.ones(2), g2, Npp, Npg, bp, Ngg, bg, gb)
    J = np.hstack([Jp, Jg])
    W = np.zeros((n, n))
    for k in range(2):
        sl = slice(starts[k], starts[k + 1])
        W[sl, sl] = np.linalg.inv(np.diag(1 / a[sl]) + g2[k])
    N = J.T @ W @ J
    assert np.allclose(Npp[0], N[:3, :3]) and np.allclose(Npg[0][:, 0], N[:3, 3]) and np.allclose(Ngg, N[3:, 3:])
    assert np.allclose(np.r_[bp[0], bg], J.T @ W @ r) and cost == pytest.approx(r @ W @ r)


def test_planes_found_per_line_and_matched():
    """Two lines see a plane 20 cm apart: before calibration that is one plane, two groups."""
    rng = np.random.default_rng(1)
    n = 4000
    xy = rng.uniform(0, 6, (n, 2))
    line = np.where(rng.random(n) < 0.5, 1, 2)
    z = 0.1 * xy[:, 0] + rng.normal(0, 0.01, n) + np.where(line == 2, 0.2, 0.0)
    planes = find_planes(np.column_stack([xy, z]), line, max_offset=0.5, max_thickness=0.05)
    assert planes.count >= 2 and set(planes.group_line) == {1, 2}
    normal = planes.normal[0]
    assert abs(abs(normal[2]) - 1 / np.sqrt(1.01)) < 0.01
    # the same with the tolerance below the disagreement: no plane
    assert find_planes(np.column_stack([xy, z]), line, max_offset=0.1, max_thickness=0.05).count == 0


def test_strip_adjustment_recovers_line_offsets_and_ramps_between_lines():
    t, s, line, traj, spans, rig = S.points(S.CROSS, per_m2=6.0)
    model = MountingModel(t, s, traj, rig.C_sensor_to_body, np.asarray(rig.lever_arm_m))
    p = model.points(np.zeros(7))
    truth = {1: (0.05, -0.03, 0.02), 2: (-0.02, 0.04, -0.03), 3: (0.0, 0.0, 0.04), 4: (0.03, 0.0, 0.0),
             5: (-0.04, 0.02, 0.01), 6: (0.0, -0.05, -0.02)}
    shifted = p + np.array([truth[k] for k in line])
    planes = find_planes(shifted, line, max_thickness=0.06, max_offset=0.3, max_points_per_line=30)
    corr, adj = adjust_strips(shifted, t, line, spans, planes, line_sd={k: np.full(3, 0.05) for k in spans})
    found = corr.offset_ned - corr.offset_ned.mean(0)  # a common shift of every line is no strip offset
    want = np.array([truth[k] for k in corr.line])
    want = -(want - want.mean(0))
    assert np.abs(found - want).max() < 0.01
    before = offset_summary(strip_offsets(shifted[planes.point], planes))["rmse_m"]
    after = offset_summary(strip_offsets(shifted[planes.point] + corr.at(t[planes.point]), planes))["rmse_m"]
    assert after < 0.2 * before
    # between two lines the correction ramps from one line's end to the next line's start
    gap = 0.5 * (corr.t_end[0] + corr.t_start[1])
    mid = corr.at(np.array([gap]))[0]
    assert np.allclose(mid, 0.5 * (corr.offset_ned[0] + corr.offset_ned[1]), atol=1e-9)
    again = StripCorrections.from_dict(json.loads(json.dumps(corr.to_dict())))
    assert np.allclose(again.at(t[:100]), corr.at(t[:100]))


def test_cross_survey_mission_turns_heading_between_passes():
    m = missions.cross_survey()
    t = np.linspace(0, missions.natural_duration(m), 4000)
    pos, vel, yaw = missions.reference(m, t)
    along_n = (np.abs(vel[:, 0]) > 4.5) & (np.abs(vel[:, 1]) < 0.01)
    along_e = (np.abs(vel[:, 1]) > 4.5) & (np.abs(vel[:, 0]) < 0.01)
    assert np.allclose(yaw[along_n], 0.0, atol=1e-9) and np.allclose(yaw[along_e], np.pi / 2, atol=1e-9)
    assert set(np.round(-pos[along_n, 2])) == {30.0} and set(np.round(-pos[along_e, 2])) == {45.0}
    assert np.all(np.abs(np.diff(yaw)) < 0.05)  # turned along a leg, not stepped


def test_waypoint_file_with_headings(tmp_path):
    f = tmp_path / "m.csv"
    f.write_text("n,e,d,yaw_deg\n0,0,-20,0\n30,0,-20,0\n30,30,-20,90\n")
    m = missions.from_file(f)
    assert np.allclose(np.degrees(m.waypoint_yaw), (0, 0, 90))
    f.write_text("0,0,-20,0\n30,0,-20\n")
    with pytest.raises(Exception, match="all alike"):
        missions.from_file(f)


def test_gable_roof_is_hit_where_it_is():
    house = gable_house(-5, 5, -4, 4, 3.0, -4.0, -7.0, ridge_along_north=True)
    scene = Scene(hulls=house[None])
    from aeromap.sim.lidar import _cast

    # straight down onto the ridge line and halfway down the east face
    ground, boxes, trees, plates, hulls = scene.packed()
    t_ridge, s_ridge, _, _ = _cast(0.0, 0.0, -30.0, 0.0, 0.0, 1.0, ground, boxes, trees, plates, hulls, 100.0)
    t_face, s_face, _, _ = _cast(0.0, 2.0, -30.0, 0.0, 0.0, 1.0, ground, boxes, trees, plates, hulls, 100.0)
    assert t_ridge == pytest.approx(23.0) and s_ridge == 3
    assert t_face == pytest.approx(30 - 5.5) and s_face == 3
    t_wall, s_wall, _, _ = _cast(0.0, 20.0, -2.0, 0.0, -1.0, 0.0, ground, boxes, trees, plates, hulls, 100.0)
    assert t_wall == pytest.approx(16.0) and s_wall == 2
    d, surf = distance_to_scene(scene, np.array([[0.0, 2.0, -5.5], [0.0, 4.0, -2.0]]))
    assert np.allclose(d[:1], 0.0, atol=1e-9) and surf[0] == 3 and surf[1] == 2


# --- end to end on a short simulated flight -------------------------------------------------------

@pytest.fixture(scope="module")
def cross_flight(tmp_path_factory):
    """A short calibration flight: two lines along north (there and back), two along east higher up."""
    root = tmp_path_factory.mktemp("calib")
    wp = root / "cross.csv"
    wp.write_text("# speed=5\n-15,-10,-30,0\n15,-10,-30,0\n15,10,-30,0\n-15,10,-30,0\n-10,-15,-42,90\n"
                  "-10,15,-42,90\n10,15,-42,90\n10,-15,-42,90\n")
    out = root / "flight"
    r = runner.invoke(app, ["simulate", str(out), "--mission", str(wp), "--scene", "calibration", "--seed", "3",
                            "--lidar-mount-error", "0.5,-0.3,1.0", "--duration", "76"])  # ends with the last line
    assert r.exit_code == 0, r.output
    return out


def test_calibrate_command_end_to_end(cross_flight, tmp_path):
    from aeromap.pipeline.config import load_config
    from aeromap.pipeline.flight import Flight
    from aeromap.pipeline.process import report_plan
    from aeromap.pipeline.report import _calibration_section

    def report_key():
        return report_plan(Flight(cross_flight), load_config(cross_flight), {}).key

    key_before = report_key()
    rig_out = tmp_path / "rig.toml"
    flight_strips = cross_flight / "products/strip_adjustment.json"
    strips_before = flight_strips.read_bytes() if flight_strips.exists() else None
    flight_report = cross_flight / "products/calibration"
    reports_before = sorted(flight_report.iterdir()) if flight_report.exists() else None
    r = runner.invoke(app, ["calibrate", str(cross_flight), "--out", str(rig_out), "--packets", "4000", "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.output)
    # a rig written elsewhere takes its strip adjustment and report along; the flight's (its own rig's) stay
    assert s["strip_adjustment"] == str(tmp_path / "rig.strip_adjustment.json") and Path(s["strip_adjustment"]).is_file()
    assert (flight_strips.read_bytes() if flight_strips.exists() else None) == strips_before
    assert s["report"] == str(tmp_path / "rig.calibration") and s["rig_of_flight"] is False
    assert (sorted(flight_report.iterdir()) if flight_report.exists() else None) == reports_before
    assert s["warnings"] == [] and s["trajectory_attitude_sd_source"] == "the trajectory's own"
    assert np.all(np.array(s["boresight_sd_deg"]) > np.array(s["boresight_sd_adjustment_deg"]))
    truth = load_flight_toml(cross_flight / "truth/rig.toml")
    err = np.array(s["boresight_deg"]) - np.array([0.5, -0.3, 1.0])
    # a 76-s flight of four lines along an INS trajectory: a few hundredths of a degree (the 10-minute
    # goals, within 0.01 deg and 3 sd, are measured by bench/calibrate.py)
    assert np.all(np.abs(err) < 0.05), err
    assert np.all(np.array(s["boresight_sd_deg"]) > 0)
    assert s["not_determined"] == {}  # every angle is far from the rig file's: none may be held there
    assert s["strip_offset_rmse_after_m"] < 0.2 * s["strip_offset_rmse_before_m"]
    assert s["strip_offset_rmse_after_strip_adjust_m"] <= 1.5 * 0.03
    # the calibrated rig: the flight's rig with the mounting turned by what was found, dated, named
    rig, _ = load_flight_toml(rig_out)
    found = load_flight_toml(cross_flight / "flight.toml")[0].lidar.mounting.turned(np.radians(s["boresight_deg"]))
    assert np.allclose(rig.lidar.mounting.C_sensor_to_body, found.C_sensor_to_body)
    assert rig.lidar.calibrated_utc and str(cross_flight.resolve()) == rig.lidar.calibrated_from
    true_R = truth[0].lidar.mounting.C_sensor_to_body
    angle = np.degrees(np.arccos((np.trace(rig.lidar.mounting.C_sensor_to_body.T @ true_R) - 1) / 2))
    assert angle < 0.05
    report = Path(s["report"])
    assert (report / "report.md").is_file() and (report / "strip_offsets.png").is_file()
    assert "| roll |" in (report / "report.md").read_text()
    # the flight's HTML report shows only calibrations of the flight's own rig: not this one, not even
    # when its report is put in the flight's report folder (--report, or by an earlier version)
    assert report_key() == key_before and _calibration_section(Flight(cross_flight)) == ""
    if reports_before is None:
        shutil.copytree(report, flight_report)
        try:
            assert _calibration_section(Flight(cross_flight)) == ""
        finally:
            shutil.rmtree(flight_report)
    # the cloud with the calibrated rig and the strip adjustment; the strip file refuses another mounting
    cloud = tmp_path / "cal.las"
    r = runner.invoke(app, ["cloud", str(cross_flight), "--out", str(cloud), "--rig", str(rig_out),
                            "--strip-adjust"])
    assert r.exit_code == 0, r.output
    meta = json.loads((tmp_path / "cal.las.json").read_text())
    assert meta["strip_adjust"] and meta["lidar_mounting"]["from"] == str(rig_out)
    r = runner.invoke(app, ["cloud", str(cross_flight), "--out", str(tmp_path / "x.las"), "--strip-adjust"])
    assert r.exit_code == 2 and "--rig" in " ".join(r.output.split())
    e = evaluate_cloud(cloud, cross_flight / "truth/scene.json", max_points=200_000)
    assert e["dist_rmse_m"] < 1.5 * 0.03


def test_calibrate_refuses_outputs_over_the_flights_inputs_before_any_work(cross_flight, tmp_path):
    (tmp_path / "afile").write_text("")
    before = (cross_flight / "flight.toml").read_bytes()
    for args, words in ((["--out", str(cross_flight / "flight.toml")], "one of the flight's inputs"),
                        (["--out", str(cross_flight / "raw/lidar.toml")], "one of the flight's inputs"),
                        (["--out", str(tmp_path / "rig.json")], "allowed: the path of a rig file"),
                        (["--report", str(tmp_path / "afile")], "--report")):
        r = runner.invoke(app, ["calibrate", str(cross_flight), *args])
        assert r.exit_code == 2 and words in " ".join(r.output.split()), r.output
    assert (cross_flight / "flight.toml").read_bytes() == before and not (cross_flight / "raw/lidar.toml").exists()


def test_calibrate_warns_of_a_truncated_capture_and_of_a_trajectory_without_attitude_sd(cross_flight, tmp_path):
    """A capture cut off mid-record and a kf12 trajectory (the IMU filter's attitude, no honest sd): the
    calibration says how many packets it could use and what was skipped, and which attitude sd it
    took; its own rig (no --out) gets the flight's strip adjustment and report."""
    from aeromap.pipeline.config import load_config
    from aeromap.pipeline.flight import Flight
    from aeromap.pipeline.process import report_plan
    from aeromap.pipeline.report import _calibration_section

    flight = tmp_path / "flight"
    shutil.copytree(cross_flight, flight, ignore=shutil.ignore_patterns("calibration", "*.las*"))
    pcap = flight / "raw/lidar.pcap"
    os.truncate(pcap, pcap.stat().st_size - 500)
    key_before = report_plan(Flight(flight), load_config(flight), {}).key
    r = runner.invoke(app, ["calibrate", str(flight), "--packets", "1500", "--trajectory", "kf12", "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.output)
    assert s["lidar_capture"]["skipped"].get("truncated") == 1 and s["lidar_capture"]["data_packets"] > 1500
    damaged = [w for w in s["warnings"] if "lidar.pcap" in w]
    assert len(damaged) == 1 and "truncated 1" in damaged[0] and f"{s['lidar_capture']['data_packets']} data " \
        "packets" in damaged[0]
    assert s["trajectory_attitude_sd_source"].startswith("default") and \
        any("--trajectory kf12" in w and "attitude sd" in w for w in s["warnings"])
    assert np.allclose(s["trajectory_attitude_sd_deg"], 0.25)  # not the linear KF's stated sd
    assert s["strip_adjustment"] == str(flight / "products/strip_adjustment.json") and \
        (flight / "products/strip_adjustment.json").is_file()
    assert s["report"] == str(flight / "products/calibration") and s["rig_of_flight"] is True
    # the flight's HTML report shows its own rig's calibration (and is made again after one)
    section = _calibration_section(Flight(flight))
    assert "Lidar calibration" in section and section.count("<figure>") == 2 and "<td>roll</td>" in section
    assert report_plan(Flight(flight), load_config(flight), {}).key != key_before
    report = " ".join((flight / "products/calibration/report.md").read_text().split())
    assert "Warning:" in report
    # the report says how the default attitude error was shared: by the whole flight, not line by line
    assert "(roll, pitch, yaw: whole flight, whole flight, whole flight)" in report and "independent" not in report


def test_a_report_that_cannot_be_written_leaves_the_rig_and_strips_as_they_were(cross_flight, tmp_path,
                                                                               monkeypatch):
    """Given a flight with a calibrated rig and strip adjustment, when a new calibration fails to write
    its report (a disk full, a folder it may not write), then it exits with one error line and the
    rig and strip adjustment are the earlier ones, not a new pair whose report was never written."""
    from aeromap.pipeline import calibrate as calibration

    flight = tmp_path / "flight"
    shutil.copytree(cross_flight, flight, ignore=shutil.ignore_patterns("calibration", "*.las*"))
    rig, strips = flight / "products/rig_calibrated.toml", flight / "products/strip_adjustment.json"
    rig.parent.mkdir(exist_ok=True)
    rig.write_text("# the earlier calibration\n")
    strips.write_text("{}")

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(calibration, "write_report", full_disk)
    r = runner.invoke(app, ["calibrate", str(flight), "--packets", "1500"])
    assert r.exit_code == 2 and r.output.startswith("error:") and "No space left" in r.output, r.output
    assert rig.read_text() == "# the earlier calibration\n" and strips.read_text() == "{}"
    assert sorted(p.name for p in rig.parent.iterdir() if p.name.startswith(".") and "partial" in p.name) == []


def test_a_few_packets_are_drawn_inside_the_trajectory(cross_flight):
    """Given a 76-s capture and a trajectory 2 s long, when 20 packets are asked for, then the draw over
    the whole capture (about 20 of its 57 000 valid packets, one in four inside) gives none inside:
    exactly 20 are then drawn among the valid packets inside, and their returns come back. A draw
    whose packets hold no return in range says how many it drew; a trajectory the capture does not
    overlap says that."""
    from dataclasses import replace
    from types import SimpleNamespace

    from aeromap.errors import ConfigError
    from aeromap.pipeline import products
    from aeromap.pipeline.calibrate import lidar_points
    from aeromap.pipeline.flight import Flight
    from aeromap.pipeline.lidar import LidarCapture

    fl = Flight.open(cross_flight)
    capture = LidarCapture(fl.raw("lidar.pcap"), data_port=fl.rig.lidar.data_port,
                           position_port=fl.rig.lidar.position_port)
    start, end = products.lidar_time(fl).validity.t_span
    mid = 0.5 * (start + end)
    short = SimpleNamespace(t_gps=np.array([mid - 1.0, mid + 1.0]))
    t, xyz, n_data, n_drawn, n_valid, _ = lidar_points(fl, capture, fl.rig, short, packets=20)
    assert n_drawn == 20 and len(t) == len(xyz) > 0 and np.all((t >= mid - 0.5) & (t <= mid + 0.5))
    blind = replace(fl.rig, lidar=replace(fl.rig.lidar, min_range_m=0.0, max_range_m=0.01))
    with pytest.raises(ConfigError, match=r"no lidar return in range .* in the 20 data packets drawn .*--packets 20.*"
                                          r"give --packets larger"):
        lidar_points(fl, capture, blind, short, packets=20)
    before = SimpleNamespace(t_gps=np.array([start - 10.0, start - 8.0]))
    with pytest.raises(ConfigError, match=f"none of the {n_valid} data packets with valid lidar time lies inside"):
        lidar_points(fl, capture, fl.rig, before, packets=20)


def test_calibrate_packets_capped_before_any_work(cross_flight):
    from aeromap.pipeline.calibrate import MAX_PACKETS

    r = runner.invoke(app, ["calibrate", str(cross_flight), "--packets", str(MAX_PACKETS + 1)])
    assert r.exit_code == 2 and f"--packets {MAX_PACKETS + 1}" in r.output and f"1 to {MAX_PACKETS}" in \
        " ".join(r.output.split()), r.output


def test_offset_summary_counts_a_line_pair_once_whichever_line_came_first():
    offsets = {"offset": np.array([0.01, -0.02, 0.03, 0.04]), "line_a": np.array([1, 2, 1, 3]),
               "line_b": np.array([2, 1, 3, 1]), "kind": np.zeros(4, np.int64)}
    pairs = offset_summary(offsets)["per_line_pair"]
    assert set(pairs) == {"1-2", "1-3"} and pairs["1-2"]["planes"] == 2 and pairs["1-3"]["planes"] == 2
    assert pairs["1-2"]["rms_m"] == pytest.approx(np.sqrt((0.01 ** 2 + 0.02 ** 2) / 2))
