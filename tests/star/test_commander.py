import numpy as np

import pytest

from star.commander import NO_REACH, REACH, UNKNOWN, Commander
from star.config import CommanderConfig as _CommanderConfig

# These tests isolate one decision rule at a time on tables no decision has filled; the default
# occupancy rule ("skip_eval": in evaluation no box no training decision began or ended in) would
# leave only the goal's box, so they run with "allow", and it is tested on its own.
ISOLATED = {"commander.unoccupied_targets": "allow"}


def CommanderConfig(**kw):
    kw.setdefault("unoccupied_targets", "allow")
    return _CommanderConfig(**kw)


def _filled(cfg, n=3, seed=0):
    c = Commander(n, cfg)
    c.q = np.random.default_rng(seed).normal(size=c.q.shape)
    c.updates[:] = 1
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
    assert c.reachable[1, 2] and not c.reachable[3, 2] and c.known[3, 2] == NO_REACH


def test_code_transfer_on_split():
    c = _filled(CommanderConfig(transfer="code"))
    old = c.q.copy()
    c.on_split(0, [0, 3], 1, ["reach", "no_reach"])

    assert (c.q[3] == -1000).all() and (c.q[:, :, 3] == -1000).all()
    assert (c.q[0, :, 1] == 0).all()
    keep = old.copy()
    keep[0, :, 1] = 0
    assert np.array_equal(c.q[:3, :3, :3], keep)


def test_exploration_is_restricted_to_known_reachable_boxes_and_the_goal_box():
    c = Commander(5, CommanderConfig(epsilon_start=1.0))
    c.known[2, [1, 4]] = REACH
    picks = {c.select(2, 0) for _ in range(200)}
    assert picks == {1, 4, 0}  # box 0 holds the task goal: it stays a candidate
    assert {c.select(2, 3) for _ in range(200)} == {1, 3, 4}
    assert len({c.select(0, 0) for _ in range(300)}) == 5  # nothing known from box 0: all boxes


def test_no_self_target_unless_the_box_holds_the_task_goal():
    """A Commander in G_2 never sends itself to G_2 (no abstract transition; the reference code
    never proposes it), except when G_2 is the task goal's box. Before: every box, G_2 included."""
    c = Commander(4, CommanderConfig(epsilon_start=1.0))
    assert {c.select(2, 0) for _ in range(300)} == {0, 1, 3}
    assert {c.select(2, 2) for _ in range(300)} == {0, 1, 2, 3}
    c.q[2, 0, 2] = 10.0  # even the greedy choice: its own box is not a candidate
    assert c.select(2, 0, explore=False) != 2
    assert Commander(4, CommanderConfig(epsilon_start=1.0, self_target="always")).candidates(2, 0).tolist() == [0, 1, 2, 3]


def test_greedy_choice_is_restricted_to_what_the_analysis_found():
    """Paper App. C.1: at G_i the Q-values are computed only on the goals G_i is known to reach
    (and the goal's box); with none known, the boxes found unreachable are skipped. Before: the
    restriction applied to random choices only."""
    c = Commander(5, CommanderConfig(goal_conditioned=False))
    c.q[1, 0] = [-2.0, -9.0, -5.0, -1.0, -3.0]
    c.known[1, 4] = REACH
    assert c.select(1, 0, explore=False) == 0          # the goal's box stays allowed
    assert c.select(1, 2, explore=False) == 4          # best known-reachable, not box 3 (-1, unknown)
    c.known[1, 4] = NO_REACH
    assert c.select(1, 2, explore=False) == 3          # nothing known reachable: skip the unreachable
    c.known[1, 3] = NO_REACH
    assert c.select(1, 2, explore=False) == 0
    free = Commander(5, CommanderConfig(goal_conditioned=False, restrict_greedy=False, avoid_no_reach=False))
    free.q[:], free.known[:] = c.q, c.known
    assert free.select(1, 2, explore=False) == 3


def test_greedy_ties_go_to_the_box_nearest_the_goal():
    c = Commander(4, CommanderConfig(goal_conditioned=False))
    c.q[0, 0] = [0.0, -1.0, -1.0, -1.0]
    assert c.select(0, 3, explore=False, tiebreak=[0.0, 5.0, 1.0, 3.0]) == 2
    assert c.select(0, 3, explore=False) == 1


