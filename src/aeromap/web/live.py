"""The field view's feed: the recorder's live status, polled by one thread, read by any number of pages.

One poller asks the recorder's status endpoint (``aeromap record --status-port``) twice a
second with a short timeout, whatever the number of browsers; each page's event stream only
reads the latest snapshot. A slow or stuck browser therefore never reaches the recorder, and
a recorder that stops or restarts is simply polled again until it answers. Besides the
status, the feed keeps the last positions (the map's trail) and the tail of the recording's
``session.log`` (the folder the status names, on this machine).
"""

from __future__ import annotations

import json
import threading
import time
import urllib.error
import urllib.request
from collections import deque
from pathlib import Path

POLL_S = 0.5
TIMEOUT_S = 0.5
TRAIL = 600
LOG_LINES = 40
LOG_TAIL_BYTES = 16384


class LiveFeed:
    def __init__(self, status_url: str | None, poll_s: float = POLL_S):
        self.status_url = status_url
        self.poll_s = poll_s
        self._lock = threading.Lock()
        self._snapshot = {"connected": False, "seq": 0, "status": None, "since": None, "error": None}
        self._trail: deque = deque(maxlen=TRAIL)
        self._folder = None
        self._stop = threading.Event()
        self._thread = None

    def start(self) -> "LiveFeed":
        if self.status_url and self._thread is None:
            self._thread = threading.Thread(target=self._loop, name="live-poll", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()

    def _fetch(self) -> dict:
        with urllib.request.urlopen(self.status_url, timeout=TIMEOUT_S) as r:
            return json.loads(r.read(1 << 20))

    def _loop(self) -> None:
        while not self._stop.is_set():
            started = time.monotonic()
            try:
                status = self._fetch()
                error = None
            except (OSError, ValueError, urllib.error.URLError) as e:
                status, error = None, str(getattr(e, "reason", e))
            self._update(status, error)
            self._stop.wait(max(0.05, self.poll_s - (time.monotonic() - started)))

    def _update(self, status: dict | None, error: str | None) -> None:
        with self._lock:
            snap = dict(self._snapshot)
            snap["seq"] += 1
            snap["polled_utc"] = time.time()
            if status is None:
                snap.update(connected=False, error=error)
            else:
                if not snap["connected"]:
                    snap["since"] = time.time()
                folder = status.get("folder")
                if folder != self._folder:  # a new recording: a new trail
                    self._trail.clear()
                    self._folder = folder
                fix = _position(status)
                if fix is not None and (not self._trail or self._trail[-1] != fix):
                    self._trail.append(fix)
                snap.update(connected=True, status=status, error=None, log=_log_tail(folder))
            snap["trail"] = list(self._trail)
            self._snapshot = snap

    def snapshot(self) -> dict:
        with self._lock:
            return dict(self._snapshot, configured=bool(self.status_url), status_url=self.status_url)


def _position(status: dict) -> list | None:
    """[lat deg, lon deg, h m] of the newest fix in a recorder status (GNSS, else the IMU filter)."""
    sensors = status.get("sensors", {})
    for name in ("gnss", "imu"):
        p = sensors.get(name, {}).get("position")
        if isinstance(p, dict) and p.get("lat_deg") is not None:
            return [p["lat_deg"], p["lon_deg"], p.get("h_m")]
    return None


def _log_tail(folder: str | None) -> list[str]:
    if not folder:
        return []
    path = Path(folder) / "session.log"
    try:
        with open(path, "rb") as f:
            f.seek(0, 2)
            size = f.tell()
            f.seek(max(0, size - LOG_TAIL_BYTES))
            text = f.read().decode("utf-8", "replace")
    except OSError:
        return []
    lines = text.splitlines()
    if size > LOG_TAIL_BYTES:
        lines = lines[1:]  # the first line is cut
    return lines[-LOG_LINES:]
