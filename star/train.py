"""The training loop: `Trainer(cfg, out).learn()`; `Trainer.resume(out).learn()` continues.

The loop is the same for every algorithm (`star.algos.Agent`). Evaluation (on the evaluation
goal, no exploration) and checkpoints happen at episode boundaries, so a checkpoint holds no
half episode: resuming restores the agent, its buffers, every RNG (torch, numpy, the env's) and
the counters, and the run continues exactly as if it had not been interrupted.
"""
from __future__ import annotations

import numbers
import time
from collections import deque

import gymnasium as gym
from gymnasium.utils import seeding
import numpy as np
import torch

import envs  # noqa: F401  (registers the environments)
from .algos import make_agent
from .config import Config, ConfigError, parse_eval_variants
from .progress import Progress
from .run import RunDir, RunDirError

__all__ = ["Trainer", "evaluate", "read_checkpoint", "load_agent", "RunFinished", "RESUME_KEYS"]

# What a checkpoint (`Trainer.state_dict()`) must hold to be resumed.
CHECKPOINT_KEYS = frozenset({"agent", "step", "episode", "next_eval", "next_ckpt", "rows", "last_success", "wall",
                             "torch_rng", "obs", "ep_stats", "env_rng_before_reset"})
# Config keys `--resume` may change: they change how fast or how often the run saves, not what it
# computes (run.device: a run may move between a GPU and the CPU; every random draw is the CPU's
# on both, the float arithmetic of the products is not bit for bit the same). Every other key is
# the run's own (its seed, env, algorithm, hyperparameters).
RESUME_KEYS = frozenset({"run.steps", "run.threads", "run.checkpoint_every", "run.device"})


def read_checkpoint(run: RunDir, cfg: Config) -> dict:
    """The run's checkpoint, checked to be one of this run's (`cfg`'s env and algorithm) and
    complete, its counters whole numbers: RunDirError naming the file otherwise."""
    state = run.load_checkpoint()
    ck = run / "checkpoint.pt"
    missing = sorted(CHECKPOINT_KEYS - set(state)) if isinstance(state, dict) else ["all"]
    if missing:
        raise RunDirError(f"{ck}: not a complete checkpoint (missing {', '.join(missing)}); it cannot be read")
    made_by = (state.get("env_id", cfg.run.env_id), state.get("algo", cfg.run.algo))  # absent: older ones
    if made_by != (cfg.run.env_id, cfg.run.algo):
        raise RunDirError(f"{ck}: a checkpoint of {made_by[0]} / {made_by[1]}, but {run / 'config.json'} is a "
                          f"{cfg.run.env_id} / {cfg.run.algo} run; it cannot be read as this run's")
    for key in ("step", "episode", "next_eval", "next_ckpt"):
        v = state[key]
        if not isinstance(v, int) or isinstance(v, bool) or v < 0:
            raise RunDirError(f"{ck}: {key} is {str(v)[:40]!r}, expected a whole number >= 0 (a corrupt checkpoint)")
    if not isinstance(state["agent"], dict):
        raise RunDirError(f"{ck}: the agent's state is a {type(state['agent']).__name__}, expected a dict "
                          "(a corrupt checkpoint)")
    return state


def _kind(v) -> str | None:
    """What a checkpoint value is, as far as loading it can go wrong (None: anything fits)."""
    if v is None:
        return None
    if isinstance(v, (bool, np.bool_)):
        return "a boolean"
    if isinstance(v, numbers.Number):
        return "a number"
    if isinstance(v, (list, tuple, deque)):
        return "a list"
    for t, name in ((str, "a string"), (dict, "a dict"), (torch.Tensor, "a tensor"), (np.ndarray, "an array")):
        if isinstance(v, t):
            return name
    return type(v).__name__