def test_split_transfer_ignores_entries_never_updated():
    """The reaching child gets the best value any box has toward the target, over the entries
    Q-learning has touched: an untouched 0 is above every real value (rewards <= 0). Before: the
    child got 0, the never-updated entry."""
    c = Commander(3, CommanderConfig(goal_conditioned=False))
    c.update(0, 0, 2, reward=-4.0, next_start=2, done=True)   # Q[0, 2] = -0.04
    c.update(1, 0, 2, reward=-8.0, next_start=2, done=True)   # Q[1, 2] = -0.08; Q[2, 2] never updated
    c.on_split(1, [1, 3], 2, ["reach", "no_reach"])
    assert np.isclose(c.q[1, 0, 2], -0.04) and np.isclose(c.q[3, 0, 2], -0.08)
    fresh = Commander(3, CommanderConfig(goal_conditioned=False))
    fresh.q[1, 0, 2] = -3.0
    fresh.on_split(1, [1, 3], 2, ["reach", "no_reach"])  # nothing updated: i's value is kept
    assert fresh.q[1, 0, 2] == -3.0 and fresh.q[3, 0, 2] == -3.0


def test_split_keeps_what_is_known_from_the_box_not_toward_it():
    c = Commander(3, CommanderConfig())
    c.known[1, 0] = REACH     # all of G_1 reaches G_0: so does each part of it
    c.known[0, 1] = REACH     # G_0 reaches G_1: not a statement about either half
    c.on_split(1, [1, 3], 2, ["reach", "unknown"])
    assert c.known[1, 0] == REACH and c.known[3, 0] == REACH
    assert c.known[0, 1] == UNKNOWN and c.known[0, 3] == UNKNOWN
    assert c.known[1, 2] == REACH and c.known[3, 2] == UNKNOWN
    with pytest.raises(ValueError, match="target"):
        c.on_split(2, [2, 4], 2, ["reach", "no_reach"])


def test_q_update_moves_toward_target():
    c = Commander(2, CommanderConfig(lr=0.5, goal_conditioned=False))
    c.update(0, 0, 1, reward=-2.0, next_start=1, done=True)
    assert np.isclose(c.q[0, 0, 1], -1.0)


def test_visits_step_size_holds_the_mean_of_an_entrys_targets():
    # Constant lr 0.01: three updates toward -2 leave the entry at -0.06, above an untried 0's
    # neighbour that was tried once less; with step_size="visits" it is their mean, -2.
    rewards = [-1.0, -2.0, -3.0]
    c = Commander(2, CommanderConfig(lr=0.01, goal_conditioned=False, step_size="visits"))
    for r in rewards:
        c.update(0, 0, 1, reward=r, next_start=1, done=True)
    assert np.isclose(c.q[0, 0, 1], np.mean(rewards))
    const = Commander(2, CommanderConfig(lr=0.01, goal_conditioned=False))
    for r in rewards:
        const.update(0, 0, 1, reward=r, next_start=1, done=True)
    assert -0.1 < const.q[0, 0, 1] < 0
    # Past 1/n = lr the step stays at lr.
    assert c._step(1000) == 0.01 and c._step(4) == 0.25


def test_unoccupied_targets_skip_boxes_no_decision_began_or_ended_in():
    # Box 2 has never held the agent: with "skip" it is no candidate (the goal's box 3 always is);
    # with the paper's "allow" it is.
    skip = Commander(4, CommanderConfig(goal_conditioned=False, unoccupied_targets="skip"))
    skip.update(0, 0, 1, reward=-1.0, next_start=1, done=False)
    assert list(skip.candidates(0, goal_box=3)) == [1, 3]
    allow = Commander(4, CommanderConfig(goal_conditioned=False))
    allow.update(0, 0, 1, reward=-1.0, next_start=1, done=False)
    assert list(allow.candidates(0, goal_box=3)) == [1, 2, 3]
    # A split box's children count as occupied as it was; before any decision only the goal's
    # box is a candidate (the others join as the agent enters them).
    skip.on_split(1, [1, 4], target=0, verdicts=["reach", "unknown"])
    assert skip.occupied[4] == skip.occupied[1] > 0
    assert list(Commander(3, CommanderConfig(unoccupied_targets="skip")).candidates(0, 2)) == [2]
    # "skip_eval": so in evaluation only; training's choices are the paper's.
    ev = Commander(4, CommanderConfig(goal_conditioned=False, unoccupied_targets="skip_eval"))
    ev.update(0, 0, 1, reward=-1.0, next_start=1, done=False)
    assert list(ev.candidates(0, goal_box=3)) == [1, 2, 3]
    assert list(ev.candidates(0, goal_box=3, evaluating=True)) == [1, 3]


