"""Benchmark the trajectory filters: speed, memory, and accuracy on the real drive and on simulated platforms, next to the peers, in one run.

Run: ``pip install -e ".[bench]" && python bench/trajectory.py [--baseline REV] [--kf-gins BIN] [--gnss-imu DIR]``

1. Speed: ``ins`` forward + RTS smoother + per-sample outputs over one hour of 250 Hz IMU with
   20 Hz GNSS on one core (a rig at rest with sensor noise: the cost per sample does not depend on
   motion), wall and CPU time (the machine is shared: CPU time is the steadier figure).
2. End to end: ``aeromap trajectory`` on simulated flights of 6 min and 1 h (survey, no lidar),
   wall, CPU and peak RSS of the process, and the peak's growth per hour of flight; with
   ``--baseline REV`` the same runs with the code of that git revision, in the same run.
3. The real car drive (``tests/data/gnss_imu``) imported *without* a time offset, GNSS withheld
   in 11 windows of 15 s (``--outages 40:45:15``), scored on the 652 held-out RTK fixes by
   ``aeromap evaluate``: aeromap with its defaults only (forward and smoothed; time offset, heading,
   noise found from the data), and the peers: KF-GINS (i2Nav-WHU, C++; give its binary) with the
   data's README noise, its initial attitude from our alignment and the GNSS file without the
   withheld epochs; GNSS_IMU (rtklibexplorer, Python; give its checkout with ``imu_1934_sf.csv``
   converted by its own script), forward and with its velocity matching.
4. Simulated platforms with the defaults only: a survey flown sideways (crab), a hand-held walk,
   a reversing car (no IMU attitude output: the heading comes from the data), a survey whose GNSS
   is 0.15 s late and one whose IMU is 20x noisier than its rig file says: heading found at the
   start, heading error 10 s after the motion starts, forward and smoothed errors against the
   truth, NEES, and outages of 10 s every 30 s (error and NEES in them).
5. kf18 against the same filter written with filterpy's KalmanFilter on a simulated flight
   (same model, same measurements, no gating), with the states compared.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests/data/gnss_imu"
OUTAGES = "40:45:15"


def speed_one_hour(hours: float = 1.0) -> None:
    from aeromap.nav import ins
    from aeromap.nav.config import InsConfig
    from aeromap.nav.states import initial_covariance
    from aeromap.nav.strapdown import OMEGA_IE, gravity

    rate, grate = 250.0, 20.0
    n = int(hours * 3600 * rate)
    rng = np.random.default_rng(0)
    lat, lon, h = np.radians(50.1), np.radians(14.4), 200.0
    t = 1.4e9 + np.arange(n) / rate
    w_ie = OMEGA_IE * np.array([np.cos(lat), 0.0, -np.sin(lat)])
    gyro = w_ie + 2e-4 + rng.normal(0, 6.7e-3, (n, 3))
    acc = np.array([0.0, 0.0, -gravity(lat, h)]) + 0.01 + rng.normal(0, 6.7e-3, (n, 3))
    m = int(hours * 3600 * grate)
    tg = t[0] + np.arange(m) / grate
    llh = np.tile([lat, lon, h], (m, 1)) + rng.normal(0, 1, (m, 3)) * np.array([0.33 / 6.4e6, 0.33 / 4.1e6, 0.33])
    var = np.full((m, 3), 0.33 ** 2)
    gnss = ins.GnssArrays(tg, llh, var, var, np.zeros_like(var), np.ones_like(var), np.ones(m), np.ones(m, bool),
                          np.full((m, 3), np.nan),
                          np.full((m, 3), 0.01))
    cfg = InsConfig(gyro_arw=6.7e-3 / np.sqrt(rate), accel_vrw=6.7e-3 / np.sqrt(rate), lever_gnss_body=(0, 0, -0.25))
    kcfg = cfg.kernel(0, 0.01)
    P = initial_covariance(0.5, 0.3, np.radians(2), np.radians(5), 1e-3, 0.05, 0.3, 1e-3)
    init = ins.InsInit(0, np.array([lat, lon, h]), np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3), 0.0, 0.0, P, {})
    flags = np.zeros(m, np.int64)

    def run(k):
        imu = ins.ImuArrays(t[:k], gyro[:k], acc[:k], np.zeros(k, bool), np.zeros((0, 3)))
        fp = ins.ForwardPass(kcfg, imu, gnss, init, flags)
        fp.advance()
        nodes = fp.nodes()
        sm = ins.smooth(nodes, fp.store)
        for _ in ins.sample_chunks(imu, nodes, sm):
            pass
        return len(nodes.t)

    run(5000)  # compile outside the timing
    w0, c0 = time.perf_counter(), time.process_time()
    nodes = run(n)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    print(f"[speed] ins forward + RTS smoother + per-sample outputs, {hours:g} h of {rate:g} Hz IMU + {grate:g} Hz "
          f"GNSS ({n} samples, {nodes} nodes), one core: wall {wall:.2f} s = {hours * 3600 / wall:.0f}x real time, "
          f"CPU {cpu:.2f} s = {hours * 3600 / cpu:.0f}x")


def _run_cli(args, pythonpath: str) -> dict:
    """Run ``aeromap ARGS`` in a process of its own under GNU time: wall, CPU (user + system) and
    peak RSS (a child's own: measured after its exec, not the forked image of this process)."""
    env = {**os.environ, "PYTHONPATH": pythonpath, "NUMBA_NUM_THREADS": "1"}
    with tempfile.NamedTemporaryFile("r", suffix=".time") as report:
        t0 = time.perf_counter()
        out = subprocess.run(["/usr/bin/time", "-o", report.name, "-f", "%M %U %S", sys.executable, "-c",
                              "from aeromap.cli.main import app; app()", *args], env=env, capture_output=True,
                             text=True)
        wall = time.perf_counter() - t0
        if out.returncode != 0:
            raise RuntimeError(f"aeromap {' '.join(args)} failed: {(out.stdout + out.stderr)[-800:]}")
        rss_kb, user, system = report.read().split()[-3:]
    return {"wall": wall, "cpu": float(user) + float(system), "rss_mb": float(rss_kb) / 1024}


def end_to_end(tmp: Path, baseline: str | None) -> None:
    """``aeromap trajectory`` on 6-min and 1-h simulated flights: this code, and ``baseline`` if given."""
    trees = {"this": str(ROOT / "src")}
    if baseline:
        old = tmp / "baseline"
        old.mkdir()
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", baseline, "src"], capture_output=True, check=True)
        subprocess.run(["tar", "-x", "-C", str(old)], input=archive.stdout, check=True)
        trees[baseline] = str(old / "src")
    flights = {}
    writer = trees[baseline] if baseline else trees["this"]  # the older code's flight.toml both can read
    for minutes in (6, 60):
        f = tmp / f"sim_{minutes}min"
        _run_cli(["simulate", str(f), "--duration", str(minutes * 60), "--no-lidar", "--seed", "1"], writer)
        flights[minutes] = f
    for name, tree in trees.items():
        _run_cli(["trajectory", str(flights[6]), "--out", str(tmp / "warm.parquet")], tree)  # numba caches
        r = {m: _run_cli(["trajectory", str(f), "--out", str(tmp / f"{name}_{m}.parquet")], tree)
             for m, f in flights.items()}
        slope = (r[60]["rss_mb"] - r[6]["rss_mb"]) / 0.9
        print(f"[end to end] {name}: 1 h of 250 Hz IMU + 20 Hz GNSS: wall {r[60]['wall']:.1f} s, CPU "
              f"{r[60]['cpu']:.1f} s = {3600 / r[60]['cpu']:.0f}x real time; peak RSS {r[6]['rss_mb']:.0f} MB (6 min) "
              f"-> {r[60]['rss_mb']:.0f} MB (1 h): {slope:.0f} MB per hour of flight")


def _import_drive(tmp: Path) -> Path:
    """The drive imported as it comes: no time offset (the filter finds it)."""
    from typer.testing import CliRunner

    from aeromap.cli.main import app
    from aeromap.rigs import shipped

    out = tmp / "drive"
    r = CliRunner().invoke(app, ["import", "imu-csv", str(DATA / "drive_0708_imu_1934.csv"), "--tag",
                                 str(DATA / "drive_0708_imu_1934.csv.tag"), "--gnss",
                                 str(DATA / "drive_0708_gnss_1934_sf.pos"), "--rig", str(shipped("drive_0708")),
                                 "--out", str(out)])
    assert r.exit_code == 0, r.output
    return out


def _score(traj_path: Path, flight: Path) -> dict:
    from aeromap.pipeline import evaluate
    from aeromap.pipeline.trajectory import Outages

    return evaluate.evaluate(traj_path, flight / "raw/gnss.pos", flight=flight, outages=Outages.parse(OUTAGES))


def _write_peer_trajectory(path: Path, flight: Path, t, lat, lon, h, rpy, point_lever_body) -> Path:
    """A peer's solution as an aeromap trajectory table of the body origin (its point: ``point_lever_body``)."""
    from aeromap import frames
    from aeromap.pipeline.tables import write_table
    from aeromap.pipeline.trajectory import sidecars

    origin = (lat[0], lon[0], h[0])
    C = frames.euler_to_dcm(rpy[:, 0], rpy[:, 1], rpy[:, 2])
    body = frames.geodetic_to_ned(lat, lon, h, *origin) - C @ np.asarray(point_lever_body, np.float64)
    blat, blon, bh = frames.ned_to_geodetic(body, *origin)
    write_table(path, {"t_gps": t, "lat": blat, "lon": blon, "h": bh, "roll": rpy[:, 0], "pitch": rpy[:, 1],
                       "yaw": rpy[:, 2]})
    sidecars(path)[1].write_text(json.dumps({"flight": str(flight)}))
    return path


def _line(name: str, s: dict, wall: float, note: str = "") -> str:
    return (f"  {name:<34} h RMS {s['outage_h_rmse_m']:6.2f} m  p95 {s['outage_h_p95_m']:6.2f}  max "
            f"{s['outage_h_max_m']:6.2f}  v RMS {s['outage_v_rmse_m']:5.2f} m  wall {wall:6.2f} s {note}")


def drive(tmp: Path, kf_gins: str | None, gnss_imu: str | None) -> None:
    from aeromap.pipeline import trajectory as tr

    flight = _import_drive(tmp)
    spec = tr.Outages.parse(OUTAGES)
    tr.compute(flight, outages=spec, smooth=False)  # compile
    rows, results = [], {}
    for smooth in (False, True):
        t0 = time.perf_counter()
        product = tr.compute(flight, smooth=smooth, outages=spec)
        path = tr.write(product, tmp / f"aeromap_{smooth}.parquet")
        wall = time.perf_counter() - t0
        s = _score(path, flight)
        results["aeromap_smooth" if smooth else "aeromap_forward"] = (s, wall)
        m = product.meta
        rows.append(_line(f"aeromap ins {'+ RTS smoother' if smooth else 'forward'} (defaults)", s, wall,
                          f"NEES {s['outage_nees_mean']:.2f} (band {s['outage_nees_band95'][0]:.2f}-"
                          f"{s['outage_nees_band95'][1]:.2f})"))
    print(f"  found: time offset {m['time_offset_s'] * 1e3:.1f} ± {m['time_offset_sd_s'] * 1e3:.1f} ms at the start, "
          f"drift {m['time_offset_drift_ppm']:.0f} ± {m['time_offset_drift_sd_ppm']:.0f} ppm ({m['time_offset']}); "
          f"GNSS velocity lag {m['gnss_velocity_lag']['lag'] * 1e3:.1f} ms; heading {m['heading_init']['yaw_deg']:.2f} "
          f"± {m['heading_init']['sd_deg']:.2f} deg ({m['heading_init']['method']}); noise {m['noise_used']['source']}; "
          f"health {m['health']['status']}, {m['health']['rejected_fraction'] * 100:.2f} % of epochs rejected, "
          f"velocity NIS {m['vel_nis_mean']:.2f}")
    if kf_gins:
        s, wall = run_kf_gins(Path(kf_gins), flight, tmp, spec, m["heading_init"]["yaw_deg"])
        results["kf_gins"] = (s, wall)
        rows.append(_line("KF-GINS forward (-0.125 s given)", s, wall, "(its process, reading and writing text)"))
    if gnss_imu:
        for vel_match in (False, True):
            s, wall = run_gnss_imu(Path(gnss_imu), flight, tmp, vel_match)
            results[f"gnss_imu_{vel_match}"] = (s, wall)
            rows.append(_line(f"GNSS_IMU {'velocity matching' if vel_match else 'forward'}", s, wall))
    print(f"[drive] real car drive imported without a time offset, GNSS withheld {OUTAGES} "
          f"({results['aeromap_forward'][0]['held_out_epochs']} held-out fixes):")
    print("\n".join(rows))
    fwd, sm = results["aeromap_forward"][0]["outage_h_rmse_m"], results["aeromap_smooth"][0]["outage_h_rmse_m"]
    peers_fwd = [results[k][0]["outage_h_rmse_m"] for k in ("kf_gins", "gnss_imu_False") if k in results]
    if peers_fwd:
        print(f"  ratio aeromap forward / best peer forward: {fwd / min(peers_fwd):.2f}")
    if "gnss_imu_True" in results:
        print(f"  ratio aeromap smoother / GNSS_IMU velocity matching: "
              f"{sm / results['gnss_imu_True'][0]['outage_h_rmse_m']:.2f}")


PLATFORM_CASES = (("crab (survey flown sideways)", ["--mission", "crab", "--no-imu-attitude"]),
                  ("walk (hand-held, 40 deg off the path)", ["--mission", "walk", "--no-imu-attitude"]),
                  ("vehicle (reversing car)", ["--mission", "vehicle", "--no-imu-attitude"]),
                  ("survey, GNSS 0.15 s late", ["--duration", "120", "--gnss-latency", "0.15"]),
                  ("survey, IMU 20x its rig's noise", ["--duration", "120", "--imu-noise-factor", "20"]))


def platforms(tmp: Path) -> None:
    from typer.testing import CliRunner

    from aeromap import frames
    from aeromap.cli.main import app
    from aeromap.pipeline import evaluate
    from aeromap.pipeline import trajectory as tr
    from aeromap.pipeline.tables import read_table

    print("[platforms] simulated, defaults only: heading at the start (error / sd), heading error 10 s after the "
          "motion starts (forward), time offset found, position and yaw RMS against the truth, NEES; outages of "
          "10 s every 30 s:")
    spec = tr.Outages.parse("20:30:10:10")
    for k, (name, args) in enumerate(PLATFORM_CASES):
        flight = tmp / f"platform_{k}"
        r = CliRunner().invoke(app, ["simulate", str(flight), "--no-lidar", "--seed", "1", *args])
        assert r.exit_code == 0, r.output
        truth = read_table(flight / "truth/trajectory.parquet")
        speed = np.hypot(truth["vn"], truth["ve"])
        t10 = truth["t_gps"][np.argmax(speed > 0.1)] + 10.0
        scores = {}
        for smooth, outages in ((False, None), (True, None), (False, spec), (True, spec)):
            p = tr.compute(flight, smooth=smooth, outages=outages, time_scale="imu")
            path = tr.write(p, flight / f"products/b_{smooth}_{outages is not None}.parquet")
            s = evaluate.evaluate(path, flight / "truth/trajectory.parquet", flight=flight, outages=outages)
            if outages is None and not smooth:
                cols = read_table(path)
                i, j = np.searchsorted(cols["t_gps"], t10), np.searchsorted(truth["t_gps"], t10)
                s["yaw10"] = float(np.degrees(frames.wrap_angle(cols["yaw"][i] - truth["yaw"][j])))
                m = p.meta
                yaw0 = truth["yaw"][np.searchsorted(truth["t_gps"], cols["t_gps"][0])]
                h = m["heading_init"]
                s["yaw0"] = float(np.degrees(frames.wrap_angle(np.radians(h["yaw_deg"]) - yaw0)))
                s["meta"] = m
            scores[(smooth, outages is not None)] = s
        f, sm, fo, so = scores[(False, False)], scores[(True, False)], scores[(False, True)], scores[(True, True)]
        m = f["meta"]
        print(f"  {name:<36} heading {m['heading_init']['method']} {f['yaw0']:+.2f} deg (sd "
              f"{m['heading_init']['sd_deg'] or 0:.2f}), at +10 s {f['yaw10']:+.2f} deg; time offset "
              f"{m['time_offset_s'] * 1e3:.1f} ± {m['time_offset_sd_s'] * 1e3:.1f} ms; h RMS fwd {f['pos_rmse_h_m']:.3f} "
              f"RTS {sm['pos_rmse_h_m']:.3f} m, yaw RMS fwd {f['yaw_rmse_deg']:.2f} RTS {sm['yaw_rmse_deg']:.2f} deg, "
              f"NEES fwd {f['nees_mean']:.2f} RTS {sm['nees_mean']:.2f} (band {sm['nees_band95'][0]:.2f}-"
              f"{sm['nees_band95'][1]:.2f}); outages h RMS fwd {fo['outage_h_rmse_m']:.3f} RTS "
              f"{so['outage_h_rmse_m']:.3f} m, NEES fwd {fo['outage_nees_mean']:.2f} RTS {so['outage_nees_mean']:.2f} "
              f"(band {fo['outage_nees_band95'][0]:.2f}-{fo['outage_nees_band95'][1]:.2f}); noise: {_matching(m)}")


def _matching(meta: dict) -> str:
    """The variance matching's factors (sd) in one phrase."""
    vm = meta["noise_used"].get("variance_matching") or {}
    if "accel_scale" not in vm:  # an older tree (--baseline): one factor
        return f"one factor {np.sqrt(vm['scale']):.2f}" if vm.get("scale") else "not matched"
    fit = vm.get("fit") or {}
    return (f"{vm['method']}: accel x{np.sqrt(vm['accel_scale']):.2f}, gyro x{np.sqrt(vm['gyro_scale']):.2f} (sd) over "
            f"{vm['gaps']} gaps; fit: {fit.get('reason', '')}")


def run_kf_gins(binary: Path, flight: Path, tmp: Path, spec, yaw_deg: float) -> tuple[dict, float]:
    from dataclasses import replace

    from aeromap import frames, timebase
    from aeromap.nav.config import build_config
    from aeromap.pipeline import trajectory as tr
    from aeromap.pipeline.navdata import load_gnss, load_imu
    from aeromap.rig import load_flight_toml

    rig, _ = load_flight_toml(flight / "flight.toml")
    imu, gnss = load_imu(flight, rig), load_gnss(flight, rig)
    imu = replace(imu, t=imu.t - 0.125)  # its authors' logging delay: KF-GINS estimates no time offset
    cfg = build_config(rig, time_offset="off")
    withheld = tr.in_windows(gnss.t, spec.windows(gnss.t[0], gnss.t[-1]))
    meas, _, _ = tr.gnss_measurements(gnss, cfg, withheld)
    rate = 1.0 / np.median(np.diff(imu.t[:2000]))
    init = tr.with_heading(tr.level_start(imu, meas, tr.rest_mask(imu, meas), cfg, rate), np.radians(yaw_deg),
                           cfg.yaw_sd0, cfg.lever_gnss_body)
    work = tmp / "kfgins"
    work.mkdir()
    week, tow = timebase.gps_to_week_tow(imu.t[0])
    week = float(week)
    tow = imu.t - week * timebase.SECONDS_PER_WEEK
    dt = np.diff(imu.t, prepend=imu.t[0] - 0.01)
    np.savetxt(work / "imu.txt", np.column_stack([tow, imu.gyro_body * dt[:, None], imu.accel_body * dt[:, None]]),
               fmt="%.9f")
    use = meas.use
    np.savetxt(work / "gnss.txt", np.column_stack([gnss.t[use] - week * timebase.SECONDS_PER_WEEK, np.degrees(gnss.llh[use, 0]),
                                                   np.degrees(gnss.llh[use, 1]), gnss.llh[use, 2],
                                                   np.sqrt(meas.var[use])]), fmt="%.9f")
    roll, pitch, yaw = np.degrees(frames.dcm_to_euler(init.C_body_to_ned))
    lever = gnss.lever_body - imu.lever_body
    imu_llh = init.llh
    t_start = imu.t[init.i0] - week * timebase.SECONDS_PER_WEEK
    cfg = f"""imupath: "{work / 'imu.txt'}"
gnsspath: "{work / 'gnss.txt'}"
outputpath: "{work}"
imudatalen: 7
imudatarate: 100
starttime: {t_start:.3f}
endtime: -1
initpos: [{np.degrees(imu_llh[0]):.10f}, {np.degrees(imu_llh[1]):.10f}, {imu_llh[2]:.4f}]
initvel: [0.0, 0.0, 0.0]
initatt: [{roll:.4f}, {pitch:.4f}, {yaw:.4f}]
initgyrbias: [{', '.join(f'{v:.3f}' for v in np.degrees(init.gyro_bias) * 3600)}]
initaccbias: [0, 0, 0]
initgyrscale: [0, 0, 0]
initaccscale: [0, 0, 0]
initposstd: [0.05, 0.05, 0.1]
initvelstd: [0.05, 0.05, 0.05]
initattstd: [1.0, 1.0, 2.0]
imunoise:
  arw: [0.228, 0.228, 0.228]
  vrw: [0.0412, 0.0412, 0.0412]
  gbstd: [5.8, 5.8, 5.8]
  abstd: [290.0, 290.0, 290.0]
  gsstd: [1000.0, 1000.0, 1000.0]
  asstd: [1000.0, 1000.0, 1000.0]
  corrtime: 1.0
antlever: [{lever[0]:.3f}, {lever[1]:.3f}, {lever[2]:.3f}]
"""
    (work / "kf-gins.yaml").write_text(cfg)
    t0 = time.perf_counter()
    out = subprocess.run([str(binary), str(work / "kf-gins.yaml")], capture_output=True, text=True, cwd=work)
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        raise RuntimeError(f"KF-GINS failed: {out.stdout[-500:]} {out.stderr[-500:]}")
    m = re.search(r"Cost ([0-9.]+) s", out.stdout)
    if m:
        print(f"  (KF-GINS reports {float(m.group(1)):.2f} s of processing; {wall:.2f} s wall including its I/O)")
    nav = np.loadtxt(work / "KF_GINS_Navresult.nav")
    t = week * timebase.SECONDS_PER_WEEK + nav[:, 1]  # its week column is 0: it only knows the seconds of week we gave it
    rpy = np.radians(nav[:, 8:11])
    path = _write_peer_trajectory(tmp / "kf_gins.parquet", flight, t, np.radians(nav[:, 2]), np.radians(nav[:, 3]),
                                  nav[:, 4], rpy, imu.lever_body)
    return _score(path, flight), wall


def run_gnss_imu(checkout: Path, flight: Path, tmp: Path, vel_match: bool) -> tuple[dict, float]:
    from aeromap import timebase

    src = tmp / f"gnss_imu_{vel_match}"
    shutil.copytree(checkout, src, ignore=shutil.ignore_patterns(".git", "gnss_imu_*.pos"))
    cfg = (src / "src/drive_config.py").read_text()
    cfg = re.sub(r"^vel_match = \w+", f"vel_match = {vel_match}", cfg, flags=re.M)
    cfg = re.sub(r"^plot_results = \w+", "plot_results = False", cfg, flags=re.M)
    cfg = re.sub(r"^plot_bias_data = \w+", "plot_bias_data = False", cfg, flags=re.M)
    (src / "src/drive_config.py").write_text(cfg)
    main = (src / "src/GNSS_IMU.py").read_text().replace("r'..\\data\\drive_0708'", "'../data/drive_0708'")
    (src / "src/GNSS_IMU.py").write_text(main)
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "GNSS_IMU.py"], cwd=src / "src", capture_output=True, text=True,
                         env={**os.environ, "MPLBACKEND": "Agg"})
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        raise RuntimeError(f"GNSS_IMU failed: {out.stderr[-800:]}")
    # its output: RTKLIB .pos columns plus three Euler angles (rad) at the end of each line
    rows = [ln.split() for ln in (src / "data/drive_0708/gnss_imu_1934_sf.pos").read_text().splitlines()
            if ln.strip() and not ln.startswith("%")]
    stamps = np.array([f"{r[0].replace('/', '-')}T{r[1]}" for r in rows], "datetime64[ns]")
    t = timebase.civil_to_gps(stamps.astype(np.int64) / 1e9, "GPST")
    vals = np.array([[float(v) for v in r[2:]] for r in rows])
    sol = {"t_gps": t, "lat_deg": vals[:, 0], "lon_deg": vals[:, 1], "h": vals[:, 2]}
    rpy = vals[:, -3:]
    from aeromap.rig import load_flight_toml

    lever = load_flight_toml(flight / "flight.toml")[0].gnss.antenna.lever_arm_m  # it outputs the antenna
    path = _write_peer_trajectory(tmp / f"gnss_imu_{vel_match}.parquet", flight, sol["t_gps"],
                                  np.radians(sol["lat_deg"]), np.radians(sol["lon_deg"]), sol["h"], rpy, lever)
    return _score(path, flight), wall


