"""Where the Tutor (GARA's Controller) is sent when the Commander targets the task goal's box.

On Ant Fall's six-box layout (`commander.initial_cuts="x=-4,12"`, the default before the x cut at
the block's column) the goal (0, 27, 4.5) lies in the box [-4, 12] x [20, 28] x [3, 6], whose
centre is (4, 24, 4.5): 5.0 from g*, and success needs a distance under 5. With the default
`commander.goal_box_target = "goal"` (reference code) the levels below are sent to g* +- 1 inside
the box. Before, they were always sent to the box's centre (kept as the option "centre").
"""
import gymnasium as gym
import numpy as np

import envs  # noqa: F401
from star.algos import make_agent
from star.config import Config


def _first_decision(algo, env_id="PointFall-v0", **over):
    cfg = Config.for_env(env_id, algo).override({"commander.initial_cuts": "x=-4,12", **over})
    env = gym.make(env_id, goal_mode="eval")
    agent = make_agent(algo, cfg, env)
    obs, info = env.reset(seed=0)
    agent.reset(obs, info)
    gbox = agent._goal_box()
    agent.commander.q[:, :, gbox] = 10.0  # make the goal's box the greedy target
    agent.act(obs, explore=False)
    return agent, gbox, np.asarray(info["goal"], float)


def test_star_tutor_is_sent_to_the_goal_in_the_goal_box():
    agent, gbox, goal = _first_decision("star")
    assert agent.cmd["target"] == gbox
    p = agent.partition
    assert np.isclose(np.linalg.norm(p.centers()[gbox] - goal), 5.0)
    ctx = agent._context()
    lo, hi = ctx[:3], ctx[3:]
    assert np.allclose((lo + hi) / 2, goal) and np.all(lo >= p.lowers[gbox]) and np.all(hi <= p.uppers[gbox])
    assert agent.tutor_reward(agent.tut, np.r_[goal, np.zeros(10)][: agent.obs_dim]) == 0.0


def test_centre_option_keeps_the_box_centre():
    agent, gbox, _ = _first_decision("star", **{"commander.goal_box_target": "centre"})
    ctx = agent._context()
    assert np.allclose(ctx[:3], agent.partition.lowers[gbox]) and np.allclose(ctx[3:], agent.partition.uppers[gbox])


def test_gara_controller_is_sent_to_the_goal():
    agent, gbox, goal = _first_decision("gara")
    assert agent.cmd["target"] == gbox and np.allclose(agent.subgoal, goal)
