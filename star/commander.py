"""The Commander: tabular Q-learning over the partition, one decision every k steps.

State: the box holding psi(s) (and, with `goal_conditioned`, the box holding the task goal, as
in the reference code); action: the next target box. Epsilon-greedy, with the random choice
restricted to the boxes that the reachability analysis found reachable from the current box,
where any is known (paper App. C.1). When a box is split, the Q-table grows and is transferred
(paper App. C.2 "Handling a growing state space"; the reference code's rule is `transfer="code"`).
"""
from __future__ import annotations

import numpy as np

from .config import CommanderConfig

__all__ = ["Commander"]

CODE_FILL = -1000.0  # the reference code's value for new Q entries


class Commander:
    def __init__(self, n_boxes: int, cfg: CommanderConfig, seed: int = 0):
        self.cfg = cfg
        m = n_boxes if cfg.goal_conditioned else 1
        self.q = np.zeros((n_boxes, m, n_boxes))          # Q[start, goal box, target]
        self.reachable = np.zeros((n_boxes, n_boxes), bool)  # known by the analysis: start -> target
        self.epsilon = cfg.epsilon_start
        self.rng = np.random.default_rng(seed)

    @property
    def n(self) -> int:
        return self.q.shape[0]

    def _g(self, goal_box: int) -> int:
        return goal_box if self.cfg.goal_conditioned else 0

    def greedy(self, start: int, goal_box: int) -> int:
        return int(np.argmax(self.q[start, self._g(goal_box)]))

    def select(self, start: int, goal_box: int, explore: bool = True) -> int:
        if explore and self.rng.random() < self.epsilon:
            known = np.flatnonzero(self.reachable[start]) if self.cfg.restrict_exploration else []
            return int(self.rng.choice(known)) if len(known) else int(self.rng.integers(self.n))
        return self.greedy(start, goal_box)

    def update(self, start: int, goal_box: int, target: int, reward: float, next_start: int, done: bool) -> float:
        """One Q-learning step; returns the TD error."""
        g = self._g(goal_box)
        boot = 0.0 if done else self.cfg.gamma * self.q[next_start, g].max()
        td = reward + boot - self.q[start, g, target]
        self.q[start, g, target] += self.cfg.lr * td
        return float(td)

    def decay_epsilon(self) -> None:
        c = self.cfg
        if c.epsilon_schedule == "linear":
            self.epsilon = max(c.epsilon_min, self.epsilon - 1e-6)
        else:
            self.epsilon = max(c.epsilon_min, self.epsilon * c.epsilon_decay)

    def record_reachability(self, start: int, target: int, verdict: str) -> None:
        if verdict == "reach":
            self.reachable[start, target] = True
        elif verdict == "no_reach":
            self.reachable[start, target] = False

    def on_split(self, i: int, children: list[int], target: int, verdicts: list[str]) -> None:
        """Grow the table after box `i` became `children` ([i, N, N+1, ...], as `Partition.split`
        returns), the split having been made for the pair (i, target); `verdicts[c]` is child c's
        verdict for reaching `target`."""
        n_old, n_new = self.n, self.n + len(children) - 1
        old_q = self.q
        src = np.concatenate([np.arange(n_old), np.full(n_new - n_old, i)])  # new index -> old index
        gsrc = src if self.cfg.goal_conditioned else np.zeros(1, int)
        if self.cfg.transfer == "code":
            q = np.full((n_new, len(gsrc), n_new), CODE_FILL)
            q[:n_old, : old_q.shape[1], :n_old] = old_q
            q[i, :, target] = 0.0
        else:
            # Paper: every row and column of a child copies box i's, ...
            q = old_q[np.ix_(src, gsrc, src)].copy()
            # ... except the children's values toward the target of the analysed pair: the best
            # value any box has toward it for a child that reaches it, the worst for one that
            # does not (an undecided child keeps i's value).
            best = q[:, :, target].max(axis=0)   # (goal boxes,)
            worst = q[:, :, target].min(axis=0)
            for c, v in zip(children, verdicts):
                if v == "reach":
                    q[c, :, target] = best
                elif v == "no_reach":
                    q[c, :, target] = worst
        self.q = q
        r = self.reachable[np.ix_(src, src)].copy()
        for c, v in zip(children, verdicts):
            r[c, target] = v == "reach"
        self.reachable = r

    def state_dict(self) -> dict:
        return {"q": self.q.copy(), "reachable": self.reachable.copy(), "epsilon": self.epsilon,
                "rng": self.rng.bit_generator.state}

    def load_state_dict(self, s: dict) -> None:
        self.q, self.reachable = np.array(s["q"]), np.array(s["reachable"])
        self.epsilon = float(s["epsilon"])
        self.rng.bit_generator.state = s["rng"]
