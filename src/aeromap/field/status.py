"""Live status of a recording: a rich table for the terminal and JSON over local HTTP (thesis 3.3.2)."""

from __future__ import annotations

import contextlib
import json
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from rich.table import Table

from aeromap.errors import ConfigError


MAX_CONNECTIONS = 16
REQUEST_TIMEOUT_S = 2.0  # a connection idle, or slower than this to send its request, is closed


EVICT_AFTER_S = 0.05  # a connection older than this, still being served, gives way to a newcomer when all are taken


class StatusServer(ThreadingHTTPServer):
    """A few threads at most: ``max_connections`` at once. When all are taken, the oldest gives way
    to a newcomer (a request takes a millisecond: the oldest is an idle or a slow one), and each
    connection is closed ``timeout_s`` after it was accepted (idle, or sending its request too
    slowly) by one reaper thread. So idle connections cannot keep the status from its readers."""

    daemon_threads = True
    request_queue_size = 128  # accepted at once (and refused if over the cap), not left in the kernel's queue

    def __init__(self, address, handler, *, max_connections: int, timeout_s: float):
        self.slots = threading.BoundedSemaphore(max_connections)
        self.timeout_s = timeout_s
        self.refused = self.evicted = 0
        self._deadlines: dict = {}
        self._lock = threading.Lock()
        self._closed = threading.Event()
        super().__init__(address, handler)
        threading.Thread(target=self._reap, name="status-reaper", daemon=True).start()

    def process_request(self, request, client_address):
        if not self.slots.acquire(blocking=False):
            self._evict_oldest()
            if not self.slots.acquire(timeout=0.2):
                self.refused += 1
                self.shutdown_request(request)
                return
        request.settimeout(self.timeout_s)
        with self._lock:
            self._deadlines[request] = time.monotonic() + self.timeout_s

        def run():
            try:
                self.finish_request(request, client_address)
            except Exception:  # noqa: BLE001 (a client that hangs up mid-request)
                pass
            finally:
                with self._lock:
                    self._deadlines.pop(request, None)
                self.shutdown_request(request)
                self.slots.release()

        threading.Thread(target=run, name="status-request", daemon=True).start()

    def _evict_oldest(self) -> None:
        with self._lock:
            if not self._deadlines:
                return
            oldest, deadline = min(self._deadlines.items(), key=lambda item: item[1])
        if time.monotonic() - (deadline - self.timeout_s) > EVICT_AFTER_S:
            self.evicted += 1
            with contextlib.suppress(OSError):
                oldest.shutdown(socket.SHUT_RDWR)

    def _reap(self) -> None:
        while not self._closed.wait(0.05):
            now = time.monotonic()
            with self._lock:
                expired = [r for r, t in self._deadlines.items() if t <= now]
            for r in expired:
                with contextlib.suppress(OSError):
                    r.shutdown(socket.SHUT_RDWR)

    def server_close(self) -> None:
        self._closed.set()
        super().server_close()

    def shutdown(self) -> None:
        super().shutdown()
        self.server_close()


def serve(status_fn, port: int, host: str = "127.0.0.1", *, max_connections: int = MAX_CONNECTIONS,
          timeout_s: float = REQUEST_TIMEOUT_S) -> StatusServer:
    """``GET /status`` -> the JSON of ``status_fn()``; runs in a daemon thread; ``.shutdown()`` stops it.
    A port that cannot be used raises :class:`~aeromap.errors.ConfigError` naming it."""

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802 (http.server's name)
            if self.path.rstrip("/") not in ("", "/status"):
                self.send_error(404)
                return
            body = json.dumps(status_fn(), default=str).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):
            pass

    try:
        server = StatusServer((host, port), Handler, max_connections=max_connections, timeout_s=timeout_s)
    except OSError as e:
        raise ConfigError(f"--status-port {port} on {host}: {e.strerror}") from None
    threading.Thread(target=server.serve_forever, name="status-http", daemon=True).start()
    return server


def render(s: dict) -> Table:
    done = "" if s.get("complete", True) else f"  INCOMPLETE: {'; '.join(s['incomplete'])}"
    t = Table(title=f"recording {s['recording_s']:.0f} s -> {s['folder']}  (disk free "
                    f"{s['disk_free_bytes'] / 1e9:.1f} GB){done}")
    for col in ("sensor", "last second", "total", "errors", "state"):
        t.add_column(col, justify="right")
    li = s["sensors"]["lidar"]
    state = "MISSING" if li.get("missing") else f"PPS {li['pps']}, GPRMC {'valid' if li['gprmc_valid'] else 'invalid'}" \
        if li["pps"] is not None else "no position packet yet"
    t.add_row("lidar", f"{li['packets_last_s']} pkts", f"{li['packets_total']} pkts / {li['bytes_total'] / 1e6:.1f} MB",
              str(li["errors"]), state)
    for name, key in (("imu", "filter_state"), ("gnss", "solution")):
        if name not in s["sensors"]:
            continue
        x = s["sensors"][name]
        state = "MISSING" if x.get("missing") else ("connected" if x["connected"] else "DISCONNECTED") + \
            (f", {key.replace('_', ' ')} {x[key]}" if x.get(key) else "")
        t.add_row(name, f"{x['bytes_last_s']} B", f"{x['bytes_total'] / 1e6:.2f} MB", str(x["errors"]),
                  state + (f", {x['gaps']} gaps" if x["gaps"] else ""))
    return t
