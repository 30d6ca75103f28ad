"""Background jobs of the web app (processing a flight, building its viewer tiles).

A job runs in a worker thread and records its progress; the page polls it, so a reload
finds it again. One job per (flight, kind) at a time: a second request while one runs
gets the running job back (two users pressing "process" get one run). The pipeline's own
per-flight lock still guards against a run started elsewhere (the CLI): that one fails
with the pipeline's message.
"""

from __future__ import annotations

import threading
import time
import traceback
import uuid
from dataclasses import asdict, dataclass, field
from typing import Callable

from aeromap.errors import AeromapError

MAX_EVENTS = 200


@dataclass
class Job:
    id: str
    flight: str
    kind: str
    state: str = "queued"  # queued | running | done | failed
    stage: str | None = None
    fraction: float = 0.0
    message: str = ""
    stages: dict = field(default_factory=dict)  # stage -> fraction
    overall: float | None = None  # the whole run, when the work reports it
    events: list = field(default_factory=list)  # (seconds since start, stage, message)
    started: float = field(default_factory=time.time)
    finished: float | None = None
    result: dict | None = None
    error: str | None = None

    def view(self) -> dict:
        out = asdict(self)
        out["elapsed_s"] = (self.finished or time.time()) - self.started
        return out


class JobManager:
    def __init__(self, max_workers: int = 1):
        self._lock = threading.Lock()
        self._jobs: dict[str, Job] = {}
        self._slots = threading.Semaphore(max_workers)

    def start(self, flight: str, kind: str, work: Callable[["Progress"], dict]) -> tuple[Job, bool]:
        """Run ``work(progress)`` for ``flight`` unless a ``kind`` job of it is already running;
        (job, started). ``progress(stage, fraction, message)``; ``progress.overall(fraction)``."""
        with self._lock:
            current = self.latest(flight, kind)
            if current is not None and current.state in ("queued", "running"):
                return current, False
            job = Job(uuid.uuid4().hex[:12], flight, kind)
            self._jobs[job.id] = job
        threading.Thread(target=self._run, args=(job, work), name=f"job-{kind}-{job.id}", daemon=True).start()
        return job, True

    def _progress(self, job: Job, stage: str, fraction: float, message: str = "") -> None:
        with self._lock:
            job.stage, job.fraction, job.message = stage, max(0.0, min(1.0, float(fraction))), message
            job.stages[stage] = job.fraction
            if message and (not job.events or job.events[-1][2] != message):
                job.events.append((round(time.time() - job.started, 2), stage, message))
                del job.events[:-MAX_EVENTS]

    def _run(self, job: Job, work) -> None:
        with self._slots:
            job.state = "running"
            try:
                job.result = work(Progress(self, job))
                job.state = "done"
            except AeromapError as e:
                job.error, job.state = str(e), "failed"
            except Exception as e:  # noqa: BLE001 (a bug in a stage must reach the page, not kill the server)
                job.error, job.state = f"{e.__class__.__name__}: {e}", "failed"
                job.events.append((round(time.time() - job.started, 2), job.stage, traceback.format_exc(limit=4)))
            finally:
                job.finished = time.time()

    def get(self, job_id: str) -> Job | None:
        return self._jobs.get(job_id)

    def latest(self, flight: str, kind: str | None = None) -> Job | None:
        jobs = [j for j in self._jobs.values() if j.flight == flight and (kind is None or j.kind == kind)]
        return max(jobs, key=lambda j: j.started) if jobs else None

    def running(self) -> list[Job]:
        return [j for j in self._jobs.values() if j.state in ("queued", "running")]


class Progress:
    """What a job's work reports: ``progress(stage, fraction, message)`` per stage and
    ``progress.overall(fraction)`` for the whole run."""

    def __init__(self, manager: JobManager, job: Job):
        self._manager, self._job = manager, job

    def __call__(self, stage: str, fraction: float, message: str = "") -> None:
        self._manager._progress(self._job, stage, fraction, message)

    def overall(self, fraction: float) -> None:
        self._job.overall = max(0.0, min(1.0, float(fraction)))
