"""The Commander: tabular Q-learning over the partition, one decision every k steps.

State: the box holding psi(s) (and, with `goal_conditioned`, the box holding the task goal, as
in the reference code); action: the next target box.

Which targets it may choose from box G_i (`candidates`), in order:
- never G_i itself, unless G_i holds the task goal (`self_target="goal_box"`, as the reference
  code): "stay where you are" is no abstract transition, and a self pair analysed by the
  refinement would only ever say "reach" and trap the restricted choice on G_i;
- where the reachability analysis found boxes G_i reaches, only those, and the task goal's box
  (paper App. C.1: "at a goal G_i, the Q-values are computed only on goals G_j that G_i is known
  to reach"), for the greedy choice (`restrict_greedy`) and the random one
  (`restrict_exploration`); the goal's box stays a candidate so that a box that knows one
  reachable neighbour can still be sent to the goal;
- otherwise every box except those found unreachable (`avoid_no_reach`, ours);
- with `unoccupied_targets="skip"` (ours), never a box that no decision has begun or ended in
  (the goal's box excepted): on PointFall the boxes under the platforms hold no reachable state.
- with `revisit="avoid"` (ours), never a box the episode's trajectory has already left (`left`:
  the boxes earlier decisions began in, the current one and the goal's box excepted): Definition
  3's condition 2 asks that the goals of a trajectory be distinct, and a greedy 2-cycle between
  two boxes (G_a -> G_b -> G_a ...) is what it rules out; `revisit="back"` rules out only the
  box left last (the 2-cycle's step back). The Q-learning bootstrap sees neither (its
  candidates depend on the state alone).
- with `in_goal_box="stay"` (ours), from the goal's box only the goal's box: the abstract task is
  done there, and the levels below are sent to g* itself (`goal_box_target`). With the paper's
  "choose" the greedy choice may leave it for a target updated a few times, whose value (rewards
  are <= 0, entries start at 0) is still above staying's (PointFall seed 3: -1.41 after 6 updates
  against -1.45 after 153), and success is measured at the episode's last step. Bootstrap and
  exploration see the same single candidate, so the goal's box is absorbing for the Commander.
- with `retry="avoid"` (ours), never a target that an earlier decision of this episode chose from
  the same box and that ended its window back in that box (`failed`: no abstract transition was
  made; the goal's box excepted): the greedy policy is deterministic, so from a box it stays in it
  would choose the same target again for the rest of the episode (PointFall-v0: a box under the
  start platform that no state reaches, targeted from the platform above it for 470 steps).
Each of `in_goal_box`, `revisit`, `retry`, `untried` and `unoccupied_targets` also takes "X_eval"
("stay_eval", "back_eval", "skip_eval", ...):
the rule X in evaluation only, the paper's in training (`Commander.rule`), so that a rule for the
greedy policy one evaluates leaves what is learned as without it.
With `untried="skip"` (ours), the greedy choice passes over targets whose entry was never updated
from this state, where another was: with rewards <= 0 an untried entry's initial 0 beats every
real value, so the greedy Commander picks the least tried target, not the best (PointFall seed 2
with `in_goal_box="stay"`, next to the goal's box: every untried target at 0 beats the goal's box
at -0.01 after 4 updates, and the evaluation cycles back over the bridge). "skip_eval" does so in
evaluation only, leaving training's greedy choices their optimism (which explores).
With `reach_check="forward"` (ours), only targets G_j for which the forward model predicts that
the decision's own state reaches G_j in k steps (F_k(psi, G_j) in G_j), where there are any and
once F_k is trained: Definition 3's condition 3 asks this of every state of G_i, and the
per-decision replay of finished runs (benchmarks/star_condition3.py --decisions) found F_k sending
most decisions' own states outside their targets, which no refinement of G_i can repair. The
agent computes the mask (`forward`, (n,) bool); the bootstrap ignores it.
With `bonus=c > 0` (ours), training's greedy choice maximises Q + c / sqrt(1 + n), n the entry's
Q-learning updates: values learned while the levels below could not yet reach a target, and
rarely tried since, are tried again; evaluation and the bootstrap read Q alone.
Greedy ties (siblings of a split share their column) go to the box nearest the task goal.
With `last_leg="direct"` (ours; the agent applies it, `HierarchicalAgent._last_leg`), a decision
toward the goal's box sends the Controller to g* itself wherever g* is within the Tutor's subgoal
range of psi(s), instead of the Tutor's subgoal ("direct_eval": in evaluation only): on
PointFall-v0 a Tutor that saw few windows toward the goal's box held the point 5.5 from g*
against the top wall, oscillating across the success radius.

With `replay=M` (ours), each decision is followed by M Q-learning updates on past decisions drawn
at random (the agent keeps them as states, not box indices, so that they read the same in a
refined partition): the point twins' 80,000 steps are about 2,700 decisions over a table of
(boxes x goal boxes x targets), so with online updates alone most entries are updated a few times
and their values say more about how often they were tried than about where they lead.

What the analysis found is `known[i, j]`: +1 reach, -1 no reach, 0 not known. When a box is
split, the Q-table grows and is transferred (paper App. C.2; the reference code's rule is
`transfer="code"`). The paper's rule leaves the children's entries toward each other unset;
`sibling_init="bellman"` (ours, the default) gives each one Bellman step from G_i's row (the
sibling's reward, then gamma times G_i's best updated value), `"self"` copies G_i's entry toward
itself, never updated and so 0, which the greedy choice then prefers to every real value.
"""
from __future__ import annotations

