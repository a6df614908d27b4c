"""The point twins: walls, scripted success, Fall's block and pit, Cam's gate, the vector env."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import envs
from envs import maze
from envs.point import HALF, PointCore, PointMazeEnv, PointVecEnv

from envs_scripts import WAYPOINTS, run_waypoints


def _overlaps(x, y, boxes):
    """Where footprints centred at (x, y) (N,) overlap any of `boxes` (n, 2, 2)."""
    lo, hi = boxes[:, 0], boxes[:, 1]  # (n, 2)
    return ((x[:, None] + HALF > lo[:, 0]) & (x[:, None] - HALF < hi[:, 0])
            & (y[:, None] + HALF > lo[:, 1]) & (y[:, None] - HALF < hi[:, 1])).any(axis=1)


def _free_cell_centres(env_id):
    lay = maze.layout(env_id)
    boxes = np.concatenate([lay.cell_boxes(maze.FREE)])
    return boxes.mean(axis=1)  # (n, 2)


@pytest.mark.parametrize("env_id", envs.POINT_IDS)
def test_driving_into_every_wall_never_enters_it(env_id):
    """From every free cell, full thrust in each of 8 directions for 40 steps: no footprint ever
    overlaps a wall (nor the closed gate), and the point does press against the walls."""
    centres = _free_cell_centres(env_id)
    dirs = np.array([(np.cos(a), np.sin(a)) for a in np.arange(8) * np.pi / 4])
    starts = np.repeat(centres, len(dirs), axis=0)
    thrust = np.tile(dirs * 1.5, (len(centres), 1))  # clipped to [-1, 1] by the env
    core = PointCore(env_id, len(starts))
    core.reset(np.random.default_rng(0), None, "eval")
    core.x[:], core.y[:] = starts.T
    core.heading[:] = 2.0  # Cam: never the gate's heading
    act = np.zeros((core.n, core.act_dim))
    act[:, :2] = thrust
    solid = maze.wall_boxes(env_id)
    gate = maze.gate_box(env_id)
    if gate is not None:
        solid = np.concatenate([solid, gate[None]])
    for _ in range(40):
        core.step(act)
        assert not _overlaps(core.x, core.y, solid).any()
    low, high = maze.layout(env_id).bounds()
    touching = np.isclose(core.x, low[0] + HALF, atol=1e-3) | np.isclose(core.x, high[0] - HALF, atol=1e-3)
    assert touching.any()


@pytest.mark.parametrize("env_id", envs.POINT_IDS)
def test_scripted_path_reaches_the_eval_goal(env_id):
    env = gym.make(env_id)
    trace = run_waypoints(env, WAYPOINTS[env_id])
    obs, reward, info = trace[-1]
    assert info["success"] and len(trace) < 150
    np.testing.assert_allclose(info["goal"], envs.oracle(env_id).eval_goal)
    assert reward == pytest.approx(-info["distance"])
    assert not any(step_info["success"] for _, _, step_info in trace[:-1])


@pytest.mark.parametrize("env_id", envs.POINT_IDS)
def test_random_actions_rarely_reach_the_eval_goal(env_id):
    vec = envs.make_point_vec(env_id, 256, seed=3, goal_mode="eval")
    vec.reset()
    rng = np.random.default_rng(3)
    ever = np.zeros(256, bool)
    for _ in range(500):
        ever |= vec.step(rng.uniform(-1, 1, (256, vec.core.act_dim)))[4]["success"]
    assert ever.mean() < 0.05


def test_fall_push_sinks_the_block_and_it_carries_the_point():
    env = gym.make("PointFall-v0")
    trace = run_waypoints(env, WAYPOINTS["PointFall-v0"])
    core = env.unwrapped.core
    assert core.dropped[0] and core.block_y[0] >= core.block_drop_y - 1e-9
    zs = np.array([obs[2] for obs, _, _ in trace])
    assert zs.min() == pytest.approx(maze.WALL_HEIGHT + 0.5)  # never fell: the block bridged the pit
    assert max(obs[1] for obs, _, _ in trace) > maze.pit_box("PointFall-v0")[1, 1]  # crossed it


def test_fall_into_the_pit_without_the_block_is_final():
    """Walking into the pit at x = 0 drops z below the platform; from there no action succeeds."""
    pit = maze.pit_box("PointFall-v0")
    vec = envs.make_point_vec("PointFall-v0", 128, seed=1, goal_mode="eval")
    vec.reset()
    core = vec.core
    core.x[:], core.y[:] = 0.0, 10.0
    for _ in range(10):
        obs = vec.step(np.tile([0.0, 1.0], (128, 1)))[0]
    assert (obs[:, 2] < maze.WALL_HEIGHT).all() and core.fallen.all() and not core.dropped.any()
    rng = np.random.default_rng(1)
    for _ in range(400):
        obs, _, _, _, info = vec.step(rng.uniform(-1, 1, (128, 2)))
        assert not info["success"].any() and (obs[:, 2] < maze.WALL_HEIGHT).all()
        assert ((obs[:, :2] >= pit[0]) & (obs[:, :2] <= pit[1])).all()
    # And analytically: the pit's nearest point to the goal is still farther than the radius.
    spec = envs.oracle("PointFall-v0")
    nearest = np.array([0.0, pit[1, 1], 0.5])
    assert np.linalg.norm(nearest - spec.eval_goal) > spec.success_radius


def _cam_core(x, y, heading):
    core = PointCore("PointMazeCam-v0", len(x))
    core.reset(np.random.default_rng(0), None, "eval")
    core.x[:], core.y[:], core.heading[:] = x, y, heading
    core.vx[:] = core.vy[:] = 0.0
    return core


def test_cam_gate_opens_exactly_under_the_condition():
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-4, 20, (2, 8000))
    solid = np.concatenate([maze.wall_boxes("PointMazeCam-v0"), maze.gate_box("PointMazeCam-v0")[None]])
    free = ~_overlaps(x, y, solid)  # states the point can be in
    x, y = x[free], y[free]
    n = len(x)
    h = rng.uniform(-np.pi, np.pi, n)
    core = _cam_core(x, y, h)
    core.step(np.zeros((n, 3)))  # no motion, no turn: the gate sees the placed state
    expected = (x >= 16) & (x <= 20) & (y <= 8) & (h >= -1) & (h <= 0)
    assert expected.sum() > 10
    np.testing.assert_array_equal(core.gate_open, expected)


def test_cam_upper_half_unreachable_until_the_gate_opens_and_then_it_stays_open():
    # Up column x = 16 at full thrust with the wrong heading: stopped under the gate.
    core = _cam_core(np.full(2, 16.0), np.full(2, 0.0), np.array([1.0, -0.5]))
    gate = maze.gate_box("PointMazeCam-v0")
    up = np.array([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    for _ in range(100):
        core.step(up)
        assert core.y[0] < gate[0, 1] - HALF + 1e-9
    # The second point had the camera heading at the spot: its gate opened and it went through.
    assert core.gate_open.tolist() == [False, True]
    assert core.y[1] > gate[1, 1]
    for _ in range(20):  # turning away and leaving the spot does not close it
        core.step(np.array([[0.0, 1.0, 1.0], [0.0, 1.0, 1.0]]))
    assert core.gate_open[1]


@pytest.mark.parametrize("env_id", envs.POINT_IDS)
def test_vector_env_matches_the_single_env_step_for_step(env_id):
    single = gym.make(env_id)
    vec = gym.make_vec(env_id, num_envs=1, vectorization_mode="vector_entry_point")
    obs_s, _ = single.reset(seed=7)
    obs_v, _ = vec.reset(seed=7)
    rng = np.random.default_rng(7)
    for _ in range(200):
        np.testing.assert_array_equal(obs_s, obs_v[0])
        act = rng.uniform(-1, 1, single.action_space.shape).astype(np.float32)
        obs_s, r_s, *_ = single.step(act)
        obs_v, r_v, *_ = vec.step(act[None])
        assert r_s == r_v[0]


def test_vector_env_truncates_at_500_and_autoresets_next_step():
    vec = envs.make_point_vec("PointMaze-v0", 8, seed=0)
    obs, _ = vec.reset()
    act = np.zeros((8, 2))
    for t in range(1, 501):
        obs, reward, term, trunc, info = vec.step(act)
        assert not term.any()
        assert trunc.all() == (t == 500)
    obs, reward, term, trunc, info = vec.step(act)  # the reset step
    assert (obs[:, -1] == 0).all() and (reward == 0).all() and not trunc.any()
    assert (np.abs(obs[:, :2]) <= 0.1).all()


def test_seeding_repeats_trajectories_and_goals():
    def rollout(seed):
        vec = envs.make_point_vec("PointMazeCam-v0", 16, seed=seed)
        obs, info = vec.reset()
        rng = np.random.default_rng(seed)
        out = [obs, info["goal"]]
        for _ in range(100):
            out.append(vec.step(rng.uniform(-1, 1, (16, 3)))[0])
        return np.concatenate([o.ravel() for o in out])

    np.testing.assert_array_equal(rollout(5), rollout(5))
    assert not np.array_equal(rollout(5), rollout(6))


@pytest.mark.parametrize("env_id", envs.POINT_IDS)
def test_long_random_rollouts_stay_finite_and_inside_the_maze(env_id):
    vec = envs.make_point_vec(env_id, 1024, seed=2)
    vec.reset()
    rng = np.random.default_rng(2)
    low, high = maze.layout(env_id).bounds()
    for _ in range(2000):
        obs = vec.step(rng.uniform(-1.2, 1.2, (1024, vec.core.act_dim)))[0]
    assert np.isfinite(obs).all()
    assert ((obs[:, :2] > low) & (obs[:, :2] < high)).all()


def test_bad_arguments_name_the_value():
    with pytest.raises(ValueError, match="'sometimes'"):
        PointMazeEnv("PointMaze-v0", goal_mode="sometimes")
    with pytest.raises(ValueError, match="'AntMaze-v0'"):
        envs.make_point_vec("AntMaze-v0", 4)
    with pytest.raises(ValueError, match="num_envs"):
        PointVecEnv("PointMaze-v0", num_envs=0)


STATE = ("x", "y", "vx", "vy", "t", "heading", "gate_open", "fallen", "block_y", "dropped")


def _starts(env_id, n, rng):
    """Start positions for the path-equivalence test: random free cells, plus scripted cases
    that reach the block, the pit and the gate within a few dozen steps."""
    centres = _free_cell_centres(env_id)
    xy = centres[rng.integers(len(centres), size=n)] + rng.uniform(-2.5, 2.5, (n, 2))
    if env_id == "PointFall-v0":
        xy[:4] = (8.0, 1.0)  # under the block: pushed up the column, it sinks; then the bridge
        xy[4:8] = (0.0, 8.0)  # walks off the platform at x = 0 into the pit
    if env_id == "PointMazeCam-v0":
        xy[:4] = (18.0, 2.0)  # at the camera spot: turn to the gate's heading, go up through it
        xy[4:8] = (16.0, 2.0)  # up the same column without turning: stopped by the closed gate
        xy[8:11] = (16.0, 2.0), (18.0, 2.0), (18.0, 2.0)  # standing still on the condition's edges
    return xy


def _actions(env_id, core, k, directions, rng):
    """Mostly persistent full-thrust directions (so that walls are hit and pressed against),
    scripted for the first 8 envs (see `_starts`) during the first 120 steps."""
    n = core.n
    act = np.zeros((n, core.act_dim))
    act[:, :2] = 1.3 * np.stack([np.cos(directions), np.sin(directions)], -1) + rng.uniform(-0.4, 0.4, (n, 2))
    if core.has_gate:
        act[:, 2] = rng.uniform(-1.2, 1.2, n)
    if k < 120:
        act[:8, :2] = (0.0, 1.0)
        if core.has_gate:
            act[8:11] = 0.0
            act[:4, 2] = np.clip((-0.5 - core.heading[:4]) / TURN, -1, 1)
            act[4:8, 2] = np.clip((1.0 - core.heading[4:8]) / TURN, -1, 1)
    return act


TURN = 0.5


@pytest.mark.parametrize("env_id", envs.POINT_IDS)
def test_scalar_single_env_path_matches_the_batched_core_bit_for_bit(env_id):
    """`PointCore.step_one` (the single env's pure-Python path) and `PointCore.step` (numpy,
    batched) implement the same rules twice: over 1,000 steps of 32 envs, with wall contacts,
    block pushes, the block sinking, falls into the pit and the gate opening, every state
    variable, observation and distance must be identical (cos/sin of the heading may differ in
    the last bit between libm and numpy's vectorised trig)."""
    n, steps = 32, 1000
    rng = np.random.default_rng(11)
    batched = PointCore(env_id, n)
    batched.reset(rng, None, "train")
    batched.x[:], batched.y[:] = _starts(env_id, n, rng).T
    if batched.has_gate:  # exactly at x = 16, heading 0 and heading -1, at rest
        batched.heading[8:11], batched.vx[8:11], batched.vy[8:11] = (-0.5, 0.0, -1.0), 0.0, 0.0
    singles = [PointCore(env_id, 1) for _ in range(n)]
    for i, single in enumerate(singles):
        single.reset(np.random.default_rng(0), None, "train")
        for name in STATE + ("goal",):
            getattr(single, name)[0] = getattr(batched, name)[i]
    directions = rng.uniform(-np.pi, np.pi, n)
    trig = [2, 3] if env_id == "PointMazeCam-v0" else []
    exact = [c for c in range(batched.obs_dim) if c not in trig]
    seen = dict(wall=0, push=0, drop=0, fall=0, gate=0, crossed=0)
    for k in range(steps):
        act = _actions(env_id, batched, k, directions, rng)
        block_before = batched.block_y.copy()
        batched.step(act)
        obs = batched.obs()
        dist = batched.distance(obs)
        rows = [single.step_one(act[i]) for i, single in enumerate(singles)]
        for name in STATE:
            np.testing.assert_array_equal(
                getattr(batched, name), np.concatenate([getattr(s, name) for s in singles]), err_msg=f"{name} step {k}")
        obs_one = np.stack([r[0] for r in rows])
        np.testing.assert_array_equal(obs[:, exact], obs_one[:, exact])
        np.testing.assert_allclose(obs[:, trig], obs_one[:, trig], rtol=0, atol=1e-15)
        np.testing.assert_array_equal(dist, [r[1] for r in rows])
        assert all(type(r[1]) is float and r[0].shape == (batched.obs_dim,) for r in rows[:1])
        seen["wall"] += int(((np.abs(act[:, :2]).max(1) > 0.5) & (batched.vx == 0) & (batched.vy == 0)).sum()
                            + ((batched.vx == 0) ^ (batched.vy == 0)).sum())
        seen["push"] += int((batched.block_y != block_before).sum())
        seen["drop"], seen["fall"] = int(batched.dropped.sum()), int(batched.fallen.sum())
        seen["gate"] = int(batched.gate_open.sum())
        if batched.has_pit:  # on the far platform, never having fallen: crossed on the bridge
            seen["crossed"] += int(((batched.y > maze.pit_box(env_id)[1, 1]) & ~batched.fallen).sum())
        if k == 119:  # the scripted cases did what they were scripted for
            if batched.has_pit:
                assert batched.dropped[:4].all() and batched.fallen[4:8].all() and not batched.fallen[:4].any()
            if batched.has_gate:
                assert batched.gate_open[:4].all() and not batched.gate_open[4:8].any()
                assert batched.gate_open[8:11].all() and (batched.x[8:11] == (16.0, 18.0, 18.0)).all()
                assert (batched.y[:4] > 12).all() and (batched.y[4:8] < 4).all()
        directions = np.where(rng.random(n) < 0.05, rng.uniform(-np.pi, np.pi, n), directions)
    assert seen["wall"] > 1000, seen
    if env_id == "PointFall-v0":
        assert seen["push"] > 20 and seen["drop"] >= 4 and seen["fall"] >= 4, seen
        assert seen["crossed"] > 0, seen
    if env_id == "PointMazeCam-v0":
        assert seen["gate"] >= 4, seen