def test_revisit_avoid_breaks_a_greedy_two_cycle():
    # From box 1 the best value points back to box 0, which the episode has already left: with
    # the paper's "allow" the greedy choice goes back (the 2-cycle of PointMaze seed 4), with
    # "avoid" it goes on to the next best, box 2. The goal's box and the current box are never
    # "left" (the goal's box stays a candidate, so the restriction never empties the choice).
    for revisit, want in (("allow", 0), ("avoid", 2)):
        c = Commander(4, CommanderConfig(goal_conditioned=False, revisit=revisit))
        c.q[1, 0] = [-1.0, -9.0, -2.0, -5.0]
        assert c.greedy(1, goal_box=3, left={0}) == want
    c = Commander(4, CommanderConfig(goal_conditioned=False, revisit="avoid"))
    assert list(c.candidates(1, goal_box=3, left={0, 1, 3})) == [2, 3]
    assert list(c.candidates(1, goal_box=3, left={0, 2})) == [3]
    assert list(c.candidates(3, goal_box=3, left={0, 1, 2})) == [3]  # in the goal's box: stay


def test_revisit_back_rules_out_only_the_box_left_last():
    # left in the order the episode left them: 0, then 2. "back" removes 2 only, "avoid" both.
    back = Commander(4, CommanderConfig(goal_conditioned=False, revisit="back"))
    avoid = Commander(4, CommanderConfig(goal_conditioned=False, revisit="avoid"))
    assert list(back.candidates(1, goal_box=3, left=[0, 2])) == [0, 3]
    assert list(avoid.candidates(1, goal_box=3, left=[0, 2])) == [3]


def test_retry_avoid_passes_over_a_target_that_failed_from_this_box():
    # From box 1 the best value is box 0, tried from box 1 in this episode with the window ending
    # in box 1 again: "allow" (paper) chooses it again, "avoid" the next best, box 2. The goal's
    # box is never passed over, and the choice is never emptied; "avoid_eval" acts in evaluation.
    for retry, want in (("allow", 0), ("avoid", 2)):
        c = Commander(4, CommanderConfig(goal_conditioned=False, retry=retry, revisit="allow"))
        c.q[1, 0] = [-1.0, -9.0, -2.0, -5.0]
        assert c.greedy(1, goal_box=3, failed=[0]) == want
    c = Commander(4, CommanderConfig(goal_conditioned=False, retry="avoid", revisit="allow"))
    assert list(c.candidates(1, goal_box=3, failed=[0, 3])) == [2, 3]
    assert list(c.candidates(1, goal_box=3, failed=[0, 2])) == [3]
    assert list(Commander(2, CommanderConfig(retry="avoid")).candidates(0, goal_box=0, failed=[1])) == [0]
    assert list(Commander(3, CommanderConfig(retry="avoid")).candidates(0, goal_box=2, failed=[1, 2])) == [2]
    ev = Commander(4, CommanderConfig(goal_conditioned=False, retry="avoid_eval", revisit="allow"))
    ev.q[1, 0] = [-1.0, -9.0, -2.0, -5.0]
    assert ev.greedy(1, goal_box=3, failed=[0]) == 0
    assert ev.greedy(1, goal_box=3, failed=[0], evaluating=True) == 2


def _agent_at_reset(env_id: str, **rules):
    """A STAR agent for `env_id` with the Commander `rules` (commander.KEY=VALUE, on ISOLATED),
    reset on the evaluation goal: (agent, obs, info, the box psi(s) is in, the goal's box)."""
    import gymnasium as gym

    import envs  # noqa: F401
    from star.algos import make_agent
    from star.config import Config

    cfg = Config.for_env(env_id, "star").override({**{f"commander.{k}": v for k, v in rules.items()}, **ISOLATED})
    env = gym.make(env_id, goal_mode="eval")
    agent = make_agent("star", cfg, env)
    obs, info = env.reset(seed=0)
    agent.reset(obs, info)
    return agent, obs, info, agent.partition.lookup(obs[agent.psi_idx]), agent._goal_box()


