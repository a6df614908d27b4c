"""One hierarchical agent; the algorithms are its configurations (STAR, GARA, HIRO, HRAC).

    agent = make_agent("star", cfg, env)        # see star.algos
    a = agent.act(obs, explore=True)            # every step
    agent.observe(obs, a, reward, next_obs, info)
    agent.end_episode(final_obs, learn=True)    # refinement happens here

Levels, from the top:
- Commander (STAR, GARA): a target box every k steps (star.commander).
- Tutor (STAR; HIRO/HRAC's high level): a subgoal every l steps, conditioned on the target box
  (STAR) or the task goal (HIRO) (star.tutor).
- Controller: an action every step toward the subgoal (STAR, HIRO) or the centre of the target
  box (GARA) (star.controller).

The training loop (star.train) sees only `act / observe / end_episode / state_dict`; a SAC-based
agent (LESSON) plugs in by implementing the same five methods (`Agent` below).
"""
from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Protocol

import numpy as np

from ..commander import Commander, PastDecisions
from ..config import Config, ConfigError
from ..controller import Controller
from ..device import torch_device
from ..forward_model import ForwardModel, TransitionStore
from ..partition import Partition
from ..refine import refine
from ..tutor import Tutor

__all__ = ["Agent", "HierarchicalAgent"]


class Agent(Protocol):
    def act(self, obs: np.ndarray, explore: bool) -> np.ndarray: ...
    def observe(self, obs, action, reward: float, next_obs, info: dict) -> None: ...
    def end_episode(self, final_obs, learn: bool) -> dict: ...
    def state_dict(self) -> dict: ...
    def load_state_dict(self, s: dict) -> None: ...


