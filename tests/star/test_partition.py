import json

import numpy as np
import pytest

import envs
from star.partition import Partition, PartitionError


def _random_splits(p, rng, n=12):
    for _ in range(n):
        i = int(rng.integers(len(p)))
        dim = int(rng.integers(p.dim))
        at = rng.uniform(p.lowers[i, dim], p.uppers[i, dim])
        lo = np.stack([p.lowers[i], p.lowers[i]])
        hi = np.stack([p.uppers[i], p.uppers[i]])
        hi[0, dim] = lo[1, dim] = at
        p.split(i, lo, hi)
        p.check()  # invariants after every split


def test_lookup_matches_brute_force_after_random_splits():
    rng = np.random.default_rng(0)
    p = Partition.from_oracle(envs.oracle("PointMaze-v0"))
    _random_splits(p, rng)
    pts = rng.uniform(p.low, p.high, size=(2000, 2))
    idx = p.lookup(pts)
    inside = (pts[:, None] >= p.lowers) & (pts[:, None] <= p.uppers)
    assert inside.all(-1)[np.arange(len(pts)), idx].all()
    assert p.lookup(pts[0]) == idx[0]


def test_lookup_covers_the_upper_faces_and_clips_outside_points():
    p = Partition.from_oracle(envs.oracle("PointMaze-v0"))
    top = p.lookup(np.array([20.0, 20.0]))
    assert (p.uppers[top] == 20.0).all()
    assert p.lookup(np.array([100.0, -100.0])) == p.lookup(np.array([20.0, -4.0]))


def test_split_keeps_indices_of_other_boxes():
    p = Partition.from_oracle(envs.oracle("PointMaze-v0"))
    before = p.lowers.copy()
    lo = np.array([[-4.0, -4.0], [2.0, -4.0]])
    hi = np.array([[2.0, 8.0], [8.0, 8.0]])
    i = p.lookup(np.array([0.0, 0.0]))
    kids = p.split(i, lo, hi)
    assert kids == [i, 4]
    others = [k for k in range(4) if k != i]
    assert (p.lowers[others] == before[others]).all()
    p.check()


def test_check_detects_overlap_and_gaps():
    p = Partition([0, 0], [2, 2], [[0, 0], [0.5, 0]], [[1, 2], [2, 2]])
    with pytest.raises(PartitionError, match="overlap"):
        p.check()
    q = Partition([0, 0], [2, 2], [[0, 0]], [[1, 2]])
    with pytest.raises(PartitionError, match="cover"):
        q.check()


def test_bad_split_is_refused():
    p = Partition.from_oracle(envs.oracle("PointMaze-v0"))
    with pytest.raises(PartitionError):
        p.split(0, [[-4, -4], [0, -4]], [[0, 8], [4, 8]])  # does not cover box 0


def test_json_round_trip_has_the_contract_keys():
    p = Partition.from_oracle(envs.oracle("PointMazeCam-v0"))
    _random_splits(p, np.random.default_rng(1), 5)
    d = json.loads(json.dumps(p.to_dict()))
    assert set(d) == {"dim", "names", "low", "high", "boxes"}
    assert set(d["boxes"][0]) == {"lower", "upper"}
    q = Partition.from_dict(d)
    assert np.array_equal(q.lowers, p.lowers) and np.array_equal(q.uppers, p.uppers)
    q.check()


def test_distance_to_a_goal_of_fewer_coordinates():
    p = Partition([0, 0, 0], [4, 4, 4], [[0, 0, 0], [2, 0, 0]], [[2, 4, 4], [4, 4, 4]])
    assert np.allclose(p.distance_to([3.0, 5.0]), [np.hypot(1, 1), 1.0])  # over x, y only
    assert np.allclose(p.distance_to([3.0, 5.0, 2.0]), [np.hypot(1, 1), 1.0])
