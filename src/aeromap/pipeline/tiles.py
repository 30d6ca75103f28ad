"""Point tiles for the web viewer: a LAS/LAZ cloud as an octree with levels of detail, in typed arrays.

Browsers draw what they can read directly; common browser LAS loaders reject LAS 1.4, so the
cloud is re-cut once into nodes whose columns are plain little-endian arrays:

- The cloud's bounding cube is quantized to ``BITS`` bits per axis and the points are sorted
  by Morton code, so every octree node (and every grid cell inside it) is one run of the
  sorted array.
- Levels of detail as in Potree's grid sampling: the root keeps, of each cell of a
  ``GRID``³ grid over its cube, the point nearest the cell's centre; each child does the same
  with the points left, on a grid twice as fine; a node with at most ``LEAF_POINTS`` points
  left keeps them all. A viewer draws the nodes near the camera deep and far ones shallow,
  so what it draws depends on the screen, not on the size of the flight.
- Inside a node the points are shuffled, so that any first part of a node is an even sample
  of it: a viewer short of budget draws a prefix.
- ``points.bin`` holds, per node, ``count`` positions as uint16 x/y/z inside the node's cube
  (``(u + 0.5) / 65536`` of its side), intensity uint16, GPS time float32 (s after
  ``t0``, the cloud's first LAS ``gps_time``) and flight line uint16 (LAS point source id),
  each block padded to 4 bytes. ``tiles.json`` lists the nodes (level, cell x/y/z at that
  level, count, byte offset) and the ranges the colour maps need. It is written last and
  names the source file's size and mtime: tiles are current when those match.

Points outside the header's bounds (a header that lies) are clamped to the cube and counted.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numba as nb
import numpy as np

from aeromap.errors import AeromapError
from aeromap.pipeline.files import atomic_path

TILES_VERSION = 1
BITS = 21  # quantization bits per axis (63-bit Morton codes)
GRID_BITS = 7  # a node's sampling grid: 2**7 = 128 cells per side
LEAF_POINTS = 30_000
TILES_DIR = "tiles"


def tiles_dir(cloud: Path) -> Path:
    """Where the tiles of ``cloud`` live: ``<cloud's folder>/tiles/<cloud file name>/``."""
    cloud = Path(cloud)
    return cloud.parent / TILES_DIR / cloud.name


def _source_stamp(cloud: Path) -> dict:
    st = Path(cloud).stat()
    return {"name": Path(cloud).name, "size": st.st_size, "mtime_ns": st.st_mtime_ns}


@functools.lru_cache(maxsize=16)
def _index(path: str, size: int, mtime_ns: int) -> dict:
    """A tile index parsed once per version of its file (the viewer asks for hundreds of nodes)."""
    return json.loads(Path(path).read_text())


def current_tiles(cloud: Path) -> dict | None:
    """The tile index of ``cloud`` if it was built from the file as it is now, else None (the
    index is shared between callers: read it, never change it)."""
    index = tiles_dir(cloud) / "tiles.json"
    try:
        st = index.stat()
        meta = _index(str(index), st.st_size, st.st_mtime_ns)
    except (OSError, ValueError):
        return None
    if meta.get("version") != TILES_VERSION or meta.get("source") != _source_stamp(cloud):
        return None
    if (index.parent / "points.bin").stat().st_size != meta["bytes"]:
        return None
    return meta


def node_block_sizes(count: int) -> tuple[int, int, int, int]:
    """Bytes of the position, intensity, time and line blocks of a node of ``count`` points."""
    pad = lambda b: (b + 3) & ~3  # noqa: E731
    return pad(6 * count), pad(2 * count), 4 * count, pad(2 * count)


