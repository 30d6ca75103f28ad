"""Point clouds: filtered trajectories, map accuracy against the scene, truth-free metrics, bare captures."""

import json

import laspy
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from aeromap import frames
from aeromap.cli.main import app
from aeromap.cloud import georef, selection
from aeromap.cloud.accuracy import plane_thickness, strip_offsets
from aeromap.cloud.lines import flight_lines

runner = CliRunner()


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    out = tmp_path_factory.mktemp("cloud") / "flight"
    r = runner.invoke(app, ["simulate", str(out), "--duration", "20", "--seed", "4"])
    assert r.exit_code == 0, r.output
    return out


def _cloud(flight, which, tmp, *extra, suffix=".las"):
    out = tmp / f"{which}{suffix}"
    r = runner.invoke(app, ["cloud", str(flight), "--trajectory", which, "--out", str(out), *extra])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["evaluate", "cloud", str(out), "--scene", str(flight / "truth/scene.json"), "--json"])
    assert r.exit_code == 0, r.output
    return json.loads(r.output), out


def test_map_accuracy_goals(flight, tmp_path):
    """ins + smoother: RMSE ≤ 0.3x the raw trajectory's cloud and ≤ 1.5x the lidar's range noise."""
    raw, _ = _cloud(flight, "raw", tmp_path)
    ins, out = _cloud(flight, "ins", tmp_path, suffix=".laz")
    for key in ("points", "dist_rmse_m", "dist_p95_m", "plane_thickness_rmse_m"):
        assert ins[key] is not None, key
    assert ins["dist_rmse_m"] <= 0.3 * raw["dist_rmse_m"]
    assert ins["dist_rmse_m"] <= 1.5 * 0.03
    assert {"ground", "roof"} <= set(ins["per_surface"])
    # the truth-free metric ranks the clouds as the truth does
    assert ins["plane_thickness_rmse_m"] < 0.5 * raw["plane_thickness_rmse_m"]
    summary = json.loads(out.with_suffix(".laz.json").read_text())
    assert summary["trajectory"].startswith("ins") and summary["flight_lines"] >= 1
    assert (flight / "products/trajectory_ins.parquet").exists()
    las = laspy.read(out)
    crs = las.header.parse_crs()  # compound: UTM + ellipsoidal height
    assert crs.to_2d().to_epsg() == 32633 and crs.axis_info[2].name == "Ellipsoidal height"
    assert len(np.unique(las.point_source_id)) >= 2  # a line and the turn or hover (0)


def test_filtered_trajectory_is_reused_while_nothing_it_depends_on_changes(flight, tmp_path, monkeypatch):
    """Reused: the filter does not run again, the product is untouched and the cloud is the same. Recomputed:
    after a change of a raw input or of the filter's configuration."""
    import shutil

    from aeromap.pipeline import trajectory as trajectories

    f = tmp_path / "flight"
    shutil.copytree(flight, f, ignore=shutil.ignore_patterns("products"))
    runs = []
    real_compute = trajectories.compute
    monkeypatch.setattr(trajectories, "compute", lambda *a, **k: runs.append(1) or real_compute(*a, **k))

    def cloud(name):
        r = runner.invoke(app, ["cloud", str(f), "--trajectory", "kf18", "--out", str(tmp_path / name)])
        assert r.exit_code == 0, r.output
        return json.loads((tmp_path / f"{name}.json").read_text())["trajectory"], laspy.read(tmp_path / name)

    product = f / "products/trajectory_kf18.parquet"
    label, first = cloud("first.las")
    made = product.stat().st_mtime_ns, product.read_bytes()
    assert runs == [1] and "computed" in label
    label, again = cloud("again.las")
    assert runs == [1] and "reused" in label and (product.stat().st_mtime_ns, product.read_bytes()) == made
    assert np.array_equal(np.asarray(again.xyz), np.asarray(first.xyz))
    pos = (f / "raw/gnss.pos").read_text().splitlines()
    (f / "raw/gnss.pos").write_text("\n".join(pos[:-40]) + "\n")  # the last 2 s of the solution are gone
    label, _ = cloud("fewer_fixes.las")
    assert runs == [1, 1] and "computed" in label
    (f / "aeromap.toml").write_text("[trajectory]\npredict_rate_hz = 250.0\n")
    label, _ = cloud("slower_prediction.las")
    assert runs == [1, 1, 1] and "computed" in label
    assert json.loads((f / "products/trajectory_kf18.parquet.json").read_text())["options"]["predict_rate_hz"] == 250.0


