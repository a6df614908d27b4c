"""Subgoals clipped to the psi box (`tutor.clip_subgoal`, star.tutor)."""
import gymnasium as gym
import numpy as np
import pytest
import torch

import envs  # noqa: F401
from star.algos import make_agent
from star.config import Config, ConfigError, TutorConfig
from star.tutor import Tutor, off_policy_correction

LOW, HIGH = np.array([-4.0, -4.0]), np.array([12.0, 28.0])


def _tutor(clip: bool) -> Tutor:
    cfg = TutorConfig(hidden=(8,), batch_size=8, clip_subgoal=clip)
    return Tutor(5, 4, [0, 1], np.array([10.0, 10.0]), 3, 2, cfg, seed=0, psi_box=(LOW, HIGH))


def test_a_clipped_subgoal_is_the_nearest_point_of_the_psi_box():
    psi = np.array([5.0, 27.5])
    delta = np.array([-1.2, 7.6])  # beyond the top wall, as PointFall-v0's Tutor asks (docs/results.md)
    assert np.array_equal(_tutor(True).subgoal(psi, delta), [3.8, 28.0])
    assert np.array_equal(_tutor(True).subgoal(psi, np.array([-20.0, -40.0])), [-4.0, -4.0])
    inside = np.array([1.25, -3.5])
    assert np.array_equal(_tutor(True).subgoal(psi, inside), psi + inside)


def test_without_the_option_the_subgoal_is_psi_plus_the_offset_bit_for_bit():
    rng = np.random.default_rng(0)
    for _ in range(20):
        psi, delta = rng.normal(size=2) * 30, rng.normal(size=2) * 30
        assert np.array_equal(_tutor(False).subgoal(psi, delta), psi + delta)


def test_the_option_needs_the_psi_box():
    with pytest.raises(ValueError, match="psi box"):
        Tutor(5, 4, [0, 1], np.array([10.0, 10.0]), 3, 2, TutorConfig(hidden=(8,), clip_subgoal=True))


def test_the_correction_scores_candidates_as_the_controller_saw_them():
    # The Controller steered toward the clipped subgoal; the stored offset points beyond the
    # bound. Scored clipped, the stored offset explains the actions exactly and is kept; scored
    # unclipped, a sample nearer the clipped point wins instead.
    B, l, n, d = 4, 3, 2, 2
    psi_idx = torch.tensor([0, 1])
    scale = torch.tensor([10.0, 10.0])
    obs = torch.zeros(B, n)
    stored = torch.tensor([[2.0, 9.0]]).repeat(B, 1)  # psi0 + stored = (2, 9), beyond y <= 4
    low, high = torch.tensor([-5.0, -5.0]), torch.tensor([5.0, 4.0])
    seen = torch.maximum(torch.minimum(obs + stored, high), low)  # (2, 4)
    seq_obs = torch.zeros(B, l, n)
    seq_act = (seen[:, None] - seq_obs).clone()  # the Controller's action is its relative goal
    next_obs = torch.full((B, n), -3.0)  # the achieved displacement explains nothing
    policy = lambda x: x[:, n:n + d]  # noqa: E731
    gen = lambda: torch.Generator().manual_seed(1)  # noqa: E731
    kept = off_policy_correction(policy, psi_idx, obs, next_obs, stored, seq_obs, seq_act, scale,
                                 n_samples=64, generator=gen(), bounds=(low, high))
    assert torch.equal(kept, stored)
    unclipped = off_policy_correction(policy, psi_idx, obs, next_obs, stored, seq_obs, seq_act, scale,
                                      n_samples=64, generator=gen())
    assert not torch.equal(unclipped, stored)


def _run(clip: bool, steps: int = 300):
    cfg = Config.for_env("PointFall-v0", "star").override({"tutor.clip_subgoal": clip, "run.start_steps": 0})
    env = gym.make("PointFall-v0", goal_mode="eval")
    agent = make_agent("star", cfg, env)
    obs, info = env.reset(seed=0)
    agent.reset(obs, info)
    subgoals, offsets, psis = [], [], []
    for _ in range(steps):
        a = agent.act(obs, explore=True)
        if agent.t % agent.l == 0:
            subgoals.append(agent.subgoal.copy())
            offsets.append(agent.tut["delta"].copy())
            psis.append(obs[agent.psi_idx].copy())
        nxt, r, term, trunc, info = env.step(a)
        agent.observe(obs, a, r, nxt, info)
        obs = nxt
    return agent, np.array(subgoals), np.array(offsets), np.array(psis)


def test_the_agents_controller_gets_subgoals_inside_the_psi_box_and_the_tutor_keeps_its_offsets():
    agent, sub, off, psi = _run(clip=True)
    low, high = agent.spec.low, agent.spec.high
    assert np.all(sub >= low) and np.all(sub <= high)
    assert np.allclose(sub, np.clip(psi + off, low, high))
    outside = np.any((psi + off < low) | (psi + off > high), axis=1)
    assert outside.any()  # the exploring Tutor asks beyond the box: the clip was exercised
    stored = agent.tutor.td3.buffer.data["a"][: agent.tutor.td3.buffer.size].numpy()
    assert np.allclose(stored, off[: len(stored)], atol=1e-5)  # the action stored is the raw offset
    _, sub0, off0, psi0 = _run(clip=False)
    assert np.any((sub0 < low) | (sub0 > high)) and np.array_equal(sub0, psi0 + off0)


def test_a_non_boolean_is_refused_when_the_config_is_built():
    with pytest.raises(ConfigError, match="tutor.clip_subgoal"):
        Config.for_env("PointFall-v0", "star").override({"tutor.clip_subgoal": "yes"})