def filterpy_comparison(tmp: Path, duration: float = 120.0) -> None:
    from typer.testing import CliRunner

    from aeromap.cli.main import app
    from aeromap.nav import linear_kf
    from aeromap.nav.config import build_config
    from aeromap.pipeline import trajectory as tr
    from aeromap.pipeline.navdata import load_gnss, load_imu
    from aeromap.rig import load_flight_toml

    flight = tmp / "sim"
    r = CliRunner().invoke(app, ["simulate", str(flight), "--duration", str(duration), "--no-lidar", "--seed", "2"])
    assert r.exit_code == 0, r.output
    rig, meta = load_flight_toml(flight / "flight.toml")
    imu, gnss = load_imu(flight, rig), load_gnss(flight, rig)
    opt = linear_kf.options_from_rig(rig, "kf18")
    opt.gate_chi2 = 1e30
    meas, flags, _ = tr.gnss_measurements(gnss, build_config(rig), np.zeros(len(gnss.t), bool))
    origin = (np.radians(meta["origin_lat_deg"]), np.radians(meta["origin_lon_deg"]), meta["origin_h_m"])
    t_ours = float("inf")
    for _ in range(5):  # the first run also compiles nothing (cache) but warms memory; best of five
        t0 = time.perf_counter()
        ours = linear_kf.run_batch("kf18", imu.t, imu.gyro_body, imu.accel_body, imu.rpy, meas, flags,
                                   gnss.lever_body, origin, opt)
        t_ours = min(t_ours, time.perf_counter() - t0)
    t_fp = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        kf, L = _filterpy_kf18(imu, gnss, meas, opt, origin, ours)
        t_fp = min(t_fp, time.perf_counter() - t0)
    diff = np.abs(kf.x.ravel()[L["pos"]] - ours["state_last"][L["pos"]]).max()
    print(f"[kf18] {len(ours['t'])} prediction steps ({duration:g} s at {opt.predict_rate_hz:g} Hz), best of runs, "
          f"measurement mapping included in both: aeromap {t_ours * 1e3:.1f} ms, filterpy KalmanFilter "
          f"{t_fp * 1e3:.0f} ms: ratio {t_fp / t_ours:.0f}x; final position difference {diff:.2e} m")


