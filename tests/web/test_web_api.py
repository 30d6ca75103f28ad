"""The web app's API (FastAPI's test client, plus raw HTTP against a real server for path traversal)."""

import json
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest
from fastapi.testclient import TestClient

from aeromap.field.bridge import is_loopback
from aeromap.pipeline import tiles
from aeromap.web.app import create_app
from aeromap.web.live import LiveFeed

from webtools import FLIGHT, LiveServer, free_tcp_port

FID = f"survey/{FLIGHT}"


WRITES = {"X-Aeromap": "1"}  # what the page sends with every request that changes something


@pytest.fixture(scope="module")
def client(web_root):
    with TestClient(create_app(web_root), headers=WRITES) as c:
        yield c


def _wait_job(client, job, timeout=120):
    end = time.monotonic() + timeout
    while job["state"] in ("queued", "running") and time.monotonic() < end:
        time.sleep(0.1)
        job = client.get("/api/job", params={"id": job["id"]}).json()
    return job


def test_flights_list_reads_stats_in_the_background(client):
    r = client.get("/api/flights")
    assert r.status_code == 200
    [f] = r.json()["flights"]
    assert f["id"] == FID and f["simulated"] and f["date"].startswith("2026-05-04")
    end = time.monotonic() + 30
    while f.get("stats_pending") and time.monotonic() < end:
        time.sleep(0.1)
        [f] = client.get("/api/flights").json()["flights"]
    assert 3.5 < f["duration_s"] < 4.6
    assert 90 < f["trajectory_valid_pct"] <= 100 and 0 < f["all_valid_pct"] <= 100
    assert set(f["sensor_valid_pct"]) == {"lidar", "imu", "gnss"}


def test_one_run_per_flight_with_progress_then_products(client, web_root):
    with ThreadPoolExecutor(4) as pool:  # four users press "process" at once
        answers = list(pool.map(lambda _: client.post("/api/flight/process", params={"f": FID}), range(4)))
    ids = {a.json()["job"]["id"] for a in answers}
    assert len(ids) == 1 and sum(a.json()["started"] for a in answers) == 1
    assert sorted(a.status_code for a in answers) == [200, 200, 200, 202]
    job = _wait_job(client, answers[0].json()["job"])
    assert job["state"] == "done", job
    assert all(job["stages"][s] == 1.0 for s in ("tables", "trajectory", "cloud", "report")), job["stages"]
    assert [e[1] for e in job["events"] if e[2] == "starting"] == ["tables", "trajectory", "cloud", "report"]
    assert job["overall"] == 1.0  # the pipeline's progress of the whole run, kept apart from the stages
    assert job["result"]["stages"]["cloud"]["product"] == "cloud_ins"  # the pipeline's summary
    flight = client.get("/api/flight", params={"f": FID}).json()
    assert flight["stages"] == {"tables": "done", "trajectory": "done", "cloud": "done", "report": "done"}
    assert flight["job"]["id"] == job["id"]  # a reloaded page finds the run again
    names = {p["name"]: p for p in flight["products"]}
    traj = names["trajectory_ins.parquet"]
    body = client.get(traj["url"]).content
    assert body == (web_root / "survey" / FLIGHT / "products/trajectory_ins.parquet").read_bytes()
    charts = client.get("/api/flight/charts", params={"f": FID}).json()
    tr, ep = charts["trajectory"], charts["epochs"]
    assert len(tr["t"]) == len(tr["e"]) == len(tr["roll"]) == 1001  # 4 s at 250 Hz (longer flights: decimated)
    assert abs(tr["t"][-1] - 4.0) < 0.5 and len(ep["nis"]) == ep["epochs"] == len(ep["rejected_mask"])
    assert set(charts["validity"]["rows"]) == {"lidar", "imu", "gnss", "all three"}
    bad = client.post("/api/flight/process", params={"f": FID, "from_stage": "everything"})
    assert bad.status_code == 422 and "from_stage" in bad.json()["error"]


def test_tiles_are_built_in_the_background_and_served_per_node(client, web_root):
    _ensure_processed(client)
    r = client.get("/api/flight/tiles", params={"f": FID, "cloud": "cloud_ins.laz"})
    if r.status_code == 202:
        job = _wait_job(client, r.json()["job"])
        assert job["state"] == "done", job
        r = client.get("/api/flight/tiles", params={"f": FID, "cloud": "cloud_ins.laz"})
    meta = r.json()
    assert r.status_code == 200 and meta["points"] > 100_000
    assert sum(n[4] for n in meta["nodes"]) == meta["points"]
    for k in (0, len(meta["nodes"]) - 1):
        body = client.get("/api/flight/tile", params={"f": FID, "cloud": "cloud_ins.laz", "node": k})
        assert body.headers["content-type"] == "application/octet-stream"
        assert len(body.content) == sum(tiles.node_block_sizes(meta["nodes"][k][4]))
    assert client.get("/api/flight/tile", params={"f": FID, "cloud": "cloud_ins.laz", "node": 10**6}).status_code == 404
    assert client.get("/api/flight/tiles", params={"f": FID, "cloud": "../flight.toml"}).status_code == 404


