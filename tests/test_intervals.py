import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from aeromap import intervals as iv


def test_from_samples_splits_at_gaps():
    t = np.concatenate([np.arange(0, 10, 0.1), np.arange(20, 25, 0.1)])
    out = iv.from_samples(t, 0.5)
    assert np.allclose(out, [[0, 9.9], [20, 24.9]])


def test_merge_and_intersect_known():
    assert np.allclose(iv.merge([[5, 6], [0, 2], [1, 3]]), [[0, 3], [5, 6]])
    assert np.allclose(iv.intersect([[0, 10], [20, 30]], [[5, 25]]), [[5, 10], [20, 25]])
    assert iv.total(iv.intersect([[0, 1]], [[2, 3]])) == 0


interval_lists = st.lists(st.tuples(st.floats(0, 100), st.floats(0, 10)), max_size=12).map(
    lambda xs: iv.merge([[a, a + w] for a, w in xs if w > 0]))


@given(interval_lists, interval_lists)
def test_intersection_matches_a_dense_grid(a, b):
    grid = np.linspace(0, 111, 4001)

    def member(ivs):
        return np.any((grid[:, None] >= ivs[:, 0]) & (grid[:, None] < ivs[:, 1]), axis=1) if len(ivs) else np.zeros(len(grid), bool)

    both = member(iv.intersect(a, b))
    assert (both == (member(a) & member(b))).mean() > 0.995
    assert iv.total(iv.intersect(a, b)) <= min(iv.total(a), iv.total(b)) + 1e-9


def test_gap_steps_are_the_steps_over_twice_the_median():
    t = [0.0, 0.1, 0.2, 0.45, 0.55, 0.65, 0.86]  # steps 0.1 0.1 0.25 0.1 0.1 0.21; median 0.1
    dt, gap, step = iv.gap_steps(t)
    assert abs(step - 0.1) < 1e-12 and np.allclose(dt, np.diff(t))
    assert gap.tolist() == [False, False, True, False, False, True]
    assert iv.gap_steps([5.0])[1].size == 0 and iv.gap_steps([5.0])[2] == 0.0
    assert not iv.gap_steps([0.0, 0.0, 0.0])[1].any()  # a median step of 0: no gaps
