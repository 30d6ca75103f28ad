"""Live status of a recording: a rich table for the terminal and JSON over local HTTP (thesis 3.3.2)."""

from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from rich.table import Table


def serve(status_fn, port: int, host: str = "127.0.0.1") -> ThreadingHTTPServer:
    """``GET /status`` -> the JSON of ``status_fn()``; runs in a daemon thread; ``.shutdown()`` stops it."""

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

    server = ThreadingHTTPServer((host, port), Handler)
    threading.Thread(target=server.serve_forever, name="status-http", daemon=True).start()
    return server


def render(s: dict) -> Table:
    t = Table(title=f"recording {s['recording_s']:.0f} s -> {s['folder']}  (disk free "
                    f"{s['disk_free_bytes'] / 1e9:.1f} GB)")
    for col in ("sensor", "last second", "total", "errors", "state"):
        t.add_column(col, justify="right")
    li = s["sensors"]["lidar"]
    t.add_row("lidar", f"{li['packets_last_s']} pkts", f"{li['packets_total']} pkts / {li['bytes_total'] / 1e6:.1f} MB",
              str(li["errors"]), f"PPS {li['pps']}, GPRMC {'valid' if li['gprmc_valid'] else 'invalid'}"
              if li["pps"] is not None else "no position packet yet")
    for name, key in (("imu", "filter_state"), ("gnss", "solution")):
        if name not in s["sensors"]:
            continue
        x = s["sensors"][name]
        state = ("connected" if x["connected"] else "DISCONNECTED") + (f", {key.replace('_', ' ')} {x[key]}"
                                                                        if x.get(key) else "")
        t.add_row(name, f"{x['bytes_last_s']} B", f"{x['bytes_total'] / 1e6:.2f} MB", str(x["errors"]),
                  state + (f", {x['gaps']} gaps" if x["gaps"] else ""))
    return t
