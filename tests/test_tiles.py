"""Viewer tiles: every point once, in its node's cube, with its attributes; grid sampling per level."""

import json
import os

import laspy
import numpy as np
import pytest

from aeromap.errors import AeromapError
from aeromap.pipeline import tiles


def _write_cloud(path, n=60_000, seed=3):
    """A LAS 1.4 cloud: a sloped terrain patch with a box on it, three flight lines."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, 120, n) + 456_000.0
    y = rng.uniform(0, 60, n) + 5_550_000.0
    z = 150 + 0.05 * (x - 456_000) + np.where((np.abs(x - 456_060) < 5) & (np.abs(y - 5_550_030) < 5), 4.0, 0.0)
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.array([0.001] * 3)
    header.offsets = np.array([456_000.0, 5_550_000.0, 0.0])
    las = laspy.LasData(header)
    las.x, las.y, las.z = x, y, z
    las.intensity = rng.integers(0, 256, n).astype(np.uint16)
    las.gps_time = 4.6e8 + np.linspace(0, 90, n) + rng.uniform(0, 1e-4, n)  # distinct even as float32 offsets
    las.point_source_id = np.minimum(3, (las.gps_time - 4.6e8) // 30 + 1).astype(np.uint16)
    las.write(path)
    return laspy.read(path)


def _decode(cloud, meta):
    """Every node's points back to coordinates and columns, with the node index of each."""
    rows = []
    for k, node in enumerate(meta["nodes"]):
        level, ix, iy, iz, count, offset, parent = node
        buf = tiles.read_node(cloud, meta, k)
        pos_b, int_b, t_b, _ = tiles.node_block_sizes(count)
        assert len(buf) == sum(tiles.node_block_sizes(count))
        u = np.frombuffer(buf, "<u2", 3 * count).reshape(-1, 3).astype(np.float64)
        size = meta["side"] / 2 ** level
        corner = np.asarray(meta["origin"]) + np.array([ix, iy, iz]) * size
        xyz = corner + (u + 0.5) / 65536 * size
        inten = np.frombuffer(buf, "<u2", count, pos_b)
        t = np.frombuffer(buf, "<f4", count, pos_b + int_b)
        line = np.frombuffer(buf, "<u2", count, pos_b + int_b + t_b)
        rows.append((np.full(count, k), xyz, inten, t, line))
    return [np.concatenate(c) for c in zip(*rows)]


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    path = tmp_path_factory.mktemp("tiles") / "cloud.las"
    src = _write_cloud(path)
    meta = tiles.build_tiles(path, leaf_points=4000)
    return path, src, meta


def test_every_point_once_with_its_attributes(built):
    path, src, meta = built
    node, xyz, inten, t, line = _decode(path, meta)
    assert meta["points"] == len(src.x) == len(xyz) and meta["clamped_points"] == 0
    # match points by GPS time (unique here); position within a node's quantization step
    order_src = np.argsort(src.gps_time)
    order_tiles = np.argsort(t, kind="stable")
    got_t = t[order_tiles].astype(np.float64) + meta["t0"]
    assert np.allclose(got_t, np.asarray(src.gps_time)[order_src], atol=2e-5)
    want = np.stack([src.x, src.y, src.z], 1)[order_src]
    levels = np.array([n[0] for n in meta["nodes"]])[node[order_tiles]]
    step = meta["side"] / 2 ** levels / 65536 + meta["side"] / 2 ** tiles.BITS  # uint16 in the node + quantization
    assert np.all(np.abs(xyz[order_tiles] - want) <= step[:, None] + 1e-9 * meta["side"])
    assert np.array_equal(inten[order_tiles], np.asarray(src.intensity)[order_src])
    assert np.array_equal(line[order_tiles], np.asarray(src.point_source_id)[order_src])


def test_octree_nodes_and_grid_sampling(built):
    path, _, meta = built
    nodes = meta["nodes"]
    assert nodes[0][:4] == [0, 0, 0, 0] and nodes[0][6] == -1 and meta["levels"] >= 3
    node, xyz, *_ = _decode(path, meta)
    for k, (level, ix, iy, iz, count, offset, parent) in enumerate(nodes):
        if parent >= 0:  # a child's cube is one octant of its parent's
            p = nodes[parent]
            assert p[0] == level - 1 and [ix >> 1, iy >> 1, iz >> 1] == p[1:4]
        size = meta["side"] / 2 ** level
        lo = np.asarray(meta["origin"]) + np.array([ix, iy, iz]) * size
        mine = xyz[node == k]
        assert np.all((mine >= lo - 1e-6) & (mine <= lo + size + 1e-6))
        has_children = any(n[6] == k for n in nodes)
        if has_children:  # an inner node keeps at most one point per cell of its grid
            cell = np.floor((mine - lo) / (size / meta["grid"])).astype(np.int64)
            assert len(np.unique(cell, axis=0)) == len(cell)
        else:
            assert count <= 4000 or level == tiles.BITS - tiles.GRID_BITS
    # coarse levels are spread over the whole patch (a sample, not a corner), and so is any
    # first part of a node (nodes are shuffled: a viewer short of budget draws a prefix)
    root = xyz[node == 0]
    assert np.ptp(root[:, 0]) > 100 and np.ptp(root[:, 1]) > 50 and len(root) < 0.5 * len(xyz)
    head = root[: len(root) // 20]
    assert np.ptp(head[:, 0]) > 90 and np.ptp(head[:, 1]) > 45
    assert abs(np.mean(head[:, 0]) - np.mean(root[:, 0])) < 10


def test_tiles_are_rebuilt_when_the_cloud_changes(built, tmp_path):
    path, _, meta = built
    assert tiles.current_tiles(path) == json.loads((tiles.tiles_dir(path) / "tiles.json").read_text())
    other = tmp_path / "c.las"
    _write_cloud(other, n=5000, seed=4)
    tiles.build_tiles(other)
    assert tiles.current_tiles(other) is not None
    st = other.stat()
    os.utime(other, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert tiles.current_tiles(other) is None
    assert tiles.build_tiles(other)["points"] == 5000 and tiles.current_tiles(other) is not None
    with pytest.raises(AeromapError, match="no tile node"):
        tiles.read_node(other, tiles.current_tiles(other), 10**6)


def test_shuffle_within_keeps_each_run():
    starts, counts = np.array([0, 5, 5, 105]), np.array([5, 0, 100, 1])
    perm = tiles.shuffle_within(starts, counts)
    assert sorted(perm) == list(range(106))
    for s, c in zip(starts, counts):
        assert sorted(perm[s:s + c]) == list(range(s, s + c))
    assert not np.array_equal(perm[5:105], np.arange(5, 105))


def test_morton_codes_round_trip():
    rng = np.random.default_rng(0)
    q = rng.integers(0, 1 << tiles.BITS, (1000, 3)).astype(np.uint32)
    codes = tiles.morton_codes(q)
    assert np.array_equal(tiles.node_cells(codes), q.astype(np.int64))
    # Morton order: the first 3 bits are the root octant (x lowest)
    octant = (q[:, 0] >> 20) | ((q[:, 1] >> 20) << 1) | ((q[:, 2] >> 20) << 2)
    assert np.array_equal(codes >> np.uint64(60), octant.astype(np.uint64))