@nb.njit(cache=True)
def _spread3(v):
    """The 21 low bits of ``v`` spread to every third bit of a uint64."""
    x = np.uint64(v) & np.uint64(0x1FFFFF)
    x = (x | (x << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
    x = (x | (x << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
    x = (x | (x << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
    x = (x | (x << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
    x = (x | (x << np.uint64(2))) & np.uint64(0x1249249249249249)
    return x


@nb.njit(cache=True, parallel=True)
def morton_codes(q):
    """Morton code (x lowest bit of each triple) of (n, 3) quantized uint32 coordinates."""
    out = np.empty(len(q), np.uint64)
    for i in nb.prange(len(q)):
        out[i] = _spread3(q[i, 0]) | (_spread3(q[i, 1]) << np.uint64(1)) | (_spread3(q[i, 2]) << np.uint64(2))
    return out


@nb.njit(cache=True)
def assign_levels(keys, q, leaf_points, grid_bits, bits):
    """Level of detail of each point of a Morton-sorted cloud (see the module docstring).

    ``keys``: sorted Morton codes; ``q``: the quantized coordinates in the same order.
    Returns int8 levels and the deepest level used."""
    n = len(keys)
    level = np.full(n, -1, np.int8)
    left = n
    depth = 0
    max_depth = bits - grid_bits
    while left > 0:
        node_shift = np.uint64(3 * (bits - depth))
        cell_bits = bits - depth - grid_bits
        cell_shift = np.uint64(3 * cell_bits)
        half = 0.5 * (1 << cell_bits)
        i = 0
        while i < n:
            node = keys[i] >> node_shift
            j = i
            unassigned = 0
            while j < n and (keys[j] >> node_shift) == node:
                if level[j] < 0:
                    unassigned += 1
                j += 1
            if unassigned == 0:
                i = j
                continue
            if unassigned <= leaf_points or depth == max_depth:
                for k in range(i, j):
                    if level[k] < 0:
                        level[k] = depth
                left -= unassigned
                i = j
                continue
            k = i
            while k < j:  # the cells of this node: runs of key >> cell_shift
                cell = keys[k] >> cell_shift
                best = -1
                best_d = 0.0
                m = k
                while m < j and (keys[m] >> cell_shift) == cell:
                    if level[m] < 0:
                        d = 0.0
                        for c in range(3):
                            centre = ((q[m, c] >> cell_bits) << cell_bits) + half
                            d += (q[m, c] - centre) ** 2
                        if best < 0 or d < best_d:
                            best, best_d = m, d
                    m += 1
                if best >= 0:
                    level[best] = depth
                    left -= 1
                k = m
            i = j
        depth += 1
    return level, depth - 1


@nb.njit(cache=True)
def _decode3(code):
    """Inverse of :func:`morton_codes` for one code: (x, y, z)."""
    out = np.zeros(3, np.int64)
    for c in range(3):
        v = np.uint64(0)
        for b in range(21):
            v |= ((code >> np.uint64(3 * b + c)) & np.uint64(1)) << np.uint64(b)
        out[c] = v
    return out


@nb.njit(cache=True)
def node_cells(prefixes):
    """(m, 3) cell coordinates at their level of node Morton prefixes."""
    out = np.empty((len(prefixes), 3), np.int64)
    for i in range(len(prefixes)):
        out[i] = _decode3(prefixes[i])
    return out


@nb.njit(cache=True)
def shuffle_within(starts, counts, seed=12345):
    """A permutation that shuffles each run ``[start, start + count)`` (Fisher-Yates, xorshift)."""
    n = 0
    for c in counts:
        n += c
    perm = np.arange(n)
    state = np.uint64(seed) | np.uint64(1)
    for k in range(len(starts)):
        s, c = starts[k], counts[k]
        for i in range(c - 1, 0, -1):
            state ^= state << np.uint64(13)
            state ^= state >> np.uint64(7)
            state ^= state << np.uint64(17)
            j = int(state % np.uint64(i + 1))
            perm[s + i], perm[s + j] = perm[s + j], perm[s + i]
    return perm


@nb.njit(cache=True, parallel=True)
def node_local_u16(q, order, starts, counts, levels, cells, bits):
    """Positions inside each node's cube as uint16 (``u / 65536`` of the side) of the points
    ``q[order]``, node by node."""
    out = np.empty((len(order), 3), np.uint16)
    for k in nb.prange(len(starts)):
        side_bits = bits - levels[k]
        for i in range(starts[k], starts[k] + counts[k]):
            j = order[i]
            for c in range(3):
                local = q[j, c] - (cells[k, c] << side_bits)
                out[i, c] = (local >> (side_bits - 16)) if side_bits >= 16 else (local << (16 - side_bits))
    return out


@nb.njit(cache=True)
def quantize(raw, las_scale, offset_from_lo, scale, out):
    """out = floor((raw * las_scale + offset_from_lo) * scale) clamped to [0, 2**BITS); returns
    how many were clamped."""
    top = (1 << BITS) - 1
    clamped = 0
    for i in range(len(raw)):
        v = np.floor((raw[i] * las_scale + offset_from_lo) * scale)
        if v < 0 or v > top:
            clamped += 1
            v = min(max(v, 0.0), float(top))
        out[i] = np.uint32(v)
    return clamped


def _read_cloud(cloud: Path, chunk_points: int, progress):
    """Quantized coordinates and the viewer's columns of a LAS/LAZ file, read in chunks."""
    import laspy

    with laspy.open(cloud) as reader:
        h = reader.header
        n = int(h.point_count)
        if n == 0:
            raise AeromapError(f"{cloud}: the cloud has no point")
        lo, hi = np.asarray(h.mins, np.float64), np.asarray(h.maxs, np.float64)
        side = float(np.max(hi - lo)) or 1.0
        side *= 1.0 + 1e-9
        scale = (1 << BITS) / side
        names = set(h.point_format.dimension_names)
        q = np.empty((n, 3), np.uint32)
        intensity = np.zeros(n, np.uint16)
        gps_time = np.zeros(n, np.float64)
        line = np.zeros(n, np.uint16)
        clamped = 0
        done = 0
        las_scale, las_offset = np.asarray(h.scales, np.float64), np.asarray(h.offsets, np.float64)
        for chunk in reader.chunk_iterator(chunk_points):
            m = len(chunk)
            for c, axis in enumerate("XYZ"):  # the stored integers, scaled in the kernel
                clamped += quantize(np.asarray(chunk[axis]), las_scale[c], las_offset[c] - lo[c], scale,
                                    q[done:done + m, c])
            if "intensity" in names:
                intensity[done:done + m] = chunk["intensity"]
            if "gps_time" in names:
                gps_time[done:done + m] = chunk["gps_time"]
            if "point_source_id" in names:
                line[done:done + m] = chunk["point_source_id"]
            done += m
            if progress:
                progress(0.6 * done / n)
        crs = None
        try:
            parsed = h.parse_crs()
            crs = parsed.name if parsed is not None else None
        except Exception:  # noqa: BLE001 (laspy raises several kinds for odd VLRs; the name is decoration)
            crs = None
    return q[:done], intensity[:done], gps_time[:done], line[:done], lo, hi, side, clamped, crs


def build_tiles(cloud, out_dir=None, *, leaf_points: int = LEAF_POINTS, chunk_points: int = 2_000_000,
                progress=None) -> dict:
    """Cut ``cloud`` (.las/.laz) into viewer tiles in ``out_dir`` (default :func:`tiles_dir`);
    returns the index (also written as ``tiles.json``). ``progress(fraction)`` is called as it goes."""
    import time

    cloud = Path(cloud)
    if not cloud.is_file():
        raise AeromapError(f"{cloud}: no such cloud file")
    out = Path(out_dir) if out_dir is not None else tiles_dir(cloud)
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    stamp = _source_stamp(cloud)
    q, intensity, gps_time, line, lo, hi, side, clamped, crs = _read_cloud(cloud, chunk_points, progress)
    clock = {"read": time.perf_counter() - started}
    keys = morton_codes(q)
    order = np.argsort(keys)  # equal codes are equal quantized positions: no need for a stable sort
    keys, q = keys[order], q[order]
    clock["sort"] = time.perf_counter() - started - sum(clock.values())
    level, deepest = assign_levels(keys, q, leaf_points, GRID_BITS, BITS)
    clock["levels"] = time.perf_counter() - started - sum(clock.values())
    if progress:
        progress(0.8)
    by_level = np.argsort(level, kind="stable")  # Morton order kept inside each level
    prefix = (keys >> (3 * (BITS - level.astype(np.int64))).astype(np.uint64))[by_level]
    level = level[by_level]
    del keys
    new_node = np.ones(len(level), bool)
    new_node[1:] = (level[1:] != level[:-1]) | (prefix[1:] != prefix[:-1])
    starts = np.flatnonzero(new_node)
    counts = np.diff(np.append(starts, len(level)))
    node_level = level[starts].astype(np.int64)
    node_prefix = prefix[starts]
    del prefix, level
    cells = node_cells(node_prefix)
    within = by_level[shuffle_within(starts, counts)]  # any prefix of a node is a uniform sample of it
    final = order[within]
    local = node_local_u16(q, within, starts, counts, node_level, cells, BITS)
    t0 = float(gps_time.min())
    columns = (intensity[final], (gps_time[final] - t0).astype(np.float32), line[final])
    clock["nodes"] = time.perf_counter() - started - sum(clock.values())
    offsets = np.zeros(len(starts), np.int64)
    with atomic_path(out / "points.bin") as tmp, open(tmp, "wb") as f:
        at = 0
        for k, (s, c) in enumerate(zip(starts, counts)):  # one iteration per node (thousands), not per point
            offsets[k] = at
            sizes = node_block_sizes(int(c))
            for block, size in zip((local[s:s + c], *(col[s:s + c] for col in columns)), sizes):
                raw = np.ascontiguousarray(block).astype(block.dtype.newbyteorder("<"), copy=False).tobytes()
                f.write(raw + bytes(size - len(raw)))
                at += size
    clock["write"] = time.perf_counter() - started - sum(clock.values())
    parent_of = {(int(lv), int(p)): k for k, (lv, p) in enumerate(zip(node_level, node_prefix))}
    parents = [parent_of.get((int(lv) - 1, int(p) >> 3), -1) if lv > 0 else -1
               for lv, p in zip(node_level, node_prefix)]
    sample = slice(None, None, max(1, len(q) // 200_000))
    z = lo[2] + (q[sample, 2].astype(np.float64) + 0.5) * side / (1 << BITS)  # (Morton order: any sample)
    meta = {"version": TILES_VERSION, "source": stamp, "crs": crs, "points": int(len(q)),
            "clamped_points": clamped, "origin": lo.tolist(), "bounds_max": hi.tolist(), "side": side,
            "centre": (lo + side / 2).tolist(),
            "grid": 1 << GRID_BITS, "levels": int(deepest) + 1, "t0": t0, "bytes": int(at),
            "ranges": {"z": [float(v) for v in np.percentile(z, [1, 99])],
                       "intensity": [float(v) for v in np.percentile(columns[0][sample], [1, 99])],
                       "gps_time": [0.0, float(columns[1].max())], "line": [int(line.min()), int(line.max())]},
            "layout": {"position": "uint16 x3, (u + 0.5) / 65536 of the node's side from its corner",
                       "intensity": "uint16", "gps_time": "float32, s after t0", "line": "uint16",
                       "padding": "each block padded to 4 bytes"},
            "node_fields": ["level", "x", "y", "z", "count", "offset", "parent"],
            "nodes": [[int(lv), *map(int, cell), int(c), int(o), int(p)]
                      for lv, cell, c, o, p in zip(node_level, cells, counts, offsets, parents)],
            "build_seconds": {**{k: round(v, 3) for k, v in clock.items()},
                              "total": round(time.perf_counter() - started, 3)}}
    with atomic_path(out / "tiles.json") as tmp:
        tmp.write_text(json.dumps(meta))
    if progress:
        progress(1.0)
    return meta



def read_node(cloud, meta: dict, index: int) -> bytes:
    """The bytes of node ``index`` of the tiles of ``cloud`` (see the module docstring)."""
    if not 0 <= index < len(meta["nodes"]):
        raise AeromapError(f"{cloud}: no tile node {index} (0 .. {len(meta['nodes']) - 1})")
    node = meta["nodes"][index]
    size = sum(node_block_sizes(node[4]))
    with open(tiles_dir(cloud) / "points.bin", "rb") as f:
        f.seek(node[5])
        return f.read(size)
