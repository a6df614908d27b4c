"""The MuJoCo ant tasks: walls, Fall's block and pit, Cam's gate, seeding, warnings, rendering."""
from __future__ import annotations

import numpy as np
import pytest

import envs
from envs import maze
from envs.ant import AntMazeEnv, RenderUnavailable, ant_maze_xml

UPRIGHT = np.array([1.0, 0.0, 0.0, 0.0])


def _yaw(heading):
    return np.array([np.cos(heading / 2), 0.0, 0.0, np.sin(heading / 2)])


def _place(env, xyz, quat=UPRIGHT, vel_xy=(0.0, 0.0)):
    qpos, qvel = env.data.qpos.copy(), np.zeros(env.model.nv)
    qpos[:3], qpos[3:7] = xyz, quat
    qvel[:2] = vel_xy
    env.set_state(qpos, qvel)


def test_the_ant_is_the_reference_ant():
    import mujoco

    env = AntMazeEnv("AntMaze-v0")
    m = env.model
    assert m.opt.timestep == 0.02 and m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert m.nu == 8 and (m.actuator_gear[:, 0] == 1).all()
    np.testing.assert_array_equal(m.actuator_ctrlrange, np.tile([-30.0, 30.0], (8, 1)))
    assert env.observation_space.shape == (30,) and env.action_space.shape == (8,)
    obs, info = env.reset(seed=0)
    assert abs(obs[2] - 0.75) <= 0.1 and obs[-1] == 0.0
    assert env.step(np.zeros(8))[0][-1] == pytest.approx(0.001)


# (start xy, velocity xy, axis, wall face): the inner wall from below and above, the outer ring.
WALL_CASES = [
    ((8.0, 1.5), (0.0, 25.0), 1, 4.0),     # up into the maze's middle bar
    ((8.0, 14.5), (0.0, -25.0), 1, 12.0),  # down into it from the upper corridor
    ((17.5, 0.0), (25.0, 0.0), 0, 20.0),   # right into the outer wall
    ((-1.5, 0.0), (-25.0, 0.0), 0, -4.0),  # left into the outer wall
]


@pytest.mark.parametrize("start,vel,axis,face", WALL_CASES)
def test_an_ant_thrown_at_a_wall_does_not_pass_through(start, vel, axis, face):
    env = AntMazeEnv("AntMaze-v0")
    env.reset(seed=0)
    _place(env, (*start, 0.75), vel_xy=vel)
    side = np.sign(face - start[axis])
    gaps = []
    for _ in range(30):
        obs = env.step(np.full(8, 30.0) * np.sign(np.sin(np.arange(8))))[0]
        gaps.append(side * (face - obs[axis]))
    # The torso (radius 0.25) may dent the soft contact a little, never reach the face; and it
    # did get there (the legs, 0.8 long, touch first).
    assert min(gaps) > 0.1 and min(gaps) < 1.2
    assert not env.warnings()


@pytest.mark.parametrize("speed", [1.5, 3.0, 6.0, 10.0])
@pytest.mark.parametrize("legs", ["still", "random"])
def test_fall_block_pushed_into_the_pit_sinks_and_carries_the_ant(speed, legs):
    """A scripted pusher drives the torso up column x = 8 at `speed` (units/s; 10 is a slam),
    slowing to stop at the pit's edge. The block must reach its slide limit without overshooting
    onto the far platform or bouncing back, sink to the bottom, and then carry the ant at
    platform level. (Before the block's contacts were made frictionless and its y slide given
    inertia, 11 of 16 such pushes left it on the platform or jammed half-way.)"""
    env = AntMazeEnv("AntFall-v0")
    env.reset(seed=0)
    _place(env, (8.0, 1.5, 4.75))
    rng = np.random.default_rng(int(speed))
    act = (lambda: rng.uniform(-30, 30, 8)) if legs == "random" else (lambda: np.zeros(8))
    dy_max = 0.0
    for _ in range(100):
        env.data.qvel[:2] = (0.0, max(0.0, min(speed, 2.0 * (11.3 - env.data.qpos[1]))))
        env.step(act())
        dy_max = max(dy_max, env.data.qpos[15])
    block_dy, block_dz = env.data.qpos[15:17]
    assert dy_max < maze.BLOCK_SLIDE_Y + 0.5  # no flight onto the far platform (was up to +8)
    assert abs(block_dy - maze.BLOCK_SLIDE_Y) < 0.05  # in the pit's slot, not bounced back
    assert -maze.BLOCK_SINK_Z - 0.05 < block_dz < -maze.BLOCK_SINK_Z + 0.1  # at the bottom
    assert env.data.qpos[2] > maze.WALL_HEIGHT  # the pusher stayed on the platform
    _place(env, (8.0, 16.0, 4.75))  # onto the sunk block, in the middle of the pit
    for _ in range(100):
        obs = env.step(rng.uniform(-30, 30, 8))[0]
        assert obs[2] > maze.WALL_HEIGHT  # carried at platform level
    assert env.data.qpos[16] > -maze.BLOCK_SINK_Z - 0.05  # the ant did not push it through the floor
    assert not env.warnings()