def test_the_agent_records_targets_whose_windows_ended_where_they_began():
    for retry, again in (("allow", True), ("avoid", False)):
        agent, obs, info, start, gbox = _agent_at_reset("PointFall-v0", retry=retry)
        # The box under the start platform: no state reaches it (z < 3 with y < 12).
        under = int(agent.partition.lookup(np.array([obs[0], obs[1], 1.5])))
        assert under not in (start, gbox)
        agent.commander.q[start, :, under] = 10.0  # the greedy choice goes there
        still = obs.copy()
        still[3:5] = 0.0  # at rest: a window of zero actions ends where it began
        agent.act(obs, explore=False)
        assert agent.cmd["target"] == under and agent.failed == {}
        for _ in range(agent.k - 1):
            agent.observe(still, np.zeros(2), 0.0, still, info, learn=False)
            agent.act(still, explore=False)
        agent.observe(still, np.zeros(2), 0.0, still, info, learn=False)
        agent.act(still, explore=False)  # the next decision, from the same box
        assert agent.failed == {start: {under}}
        assert (agent.cmd["target"] == under) == again
        agent.reset(obs, info)
        assert agent.failed == {}


def test_the_agent_hands_the_commander_the_boxes_its_episode_left():
    for revisit, back_again in (("allow", True), ("avoid", False)):
        agent, obs, info, start, gbox = _agent_at_reset("PointMaze-v0", revisit=revisit)
        other = next(b for b in range(len(agent.partition)) if b not in (start, gbox))
        agent.start_sequence = [other]                  # the episode began in `other` and left it
        agent.commander.q[start, :, other] = 10.0       # the greedy choice would go back there
        agent.act(obs, explore=False)
        assert (agent.cmd["target"] == other) == back_again


def test_in_goal_box_stay_keeps_the_goal_box_as_the_only_target():
    # In the goal's box 3, a target updated a few times (box 1, near 0) beats staying (-1.45):
    # with the paper's "choose" the greedy choice leaves, with "stay" it cannot, and neither can
    # the random choice or the bootstrap; elsewhere nothing changes.
    for mode, want in (("choose", 1), ("stay", 3)):
        c = Commander(4, CommanderConfig(goal_conditioned=False, in_goal_box=mode, epsilon_start=1.0))
        c.q[3, 0] = [-9.0, -1.41, -9.0, -1.45]
        assert c.greedy(3, goal_box=3) == want
        assert (set(c.select(3, 3) for _ in range(50)) == {3}) == (mode == "stay")
        c.q[0, 0] = [-5.0, -5.0, -5.0, -5.0]
        c.update(0, 3, 2, reward=0.0, next_start=3, done=False)
        assert c.q[0, 0, 2] == pytest.approx(0.01 * (0.99 * c.q[3, 0, want] + 5.0) - 5.0)
        assert list(c.candidates(0, goal_box=3)) == [1, 2, 3]


def test_eval_rules_act_in_evaluation_only():
    # "stay_eval" and "back_eval": the rule in evaluation (select with explore=False), the paper's
    # in training: the greedy and random training choices and the bootstrap as with the default.
    stay = Commander(4, CommanderConfig(goal_conditioned=False, in_goal_box="stay_eval", epsilon_start=0.0))
    stay.q[3, 0] = [-9.0, -1.41, -9.0, -1.45]
    assert stay.select(3, 3, explore=False) == 3 and stay.select(3, 3, explore=True) == 1
    assert stay.rule("in_goal_box") == "choose" and stay.rule("in_goal_box", evaluating=True) == "stay"
    stay.q[0, 0] = -5.0
    stay.update(0, 3, 2, reward=0.0, next_start=3, done=False)    # bootstrap over every target (choose)
    assert stay.q[0, 0, 2] == pytest.approx(0.01 * (0.99 * -1.41 + 5.0) - 5.0)
    back = Commander(4, CommanderConfig(goal_conditioned=False, revisit="back_eval", epsilon_start=0.0))
    back.q[1, 0] = [-1.0, -9.0, -2.0, -5.0]
    assert back.select(1, 3, explore=True, left=[0]) == 0 and back.select(1, 3, explore=False, left=[0]) == 2
    assert list(back.candidates(1, 3, left=[0])) == [0, 2, 3]
    assert list(back.candidates(1, 3, left=[0], evaluating=True)) == [2, 3]


def test_an_eval_rule_evaluates_as_the_variant_of_the_default_run(tmp_path):
    """A run with commander.in_goal_box=stay_eval trains as the default run does, and its
    evaluation is the default run's `stay` variant (run.eval_variants), evaluation for evaluation."""
    from star.train import Trainer
    from test_train import _cfg

    base = Trainer(_cfg(steps=1500, **{"run.eval_variants": "stay: commander.in_goal_box=stay"}), tmp_path / "base",
                   progress=False, tensorboard=False).learn()
    ev = Trainer(_cfg(steps=1500, **{"commander.in_goal_box": "stay_eval"}), tmp_path / "ev", progress=False,
                 tensorboard=False).learn()
    for a, b in zip(base.rows, ev.rows):
        assert (b["success"], b["eval_distance"]) == (a["success_stay"], a["eval_distance_stay"])
        assert (b["ctrl_dist"], b["boxes"], b["epsilon"]) == (a["ctrl_dist"], a["boxes"], a["epsilon"])
    np.testing.assert_array_equal(base.agent.commander.q, ev.agent.commander.q)


