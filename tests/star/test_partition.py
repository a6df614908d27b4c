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


# ----------------------------------------------------------------------------- initial cuts
def test_initial_cuts_replace_the_named_dimensions_only():
    spec = envs.oracle("PointFall-v0")
    default = Partition.from_oracle(spec)
    same = Partition.from_oracle(spec, "x=" + ",".join(f"{c:g}" for c in spec.initial_cuts[0]))
    assert np.array_equal(default.lowers, same.lowers) and np.array_equal(default.uppers, same.uppers)
    p = Partition.from_oracle(spec, " x = -4, 12 ;  y=-4,12,28 ")
    p.check()
    assert len(p) == 1 * 2 * 2  # x uncut, y cut at 12 only, z as the env cuts it (at 3)
    assert sorted(set(p.uppers[:, 1].tolist())) == [12.0, 28.0]
    assert sorted(set(p.lowers[:, 2].tolist())) == [0.0, 3.0]


@pytest.mark.parametrize("text, message", [
    ("q=0,1", "'q' is not a psi dimension of PointFall-v0; its dimensions: x, y, z"),
    ("x", "'x' is not NAME=c0,c1"),
    ("x=-4,12; x=-4,4,12", "'x' is given twice"),
    ("x=-4", "two or more finite, increasing"),
    ("x=-4,8,4,12", "two or more finite, increasing"),
    ("x=-4,inf", "two or more finite, increasing"),
    ("x=-4,a,12", "not a list of numbers"),
    ("x=-3,12", "must start at -4 and end at 12"),
])
def test_bad_initial_cuts_are_named(text, message):
    from star.partition import parse_cuts
    with pytest.raises(PartitionError, match=message.replace("(", r"\(")):
        parse_cuts(text, envs.oracle("PointFall-v0"))


def test_fall_bridge_box_has_its_centre_on_the_bridge():
    """The platform-level box over the pit that holds the bridge (the sunk block's footprint) has
    its centre on the bridge, where the Tutor is sent: with Fall's x uncut it lay at x = 4, on
    the bridge's edge (x from 4.04), half a step from falling into the pit."""
    from envs import maze
    for env_id in ("PointFall-v0", "AntFall-v0"):
        spec = envs.oracle(env_id)
        p = Partition.from_oracle(spec)
        (bx0, by0), (bx1, by1) = maze.block_box(env_id)
        (px0, py0), (px1, py1) = maze.pit_box(env_id)
        c = p.centers()
        over_pit = (c[:, 1] > py0) & (c[:, 1] < py1) & (c[:, 2] > 3)  # platform level, over the pit
        holds_bridge = over_pit & (p.lowers[:, 0] < bx1) & (p.uppers[:, 0] > bx0)
        assert holds_bridge.sum() == 1
        centre = c[holds_bridge][0]
        assert bx0 + 0.5 < centre[0] < bx1 - 0.5, (env_id, centre)


def test_the_agent_starts_from_the_configured_cuts():
    import gymnasium as gym
    from star.algos import make_agent
    from star.config import Config
    env = gym.make("PointFall-v0")
    for cuts, n in (("", 12), ("x=-4,12", 6), ("x=-4,0,4,8,12", 4 * 3 * 2), ("x=-4,0,4,8,12; z=0,6", 4 * 3 * 1)):
        cfg = Config.for_env("PointFall-v0", "star").override({"commander.initial_cuts": cuts})
        agent = make_agent("star", cfg, env)
        assert len(agent.partition) == n and agent.commander.n == n, cuts
