"""Loopback soak of the recorder: emulated lidar, IMU and GNSS at their real rates, then count losses.

Run: ``python bench/soak.py [--seconds 300]``

The lidar sends 1508 data packets/s (dual return) plus position packets at the VLP-16's
rate, the IMU 250 MIP packets/s (plus filter packets), the GNSS 20 epochs/s of NovAtel
logs, all from a simulated flight, for ``--seconds``. The recorder runs in this process
(threads), as ``aeromap record`` does. Prints packets/bytes sent and recorded per sensor
(loss must be zero), the recorder's CPU use, and its peak memory.
"""

from __future__ import annotations

import argparse
import resource
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _free_udp_ports(n):
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def soak(seconds: float, tmp: Path, echo=print) -> dict:
    from aeromap.field.emulators import ImuEmulator, LidarEmulator, SerialEmulator, novatel_chunks
    from aeromap.field.recorder import Recorder
    from aeromap.formats import pcap
    from aeromap.pipeline.simulate import SimulationSpec, run
    from aeromap.rig import Rig, dump_flight_toml

    sim = tmp / "sim"
    rig = Rig()
    rig.lidar.return_mode = "dual"
    source_s = min(seconds, 20.0)
    run(SimulationSpec(duration_s=source_s, rig=rig, seed=1), sim)
    rig.lidar.data_port, rig.lidar.position_port = _free_udp_ports(2)
    rig.imu.port, rig.gnss.port = str(tmp / "imu"), str(tmp / "gnss")
    rig_file = tmp / "rig.toml"
    rig_file.write_text(dump_flight_toml(rig, {}))
    loops = int(np.ceil(seconds / source_s))
    lidar = LidarEmulator(sim / "raw/lidar.pcap", data_port=rig.lidar.data_port,
                          position_port=rig.lidar.position_port, loop=loops)
    imu = ImuEmulator(tmp / "imu", (sim / "raw/imu.mip").read_bytes() * loops)
    gnss_data = (sim / "raw/gnss.novatel").read_bytes()
    chunks, times = novatel_chunks(gnss_data, 20.0)
    span = times[-1] + 0.05
    gnss = SerialEmulator(tmp / "gnss", gnss_data * loops,
                          np.concatenate([times + k * span for k in range(loops)]),
                          [(off + k * len(gnss_data), n) for k in range(loops) for off, n in chunks])
    rec = Recorder(rig_file, tmp / "flights", serial=True, host="127.0.0.1", echo=lambda m: None)
    rec.start()
    while not (rec.counters["imu"]["connected"] and rec.counters["gnss"]["connected"]):
        time.sleep(0.05)
    cpu0 = time.process_time()
    t0 = time.perf_counter()
    workers = [threading.Thread(target=em) for em in (lidar.run, imu.stream, gnss.stream)]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    time.sleep(0.5)
    wall = time.perf_counter() - t0
    cpu = time.process_time() - cpu0
    rec.stop()
    for em in (imu, gnss):
        em.close()
    buf = np.fromfile(rec.folder / "raw/lidar.pcap", np.uint8)
    packets, _ = pcap.read_all(buf)
    recorded = {"lidar": len(packets), "imu": (rec.folder / "raw/imu.mip").stat().st_size,
                "gnss": (rec.folder / "raw/gnss.novatel").stat().st_size}
    sent = {"lidar": lidar.sent, "imu": len(imu.sent), "gnss": len(gnss.sent)}
    same = {"imu": (rec.folder / "raw/imu.mip").read_bytes() == bytes(imu.sent),
            "gnss": (rec.folder / "raw/gnss.novatel").read_bytes() == bytes(gnss.sent)}
    result = {"seconds": wall, "sent": sent, "recorded": recorded, "identical": same,
              "device_overflow_bytes": imu.overflow + gnss.overflow,
              "lidar_packets_per_s": lidar.sent / wall, "cpu_fraction_incl_emulators": cpu / wall,
              "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    echo(f"soak {wall:.0f} s: lidar sent {sent['lidar']} packets ({result['lidar_packets_per_s']:.0f}/s), recorded "
         f"{recorded['lidar']}; imu sent {sent['imu']} B, recorded {recorded['imu']} B (identical {same['imu']}); "
         f"gnss sent {sent['gnss']} B, recorded {recorded['gnss']} B (identical {same['gnss']}); bytes the "
         f"devices could not hand over (recorder too slow): {result['device_overflow_bytes']}")
    echo(f"process CPU {100 * cpu / wall:.0f} % of one core (recorder and the three emulators together), "
         f"peak RSS {result['peak_rss_mb']:.0f} MB")
    return result


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=300.0)
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT / "src"))
    with tempfile.TemporaryDirectory() as tmp:
        soak(args.seconds, Path(tmp))


if __name__ == "__main__":
    main()