def test_chunking_changes_nothing_and_filters_do(flight, tmp_path):
    def cloud(name, *extra):
        out = tmp_path / name
        r = runner.invoke(app, ["cloud", str(flight), "--trajectory", "truth", "--out", str(out), *extra])
        assert r.exit_code == 0, r.output
        return laspy.read(out)

    full, chunked = cloud("full.las"), cloud("chunked.las", "--chunk-seconds", "0.5")
    assert len(chunked.points) == len(full.points)
    assert np.array_equal(np.sort(np.asarray(chunked.gps_time)), np.sort(np.asarray(full.gps_time)))
    near = cloud("near.las", "--max-range", "40")
    strongest = cloud("strongest.las", "--returns", "strongest")
    assert 0 < len(near.points) < len(full.points) and 0 < len(strongest.points) <= len(full.points)
    r = runner.invoke(app, ["cloud", str(flight), "--trajectory", "truth", "--out", str(tmp_path / "x.las"),
                            "--returns", "first"])
    assert r.exit_code == 2 and "no first return" in " ".join(r.output.split())
    assert not (tmp_path / "x.las").exists()


def test_bare_real_capture_in_the_sensor_frame(data_dir, tmp_path):
    out = tmp_path / "sensor.las"
    r = runner.invoke(app, ["cloud", str(data_dir / "vlp16/veloview_vlp16_90deg_50frames.pcap"), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "PPS" in r.output or "position packets" in r.output
    s = json.loads(out.with_suffix(".las.json").read_text())
    assert s["frame"] == "sensor" and s["crs"] is None and s["warnings"]
    las = laspy.read(out)
    assert len(las.points) == s["points_out"] > 600_000
    dist = np.sqrt(np.asarray(las.x) ** 2 + np.asarray(las.y) ** 2 + np.asarray(las.z) ** 2)
    assert dist.min() >= 0.5 - 1e-3 and dist.max() <= 130
    posed = tmp_path / "posed.las"
    r = runner.invoke(app, ["cloud", str(data_dir / "vlp16/veloview_vlp16_90deg_50frames.pcap"), "--out", str(posed),
                            "--pose", "10,20,-2,0,0,90"])
    assert r.exit_code == 0, r.output
    p = laspy.read(posed)
    assert np.allclose(np.asarray(p.x) - 10, -np.asarray(las.y), atol=2e-3)  # yaw 90°: x_local = -y_sensor


def test_plane_thickness_and_strip_offsets_known_answers():
    rng = np.random.default_rng(0)
    n = 200_000
    xy = rng.uniform(0, 100, (n, 2))
    line = np.where(xy[:, 0] < 60, 1, 2)
    line[(xy[:, 0] > 40) & (rng.random(n) < 0.5)] = 1  # overlap 40-60 m
    z = 0.05 * xy[:, 0] + rng.normal(0, 0.03, n) + np.where(line == 2, 0.10, 0.0)
    xyz = np.column_stack([xy, z])
    t = plane_thickness(xyz[line == 1])
    assert t["plane_thickness_rmse_m"] == pytest.approx(0.03, rel=0.05)
    s = strip_offsets(xyz, line)
    assert s["strip_pairs"] > 50 and s["strip_offset_rmse_m"] == pytest.approx(0.10 * np.cos(np.arctan(0.05)), rel=0.1)


def test_flight_lines_of_a_lawnmower():
    t = np.arange(0, 60, 0.01)
    e = np.where(t < 20, 5 * t, np.where(t < 25, 100, 100 - 5 * (t - 25)))
    n = np.where(t < 20, 0, np.where(t < 25, 2 * (t - 20), 10))
    ids = flight_lines(t, np.column_stack([n, e, np.zeros_like(t)]))
    assert ids[500] == 1 and ids[4000] == 2 and ids[2250] == 0


@pytest.mark.parametrize("returns", selection.RETURN_FILTERS)
def test_selection_kernel_equals_the_masks(returns):
    """The fused per-chunk selection keeps, counts and gathers as boolean masks over the decoded
    columns do, in the returns' order, each with the flight line of its time."""
    rng = np.random.default_rng(1)
    n = 70_000  # several parallel blocks
    cols = {"packet": np.sort(rng.integers(0, 500, n)), "return_type": rng.integers(1, 4, n).astype(np.uint8),
            "t_gps": np.sort(rng.uniform(0, 100, n)), "x": rng.normal(size=n).astype(np.float32),
            "y": rng.normal(size=n).astype(np.float32), "z": rng.normal(size=n).astype(np.float32),
            "elevation": rng.normal(size=n).astype(np.float32), "intensity": rng.integers(0, 256, n).astype(np.uint8),
            "return_number": rng.integers(0, 3, n).astype(np.uint8), "number_of_returns": rng.integers(0, 3, n).astype(np.uint8),
            "ring": rng.integers(0, 16, n).astype(np.uint8), "laser_id": rng.integers(0, 16, n).astype(np.uint8)}
    cols["t_gps"][::97] = np.nan  # an undated return is outside any span
    valid = rng.random(500) < 0.8
    change_t, line_after = np.array([10.0, 30.0, 30.5, 80.0]), np.array([0, 1, 0, 2, 0], np.uint16)
    sel, dropped = selection.select_returns(cols, valid, (5.0, 95.0), returns, change_t, line_after)
    ok, t = valid[cols["packet"]], cols["t_gps"]
    inside = (t >= 5.0) & (t <= 95.0)
    wanted = selection.wanted_returns(cols["return_type"], returns)
    keep = ok & inside & wanted
    assert dropped == {"invalid": int((~ok).sum()), "outside": int((ok & ~inside).sum()),
                       "filtered": int((ok & inside & ~wanted).sum())}
    assert (returns == "all") == (dropped["filtered"] == 0) and keep.sum() > 10_000
    for k in selection.KEPT_COLUMNS:
        assert np.array_equal(sel[k], cols[k][keep]), k
    assert np.array_equal(sel["line"], line_after[np.searchsorted(change_t, t[keep])])


@settings(deadline=None)  # the first call compiles
@given(st.lists(st.floats(-5, 105) | st.sampled_from([0.0, 1.0, 7.0, 100.0, np.nan]), min_size=1, max_size=60),
       st.integers(-1, 12))
def test_searchsorted_near_is_searchsorted(values, hint):
    """Whatever the hint (the previous answer, or any), the answer is numpy's, ties and NaN included."""
    a = np.array([0.0, 1.0, 1.0, 2.5, 7.0, 7.0, 7.0, 50.0, 100.0])
    k = hint
    for v in values:
        k = georef.searchsorted_near(a, v, k)
        assert k == np.searchsorted(a, v), (v, k)


def test_georeference_in_any_time_order():
    """Points out of time order (reordered packets, dual-return block pairs) and outside the
    trajectory are placed as in time order, with their scan angles."""
    rng = np.random.default_rng(2)
    t_traj = np.linspace(0.0, 10.0, 2501)
    pos = np.cumsum(rng.normal(0, 0.01, (len(t_traj), 3)), 0)
    rpy = np.cumsum(rng.normal(0, 2e-3, (len(t_traj), 3)), 0)
    n = 20_000
    t = np.sort(rng.uniform(-0.5, 10.5, n))
    xyz = rng.normal(0, 20, (n, 3))
    el = rng.uniform(-0.3, 0.3, n).astype(np.float32)
    R, lever = frames.euler_to_dcm(np.pi, 0.0, 0.0), np.array([0.1, 0.0, 0.2])
    p, a = georef.georeference(t, xyz, t_traj, pos, rpy, R, lever, elevation=el)
    order = rng.permutation(n)
    p2, a2 = georef.georeference(t[order], xyz[order], t_traj, pos, rpy, R, lever, elevation=el[order])
    assert np.array_equal(p2, p[order]) and np.array_equal(a2, a[order])
    # at a trajectory sample: p_ned = pos + C_body_to_ned · (C_lidar_to_body · p_lidar + lever)
    q = frames.euler_to_quat(*rpy[1250])
    assert np.allclose(frames.quat_to_dcm(q) @ (R @ xyz[0] + lever) + pos[1250],
                       georef.georeference(t_traj[1250:1251], xyz[:1], t_traj, pos, rpy, R, lever)[0])


def test_reused_chunk_buffers_change_nothing(flight):
    """Decoding into reused buffers yields, chunk by chunk, the columns of fresh arrays."""
    from aeromap.pipeline.lidar import LidarCapture, decode_capture
    from aeromap.pipeline.scratch import Scratch

    capture = LidarCapture(flight / "raw/lidar.pcap")
    options = dict(time_ref="nmea", min_range=0.5, with_packet=True, chunk_packets=700)
    chunks = 0
    for (fresh, _), (reused, _) in zip(decode_capture(capture, **options),
                                       decode_capture(capture, **options, scratch=Scratch())):
        assert fresh.keys() == reused.keys()
        for k in fresh:
            assert np.array_equal(fresh[k], reused[k]), k
        chunks += 1
    assert chunks > 5


def test_preview_is_a_uniform_sample_of_the_cloud(flight, tmp_path):
    """Every preview point is a point of the cloud (position, time, intensity, flight line), and the
    preview spans the whole flight rather than the last chunk."""
    from scipy.spatial import cKDTree

    from aeromap.pipeline.cloud import build_cloud, read_preview

    out = tmp_path / "c.las"
    s = build_cloud(flight, out, trajectory="truth", preview=tmp_path / "p.npz", preview_points=5000,
                    chunk_seconds=1.0)
    p = read_preview(tmp_path / "p.npz")
    assert 1000 < s["preview_points"] == len(p["xyz"]) <= 5000
    c = laspy.read(out)
    xyz = np.stack([np.asarray(c.x), np.asarray(c.y), np.asarray(c.z)], 1)
    dist, i = cKDTree(xyz).query(p["xyz"])
    assert dist.max() < 2e-3
    assert np.allclose(np.asarray(c.gps_time)[i] + 1e9, p["t_gps"], atol=1e-3)
    assert np.array_equal(np.asarray(c.intensity)[i], p["intensity"])
    assert np.array_equal(np.asarray(c.point_source_id)[i], p["line"])
    t = np.asarray(c.gps_time) + 1e9
    assert np.allclose(np.quantile(p["t_gps"], [0.0, 0.5, 1.0]), np.quantile(t, [0.0, 0.5, 1.0]), atol=0.5)


def test_batch_workers_write_the_same_file(flight, tmp_path):
    """One thread (a process-day worker: records compressed on the calling thread, lazrs on one
    core) writes the bytes of the overlapped, parallel writer."""
    from aeromap.pipeline.cloud import build_cloud

    files = []
    for threads in (None, 1):
        out = tmp_path / f"threads{threads}.laz"
        build_cloud(flight, out, trajectory="truth", threads=threads, chunk_seconds=1.0)
        files.append(out.read_bytes())
    assert files[0] == files[1]
