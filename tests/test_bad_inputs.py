"""Every verb, given bad input: exit 2, exactly one line ``error: ...`` naming what is wrong, no
traceback, and nothing left behind (the workspace is byte for byte as before).

Adding a case is one row of ``CASES``: the verb (for the reliability table), the arguments with
``{ws}`` for the workspace folder, and fragments the message must hold (the option or file, the
value, what is allowed). The workspace (a small simulated flight, its trajectory and cloud, and
damaged files of every kind) is built once.
"""

from __future__ import annotations

import shlex
import shutil
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

import reliability
from aeromap.cli.main import app

VLP = "vlp16/veloview_vlp16_90deg_50frames.pcap"
UNWRITABLE = "/sys/aeromap-test"  # not writable even for root

CASES = [
    # verb, arguments, fragments of the message
    ("inspect", "inspect {ws}/missing.pcap", ["missing.pcap", "No such file"]),
    ("inspect", "inspect {ws}/dir", ["dir", "folder"]),
    ("inspect", "inspect {ws}/empty.bin", ["empty.bin", "0 bytes"]),
    ("inspect", "inspect {ws}/random.bin", ["random.bin", "any known format"]),
    ("lidar decode", "lidar decode {ws}/missing.pcap --out {ws}/o.parquet", ["missing.pcap"]),
    ("lidar decode", "lidar decode {ws}/random.bin --out {ws}/o.parquet", ["random.bin", "pcap"]),
    ("lidar decode", "lidar decode {ws}/empty.bin --out {ws}/o.parquet", ["empty.bin"]),
    ("lidar decode", "lidar decode {ws}/truncated.pcap --out {ws}/o.parquet", ["truncated.pcap"]),
    ("lidar decode", "lidar decode {pcap} --out {ws}/o.txt", ["o.txt", ".parquet"]),
    ("lidar decode", "lidar decode {pcap} --out {ws}/dir", ["dir", "is a folder"]),
    ("lidar decode", "lidar decode {pcap} --out {ws}/afile/o.parquet", ["afile", "not a folder"]),
    ("lidar decode", f"lidar decode {{pcap}} --out {UNWRITABLE}/o.parquet", [UNWRITABLE]),
    ("lidar decode", "lidar decode {pcap} --out {ws}/o.parquet --min-range 50 --max-range 1",
     ["--min-range 50", "--max-range 1"]),
    ("lidar decode", "lidar decode {pcap} --out {ws}/o.parquet --min-range -1", ["--min-range -1", ">= 0"]),
    ("lidar decode", "lidar decode {pcap} --out {ws}/o.parquet --max-range nan", ["--max-range nan"]),
    ("lidar decode", "lidar decode {pcap} --out {ws}/o.parquet --data-port 70000", ["--data-port 70000", "65535"]),
    ("lidar decode", "lidar decode {pcap} --out {ws}/o.parquet --model foo", ["--model foo", "VLP-16"]),
    ("lidar decode", "lidar decode {pcap} --out {ws}/o.parquet --time-ref foo", ["--time-ref foo", "nmea"]),
    ("simulate", "simulate {ws}/new --duration 0", ["--duration 0", "> 0"]),
    ("simulate", "simulate {ws}/new --duration -5", ["--duration -5", "> 0"]),
    ("simulate", "simulate {ws}/new --duration nan", ["--duration nan", "finite"]),
    ("simulate", "simulate {ws}/new --duration inf", ["--duration inf", "finite"]),
    ("simulate", "simulate {ws}/new --duration 1e9", ["--duration 1e9", "<= 7200"]),
    ("simulate", "simulate {ws}/new --seed -1", ["--seed -1", ">= 0"]),
    ("simulate", "simulate {ws}/new --seed 1.5", ["--seed 1.5", "integer"]),
    ("simulate", "simulate {ws}/new --mission {ws}/random.bin --no-lidar", ["random.bin", "not a text file"]),
    ("simulate", "simulate {ws}/new --mission {ws}/missing.csv --no-lidar", ["missing.csv", "survey"]),
    ("simulate", "simulate {ws}/new --mission {ws}/waypoints_nan.csv --no-lidar", ["waypoints_nan.csv"]),
    ("simulate", "simulate {ws}/new --reorder-fraction 2", ["--reorder-fraction 2", "<= 1"]),
    ("simulate", "simulate {ws}/new --gnss-outlier-rate 5", ["--gnss-outlier-rate 5", "<= 1"]),
    ("simulate", "simulate {ws}/new --gnss-latency -1", ["--gnss-latency -1", ">= 0"]),
    ("simulate", "simulate {ws}/new --gnss-float-per-min -3", ["--gnss-float-per-min -3", ">= 0"]),
    ("simulate", "simulate {ws}/new --heading-offset 500", ["--heading-offset 500", "<= 180"]),
    ("simulate", "simulate {ws}/new --return-mode first", ["--return-mode first", "dual"]),
    ("simulate", "simulate {ws}/new --gnss-outage 5:1", ["--gnss-outage 5:1", "START < END"]),
    ("simulate", "simulate {ws}/new --pps-lost x", ["--pps-lost", "START:END"]),
    ("simulate", "simulate {ws}/new --rig {ws}/rig_5.toml", ["rig_5.toml", "rig = 5", "not a table"]),
    ("simulate", "simulate {ws}/new --rig {ws}/rig_fast.toml", ["rig.imu.rate_hz", "'fast'", "> 0"]),
    ("simulate", "simulate {ws}/new --rig {ws}/binary.toml", ["binary.toml", "not a text file"]),
    ("simulate", "simulate {ws}/new --rig {ws}/empty.toml", ["empty.toml", "no [rig] table"]),
    ("simulate", "simulate {ws}/new --rig {ws}/rig_unknown.toml", ["rig.lidar.rpms", "unknown key"]),
    ("simulate", "simulate {ws}/new --rig {ws}/missing.toml", ["missing.toml"]),
    ("simulate", "simulate {flight} --no-lidar", ["flight", "not empty", "--force"]),
    ("simulate", "simulate {ws}/afile --no-lidar", ["afile", "is a file"]),
    ("simulate", "simulate {ws}/afile/new --no-lidar", ["afile", "not a folder"]),
    ("simulate", f"simulate {UNWRITABLE}/new --no-lidar --duration 1", [UNWRITABLE]),
    ("stats", "stats {ws}/missing", ["missing"]),
    ("stats", "stats {ws}/afile", ["afile"]),
    ("stats", "stats {ws}/dir", ["dir", "no raw/"]),
    ("stats", "stats {ws}/flight_rig5", ["flight_rig5", "not a table"]),
    ("noise identify", "noise identify {ws}/missing --out {ws}/n.toml", ["missing"]),
    ("noise identify", "noise identify {flight} --out {ws}/dir", ["dir", "folder"]),
    ("import imu-csv", "import imu-csv {ws}/missing.csv --gnss {gnss} --rig {rig} --out {ws}/imp", ["missing.csv"]),
    ("import imu-csv", "import imu-csv {ws}/random.bin --gnss {gnss} --rig {rig} --out {ws}/imp", ["random.bin"]),
    ("import imu-csv", "import imu-csv {ws}/empty.bin --gnss {gnss} --rig {rig} --out {ws}/imp", ["empty.bin"]),
    ("import imu-csv", "import imu-csv {ws}/dir --gnss {gnss} --rig {rig} --out {ws}/imp", ["dir", "folder"]),
    ("import imu-csv", "import imu-csv {csv} --gnss {ws}/missing.pos --rig {rig} --out {ws}/imp", ["missing.pos"]),
    ("import imu-csv", "import imu-csv {csv} --gnss {ws}/random.bin --rig {rig} --out {ws}/imp",
     ["random.bin", "RTKLIB"]),
    ("import imu-csv", "import imu-csv {csv} --gnss {gnss} --rig {rig} --tag {ws}/random.bin --out {ws}/imp",
     ["random.bin", "TIMETAG"]),
    ("import imu-csv", "import imu-csv {csv} --gnss {gnss} --rig {ws}/rig_neg.toml --out {ws}/imp",
     ["rig.imu.rate_hz = -250", "> 0"]),
    ("import imu-csv", "import imu-csv {csv} --gnss {gnss} --rig {ws}/binary.toml --out {ws}/imp", ["binary.toml"]),
    ("import imu-csv", "import imu-csv {csv_1980} --gnss {gnss} --rig {rig} --out {ws}/imp",
     ["do not overlap", "1980", "--time-offset"]),
    ("import imu-csv", "import imu-csv {csv} --gnss {gnss} --rig {rig} --out {ws}/imp --accel-unit foo",
     ["--accel-unit foo", "mps2"]),
    ("import imu-csv", "import imu-csv {csv} --gnss {gnss} --rig {rig} --out {ws}/imp --columns a,b", ["--columns"]),
    ("import imu-csv", "import imu-csv {csv} --gnss {gnss} --rig {rig} --out {ws}/imp --time-base tag",
     ["--tag"]),
    ("import imu-csv", "import imu-csv {csv} --gnss {gnss} --rig {rig} --out {flight}", ["not empty", "--force"]),
    ("import imu-csv", "import imu-csv {csv} --gnss {gnss} --rig {rig} --out {ws}/imp --time-offset nan",
     ["--time-offset nan", "finite"]),
    ("trajectory", "trajectory {ws}/missing", ["missing"]),
    ("trajectory", "trajectory {ws}/dir", ["dir", "flight.toml"]),
    ("trajectory", "trajectory {flight} --rate -5 --out {ws}/t.parquet", ["--rate -5", "> 0"]),
    ("trajectory", "trajectory {flight} --rate 1e9 --out {ws}/t.parquet", ["--rate", "1e+09", "IMU rate"]),
    ("trajectory", "trajectory {flight} --attitude foo --out {ws}/t.parquet", ["--attitude foo", "tilt"]),
    ("trajectory", "trajectory {flight} --filter foo --out {ws}/t.parquet", ["--filter foo", "kf18"]),
    ("trajectory", "trajectory {flight} --filter kf18 --predict-rate -1 --out {ws}/t.parquet",
     ["--predict-rate -1", "> 0"]),
    ("trajectory", "trajectory {flight} --heading foo --out {ws}/t.parquet", ["--heading foo", "gnss"]),
    ("trajectory", "trajectory {flight} --gnss foo --out {ws}/t.parquet", ["--gnss foo", "novatel"]),
    ("trajectory", "trajectory {flight} --outages 1:2 --out {ws}/t.parquet", ["--outages", "FIRST:EVERY:LENGTH"]),
    ("trajectory", "trajectory {flight} --out {ws}/t.txt", ["t.txt", ".parquet"]),
    ("trajectory", "trajectory {flight} --out {ws}/dir", ["dir", "is a folder"]),
    ("trajectory", "trajectory {ws}/flight_rate0 --out {ws}/t.parquet", ["rig.imu.rate_hz = 0", "> 0"]),
    ("trajectory", "trajectory {flight} --time-offset soon --out {ws}/t.parquet", ["--time-offset", "soon"]),
    ("trajectory", "trajectory {flight} --time-scale utc --out {ws}/t.parquet", ["--time-scale utc", "imu"]),
    ("trajectory", "trajectory {flight} --noise loud --out {ws}/t.parquet", ["--noise loud", "rig"]),
    ("simulate", "simulate {ws}/new --imu-noise-factor 0", ["--imu-noise-factor 0", "> 0"]),
    ("simulate", "simulate {ws}/new --imu-mounting 1,2", ["--imu-mounting", "ROLL,PITCH,YAW"]),
    ("simulate", "simulate {ws}/new --mission boat --no-lidar", ["boat"]),
    ("trajectory", "trajectory {ws}/flight_nolon --out {ws}/t.parquet", ["origin_lon_deg", "origin"]),
    ("trajectory", "trajectory {ws}/flight_empty --out {ws}/t.parquet", ["flight.toml", "no [rig] table"]),
    ("evaluate trajectory", "evaluate trajectory {ws}/missing.parquet --truth {truth}", ["missing.parquet"]),
    ("evaluate trajectory", "evaluate trajectory {ws}/random.parquet --truth {truth}", ["random.parquet"]),
    ("evaluate trajectory", "evaluate trajectory {ws}/dir --truth {truth}", ["dir"]),
    ("evaluate trajectory", "evaluate trajectory {traj} --truth {ws}/missing.parquet", ["missing.parquet"]),
    ("evaluate trajectory", "evaluate trajectory {traj} --truth {ws}/random.parquet", ["random.parquet"]),
    ("evaluate trajectory", "evaluate trajectory {traj} --truth {truth} --plots {ws}/afile", ["afile", "not a folder"]),
    ("evaluate trajectory", "evaluate trajectory {traj} --truth {truth} --outages foo", ["--outages"]),
    ("cloud", "cloud {flight} --out {ws}/c.las --trajectory {ws}/missing.parquet", ["missing.parquet"]),
    ("cloud", "cloud {flight} --out {ws}/c.las --trajectory {ws}/random.parquet", ["random.parquet"]),
    ("cloud", "cloud {flight} --out {ws}/c.las --max-range nan", ["--max-range nan"]),
    ("cloud", "cloud {flight} --out {ws}/c.las --min-range 50 --max-range 1", ["--min-range 50", "--max-range 1"]),
    ("cloud", "cloud {flight} --out {ws}/c.las --confirm-window -1", ["--confirm-window -1", "> 0"]),
    ("cloud", "cloud {flight} --out {ws}/c.las --pose 1,2,3,4,5,6", ["--pose", "bare capture"]),
    ("cloud", "cloud {pcap} --out {ws}/c.las --pose foo", ["--pose 'foo'", "N,E,D"]),
    ("cloud", "cloud {flight} --out {ws}/c.las --crs EPSG:99999", ["--crs", "EPSG:99999"]),
    ("cloud", "cloud {flight} --out {ws}/c.txt", ["c.txt", ".las or .laz"]),
    ("cloud", "cloud {flight} --out {ws}/dir", ["dir"]),
    ("cloud", "cloud {flight} --out {ws}/c.las --chunk-seconds -1", ["--chunk-seconds -1", "> 0"]),
    ("cloud", "cloud {flight} --out {ws}/c.las --returns first", ["--returns first", "strongest"]),
    ("cloud", "cloud {flight} --out {ws}/c.las --trajectory foo", ["--trajectory foo", "kf18"]),
    ("cloud", "cloud {ws}/random.bin --out {ws}/c.las", ["random.bin"]),
    ("evaluate cloud", "evaluate cloud {ws}/missing.laz", ["missing.laz"]),
    ("evaluate cloud", "evaluate cloud {ws}/truncated.laz", ["truncated.laz", "LAS"]),
    ("evaluate cloud", "evaluate cloud {ws}/random.las", ["random.las", "LAS"]),
    ("evaluate cloud", "evaluate cloud {cloud} --scene {ws}/missing.json", ["missing.json"]),
    ("evaluate cloud", "evaluate cloud {cloud} --scene {ws}/empty.json", ["empty.json", "scene"]),
    ("evaluate cloud", "evaluate cloud {cloud} --scene {ws}/bad.json", ["bad.json", "JSON"]),
    ("evaluate cloud", "evaluate cloud {cloud} --scene {ws}/wrong_keys.json", ["wrong_keys.json", "ground"]),
    ("record", "record --rig {ws}/missing.toml --out {ws}/flights", ["missing.toml"]),
    ("record", "record --rig {ws}/rig_port.toml --out {ws}/flights", ["rig.lidar.data_port = -5"]),
    ("record", "record --rig {rig} --out {ws}/flights --status-port 70000", ["--status-port 70000", "65535"]),
    ("record", "record --rig {rig} --out {ws}/flights --bridge-port -1", ["--bridge-port -1", "65535"]),
    ("record", "record --rig {rig} --out {ws}/flights --duration 0", ["--duration 0", "> 0"]),
    ("record", "record --rig {rig} --out {ws}/flights --duration -1", ["--duration -1", "> 0"]),
    ("record", "record --rig {rig} --out {ws}/afile --no-serial", ["afile"]),
    ("record", "record --rig {ws}/rig_busy.toml --out {ws}/flights --no-serial --duration 1",
     ["lidar: cannot listen on UDP", "Address already in use", "--allow-missing lidar"]),
    ("record", "record --rig {ws}/rig_busy.toml --out {ws}/flights --duration 1 --allow-missing lidar",
     ["imu: cannot open", "no-imu", "--allow-missing imu"]),
    ("record", "record --rig {rig} --out {ws}/flights --allow-missing radar", ["--allow-missing radar", "gnss"]),
    ("record", "record --rig {rig} --out {ws}/flights --bridge-port 9 --bridge-host 0.0.0.0",
     ["--bridge-host 0.0.0.0", "--bridge-token"]),
    ("imu configure", "imu configure --rig {ws}/missing.toml", ["missing.toml"]),
    ("imu configure", "imu configure --rig {rig} --port {ws}/no-such-port", ["--port", "no-such-port", "No such file"]),
    ("imu configure", "imu configure --rig {rig} --timeout -1", ["--timeout -1", "> 0"]),
    ("imu configure", "imu configure --rig {rig} --retries -1", ["--retries -1", ">= 0"]),
    ("emulate", "emulate lidar --pcap {ws}/missing.pcap", ["missing.pcap"]),
    ("emulate", "emulate lidar --pcap {ws}/random.bin", ["random.bin"]),
    ("emulate", "emulate lidar --pcap {pcap} --speed 0", ["--speed 0", "> 0"]),
    ("emulate", "emulate lidar --pcap {pcap} --loop 0", ["--loop 0", ">= 1"]),
    ("emulate", "emulate imu --mip {ws}/missing.mip --link {ws}/imu-link", ["missing.mip"]),
    ("emulate", "emulate imu --mip {mip} --link {ws}/imu-link --drop-replies 2", ["--drop-replies 2", "<= 1"]),
    ("emulate", "emulate imu --mip {mip} --link {ws}/afile/imu-link", ["--link", "afile", "not a folder"]),
    ("emulate", "emulate gnss --novatel {ws}/missing.gps --link {ws}/gnss-link", ["missing.gps"]),
    ("emulate", "emulate gnss --novatel {novatel} --link {ws}/gnss-link --rate 0", ["--rate 0", "> 0"]),
    ("process", "process {ws}/missing", ["missing"]),
    ("process", "process {ws}/flight_rig5", ["flight_rig5", "not a table"]),
    ("process", "process {flight} --config {ws}/config_unknown.toml", ["config_unknown.toml", "filtre"]),
    ("process", "process {flight} --config {ws}/config_bad.toml", ["config_bad.toml", "max_range_m", "-1"]),
    ("process", "process {flight} --config {ws}/binary.toml", ["binary.toml"]),
    ("process", "process {flight} --until foo", ["--until", "foo"]),
    ("process-day", "process-day {ws}/afile", ["afile"]),
    ("process-day", "process-day {ws}/dir --workers 0", ["--workers 0"]),
    ("report", "report {ws}/missing", ["missing"]),
    ("report", "report {flight} --out {ws}/dir", ["dir"]),
    ("config show", "config show {flight} --config {ws}/config_unknown.toml", ["config_unknown.toml", "filtre"]),
    ("import ulog", "import ulog {ws}/random.bin --out {ws}/imp", ["random.bin"]),
    ("import ulog", "import ulog {ws}/missing.ulg --out {ws}/imp", ["missing.ulg"]),
    ("import dataflash", "import dataflash {ws}/random.bin --out {ws}/imp", ["random.bin"]),
    ("import dataflash", "import dataflash {ws}/empty.bin --out {ws}/imp", ["empty.bin"]),
    ("import novatel-ins", "import novatel-ins {ws}/random.bin --out {ws}/ins.parquet", ["random.bin"]),
    ("import novatel-ins", "import novatel-ins {novatel} --out {ws}/ins.parquet --lever-arm 1,2", ["--lever-arm"]),
    ("serve", "serve --root {ws}/missing", ["missing"]),
    ("serve", "serve --root {ws} --port 70000", ["--port 70000", "65535"]),
    ("serve", "serve --root {ws} --status-port 0", ["--status-port 0", ">= 1"]),
    ("demo", "demo --duration 0 --out {ws}/demo", ["--duration 0", "> 6"]),
    ("demo", "demo --out {ws}/afile --duration 10", ["afile"]),
    ("calibrate", "calibrate {ws}/missing", ["missing", "flight.toml"]),
    ("calibrate", "calibrate {ws}/dir", ["dir", "flight.toml"]),
    ("calibrate", "calibrate {ws}/flight_badpcap --trajectory truth", ["lidar.pcap", "pcap magic"]),
    ("calibrate", "calibrate {ws}/flight_nopcap --trajectory truth", ["lidar.pcap", "no such file"]),
    ("calibrate", "calibrate {flight} --trajectory truth", ["flight line", "overlapping lines"]),
    ("calibrate", "calibrate {flight} --estimate boresight,scale", ["--estimate", "scale", "lever"]),
    ("calibrate", "calibrate {flight} --packets 0", ["--packets 0", "> 0"]),
    ("calibrate", "calibrate {flight} --trajectory foo", ["--trajectory foo", "kf18"]),
    ("cloud", "cloud {flight} --out {ws}/c.las --rig {ws}/missing.toml", ["missing.toml"]),
    ("cloud", "cloud {flight} --out {ws}/c.las --rig {ws}/binary.toml", ["binary.toml", "not a text file"]),
    ("cloud", "cloud {flight} --out {ws}/c.las --trajectory truth --strip-adjust",
     ["--strip-adjust", "aeromap calibrate"]),
    ("cloud", "cloud {pcap} --out {ws}/c.las --rig {rig}", ["bare capture", "--rig"]),
    ("simulate", "simulate {ws}/new --lidar-mount-error 1,2", ["--lidar-mount-error", "ROLL,PITCH,YAW"]),
    ("simulate", "simulate {ws}/new --lidar-time-offset 5", ["--lidar-time-offset 5", "<= 1"]),
    ("simulate", "simulate {ws}/new --scene moon", ["--scene moon", "calibration"]),
]