def kind_mismatch(expected, got, where: str = "") -> str | None:
    """The first key path where `got` (a loaded checkpoint) holds another kind of value than
    `expected` (the state of a freshly built object) holds there, described; None if none.
    Keys of one only are not compared (older checkpoints lack some); lists are not entered
    (their lengths change over a run)."""
    stack = [(expected, got, where)]
    while stack:
        e, g, at = stack.pop()
        ke, kg = _kind(e), _kind(g)
        if ke is not None and kg is not None and ke != kg:
            return f"{at or 'the state'} is {kg}, expected {ke}"
        if isinstance(e, dict) and isinstance(g, dict):
            stack.extend((e[k], g[k], f"{at}.{k}" if at and isinstance(k, str) else
                          k if isinstance(k, str) else f"{at}[{k!r}]") for k in e if k in g)
    return None


def _load_checked(run: RunDir, target, state: dict, where: str = "") -> None:
    """target.load_state_dict(state), a mismatch (another config's sizes, a value of another
    kind than `target` saves there) reported as RunDirError naming the checkpoint."""
    ck = run / "checkpoint.pt"
    bad = kind_mismatch(target.state_dict(), state, where)
    if bad:
        raise RunDirError(f"{ck}: {bad} (a corrupt checkpoint)")
    try:
        target.load_state_dict(state)
    except (KeyError, IndexError, TypeError, ValueError, RuntimeError, AttributeError) as e:
        why = str(e).splitlines()[0][:160] if str(e) else type(e).__name__
        raise RunDirError(f"{ck}: does not fit the agent of {run / 'config.json'} ({why})") from None


def load_agent(run: RunDir, agent, state: dict) -> None:
    """agent.load_state_dict(state["agent"]), checked as `_load_checked` says."""
    _load_checked(run, agent, state["agent"], "agent")


class RunFinished(RunDirError):
    """The run is at or beyond the step budget asked for: nothing to train, nothing written."""

    def __init__(self, path, step: int, steps: int):
        self.step, self.steps = step, steps
        super().__init__(f"{path}: already at step {step} (budget {steps}): nothing to train; "
                         f"give --steps above {step} to continue it")


def evaluate(agent, env, episodes: int, seed: int, record: int = 0):
    """Success rate on the evaluation goal, and the Commander's goal sequences of the first
    `record` episodes: per decision the target ("goals") and the box holding psi(s) when it
    was chosen ("starts"). Uses no RNG of the agent (no exploration)."""
    successes, seqs, dists = [], [], []
    for e in range(episodes):
        obs, info = _eval_episode(agent, env, seed + e)
        successes.append(bool(info["success"]))
        dists.append(float(info["distance"]))
        if e < record:
            psi = obs[agent.psi_idx]
            # LESSON has no Commander and no start_sequence: its goals and starts are both empty
            seqs.append({"goals": list(map(int, agent.goal_sequence)),
                         "starts": list(map(int, getattr(agent, "start_sequence", []))),
                         "final_state_psi": psi.tolist(), "task_goal": np.asarray(info["goal"]).tolist(),
                         "success": bool(info["success"])})
    return float(np.mean(successes)), float(np.mean(dists)), seqs


def _eval_episode(agent, env, seed: int, watch=None):
    """One greedy episode on the evaluation goal, learning nothing; `watch(t, obs)` is called after
    each action is chosen (t the agent's step before it). Returns the final obs and info."""
    obs, info = env.reset(seed=seed, options={"goal_mode": "eval"})
    agent.reset(obs, info)
    done = False
    while not done:
        t = agent.t
        a = agent.act(obs, explore=False)
        if watch is not None:
            watch(t, obs)
        nxt, r, term, trunc, info = env.step(a)
        agent.observe(obs, a, r, nxt, info, learn=False)
        obs, done = nxt, term or trunc
    agent.end_episode(obs, learn=False)
    return obs, info


