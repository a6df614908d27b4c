"""`star train | eval | plot | demo`: see `star --help` and docs/star.md.

Bad input is one line on stderr: exit 2 for bad arguments or values, 3 for bad or missing files.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

DEMO_STEPS = 30_000


class _Fail(Exception):
    def __init__(self, msg: str, code: int):
        super().__init__(msg)
        self.code = code


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="star", description="STAR (ICLR 2024) and its baselines on the envs package.")
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train", help="train an agent; writes a run directory")
    t.add_argument("--env", default="AntMaze-v0")
    t.add_argument("--algo", default="star", choices=["star", "gara", "hiro", "hrac", "lesson"])
    t.add_argument("--domain", default=None, help="reach domain of the refinement (interval, zonotope, deeppoly, ...)")
    t.add_argument("--steps", default=None, help="env steps (5e6 is fine)")
    t.add_argument("--seed", type=int, default=None)
    t.add_argument("--out", default=None, help="run directory (default runs/ENV-ALGO-sSEED)")
    t.add_argument("--config", default=None, help="JSON or TOML file of config overrides")
    t.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override, e.g. commander.lr=0.02")
    t.add_argument("--resume", default=None, metavar="DIR", help="continue the run in DIR from its checkpoint")
    t.add_argument("--no-progress", action="store_true")
    e = sub.add_parser("eval", help="success rate of a saved run on the evaluation goal")
    e.add_argument("run")
    e.add_argument("--episodes", type=int, default=10)
    pl = sub.add_parser("plot", help="learning curves over seeds, and Figure 3 (partition and visits)")
    pl.add_argument("runs", nargs="+")
    pl.add_argument("--out", default=None, help="output folder (default: the first run)")
    d = sub.add_parser("demo", help=f"a short STAR run on PointMaze-v0 ({DEMO_STEPS} steps), then its plots")
    d.add_argument("--out", default="runs/demo")
    d.add_argument("--steps", default=str(DEMO_STEPS), help=f"env steps of the run (default {DEMO_STEPS})")
    return p


def _flag(flag: str, key: str, value):
    """The value of a flag that sets one config key, checked by that key's rule."""
    from .config import ConfigError, read_value
    try:
        return read_value(key, value)
    except ConfigError as e:
        raise _Fail(f"{flag}: {e}", 2) from None


def _steps(s) -> int:
    return _flag("--steps", "run.steps", s)


def _build_config(a):
    import envs
    from .config import Config, ConfigError, ConfigFileError
    if a.env not in envs.ENV_IDS:
        raise _Fail(f"--env: unknown environment {a.env!r}; choose one of {', '.join(envs.ENV_IDS)}", 2)
    try:
        cfg = Config.from_file(a.config, env_id=a.env, algo=a.algo) if a.config else Config.for_env(a.env, a.algo)
    except ConfigFileError as e:  # unreadable or unparsable: a bad file
        raise _Fail(str(e), 3) from None
    except ConfigError as e:  # a bad key or value in it
        raise _Fail(f"{a.config}: {e}" if a.config else str(e), 2) from None
    over = {}
    for kv in a.set:
        if "=" not in kv:
            raise _Fail(f"--set: {kv!r} is not KEY=VALUE", 2)
        k, v = kv.split("=", 1)
        over[k.strip()] = v.strip()
    if a.domain is not None:
        over["refine.domain"] = _flag("--domain", "refine.domain", a.domain)
    if a.steps is not None:
        over["run.steps"] = _steps(a.steps)
    if a.seed is not None:
        over["run.seed"] = a.seed
    try:
        return cfg.override(over)
    except ConfigError as e:
        raise _Fail(str(e), 2) from None


def cmd_train(a) -> int:
    from .run import RunDirError
    from .train import Trainer
    if a.resume:
        try:
            tr = Trainer.resume(a.resume, progress=not a.no_progress,
                                steps=_steps(a.steps) if a.steps is not None else None)
        except RunDirError as e:
            raise _Fail(str(e), 3) from None
    else:
        cfg = _build_config(a)
        out = a.out or f"runs/{cfg.run.env_id}-{cfg.run.algo}-s{cfg.run.seed}"
        if (Path(out) / "checkpoint.pt").exists():
            raise _Fail(f"--out: {out} already holds a run; use --resume {out} or another --out", 2)
        tr = Trainer(cfg, out, progress=not a.no_progress)
    tr.learn()
    last = tr.rows[-1] if tr.rows else {}
    print(f"{tr.run.path}: {tr.step} steps, last eval success {last.get('success', float('nan')):.2f}, "
          f"{last.get('boxes', 0)} boxes")
    return 0


def cmd_eval(a) -> int:
    import gymnasium as gym
    import envs  # noqa: F401
    from .algos import make_agent
    from .run import RunDir, RunDirError
    from .train import evaluate
    run = RunDir(a.run)
    try:
        cfg = run.read_config()
        state = run.load_checkpoint()
    except RunDirError as e:
        raise _Fail(str(e), 3) from None
    env = gym.make(cfg.run.env_id, goal_mode="eval")
    agent = make_agent(cfg.run.algo, cfg, env)
    agent.load_state_dict(state["agent"])
    succ, dist, _ = evaluate(agent, env, a.episodes, seed=20_000 + cfg.run.seed)
    print(json.dumps({"run": str(run.path), "env": cfg.run.env_id, "algo": cfg.run.algo, "step": state["step"],
                      "episodes": a.episodes, "success": succ, "mean_final_distance": round(dist, 3)}))
    return 0


def cmd_plot(a) -> int:
    from .plot import plot_runs
    from .run import RunDirError
    try:
        files = plot_runs(a.runs, a.out)
    except RunDirError as e:
        raise _Fail(str(e), 3) from None
    for f in files:
        print(f)
    return 0


def cmd_demo(a) -> int:
    ns = argparse.Namespace(env="PointMaze-v0", algo="star", domain=None, steps=a.steps, seed=0, out=a.out,
                            config=None, set=[], resume=None, no_progress=False)
    if (Path(a.out) / "checkpoint.pt").exists():
        raise _Fail(f"--out: {a.out} already holds a run; remove it or pick another --out", 2)
    cmd_train(ns)
    return cmd_plot(argparse.Namespace(runs=[a.out], out=None))


def main(argv=None) -> int:
    a = _parser().parse_args(argv)
    try:
        return {"train": cmd_train, "eval": cmd_eval, "plot": cmd_plot, "demo": cmd_demo}[a.cmd](a)
    except _Fail as e:
        print(f"star {a.cmd}: error: {e}", file=sys.stderr)
        return e.code
    except KeyboardInterrupt:
        print(f"\nstar {a.cmd}: interrupted; the last checkpoint is kept (continue with --resume)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