reliability.expect("bad_inputs", len(CASES))


def _snapshot(root):
    return sorted((str(p.relative_to(root)), p.is_dir(), 0 if p.is_dir() else p.stat().st_size,
                   p.stat().st_mtime_ns) for p in root.rglob("*"))


@pytest.fixture(scope="module")
def ws(tmp_path_factory, data_dir_module):
    import socket

    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # a lidar port some other program holds
    busy.bind(("0.0.0.0", 0))
    paths = _workspace(tmp_path_factory, data_dir_module, busy.getsockname()[1])
    yield {**paths, "busy_port": str(busy.getsockname()[1])}
    busy.close()


def _workspace(tmp_path_factory, data_dir_module, busy_port: int) -> dict:
    from aeromap.pipeline import trajectory as trajectories
    from aeromap.pipeline.cloud import build_cloud
    from aeromap.pipeline.navdata import load_gnss
    from aeromap.pipeline.simulate import SimulationSpec, run
    from aeromap.rig import Rig, dump_flight_toml

    root = tmp_path_factory.mktemp("bad")
    flight = root / "flight"
    run(SimulationSpec(duration_s=4.0, seed=2), flight)
    traj = trajectories.write(trajectories.compute(flight, filter="ins"), root / "traj.parquet")
    build_cloud(flight, root / "cloud.laz", trajectory="truth")
    rng = np.random.default_rng(0)
    (root / "dir").mkdir()
    (root / "afile").write_text("a file, not a folder\n")
    (root / "empty.bin").write_bytes(b"")
    (root / "random.bin").write_bytes(rng.integers(0, 256, 5000, dtype=np.uint8).tobytes())
    for name in ("random.parquet", "random.las"):
        shutil.copyfile(root / "random.bin", root / name)
    (root / "truncated.pcap").write_bytes((data_dir_module / VLP).read_bytes()[:30])
    laz = (root / "cloud.laz").read_bytes()
    (root / "truncated.laz").write_bytes(laz[: len(laz) // 2])
    (root / "empty.json").write_text("")
    (root / "bad.json").write_text("{\"ground\": ")
    (root / "wrong_keys.json").write_text('{"a": 1}')
    (root / "binary.toml").write_bytes(bytes(range(256)) * 4)
    (root / "empty.toml").write_text("")
    (root / "config_unknown.toml").write_text("[trajectory]\nfiltre = \"ins\"\n")
    (root / "config_bad.toml").write_text("[cloud]\nmax_range_m = -1\n")
    (root / "waypoints_nan.csv").write_text("0,0,-30\nnan,5,-30\n")
    rig_text = dump_flight_toml(Rig(), {})
    (root / "rig.toml").write_text(rig_text)
    (root / "rig_5.toml").write_text("rig = 5\n")
    (root / "rig_fast.toml").write_text(rig_text.replace("rate_hz = 250.0", 'rate_hz = "fast"', 1))
    (root / "rig_neg.toml").write_text(rig_text.replace("rate_hz = 250.0", "rate_hz = -250", 1))
    (root / "rig_port.toml").write_text(rig_text.replace("data_port = 2368", "data_port = -5"))
    (root / "rig_unknown.toml").write_text(rig_text.replace("rpm = ", "rpms = "))
    busy = Rig()
    busy.lidar.data_port, busy.imu.port, busy.gnss.port = busy_port, str(root / "no-imu"), str(root / "no-gnss")
    (root / "rig_busy.toml").write_text(dump_flight_toml(busy, {}))
    flight_text = (flight / "flight.toml").read_text()
    for name, text in (("flight_rate0", flight_text.replace("rate_hz = 250.0", "rate_hz = 0", 1)),
                       ("flight_nolon", "\n".join(l for l in flight_text.splitlines()
                                                  if not l.startswith("origin_lon_deg"))),
                       ("flight_empty", ""), ("flight_rig5", "rig = 5\n")):
        shutil.copytree(flight, root / name)
        (root / name / "flight.toml").write_text(text)
    for name in ("flight_badpcap", "flight_nopcap"):  # a lidar capture that is garbage, or none
        shutil.copytree(flight, root / name)
    shutil.copyfile(root / "random.bin", root / "flight_badpcap/raw/lidar.pcap")
    (root / "flight_nopcap/raw/lidar.pcap").unlink()
    # an IMU CSV at 250 Hz over the flight's GNSS span (GPS seconds), and the same in 1980
    t = np.arange(1000) / 250.0 + float(load_gnss(flight, Rig()).t[0])
    rows = np.column_stack([np.zeros((len(t), 2)), np.ones(len(t)), np.zeros((len(t), 3)), t])
    np.savetxt(root / "imu.csv", rows, delimiter=",", fmt="%.6f")
    rows[:, 6] -= t[0] - 1000.0
    np.savetxt(root / "imu_1980.csv", rows, delimiter=",", fmt="%.6f")
    paths = {"ws": root, "flight": flight, "pcap": flight / "raw/lidar.pcap", "truth": flight / "truth/trajectory.parquet",
             "traj": traj, "cloud": root / "cloud.laz", "rig": root / "rig.toml", "gnss": flight / "raw/gnss.pos",
             "csv": root / "imu.csv", "csv_1980": root / "imu_1980.csv", "mip": flight / "raw/imu.mip",
             "novatel": flight / "raw/gnss.novatel"}
    return {k: str(v) for k, v in paths.items()}


@pytest.fixture(scope="module")
def data_dir_module():
    from pathlib import Path

    return Path(__file__).parent / "data"


def _lines(result) -> list[str]:
    return [line for line in result.output.splitlines() if line.strip()]


@pytest.mark.parametrize("verb,args,fragments", CASES, ids=[c[1].split(" --")[0] + f"#{i}" for i, c in
                                                             enumerate(CASES)])
def test_bad_input_is_one_line(ws, verb, args, fragments):
    from pathlib import Path

    root = Path(ws["ws"])
    before = _snapshot(root)
    argv = shlex.split(args.format(**ws))
    result = CliRunner().invoke(app, argv)
    lines = _lines(result)
    message = lines[0] if lines else ""
    shown = message.replace(ws["ws"], "WS").replace(f":{ws['busy_port']} ", ":PORT ")  # the table stays the same
    reliability.record_bad_input(verb, args, result.exit_code, len(lines), shown)
    assert result.exit_code == 2, result.output
    assert len(lines) == 1 and message.startswith("error: "), result.output
    assert "Traceback" not in result.output and "<buffer>" not in message and "internal error" not in message
    for fragment in fragments:
        assert fragment in message, (fragment, message)
    assert _snapshot(root) == before, "something was left behind"
    assert not list(Path(UNWRITABLE).parent.glob(".aeromap*"))


def test_multi_file_inspect_reports_each_failure_and_goes_on(ws, data_dir_module):
    files = [f"{ws['ws']}/missing.pcap", str(data_dir_module / VLP), f"{ws['ws']}/random.bin", ws["mip"]]
    result = CliRunner().invoke(app, ["inspect", "--json", *files])
    assert result.exit_code == 2
    import json

    rows = [json.loads(line) for line in result.stdout.splitlines()]
    assert [r["format"] for r in rows] == [None, "pcap", None, "mip"]
    assert "No such file" in rows[0]["error"] and "missing.pcap" in rows[0]["error"]
    human = CliRunner().invoke(app, ["inspect", *files])
    errors = [line for line in human.output.splitlines() if line.startswith("error: ")]
    assert len(errors) == 2 and "mip" in human.stdout and human.exit_code == 2


def test_usage_errors_are_one_line_on_stderr_of_a_real_process(ws):
    """The console script itself (not the in-process runner): stderr holds the one line, stdout nothing."""
    for args in (f"inspect {ws['ws']}/missing.pcap",):  # in-process runs cover the rest: the same code says it
        p = subprocess.run([sys.executable, "-m", "aeromap.cli.main", *shlex.split(args)], capture_output=True,
                           text=True, timeout=120)
        assert p.returncode == 2 and p.stdout == "", (args, p.stdout, p.stderr)
        assert len(p.stderr.splitlines()) == 1 and p.stderr.startswith("error: "), (args, p.stderr)


def test_a_capture_of_an_unsupported_link_type_is_reported_as_errors(ws, tmp_path, data_dir_module):
    import json

    data = bytearray((data_dir_module / VLP).read_bytes()[:300_000])
    data[20:24] = (147).to_bytes(4, "little")  # LINKTYPE_USER0: nothing aeromap can unwrap
    (tmp_path / "user0.pcap").write_bytes(bytes(data))
    r = CliRunner().invoke(app, ["inspect", "--json", str(tmp_path / "user0.pcap")])
    s = json.loads(r.stdout)
    assert s["skipped"]["unsupported_link_type"] == s["errors"] - s["skipped"].get("truncated", 0) > 200
    assert s["records"] == 0


def test_legal_but_surprising_values_are_warned_about(tmp_path):
    r = CliRunner().invoke(app, ["simulate", str(tmp_path / "f"), "--duration", "1", "--no-lidar", "--gnss-outage",
                                 "5:6"])
    assert r.exit_code == 0 and "warning: --gnss-outage 5:6 starts after the flight's end (1.0 s): no effect" in \
        r.output
