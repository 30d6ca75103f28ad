"""In-field commands: ``record``, ``imu configure``, ``emulate lidar|imu|gnss``."""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path

import typer
from rich.console import Console
from rich.live import Live

from aeromap.cli.common import reported_errors

imu_app = typer.Typer(no_args_is_help=True, help="The IMU's MIP command service.")
emulate_app = typer.Typer(no_args_is_help=True, help="Sensor emulators (no hardware needed).")


def record_cmd(rig: Path = typer.Option(..., "--rig", help="Rig / flight TOML (ports, baud rates)."),
               out: Path = typer.Option(..., "--out", help="Folder of flights: a new one per recording."),
               no_serial: bool = typer.Option(False, "--no-serial", help="Network sensors (lidar) only."),
               duration: float = typer.Option(None, help="Stop after this many seconds (default: Ctrl-C)."),
               status_port: int = typer.Option(None, help="Serve the live status as JSON on "
                                                          "http://127.0.0.1:PORT/status."),
               quiet: bool = typer.Option(False, "--quiet", help="No live table (messages still logged)."),
               bridge_port: int = typer.Option(None, help="Forward the IMU's attitude/position packets to a TCP "
                                                          "client on this port (buffered while it is away)."),
               bridge_buffer: int = typer.Option(10_000, help="Packets kept for an absent bridge client.")):
    """Record every sensor's raw bytes into a new flight folder until Ctrl-C (or --duration)."""
    from aeromap.field import status as live
    from aeromap.field.recorder import Recorder

    from aeromap.field.bridge import TcpBridge

    con = Console()
    echo = lambda m: con.print(m, highlight=False)  # noqa: E731
    with reported_errors():
        bridge = TcpBridge(bridge_port, host="0.0.0.0", buffer_packets=bridge_buffer, log=echo) if bridge_port else None
        rec = Recorder(rig, out, serial=not no_serial, echo=echo, bridge=bridge)
    stop = threading.Event()
    previous = signal.signal(signal.SIGINT, lambda *_: stop.set())
    server = live.serve(rec.status, status_port) if status_port else None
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
        signal.signal(signal.SIGINT, previous)
        rec.stop("interrupted (Ctrl-C)" if stop.is_set() else rec.stopped_because or "finished")
        if server:
            server.shutdown()
        if bridge:
            bridge.close()
    con.print(f"flight folder: {rec.folder}", highlight=False)
    if rec.stopped_because == "disk full":
        raise typer.Exit(3)


@imu_app.command("configure")
def configure_cmd(rig: Path = typer.Option(..., "--rig", help="Rig / flight TOML (IMU port, mounting, rates)."),
                  port: str = typer.Option(None, help="Serial port (default: the rig's)."),
                  timeout: float = typer.Option(0.25, help="Seconds to wait for each ACK."),
                  retries: int = typer.Option(5, help="Resends before giving up on a command.")):
    """Run the IMU start-up sequence; every step must be acknowledged."""
    import serial

    from aeromap.field.imu_service import MipSession, configure
    from aeromap.rig import load_flight_toml

    con = Console()
    with reported_errors():
        r, _ = load_flight_toml(rig)
        try:
            link = serial.Serial(port or r.imu.port, r.imu.baud, timeout=0.02)
        except (serial.SerialException, OSError) as e:
            from aeromap.errors import ConfigError

            raise ConfigError(f"cannot open the IMU port {port or r.imu.port}: {e}") from None
        with link:
            result = configure(MipSession(link, timeout_s=timeout, retries=retries,
                                          log=lambda m: con.print(f"[yellow]{m}[/yellow]", highlight=False)),
                               r, log=lambda m: con.print(m, highlight=False))
    con.print(f"configured: IMU {result['rates_hz']['imu']:g} Hz, filter {result['rates_hz']['filter']:g} Hz "
              f"({result['commands']} commands, {result['resends']} resends)", highlight=False)


@emulate_app.command("lidar")
def emulate_lidar_cmd(pcap: Path = typer.Option(..., "--pcap", help="Capture to replay (its UDP payloads)."),
                      loop: int = typer.Option(1, help="Times to replay it."),
                      host: str = typer.Option("127.0.0.1", help="Destination address."),
                      data_port: int = typer.Option(2368), position_port: int = typer.Option(8308),
                      speed: float = typer.Option(1.0, help="Replay this many times faster than recorded.")):
    """A VLP-16 sending data and position packets over UDP at the recorded pace; exits when done."""
    from aeromap.field.emulators import LidarEmulator

    with reported_errors():
        em = LidarEmulator(pcap, host=host, data_port=data_port, position_port=position_port, loop=loop, speed=speed)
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


@emulate_app.command("imu")
def emulate_imu_cmd(mip_file: Path = typer.Option(..., "--mip", help="MIP stream to send (e.g. a flight's raw/imu.mip)."),
                    link: Path = typer.Option(Path("/tmp/aeromap-imu"), help="Symlink to the pseudo-terminal."),
                    speed: float = typer.Option(1.0), drop_replies: float = typer.Option(0.0, help="Fraction of ACKs lost."),
                    nack: list[str] = typer.Option([], help="Command name always NACKed (repeatable)."),
                    garble: float = typer.Option(0.0, help="Fraction of reply bytes flipped."),
                    idle: bool = typer.Option(False, help="Start idle (stream after 'resume')."),
                    vanish_every: float = typer.Option(None, help="Unplug every this many seconds."),
                    vanish_for: float = typer.Option(2.0, help="Seconds each unplug lasts.")):
    """A 3DM-GX4-45 on a pseudo-terminal: streams MIP data and answers commands (with faults)."""
    from aeromap.field.emulators import ImuEmulator

    _serve_serial(ImuEmulator(link, mip_file.read_bytes(), speed=speed, drop_replies=drop_replies, nack=nack,
                              garble=garble, idle=idle), "IMU emulator", Console(), vanish_every, vanish_for)


@emulate_app.command("gnss")
def emulate_gnss_cmd(novatel_file: Path = typer.Option(..., "--novatel", help="NovAtel log to send."),
                     link: Path = typer.Option(Path("/tmp/aeromap-gnss"), help="Symlink to the pseudo-terminal."),
                     rate: float = typer.Option(20.0, help="Records per second (paces the stream)."),
                     speed: float = typer.Option(1.0),
                     vanish_every: float = typer.Option(None, help="Unplug every this many seconds."),
                     vanish_for: float = typer.Option(2.0, help="Seconds each unplug lasts.")):
    """A NovAtel receiver on a pseudo-terminal streaming a recorded log."""
    from aeromap.field.emulators import SerialEmulator, novatel_chunks

    data = novatel_file.read_bytes()
    chunks, times = novatel_chunks(data, rate)
    _serve_serial(SerialEmulator(link, data, times, chunks, speed=speed), "GNSS emulator", Console(), vanish_every,
                  vanish_for)