def _ensure_processed(client):
    flight = client.get("/api/flight", params={"f": FID}).json()
    if flight["stages"]["cloud"] != "done":
        job = _wait_job(client, client.post("/api/flight/process", params={"f": FID}).json()["job"])
        assert job["state"] == "done", job


def _raw_get(port, target):
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(f"GET {target} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n".encode())
        data = b""
        while chunk := s.recv(65536):
            data += chunk
    return int(data.split(b" ", 2)[1]), data


def test_only_files_under_the_root_are_served(web_root, tmp_path_factory):
    outside = tmp_path_factory.mktemp("outside")
    (outside / "secret.txt").write_text("not for the browser")
    flight = web_root / "survey" / FLIGHT
    link = flight / "products" / "escape"
    link.parent.mkdir(exist_ok=True)
    if not link.exists():
        link.symlink_to(outside)
    server = LiveServer(create_app(web_root))
    try:
        ok, body = _raw_get(server.port, f"/files/survey/{FLIGHT}/flight.toml")
        assert ok == 200 and b"[flight]" in body
        attempts = [
            "/files/../" + outside.name + "/secret.txt",
            f"/files/survey/{FLIGHT}/../../../{outside.name}/secret.txt",
            "/files/%2e%2e/%2e%2e/etc/passwd",
            "/files/..%2f..%2f..%2fetc%2fpasswd",
            "/files/%252e%252e/%252e%252e/etc/passwd",
            "/files/survey/..%5c..%5cetc%5cpasswd",
            "/files//etc/passwd",
            "/files/%2fetc%2fpasswd",
            f"/files/survey/{FLIGHT}/products/escape/secret.txt",  # a symlink out of the root
            "/files/.aeromap-web/stats",
            f"/files/survey/{FLIGHT}/raw/no-such-file",
            "/files/survey/%00/flight.toml",
            f"/api/flight?f=survey/{FLIGHT}/../../..",
            "/api/flight?f=%2Fetc",
            "/static/../../../../etc/passwd",
            "/static/%2e%2e/%2e%2e/app.py",
        ]
        for target in attempts:
            status, body = _raw_get(server.port, target)
            assert status in (404, 400), (target, status)
            assert b"not for the browser" not in body and b"root:" not in body, target
    finally:
        server.close()


def test_beyond_loopback_every_request_needs_the_token(web_root):
    with TestClient(create_app(web_root, token="s3cret-token"), headers=WRITES) as c:
        assert c.get("/").status_code == 200 and c.get("/static/js/main.js").status_code == 200
        assert c.get("/api/info").json() == {"token_required": True}  # not even the root's path
        assert c.get("/api/flights").status_code == 401
        assert c.get(f"/files/survey/{FLIGHT}/flight.toml").status_code == 401
        assert c.get("/api/flights", headers={"X-Aeromap-Token": "wrong"}).status_code == 401
        assert c.get("/api/flights", headers={"X-Aeromap-Token": "s3cret-token"}).status_code == 200
        assert c.post("/api/login", json={"token": "nope"}).status_code == 401
        assert c.post("/api/login", json={"token": "s3cret-token"}).status_code == 200
        assert c.get("/api/flights").status_code == 200  # the cookie carries it from now on
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost") and is_loopback("127.4.5.6")
    assert is_loopback("[::1]")  # as URLs write it (the bridge once refused it)
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.20") and not is_loopback("::")
    assert not is_loopback("") and not is_loopback("example.org")


def test_other_sites_pages_cannot_drive_the_server(web_root):
    app = create_app(web_root, hosts={"127.0.0.1", "localhost", "::1"})
    with TestClient(app, base_url="http://127.0.0.1:8080") as c:
        assert c.get("/api/flights").status_code == 200
        # a page of another site posting a form (no custom header: no preflight needed, none granted)
        r = c.post("/api/flight/process", params={"f": FID})
        assert r.status_code == 403 and "X-Aeromap" in r.json()["error"]
        assert c.put("/api/presets/x", json={}).status_code == 403
        # DNS rebinding: evil.example re-pointed at 127.0.0.1
        assert c.get("/api/flights", headers={"Host": "evil.example:8080"}).status_code == 403
        assert c.get("/api/flights", headers={"Host": "[::1]:8080"}).status_code == 200


def test_bad_requests_are_refused_with_a_message(client):
    assert client.get("/api/flight", params={"f": "no/such/flight"}).status_code == 404
    r = client.put("/api/presets/ok", content=b"x" * 300_000, headers={"Content-Type": "application/json"})
    assert r.status_code == 413
    r = client.put("/api/presets/..%2F..%2Fevil", json={})
    assert r.status_code in (404, 422)
    r = client.post("/api/flight/cloud", params={"f": FID, "trajectory": "magic"})
    assert r.status_code == 422 and "[cloud] trajectory = 'magic'" in r.json()["error"]


