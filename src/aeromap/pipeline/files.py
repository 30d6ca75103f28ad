"""File access shared by the stages: memory maps, atomic writes of files and folders, stale temp files.

Every output is written under a temporary name beside it, ``.NAME.partial-PID.EXT`` (a folder:
``.NAME.partial-PID``), and renamed into place only when complete, so a failure or a kill never
leaves a partial output under the final name. The temporary is removed when the writer fails or
is interrupted (Ctrl-C, and SIGTERM through the CLI, which raises it as an interruption); after a
SIGKILL or a power cut, the next write into the same folder removes the temporaries of processes
that no longer exist (:func:`remove_stale_partials`). A folder replaced whole
(:func:`staged_folder`) is moved aside as ``.NAME.partial-PID.old`` for the instant of the swap;
killed then, the old folder is put back by that sweep.
"""

from __future__ import annotations

import contextlib
import mmap
import os
import re
import shutil
from pathlib import Path

import numpy as np

from aeromap.errors import AeromapError, ConfigError

PARTIAL = re.compile(r"^\..+\.partial-(\d+)(\.[^/]*)?$")


class MappedFile:
    """A read-only memory map of a file, as a uint8 array ``buf``.

    :meth:`release` drops the resident pages of a range already processed, so a
    stream through a file of any size keeps a bounded resident set.
    """

    def __init__(self, path):
        path = Path(path)
        if path.is_dir():
            raise AeromapError(f"{path}: is a folder; expected a file")
        if not path.is_file():
            raise AeromapError(f"{path}: no such file")
        self._mmap = None
        if path.stat().st_size == 0:
            self.buf = np.zeros(0, np.uint8)
            return
        with open(path, "rb") as f:
            self._mmap = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        self.buf = np.frombuffer(self._mmap, np.uint8)

    def release(self, end: int) -> None:
        """Drop resident pages of bytes [0, end)."""
        if self._mmap is None or not hasattr(mmap, "MADV_DONTNEED"):
            return
        end = (end // mmap.PAGESIZE) * mmap.PAGESIZE
        if end > 0:
            self._mmap.madvise(mmap.MADV_DONTNEED, 0, end)


def map_file(path) -> np.ndarray:
    """A read-only uint8 memory map of ``path`` (an empty array for an empty file)."""
    return MappedFile(path).buf


def pid_alive(pid: int) -> bool:
    """Is there a process with this id (ours or another user's)?"""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_partials(folder, *, recursive: bool = False) -> list[Path]:
    """Remove the temporaries (``.NAME.partial-PID...``) of dead processes in ``folder`` (and the
    folders below it when ``recursive``); returns them."""
    folder = Path(folder)
    removed = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for entry in entries:
        path = Path(entry.path)
        m = PARTIAL.match(entry.name)
        if m is None:
            if recursive and entry.is_dir(follow_symlinks=False):
                removed += remove_stale_partials(path, recursive=True)
            continue
        if pid_alive(int(m.group(1))):
            continue
        original = folder / entry.name[1:entry.name.index(".partial-")]
        if entry.name.endswith(".old") and entry.is_dir(follow_symlinks=False) and not original.exists():
            with contextlib.suppress(OSError):  # killed while swapping folders: the old one comes back
                os.replace(path, original)
                removed.append(path)
            continue
        with contextlib.suppress(OSError):
            if entry.is_dir(follow_symlinks=False):
                shutil.rmtree(path)
            else:
                path.unlink()
            removed.append(path)
    return removed


def temp_path(final, suffix: str | None = None) -> Path:
    """The temporary name of ``final`` for this process: ``.STEM.partial-PID.EXT`` beside it (``suffix``
    replaces EXT)."""
    final = Path(final)
    if suffix is None:
        suffix = final.suffix
    stem = final.name[:-len(final.suffix)] if final.suffix else final.name
    return final.with_name(f".{stem}.partial-{os.getpid()}{suffix}")


def _make_folders(folder: Path, final: Path) -> list[Path]:
    """Create ``folder`` and the missing ones above it (returned, to be removed again on failure);
    refuse a file in the way; sweep the stale temporaries of ``folder``."""
    missing = []
    parent = folder
    while not parent.exists():
        missing.append(parent)
        parent = parent.parent
    if not parent.is_dir():
        raise ConfigError(f"{final}: {parent} is a file, not a folder")
    created = []
    try:
        for d in reversed(missing):
            d.mkdir()
            created.append(d)
    except BaseException:
        _remove_empty(created)
        raise
    remove_stale_partials(folder)
    return created


def _prepare(final: Path) -> list[Path]:
    if final.is_dir():
        raise ConfigError(f"{final}: is a folder; expected the path of a file to write")
    return _make_folders(final.parent, final)


def _remove_empty(folders: list[Path]) -> None:
    for d in reversed(folders):
        with contextlib.suppress(OSError):
            d.rmdir()


def _discard(paths, created: list[Path]) -> None:
    for p in paths:
        with contextlib.suppress(FileNotFoundError):
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
    _remove_empty(created)


@contextlib.contextmanager
def atomic_path(final, suffix: str | None = None):
    """Yield a temporary path beside ``final``; rename it to ``final`` only on success.

    On any exception (or interruption) the temporary file is removed, and so are the folders
    created for it, so no partial output is ever left under the final name. ``suffix`` keeps the
    extension (for writers that choose their encoding by it).
    """
    final = Path(final)
    created = _prepare(final)
    tmp = temp_path(final, suffix)
    try:
        yield tmp
        os.replace(tmp, final)
    except BaseException:
        _discard([tmp], created)
        raise


@contextlib.contextmanager
def atomic_paths(*finals):
    """Temporary paths for files that belong together, renamed into place together on success.

    The last path is the group's commit record: it is removed before the others are replaced and
    renamed last, so after a kill at any moment either it is absent (readers must then treat the
    group as missing) or every file of the group is the new one.
    """
    finals = [Path(f) for f in finals]
    created = []
    try:
        for f in finals:
            created += _prepare(f)
        tmps = [temp_path(f) for f in finals]
        yield tmps
        with contextlib.suppress(FileNotFoundError):
            finals[-1].unlink()
        for tmp, final in zip(tmps, finals):
            os.replace(tmp, final)
    except BaseException:
        _discard(locals().get("tmps", []), created)
        raise


@contextlib.contextmanager
def staged_folder(final, *, force: bool = False):
    """Yield a temporary folder beside ``final`` to fill; it becomes ``final`` only on success.

    ``final`` must not exist, or be empty, or ``force`` must be given: then the old folder is
    replaced whole (nothing of it stays beside the new files). On failure or interruption the
    temporary folder is removed.
    """
    final = Path(final)
    if final.parent.is_dir():
        remove_stale_partials(final.parent)  # first: it may put back a folder a killed swap had moved aside
    if final.exists() and not final.is_dir():
        raise ConfigError(f"{final}: is a file; expected a folder to write")
    if final.is_dir() and any(final.iterdir()) and not force:
        n = sum(1 for _ in final.iterdir())
        raise ConfigError(f"{final}: is not empty ({n} entries); give --force to replace it whole, or another folder")
    created = _make_folders(final.parent, final)
    tmp = final.with_name(f".{final.name}.partial-{os.getpid()}")
    old = final.with_name(f".{final.name}.partial-{os.getpid()}.old")
    try:
        tmp.mkdir()
        yield tmp
    except BaseException:
        _discard([tmp], created)
        raise
    moved = False
    try:
        if final.exists():
            os.replace(final, old)
            moved = True
        os.replace(tmp, final)
    except BaseException:
        if moved and not final.exists():  # the old folder goes back
            os.replace(old, final)
        _discard([tmp], created)
        raise
    if moved:
        shutil.rmtree(old, ignore_errors=True)
