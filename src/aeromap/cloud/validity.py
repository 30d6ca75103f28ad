"""Lidar time validity (thesis 3.2.2-3.2.3) with a bounded reorder buffer.

Packets reach the recorder out of order (UDP, switches). They are put onto one timeline
by their device time; a packet is *confirmed* once a later arrival shows the timeline has
moved ``t_u`` seconds past it (no later arrival may then precede it). A confirmed data
packet is valid only if the position packets just before and just after it (on the
timeline) both report PPS locked and a valid GPRMC; otherwise it is dropped with the
reason. Memory holds only the packets of the last ``t_u`` seconds, whatever the capture length.

Drop reasons: ``lock_lost`` (a neighbouring position packet without PPS lock or valid
GPRMC), ``before_first_position`` / ``after_last_position`` (no position packet on one
side), ``late`` (arrived after its place on the timeline was already confirmed).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from aeromap import intervals

REASONS = ("lock_lost", "before_first_position", "after_last_position", "late")


@dataclass
class ValidityFilter:
    """Streaming classifier: :meth:`push` chunks in arrival order, then :meth:`finish`."""

    t_u: float = 0.05
    dropped: Counter = field(default_factory=Counter)
    valid_packets: int = 0
    _pend_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    _pend_pos: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    _pend_ok: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    _pend_id: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    _newest: float = -np.inf
    _confirmed_until: float = -np.inf
    _last_pos_t: float = np.nan
    _last_pos_ok: bool = False
    _intervals: list = field(default_factory=list)
    max_pending: int = 0

    def push(self, t, is_position, position_ok, ids) -> tuple[np.ndarray, np.ndarray]:
        """Add packets (arrival order): device time ``t`` (s), kind, position validity, caller ids.

        Returns (ids, valid) of the data packets classified by this call.
        """
        t = np.asarray(t, np.float64)
        is_position = np.asarray(is_position, bool)
        ids = np.asarray(ids, np.int64)
        late = t < self._confirmed_until
        late_data = late & ~is_position
        self.dropped["late"] += int(late_data.sum())
        keep = ~late
        self._pend_t = np.concatenate([self._pend_t, t[keep]])
        self._pend_pos = np.concatenate([self._pend_pos, is_position[keep]])
        self._pend_ok = np.concatenate([self._pend_ok, np.asarray(position_ok, bool)[keep]])
        self._pend_id = np.concatenate([self._pend_id, ids[keep]])
        if len(t):
            self._newest = max(self._newest, float(t.max()))
        out_ids, out_valid = self._classify(self._newest - self.t_u)
        return (np.concatenate([ids[late_data], out_ids]),
                np.concatenate([np.zeros(int(late_data.sum()), bool), out_valid]))

    def finish(self) -> tuple[np.ndarray, np.ndarray]:
        """Classify everything still buffered (end of capture)."""
        ids, valid = self._classify(np.inf)
        rest = ~self._pend_pos
        self.dropped["after_last_position"] += int(rest.sum())
        ids = np.concatenate([ids, self._pend_id[rest]])
        valid = np.concatenate([valid, np.zeros(int(rest.sum()), bool)])
        self._pend_t = self._pend_t[:0]
        self._pend_pos, self._pend_ok, self._pend_id = self._pend_pos[:0], self._pend_ok[:0], self._pend_id[:0]
        return ids, valid

    @property
    def valid_intervals(self) -> np.ndarray:
        return intervals.merge(np.asarray(self._intervals).reshape(-1, 2))

    def _classify(self, horizon: float):
        self.max_pending = max(self.max_pending, len(self._pend_t))
        order = np.argsort(self._pend_t, kind="stable")
        t, pos, ok, ids = self._pend_t[order], self._pend_pos[order], self._pend_ok[order], self._pend_id[order]
        confirmed = t < horizon
        # data can be classified only up to the last confirmed position packet
        conf_pos = np.flatnonzero(confirmed & pos)
        if len(conf_pos) == 0:
            self._keep(t, pos, ok, ids, np.ones(len(t), bool))
            return np.zeros(0, np.int64), np.zeros(0, bool)
        last = conf_pos[-1]
        done = np.zeros(len(t), bool)
        done[:last + 1] = True
        self._confirmed_until = max(self._confirmed_until, float(t[last]))
        pos_t = np.concatenate([[self._last_pos_t], t[conf_pos]])
        pos_ok = np.concatenate([[self._last_pos_ok], ok[conf_pos]])
        data = np.flatnonzero(done & ~pos)
        # index of the position packet before each data packet in pos_t (0 = carried state)
        prev = np.searchsorted(t[conf_pos], t[data], side="right")
        nxt = prev + 1
        no_prev = np.isnan(pos_t[prev])
        valid = ~no_prev & pos_ok[prev] & pos_ok[nxt]
        self.dropped["before_first_position"] += int(no_prev.sum())
        self.dropped["lock_lost"] += int((~no_prev & ~valid).sum())
        self.valid_packets += int(valid.sum())
        both = pos_ok[:-1] & pos_ok[1:] & ~np.isnan(pos_t[:-1])
        self._intervals.extend(np.stack([pos_t[:-1][both], pos_t[1:][both]], 1).tolist())
        self._last_pos_t, self._last_pos_ok = float(t[last]), bool(ok[last])
        self._keep(t, pos, ok, ids, ~done)
        return ids[data], valid

    def _keep(self, t, pos, ok, ids, mask):
        self._pend_t, self._pend_pos, self._pend_ok, self._pend_id = t[mask], pos[mask], ok[mask], ids[mask]