def _filterpy_kf18(imu, gnss, meas, opt, origin, ours):
    """kf18 written with filterpy: same grid, F, Q, measurement mapping, diagonal R."""
    from filterpy.kalman import KalmanFilter

    from aeromap import frames
    from aeromap.nav import linear_kf
    from aeromap.nav.strapdown import gravity

    # the same filter with filterpy: same grid, same measurement mapping (done before timing), same F, Q, H, R
    L = linear_kf.KF18
    T = 1.0 / opt.predict_rate_hz
    F, Q = linear_kf.model("kf18", T, np.asarray(opt.intensity))
    grid = ours["t"]
    r_ = imu.rpy
    W = np.zeros((len(imu.t), 3, 3))
    sr, cr, tp, cp = np.sin(r_[:, 0]), np.cos(r_[:, 0]), np.tan(r_[:, 1]), np.cos(r_[:, 1])
    W[:, 0] = np.stack([np.ones_like(sr), sr * tp, cr * tp], 1)
    W[:, 1] = np.stack([np.zeros_like(sr), cr, -sr], 1)
    W[:, 2] = np.stack([np.zeros_like(sr), sr / cp, cr / cp], 1)
    rates = np.einsum("nij,nj->ni", W, imu.gyro_body)
    a_ned = np.einsum("nij,nj->ni", frames.euler_to_dcm(r_[:, 0], r_[:, 1], r_[:, 2]), imu.accel_body)
    a_ned[:, 2] += gravity(origin[0], origin[2])
    ant = frames.geodetic_to_ned(gnss.llh[:, 0], gnss.llh[:, 1], gnss.llh[:, 2], *origin)
    C_imu = frames.euler_to_dcm(r_[:, 0], r_[:, 1], r_[:, 2])
    H_imu = np.zeros((9, 18))
    H_imu[0:3, L["rate"]] = np.eye(3)
    H_imu[3:6, L["lin_acc"]] = np.eye(3)
    H_imu[6:9, L["euler"]] = np.eye(3)
    H_g = np.zeros((3, 18))
    H_g[:, L["pos"]] = np.eye(3)
    kf = KalmanFilter(dim_x=18, dim_z=9)
    kf.F, kf.Q = F, Q
    x0 = ours["state_first"].copy()
    kf.x = x0.reshape(18, 1)
    kf.P = np.eye(18)
    i = int(np.searchsorted(imu.t, grid[0]))
    j = int(np.searchsorted(gnss.t, grid[0]))
    kf.P[L["pos"], L["pos"]] = np.diag(meas.var[j])
    kf.P[L["euler"], L["euler"]] = np.eye(3) * max(opt.euler_var, np.radians(2) ** 2)
    for k in range(len(grid)):
        if k > 0:
            kf.predict()
        last = -1
        while i < len(imu.t) and imu.t[i] <= grid[k]:
            last = i
            i += 1
        if last >= 0:
            z = np.concatenate([rates[last], a_ned[last], r_[last]])
            Rm = np.diag(np.concatenate([np.full(3, opt.gyro_var), np.full(3, opt.accel_var), np.full(3, opt.euler_var)]))
            Rm[:3, :3] = np.diag(np.sum(W[last] ** 2, 1)) * opt.gyro_var
            kf.update(z.reshape(9, 1), R=Rm, H=H_imu)
        while j < len(gnss.t) and gnss.t[j] <= grid[k]:
            body = ant[j] - C_imu[max(i - 1, 0)] @ gnss.lever_body
            kf.update(body.reshape(3, 1), R=np.diag(meas.var[j]), H=H_g)
            j += 1
    return kf, L


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", help="git revision to run end to end next to this code (e.g. main, 966bf2b)")
    ap.add_argument("--kf-gins", help="path of the built KF-GINS binary")
    ap.add_argument("--gnss-imu", help="GNSS_IMU checkout with data/drive_0708/imu_1934_sf.csv")
    ap.add_argument("--hours", type=float, default=1.0)
    ap.add_argument("--skip-end-to-end", action="store_true", help="skip the 1-h simulated flights (slow)")
    ap.add_argument("--only", default="speed,end-to-end,drive,platforms,filterpy",
                    help="comma-separated sections to run (speed, end-to-end, drive, platforms, filterpy)")
    args = ap.parse_args()
    sections = set(args.only.split(","))
    unknown = sections - {"speed", "end-to-end", "drive", "platforms", "filterpy"}
    if unknown:
        ap.error(f"--only: unknown sections {sorted(unknown)}")
    if "speed" in sections:
        speed_one_hour(args.hours)
    with tempfile.TemporaryDirectory() as tmp:
        if "end-to-end" in sections and not args.skip_end_to_end:
            end_to_end(Path(tmp), args.baseline)
        if "drive" in sections:
            drive(Path(tmp), args.kf_gins, args.gnss_imu)
        if "platforms" in sections:
            platforms(Path(tmp))
        if "filterpy" in sections:
            filterpy_comparison(Path(tmp))


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT / "src"))
    main()