def test_configuration_edits_are_validated_field_by_field(client, web_root):
    view = client.get("/api/flight/config", params={"f": FID}).json()
    fields = {f["key"]: f for f in view["sections"]["trajectory"]}
    assert fields["filter"]["choices"] == ["ins", "kf18", "kf12"] and fields["filter"]["source"] == "default"
    assert fields["zupt"]["choices"] == ["auto", True, False] and fields["smooth"]["value"] is True
    r = client.put("/api/flight/config", params={"f": FID},
                   json={"trajectory": {"filter": "magic"}, "cloud": {"max_range_m": -3}})
    assert r.status_code == 422
    errors = r.json()["errors"]
    assert set(errors) == {"trajectory.filter", "cloud.max_range_m"} and "magic" in errors["trajectory.filter"]
    assert not (web_root / "survey" / FLIGHT / "aeromap.toml").exists()
    r = client.put("/api/flight/config", params={"f": FID}, json={"trajectory": {"filter": "kf18"}})
    assert r.status_code == 200
    saved = (web_root / "survey" / FLIGHT / "aeromap.toml").read_text()
    assert "kf18" in saved
    fields = {f["key"]: f for f in r.json()["sections"]["trajectory"]}
    assert fields["filter"]["value"] == "kf18" and fields["filter"]["source"].endswith("aeromap.toml")
    assert client.put("/api/presets/windy day", json={"cloud": {"returns": "last"}}).status_code == 200
    assert "windy day" in client.get("/api/presets").json()["presets"]
    loaded = client.get("/api/flight/config", params={"f": FID, "preset": "windy day"}).json()
    assert {f["key"]: f["value"] for f in loaded["sections"]["cloud"]}["returns"] == "last"
    assert client.put("/api/presets/bad", json={"cloud": {"returns": "first"}}).status_code == 422
    (web_root / "survey" / FLIGHT / "aeromap.toml").unlink()


class _SlowStatus(BaseHTTPRequestHandler):
    delay = 0.0
    hits = 0

    def do_GET(self):  # noqa: N802
        type(self).hits += 1
        time.sleep(self.delay)
        body = json.dumps({"folder": "/nowhere", "recording_s": 1.0, "disk_free_bytes": 1, "stopped": False,
                           "sensors": {"gnss": {"position": {"lat_deg": 50.0, "lon_deg": 14.0, "h_m": 200.0}}}}).encode()
        self.send_response(200)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args):
        pass


class _QuietServer(ThreadingHTTPServer):
    def handle_error(self, request, client_address):  # the feed hung up on a slow answer: expected
        pass


def test_live_feed_polls_the_recorder_alone_and_reconnects():
    port = free_tcp_port()
    url = f"http://127.0.0.1:{port}/status"
    feed = LiveFeed(url, poll_s=0.05).start()
    try:
        time.sleep(0.3)
        assert feed.snapshot()["connected"] is False  # nothing there yet
        server = _QuietServer(("127.0.0.1", port), _SlowStatus)
        threading.Thread(target=server.serve_forever, daemon=True).start()
        end = time.monotonic() + 5
        while not feed.snapshot()["connected"] and time.monotonic() < end:
            time.sleep(0.02)
        snap = feed.snapshot()
        assert snap["connected"] and snap["trail"] == [[50.0, 14.0, 200.0]]
        before = _SlowStatus.hits
        for _ in range(200):  # many pages asking: the recorder still sees one poller
            feed.snapshot()
        time.sleep(0.25)
        assert _SlowStatus.hits - before <= 8
        _SlowStatus.delay = 3.0  # a stuck recorder: the pages' reads stay instant
        time.sleep(0.2)
        started = time.perf_counter()
        feed.snapshot()
        assert time.perf_counter() - started < 0.05
        _SlowStatus.delay = 0.0
        server.shutdown()
        server.server_close()
        end = time.monotonic() + 5
        while feed.snapshot()["connected"] and time.monotonic() < end:
            time.sleep(0.02)
        assert feed.snapshot()["connected"] is False
    finally:
        feed.stop()


def test_serve_command_listens_on_loopback(web_root):
    import subprocess
    import sys
    import urllib.request

    port = free_tcp_port()
    proc = subprocess.Popen([sys.executable, "-m", "aeromap.cli.main", "serve", "--root", str(web_root), "--port",
                             str(port)], stderr=subprocess.PIPE, text=True)
    try:
        banner = proc.stderr.readline()
        assert f"http://127.0.0.1:{port}/" in banner and str(web_root) in banner
        end = time.monotonic() + 20
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/info", timeout=1) as r:
                    info = json.loads(r.read())
                break
            except OSError:
                assert time.monotonic() < end and proc.poll() is None
                time.sleep(0.1)
        assert info["token_required"] is False and info["root"] == str(web_root)
    finally:
        proc.terminate()
        proc.wait(10)
