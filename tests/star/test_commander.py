import numpy as np

from star.commander import Commander
from star.config import CommanderConfig


def _filled(cfg, n=3, seed=0):
    c = Commander(n, cfg)
    c.q = np.random.default_rng(seed).normal(size=c.q.shape)
    return c


def test_paper_transfer_on_split():
    cfg = CommanderConfig(goal_conditioned=False)
    c = _filled(cfg)
    old = c.q.copy()
    # box 1 split into children [1, 3] for the pair (1 -> target 2): child 1 reaches, child 3 does not
    c.on_split(1, [1, 3], 2, ["reach", "no_reach"])
    q = c.q
    assert q.shape == (4, 1, 4)
    assert np.isclose(q[1, 0, 2], q[:, 0, 2].max()) and np.isclose(q[1, 0, 2], old[:, 0, 2].max())
    assert np.isclose(q[3, 0, 2], old[:, 0, 2].min())
    # every other value of the children copies box 1's
    for child in (1, 3):
        for j in (0, 1):
            assert q[child, 0, j] == old[1, 0, j]
        assert q[child, 0, 3] == old[1, 0, 1]
    # columns toward the children copy the column toward box 1; unrelated entries are kept
    assert q[0, 0, 3] == old[0, 0, 1] and q[0, 0, 1] == old[0, 0, 1]
    assert q[0, 0, 2] == old[0, 0, 2] and q[2, 0, 0] == old[2, 0, 0]
    assert c.reachable[1, 2] and not c.reachable[3, 2]


def test_code_transfer_on_split():
    c = _filled(CommanderConfig(transfer="code"))
    old = c.q.copy()
    c.on_split(0, [0, 3], 1, ["reach", "no_reach"])

    assert (c.q[3] == -1000).all() and (c.q[:, :, 3] == -1000).all()
    assert (c.q[0, :, 1] == 0).all()
    keep = old.copy()
    keep[0, :, 1] = 0
    assert np.array_equal(c.q[:3, :3, :3], keep)


def test_exploration_is_restricted_to_known_reachable_boxes():
    c = Commander(5, CommanderConfig(epsilon_start=1.0))
    c.reachable[2, [1, 4]] = True
    picks = {c.select(2, 0) for _ in range(200)}
    assert picks == {1, 4}
    assert len({c.select(0, 0) for _ in range(300)}) == 5  # nothing known from box 0: all boxes


def test_q_update_moves_toward_target():
    c = Commander(2, CommanderConfig(lr=0.5, goal_conditioned=False))
    c.update(0, 0, 1, reward=-2.0, next_start=1, done=True)
    assert np.isclose(c.q[0, 0, 1], -1.0)