def test_fall_into_the_pit_without_the_block_is_final():
    env = AntMazeEnv("AntFall-v0", goal_mode="eval")
    env.reset(seed=1)
    _place(env, (0.0, 16.0, 4.75))  # over the pit's x = 0 cell; the block is still at (8, 8)
    rng = np.random.default_rng(1)
    for t in range(300):
        obs, reward, _, _, info = env.step(rng.uniform(-30, 30, 8))
        assert not info["success"]
        if t >= 20:
            assert obs[2] < maze.WALL_HEIGHT
    pit = maze.pit_box("AntFall-v0")
    assert ((obs[:2] > pit[0]) & (obs[:2] < pit[1])).all()
    assert env.data.qpos[16] > -0.1  # the block never moved down


def test_cam_gate_opens_only_under_the_condition_and_stays_open():
    env = AntMazeEnv("AntMazeCam-v0")
    cases = [((18.0, 2.0), -0.5, True), ((18.0, 2.0), 1.0, False), ((18.0, 2.0), -1.5, False),
             ((8.0, 0.0), -0.5, False), ((14.0, 2.0), -0.5, False)]
    for xy, heading, opens in cases:
        env.reset(seed=0)
        _place(env, (*xy, 0.75), quat=_yaw(heading))
        env.step(np.zeros(8))
        assert env.gate_open == opens, (xy, heading)
        assert env.model.geom_contype[env._gate] == (0 if opens else 1)
    _place(env, (8.0, 0.0, 0.75))
    for _ in range(5):
        env.step(np.zeros(8))
    assert not env.gate_open  # the last case closed it; reset closes, nothing else


def test_cam_upper_half_unreachable_before_the_gate_opens():
    env = AntMazeEnv("AntMazeCam-v0")
    gate = maze.gate_box("AntMazeCam-v0")
    for heading, passes in ((1.5, False), (-0.5, True)):
        env.reset(seed=0)
        _place(env, (17.0, 1.5, 0.75), quat=_yaw(heading), vel_xy=(0.0, 25.0))
        ys = [env.step(np.zeros(8))[0][1] for _ in range(20)]
        assert env.gate_open == passes
        assert (max(ys) > gate[0, 1] + 1.0) == passes


@pytest.mark.parametrize("env_id", envs.ANT_IDS)
def test_same_seed_same_trajectory_and_no_warnings_over_long_random_rollouts(env_id):
    def rollout(seed, steps):
        env = AntMazeEnv(env_id)
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        trace = [obs]
        for _ in range(steps):
            trace.append(env.step(env.action_space.sample())[0])
        return np.array(trace), env.warnings()

    a, warnings = rollout(4, 1500)
    b, _ = rollout(4, 100)
    np.testing.assert_array_equal(a[:101], b)
    assert np.isfinite(a).all() and not warnings


def test_every_ant_model_compiles_with_the_ant_first():
    import mujoco

    for env_id in envs.ANT_IDS:
        m = mujoco.MjModel.from_xml_string(ant_maze_xml(env_id))
        assert m.jnt_qposadr[m.joint("root").id] == 0 and m.body(1).name == "torso"
        assert m.ngeom >= len(maze.wall_boxes(env_id)) + 10


def test_rgb_array_rendering_or_a_clean_skip():
    env = AntMazeEnv("AntMaze-v0", render_mode="rgb_array", width=64, height=64)
    env.reset(seed=0)
    try:
        frame = env.render()
    except RenderUnavailable as err:
        pytest.skip(str(err))
    assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8 and frame.std() > 0
    env.close()