def test_untried_skip_passes_over_entries_never_updated():
    # Next to the goal's box 3, the goal's box was tried 4 times (-0.01) and box 2 never (0.0):
    # the paper's argmax takes the untried 0; "skip" the best tried entry, "skip_eval" only when
    # evaluating; with nothing tried, the untried entries are all there is.
    for mode, train_want, eval_want in (("value", 2, 2), ("skip", 3, 3), ("skip_eval", 2, 3)):
        c = Commander(4, CommanderConfig(goal_conditioned=False, untried=mode, epsilon_start=0.0))
        assert c.select(1, 3, explore=False) == 0           # nothing tried: lowest index of the 0s
        c.q[1, 0] = [-2.0, 0.0, 0.0, -0.01]
        c.updates[1, 0] = [3, 0, 0, 4]
        assert c.select(1, 3, explore=True) == train_want
        assert c.select(1, 3, explore=False) == eval_want


def test_past_decisions_are_read_in_the_refined_partition():
    # Two boxes [0, 1] and [1, 2] on a line; goal 1.8 (in box 1). Decisions: 0.2 -> 1.5 toward
    # box 1, and 1.5 -> 0.4 toward box 0. After box 0 splits at 0.5 the first decision starts in
    # child 0 ([0, 0.5]) and the second ends in it; the second's target (box 0's uid) is gone,
    # so it is dropped; rewards are -distance(goal, the box the window ended in).
    from star.commander import PastDecisions
    from star.partition import Partition

    p = Partition([0.0], [2.0], [[0.0], [1.0]], [[1.0], [2.0]])
    past = PastDecisions(8, 1, 1, seed=0)
    past.add([0.2], [1.5], [1.8], int(p.uids[1]), -0.3)
    past.add([1.5], [0.4], [0.3], int(p.uids[0]), -0.1)
    s, g, t, r, n = past.sample(50, p, lambda goals: goals, "paper")
    assert len(s) == 50 and set(zip(s, g, t, n)) == {(0, 1, 1, 1), (1, 0, 0, 0)}
    assert np.allclose(r, 0.0)  # both windows ended in the goal's box
    children = p.split(0, [[0.0], [0.5]], [[0.5], [1.0]])
    assert children == [0, 2]
    s, g, t, r, n = past.sample(50, p, lambda goals: goals, "paper")
    assert 0 < len(s) < 50 and set(zip(s, g, t, n)) == {(0, 1, 1, 1)}
    s, g, t, r, n = past.sample(50, Partition([0.0], [2.0], [[0.0], [1.0]], [[1.0], [2.0]]),
                                lambda goals: goals, "code")
    assert set(r) == {-0.3, -0.1}
    q = PastDecisions(8, 1, 1, seed=0)
    q.load_state_dict(past.state_dict())
    assert [a.tolist() for a in q.sample(5, p, lambda goals: goals, "paper")] == \
        [a.tolist() for a in past.sample(5, p, lambda goals: goals, "paper")]


def test_replay_updates_the_table_from_past_decisions(tmp_path):
    # A short run with replay: every decision brings `replay` more updates, and a resumed run
    # replays exactly what the uninterrupted one did (the decisions and their sampler are saved).
    from star.config import Config
    from star.train import Trainer

    small = {"controller.hidden": (32, 32), "tutor.hidden": (32, 32), "controller.batch_size": 64,
             "tutor.batch_size": 32, "run.eval_every": 500, "run.eval_episodes": 1, "run.start_steps": 300,
             "run.checkpoint_every": 500, "commander.replay": 8}
    cfg = lambda steps, **kw: Config.for_env("PointMaze-v0", "star").override({**small, "run.steps": steps, **ISOLATED, **kw})
    plain = Trainer(cfg(900, **{"commander.replay": 0}), tmp_path / "plain", progress=False, tensorboard=False).learn()
    full = Trainer(cfg(900), tmp_path / "full", progress=False, tensorboard=False).learn()
    online = plain.agent.commander.updates.sum()
    assert full.agent.past.size == online and plain.agent.past is None
    assert full.agent.commander.updates.sum() == online * 9
    Trainer(cfg(600), tmp_path / "cut", progress=False, tensorboard=False).learn()
    resumed = Trainer.resume(tmp_path / "cut", progress=False, steps=900)
    resumed.learn()
    assert np.array_equal(full.agent.commander.q, resumed.agent.commander.q)


