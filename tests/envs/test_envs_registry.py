"""Registration, gymnasium conformance, the oracle metadata and the maze geometry."""
from __future__ import annotations

import gymnasium as gym
import matplotlib
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs
from envs import maze

matplotlib.use("Agg")


# Unbounded observation boxes (velocities) and the ant's +-30 controls (the reference's) are
# deliberate; check_env only recommends otherwise.
@pytest.mark.filterwarnings("ignore:.*Box observation space m.* value is .*infinity")
@pytest.mark.filterwarnings("ignore:.*symmetric and normalized space")
@pytest.mark.parametrize("env_id", envs.ENV_IDS)
def test_gymnasium_check_env_passes(env_id):
    env = gym.make(env_id)
    assert env.spec.max_episode_steps == 500
    # The point twins are registered without the passive checker (speed); this is their check.
    assert env.spec.disable_env_checker == (env_id in envs.POINT_IDS)
    check_env(env.unwrapped, skip_render_check=True)


@pytest.mark.parametrize("env_id", envs.ENV_IDS)
def test_info_reward_and_goal_modes(env_id):
    env = gym.make(env_id)
    spec = envs.oracle(env_id)
    assert env.unwrapped.oracle is spec
    obs, info = env.reset(seed=0, options={"goal_mode": "eval"})
    np.testing.assert_array_equal(env.unwrapped.goal, spec.eval_goal)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert set(info) >= {"success", "distance", "goal"} and not terminated and not truncated
    assert reward == pytest.approx(-np.linalg.norm(spec.eval_goal - obs[: spec.goal_dim]))
    assert info["distance"] == pytest.approx(-reward) and isinstance(info["success"], bool)
    goals = np.array([env.reset(seed=s, options={"goal_mode": "train"})[1]["goal"] for s in range(20)])
    if spec.train_goal_low is None:  # Fall trains on its fixed goal, as the paper
        assert (goals == spec.eval_goal).all()
    else:
        assert len(np.unique(goals[:, 0])) == 20
        assert (goals >= spec.train_goal_low).all() and (goals <= spec.train_goal_high).all()
    env.reset(seed=0)  # without options the mode stays the last one asked for
    assert len({tuple(env.reset()[1]["goal"]) for _ in range(3)}) == (1 if spec.train_goal_low is None else 3)
    with pytest.raises(ValueError, match="'test'"):
        env.reset(options={"goal_mode": "test"})
    eval_env = gym.make(env_id, goal_mode="eval")
    np.testing.assert_array_equal(eval_env.reset(seed=3)[1]["goal"], spec.eval_goal)


@pytest.mark.parametrize("env_id", ["AntMaze-v0", "PointFall-v0"])
def test_episodes_are_truncated_at_500_steps(env_id):
    env = gym.make(env_id)
    env.reset(seed=0)
    for t in range(1, 501):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        assert not terminated and truncated == (t == 500)


@pytest.mark.parametrize("env_id", envs.ENV_IDS)
def test_oracle_boxes_are_disjoint_and_cover_the_psi_box(env_id):
    spec = envs.oracle(env_id)
    d = len(spec.indices)
    assert len(spec.names) == d == spec.low.shape[0] == spec.high.shape[0] == spec.subgoal_scale.shape[0]
    boxes = np.array(spec.initial_boxes)  # (n, 2, d)
    assert (boxes[:, 0] >= spec.low).all() and (boxes[:, 1] <= spec.high).all()
    volume = lambda lo, hi: np.prod(np.clip(hi - lo, 0, None), axis=-1)  # noqa: E731
    assert volume(boxes[:, 0], boxes[:, 1]).sum() == pytest.approx(volume(spec.low, spec.high))
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            assert volume(np.maximum(boxes[i, 0], boxes[j, 0]), np.minimum(boxes[i, 1], boxes[j, 1])) == 0
    # psi is batched and picks the named coordinates; xy first everywhere.
    env = gym.make(env_id)
    obs = np.stack([env.reset(seed=s)[0] for s in range(3)])
    np.testing.assert_array_equal(spec.psi(obs), obs[:, list(spec.indices)])
    assert spec.names[:2] == ("x", "y") and spec.indices[:2] == (0, 1)
    assert spec.success_radius == 5.0 and spec.max_episode_steps == 500


def test_ant_and_point_twins_share_the_task():
    for ant, point in zip(envs.ANT_IDS, envs.POINT_IDS):
        a, p = envs.oracle(ant), envs.oracle(point)
        np.testing.assert_array_equal(a.eval_goal, p.eval_goal)
        np.testing.assert_array_equal(a.low[:2], p.low[:2])
        np.testing.assert_array_equal(maze.wall_boxes(ant), maze.wall_boxes(point))
    np.testing.assert_array_equal(envs.oracle("AntMazeCam-v0").indices, (0, 1, 3, 4, 5))
    with pytest.raises(ValueError, match="'AntMaze-v9'"):
        envs.oracle("AntMaze-v9")


def test_maze_grids_give_the_reference_cells():
    def free_centres(env_id, codes=(maze.FREE,)):
        lay = maze.layout(env_id)
        return sorted(tuple(c) for code in codes for c in lay.cell_boxes(code).mean(axis=1).tolist())

    assert free_centres("maze") == sorted([(0, 0), (8, 0), (16, 0), (16, 8), (16, 16), (8, 16), (0, 16)])
    assert free_centres("cam") == sorted([(0, 0), (8, 0), (16, 0), (16, 16), (8, 16), (0, 16)])
    np.testing.assert_array_equal(maze.gate_box("cam"), [[12, 4], [20, 12]])
    assert free_centres("fall") == sorted([(0, 0), (8, 0), (0, 8), (0, 24), (8, 24)])
    np.testing.assert_array_equal(maze.pit_box("fall"), [[-4, 12], [12, 20]])
    np.testing.assert_allclose(maze.block_box("fall").mean(axis=0), (8, 8))
    assert maze.pit_box("maze") is None and maze.block_box("cam") is None


def test_draw_maze_draws_every_cell_in_world_coordinates():
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3)
    for ax, env_id in zip(axes, envs.ANT_IDS):
        envs.draw_maze(ax, env_id, legend=True)
        walls = [p for p in ax.patches if p.get_facecolor()[:3] == matplotlib.colors.to_rgb("0.35")]
        assert len(walls) == len(maze.wall_boxes(env_id))
        assert ax.get_xlim()[0] == -12 and ax.get_ylim()[0] == -12  # outer edge of the wall ring
    plt.close(fig)


def test_unknown_ids_and_modes_are_rejected_with_the_value():
    from envs.ant import AntMazeEnv

    with pytest.raises(ValueError, match="'AntMaze-v7'"):
        maze.layout("AntMaze-v7")
    with pytest.raises(ValueError, match="'often'"):
        AntMazeEnv("AntMaze-v0", goal_mode="often")
    with pytest.raises(ValueError, match="'human'"):
        AntMazeEnv("AntMaze-v0", render_mode="human")
