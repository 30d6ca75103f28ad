import numpy as np
import pytest

from aeromap.cloud.validity import ValidityFilter


def _stream(rng, duration=2.0, lost=((0.5, 0.7),)):
    t_data = np.arange(0.0005, duration, 0.001327)
    t_pos = np.arange(0.0, duration, 0.0069)
    ok = np.ones(len(t_pos), bool)
    for a, b in lost:
        ok[(t_pos >= a) & (t_pos < b)] = False
    t = np.concatenate([t_data, t_pos])
    is_pos = np.concatenate([np.zeros(len(t_data), bool), np.ones(len(t_pos), bool)])
    pos_ok = np.concatenate([np.zeros(len(t_data), bool), ok])
    ids = np.arange(len(t))
    # truth: a data packet is valid when both neighbouring position packets are ok
    k = np.searchsorted(t_pos, t_data, side="right") - 1
    truth = (k >= 0) & (k + 1 < len(t_pos)) & ok[np.clip(k, 0, None)] & ok[np.clip(k + 1, 0, len(ok) - 1)]
    return t, is_pos, pos_ok, ids, truth


def _run(f, t, is_pos, pos_ok, ids, arrival, chunk=300):
    order = np.argsort(arrival, kind="stable")
    got_ids, got_valid = [], []
    for s in range(0, len(order), chunk):
        sel = order[s:s + chunk]
        i, v = f.push(t[sel], is_pos[sel], pos_ok[sel], ids[sel])
        got_ids.append(i)
        got_valid.append(v)
    i, v = f.finish()
    got_ids.append(i)
    got_valid.append(v)
    ids_all, valid_all = np.concatenate(got_ids), np.concatenate(got_valid)
    result = np.zeros(len(t), bool)
    result[ids_all] = valid_all
    return ids_all, result


def test_in_order_stream_matches_the_rule():
    t, is_pos, pos_ok, ids, truth = _stream(np.random.default_rng(0))
    f = ValidityFilter(t_u=0.01)
    got_ids, valid = _run(f, t, is_pos, pos_ok, ids, t)
    n_data = int((~is_pos).sum())
    assert len(got_ids) == n_data and len(set(got_ids.tolist())) == n_data  # every data packet decided once
    assert np.array_equal(valid[~is_pos], truth)
    assert f.valid_packets == truth.sum()
    assert f.dropped["lock_lost"] > 0 and f.dropped["late"] == 0
    iv = f.valid_intervals
    assert len(iv) == 2 and iv[0, 1] == pytest.approx(0.4968, abs=0.007) and iv[1, 0] == pytest.approx(0.7038, abs=0.007)


def test_reordered_arrivals_within_the_window_change_nothing():
    rng = np.random.default_rng(1)
    t, is_pos, pos_ok, ids, truth = _stream(rng)
    arrival = t + 3e-4 + np.where(rng.random(len(t)) < 0.05, rng.uniform(1e-3, 4e-3, len(t)), 0.0)
    f = ValidityFilter(t_u=0.005)
    _, valid = _run(f, t, is_pos, pos_ok, ids, arrival)
    assert np.array_equal(valid[~is_pos], truth) and f.dropped["late"] == 0
    # memory: only the packets of the window (plus one chunk) are ever held
    assert f.max_pending < 300 + 0.005 / 0.001327 * 2 + 60


def test_too_short_window_drops_late_packets_and_counts_them():
    rng = np.random.default_rng(2)
    t, is_pos, pos_ok, ids, truth = _stream(rng, lost=())
    arrival = t + np.where(rng.random(len(t)) < 0.05, 0.02, 0.0)
    f = ValidityFilter(t_u=0.002)
    _, valid = _run(f, t, is_pos, pos_ok, ids, arrival, chunk=20)
    assert f.dropped["late"] > 0
    assert f.valid_packets + sum(f.dropped.values()) == int((~is_pos).sum())


def test_edges_are_dropped_with_their_reason():
    t = np.array([0.0, 0.001, 0.002, 0.01, 0.02, 0.021])
    is_pos = np.array([False, True, False, True, True, False])
    ok = np.array([False, True, False, True, True, False])
    f = ValidityFilter(t_u=0.0)
    _run(f, t, is_pos, ok, np.arange(6), t)
    assert f.dropped["before_first_position"] == 1 and f.dropped["after_last_position"] == 1
    assert f.valid_packets == 1