def test_reach_check_forward_keeps_the_targets_the_forward_model_predicts_reached():
    # From box 1 the best value is box 0; F_k predicts this decision's state reaches boxes 2 and 3
    # only. "forward" chooses among those (greedy and random), "forward_eval" in evaluation only,
    # "none" (the paper) ignores the prediction; a mask that leaves nothing is not applied; the
    # bootstrap reads every target whatever the rule.
    fwd = np.array([False, False, True, True])
    for mode, train_want, eval_want in (("none", 0, 0), ("forward", 2, 2), ("forward_eval", 0, 2)):
        c = Commander(4, CommanderConfig(goal_conditioned=False, reach_check=mode, epsilon_start=0.0))
        c.q[1, 0] = [-1.0, -9.0, -2.0, -5.0]
        assert c.select(1, 3, explore=True, forward=fwd) == train_want
        assert c.select(1, 3, explore=False, forward=fwd) == eval_want
        assert c.select(1, 3, explore=False) == 0                     # no prediction: no check
        assert c.select(1, 3, explore=False, forward=np.array([False, True, False, False])) == 0  # only itself
    c = Commander(4, CommanderConfig(goal_conditioned=False, reach_check="forward", epsilon_start=1.0))
    assert set(c.select(1, 3, forward=fwd) for _ in range(60)) == {2, 3}
    c.q[1, 0] = [-1.0, -9.0, -2.0, -5.0]
    c.q[0, 0] = -5.0
    c.update(0, 3, 2, reward=0.0, next_start=1, done=False)
    assert c.q[0, 0, 2] == pytest.approx(0.01 * (0.99 * -1.0 + 5.0) - 5.0)


def test_the_agent_checks_targets_with_its_forward_model():
    import gymnasium as gym
    import torch

    import envs  # noqa: F401
    from star.algos import make_agent
    from star.config import Config

    for mode in ("none", "forward"):
        cfg = Config.for_env("PointMaze-v0", "star").override({"commander.reach_check": mode, **ISOLATED})
        env = gym.make("PointMaze-v0", goal_mode="eval")
        agent = make_agent("star", cfg, env)
        obs, info = env.reset(seed=0)
        agent.reset(obs, info)
        p = agent.partition
        start, gbox = p.lookup(obs[agent.psi_idx]), agent._goal_box()
        others = [b for b in range(len(p)) if b not in (start, gbox)]
        favoured, predicted = others[0], others[-1]
        agent.commander.q[start, :, favoured] = 10.0       # the greedy choice's, unchecked
        # F_k made to predict the centre of `predicted` whatever it is given: its last layer's
        # weights 0 and its bias that centre in F_k's normalised output coordinates
        centre = torch.as_tensor((p.lowers[predicted] + p.uppers[predicted]) / 2, dtype=torch.float32)
        last = [m for m in agent.fm.net if isinstance(m, torch.nn.Linear)][-1]
        with torch.no_grad():
            last.weight.zero_()
            last.bias.copy_((centre - agent.fm.mean) / agent.fm.scale)
        agent.fm.trained = True
        reached = agent._forward_reach(obs[agent.psi_idx], gbox, explore=False)
        if mode == "none":
            assert reached is None
        else:
            assert list(np.flatnonzero(reached)) == [predicted]
        agent.act(obs, explore=False)
        assert agent.cmd["target"] == (favoured if mode == "none" else predicted)


