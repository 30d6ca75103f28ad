"""In-field commands: ``record``, ``imu configure``, ``emulate lidar|imu|gnss``."""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
from pathlib import Path

import typer
from rich.console import Console
from rich.live import Live

from aeromap.cli.common import choice, number, port, warn
from aeromap.errors import ConfigError

imu_app = typer.Typer(no_args_is_help=True, help="The IMU's MIP command service.")
emulate_app = typer.Typer(no_args_is_help=True, help="Sensor emulators (no hardware needed).")

SENSOR_NAMES = ("lidar", "imu", "gnss")
INCOMPLETE_EXIT = 3


def record_cmd(rig: Path = typer.Option(..., "--rig", help="Rig / flight TOML (ports, baud rates)."),
               out: Path = typer.Option(..., "--out", help="Folder of flights: a new one per recording."),
               no_serial: bool = typer.Option(False, "--no-serial", help="Network sensors (lidar) only."),
               duration: float = typer.Option(None, parser=number(gt=0, unit="s"),
                                              help="Stop after this many seconds (default: Ctrl-C)."),
               status_port: int = typer.Option(None, parser=port(), help="Serve the live status as JSON on "
                                                                         "http://127.0.0.1:PORT/status."),
               quiet: bool = typer.Option(False, "--quiet", help="No live table (messages still logged)."),
               bridge_port: int = typer.Option(None, parser=port(),
                                               help="Forward the IMU's attitude/position packets to TCP clients on "
                                                    "this port (buffered while none is connected)."),
               bridge_buffer: int = typer.Option(10_000, parser=number(integer=True, ge=1),
                                                 help="Packets kept for an absent (or slow) bridge client."),
               bridge_host: str = typer.Option("127.0.0.1", help="Address the bridge listens on; any other than "
                                                                 "loopback needs --bridge-token or --bridge-allow."),
               bridge_token: str = typer.Option(None, envvar="AEROMAP_BRIDGE_TOKEN", show_envvar=True,
                                                help="Secret a bridge client must send as its first line."),
               bridge_allow: list[str] = typer.Option(None, help="Network allowed to use the bridge "
                                                                 "(192.168.1.0/24), repeatable."),
               bridge_clients: int = typer.Option(4, parser=number(integer=True, ge=1, le=64),
                                                  help="Bridge clients connected at once, at most."),
               allow_missing: list[str] = typer.Option(None, parser=choice(*SENSOR_NAMES),
                                                       help="Record even if this sensor cannot start (logged, "
                                                            "shown, exit code 3); repeatable.")):
    """Record every sensor's raw bytes into a new flight folder until Ctrl-C (or --duration).

    Every sensor must start, or nothing is recorded (exit 2) unless --allow-missing names it.
    Exit code 0: complete; 3: incomplete (a sensor missing, a thread restarted, a port unplugged,
    no lidar packet, disk full), the reasons in the log, the status and FOLDER/INCOMPLETE."""
    from aeromap.field import status as live
    from aeromap.field.bridge import TcpBridge
    from aeromap.field.recorder import Recorder

    con = Console()
    echo = lambda m: con.print(m, highlight=False)  # noqa: E731
    holder = {}
    with contextlib.ExitStack() as cleanup:  # servers bound before the folder exists; closed on any failure
        bridge = None
        if bridge_port:
            bridge = TcpBridge(bridge_port, host=bridge_host, buffer_packets=bridge_buffer, token=bridge_token,
                               allow=bridge_allow or (), max_clients=bridge_clients, log=echo)
            cleanup.callback(bridge.close)
        elif bridge_token or bridge_allow or bridge_host != "127.0.0.1":
            raise ConfigError("--bridge-host, --bridge-token and --bridge-allow need --bridge-port")
        if status_port:
            server = live.serve(lambda: holder["rec"].status(), status_port)
            cleanup.callback(server.shutdown)
        rec = holder["rec"] = Recorder(rig, out, serial=not no_serial, echo=echo, bridge=bridge,
                                       allow_missing=allow_missing or ())
        _run_recording(rec, duration, quiet, con)
    con.print(f"flight folder: {rec.folder}", highlight=False)
    if rec.incomplete:
        warn(f"recording INCOMPLETE: {'; '.join(rec.incomplete)} (see {rec.folder / 'session.log'})")
        raise typer.Exit(INCOMPLETE_EXIT)


