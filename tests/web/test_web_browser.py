"""End to end in a real browser (Debian's chromium driven by Playwright): the office and the field.

Screenshots of every page go to ``artefacts/web/`` (git-ignored) for a person to look at.
"""

import os
import threading
import time
from pathlib import Path

import pytest

from aeromap.field import status as live_status
from aeromap.field.emulators import ImuEmulator, LidarEmulator, SerialEmulator, novatel_chunks
from aeromap.field.recorder import Recorder
from aeromap.rig import load_flight_toml
from aeromap.web.app import create_app

from webtools import FLIGHT, LiveServer, free_tcp_port

CHROMIUM = Path("/usr/bin/chromium")
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
ARTEFACTS = Path(__file__).resolve().parents[2] / "artefacts" / "web"
FID = f"survey/{FLIGHT}"


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    if not CHROMIUM.exists() or not _has_playwright():
        if os.environ.get("CI"):
            pytest.fail("the browser tests need Debian's chromium and playwright (.ci/run installs both)")
        pytest.skip("no /usr/bin/chromium or playwright here")
    from playwright.sync_api import sync_playwright

    ARTEFACTS.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(str(tmp_path_factory.mktemp("chromium-profile")),
                                                   executable_path=str(CHROMIUM), headless=True, args=ARGS,
                                                   viewport={"width": 1280, "height": 800})
        errors = []
        ctx.on("weberror", lambda e: errors.append(str(e.error)))
        yield ctx, errors
        ctx.close()


def _has_playwright() -> bool:
    import importlib.util

    return importlib.util.find_spec("playwright") is not None


def test_office_process_a_flight_and_view_its_cloud(browser, web_root):
    ctx, errors = browser
    server = LiveServer(create_app(web_root))
    page = ctx.new_page()
    try:
        started = time.perf_counter()
        page.goto(f"{server.url}/#/flights")
        page.wait_for_selector(f'tr[data-flight="{FID}"]')
        page_load_s = time.perf_counter() - started
        page.fill("#flight-search", "no such thing")
        assert page.locator("#flights-table tbody tr td.muted").count() == 1
        page.fill("#flight-search", "simulated")
        page.wait_for_selector(f'tr[data-flight="{FID}"] td.num:not(:has-text("reading"))')
        page.screenshot(path=str(ARTEFACTS / "flights.png"), full_page=True)

        page.click(f'tr[data-flight="{FID}"] a.flightname')
        page.wait_for_selector("#process-button:not([disabled])")
        page.select_option("#from-stage", "report")  # (the API tests made the rest; the cloud stage runs below)
        page.click("#process-button")
        page.wait_for_selector('#process-status[data-state="done"]', timeout=90_000)
        for stage in ("tables", "trajectory", "cloud", "report"):
            assert "done" in page.get_attribute(f'[data-stage="{stage}"]', "class")
        page.wait_for_selector("#charts .uplot")
        assert page.locator("#charts .uplot").count() >= 4  # altitude, attitude, residuals, NIS
        page.screenshot(path=str(ARTEFACTS / "flight.png"), full_page=True)

        page.fill("#cfg-cloud-max_range_m", "-3")  # a bad edit: refused, the error next to its field
        page.select_option("#cfg-trajectory-filter", "kf18")
        page.click("#config-save")
        bad = '.field[data-key="cloud.max_range_m"].invalid .err'
        page.wait_for_selector(f"{bad}:has-text('must be')")
        assert not page.locator('.field[data-key="trajectory.filter"].invalid').count()
        assert not (web_root / "survey" / FLIGHT / "aeromap.toml").exists()
        page.locator("#config").screenshot(path=str(ARTEFACTS / "flight_config_error.png"))
        page.fill("#cfg-cloud-max_range_m", "90")
        page.fill("#preset-name", "short range")
        page.click("#preset-save")
        page.wait_for_selector("#config-message:has-text('saved')")
        page.reload()
        page.wait_for_selector("#preset-list option[value='short range']", state="attached")
        page.select_option("#preset-list", "short range")  # a preset loads into the form, not yet saved
        page.wait_for_selector("#config h2 .tag:has-text('short range')")
        assert page.input_value("#cfg-cloud-max_range_m") == "90"
        assert page.input_value("#cfg-trajectory-filter") == '"kf18"'

        page.click("#compare-build")  # raw vs filtered: build the raw-trajectory cloud
        page.wait_for_selector("#compare-link", timeout=60_000)
        page.click("#compare-link")
        page.wait_for_function("window.aeromapViewer && window.aeromapViewer.views.length === 2", timeout=30_000)
        assert page.evaluate("window.aeromapViewer.settled(20000)")
        both = page.evaluate("window.aeromapViewer.pixelStats()")
        assert all(s["drawn_fraction"] > 0.03 and s["colours"] > 10 for s in both), both
        page.screenshot(path=str(ARTEFACTS / "cloud_raw_vs_filtered.png"))

        page.goto(f"{server.url}/#/cloud/{FID}?c=cloud_ins.laz")
        page.wait_for_function("window.aeromapViewer && window.aeromapViewer.views.length === 1", timeout=30_000)
        assert page.evaluate("window.aeromapViewer.settled(20000)")
        still = page.evaluate("window.aeromapViewer.pixelStats()")[0]
        at_rest = page.evaluate("window.aeromapViewer.views[0].visiblePoints")
        assert still["drawn_fraction"] > 0.05 and still["colours"] > 20 and at_rest > 100_000, (still, at_rest)
        orbit = page.evaluate("window.aeromapViewer.measureOrbit(2, 1)")
        print(f"\nflights page {page_load_s:.2f} s; {at_rest} points at rest; orbit {orbit}")
        # the budget follows the frame time while the camera moves (software rendering here: few points)
        assert orbit["fps"] >= 30 and orbit["min_points_drawn"] >= 2000, orbit
        assert page.evaluate("window.aeromapViewer.settled(10000)")  # at rest again: the whole budget
        assert page.evaluate("window.aeromapViewer.views[0].visiblePoints") > 100_000
        page.select_option("#color-mode", "gps_time")
        assert page.evaluate("window.aeromapViewer.settled(5000)")
        by_time = page.evaluate("window.aeromapViewer.pixelStats()")[0]
        assert by_time["drawn_fraction"] > 0.05 and by_time["colours"] > 10
        page.screenshot(path=str(ARTEFACTS / "cloud.png"))
        assert not errors, errors
    finally:
        page.close()
        server.close()