def test_sibling_init_bellman_values_a_split_childs_siblings_by_one_bellman_step():
    # Box 0 (goal in box 2) knows its way: toward 1 at -5 and toward 2 at -8 (updated), toward
    # itself 0 (never updated: no self target). Split into [0, 3] for the pair (0 -> 1). With
    # "self" (as before) each child's entry toward its sibling copies that untouched 0, so the
    # greedy choice from child 3 goes to its sibling 0; with "bellman" it is the sibling's reward
    # plus gamma times box 0's best updated value, and the greedy choice goes toward box 1.
    box_reward = -np.array([[0.0, 6, 9, 1], [6, 0, 3, 7], [9, 3, 0, 10], [1, 7, 10, 0]])  # [t, g]
    for mode in ("self", "bellman"):
        c = Commander(3, CommanderConfig(sibling_init=mode, epsilon_start=0.0))
        c.q[0, 2] = [0.0, -5.0, -8.0]
        c.updates[0, 2] = [0, 4, 9]
        c.on_split(0, [0, 3], 1, ["unknown", "unknown"], box_reward=box_reward)
        if mode == "self":
            assert c.q[3, 2, 0] == 0.0 and c.q[0, 2, 3] == 0.0
            assert c.greedy(3, goal_box=2) == 0
        else:
            assert c.q[3, 2, 0] == pytest.approx(-9.0 + 0.99 * -5.0)   # r(G_0 | goal in G_2) + gamma max
            assert c.q[0, 2, 3] == pytest.approx(-10.0 + 0.99 * -5.0)
            assert c.greedy(3, goal_box=2) == 1
        assert c.updates[3, 2, 0] == 0                           # still untried
        assert c.q[3, 2, 2] == -8.0 and c.q[3, 2, 1] == -5.0     # the rest as the paper's transfer
    # with nothing updated in box 0's row for a goal box, its copies stay
    c = Commander(3, CommanderConfig(sibling_init="bellman"))
    c.on_split(0, [0, 3], 1, ["unknown", "unknown"], box_reward=box_reward)
    assert (c.q[[0, 3]][:, :, [3, 0]] == 0).all()


def test_box_rewards_are_minus_the_gap_between_boxes_over_the_goal_coordinates():
    from star.partition import Partition
    from star.refine import box_rewards

    # x in [0, 1], [1, 3], [3, 4] (y in [0, 4]); the third coordinate (not the goal's) differs
    p = Partition([0.0, 0.0, 0.0], [4.0, 4.0, 2.0], [[0, 0, 0], [1, 0, 0], [3, 0, 0]], [[1, 4, 2], [3, 4, 2], [4, 4, 2]])
    r = box_rewards(p, goal_dim=2)
    assert r.shape == (3, 3) and (np.diag(r) == 0).all() and r[0, 1] == 0
    assert r[0, 2] == r[2, 0] == pytest.approx(-2.0)


def test_bonus_makes_training_retry_a_rarely_tried_target_and_leaves_evaluation_alone():
    # From box 1: box 0 at -5 after 100 updates, box 2 at -6 after 1. With bonus 4 training's
    # greedy choice reads -5 + 4/sqrt(101) = -4.60 against -6 + 4/sqrt(2) = -3.17 and goes to box
    # 2; evaluation reads Q alone and goes to box 0; with bonus 0 both go to box 0.
    for bonus, train_want in ((0.0, 0), (4.0, 2)):
        c = Commander(4, CommanderConfig(goal_conditioned=False, bonus=bonus, epsilon_start=0.0))
        c.q[1, 0] = [-5.0, -9.0, -6.0, -9.0]
        c.updates[1, 0] = [100, 5, 1, 50]
        assert c.select(1, 3, explore=True) == train_want
        assert c.select(1, 3, explore=False) == 0
        c.update(0, 3, 2, reward=0.0, next_start=1, done=False)   # bootstrap: max Q, no bonus
        assert c.q[0, 0, 2] == pytest.approx(0.01 * 0.99 * -5.0)


def _assert_default_run_trains_as_paper_and_evaluates_as_variant(tmp_path, paper: dict, variant: str):
    """A default run (1,500 steps) trains exactly as one with the `paper` rules, and its
    evaluations are that run's variant `variant` ("NAME: KEY=VALUE, ..."), evaluation for
    evaluation; the Q-tables equal."""
    from star.train import Trainer
    from test_train import _cfg

    name = variant.partition(":")[0]
    ref = Trainer(_cfg(steps=1500, **paper, **{"run.eval_variants": variant}), tmp_path / "paper",
                  progress=False, tensorboard=False).learn()
    default = Trainer(_cfg(steps=1500), tmp_path / "default", progress=False, tensorboard=False).learn()
    for a, b in zip(ref.rows, default.rows):
        assert (b["success"], b["eval_distance"]) == (a[f"success_{name}"], a[f"eval_distance_{name}"])
        assert (b["ctrl_dist"], b["boxes"], b["epsilon"]) == (a["ctrl_dist"], a["boxes"], a["epsilon"])
    np.testing.assert_array_equal(ref.agent.commander.q, default.agent.commander.q)


