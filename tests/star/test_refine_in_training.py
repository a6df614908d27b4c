"""The refinement as training runs it (`HierarchicalAgent._refine` after each episode), with the
point twin's default config: a pair whose k-step transitions follow a fixed rule must become
stable and split G_i within a few episodes' worth of Commander steps.

The rule, for (G_0, G_2) of PointMaze-v0 (G_0 = [-4, 8]^2, G_2 = [8, 20] x [-4, 8]): psi' = psi + (8, 0)
plus a little noise, so the states of G_0 with x > 0 reach G_2 and those with x < 0 stay in G_0.
"""
import gymnasium as gym
import numpy as np

import envs  # noqa: F401
from star.algos import make_agent
from star.config import Config

EPISODE_TRANSITIONS = 16  # a 500-step episode holds 16 full Commander windows of k = 30


def _agent():
    cfg = Config.for_env("PointMaze-v0", "star")
    agent = make_agent("star", cfg, gym.make("PointMaze-v0"))
    assert len(agent.partition) == 4 and np.allclose(agent.partition.lowers[2], [8, -4])
    return agent


def _episode(agent, rng, i=0, j=2):
    """One episode's Commander transitions of the pair (G_i, G_j), as `_close_commander` stores them."""
    agent._begin_episode()
    p = agent.partition
    lo, hi = p.lowers[0], p.uppers[0]  # the original G_0, whatever box now holds its states
    for _ in range(EPISODE_TRANSITIONS):
        psi = rng.uniform(lo, hi)
        start = p.lookup(psi)
        nxt = psi + np.array([8.0, 0.0]) + rng.normal(0, 0.3, 2)
        agent.edges.append((start, j))
        agent.episode_rows.append(agent.store.ptr)
        agent.store.add(psi, p.lowers[j], p.uppers[j], nxt, int(p.uids[j]), start)
    return agent._refine()


def test_a_stable_pair_with_a_mixed_outcome_splits_within_a_few_episodes():
    agent, rng = _agent(), np.random.default_rng(0)
    stats = [_episode(agent, rng) for _ in range(8)]
    p = agent.partition
    assert len(p) > 4, f"no split in 8 episodes: {stats}; errors {dict(agent.fm.errors)}"
    p.check()
    assert sum(s["stable"] for s in stats) > 0 and sum(s["splits"] for s in stats) >= 1, stats
    # G_0's states going right now sit in boxes found reaching G_2, the others in boxes that are not
    assert agent.commander.reachable[p.lookup([6.0, 2.0]), 2]
    assert not agent.commander.reachable[p.lookup([-3.0, 2.0]), 2]


def test_errors_are_recorded_per_explored_transition_before_training_on_it():
    agent, rng = _agent(), np.random.default_rng(1)
    first = -(-agent.cfg.forward_model.min_pair_steps // EPISODE_TRANSITIONS)  # modelled (and trained) from then
    assert first >= 2
    for _ in range(first):
        _episode(agent, rng)
    key = (int(agent.partition.uids[0]), int(agent.partition.uids[2]))
    assert key not in agent.fm.errors  # the model had not been trained when they were explored
    _episode(agent, rng)
    assert len(agent.fm.errors[key]) == agent.cfg.forward_model.stability_window  # 16 seen, last 10 kept
