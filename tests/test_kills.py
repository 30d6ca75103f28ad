"""Stages killed while they write, then run again: no partial output under a final name, the dead
process's temporaries swept by the next run, and the rerun's output identical to an uninterrupted one.

Each stage runs as a real process in which ``os.replace`` stops (and says so in a file) just before
it would move the output named ``KILL_AT`` into place: the most adversarial instant, everything
written and nothing yet renamed. The test then sends the signal.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import reliability
from aeromap.cli.main import app
from aeromap.pipeline.files import PARTIAL, remove_stale_partials
from aeromap.pipeline.tables import read_table

PAUSING_CLI = r"""
import os, sys, time
from pathlib import Path
target, mark, real = os.environ["KILL_AT"], Path(os.environ["KILL_MARK"]), os.replace

def replace(src, dst, *args, **kwargs):
    if Path(dst).name == target:
        mark.write_text(str(src))
        time.sleep(120)
    return real(src, dst, *args, **kwargs)

os.replace = replace
from aeromap.cli.main import app
app(sys.argv[1:], prog_name="aeromap")
"""

reliability.expect("kills", 6)


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    from aeromap.pipeline.simulate import SimulationSpec, run

    root = tmp_path_factory.mktemp("kills")
    run(SimulationSpec(duration_s=3.0, seed=5), root / "flight")
    return root


def _tree(folder: Path) -> dict:
    """Relative path -> SHA-256 of every file below ``folder``."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _partials(folder: Path) -> list[Path]:
    return [p for p in folder.rglob(".*") if PARTIAL.match(p.name)]