def test_the_default_revisit_rule_avoids_in_evaluation_and_trains_as_the_papers(tmp_path):
    """commander.revisit defaults to "avoid_eval": a default run trains exactly as one with the
    paper's "allow", and its evaluations are that run's `avoid` variant, evaluation for evaluation."""
    assert _CommanderConfig().revisit == "avoid_eval"
    c = Commander(4, CommanderConfig(goal_conditioned=False))
    assert c.rule("revisit") == "allow" and c.rule("revisit", evaluating=True) == "avoid"
    _assert_default_run_trains_as_paper_and_evaluates_as_variant(
        tmp_path, {"commander.revisit": "allow"}, "avoid: commander.revisit=avoid")


def test_the_default_retry_and_occupancy_rules_act_in_evaluation_and_train_as_the_papers(tmp_path):
    """commander.retry and commander.unoccupied_targets default to their "_eval" values: a default
    run trains exactly as one with the paper's "allow" for both, and its evaluations are that
    run's variant with both rules, evaluation for evaluation."""
    assert (_CommanderConfig().retry, _CommanderConfig().unoccupied_targets) == ("avoid_eval", "skip_eval")
    c = Commander(4, _CommanderConfig(goal_conditioned=False))
    assert c.rule("retry") == "allow" and c.rule("retry", evaluating=True) == "avoid"
    assert c.rule("unoccupied_targets") == "allow" and c.rule("unoccupied_targets", evaluating=True) == "skip"
    _assert_default_run_trains_as_paper_and_evaluates_as_variant(
        tmp_path, {"commander.retry": "allow", "commander.unoccupied_targets": "allow"},
        "both: commander.retry=avoid, commander.unoccupied_targets=skip")


def test_the_default_last_leg_acts_in_evaluation_and_trains_as_the_papers(tmp_path):
    """commander.last_leg defaults to "direct_eval": a default run trains exactly as one with the
    paper's "tutor", and its evaluations are that run's `direct` variant, evaluation for evaluation."""
    assert _CommanderConfig().last_leg == "direct_eval"
    c = Commander(4, _CommanderConfig(goal_conditioned=False))
    assert c.rule("last_leg") == "tutor" and c.rule("last_leg", evaluating=True) == "direct"
    _assert_default_run_trains_as_paper_and_evaluates_as_variant(
        tmp_path, {"commander.last_leg": "tutor"}, "direct: commander.last_leg=direct")


def test_last_leg_direct_sends_the_controller_to_the_task_goal():
    # Toward the goal's box, "direct" gives the Controller g* itself where g* is within the Tutor's
    # subgoal range (10, 10, 0.5) of psi, and the Tutor's window keeps that offset as its action;
    # "direct_eval" does so in evaluation only; "tutor" (paper) and every other case keep psi + the
    # Tutor's offset.
    for last_leg in ("tutor", "direct", "direct_eval"):
        for explore in (False, True):
            for xy, near in (((4.3, 27.5), True), ((4.3, 14.0), False)):
                agent, obs, info, _, gbox = _agent_at_reset("PointFall-v0", last_leg=last_leg)
                obs = obs.copy()
                obs[:2] = xy
                here = agent.partition.lookup(obs[agent.psi_idx])
                agent.commander.q[here, :, gbox] = 10.0  # the greedy choice is the goal's box
                agent.commander.epsilon = 0.0
                agent.act(obs, explore=explore)
                assert agent.cmd["target"] == gbox
                psi, goal = obs[agent.psi_idx], agent.task_goal
                direct = near and (last_leg == "direct" or (last_leg == "direct_eval" and not explore))
                if direct:
                    np.testing.assert_allclose(agent.subgoal, goal)
                    np.testing.assert_allclose(agent.tut["delta"], goal - psi)
                else:
                    assert np.linalg.norm(agent.subgoal - goal) > 1e-3
                    np.testing.assert_allclose(agent.subgoal, psi + agent.tut["delta"])
                    if not explore:
                        own = agent.tutor.act(obs, agent.tut["ctx"], False)
                        np.testing.assert_allclose(agent.tut["delta"], own)


def test_last_leg_leaves_other_targets_to_the_tutor():
    agent, obs, info, start, gbox = _agent_at_reset("PointFall-v0", last_leg="direct")
    other = next(b for b in range(len(agent.partition)) if b not in (start, gbox))
    agent.commander.q[start, :, other] = 10.0
    agent.act(obs, explore=False)
    assert agent.cmd["target"] == other
    own = agent.tutor.act(obs, agent.tut["ctx"], False)
    np.testing.assert_allclose(agent.subgoal, obs[agent.psi_idx] + own)
