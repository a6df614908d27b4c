"""Hindsight target boxes for STAR's Tutor (`tutor.relabel`, star.tutor)."""
import gymnasium as gym
import numpy as np
import pytest
import torch

import envs  # noqa: F401
from star.algos import make_agent
from star.config import Config, ConfigError, TutorConfig
from star.tutor import Tutor, box_reward

OBS, D, L, A = 5, 2, 3, 2
STORED = np.array([100.0, 100.0, 101.0, 101.0])  # the stored windows' own box: in no context set


def _tutor(relabel: float, batch: int = 64, scale: float = 0.1) -> Tutor:
    cfg = TutorConfig(hidden=(8,), batch_size=batch, correction=False, relabel=relabel, reward_scale=scale)
    t = Tutor(OBS, 2 * D, [0, 1], np.array([10.0, 10.0]), L, A, cfg, seed=3)
    rng = np.random.default_rng(0)
    for _ in range(2 * batch):
        obs, nxt = rng.normal(size=OBS) * 5, rng.normal(size=OBS) * 5
        t.observe(obs, STORED, rng.normal(size=D), -7.0, nxt, STORED, np.zeros((L, OBS)), np.zeros((L, A)))
    return t


def _batch_seen(t: Tutor, contexts) -> dict:
    seen = {}
    t.td3.update = lambda b: seen.update({k: v.clone() for k, v in b.items()})
    t.update(controller=None, contexts=contexts)
    return seen


CONTEXTS = np.array([[0.0, 0.0, 2.0, 4.0], [-6.0, 1.0, -2.0, 3.0], [5.0, 5.0, 6.0, 6.0]])


def test_relabelled_rows_get_a_box_of_the_contexts_and_that_boxs_reward():
    b = _batch_seen(_tutor(relabel=1.0), CONTEXTS)
    ctx, ctx2 = b["x"][:, OBS:].numpy(), b["x2"][:, OBS:].numpy()
    assert np.array_equal(ctx, ctx2)
    which = [np.flatnonzero(np.all(np.isclose(CONTEXTS, c), 1)) for c in ctx]
    assert all(len(w) == 1 for w in which)  # every row holds one of the boxes, none its own
    assert len({int(w[0]) for w in which}) == 3  # all three drawn among 64 rows
    psi2 = b["x2"][:, :D].double().numpy()
    centre = (ctx[:, :D] + ctx[:, D:]) / 2
    want = -np.linalg.norm(psi2 - centre, axis=1) * 0.1  # the agent's formula, in float64
    assert np.allclose(b["r"][:, 0].numpy(), want, atol=1e-5)


def test_a_share_of_the_batch_is_relabelled_and_the_rest_keeps_its_own_box_and_reward():
    b = _batch_seen(_tutor(relabel=0.5, batch=256), CONTEXTS)
    own = np.all(np.isclose(b["x"][:, OBS:].numpy(), STORED), 1)
    assert 80 < own.sum() < 176  # Binomial(256, 0.5): 128 +- 8 per std
    assert np.all(b["r"][own, 0].numpy() == -7.0) and np.all(b["r"][~own, 0].numpy() != -7.0)


@pytest.mark.parametrize("relabel, contexts", [(0.0, CONTEXTS), (1.0, None)])
def test_without_the_option_or_the_contexts_the_batch_is_the_stored_one(relabel, contexts):
    b = _batch_seen(_tutor(relabel=relabel), contexts)
    assert np.all(np.isclose(b["x"][:, OBS:].numpy(), STORED)) and np.all(b["r"].numpy() == -7.0)


def test_box_reward_is_the_agents_tutor_reward():
    cfg = Config.for_env("PointFall-v0", "star")
    env = gym.make("PointFall-v0", goal_mode="eval")
    agent = make_agent("star", cfg, env)
    obs, info = env.reset(seed=0)
    agent.reset(obs, info)
    agent.act(obs, explore=False)
    nxt = obs + np.arange(len(obs)) * 0.37
    want = agent.tutor_reward(agent.tut, nxt)
    got = box_reward(torch.tensor(nxt[None, agent.psi_idx]), torch.tensor(agent.cmd["lo"][None]),
                     torch.tensor(agent.cmd["hi"][None]), cfg.tutor.reward_scale)
    assert np.isclose(float(got[0]), want, rtol=1e-12)


