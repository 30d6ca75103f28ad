"""``aeromap process-day``: every flight of a day, in parallel on a Dask cluster.

A local cluster (one worker process per core by default) or an existing cluster named by
its scheduler address: that is how a team with more flights than one machine scales out.
Each flight runs :func:`aeromap.pipeline.process.process_flight` in a worker on one core
(one thread for its compiled kernels and its LAZ compression): the parallelism of a batch
is across flights, so N workers use N cores. A flight that fails is reported with its error
and never stops the others. The
flights' own locks keep two batches (or a batch and a user) from processing one flight
at once.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Callable

from aeromap.errors import AeromapError, ConfigError


def find_flights(day) -> list[Path]:
    """Flight folders (holding a flight.toml) under ``day``, at any depth, sorted."""
    day = Path(day)
    if not day.is_dir():
        raise ConfigError(f"{day}: no such folder")
    found = sorted(p.parent for p in day.rglob("flight.toml") if "products" not in p.relative_to(day).parts)
    if not found:
        raise ConfigError(f"{day}: no flight folder (a folder with flight.toml) inside")
    return found


def process_one(flight: str, config: str | None, force: bool, threads: int | None) -> dict:
    """One flight in a worker: the summary of :func:`process_flight`, or the error in one line."""
    started = time.perf_counter()
    try:
        if threads is not None:
            import numba

            numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
        from aeromap.pipeline.process import process_flight

        s = process_flight(flight, config=config, force=force, threads=threads)
        return {"flight": flight, "status": "ok", "wall_time_s": time.perf_counter() - started,
                "outputs": s["outputs"], "points": s.get("cloud", {}).get("points_out"),
                "gnss_rejected": s.get("trajectory", {}).get("gnss_rejected"),
                "reused": [k for k, v in s["stages"].items() if v["reused"]], "worker_pid": os.getpid()}
    except Exception as e:  # noqa: BLE001 - any failure of one flight is that flight's result
        return {"flight": flight, "status": "failed", "wall_time_s": time.perf_counter() - started,
                "error": f"{type(e).__name__}: {e}".splitlines()[0], "outputs": [], "worker_pid": os.getpid()}


def process_day(day, *, workers: int | None = None, scheduler: str | None = None, config=None,
                force: bool = False, on_result: Callable[[int, int, dict | None], None] | None = None) -> dict:
    """Process every flight under ``day``; returns ``{"flights": [per-flight result], ...}``."""
    from dask.distributed import Client, LocalCluster, as_completed

    flights = find_flights(day)
    if config is not None and not Path(config).is_file():
        raise ConfigError(f"--config {config}: no such file")
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers {workers}: must be at least 1")
    started = time.perf_counter()
    cores = len(os.sched_getaffinity(0))
    cluster = None
    if scheduler is None:
        n = workers or cores
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address="127.0.0.1:0",
                               host="127.0.0.1", silence_logs=40)
        client = Client(cluster)
    else:
        try:
            client = Client(scheduler, timeout=10)
        except (OSError, TimeoutError) as e:
            raise AeromapError(f"--scheduler {scheduler}: cannot connect ({e})") from None
        try:
            client.wait_for_workers(1, timeout=30)
        except TimeoutError:
            client.close()
            raise AeromapError(f"--scheduler {scheduler}: no worker joined within 30 s") from None
        n = len(client.scheduler_info()["workers"])
    try:
        futures = [client.submit(process_one, str(f), str(config) if config else None, force, 1,
                                 key=f"aeromap-{i}-{f.name}", pure=False) for i, f in enumerate(flights)]
        results = {}
        if on_result:
            on_result(0, len(flights), None)
        for done, fut in enumerate(as_completed(futures), 1):
            try:
                r = fut.result()
            except Exception as e:  # the worker itself died (killed, out of memory): the flight failed
                r = {"flight": str(flights[futures.index(fut)]), "status": "failed", "wall_time_s": 0.0,
                     "error": f"worker lost: {type(e).__name__}: {e}".splitlines()[0], "outputs": []}
            results[r["flight"]] = r
            if on_result:
                on_result(done, len(flights), r)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return {"day": str(day), "workers": n, "wall_time_s": time.perf_counter() - started,
            "flights": [results[str(f)] for f in flights]}
