"""Which decoded returns go into a cloud, and their columns, in one pass over a chunk.

A return is kept when its data packet is valid (thesis 3.2.3, :mod:`aeromap.cloud.validity`),
its time lies in the trajectory's span and its return type passes the return filter; each
kept return also gets its flight line, from the times at which the line id changes. Drops
are counted by the first reason that applies (invalid packet, outside the trajectory,
return filter), as the cloud's summary reports them.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from aeromap.cloud.georef import searchsorted_near
from aeromap.formats import vlp16

RETURN_FILTERS = ("all", "strongest", "last")  # the VLP-16 has no first return
BLOCK = 16384  # returns per parallel work item
KEPT_COLUMNS = ("t_gps", "x", "y", "z", "elevation", "intensity", "return_number", "number_of_returns", "ring",
                "laser_id")


def wanted_returns(return_type: np.ndarray, returns: str) -> np.ndarray:
    """Which returns the return filter ``returns`` keeps (a dual-mode return that is both the
    strongest and the last passes either filter)."""
    if returns == "strongest":
        return (return_type == vlp16.RETURN_STRONGEST) | (return_type == vlp16.RETURN_BOTH)
    if returns == "last":
        return (return_type == vlp16.RETURN_LAST) | (return_type == vlp16.RETURN_BOTH)
    return np.ones(len(return_type), bool)


@nb.njit(cache=True, inline="always")
def _reason(packet_ok, t, t_lo, t_hi, rt, filter_code):
    """0 kept, 1 invalid packet, 2 outside [t_lo, t_hi], 3 dropped by the return filter."""
    if not packet_ok:
        return 1
    if not (t >= t_lo and t <= t_hi):
        return 2
    if filter_code == 1 and not (rt == vlp16.RETURN_STRONGEST or rt == vlp16.RETURN_BOTH):
        return 3
    if filter_code == 2 and not (rt == vlp16.RETURN_LAST or rt == vlp16.RETURN_BOTH):
        return 3
    return 0


@nb.njit(cache=True, parallel=True)
def _count(packet, packet_valid, t, rt, t_lo, t_hi, filter_code, counts):
    n = len(t)
    for block in nb.prange(counts.shape[0]):
        kept = invalid = outside = filtered = 0
        for j in range(block * BLOCK, min(n, (block + 1) * BLOCK)):
            reason = _reason(packet_valid[packet[j]], t[j], t_lo, t_hi, rt[j], filter_code)
            kept += reason == 0
            invalid += reason == 1
            outside += reason == 2
            filtered += reason == 3
        counts[block, 0], counts[block, 1], counts[block, 2], counts[block, 3] = kept, invalid, outside, filtered


@nb.njit(cache=True, parallel=True)
def _gather(packet, packet_valid, t, rt, t_lo, t_hi, filter_code, starts, change_t, line_after,
            x, y, z, el, inten, rn, nr, ring, laser,
            o_t, o_x, o_y, o_z, o_el, o_inten, o_rn, o_nr, o_ring, o_laser, o_line):
    n = len(t)
    for block in nb.prange(len(starts)):
        m = starts[block]
        k = -1
        for j in range(block * BLOCK, min(n, (block + 1) * BLOCK)):
            if _reason(packet_valid[packet[j]], t[j], t_lo, t_hi, rt[j], filter_code) != 0:
                continue
            o_t[m] = t[j]
            o_x[m], o_y[m], o_z[m], o_el[m] = x[j], y[j], z[j], el[j]
            o_inten[m], o_rn[m], o_nr[m], o_ring[m], o_laser[m] = inten[j], rn[j], nr[j], ring[j], laser[j]
            k = searchsorted_near(change_t, t[j], k)
            o_line[m] = line_after[k]
            m += 1


def select_returns(cols: dict, packet_valid: np.ndarray, t_span: tuple, returns: str, line_change_t: np.ndarray,
                   line_after: np.ndarray, alloc=None) -> tuple[dict, dict]:
    """The kept returns of a decoded chunk and the drop counts.

    ``cols``: decoded returns with ``t_gps`` (GPS s), ``packet`` (index into ``packet_valid``),
    ``return_type`` and the :data:`KEPT_COLUMNS`; ``t_span``: (first, last) trajectory time;
    ``returns``: one of :data:`RETURN_FILTERS`; flight lines: a return at time t is on line
    ``line_after[searchsorted(line_change_t, t)]``. Returns (the :data:`KEPT_COLUMNS` and
    ``line`` of the kept returns in their order, {"invalid", "outside", "filtered"} counts).
    ``alloc(name, n, dtype)``: where the kept columns go (default: new arrays).
    """
    t, packet, rt = cols["t_gps"], cols["packet"], cols["return_type"]
    code = RETURN_FILTERS.index(returns)
    t_lo, t_hi = float(t_span[0]), float(t_span[1])
    counts = np.zeros(((len(t) + BLOCK - 1) // BLOCK, 4), np.int64)
    _count(packet, packet_valid, t, rt, t_lo, t_hi, code, counts)
    starts = np.concatenate([[0], np.cumsum(counts[:, 0])[:-1]]).astype(np.int64) if len(counts) else \
        np.zeros(0, np.int64)
    kept = int(counts[:, 0].sum())
    alloc = alloc or (lambda name, n, dtype: np.empty(n, dtype))
    out = {k: alloc(f"kept_{k}", kept, cols[k].dtype) for k in KEPT_COLUMNS}
    out["line"] = alloc("kept_line", kept, line_after.dtype)
    _gather(packet, packet_valid, t, rt, t_lo, t_hi, code, starts, np.asarray(line_change_t, np.float64), line_after,
            *(cols[k] for k in KEPT_COLUMNS[1:]), *(out[k] for k in KEPT_COLUMNS), out["line"])
    dropped = counts[:, 1:].sum(0)
    return out, {"invalid": int(dropped[0]), "outside": int(dropped[1]), "filtered": int(dropped[2])}
