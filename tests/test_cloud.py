"""Point clouds: filtered trajectories, map accuracy against the scene, truth-free metrics, bare captures."""

import json

import laspy
import numpy as np
import pytest
from typer.testing import CliRunner

from aeromap.cli.main import app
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
