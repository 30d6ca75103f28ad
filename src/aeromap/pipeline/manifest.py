"""The product manifest of a flight: what was made from what, and whether it is still current.

``FLIGHT/products/manifest.json`` records, for every product (a stage's output: one or
several files), the key it was made under and the SHA-256 of each of its files. A key is
the hash of the stage's name and version, the code it runs, its configuration section and
the content hashes of its inputs; a stage reruns exactly when its key changes. Content
hashes are streamed and remembered by (size, mtime, ctime, inode): a file is read again
only when one of these changes, and ctime cannot be set back by a user, so a file replaced
by another of the same size with an old mtime is noticed.

A product of several files is replaced as one (:meth:`Manifest.commit`): its entry is
removed, the new files are renamed into place, then the new entry is written. A reader
trusts a product only when its entry is present and its files still hash as recorded, so
a kill at any point leaves, at worst, a product that is recomputed.

The manifest also holds the flight's NED origin once it is fixed (:mod:`.flight`).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import time
from functools import lru_cache
from pathlib import Path

from aeromap import __version__
from aeromap.errors import AeromapError

MANIFEST_NAME = "manifest.json"
FORMAT_VERSION = 1


def _stat_key(st: os.stat_result) -> list:
    return [st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino]


def sha256_file(path: Path, block: int = 8 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()


def key_of(payload: dict) -> str:
    """A stable hash of a JSON-serializable description."""
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()


@lru_cache(maxsize=1)
def code_version() -> str:
    """The package version plus a hash of the source of every module that makes products
    (everything but the CLI, the web app and the in-field code): a developer's change to
    a filter invalidates the products it made even without a version bump."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256(__version__.encode())
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root).as_posix()
        if rel.split("/")[0] in ("cli", "web", "field"):
            continue
        h.update(rel.encode())
        h.update(path.read_bytes())
    return f"{__version__}+{h.hexdigest()[:16]}"


@contextlib.contextmanager
def _flock(path: Path):
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        yield fd
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


class Manifest:
    """``products/manifest.json`` of one flight. Every change is a read-modify-write under a
    short file lock, written atomically."""

    def __init__(self, products: Path, *, read_only: bool = False):
        self.products = Path(products)
        self.path = self.products / MANIFEST_NAME
        self._lock_path = self.products / ".manifest.lock"
        self.read_only = read_only  # nothing is written (what a dry run may look at)
        self._hashes: dict = {}  # this object's own memo of the hashes (a read-only one writes none)

    def read(self) -> dict:
        try:
            data = json.loads(self.path.read_text())
        except FileNotFoundError:
            return {"format": FORMAT_VERSION, "products": {}, "files": {}}
        except (OSError, ValueError) as e:
            raise AeromapError(f"{self.path}: unreadable product manifest ({e}); delete it to rebuild") from None
        data.setdefault("products", {})
        data.setdefault("files", {})
        return data

    def _write(self, data: dict) -> None:
        tmp = self.path.with_name(f".{self.path.name}.partial-{os.getpid()}")
        tmp.write_text(json.dumps(data, indent=1, sort_keys=True))
        os.replace(tmp, self.path)

    @contextlib.contextmanager
    def updating(self):
        """Yield the manifest's data for changes; written back when the block ends without error
        (read-only: the changes are dropped)."""
        if self.read_only:
            yield self.read()
            return
        with _flock(self._lock_path):
            data = self.read()
            yield data
            self._write(data)

    # content hashes -------------------------------------------------------------------
    def _rel(self, path: Path) -> str:
        path = Path(path).resolve()
        try:
            return path.relative_to(self.products.parent.resolve()).as_posix()
        except ValueError:
            return str(path)

    def digests(self, paths) -> dict:
        """``{relative path: sha256}`` of existing files (missing files: None); hashes are
        remembered by size + mtime + ctime + inode and recomputed only when one changed."""
        known = {**self.read()["files"], **self._hashes}
        out, fresh = {}, {}
        for p in paths:
            p = Path(p)
            rel = self._rel(p)
            try:
                st = p.stat()
            except FileNotFoundError:
                out[rel] = None
                continue
            memo = known.get(rel)
            if memo is not None and memo["stat"] == _stat_key(st):
                out[rel] = memo["sha256"]
                continue
            digest = sha256_file(p)
            if _stat_key(p.stat()) == _stat_key(st):  # not changed while we read it
                fresh[rel] = {"stat": _stat_key(st), "sha256": digest}
            out[rel] = digest
        self._hashes.update(fresh)
        if fresh and self.products.parent.is_dir():
            with contextlib.suppress(OSError), self.updating() as data:
                data["files"].update(fresh)
        return out

    # products -------------------------------------------------------------------------
    def entry(self, name: str) -> dict | None:
        """The product's record: ``key``, ``files`` ([relative path, sha256] in the stage's order),
        ``summary``, ``config``, ``stage``, ``code``, ``made_utc``."""
        return self.read()["products"].get(name)

    def is_current(self, name: str, key: str) -> bool:
        """The product ``name`` exists under ``key`` and its files still hash as recorded."""
        entry = self.entry(name)
        if entry is None or entry.get("key") != key:
            return False
        files = {Path(self.products.parent, rel): digest for rel, digest in entry["files"]}
        now = self.digests(files)
        return all(now.get(self._rel(p)) == d for p, d in files.items())

    def commit(self, name: str, key: str, staged: dict, record: dict) -> None:
        """Replace product ``name`` by the files ``staged`` (final path -> temp path) as one."""
        with self.updating() as data:
            data["products"].pop(name, None)
        for final in staged:  # no old file left beside new ones if this is cut short
            Path(final).unlink(missing_ok=True)
        for final, tmp in staged.items():
            os.replace(tmp, final)
        digests = self.digests(staged)
        with self.updating() as data:
            data["products"][name] = {**record, "key": key, "files": [[rel, d] for rel, d in digests.items()],
                                      "code": code_version(),
                                      "made_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}

    def forget(self, name: str) -> None:
        with self.updating() as data:
            data["products"].pop(name, None)


@contextlib.contextmanager
def processing_lock(products: Path):
    """Hold the flight's processing lock; :class:`AeromapError` when another run holds it.
    The lock is the kernel's (flock): it dies with the process that held it."""
    path = Path(products) / ".process.lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        holder = path.read_text().strip() if path.exists() else "?"
        raise AeromapError(f"{Path(products).parent}: already being processed (process {holder or '?'} holds "
                           f"{path}); wait for it to finish") from None
    try:
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)