def _run_recording(rec, duration: float | None, quiet: bool, con: Console) -> None:
    """Record until Ctrl-C, SIGTERM, --duration or a stop of the recorder itself (disk full)."""
    from aeromap.field import status as live

    stop, received = threading.Event(), []

    def on_signal(signum, frame):
        received.append(signum)
        stop.set()

    main = threading.current_thread() is threading.main_thread()
    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)} if main else {}
    rec.start()
    end = time.monotonic() + duration if duration else None
    try:
        with Live(live.render(rec.status()), console=con, refresh_per_second=1, transient=True,
                  auto_refresh=False) as view:
            while not stop.is_set() and not rec.stop_event.is_set() and (end is None or time.monotonic() < end):
                stop.wait(1.0 if end is None else max(0.0, min(1.0, end - time.monotonic())))
                if not quiet:
                    view.update(live.render(rec.status()), refresh=True)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if received:
            rec.stop("interrupted (Ctrl-C)" if received[0] == signal.SIGINT else "terminated (SIGTERM)")
        else:
            rec.stop(rec.stopped_because or "finished")


@imu_app.command("configure")
def configure_cmd(rig: Path = typer.Option(..., "--rig", help="Rig / flight TOML (IMU port, mounting, rates)."),
                  device: str = typer.Option(None, "--port", help="Serial port (default: the rig's)."),
                  timeout: float = typer.Option(0.25, parser=number(gt=0, le=60, unit="s"),
                                                help="Seconds to wait for each ACK."),
                  retries: int = typer.Option(5, parser=number(integer=True, ge=0, le=100),
                                              help="Resends before giving up on a command.")):
    """Run the IMU start-up sequence; every step must be acknowledged."""
    import serial

    from aeromap.field.imu_service import MipSession, configure
    from aeromap.rig import load_flight_toml

    con = Console()
    r, _ = load_flight_toml(rig)
    try:
        link = serial.Serial(device or r.imu.port, r.imu.baud, timeout=0.02)
    except OSError as e:  # pyserial's SerialException is one
        raise ConfigError(f"--port {device or r.imu.port}: cannot open it ({os.strerror(e.errno) if e.errno else e})"
                          ) from None
    with link:
        result = configure(MipSession(link, timeout_s=timeout, retries=retries,
                                      log=lambda m: con.print(f"[yellow]{m}[/yellow]", highlight=False)),
                           r, log=lambda m: con.print(m, highlight=False))
    con.print(f"configured: IMU {result['rates_hz']['imu']:g} Hz, filter {result['rates_hz']['filter']:g} Hz "
              f"({result['commands']} commands, {result['resends']} resends)", highlight=False)


@emulate_app.command("lidar")
def emulate_lidar_cmd(pcap: Path = typer.Option(..., "--pcap", help="Capture to replay (its UDP payloads)."),
                      loop: int = typer.Option(1, parser=number(integer=True, ge=1), help="Times to replay it."),
                      host: str = typer.Option("127.0.0.1", help="Destination address."),
                      data_port: int = typer.Option(2368, parser=port()),
                      position_port: int = typer.Option(8308, parser=port()),
                      speed: float = typer.Option(1.0, parser=number(gt=0, le=10_000),
                                                  help="Replay this many times faster than recorded.")):
    """A VLP-16 sending data and position packets over UDP at the recorded pace; exits when done."""
    from aeromap.field.emulators import LidarEmulator

    em = LidarEmulator(pcap, host=host, data_port=data_port, position_port=position_port, loop=loop, speed=speed)
    if not em.payloads:
        raise ConfigError(f"--pcap {pcap}: no UDP packet to the lidar ports (2368, 8308) to replay")
    t0 = time.perf_counter()
    sent = em.run()
    Console().print(f"sent {sent} packets in {time.perf_counter() - t0:.1f} s to {host}:{data_port}/{position_port}")