def trace_episode(agent, env, seed: int) -> tuple[list[dict], dict]:
    """One evaluation episode (the first of `evaluate`'s with this `seed`), read at each decision
    of the highest level that acts on a schedule: per Tutor window (STAR, HIRO, HRAC), per
    Commander decision (GARA), per high-level period (LESSON). A row: the step, psi(s), the box holding it and the
    Commander's target with the box sent to the levels below ("start", "target", "lower",
    "upper"; absent without a Commander), and the Controller's subgoal. Returns (rows, the last
    info: success and distance). Like `evaluate`, uses no RNG of the agent."""
    if getattr(agent, "use_tutor", False):
        period = agent.l
    elif getattr(agent, "use_commander", False):
        period = agent.k
    else:
        period = getattr(agent, "c", 1)  # LESSON's high level, whose subgoal is a latent point
    rows = []

    def watch(t, obs):
        if t % period:
            return
        row = {"step": t, "psi": np.asarray(obs[agent.psi_idx], float).tolist()}
        if getattr(agent, "cmd", None) is not None:
            row.update(start=int(agent.cmd["start"]), target=int(agent.cmd["target"]),
                       lower=agent.cmd["lo"].tolist(), upper=agent.cmd["hi"].tolist())
        if getattr(agent, "subgoal", None) is not None:
            row["subgoal"] = np.asarray(agent.subgoal, float).tolist()
        rows.append(row)

    _, info = _eval_episode(agent, env, seed, watch)
    return rows, {"success": bool(info["success"]), "distance": float(info["distance"]), "steps": agent.t}