class HierarchicalAgent:
    use_commander = True
    use_tutor = True
    tutor_context = "box"  # "box" (STAR) | "goal" (HIRO)

    def __init__(self, cfg: Config, env):
        u = env.unwrapped
        self.spec = u.oracle
        self.cfg, seed = cfg, cfg.run.seed
        self.obs_dim = env.observation_space.shape[0]
        self.act_space = env.action_space
        self.act_dim = env.action_space.shape[0]
        self.psi_idx = np.asarray(self.spec.indices)
        self.d = len(self.psi_idx)
        self.rng = np.random.default_rng(seed + 17)
        self.k, self.l = cfg.commander.k, cfg.run.l
        # the TD3 levels on run.device; the Commander, partition and F_k stay on the CPU (star.device)
        self.device = torch_device(cfg.run.device)
        max_action = float(env.action_space.high[0])
        self.controller = Controller(self.obs_dim, self.psi_idx, self.act_dim, max_action, cfg.controller, seed,
                                     self.device)
        if self.use_commander:
            self.partition = Partition.from_oracle(self.spec, cfg.commander.initial_cuts)
            self.commander = Commander(len(self.partition), cfg.commander, seed)
            self.store = TransitionStore(cfg.commander.buffer_size, self.d)
            self.fm = ForwardModel(self.spec.low, self.spec.high, cfg.forward_model, seed)
            c = cfg.commander
            self.past = PastDecisions(c.replay_size, self.d, self.spec.goal_dim, seed + 29) if c.replay else None
        boxed = self.use_tutor and self.tutor_context == "box"
        if cfg.tutor.relabel > 0 and not boxed:
            raise ConfigError(f"config key 'tutor.relabel': {cfg.run.algo} has no Tutor sent to target boxes "
                              f"(only STAR's is), so there is nothing to relabel; got {cfg.tutor.relabel}")
        if cfg.tutor.context != "absolute" and not boxed:
            raise ConfigError(f"config key 'tutor.context': {cfg.run.algo} has no Tutor sent to target boxes "
                              f"(only STAR's is); got {cfg.tutor.context!r}")
        if self.use_tutor:
            ctx = 2 * self.d if self.tutor_context == "box" else self.spec.goal_dim
            self.tutor = Tutor(self.obs_dim, ctx, self.psi_idx, self.spec.subgoal_scale, self.l, self.act_dim,
                               cfg.tutor, seed=seed, device=self.device, psi_box=(self.spec.low, self.spec.high))
        self.total_steps = 0
        self.timers = {"commander": 0.0, "refine": 0.0, "forward_model": 0.0}
        self.refinements = 0
        self.refine_events: list[dict] = []  # one per analysed pair (star.refine.PairResult, summarised)
        self._begin_episode()

    # ----------------------------------------------------------------------------- episode
    def _begin_episode(self) -> None:
        self.t = 0
        self.goal_sequence: list[int] = []   # the Commander's targets, one per decision
        self.start_sequence: list[int] = []  # the box holding psi(s) at each decision
        self.failed: dict[int, set[int]] = {}  # box -> the targets chosen there whose windows ended there
        self.edges: list[tuple[int, int]] = []
        self.cmd = None     # pending Commander decision
        self.tut = None     # pending Tutor decision
        self.subgoal = None  # absolute psi target of the Controller
        self.ctrl_dist = []  # the Controller's distance to its subgoal, per step
        self.episode_rows: list[int] = []  # store rows written in this episode

    def _goal_box(self) -> int:
        return int(self.partition.lookup(self._goal_points(self.task_goal[None]))[0])

    def _goal_points(self, goals: np.ndarray) -> np.ndarray:
        """(m, d) psi points of task goals (m, goal_dim): the other coordinates at the psi box's centre."""
        p = np.tile((self.spec.low + self.spec.high) / 2, (len(goals), 1))
        p[:, : self.spec.goal_dim] = goals
        return p

    # ----------------------------------------------------------------------------- acting
    def act(self, obs: np.ndarray, explore: bool = True) -> np.ndarray:
        psi = obs[self.psi_idx]
        if self.use_tutor and self.t % self.l == 0:
            self._close_tutor(obs)  # before the Commander moves on: its reward is toward the old target
        if self.use_commander and self.t % self.k == 0:
            self._decide(obs, psi, explore)
        if self.use_tutor and self.t % self.l == 0:
            ctx = self._context(psi)
            delta = self._last_leg(psi, self.tutor.act(obs, ctx, explore), explore)
            self.tut = {"obs": obs.copy(), "ctx": ctx, "delta": delta, "seq_obs": np.zeros((self.l, self.obs_dim)),
                        "seq_act": np.zeros((self.l, self.act_dim)), "n": 0, "rext": 0.0}
            self.subgoal = self.tutor.subgoal(psi, delta)
        if explore and self.total_steps < self.cfg.run.start_steps:
            return self.rng.uniform(self.act_space.low, self.act_space.high)
        return self.controller.act(obs, self.subgoal, explore)

    def _decide(self, obs, psi, explore: bool) -> None:
        t0 = time.perf_counter()
        last = self.cmd
        self._close_commander(obs)
        p = self.partition
        start, gbox = p.lookup(psi), self._goal_box()
        if last is not None and last["start"] == start and last["target"] != start:
            self.failed.setdefault(start, set()).add(last["target"])
        target = self.commander.select(start, gbox, explore, tiebreak=p.distance_to(self.task_goal),
                                       left=self._left(start), forward=self._forward_reach(psi, gbox, explore),
                                       failed=sorted(self.failed.get(start, ())))
        lo, hi = self._target_box(target, gbox)
        self.cmd = {"start": start, "gbox": gbox, "target": target, "lo": lo, "hi": hi, "psi": psi.copy(),
                    "best": -np.inf, "n": 0}
        self.goal_sequence.append(target)
        self.start_sequence.append(start)
        self.edges.append((start, target))
        if not self.use_tutor:
            self.subgoal = (lo + hi) / 2
        self.timers["commander"] += time.perf_counter() - t0

    def _last_leg(self, psi, delta, explore: bool):
        """The Tutor's offset `delta` at psi, or with `commander.last_leg` "direct" acting, toward
        the goal's box, the offset to g* itself where g* is within the Tutor's subgoal range of psi
        (the goal's coordinates; the others keep the Tutor's): the Controller is sent to the task
        goal, and the Tutor's window stores that offset as its action."""
        cmd = self.cmd
        if cmd is None or cmd["target"] != cmd["gbox"] or \
                self.commander.rule("last_leg", evaluating=not explore) != "direct":
            return delta
        gd = self.spec.goal_dim
        off = self.task_goal - psi[:gd]
        if np.any(np.abs(off) > self.spec.subgoal_scale[:gd]):
            return delta
        delta = np.array(delta, copy=True)
        delta[:gd] = off
        return delta

    def _forward_reach(self, psi, gbox: int, explore: bool):
        """(n,) bool: the boxes G_j that F_k predicts `psi` reaches in k steps when sent to G_j
        (as `_target_box` sends the levels below: the goal's box as g* +- 1 inside it), read where
        the partition puts the prediction; None where `commander.reach_check` is off for this
        choice or F_k is not trained yet (nothing to predict with)."""
        if self.commander.rule("reach_check", evaluating=not explore) != "forward" or not self.fm.trained:
            return None
        n = len(self.partition)
        lo, hi = self.partition.lowers.copy(), self.partition.uppers.copy()
        lo[gbox], hi[gbox] = self._target_box(gbox, gbox)
        pred = self.fm.predict(np.tile(psi, (n, 1)), lo, hi)
        return self.partition.lookup(pred) == np.arange(n)

    def _left(self, start: int) -> list[int]:
        """The boxes this episode's decisions began in, other than `start`, in the order the
        episode last left them: starts [3, 1, 3, 2] from box 5 -> [1, 3, 2]."""
        last = dict.fromkeys(reversed(self.start_sequence))  # each box at its last visit, newest first
        return [b for b in last if b != start][::-1]

    def _target_box(self, target: int, gbox: int) -> tuple[np.ndarray, np.ndarray]:
        """Where the levels below are sent for the target box: the box itself, or, for the task
        goal's box with `commander.goal_box_target = "goal"`, the part of it within 1 of g* in the
        goal's coordinates (reference code: g* +- 1), so that its centre is the goal (Ant Fall's
        goal box has its centre 5 from g*, and success needs < 5)."""
        p = self.partition
        lo, hi = p.lowers[target].copy(), p.uppers[target].copy()
        if target == gbox and self.cfg.commander.goal_box_target == "goal":
            gd = self.spec.goal_dim
            g = np.clip(self.task_goal, lo[:gd], hi[:gd])
            lo[:gd], hi[:gd] = np.maximum(lo[:gd], g - 1.0), np.minimum(hi[:gd], g + 1.0)
        return lo, hi

    def _context(self, psi: np.ndarray | None = None) -> np.ndarray:
        """The Tutor's context at psi(s) = `psi`: the target box (lower, upper), or with
        `tutor.context=relative` (lower - psi, upper - psi), the box seen from the state as the
        Controller sees its subgoal; HIRO's: the task goal."""
        if self.tutor_context == "box":
            lo, hi = self.cmd["lo"], self.cmd["hi"]
            if self.cfg.tutor.context == "relative":
                if psi is None:
                    raise ValueError("_context: tutor.context=relative needs the state's psi")
                lo, hi = lo - psi, hi - psi
            return np.concatenate([lo, hi])
        return np.asarray(self.task_goal, dtype=float)

    def tutor_reward(self, tut: dict, next_obs) -> float:
        if self.tutor_context == "box":
            c = (self.cmd["lo"] + self.cmd["hi"]) / 2  # star.tutor.box_reward, in float64
            return -float(np.linalg.norm(next_obs[self.psi_idx] - c)) * self.cfg.tutor.reward_scale
        return tut["rext"] * self.cfg.tutor.reward_scale

    def _relabel_contexts(self) -> np.ndarray | None:
        """(m, 2d) the target boxes a relabelled Tutor window may get (`tutor.relabel`): every box
        of the partition and the box `_target_box` sends the levels below to for the goal's box
        (g* +- 1 inside it); None where the option is off."""
        if self.cfg.tutor.relabel <= 0:
            return None
        p, gbox = self.partition, self._goal_box()
        lo, hi = self._target_box(gbox, gbox)
        return np.concatenate([np.concatenate([p.lowers, p.uppers], 1), np.concatenate([lo, hi])[None]], 0)

    def observe(self, obs, action, reward, next_obs, info, learn: bool = True) -> None:
        self.task_goal = np.asarray(info["goal"], dtype=float)
        r_c = self.controller.observe(obs, self.subgoal, action, next_obs) if learn else \
            self.controller.reward(self.subgoal, next_obs)
        self.ctrl_dist.append(-r_c / max(self.cfg.controller.reward_scale, 1e-12))
        if self.tut is not None:
            n = self.tut["n"]
            self.tut["seq_obs"][n], self.tut["seq_act"][n] = obs, action
            self.tut["n"], self.tut["rext"] = n + 1, self.tut["rext"] + reward
        if self.cmd is not None:
            self.cmd["n"] += 1
            self.cmd["best"] = max(self.cmd["best"], reward)
        self.t += 1
        self.total_steps += learn
        self._learn = learn
        if learn:
            self.controller.update()
            if self.use_tutor and self.t % self.l == 0:
                self.tutor.update(self.controller, self._relabel_contexts())  # None unless relabelling (STAR only)

    def reset(self, obs, info) -> None:
        """Call after env.reset: the task goal is part of the Commander's and HIRO's input."""
        self._begin_episode()
        self.task_goal = np.asarray(info["goal"], dtype=float)

    # ----------------------------------------------------------------------------- closing windows
    def _close_tutor(self, obs) -> None:
        tut, self.tut = self.tut, None
        if tut is None or not getattr(self, "_learn", False) or tut["n"] < self.l:
            return
        r = self.tutor_reward(tut, obs)
        # the window's target box, seen from its end state (the same box: the Commander has not moved on)
        ctx2 = self._context(obs[self.psi_idx]) if self.cfg.tutor.context == "relative" else tut["ctx"]  # STAR only
        self.tutor.observe(tut["obs"], tut["ctx"], tut["delta"], r, obs, ctx2, tut["seq_obs"], tut["seq_act"])

    def _close_commander(self, obs) -> None:
        cmd, self.cmd = self.cmd, None
        if cmd is None or not getattr(self, "_learn", False):
            return
        psi = obs[self.psi_idx]
        nxt = self.partition.lookup(psi)
        if self.cfg.commander.reward == "code":
            r = cmd["best"]
        else:  # paper: r_ext of the point of N(s) closest to the task goal
            r = -float(self.partition.distance_to(self.task_goal)[nxt])
        self.commander.update(cmd["start"], cmd["gbox"], cmd["target"], r, nxt, False)
        if self.past is not None:
            self.past.add(cmd["psi"], psi, self.task_goal, int(self.partition.uids[cmd["target"]]), cmd["best"])
            self.commander.replay(*self.past.sample(self.cfg.commander.replay, self.partition, self._goal_points,
                                                    self.cfg.commander.reward))
        self.commander.decay_epsilon()
        if cmd["n"] == self.k:
            j = cmd["target"]
            self.episode_rows.append(self.store.ptr)
            self.store.add(cmd["psi"], self.partition.lowers[j], self.partition.uppers[j], psi,
                           int(self.partition.uids[j]), cmd["start"])

    def end_episode(self, final_obs, learn: bool = True) -> dict:
        stats = {"ctrl_dist": float(np.mean(self.ctrl_dist)) if self.ctrl_dist else float("nan")}
        if self.use_tutor and self.tut is not None and self.tut["n"] == self.l:
            self._close_tutor(final_obs)
        if self.use_commander:
            t0 = time.perf_counter()
            self._close_commander(final_obs)
            self.timers["commander"] += time.perf_counter() - t0
            if learn:
                stats.update(self._refine())
        self.tut = self.cmd = None
        return stats

    # ----------------------------------------------------------------------------- refinement
    def _refine(self) -> dict:
        """Paper Algorithm 1 after an episode: F_k learns from the visited pairs with enough data
        and says which are stable; the stable pairs are analysed and refined. Returns this
        episode's counts of ready, stable, analysed pairs and splits."""
        t0 = time.perf_counter()
        p, fmc = self.partition, self.cfg.forward_model
        ready = []
        for i, j in dict.fromkeys(self.edges):  # visited, in order, without repeats
            rows = self.store.rows(i, int(p.uids[j]))
            if len(rows) >= fmc.min_pair_steps:
                ready.append((i, j, (int(p.uids[i]), int(p.uids[j])), self.store.recent(rows, fmc.max_samples_per_pair)))
        if not ready:
            return {"ready": 0, "stable": 0, "analysed": 0, "splits": 0}
        is_stable = self.fm.learn_round(self.store, [(i, key, rows) for i, _, key, rows in ready], self.episode_rows)
        stable = [(i, j) for (i, j, *_), ok in zip(ready, is_stable) if ok]
        t1 = time.perf_counter()
        self.timers["forward_model"] += t1 - t0
        results = refine(self.fm, p, self.commander, self.store, stable, self.cfg.refine,
                         goal_dim=self.spec.goal_dim) if stable else []
        self.timers["refine"] += time.perf_counter() - t1
        n_split = sum(bool(r.children) for r in results)
        self.refinements += n_split
        for r in results:
            self.refine_events.append({
                "step": self.total_steps, "start": r.start, "target": r.target, "verdict": r.verdict,
                "parts": r.verdicts, "children": r.children, "support": r.support, "note": r.note,
                "boxes": len(p)})
        return {"ready": len(ready), "stable": len(stable), "analysed": len(results), "splits": n_split}

    @contextmanager
    def decision_rules(self, cfg: Config):
        """Act under `cfg`'s Commander decision rules (an evaluation variant, `run.eval_variants`:
        config.EVAL_VARIANT_KEYS), then return to the agent's own. What was learned is shared:
        the Q-table, the partition, the analysis' verdicts and every network."""
        own = self.cfg, self.commander.cfg
        self.cfg, self.commander.cfg = cfg, cfg.commander
        try:
            yield self
        finally:
            self.cfg, self.commander.cfg = own

    # ----------------------------------------------------------------------------- state
    def partition_size(self) -> int:
        return len(self.partition) if self.use_commander else 0

    def state_dict(self) -> dict:
        s = {"controller": self.controller.td3.state_dict(), "total_steps": self.total_steps,
             "rng": self.rng.bit_generator.state, "timers": dict(self.timers), "refinements": self.refinements,
             "refine_events": list(self.refine_events)}
        if self.use_tutor:
            s["tutor"] = self.tutor.state_dict()
        if self.use_commander:
            s.update(partition=self.partition.state_dict(), commander=self.commander.state_dict(),
                     store=self.store.state_dict(), fm=self.fm.state_dict())
            if self.past is not None:
                s["past"] = self.past.state_dict()
        return s

    def load_state_dict(self, s: dict) -> None:
        self.controller.td3.load_state_dict(s["controller"])
        self.total_steps, self.refinements = s["total_steps"], s["refinements"]
        self.refine_events = list(s.get("refine_events", []))
        self.rng.bit_generator.state = s["rng"]
        self.timers.update(s["timers"])
        if self.use_tutor:
            self.tutor.load_state_dict(s["tutor"])
        if self.use_commander:
            self.partition = Partition.from_state_dict(s["partition"])
            self.commander.load_state_dict(s["commander"])
            self.store.load_state_dict(s["store"])
            self.fm.load_state_dict(s["fm"])
            if self.past is not None and "past" in s:
                self.past.load_state_dict(s["past"])