def _serve_serial(em, label: str, con: Console, vanish_every: float | None = None, vanish_for: float = 2.0) -> None:
    con.print(f"{label} on {em.link} -> {em.link.resolve()} (Ctrl-C to stop)", highlight=False)
    worker = threading.Thread(target=em.stream, daemon=True)
    worker.start()
    next_vanish = time.monotonic() + vanish_every if vanish_every else None
    try:
        while worker.is_alive():
            worker.join(0.2)
            if next_vanish is not None and time.monotonic() >= next_vanish:
                con.print(f"{label}: unplugged for {vanish_for:g} s", highlight=False)
                em.vanish(vanish_for)
                next_vanish = time.monotonic() + vanish_every
    except KeyboardInterrupt:
        pass
    finally:
        em.close()
    con.print(f"{label}: sent {len(em.sent)} bytes", highlight=False)


FRACTION = number(ge=0, le=1)
SPEED = number(gt=0, le=10_000)
PERIOD = number(gt=0, unit="s")


@emulate_app.command("imu")
def emulate_imu_cmd(mip_file: Path = typer.Option(..., "--mip", help="MIP stream to send (e.g. a flight's raw/imu.mip)."),
                    link: Path = typer.Option(Path("/tmp/aeromap-imu"), help="Symlink to the pseudo-terminal."),
                    speed: float = typer.Option(1.0, parser=SPEED),
                    drop_replies: float = typer.Option(0.0, parser=FRACTION, help="Fraction of ACKs lost."),
                    nack: list[str] = typer.Option([], help="Command name always NACKed (repeatable)."),
                    garble: float = typer.Option(0.0, parser=FRACTION, help="Fraction of reply bytes flipped."),
                    idle: bool = typer.Option(False, help="Start idle (stream after 'resume')."),
                    vanish_every: float = typer.Option(None, parser=PERIOD, help="Unplug every this many seconds."),
                    vanish_for: float = typer.Option(2.0, parser=PERIOD, help="Seconds each unplug lasts.")):
    """A 3DM-GX4-45 on a pseudo-terminal: streams MIP data and answers commands (with faults)."""
    from aeromap.field.emulators import ImuEmulator
    from aeromap.formats import mip

    data = mip_file.read_bytes()
    if not len(mip.parse(data).packet_offset):
        raise ConfigError(f"--mip {mip_file}: no MIP packet to stream")
    _serve_serial(ImuEmulator(link, data, speed=speed, drop_replies=drop_replies, nack=nack, garble=garble, idle=idle),
                  "IMU emulator", Console(), vanish_every, vanish_for)


@emulate_app.command("gnss")
def emulate_gnss_cmd(novatel_file: Path = typer.Option(..., "--novatel", help="NovAtel log to send."),
                     link: Path = typer.Option(Path("/tmp/aeromap-gnss"), help="Symlink to the pseudo-terminal."),
                     rate: float = typer.Option(20.0, parser=number(gt=0, le=1000, unit="Hz"),
                                                help="Records per second (paces the stream)."),
                     speed: float = typer.Option(1.0, parser=SPEED),
                     vanish_every: float = typer.Option(None, parser=PERIOD, help="Unplug every this many seconds."),
                     vanish_for: float = typer.Option(2.0, parser=PERIOD, help="Seconds each unplug lasts.")):
    """A NovAtel receiver on a pseudo-terminal streaming a recorded log."""
    from aeromap.field.emulators import SerialEmulator, novatel_chunks
    from aeromap.formats import novatel

    data = novatel_file.read_bytes()
    if not len(novatel.parse(data).frames["offset"]):
        raise ConfigError(f"--novatel {novatel_file}: no NovAtel frame to stream")
    chunks, times = novatel_chunks(data, rate)
    _serve_serial(SerialEmulator(link, data, times, chunks, speed=speed), "GNSS emulator", Console(), vanish_every,
                  vanish_for)