class Trainer:
    def __init__(self, cfg: Config, out, progress: "bool | Progress" = True, tensorboard: bool = True):
        """Builds the agent and envs; writes nothing (`learn` writes, holding the run's lock).
        `out` is a path or a `RunDir` (the caller's, when it already holds the lock); `progress`
        turns the progress line on or off, or is the `Progress` to report to."""
        self.cfg, self.run = cfg, out if isinstance(out, RunDir) else RunDir(out)
        seed = cfg.run.seed
        if cfg.run.flush_denormal:
            # Adam's moments of units whose gradient is zero (dead ReLUs) decay geometrically into
            # subnormal floats, which x86 computes ~30x slower: unflushed, the fused Adam step
            # alone took 0.9 ms instead of 0.25 ms after a few thousand Ant Maze steps. Set before
            # torch starts its worker threads, which inherit the setting. reach's bounds stay
            # sound under flushing (reach/rounding.py counts one smallest normal per operation).
            torch.set_flush_denormal(True)
        torch.set_num_threads(cfg.run.threads)
        torch.manual_seed(seed)
        self.env = gym.make(cfg.run.env_id)
        self.eval_env = gym.make(cfg.run.env_id, goal_mode="eval")
        self.agent = make_agent(cfg.run.algo, cfg, self.env)
        # run.eval_variants: {name: the config its evaluations act under}; evaluation uses no RNG
        # and learns nothing, so the variants leave training exactly as it is without them
        self.variants = {name: cfg.override(over) for name, over in parse_eval_variants(cfg.run.eval_variants).items()}
        if self.variants and not getattr(self.agent, "use_commander", False):
            raise ConfigError(f"config key 'run.eval_variants': {cfg.run.algo} has no Commander, and a variant "
                              "changes only the Commander's decision rules")
        self.step = self.episode = 0
        self.next_eval, self.next_ckpt = cfg.run.eval_every, cfg.run.checkpoint_every
        self.rows: list[dict] = []
        self.last_success = float("nan")
        self.wall = 0.0   # training seconds before the current `learn` call (or this process: resume)
        self._t0 = None   # when the current `learn` call started
        # The env's RNG as the current episode's reset found it: reset(seed) seeds it exactly as
        # gymnasium's seeding.np_random(seed) does, then draws the start state and task goal.
        self.env_rng_before_reset = seeding.np_random(seed)[0].bit_generator.state
        self.episode_start = 0  # the step at which the current episode began
        self.obs, info = self.env.reset(seed=seed)
        self.agent.reset(self.obs, info)
        self.progress = progress if isinstance(progress, Progress) else Progress(cfg.run.steps, progress)
        self.tensorboard, self.tb = tensorboard, None  # opened by learn: it writes RUN/tb
        self.ep_stats: list[float] = []
        self.refined = {"analysed_pairs": 0, "splits": 0}  # cumulative, from end_episode's stats

    # ----------------------------------------------------------------------------- resume
    @classmethod
    def resume(cls, out, progress: "bool | Progress" = True, steps: int | None = None, overrides: dict | None = None) -> "Trainer":
        """The run in `out` at its last checkpoint, to continue to `steps` (default: its own
        budget) with `overrides` (keys of RESUME_KEYS only) applied. RunDirError if the
        checkpoint is not one of this run's, RunFinished if it is at or beyond `steps` already."""
        run = out if isinstance(out, RunDir) else RunDir(out)
        cfg = run.read_config()
        state = read_checkpoint(run, cfg)
        bad = sorted(set(overrides or {}) - RESUME_KEYS)
        if bad:
            raise ConfigError(f"{', '.join(bad)} cannot change on --resume (only {', '.join(sorted(RESUME_KEYS))} "
                             "can: the rest would make the resumed run a different one)")
        over = dict(overrides or {})
        if steps is not None:
            over["run.steps"] = steps
        cfg = cfg.override(over)
        if state["step"] >= cfg.run.steps:
            raise RunFinished(run.path, state["step"], cfg.run.steps)
        tr = cls(cfg, run, progress)
        _load_checked(run, tr, state)
        return tr

    def state_dict(self) -> dict:
        """Everything `load_state_dict` needs to continue exactly as this trainer would, taken at
        an episode start (where `learn` checkpoints, and where it stops when the budget ends on
        an episode boundary): the env is restored by replaying its reset, so a state taken inside
        an episode is refused by `load_state_dict`. Tensors are this trainer's own, not copies
        (as torch's state_dict): save or load it before training on. The torch RNG saved is the
        process's global one, which every Trainer seeds when built: take the state first."""
        return {"env_id": self.cfg.run.env_id, "algo": self.cfg.run.algo,
                "agent": self.agent.state_dict(), "step": self.step, "episode": self.episode,
                "next_eval": self.next_eval, "next_ckpt": self.next_ckpt, "rows": list(self.rows),
                "last_success": self.last_success, "wall": self._wall(),
                "env_rng": self.env.unwrapped.np_random.bit_generator.state, "torch_rng": torch.get_rng_state(),
                "obs": self.obs, "task_goal": self.agent.task_goal, "ep_stats": list(self.ep_stats),
                "refined": dict(self.refined), "env_rng_before_reset": self.env_rng_before_reset,
                "episode_start": self.episode_start}

    def load_state_dict(self, s: dict) -> None:
        if s.get("episode_start", s["step"]) != s["step"]:  # absent in older checkpoints: always at a start
            raise ValueError(f"a state taken inside an episode (step {s['step']}, the episode began at step "
                             f"{s['episode_start']}) cannot be restored exactly; take it at an episode start "
                             "(a budget that is a multiple of the episode length) or resume from the checkpoint")
        self.agent.load_state_dict(s["agent"])
        self.step, self.episode = s["step"], s["episode"]
        self.next_eval, self.next_ckpt, self.rows = s["next_eval"], s["next_ckpt"], s["rows"]
        self.last_success, self.wall = s["last_success"], s["wall"]
        torch.set_rng_state(s["torch_rng"])
        # Put the env back at the checkpointed episode start: restore its RNG as it was before
        # that reset and reset again, which redraws the same start state and task goal.
        self.env_rng_before_reset, self.episode_start = s["env_rng_before_reset"], s["step"]
        self.env.unwrapped.np_random.bit_generator.state = s["env_rng_before_reset"]
        self.obs, info = self.env.reset()
        if not np.allclose(self.obs, s["obs"]):
            raise RuntimeError("resume: the env did not reproduce the checkpointed episode start")
        self.agent.reset(self.obs, info)
        self.ep_stats = s["ep_stats"]
        self.refined = dict(s.get("refined", self.refined))  # absent in older checkpoints

    # ----------------------------------------------------------------------------- loop
    def learn(self) -> "Trainer":
        """Train to cfg.run.steps, holding RUN/.lock throughout (RunLockedError if another
        process writes the run)."""
        with self.run.lock():
            try:
                return self._learn()
            finally:
                self.wall, self._t0 = self._wall(), None
                if self.tb is not None:
                    self.tb.close()
                    self.tb = None

    def _learn(self) -> "Trainer":
        cfg, env, agent = self.cfg, self.env, self.agent
        self.run.write_config(cfg)
        if self.tensorboard and self.tb is None:
            self.tb = _tensorboard(self.run.path)
        self._t0 = time.perf_counter()
        while self.step < cfg.run.steps:
            a = agent.act(self.obs, explore=True)
            nxt, r, term, trunc, info = env.step(a)
            agent.observe(self.obs, a, r, nxt, info)
            self.obs = nxt
            self.step += 1
            if term or trunc:
                stats = agent.end_episode(nxt, learn=True)
                self.ep_stats.append(stats["ctrl_dist"])
                self.refined["analysed_pairs"] += stats.get("analysed", 0)
                self.refined["splits"] += stats.get("splits", 0)
                self.episode += 1
                if self.step >= self.next_eval or self.step >= cfg.run.steps:
                    self._evaluate()
                    self.next_eval += cfg.run.eval_every
                self.env_rng_before_reset = env.unwrapped.np_random.bit_generator.state
                self.episode_start = self.step
                self.obs, info = env.reset()
                agent.reset(self.obs, info)
                if self.step >= self.next_ckpt or self.step >= cfg.run.steps:
                    self.next_ckpt += cfg.run.checkpoint_every
                    self.run.save_checkpoint(self.state_dict())
            self.progress(self.step, self.last_success, agent.partition_size())
        if not self.rows or self.rows[-1]["step"] != self.step:
            # The budget ended inside an episode: its evaluation and artefacts are still written
            # (log.csv, partition, F_k: what `verify` and `star plot` read). The checkpoint stays
            # at the last episode start, the only point a run resumes from exactly.
            self._evaluate()
        self.progress(self.step, self.last_success, agent.partition_size(), force=True)
        self.progress.close()
        return self

    def _wall(self) -> float:
        """Training seconds so far: before this `learn` call, and in it."""
        return self.wall + (time.perf_counter() - self._t0 if self._t0 is not None else 0.0)

    def _evaluate(self) -> None:
        cfg, agent = self.cfg, self.agent
        t0 = time.perf_counter()
        succ, dist, seqs = evaluate(agent, self.eval_env, cfg.run.eval_episodes, seed=10_000 + cfg.run.seed,
                                    record=cfg.run.goal_sequence_episodes)
        self.last_success = succ
        wall = self._wall()
        tm = agent.timers
        row = {"step": self.step, "episode": self.episode, "wall_s": round(wall, 2), "success": succ,
               "eval_distance": dist, "ctrl_dist": float(np.mean(self.ep_stats[-10:])) if self.ep_stats else float("nan"),
               "boxes": agent.partition_size(), "epsilon": getattr(getattr(agent, "commander", None), "epsilon", float("nan")),
               "refine_s": tm["refine"], "forward_model_s": tm["forward_model"], "commander_s": tm["commander"],
               "eval_s": time.perf_counter() - t0, **self.refined}
        variant_seqs = {}
        for name, vcfg in self.variants.items():  # the same episodes (seeds), other decision rules
            with agent.decision_rules(vcfg):
                vs, vd, variant_seqs[name] = evaluate(agent, self.eval_env, cfg.run.eval_episodes,
                                                      seed=10_000 + cfg.run.seed, record=cfg.run.goal_sequence_episodes)
            row[f"success_{name}"], row[f"eval_distance_{name}"] = vs, vd
        self.rows.append(row)
        self.run.write_log(self.rows)
        self.run.save_artifacts(agent, seqs, self.step, variant_seqs)
        if self.tb is not None:
            for k, v in row.items():
                if k != "step":
                    self.tb.add_scalar(k, v, self.step)
            self.tb.flush()


def _tensorboard(path):
    """A SummaryWriter if the `tensorboard` package is importable, else None (CSV only)."""
    try:
        import tensorboard  # noqa: F401
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(path / "tb"))
