"""Task metadata that `star` reads: the oracle psi(s), its box, and the task's goal and success.

One `OracleSpec` per registered id, available without building an env (`oracle(env_id)`) and on
every env as `env.unwrapped.oracle`. Achieved goals are always the first `goal_dim` observation
dims (x, y, and z for Fall), in ant and point envs alike.
"""
from __future__ import annotations

from dataclasses import dataclass
from itertools import product

import numpy as np

SUCCESS_RADIUS = 5.0  # reference: success when ||goal - achieved|| < 5
MAX_EPISODE_STEPS = 500


@dataclass(frozen=True)
class OracleSpec:
    """The oracle psi(s) of one env and the task around it (see docs/envs.md)."""

    env_id: str
    indices: tuple[int, ...]  # observation indices of psi(s)
    names: tuple[str, ...]
    low: np.ndarray  # (d,) lower corner of the psi box that the initial partition covers
    high: np.ndarray  # (d,)
    subgoal_scale: np.ndarray  # (d,) the Tutor's subgoal range per psi dim (reference code)
    initial_boxes: tuple[tuple[tuple[float, ...], tuple[float, ...]], ...]  # (low, high) each
    initial_cuts: tuple[tuple[float, ...], ...]  # per psi dim its cut points, ends included: the
                                                 # boxes above are their product grid
    goal_dim: int  # achieved goal = obs[..., :goal_dim]
    eval_goal: np.ndarray  # (goal_dim,) the fixed evaluation goal
    success_radius: float
    max_episode_steps: int
    # Training goals are uniform in this box; None means the evaluation goal is the training goal
    # too (Ant Fall, as in the paper).
    train_goal_low: np.ndarray | None = None
    train_goal_high: np.ndarray | None = None

    def psi(self, obs: np.ndarray) -> np.ndarray:
        """psi(s) = obs[..., indices], batched over leading dims."""
        return np.asarray(obs)[..., list(self.indices)]

    def achieved(self, obs: np.ndarray) -> np.ndarray:
        """The achieved goal obs[..., :goal_dim] that reward and success are measured on."""
        return np.asarray(obs)[..., : self.goal_dim]


def grid_boxes(splits) -> tuple:
    """Disjoint boxes of the product grid given per-dimension cut points (ends included)."""
    intervals = [list(zip(s[:-1], s[1:])) for s in splits]
    return tuple(
        (tuple(float(a) for a, _ in combo), tuple(float(b) for _, b in combo))
        for combo in product(*intervals)
    )


def _spec(env_id, indices, names, splits, subgoal_scale, eval_goal, train_box):
    low = np.array([s[0] for s in splits], dtype=float)
    high = np.array([s[-1] for s in splits], dtype=float)
    goal_dim = len(eval_goal)
    train_low, train_high = (None, None) if train_box is None else map(np.asarray, train_box)
    return OracleSpec(
        env_id=env_id, indices=tuple(indices), names=tuple(names), low=low, high=high,
        subgoal_scale=np.asarray(subgoal_scale, dtype=float), initial_boxes=grid_boxes(splits),
        initial_cuts=tuple(tuple(float(c) for c in s) for s in splits),
        goal_dim=goal_dim, eval_goal=np.asarray(eval_goal, dtype=float),
        success_radius=SUCCESS_RADIUS, max_episode_steps=MAX_EPISODE_STEPS,
        train_goal_low=train_low, train_goal_high=train_high,
    )


# The maze interior is [-4, 20]^2; the reference code's initial boxes cut it at 8 in x and y
# (its boxes start at 0; ours reach the walls so that they cover every reachable xy).
_XY = [[-4.0, 8.0, 20.0], [-4.0, 8.0, 20.0]]
_MAZE_TRAIN = ((-4.0, -4.0), (20.0, 20.0))
_MAZE_GOAL = (0.0, 16.0)
# Fall: start platform / pit / far platform along y (cut at the pit's edges 12 and 20), the start
# column / the block's column along x (cut at their boundary 4), and z cut at 3 between fallen and
# on-platform: 12 boxes. Without the x cut (6 boxes, `commander.initial_cuts="x=-4,12"`) the
# platform-level box over the pit, [-4, 12] x [12, 20] x [3, 6], has its centre (4, 16, 4.5) on
# the left edge of the bridge the sunk block makes (x 4.04 to 11.96): the Tutor, rewarded by the
# distance to that centre, is drawn to a point half a step from the pit (docs/results.md).
_FALL = [[-4.0, 4.0, 12.0], [-4.0, 12.0, 20.0, 28.0], [0.0, 3.0, 6.0]]
_FALL_GOAL = (0.0, 27.0, 4.5)
_UNIT = [-1.0, 1.0]

ORACLES: dict[str, OracleSpec] = {
    s.env_id: s
    for s in (
        _spec("AntMaze-v0", (0, 1), ("x", "y"), _XY, (10, 10), _MAZE_GOAL, _MAZE_TRAIN),
        _spec("PointMaze-v0", (0, 1), ("x", "y"), _XY, (10, 10), _MAZE_GOAL, _MAZE_TRAIN),
        _spec("AntFall-v0", (0, 1, 2), ("x", "y", "z"), _FALL, (10, 10, 0.5), _FALL_GOAL, None),
        _spec("PointFall-v0", (0, 1, 2), ("x", "y", "z"), _FALL, (10, 10, 0.5), _FALL_GOAL, None),
        # Reference code: (x, y, qw, qx, qy) at observation indices 0, 1, 3, 4, 5.
        _spec("AntMazeCam-v0", (0, 1, 3, 4, 5), ("x", "y", "qw", "qx", "qy"),
              _XY + [_UNIT] * 3, (10, 10, 1, 1, 1), _MAZE_GOAL, _MAZE_TRAIN),
        # The point's heading as (cos, sin): the gate's heading test is observable in psi.
        _spec("PointMazeCam-v0", (0, 1, 2, 3), ("x", "y", "cos_heading", "sin_heading"),
              _XY + [_UNIT] * 2, (10, 10, 1, 1), _MAZE_GOAL, _MAZE_TRAIN),
    )
}


def oracle(env_id: str) -> OracleSpec:
    """The `OracleSpec` of a registered env id; no env is built."""
    try:
        return ORACLES[env_id]
    except KeyError:
        raise ValueError(f"no oracle for env id {env_id!r}; known ids: {sorted(ORACLES)}") from None


GOAL_MODES = ("train", "eval")


def check_goal_mode(goal_mode: str) -> str:
    if goal_mode not in GOAL_MODES:
        raise ValueError(f"unknown goal_mode {goal_mode!r}; use one of {GOAL_MODES}")
    return goal_mode


def sample_goals(spec: OracleSpec, rng: np.random.Generator, goal_mode: str, n: int) -> np.ndarray:
    """(n, goal_dim) task goals: uniform in the training box ("train") or the evaluation goal."""
    check_goal_mode(goal_mode)
    if goal_mode == "eval" or spec.train_goal_low is None:
        return np.tile(spec.eval_goal, (n, 1))
    return rng.uniform(spec.train_goal_low, spec.train_goal_high, size=(n, spec.goal_dim))


def goal_mode_from(options: dict | None, default: str) -> str:
    """The goal mode that `reset(options=...)` asks for, else the env's own."""
    if options is None or "goal_mode" not in options:
        return default
    return check_goal_mode(options["goal_mode"])