import numpy as np

from .config import CommanderConfig

__all__ = ["Commander", "PastDecisions", "REACH", "NO_REACH", "UNKNOWN"]

# The training value of a decision rule set to "X_eval" (Commander.rule): the paper's rule (not the
# field's default, which for `revisit` is itself "avoid_eval").
_PAPER = {"in_goal_box": "choose", "revisit": "allow", "retry": "allow", "untried": "value", "reach_check": "none",
          "unoccupied_targets": "allow", "last_leg": "tutor"}

CODE_FILL = -1000.0  # the reference code's value for new Q entries
REACH, NO_REACH, UNKNOWN = 1, -1, 0
_VERDICT = {"reach": REACH, "no_reach": NO_REACH, "unknown": UNKNOWN}


class Commander:
    def __init__(self, n_boxes: int, cfg: CommanderConfig, seed: int = 0):
        self.cfg = cfg
        m = n_boxes if cfg.goal_conditioned else 1
        self.q = np.zeros((n_boxes, m, n_boxes))            # Q[start, goal box, target]
        self.updates = np.zeros(self.q.shape, np.int64)      # Q-learning updates of each entry
        self.known = np.zeros((n_boxes, n_boxes), np.int8)   # the analysis' verdict start -> target
        self.occupied = np.zeros(n_boxes, np.int64)          # decisions that began or ended in each box
        self.epsilon = cfg.epsilon_start
        self.rng = np.random.default_rng(seed)

    @property
    def n(self) -> int:
        return self.q.shape[0]

    @property
    def reachable(self) -> np.ndarray:
        """(n, n) bool: the analysis found that start reaches target."""
        return self.known == REACH

    def _g(self, goal_box: int) -> int:
        return goal_box if self.cfg.goal_conditioned else 0

    # ----------------------------------------------------------------------------- choosing
    def rule(self, name: str, evaluating: bool = False) -> str:
        """The value of decision rule `name` (a key of `_PAPER`: "in_goal_box", "revisit", ...) as it acts now: a
        value "X_eval" is "X" in evaluation (`evaluating`) and the paper's rule (`_PAPER`) in
        training, where it leaves the bootstrap, exploration and greedy choices alone."""
        value = getattr(self.cfg, name)
        if value.endswith("_eval"):  # "X_eval": X when evaluating, the paper's rule in training
            return value[: -len("_eval")] if evaluating else _PAPER[name]
        return value

    def candidates(self, start: int, goal_box: int, restrict: bool = True, left=(), evaluating: bool = False,
                   forward=None, failed=()) -> np.ndarray:
        """The targets allowed from `start` (see the module docstring); never empty. `left`: the
        boxes this episode has left, in the order it left them (read with `revisit` "avoid": all,
        "back": the last); `failed`: the targets this episode chose from `start` whose windows
        ended in `start` (read with `retry` "avoid"); `evaluating`: the choice is an evaluation's (see `rule`); `forward`:
        (n,) bool, the targets F_k predicts this decision's state reaches (read with
        `reach_check` "forward"; None: not known)."""
        if self.rule("in_goal_box", evaluating) == "stay" and start == goal_box:
            return np.array([goal_box])
        ok = np.ones(self.n, bool)
        if self.cfg.self_target == "goal_box" and start != goal_box and self.n > 1:
            ok[start] = False
        if self.rule("unoccupied_targets", evaluating) == "skip":
            seen = self.occupied > 0
            seen[goal_box] = True
            if (ok & seen).any():
                ok &= seen
        revisit = self.rule("revisit", evaluating)
        if revisit != "allow" and len(left):
            fresh = ok.copy()
            gone = list(left) if revisit == "avoid" else [list(left)[-1]]
            fresh[[b for b in gone if b not in (start, goal_box)]] = False
            if fresh.any():
                ok = fresh
        if len(failed) and self.rule("retry", evaluating) == "avoid":
            untried = ok.copy()
            untried[[b for b in failed if b != goal_box]] = False
            if untried.any():
                ok = untried
        if forward is not None and self.rule("reach_check", evaluating) == "forward":
            reached = ok & np.asarray(forward, bool)
            if reached.any():
                ok = reached
        row = self.known[start]
        if restrict:
            reach = ok & (row == REACH)
            if reach.any():
                reach[goal_box] = ok[goal_box] and row[goal_box] != NO_REACH
                return np.flatnonzero(reach)
        if self.cfg.avoid_no_reach:
            some = ok & (row != NO_REACH)
            if some.any():
                return np.flatnonzero(some)
        return np.flatnonzero(ok)

    def greedy(self, start: int, goal_box: int, tiebreak=None, left=(), evaluating: bool = False, forward=None,
               failed=()) -> int:
        """argmax of Q over the candidates; ties go to the smallest `tiebreak` (n,) value (the
        distance of each box to the task goal), then to the lowest index. With `untried="skip"`
        (or "skip_eval" and `evaluating`), over the candidates whose entry Q-learning has updated,
        where there are any."""
        cand = self.candidates(start, goal_box, self.cfg.restrict_greedy, left, evaluating, forward, failed)
        g = self._g(goal_box)
        counts = self.updates[start, g]
        if self.rule("untried", evaluating) == "skip":
            tried = cand[counts[cand] > 0]
            cand = tried if len(tried) else cand
        vals = self.q[start, g, cand]
        if self.cfg.bonus > 0 and not evaluating:  # count-based optimism in training's greedy choice
            vals = vals + self.cfg.bonus / np.sqrt(1.0 + counts[cand])
        best = cand[vals >= vals.max() - 1e-12 * max(1.0, abs(vals.max()))]
        if tiebreak is not None and len(best) > 1:
            best = best[np.asarray(tiebreak)[best] <= np.asarray(tiebreak)[best].min()]
        return int(best[0])

    def select(self, start: int, goal_box: int, explore: bool = True, tiebreak=None, left=(), forward=None,
               failed=()) -> int:
        if explore and self.rng.random() < self.epsilon:
            return int(self.rng.choice(self.candidates(start, goal_box, self.cfg.restrict_exploration, left,
                                                       forward=forward, failed=failed)))
        return self.greedy(start, goal_box, tiebreak, left, evaluating=not explore, forward=forward, failed=failed)

    # ----------------------------------------------------------------------------- learning
    def update(self, start: int, goal_box: int, target: int, reward: float, next_start: int, done: bool) -> float:
        """One Q-learning step; returns the TD error. The bootstrap is the best value among the
        targets the Commander may choose from `next_start`."""
        g = self._g(goal_box)
        if done:
            boot = 0.0
        else:
            cand = self.candidates(next_start, goal_box, self.cfg.restrict_greedy)
            boot = self.cfg.gamma * self.q[next_start, g, cand].max()
        td = reward + boot - self.q[start, g, target]
        self.occupied[start] += 1
        self.occupied[next_start] += 1
        self.updates[start, g, target] += 1
        self.q[start, g, target] += self._step(self.updates[start, g, target]) * td
        return float(td)

    def replay(self, starts, goal_boxes, targets, rewards, next_starts) -> None:
        """Q-learning updates on stored transitions, one after another (`commander.replay`): the
        same step as `update`, on the Commander's past decisions read in today's partition."""
        for s, g, t, r, n in zip(starts, goal_boxes, targets, rewards, next_starts):
            self.update(int(s), int(g), int(t), float(r), int(n), False)

    def _step(self, n: int) -> float:
        """The step of an entry's n-th update: lr, or with `step_size="visits"` max(lr, 1/n), so
        that an entry updated a few times holds the mean of its targets rather than a few lr-sized
        steps from 0 (with lr 0.01 and rewards <= 0, a constant step makes the entries tried least
        look best: after 10 updates an entry has moved 10% of the way to its value)."""
        return self.cfg.lr if self.cfg.step_size == "constant" else max(self.cfg.lr, 1.0 / n)

    def decay_epsilon(self) -> None:
        c = self.cfg
        if c.epsilon_schedule == "linear":
            self.epsilon = max(c.epsilon_min, self.epsilon - 1e-6)
        else:
            self.epsilon = max(c.epsilon_min, self.epsilon * c.epsilon_decay)

    def record_reachability(self, start: int, target: int, verdict: str) -> None:
        """The analysis' verdict for (start, target): "reach", "no_reach" or "unknown"."""
        self.known[start, target] = _VERDICT[verdict]

    def on_split(self, i: int, children: list[int], target: int, verdicts: list[str], box_reward=None) -> None:
        """Grow the table after box `i` became `children` ([i, N, N+1, ...], as `Partition.split`
        returns), the split having been made for the pair (i, target), target != i;
        `verdicts[c]` is child c's verdict for reaching `target`. `box_reward` (n_new, n_new),
        [t, g]: the paper's reward of a window ending in box t, -(distance of g* to G_t), with g*
        at the point of G_g nearest to G_t (minus the gap between the two boxes), read with
        `sibling_init="bellman"`."""
        if target == i or target in children[1:]:
            raise ValueError(f"on_split: the target {target} of the split pair must be another box than {i}")
        n_old, n_new = self.n, self.n + len(children) - 1
        if len(children) != n_new - n_old + 1 or list(children[1:]) != list(range(n_old, n_new)):
            raise ValueError(f"on_split: children {children} are not [i, {n_old}, ..., {n_new - 1}]")
        src = np.concatenate([np.arange(n_old), np.full(n_new - n_old, i)])  # new index -> old index
        gsrc = src if self.cfg.goal_conditioned else np.zeros(1, int)
        if self.cfg.transfer == "code":
            q = np.full((n_new, len(gsrc), n_new), CODE_FILL)
            q[:n_old, : self.q.shape[1], :n_old] = self.q
            q[i, :, target] = 0.0
            upd = np.zeros(q.shape, np.int64)
            upd[:n_old, : self.q.shape[1], :n_old] = self.updates
        else:
            # Paper: every row and column of a child copies box i's, ...
            q = self.q[np.ix_(src, gsrc, src)].copy()
            upd = self.updates[np.ix_(src, gsrc, src)].copy()
            # ... except the children's values toward the target of the analysed pair: the best
            # value any box has toward it for a child that reaches it, the worst for the rest.
            # Over the entries Q-learning has updated: an untouched 0 is no value (rewards are
            # <= 0, so it would beat every real one); with none updated, i's value is kept.
            col, seen = self.q[:, :, target], self.updates[:, :, target] > 0   # (n_old, goal boxes)
            best = np.where(seen, col, -np.inf).max(0)[gsrc]
            worst = np.where(seen, col, np.inf).min(0)[gsrc]
            for c, v in zip(children, verdicts):
                new = best if v == "reach" else worst
                q[c, :, target] = np.where(np.isfinite(new), new, q[c, :, target])
            # The children's values toward each other, which the paper leaves unset: copies of
            # G_i's own entry toward G_i, never updated (no self target outside the goal's box),
            # so 0, above every real value; the greedy choice then moves between siblings until
            # each entry has been tried down (PointMaze seed 4: a start region cut into five).
            # "bellman": one step of the Bellman equation from what G_i's row knows: the
            # sibling's reward, then G_i's best updated value.
            if self.cfg.sibling_init == "bellman" and box_reward is not None and self.cfg.goal_conditioned:
                row, seen = self.q[i], self.updates[i] > 0                         # (goal boxes, n_old)
                v_i = np.where(seen, row, -np.inf).max(1)[gsrc]                    # (goal boxes new,)
                val = np.asarray(box_reward, float) + self.cfg.gamma * v_i         # [sibling, goal box]
                for c in children:
                    for c2 in children:
                        if c2 != c:
                            q[c, :, c2] = np.where(np.isfinite(v_i), val[c2], q[c, :, c2])
        self.q, self.updates = q, upd
        # What the analysis knew: G_i's rows hold for every part of it; what was known about
        # reaching G_i says little about each child, so those columns become unknown.
        k = self.known[np.ix_(src, src)].copy()
        k[:, children] = UNKNOWN
        for c, v in zip(children, verdicts):
            k[c, target] = _VERDICT[v]
        self.known = k
        self.occupied = self.occupied[src].copy()  # each child as occupied as G_i (it may hold its states)

    def state_dict(self) -> dict:
        return {"q": self.q.copy(), "updates": self.updates.copy(), "known": self.known.copy(),
                "occupied": self.occupied.copy(),
                "epsilon": self.epsilon, "rng": self.rng.bit_generator.state}

    def load_state_dict(self, s: dict) -> None:
        self.q = np.array(s["q"])
        self.updates = np.array(s["updates"]) if "updates" in s else (self.q != 0).astype(np.int64)
        self.known = np.array(s["known"], np.int8) if "known" in s else np.array(s["reachable"], np.int8)
        # absent in older checkpoints: every box counts as occupied (what "allow" assumes)
        self.occupied = np.array(s["occupied"], np.int64) if "occupied" in s else np.ones(self.n, np.int64)
        self.epsilon = float(s["epsilon"])
        self.rng.bit_generator.state = s["rng"]


