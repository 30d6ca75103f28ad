"""The desktop pipeline: configuration, Flight and origin, content-keyed products, process, report, batch."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import laspy
import numpy as np
import pytest
import tomli_w
from typer.testing import CliRunner

from aeromap.cli.main import app
from aeromap.errors import AeromapError, ConfigError
from aeromap.pipeline import manifest as manifest_mod
from aeromap.pipeline.config import load_config
from aeromap.pipeline.flight import Flight
from aeromap.pipeline.manifest import processing_lock
from aeromap.pipeline.process import process_flight, status
from aeromap.pipeline.tables import read_table, write_table

runner = CliRunner()


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    out = tmp_path_factory.mktemp("pipeline") / "flight"
    r = runner.invoke(app, ["simulate", str(out), "--duration", "10", "--seed", "7"])
    assert r.exit_code == 0, r.output
    return out


@pytest.fixture
def flight(simulated, tmp_path):
    """A fresh copy of the simulated flight (raw files and truth, no products)."""
    out = tmp_path / "flight"
    shutil.copytree(simulated, out, ignore=shutil.ignore_patterns("products"))
    return out


def _states(summary):
    return {k: ("reused" if v["reused"] else "made") for k, v in summary["stages"].items()}


# --- configuration --------------------------------------------------------------------

def test_config_layers_and_sources(tmp_path):
    (tmp_path / "team.toml").write_text('[trajectory]\nfilter = "kf18"\n[cloud]\nmax_range_m = 80\n')
    (tmp_path / "aeromap.toml").write_text('[cloud]\nmax_range_m = 60.5\nreturns = "last"\n')
    cfg = load_config(tmp_path, tmp_path / "team.toml", overrides={"trajectory": {"heading": "gnss"}})
    assert cfg.values["trajectory"]["filter"] == "kf18" and cfg.sources[("trajectory", "filter")].endswith("team.toml")
    assert cfg.values["cloud"]["max_range_m"] == 60.5  # the flight's own file wins over the team's
    assert cfg.sources[("cloud", "max_range_m")].endswith("aeromap.toml")
    assert cfg.values["trajectory"]["heading"] == "gnss" and cfg.sources[("trajectory", "heading")] == "option"
    assert cfg.values["cloud"]["format"] == "laz" and cfg.sources[("cloud", "format")] == "default"
    assert isinstance(cfg.values["cloud"]["max_range_m"], float)
    r = runner.invoke(app, ["config", "show", str(tmp_path), "--config", str(tmp_path / "team.toml")])
    assert r.exit_code == 0 and 'returns = "last"' in r.output and "aeromap.toml" in r.output


@pytest.mark.parametrize("text, words", [
    ('[cloud]\nretruns = "all"\n', ["[cloud] retruns", "known:", "returns"]),
    ('[cloud]\nreturns = "first"\n', ["returns = 'first'", "all, strongest, last"]),
    ('[cloud]\nmax_range_m = -3\n', ["max_range_m = -3", "> 0"]),
    ('[cloud]\nmax_range_m = "far"\n', ["max_range_m = 'far'", "a number"]),
    ('[trajectory]\nsmooth = 1\n', ["smooth = 1", "true/false"]),
    ('[trajectory]\nheading = "north"\n', ["heading = 'north'", "degrees"]),
    ('[trajectory]\noutages = "1:2"\n', ["outages = '1:2'", "FIRST:EVERY:LENGTH"]),
    ('[cloud]\ncrs = "EPSG:99999999"\n', ["crs", "pyproj"]),
    ('[clouds]\nformat = "laz"\n', ["unknown table [clouds]", "trajectory, cloud, report"]),
    ('cloud = 3\n', ["cloud must be a table"]),
    ('[cloud\n', ["not valid TOML"]),
])
def test_config_errors_name_the_key_and_what_is_allowed(tmp_path, text, words):
    (tmp_path / "bad.toml").write_text(text)
    with pytest.raises(ConfigError) as e:
        load_config(None, tmp_path / "bad.toml")
    for w in words:
        assert w in str(e.value), (w, str(e.value))
    assert "bad.toml" in str(e.value)


# --- products and the cache ------------------------------------------------------------

def test_process_makes_everything_then_nothing(flight):
    before = sorted(p.relative_to(flight) for p in flight.rglob("*"))
    assert {v["state"] for v in status(flight).values()} == {"missing"}
    assert sorted(p.relative_to(flight) for p in flight.rglob("*")) == before  # a dry run writes nothing
    s = process_flight(flight)
    assert _states(s) == {"tables": "made", "trajectory": "made", "cloud": "made", "report": "made"}
    for p in s["outputs"]:
        assert Path(p).is_file(), p
    assert not list(flight.glob("products/**/.*partial*"))
    las = laspy.read(flight / "products/cloud_ins.laz")
    assert len(las.points) == s["cloud"]["points_out"] > 100_000
    assert {k: v["state"] for k, v in status(flight).items()} == dict.fromkeys(_states(s), "current")
    (flight / "aeromap.toml").write_text("[cloud]\nreturns = \"strongest\"\n")
    assert {k: v["state"] for k, v in status(flight).items()} == {"tables": "current", "trajectory": "current",
                                                                   "cloud": "stale", "report": "stale"}
    r = runner.invoke(app, ["process", str(flight), "--dry-run", "--json"])
    assert r.exit_code == 0 and json.loads(r.stdout)["cloud"]["state"] == "stale"
    plan = json.loads(r.stdout)
    assert {k: v["action"] for k, v in plan.items()} == {"tables": "reuse", "trajectory": "reuse", "cloud": "make",
                                                         "report": "make"}
    # the dry run says what a run with the same --force / --from / --until would do
    forced = status(flight, force=True, until="trajectory")
    assert list(forced) == ["tables", "trajectory"] and {v["action"] for v in forced.values()} == {"make"}
    assert {k: v["action"] for k, v in status(flight, force="trajectory").items()} == {
        "tables": "reuse", "trajectory": "make", "cloud": "make", "report": "make"}
    r = runner.invoke(app, ["process", str(flight), "--dry-run", "--from", "cloud", "--until", "trajectory"])
    assert r.exit_code == 2 and "--from cloud comes after --until trajectory" in r.output
    r = runner.invoke(app, ["process", str(flight), "--dry-run", "--from", "bogus"])
    assert r.exit_code == 2 and "--from 'bogus'" in r.output
    (flight / "aeromap.toml").unlink()
    again = process_flight(flight)
    assert set(_states(again).values()) == {"reused"}
    r = runner.invoke(app, ["process", str(flight), "--json"])
    assert r.exit_code == 0 and set(_states(json.loads(r.stdout)).values()) == {"reused"}


def test_what_reruns_after_which_change(flight):
    no_report = "[report]\nenabled = false\n"
    (flight / "aeromap.toml").write_text(no_report)
    process_flight(flight)
    (flight / "aeromap.toml").write_text(no_report + "[cloud]\nmax_range_m = 60.0\nlas_version = \"1.2\"\n")
    s = process_flight(flight)
    assert _states(s) == {"tables": "reused", "trajectory": "reused", "cloud": "made"}
    header = laspy.read(flight / "products/cloud_ins.laz").header
    assert header.point_count == s["cloud"]["points_out"] and str(header.version) == "1.2"
    assert header.point_format.id == 3
    (flight / "aeromap.toml").write_text(no_report + "[cloud]\nmax_range_m = 60.0\n[trajectory]\nheading = \"imu\"\n")
    assert _states(process_flight(flight)) == {"tables": "reused", "trajectory": "made", "cloud": "made"}
    # a GNSS file replaced by another of the same size with the old mtime is noticed
    pos = flight / "raw/gnss.pos"
    st = pos.stat()
    text = pos.read_text()
    i = text.rindex("\n", 0, len(text) // 2) + 1  # first character of a solution line in the middle
    changed = text[:i] + text[i:].replace(text[i + 22], "7" if text[i + 22] != "7" else "8", 1)
    assert len(changed) == len(text) and changed != text
    tmp = flight / "raw/gnss.pos.new"
    tmp.write_text(changed)
    os.utime(tmp, ns=(st.st_atime_ns, st.st_mtime_ns))
    os.replace(tmp, pos)
    assert pos.stat().st_size == st.st_size and pos.stat().st_mtime_ns == st.st_mtime_ns
    assert _states(process_flight(flight, until="trajectory")) == {"tables": "made", "trajectory": "made"}
    # --from reruns that stage and the ones after it
    assert _states(process_flight(flight, force="cloud")) == {"tables": "reused", "trajectory": "reused",
                                                             "cloud": "made"}


def test_a_product_whose_file_changed_is_remade(flight):
    process_flight(flight, until="trajectory")
    table = flight / "products/trajectory_ins.parquet"
    cols = read_table(table)
    cols["n"] = cols["n"] + 1.0
    write_table(table, cols)
    assert _states(process_flight(flight, until="trajectory"))["trajectory"] == "made"
    assert np.allclose(read_table(table)["n"], cols["n"] - 1.0)


def test_products_of_several_files_are_replaced_as_one(flight, monkeypatch):
    """A failure between the renames of a product's files leaves no entry: the next run remakes it."""
    process_flight(flight, until="trajectory", force=True)
    good = {p.name: p.read_bytes() for p in (flight / "products").glob("trajectory_ins*.parquet")}
    real_replace = os.replace
    calls = []

    def failing_replace(src, dst):
        if Path(dst).name.startswith("trajectory_ins"):
            calls.append(dst)
            if len(calls) == 2:  # the table is in place, its epochs and JSON are not
                raise OSError("disk pulled")
        return real_replace(src, dst)

    monkeypatch.setattr(manifest_mod.os, "replace", failing_replace)
    with pytest.raises(OSError):
        process_flight(flight, until="trajectory", force="trajectory")
    monkeypatch.setattr(manifest_mod.os, "replace", real_replace)
    assert len(calls) == 2
    f = Flight(flight)
    assert f.manifest.entry("trajectory_ins") is None
    assert not list((flight / "products").glob(".*partial*"))
    assert _states(process_flight(flight, until="trajectory"))["trajectory"] == "made"
    assert {p.name: p.read_bytes() for p in (flight / "products").glob("trajectory_ins*.parquet")} == good