def test_beyond_loopback_the_page_asks_for_the_token_once(browser, web_root):
    ctx, errors = browser
    server = LiveServer(create_app(web_root, token="field-laptop-7"))
    page = ctx.new_page()
    try:
        page.goto(f"{server.url}/#/flights")
        page.wait_for_selector("#token-dialog[open]")
        page.fill("#token-input", "guess")
        page.click("#token-form button[type=submit]")
        page.wait_for_selector("#token-error:has-text('not the token')")
        page.fill("#token-input", "field-laptop-7")
        page.click("#token-form button[type=submit]")
        page.wait_for_selector(f'tr[data-flight="{FID}"]')
        page.goto(f"{server.url}/#/flight/{FID}")  # the cookie lets every later request in
        page.wait_for_selector("#process-button")
        assert not page.is_visible("#token-dialog") and not errors, errors
    finally:
        page.close()
        server.close()


class _Field:
    """Emulated sensors streaming a simulated flight's raw files, and a recorder with its status endpoint."""

    def __init__(self, flight: Path, rig_path: Path, tmp_path: Path, status_port: int):
        self.rig_path, (self.rig, _) = rig_path, load_flight_toml(rig_path)
        self.out, self.status_port = tmp_path / "recordings", status_port
        self.lidar = LidarEmulator(flight / "raw/lidar.pcap", data_port=self.rig.lidar.data_port,
                                   position_port=self.rig.lidar.position_port, loop=50)
        # the 4-s flight's IMU and GNSS streams, slowed to last the whole test
        self.imu = ImuEmulator(Path(self.rig.imu.port), (flight / "raw/imu.mip").read_bytes(), speed=0.2)
        data = (flight / "raw/gnss.novatel").read_bytes()
        chunks, times = novatel_chunks(data, 20.0)
        self.gnss = SerialEmulator(Path(self.rig.gnss.port), data, times, chunks, speed=0.2)
        self.threads = [threading.Thread(target=t, daemon=True) for t in (self.lidar.run, self.imu.stream, self.gnss.stream)]
        for t in self.threads:
            t.start()
        self.recorder = self.server = None

    def start_recorder(self):
        self.recorder = Recorder(self.rig_path, self.out, serial=True, host="127.0.0.1", echo=lambda m: None)
        self.recorder.start()
        self.server = live_status.serve(self.recorder.status, self.status_port)

    def stop_recorder(self):
        self.server.shutdown()
        self.server.server_close()
        self.recorder.stop("stopped by the test")

    def close(self):
        if self.recorder is not None and not self.recorder.stop_event.is_set():
            self.stop_recorder()
        self.lidar.stop.set()
        self.imu.close()
        self.gnss.close()


def test_field_live_page_follows_the_recorder_and_reconnects(browser, web_root, rig_file, tmp_path):
    ctx, errors = browser
    status_port = free_tcp_port()
    field = _Field(web_root / "survey" / FLIGHT, rig_file, tmp_path, status_port)
    server = LiveServer(create_app(web_root, status_url=f"http://127.0.0.1:{status_port}/status", live_poll_s=0.25))
    page = ctx.new_page()
    try:
        field.start_recorder()
        page.goto(f"{server.url}/#/live")
        page.wait_for_selector('#live-connection[data-connected="true"]', timeout=15_000)
        page.wait_for_function("document.querySelector('#attitude + div').textContent.includes('roll')", timeout=15_000)
        page.wait_for_function("document.querySelector('[data-sensor=lidar] .rate').textContent.trim()[0] !== '0'",
                               timeout=15_000)
        page.wait_for_function("document.querySelector('#live-log').textContent.includes('recording')")
        first = int(page.get_attribute("#page", "data-updates"))
        time.sleep(2.2)
        assert int(page.get_attribute("#page", "data-updates")) - first >= 2  # at least once a second
        sensors = page.inner_text("#live-sensors")
        assert "PPS" in sensors and "connected" in sensors and "solution" in sensors
        page.screenshot(path=str(ARTEFACTS / "live.png"), full_page=True)

        folder = field.recorder.folder.name
        field.stop_recorder()  # the recorder goes away ...
        page.wait_for_selector('#live-connection[data-connected="false"]', timeout=10_000)
        assert "Waiting for the recorder" in page.inner_text("#live-connection")
        field.start_recorder()  # ... and comes back: the page follows by itself
        page.wait_for_selector('#live-connection[data-connected="true"]', timeout=15_000)
        page.wait_for_function(f"!document.querySelector('#live-connection').textContent.includes('{folder}')",
                               timeout=10_000)
        assert field.recorder.folder.name in page.inner_text("#live-connection")
        assert not errors, errors
    finally:
        page.close()
        server.close()
        field.close()
