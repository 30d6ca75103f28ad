"""``aeromap serve``: the web app (FastAPI). Thin: every answer comes from pipeline/, field/ or web's helpers.

Routes (all JSON unless said):

- ``/`` the page; ``/static/...`` its bundled assets (no network needed).
- ``GET /api/info``: root, capabilities, whether a token is needed.
- ``GET /api/flights``: every flight under the root (stats computed in the background).
- ``GET /api/flight?f=ID``: one flight: stats, stage states, products, clouds, latest job.
- ``GET /api/flight/charts?f=ID``: the chart series (track, altitude, attitude, residuals, NIS, validity).
- ``GET|PUT /api/flight/config?f=ID``: the processing configuration (errors by field on PUT).
- ``POST /api/flight/process?f=ID[&from_stage=S]``, ``GET /api/job?id=J``: background processing.
- ``GET /api/presets``, ``GET|PUT /api/presets/NAME``: named configuration presets (under the root).
- ``GET /api/flight/tiles?f=ID&cloud=NAME``: the viewer tile index (building it in the background
  first: 202 with the job); ``GET /api/flight/tile?f=ID&cloud=NAME&node=K``: one node's bytes.
- ``POST /api/flight/cloud?f=ID&trajectory=raw``: build another cloud of the flight (comparison).
- ``GET /api/live``, ``GET /api/live/events`` (server-sent events, one per second): the recorder.
- ``GET /files/PATH``: a file under the root (anything else, however encoded: 404).
- ``POST /api/login``: the token (when served beyond loopback) -> a cookie.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import re
import secrets
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse
from fastapi.staticfiles import StaticFiles

from aeromap.errors import AeromapError, ConfigError
from aeromap.pipeline import tiles
from aeromap.web import pipeline_adapter
from aeromap.web.flights import CACHE_DIR, FlightIndex, NotFound, chart_series, clouds, resolve_under
from aeromap.web.jobs import JobManager
from aeromap.web.live import LiveFeed

STATIC = Path(__file__).parent / "static"
TOKEN_COOKIE = "aeromap_token"
TOKEN_HEADER = "x-aeromap-token"
WRITE_HEADER = "x-aeromap"
LOOPBACK_NAMES = {"127.0.0.1", "localhost", "::1"}
PRESET_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9 _.-]{0,63}$")
MAX_BODY = 256 * 1024
LIVE_EVENT_S = 1.0


def _host_name(host_header: str) -> str:
    """The name in a Host header, without the port (``[::1]:8080`` -> ``::1``)."""
    if host_header.startswith("["):
        return host_header[1:].split("]", 1)[0]
    return host_header.rsplit(":", 1)[0] if host_header.count(":") == 1 else host_header


def new_token() -> str:
    return secrets.token_urlsafe(18)


def create_app(root, *, token: str | None = None, status_url: str | None = None, hosts=None,
               live_poll_s: float | None = None) -> FastAPI:
    """The app serving the flights under ``root``; ``token``: required of every API and file
    request when set; ``status_url``: the recorder's status endpoint for the Live page;
    ``hosts``: the only names a request may address the server by (a page elsewhere that
    re-points its own name at 127.0.0.1 is refused).

    Requests that change something (POST, PUT) must carry the ``X-Aeromap`` header, which a
    page of another site cannot add without the server's consent (never given)."""
    root = Path(root).resolve()
    if not root.is_dir():
        raise ConfigError(f"--root {root}: no such folder")
    index = FlightIndex(root)
    jobs = JobManager()
    feed = LiveFeed(status_url, **({"poll_s": live_poll_s} if live_poll_s else {}))

    @contextlib.asynccontextmanager
    async def lifespan(app):
        feed.start()
        yield
        feed.stop()

    app = FastAPI(title="aeromap", docs_url=None, redoc_url=None, openapi_url=None, lifespan=lifespan)
    app.state.index, app.state.jobs, app.state.feed, app.state.root = index, jobs, feed, root

    @app.middleware("http")
    async def guard(request: Request, call_next):
        path = request.url.path
        if hosts is not None and _host_name(request.headers.get("host", "")) not in hosts:
            return JSONResponse({"error": "unknown host name"}, status_code=403)
        if request.method not in ("GET", "HEAD") and request.headers.get(WRITE_HEADER) != "1":
            return JSONResponse({"error": "requests that change something need the X-Aeromap header"},
                                status_code=403)
        given = request.headers.get(TOKEN_HEADER) or request.cookies.get(TOKEN_COOKIE) or ""
        request.state.authorized = not token or hmac.compare_digest(given.encode(), token.encode())
        if not request.state.authorized and (path.startswith("/api/") or path.startswith("/files/")) \
                and path not in ("/api/login", "/api/info"):
            return JSONResponse({"error": "token required"}, status_code=401)
        if int(request.headers.get("content-length") or 0) > MAX_BODY:
            return JSONResponse({"error": f"request body over {MAX_BODY} bytes"}, status_code=413)
        response = await call_next(request)
        response.headers.setdefault("X-Content-Type-Options", "nosniff")
        response.headers.setdefault("Cache-Control", "no-store" if path.startswith("/api/") else "no-cache")
        return response

    @app.exception_handler(NotFound)
    async def _not_found(request, exc):
        return JSONResponse({"error": "not found"}, status_code=404)

    @app.exception_handler(AeromapError)
    async def _aeromap_error(request, exc):
        return JSONResponse({"error": str(exc)}, status_code=422)

    def flight_path(f: str) -> Path:
        return index.flight_path(f)

    def cloud_path(f: str, cloud: str) -> Path:
        path = flight_path(f)
        for c in clouds(path):
            if c.name == cloud:
                return c
        raise NotFound(cloud)

    # ------------------------------------------------------------------ page and session
    @app.get("/")
    def page():
        return FileResponse(STATIC / "index.html", media_type="text/html")

    @app.get("/api/info")
    def info(request: Request):
        if not request.state.authorized:
            return {"token_required": True}
        return {"root": str(root), "token_required": bool(token), "capabilities": pipeline_adapter.capabilities(),
                "live": bool(status_url)}

    @app.post("/api/login")
    async def login(request: Request):
        body = await _json(request)
        given = str(body.get("token", "")) if isinstance(body, dict) else ""
        if not token or not hmac.compare_digest(given.encode(), token.encode()):
            return JSONResponse({"error": "wrong token"}, status_code=401)
        response = JSONResponse({"ok": True})
        response.set_cookie(TOKEN_COOKIE, token, httponly=True, samesite="strict")
        return response

    # ------------------------------------------------------------------ flights
    @app.get("/api/flights")
    def flights():
        return {"root": str(root), "flights": index.list(), "jobs": [j.view() for j in jobs.running()]}

    @app.get("/api/flight")
    def flight(f: str):
        path = flight_path(f)
        entry = index.summary(f)
        try:
            stats = index.stats(f)
        except AeromapError as e:
            stats, entry["stats_error"] = None, str(e)
        entry["stats"] = stats
        entry["clouds"] = [{"name": c.name, "bytes": c.stat().st_size, "tiles": tiles.current_tiles(c) is not None,
                            "url": f"/files/{c.relative_to(root).as_posix()}", "summary": _cloud_summary(c)}
                           for c in clouds(path)]
        job = jobs.latest(f, "process")
        entry["job"] = job.view() if job else None
        return entry

    @app.get("/api/flight/charts")
    def charts(f: str):
        path = flight_path(f)
        try:
            stats = index.stats(f)
        except AeromapError:
            stats = None
        return chart_series(path, stats)

    # ------------------------------------------------------------------ processing
    @app.post("/api/flight/process")
    def process(f: str, from_stage: str | None = None):
        path = flight_path(f)
        if from_stage is not None and from_stage not in pipeline_adapter.STAGES:
            raise ConfigError(f"from_stage {from_stage!r}: one of {', '.join(pipeline_adapter.STAGES)}")
        job, started = jobs.start(f, "process", lambda progress: pipeline_adapter.process(
            path, progress, from_stage=from_stage))
        return JSONResponse({"job": job.view(), "started": started}, status_code=202 if started else 200)

    @app.get("/api/job")
    def job(id: str):  # noqa: A002 (the query parameter's name)
        j = jobs.get(id)
        if j is None:
            raise NotFound(id)
        return j.view()

    # ------------------------------------------------------------------ configuration and presets
    presets_dir = root / CACHE_DIR / "presets"

    def preset_path(name: str) -> Path:
        if not PRESET_NAME.match(name or ""):
            raise ConfigError(f"preset name {name!r}: letters, digits, space, _ . - (up to 64)")
        return presets_dir / f"{name}.toml"

    @app.get("/api/flight/config")
    def get_config(f: str, preset: str | None = None):
        path = flight_path(f)
        chosen = preset_path(preset) if preset else None
        if chosen is not None and not chosen.is_file():
            raise NotFound(preset)
        return pipeline_adapter.config_view(path, chosen)

    @app.put("/api/flight/config")
    async def put_config(f: str, request: Request):
        path = flight_path(f)
        values = await _json(request)
        errors = pipeline_adapter.save_flight_config(path, values)
        if errors:
            return JSONResponse({"errors": errors}, status_code=422)
        return {"saved": True, **pipeline_adapter.config_view(path)}

    @app.get("/api/presets")
    def presets():
        names = sorted(p.stem for p in presets_dir.glob("*.toml")) if presets_dir.is_dir() else []
        return {"presets": names}

    @app.get("/api/presets/{name}")
    def get_preset(name: str):
        path = preset_path(name)
        if not path.is_file():
            raise NotFound(name)
        return {"name": name, "values": pipeline_adapter.read_preset(path)}

    @app.put("/api/presets/{name}")
    async def put_preset(name: str, request: Request):
        import tomli_w

        path = preset_path(name)
        checked, errors = pipeline_adapter.validate_config(await _json(request))
        if errors:
            return JSONResponse({"errors": errors}, status_code=422)
        from aeromap.pipeline.files import atomic_path

        presets_dir.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            tmp.write_text(tomli_w.dumps(checked))
        return {"saved": name}

    # ------------------------------------------------------------------ clouds and tiles
    @app.get("/api/flight/tiles")
    def tile_index(f: str, cloud: str):
        c = cloud_path(f, cloud)
        meta = tiles.current_tiles(c)
        if meta is not None:
            return meta
        job, _ = jobs.start(f"{f}::{cloud}", "tiles",
                            lambda progress: _summary(tiles.build_tiles(c, progress=lambda x: progress(
                                "tiles", x, f"cutting {c.name} into tiles"))))
        return JSONResponse({"building": True, "job": job.view()}, status_code=202)

    @app.get("/api/flight/tile")
    def tile(f: str, cloud: str, node: int):
        c = cloud_path(f, cloud)
        meta = tiles.current_tiles(c)
        if meta is None or not 0 <= node < len(meta["nodes"]):
            raise NotFound(str(node))
        return Response(tiles.read_node(c, meta, node), media_type="application/octet-stream",
                        headers={"Cache-Control": "private, max-age=3600"})

    @app.post("/api/flight/cloud")
    def make_cloud(f: str, trajectory: str = "raw"):
        path = flight_path(f)
        config = pipeline_adapter.cloud_config(path, trajectory)
        job, started = jobs.start(f"{f}::cloud_{trajectory}", "cloud", lambda progress: pipeline_adapter.comparison_cloud(
            path, config, on_progress=progress))
        return JSONResponse({"job": job.view(), "started": started, "cloud": f"cloud_{trajectory}"},
                            status_code=202 if started else 200)

    # ------------------------------------------------------------------ live
    @app.get("/api/live")
    def live():
        return feed.snapshot()

    @app.get("/api/live/events")
    async def live_events(request: Request):
        async def stream():
            last = None
            yield "retry: 1000\n\n"
            while not await request.is_disconnected():
                snap = feed.snapshot()
                if snap["seq"] != last:
                    last = snap["seq"]
                    yield f"data: {json.dumps(snap, default=str)}\n\n"
                else:
                    yield ": idle\n\n"
                await asyncio.sleep(LIVE_EVENT_S)

        return StreamingResponse(stream(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})

    # ------------------------------------------------------------------ files under the root
    @app.get("/files/{rel:path}")
    def files(rel: str):
        path = resolve_under(root, rel)
        hidden = path.relative_to(root).parts
        if not path.is_file() or any(p.startswith(".") for p in hidden):
            raise NotFound(rel)
        return FileResponse(path, filename=path.name)

    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    return app


async def _json(request: Request):
    body = await request.body()
    if len(body) > MAX_BODY:
        raise ConfigError(f"request body over {MAX_BODY} bytes")
    try:
        return json.loads(body or b"null")
    except ValueError:
        raise ConfigError("the request body is not JSON") from None


def _summary(meta: dict) -> dict:
    """A job result without the bulky parts (tile node lists)."""
    return {k: v for k, v in meta.items() if k not in ("nodes", "valid_intervals")}


def _cloud_summary(cloud: Path) -> dict | None:
    side = cloud.with_suffix(cloud.suffix + ".json")
    try:
        data = json.loads(side.read_text())
    except (OSError, ValueError):
        return None
    return {k: data.get(k) for k in ("trajectory", "crs", "points_out", "flight_lines")}
