"""Bounded neighbourhoods: exact against brute force, the same on both paths, linear in memory."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import pishgu_edge.neighbours as nb
from pishgu_edge.neighbours import neighbour_lists


def brute_force(xy, radius, k, frame):
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    near = (d < radius) & (frame[:, None] == frame[None])
    np.fill_diagonal(near, False)
    return [set(np.argsort(np.where(near[i], d[i], np.inf), kind="stable")[: min(k, near[i].sum())].tolist())
            for i in range(len(xy))]


def as_sets(lists):
    return [set(row[row >= 0].tolist()) for row in lists]


@settings(max_examples=90, deadline=None)
@given(n=st.integers(0, 60), k=st.integers(1, 12), radius=st.floats(0.5, 20), frames=st.integers(1, 4),
       seed=st.integers(0, 2**16), path=st.sampled_from(["dense", "frames", "tree"]))
def test_lists_are_the_k_nearest_within_the_radius(n, k, radius, frames, seed, path):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-30, 30, (n, 2)).round(1)  # rounding makes exact distance ties common
    frame = rng.integers(0, frames, n)
    saved = nb.DENSE_MAX, nb.FRAME_MAX
    nb.DENSE_MAX, nb.FRAME_MAX = {"dense": (10**9, 0), "frames": (-1, 10**9), "tree": (-1, 0)}[path]
    try:
        got = neighbour_lists(xy, radius, k, frame)
    finally:
        nb.DENSE_MAX, nb.FRAME_MAX = saved
    assert got.shape == (n, k) and got.dtype == np.int64
    want = brute_force(xy, radius, k, frame)
    for i, (row, ref) in enumerate(zip(as_sets(got), want)):
        assert len(row) == len(ref) and i not in row
        # The same count; with ties at the k-th distance the members may differ, the distances may not.
        d = np.linalg.norm(xy - xy[i], axis=1)
        assert sorted(d[list(row)].round(9)) == sorted(d[list(ref)].round(9))
        assert all(frame[j] == frame[i] and d[j] < radius for j in row)


def test_many_small_frames_take_all_pairs_within_each_and_agree_with_the_grid(monkeypatch):
    rng = np.random.default_rng(1)
    frame = np.repeat(np.arange(80), rng.integers(1, 12, 80))  # predict_frames: many small frames
    xy = rng.uniform(0, 8, (len(frame), 2)).round(1)  # frames overlap in space: only the index separates them
    got = neighbour_lists(xy, 3.0, 4, frame)  # n > DENSE_MAX, every frame <= FRAME_MAX: all pairs per frame
    for i, (row, ref) in enumerate(zip(as_sets(got), brute_force(xy, 3.0, 4, frame))):
        d = np.linalg.norm(xy - xy[i], axis=1)
        assert sorted(d[list(row)].round(9)) == sorted(d[list(ref)].round(9))
    monkeypatch.setattr(nb, "FRAME_MAX", 0)  # the k-d tree: the same distances
    grid = neighbour_lists(xy, 3.0, 4, frame)
    for i, (a, b) in enumerate(zip(as_sets(got), as_sets(grid))):
        d = np.linalg.norm(xy - xy[i], axis=1)
        assert sorted(d[list(a)].round(9)) == sorted(d[list(b)].round(9))


def test_per_frame_path_in_blocks_with_any_frame_ids_and_sizes(monkeypatch):
    """The per-frame path split into blocks of a few frames gives the brute-force distances; frame ids may be any
    integers (not a bincount range); frames of very unequal sizes are padded by size class, not to the largest."""
    rng = np.random.default_rng(3)
    sizes = rng.integers(2, 9, 60)
    frame = np.repeat(rng.choice(10**15, 60, replace=False), sizes)  # huge, sparse ids
    xy = rng.uniform(0, 6, (len(frame), 2)).round(1)
    calls = []
    monkeypatch.setattr(nb, "_BLOCK_PAIRS", 100)  # a few frames a block
    real = nb._frame_lists
    monkeypatch.setattr(nb, "_frame_lists", lambda *a: calls.append(1) or real(*a))
    got = neighbour_lists(xy, 2.5, 3, frame)
    assert calls
    for i, (row, ref) in enumerate(zip(as_sets(got), brute_force(xy, 2.5, 3, frame))):
        d = np.linalg.norm(xy - xy[i], axis=1)
        assert sorted(d[list(row)].round(9)) == sorted(d[list(ref)].round(9))
    skewed = np.r_[np.zeros(30, np.int64), np.arange(1, 400)]  # one frame of 30, 399 of one subject: no padding
    xy = rng.uniform(0, 6, (len(skewed), 2))  # of the small ones to 30 (frames go by size class)
    assert as_sets(neighbour_lists(xy, 2.5, 3, skewed)) == brute_force(xy, 2.5, 3, skewed)


def test_grid_and_dense_agree_on_a_large_frame(monkeypatch):
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 120, (700, 2))
    dense = neighbour_lists(xy, 10.0, 8)
    monkeypatch.setattr(nb, "DENSE_MAX", 0)
    assert as_sets(neighbour_lists(xy, 10.0, 8)) == as_sets(dense)


def test_huge_and_far_coordinates_do_not_overflow():
    xy = np.array([[4.5e6, 5e5], [4.5e6 + 1, 5e5], [-3e38, 3e38], [3e38, -3e38]] + [[1e9 + i, 0] for i in range(300)])
    lists = neighbour_lists(xy, 10.0, 4)
    assert set(lists[0]) == {1, -1} and set(lists[2]) == {-1}
    assert len(set(lists[100][lists[100] >= 0])) == 4


@pytest.mark.parametrize("n", [0, 1])
def test_no_neighbours_for_tiny_frames(n):
    assert (neighbour_lists(np.zeros((n, 2)), 5.0, 3) == -1).all()


@pytest.mark.parametrize("seed", range(5))
def test_float32_never_decides_the_radius_or_a_near_tie(seed):
    """The dense path works in float32 but must give float64's answer where float32 cannot tell."""
    rng = np.random.default_rng(seed)
    xy = 1000.0 + rng.uniform(-500, 500, (150, 2))  # wide and off the origin: coarse float32 distances
    radius, k = 10.0, 2
    direction = rng.normal(size=2)
    direction /= np.linalg.norm(direction)
    for i, (inside, outside, near, nearer) in enumerate([(0, 1, 2, 3), (10, 11, 12, 13)]):
        o = xy[inside]
        xy[outside] = o + direction * radius * (1 + 1e-7)  # just outside R
        xy[near] = o - direction * radius * (1 - 1e-7)  # just inside R
        xy[nearer] = o + np.array([-direction[1], direction[0]]) * radius * (1 - 2e-7)  # nearer by 1e-7 R
        xy[20 + i] = o + direction[::-1] * 3.0  # the nearest, at 3 m
    lists = neighbour_lists(xy, radius, k)
    want = brute_force(xy, radius, k, np.zeros(len(xy), int))
    assert as_sets(lists) == want
    assert as_sets(lists)[0] == {20, 3} and as_sets(lists)[10] == {21, 13}