class PastDecisions:
    """The Commander's past decisions for `replay`, as states: psi where the decision began and
    where its window ended, the task goal, the target box's uid (stable across splits) and the
    window's best extrinsic reward (`reward="code"`). A ring of `capacity`."""

    def __init__(self, capacity: int, d: int, goal_dim: int, seed: int = 0):
        self.capacity = capacity
        self.psi = np.zeros((capacity, d))
        self.psi_next = np.zeros((capacity, d))
        self.goal = np.zeros((capacity, goal_dim))
        self.target_uid = np.full(capacity, -1, np.int64)
        self.best = np.zeros(capacity)
        self.ptr = self.size = 0
        self.rng = np.random.default_rng(seed)

    def add(self, psi, psi_next, goal, target_uid: int, best: float) -> None:
        i = self.ptr
        self.psi[i], self.psi_next[i], self.goal[i] = psi, psi_next, goal
        self.target_uid[i], self.best[i] = target_uid, best
        self.ptr, self.size = (i + 1) % self.capacity, min(self.size + 1, self.capacity)

    def sample(self, n: int, partition, goal_point, reward: str):
        """`n` decisions drawn uniformly, read in `partition`: (starts, goal boxes, targets,
        rewards, next starts), without those whose target box has since been split (what a
        decision toward the parent says about each child is not known). `goal_point(goals)`
        (m, d) places task goals in psi space (the other coordinates at the psi box's centre),
        as the agent's goal box is found."""
        idx = self.rng.integers(0, self.size, n)
        order = np.argsort(partition.uids)
        sorted_uids = partition.uids[order]
        pos = np.clip(np.searchsorted(sorted_uids, self.target_uid[idx]), 0, len(order) - 1)
        keep = sorted_uids[pos] == self.target_uid[idx]
        idx, targets = idx[keep], order[pos[keep]]
        starts, nxt = partition.lookup(self.psi[idx]), partition.lookup(self.psi_next[idx])
        goals = self.goal[idx]
        gboxes = partition.lookup(goal_point(goals))
        if reward == "code":
            r = self.best[idx]
        else:  # paper: -(distance from g* to the box the window ended in), as Partition.distance_to
            k = goals.shape[1]
            lo, hi = partition.lowers[nxt, :k], partition.uppers[nxt, :k]
            gap = np.maximum(np.maximum(lo - goals, goals - hi), 0.0)
            r = -np.sqrt((gap * gap).sum(-1))
        return starts, gboxes, targets, r, nxt

    def state_dict(self) -> dict:
        return {k: getattr(self, k).copy() for k in ("psi", "psi_next", "goal", "target_uid", "best")} | {
            "ptr": self.ptr, "size": self.size, "rng": self.rng.bit_generator.state}

    def load_state_dict(self, s: dict) -> None:
        for k in ("psi", "psi_next", "goal", "target_uid", "best"):
            setattr(self, k, np.array(s[k]))
        self.ptr, self.size = int(s["ptr"]), int(s["size"])
        self.rng.bit_generator.state = s["rng"]