def _killed(args: list[str], target: str, sig, tmp: Path) -> tuple[int, str]:
    """Run ``aeromap ARGS`` until it is about to rename ``target`` into place; send ``sig``."""
    mark = tmp / f"mark-{target}"
    mark.unlink(missing_ok=True)
    proc = subprocess.Popen([sys.executable, "-c", PAUSING_CLI, *args], env={**os.environ, "KILL_AT": target,
                            "KILL_MARK": str(mark)}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    end = time.monotonic() + 120
    while not mark.exists() and proc.poll() is None and time.monotonic() < end:
        time.sleep(0.02)
    assert mark.exists(), proc.communicate()[0]
    proc.send_signal(sig)
    out, _ = proc.communicate(timeout=60)
    return proc.returncode, mark.read_text()


def _run(args: list[str]) -> None:
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output


def _row(stage, sig, final_ok, left, identical):
    reliability.record("kills", stage, sig, "none" if final_ok else "PARTIAL", left, "yes" if identical else "NO")


def test_lidar_decode_killed(work, tmp_path):
    pcap = str(work / "flight/raw/lidar.pcap")
    ref = tmp_path / "ref.laz"
    _run(["lidar", "decode", pcap, "--out", str(ref)])
    out = tmp_path / "out/returns.laz"
    code, temp = _killed(["lidar", "decode", pcap, "--out", str(out)], out.name, signal.SIGKILL, tmp_path)
    assert code == -signal.SIGKILL and Path(temp).exists() and not out.exists()
    _run(["lidar", "decode", pcap, "--out", str(out)])
    assert not Path(temp).exists() and not _partials(tmp_path)
    identical = out.read_bytes() == ref.read_bytes()
    assert identical
    _row("lidar decode -> LAZ", "SIGKILL", True, "0 (swept by the rerun)", identical)


@pytest.mark.parametrize("sig,code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_lidar_decode_terminated(work, tmp_path, sig, code):
    pcap = str(work / "flight/raw/lidar.pcap")
    out = tmp_path / "returns.parquet"
    got, temp = _killed(["lidar", "decode", pcap, "--out", str(out)], out.name, sig, tmp_path)
    assert got == code and not Path(temp).exists() and not out.exists() and not _partials(tmp_path)
    _row("lidar decode -> Parquet", sig.name, True, f"0 (removed by the process itself, exit {code})", True)


def test_cloud_killed(work, tmp_path):
    flight = str(work / "flight")
    ref, out = tmp_path / "ref.laz", tmp_path / "cloud.laz"
    _run(["cloud", flight, "--trajectory", "truth", "--out", str(ref)])
    code, temp = _killed(["cloud", flight, "--trajectory", "truth", "--out", str(out)], out.name, signal.SIGKILL,
                         tmp_path)
    assert code == -signal.SIGKILL and Path(temp).exists() and not out.exists()
    _run(["cloud", flight, "--trajectory", "truth", "--out", str(out)])
    assert not _partials(tmp_path)
    identical = out.read_bytes() == ref.read_bytes()
    assert identical
    _row("cloud -> LAZ", "SIGKILL", True, "0 (swept by the rerun)", identical)


def test_trajectory_killed_between_its_table_and_its_json(work, tmp_path):
    """The issue's case: a smoothed product, then a forward-only run killed after its table was renamed
    and before its JSON; the cloud must not take the forward-only table for the smoothed one."""
    flight = tmp_path / "flight"
    shutil.copytree(work / "flight", flight)
    products = flight / "products"
    _run(["trajectory", str(flight)])
    smoothed = read_table(products / "trajectory_ins.parquet")
    code, temp = _killed(["trajectory", str(flight), "--no-smooth"], "trajectory_ins.gnss.parquet", signal.SIGKILL,
                         tmp_path)
    assert code == -signal.SIGKILL
    forward = read_table(products / "trajectory_ins.parquet")  # the new table is in place, its JSON not
    assert not np.array_equal(forward["n"], smoothed["n"]) and not (products / "trajectory_ins.parquet.json").exists()
    _run(["cloud", str(flight), "--trajectory", "ins", "--out", str(tmp_path / "c.las")])
    again = read_table(products / "trajectory_ins.parquet")
    assert not _partials(flight)
    identical = all(np.array_equal(again[k], smoothed[k]) for k in smoothed)
    assert identical, "the cloud reused a forward-only table as the smoothed trajectory"
    _row("trajectory (product) between its table and its JSON", "SIGKILL", True,
         "0; the half-replaced product was not reused: recomputed", identical)


def test_simulate_force_killed_keeps_the_old_folder(work, tmp_path):
    out = tmp_path / "sim"
    _run(["simulate", str(out), "--duration", "1", "--seed", "7", "--no-lidar"])
    old = _tree(out)
    args = ["simulate", str(out), "--duration", "1", "--seed", "8", "--no-lidar", "--force"]
    code, temp = _killed(args, "gnss.pos", signal.SIGKILL, tmp_path)  # while the new folder is being written
    assert code == -signal.SIGKILL and _tree(out) == old and _partials(tmp_path)
    code, temp = _killed(args, "sim", signal.SIGKILL, tmp_path)  # at the swap itself: the old folder moved aside
    assert code == -signal.SIGKILL and not out.exists()
    remove_stale_partials(tmp_path)  # what the next run does first
    assert _tree(out) == old and not _partials(tmp_path)
    _run(args)
    ref = tmp_path / "ref"
    _run(["simulate", str(ref), "--duration", "1", "--seed", "8", "--no-lidar"])
    identical = _same_flight(out, ref)
    assert identical and not _partials(tmp_path)
    _row("simulate --force over an old flight (while writing, and at the swap)", "SIGKILL", True,
         "0; the old folder intact, or put back by the next run", identical)


def _same_flight(a: Path, b: Path) -> bool:
    """Two simulated flights are the same but for their folder name in flight.toml."""
    import tomllib

    ta, tb = _tree(a), _tree(b)
    meta = [tomllib.loads((f / "flight.toml").read_text()) for f in (a, b)]
    for m in meta:
        m["flight"].pop("name")
    return ta.keys() == tb.keys() and all(ta[k] == tb[k] for k in ta if k != "flight.toml") and meta[0] == meta[1]


def test_stale_partials_of_dead_processes_only(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    mine, theirs = tmp_path / f".a.partial-{os.getpid()}.las", tmp_path / f".b.partial-{dead}.las"
    folder, moved = tmp_path / f".c.partial-{dead}", tmp_path / f".d.partial-{dead}.old"
    keep = tmp_path / ".e.partial-x.las"  # not a process id: not ours to judge
    for p in (mine, theirs, keep):
        p.write_text("x")
    folder.mkdir()
    (folder / "raw").mkdir()
    moved.mkdir()
    (moved / "flight.toml").write_text("old")
    removed = remove_stale_partials(tmp_path)
    assert set(removed) == {theirs, folder, moved}
    assert mine.exists() and keep.exists() and not theirs.exists() and not folder.exists()
    assert (tmp_path / "d/flight.toml").read_text() == "old"  # a folder moved aside by a killed swap comes back