def test_one_run_per_flight(flight):
    f = Flight(flight)
    with processing_lock(f.products):
        r = runner.invoke(app, ["process", str(flight)])
        assert r.exit_code == 2 and "already being processed" in " ".join(r.output.split())
        with pytest.raises(AeromapError):
            process_flight(flight)


STAGE_PARTIALS = {"tables": ".lidar_time.partial-", "trajectory": ".trajectory_ins.partial-",
                  "cloud": ".cloud_ins.partial-", "report": ".report.partial-"}


def _kill_when(flight: Path, marker: str) -> None:
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1] / "src")}
    proc = subprocess.Popen([sys.executable, "-m", "aeromap.cli.main", "process", str(flight)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    try:
        while time.time() < deadline and proc.poll() is None:
            if any(p.name.startswith(marker) for p in flight.glob("products/**/.*")):
                proc.send_signal(signal.SIGKILL)
                break
            time.sleep(0.002)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL, f"the run ended before {marker} appeared"


def test_kill_in_each_stage_then_rerun_gives_the_same_products(flight, tmp_path):
    reference = tmp_path / "reference"
    shutil.copytree(flight, reference)
    expected = {Path(p).relative_to(reference): Path(p).read_bytes()
                for p in process_flight(reference)["outputs"] if not p.endswith(".json")}
    for stage, marker in STAGE_PARTIALS.items():
        _kill_when(flight, marker)
        entry = Flight(flight).manifest.entry({"tables": "tables", "trajectory": "trajectory_ins",
                                               "cloud": "cloud_ins", "report": "report"}[stage])
        assert entry is None, f"{stage}: a product committed by a killed run"
    s = process_flight(flight)
    assert not list(flight.glob("products/**/.*partial*")), "stale partial files left behind"
    got = {Path(p).relative_to(flight): Path(p).read_bytes() for p in s["outputs"] if not p.endswith(".json")}
    assert got.keys() == expected.keys()
    for rel in expected:
        if rel.suffix == ".html":  # names the flight's folder
            continue
        assert got[rel] == expected[rel], rel


# --- the flight's origin -----------------------------------------------------------------

def test_origin_is_fixed_once_and_the_cloud_follows_its_trajectory(flight, tmp_path):
    """A recorded flight (no origin in flight.toml) whose NovAtel log starts 2 s before its .pos:
    a cloud along the NovAtel trajectory equals (to 1 mm) a cloud along the same trajectory given
    by its absolute positions only."""
    toml = tomllib.loads((flight / "flight.toml").read_text())
    for k in ("origin_lat_deg", "origin_lon_deg", "origin_h_m"):
        toml["flight"].pop(k)
    (flight / "flight.toml").write_text(tomli_w.dumps(toml))
    (flight / "truth").rename(tmp_path / "truth")  # a recorded flight has none
    pos = (flight / "raw/gnss.pos").read_text().splitlines(keepends=True)
    header = [line for line in pos if line.startswith("%")]
    body = [line for line in pos if not line.startswith("%")]
    (flight / "raw/gnss.pos").write_text("".join(header + body[40:]))  # 20 Hz: 2 s later
    f = Flight(flight)
    origin_novatel = f.origin("novatel")
    first_novatel = f.gnss("novatel").llh[0]
    assert np.allclose(origin_novatel, first_novatel)
    assert Flight(flight).origin("pos") == origin_novatel  # recorded in the manifest: never changes
    cfg = load_config(flight, overrides={"trajectory": {"gnss": "novatel"}})
    process_flight(flight, config=cfg, until="cloud")
    table = read_table(flight / "products/trajectory_ins.parquet")
    absolute = tmp_path / "absolute.parquet"
    write_table(absolute, {k: table[k] for k in ("t_gps", "lat", "lon", "h", "roll", "pitch", "yaw")})
    r = runner.invoke(app, ["cloud", str(flight), "--trajectory", str(absolute), "--out", str(tmp_path / "b.laz")])
    assert r.exit_code == 0, r.output
    a, b = laspy.read(flight / "products/cloud_ins.laz"), laspy.read(tmp_path / "b.laz")
    assert len(a.points) == len(b.points)
    for axis in "xyz":  # at most one LAS unit (1 mm): a coordinate 1e-9 m from a rounding boundary may flip
        assert np.abs(np.asarray(getattr(a, axis)) - np.asarray(getattr(b, axis))).max() <= 1e-3 + 1e-9


# --- report ------------------------------------------------------------------------------

def test_report_opens_in_chromium_without_errors(flight):
    chromium = shutil.which("chromium")
    if chromium is None:
        pytest.skip("Debian's chromium is not installed (.ci/run installs it)")
    from playwright.sync_api import sync_playwright

    s = process_flight(flight)
    report = Path(s["stages"]["report"]["files"][0])
    text = report.read_text()
    assert "http://" not in text and "https://" not in text  # opens with no network
    errors = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=[
            "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
            "--disable-component-update", "--disable-sync"])
        page = browser.new_page()
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(report.as_uri())
        sizes = page.eval_on_selector_all("img", "imgs => imgs.map(i => [i.naturalWidth, i.naturalHeight])")
        browser.close()
    assert not errors, errors
    assert len(sizes) >= 7 and all(w > 100 and h > 100 for w, h in sizes), sizes
    for title in ("Summary", "Sensors", "Trajectory", "Point cloud", "Against the truth"):
        assert f"<h2>{title}" in text, title


# --- a whole day ---------------------------------------------------------------------------

def _day(flight: Path, root: Path) -> Path:
    day = root / "day"
    (day / "a").mkdir(parents=True)
    shutil.copytree(flight, day / "a/flight1")
    shutil.copytree(flight, day / "broken")
    (day / "broken/raw/imu.mip").write_bytes(b"\x00" * 4096)
    return day


def test_process_day_local_cluster_one_broken_flight(flight, tmp_path):
    day = _day(flight, tmp_path)
    r = runner.invoke(app, ["process-day", str(day), "--workers", "2", "--json"])
    assert r.exit_code == 1, r.output
    results = {Path(x["flight"]).name: x for x in json.loads(r.stdout)["flights"]}
    assert results["flight1"]["status"] == "ok" and results["broken"]["status"] == "failed"
    assert "imu.mip" in results["broken"]["error"]
    assert (day / "a/flight1/products/report.html").is_file()
    assert results["flight1"]["worker_pid"] != os.getpid()


def test_a_dry_run_hashes_each_input_once(flight, monkeypatch):
    from aeromap.pipeline import manifest

    hashed = []
    real = manifest.sha256_file
    monkeypatch.setattr(manifest, "sha256_file", lambda p, *a, **k: hashed.append(Path(p).name) or real(p, *a, **k))
    status(flight)
    assert hashed and len(hashed) == len(set(hashed)), hashed
    assert not (flight / "products").exists()


def test_process_json_answers_on_stdout_when_the_flight_fails(flight):
    (flight / "raw/imu.mip").write_bytes(b"\x00" * 4096)
    r = runner.invoke(app, ["process", str(flight), "--json"])
    out = json.loads(r.stdout)
    assert r.exit_code == 2 and out["status"] == "failed" and "imu.mip" in out["error"]


def test_process_day_refuses_bad_options_before_any_work(flight, tmp_path):
    day = _day(flight, tmp_path)
    bad = tmp_path / "bad.toml"
    bad.write_text("[cloud]\nmin_rang_m = 1\n")
    before = sorted(day.rglob("*"))
    for args, words in ((["--config", str(bad)], "unknown key [cloud] min_rang_m"),
                        (["--scheduler", "bogus"], "--scheduler 'bogus': not a scheduler address"),
                        (["--scheduler", "http://127.0.0.1:8786"], "not a scheduler address")):
        r = runner.invoke(app, ["process-day", str(day), *args])
        assert r.exit_code == 2 and words in " ".join(r.output.split()), r.output
    assert sorted(day.rglob("*")) == before


def test_process_day_on_a_dask_scheduler_and_worker(flight, tmp_path):
    import socket

    from aeromap.pipeline.batch import process_day

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1] / "src")}
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    scheduler = subprocess.Popen(dask + ["--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
                                 env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    worker = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address, "--nworkers", "1",
                               "--nthreads", "1", "--no-dashboard", "--host", "127.0.0.1"], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        day = tmp_path / "day"
        shutil.copytree(flight, day / "f1")
        results = process_day(day, scheduler=address)
        (r,) = results["flights"]
        assert r["status"] == "ok", r
        assert r["worker_pid"] not in (os.getpid(), scheduler.pid)
        assert (day / "f1/products/cloud_ins.laz").is_file()
    finally:
        for proc in (worker, scheduler):
            proc.terminate()
        for proc in (worker, scheduler):
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