def test_the_agents_contexts_are_every_box_and_the_goals_box_as_the_levels_below_see_it():
    cfg = Config.for_env("PointFall-v0", "star").override({"tutor.relabel": 0.5})
    env = gym.make("PointFall-v0", goal_mode="eval")
    agent = make_agent("star", cfg, env)
    obs, info = env.reset(seed=0)
    agent.reset(obs, info)
    ctx = agent._relabel_contexts()
    p, gbox = agent.partition, agent._goal_box()
    assert ctx.shape == (len(p) + 1, 2 * agent.d)
    assert np.array_equal(ctx[:-1], np.concatenate([p.lowers, p.uppers], 1))
    lo, hi = agent._target_box(gbox, gbox)
    assert np.array_equal(ctx[-1], np.concatenate([lo, hi])) and np.allclose((lo + hi) / 2, info["goal"])
    seen = []
    agent.tutor.update = lambda controller, contexts=None: seen.append(contexts)
    for _ in range(2 * agent.l):
        a = agent.act(obs, explore=True)
        nxt, r, term, trunc, info = env.step(a)
        agent.observe(obs, a, r, nxt, info)
        obs = nxt
    assert len(seen) == 2 and all(np.array_equal(c, ctx) for c in seen)
    assert make_agent("star", Config.for_env("PointFall-v0", "star"), env)._relabel_contexts() is None


@pytest.mark.parametrize("algo", ["hiro", "hrac", "gara"])
def test_relabelling_is_refused_where_no_tutor_is_sent_to_boxes(algo):
    cfg = Config.for_env("PointMaze-v0", algo).override({"tutor.relabel": 0.5})
    with pytest.raises(ConfigError, match="tutor.relabel.*0.5"):
        make_agent(algo, cfg, gym.make("PointMaze-v0"))


def test_a_share_outside_zero_one_is_refused_when_the_config_is_built():
    with pytest.raises(ConfigError, match="tutor.relabel"):
        Config.for_env("PointMaze-v0", "star").override({"tutor.relabel": 1.5})


# ----------------------------------------------------------------------------- tutor.context=relative
def test_relative_contexts_are_the_box_seen_from_the_window_start_and_end():
    cfg = Config.for_env("PointFall-v0", "star").override({"tutor.context": "relative", "run.start_steps": 0})
    env = gym.make("PointFall-v0", goal_mode="eval")
    agent = make_agent("star", cfg, env)
    obs, info = env.reset(seed=0)
    agent.reset(obs, info)
    start = obs.copy()
    for _ in range(agent.l + 1):  # one whole window, closed as the next one opens
        a = agent.act(obs, explore=True)
        if agent.t == 0:
            lo, hi = agent.cmd["lo"].copy(), agent.cmd["hi"].copy()
        nxt, r, term, trunc, info = env.step(a)
        agent.observe(obs, a, r, nxt, info)
        if agent.t == agent.l:
            end = nxt.copy()
        obs = nxt
    buf = agent.tutor.td3.buffer
    assert buf.size == 1
    n, psi = agent.obs_dim, agent.psi_idx
    x, x2 = buf.data["x"][0].numpy(), buf.data["x2"][0].numpy()
    assert np.allclose(x[n:], np.r_[lo - start[psi], hi - start[psi]], atol=1e-5)
    assert np.allclose(x2[n:], np.r_[lo - end[psi], hi - end[psi]], atol=1e-5)
    assert np.isclose(buf.data["r"][0, 0].item(), -np.linalg.norm(end[psi] - (lo + hi) / 2) * cfg.tutor.reward_scale,
                      atol=1e-5)


def test_relabelled_relative_rows_see_the_new_box_from_their_own_states():
    cfg = TutorConfig(hidden=(8,), batch_size=64, correction=False, relabel=1.0, reward_scale=0.1, context="relative")
    t = Tutor(OBS, 2 * D, [0, 1], np.array([10.0, 10.0]), L, A, cfg, seed=3)
    rng = np.random.default_rng(0)
    for _ in range(128):
        t.observe(rng.normal(size=OBS) * 5, STORED, rng.normal(size=D), -7.0, rng.normal(size=OBS) * 5, STORED,
                  np.zeros((L, OBS)), np.zeros((L, A)))
    b = _batch_seen(t, CONTEXTS)
    psi, psi2 = b["x"][:, :D].numpy(), b["x2"][:, :D].numpy()
    box = b["x"][:, OBS:].numpy() + np.tile(psi, 2)  # back in absolute coordinates
    assert np.allclose(b["x2"][:, OBS:].numpy() + np.tile(psi2, 2), box, atol=1e-5)
    assert all(np.any(np.all(np.isclose(CONTEXTS, c, atol=1e-5), 1)) for c in box)
    want = -np.linalg.norm(psi2 - (box[:, :D] + box[:, D:]) / 2, axis=1) * 0.1
    assert np.allclose(b["r"][:, 0].numpy(), want, atol=1e-5)


@pytest.mark.parametrize("algo", ["hiro", "hrac", "gara"])
def test_a_relative_context_is_refused_where_no_tutor_is_sent_to_boxes(algo):
    cfg = Config.for_env("PointMaze-v0", algo).override({"tutor.context": "relative"})
    with pytest.raises(ConfigError, match="tutor.context.*relative"):
        make_agent(algo, cfg, gym.make("PointMaze-v0"))
