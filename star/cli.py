"""`star train | eval | plot | demo | sweep | report`: see `star --help` and docs/star.md.

Bad input is one line on stderr: exit 2 for bad arguments or values, 3 for bad or missing files
(a sweep's spec included) or a run directory in a state that forbids the command (another
writer holds it, `--out` is not empty and not a run to start, a checkpoint that is not this
run's) or a device this machine does not have (`--device cuda` without CUDA); 1 when some runs
of a sweep failed (the others finished, the report covers them); 130 when interrupted (Ctrl-C or
SIGTERM: the lock is released, the last checkpoint kept).
"""
from __future__ import annotations

import argparse
import contextlib
import json
import sys
import threading
from pathlib import Path

DEMO_STEPS = 40_000


class _Fail(Exception):
    def __init__(self, msg: str, code: int):
        super().__init__(msg)
        self.code = code


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="star", description="STAR (ICLR 2024) and its baselines on the envs package.")
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train", help="train an agent; writes a run directory")
    t.add_argument("--env", default=None, help="default AntMaze-v0")
    t.add_argument("--algo", default=None, choices=["star", "gara", "hiro", "hrac", "lesson"], help="default star")
    t.add_argument("--domain", default=None, help="reach domain of the refinement (interval, zonotope, deeppoly, ...)")
    t.add_argument("--steps", default=None, help="env steps (5e6 is fine)")
    t.add_argument("--seed", type=int, default=None)
    t.add_argument("--out", default=None, help="run directory (default runs/ENV-ALGO-sSEED)")
    t.add_argument("--config", default=None, help="JSON or TOML file of config overrides")
    t.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override, e.g. commander.lr=0.02")
    t.add_argument("--resume", default=None, metavar="DIR", help="continue the run in DIR from its checkpoint")
    t.add_argument("--device", default=None, help="cpu (default), cuda or cuda:N: the networks and updates "
                   "(run.device); with --resume, where the run continues")
    t.add_argument("--no-progress", action="store_true")
    e = sub.add_parser("eval", help="success rate of a saved run on the evaluation goal")
    e.add_argument("run")
    e.add_argument("--episodes", type=int, default=10)
    e.add_argument("--device", default="cpu", help="cpu (default, whatever device trained the run), cuda or cuda:N")
    e.add_argument("--rule", action="append", default=[], metavar="KEY=VALUE",
                   help="evaluate under another Commander decision rule (what run.eval_variants may set), "
                        "e.g. commander.retry=avoid; repeatable")
    e.add_argument("--trace", action="store_true",
                   help="also print the first episode, one line per Tutor (or Commander) decision: "
                        "psi, the box it is in, the target and the subgoal")
    pl = sub.add_parser("plot", help="learning curves over seeds, and Figure 3 (partition and visits)")
    pl.add_argument("runs", nargs="+")
    pl.add_argument("--out", default=None, help="output folder (default: the first run)")
    pl.add_argument("--variant", default=None, metavar="NAME",
                    help="plot the success of evaluation variant NAME (run.eval_variants) instead of the run's own")
    d = sub.add_parser("demo", help=f"a short STAR run on PointMaze-v0 ({DEMO_STEPS} steps), then its plots")
    d.add_argument("--out", default="runs/demo")
    d.add_argument("--steps", default=str(DEMO_STEPS), help=f"env steps of the run (default {DEMO_STEPS})")
    sw = sub.add_parser("sweep", help="a grid of runs (envs x algos x seeds) from a TOML spec, on Ray; then its report")
    sw.add_argument("spec", help="the sweep's TOML file (docs/star.md, \"Sweeps\")")
    sw.add_argument("--out", required=True, help="the sweep's folder: a run directory per run, sweep.json, the report")
    sw.add_argument("--address", default=None,
                    help="join this running Ray cluster (e.g. auto, or HOST:6379) instead of starting a local Ray")
    sw.add_argument("--cpus", type=float, default=None, help="CPUs of the embedded local Ray (default: all)")
    sw.add_argument("--no-progress", action="store_true", help="no live table (finished and failed runs still print)")
    r = sub.add_parser("report", help="results table and Figure 2 learning curves of a folder of runs")
    r.add_argument("dir", help="a sweep's --out, or any folder whose subfolders are star runs")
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


def _usable_device(name: str) -> None:
    """Refuse a device this machine lacks (cuda without CUDA, cuda:N past its GPUs), from
    --device, --set, --config or a resumed run's config alike: exit 3, before anything is
    written. A misspelt one is the config rule's to refuse (exit 2), not this check's."""
    from .config import ConfigError, read_value
    from .device import DeviceError, torch_device
    try:
        read_value("run.device", name)
    except ConfigError:
        return
    try:
        torch_device(name)
    except DeviceError as e:
        raise _Fail(str(e), 3) from None


def _build_config(a):
    import envs
    from .config import Config, ConfigError, ConfigFileError
    a.env, a.algo = a.env or "AntMaze-v0", a.algo or "star"
    if a.env not in envs.ENV_IDS:
        raise _Fail(f"--env: unknown environment {a.env!r}; choose one of {', '.join(envs.ENV_IDS)}", 2)
    try:
        cfg = Config.from_file(a.config, env_id=a.env, algo=a.algo) if a.config else Config.for_env(a.env, a.algo)
    except ConfigFileError as e:  # unreadable or unparsable: a bad file
        raise _Fail(str(e), 3) from None
    except ConfigError as e:  # a bad key or value in it
        raise _Fail(f"{a.config}: {e}" if a.config else str(e), 2) from None
    over = _sets(a.set)
    if a.domain is not None:
        over["refine.domain"] = _flag("--domain", "refine.domain", a.domain)
    if a.steps is not None:
        over["run.steps"] = _steps(a.steps)
    if a.seed is not None:
        over["run.seed"] = a.seed
    if getattr(a, "device", None) is not None:
        over["run.device"] = _flag("--device", "run.device", a.device)
    try:
        cfg = cfg.override(over)
    except ConfigError as e:
        raise _Fail(str(e), 2) from None
    _usable_device(cfg.run.device)
    return cfg


def _sets(pairs: list[str]) -> dict[str, str]:
    from .config import ConfigError, parse_assignments
    try:
        return parse_assignments(pairs)
    except ConfigError as e:
        raise _Fail(f"--set: {e}", 2) from None


def _check_out(run) -> None:
    """Refuse an --out that is not empty or new: never write into someone's files, and never
    start a second run over one of ours (RunDir.kind says what is there)."""
    st, out = run.standing(), run.path
    if st.kind == "file":
        raise _Fail(f"--out: {out} is a file, not a directory; give a new or empty directory", 3)
    if st.kind == "foreign":
        raise _Fail(f"--out: {out} is not empty and is not a star run (no config.json written by star); "
                    "give a new or empty directory", 3)
    if st.kind == "run":
        step, budget = st.step, st.budget
        if not st.checkpoint:
            raise _Fail(f"--out: {out} holds a star run that stopped before its first checkpoint (nothing to "
                        "resume); remove it yourself or give another --out", 3)
        if st.finished:
            raise _Fail(f"--out: {out} holds a finished run ({step} steps); continue it with --resume {out} "
                        "--steps N, or give another --out", 3)
        raise _Fail(f"--out: {out} holds an unfinished run (step {step if step is not None else '?'} of "
                    f"{budget if budget is not None else '?'}); continue it with --resume {out}", 3)


def _resume(a, run):
    """Trainer.resume with what the flags may change; flags that would make it another run
    (--env, --algo, --seed, --domain, --config) are refused unless they repeat the run's value."""
    from .config import ConfigError
    from .run import RunDirError
    from .train import Trainer
    try:
        cfg = run.read_config()
    except RunDirError as e:
        raise _Fail(str(e), 3) from None
    own = {"--env": (a.env, cfg.run.env_id), "--algo": (a.algo, cfg.run.algo), "--seed": (a.seed, cfg.run.seed),
           "--domain": (a.domain, cfg.refine.domain)}
    for flag, (given, kept) in own.items():
        if given is not None and given != kept:
            raise _Fail(f"--resume: {flag} {given} differs from the run's {kept!r}: a resumed run keeps its env, "
                        "algo, seed and domain (start a new run with --out for another)", 2)
    if a.config:
        raise _Fail(f"--resume: --config {a.config} is not applied to a resumed run (its config.json is); "
                    "start a new run with --out for another config", 2)
    over = _sets(a.set)
    if a.device is not None:
        over["run.device"] = _flag("--device", "run.device", a.device)
    _usable_device(str(over.get("run.device", cfg.run.device)))
    try:
        return Trainer.resume(run, progress=not a.no_progress, steps=_steps(a.steps) if a.steps is not None else None,
                              overrides=over)
    except ConfigError as e:
        raise _Fail(f"--set: {e}" if a.set else str(e), 2) from None


def _train(a, run, cfg=None) -> int:
    """Train (or resume) into `run`, which the caller holds locked; `cfg` for a new run."""
    from .train import RunFinished, Trainer
    if a.resume:
        try:
            tr = _resume(a, run)
        except RunFinished as e:
            if a.steps is not None and e.steps < e.step:
                raise _Fail(str(e), 2) from None
            print(f"star train: {e}", file=sys.stderr)  # a finished run, resumed again: nothing to do
            return 0
    else:
        _check_out(run)
        tr = Trainer(cfg if cfg is not None else _build_config(a), run, progress=not a.no_progress)
    tr.learn()
    last = tr.rows[-1] if tr.rows else {}
    print(f"{tr.run.path}: {tr.step} steps, last eval success {last.get('success', float('nan')):.2f}, "
          f"{last.get('boxes', 0)} boxes")
    return 0


def _locked(out, fn) -> int:
    """fn(run) with RUN/.lock held: one writer per run directory. A file or someone else's
    directory is refused before the lock would be written into it."""
    from .run import RunDir, RunDirError
    run = RunDir(out)
    if run.kind() in ("file", "foreign"):
        _check_out(run)
    try:
        with run.lock():
            return fn(run)
    except RunDirError as e:
        raise _Fail(str(e), 3) from None


def cmd_train(a) -> int:
    if a.resume:
        if a.out is not None and Path(a.out) != Path(a.resume):
            raise _Fail(f"--out {a.out} with --resume {a.resume}: a resumed run stays in its directory", 2)
        from .run import RunDir
        if a.steps is not None:
            _steps(a.steps)  # a bad value fails before the run is read
        _sets(a.set)
        if RunDir(a.resume).kind() != "run":
            raise _Fail(f"--resume: {a.resume}: not a star run directory (no config.json written by star)", 3)
        return _locked(a.resume, lambda run: _train(a, run))
    cfg = _build_config(a)  # a bad value fails before anything is created
    if a.out is None:
        a.out = f"runs/{cfg.run.env_id}-{cfg.run.algo}-s{cfg.run.seed}"
    return _locked(a.out, lambda run: _train(a, run, cfg))


def cmd_eval(a) -> int:
    import gymnasium as gym
    import envs  # noqa: F401
    from .algos import make_agent
    from .run import RunDir, RunDirError
    from .train import evaluate, load_agent, read_checkpoint, trace_episode
    if a.episodes < 1:
        raise _Fail(f"--episodes: expected a whole number >= 1, got {a.episodes}", 2)
    device = _flag("--device", "run.device", a.device)
    _usable_device(device)
    run = RunDir(a.run)
    try:
        cfg = run.read_config()
        cfg = cfg.override({"run.device": device})  # where this evaluation runs, not where the run trained
        state = read_checkpoint(run, cfg)
        env = gym.make(cfg.run.env_id, goal_mode="eval")
        agent = make_agent(cfg.run.algo, cfg, env)
        load_agent(run, agent, state)
    except RunDirError as e:
        raise _Fail(str(e), 3) from None
    rules, over = _rules(a.rule, cfg, agent)
    with agent.decision_rules(rules) if rules is not None else contextlib.nullcontext():
        if a.trace:
            rows, last = trace_episode(agent, env, seed=20_000 + cfg.run.seed)
            _print_trace(rows, last)
        succ, dist, _ = evaluate(agent, env, a.episodes, seed=20_000 + cfg.run.seed)
    print(json.dumps({"run": str(run.path), "env": cfg.run.env_id, "algo": cfg.run.algo, "step": state["step"],
                      "episodes": a.episodes, "success": succ, "mean_final_distance": round(dist, 3),
                      **({"rules": over} if over else {})}))
    return 0


def _rules(assignments: list[str], cfg, agent):
    """The config to act under for `star eval --rule KEY=VALUE ...` (Commander decision rules
    only, config.EVAL_VARIANT_KEYS), or None without any, and the rules as {key: value}."""
    from .config import EVAL_VARIANT_KEYS, ConfigError, parse_assignments
    if not assignments:
        return None, {}
    try:
        over = parse_assignments(assignments)
        bad = [k for k in over if k not in EVAL_VARIANT_KEYS]
        if bad:
            raise ConfigError(f"{bad[0]!r} is not a Commander decision rule; --rule takes {', '.join(EVAL_VARIANT_KEYS)}")
        if not getattr(agent, "use_commander", False):
            raise ConfigError(f"{cfg.run.algo} has no Commander to apply a decision rule to")
        return cfg.override(over), over
    except ConfigError as e:
        raise _Fail(f"--rule: {e}", 2) from None


def _print_trace(rows: list[dict], last: dict) -> None:
    """The traced episode as aligned text: step, psi, start box -> target [lower, upper], subgoal."""
    def vec(v):
        return "(" + ", ".join(f"{x:.2f}" for x in v) + ")"
    for r in rows:
        line = f"{r['step']:>5}  psi {vec(r['psi'])}"
        if "target" in r:
            line += f"  G_{r['start']} -> G_{r['target']} [{vec(r['lower'])}, {vec(r['upper'])}]"
        if "subgoal" in r:
            line += f"  subgoal {vec(r['subgoal'])}"
        print(line)
    print(f"end of the traced episode: step {last['steps']}, success {last['success']}, "
          f"distance {last['distance']:.2f}")


def cmd_plot(a) -> int:
    from .plot import plot_runs
    from .run import RunDirError
    try:
        files = plot_runs(a.runs, a.out, variant=a.variant)
    except RunDirError as e:
        raise _Fail(str(e), 3) from None
    for f in files:
        print(f)
    return 0


def cmd_demo(a) -> int:
    ns = argparse.Namespace(env="PointMaze-v0", algo="star", domain=None, steps=a.steps, seed=0, out=a.out,
                            config=None, set=[], resume=None, no_progress=False)

    cfg = _build_config(ns)

    def train_and_plot(run) -> int:
        _train(ns, run, cfg)
        return cmd_plot(argparse.Namespace(runs=[a.out], out=None, variant=None))
    return _locked(a.out, train_and_plot)


def cmd_sweep(a) -> int:
    from .run import RunDirError
    from .sweep import SpecError, SweepError, SweepSpec, run_sweep
    if a.cpus is not None and not a.cpus > 0:
        raise _Fail(f"--cpus: expected a number > 0, got {a.cpus:g}", 2)
    try:
        spec = SweepSpec.from_file(a.spec)
        outcomes, text = run_sweep(spec, a.out, address=a.address, cpus=a.cpus, progress=not a.no_progress)
    except (SpecError, SweepError, RunDirError) as e:
        raise _Fail(str(e), 3) from None
    print(text, end="")
    bad = sorted(n for n, o in outcomes.items() if o["status"] in ("failed", "refused"))
    if bad:
        print(f"star sweep: {len(bad)} of {len(outcomes)} runs failed or were refused ({', '.join(bad)}); "
              f"see above and {Path(a.out) / 'sweep.json'}", file=sys.stderr)
        return 1
    return 0


def cmd_report(a) -> int:
    from .report import write_report
    from .run import RunDirError
    try:
        text, files = write_report(a.dir)
    except RunDirError as e:
        raise _Fail(str(e), 3) from None
    print(text, end="")
    print("wrote " + ", ".join(str(f) for f in files), file=sys.stderr)
    return 0


def _terminated(signum, frame):
    raise KeyboardInterrupt  # SIGTERM unwinds like Ctrl-C: locks released, atomic writes finished or undone


def main(argv=None) -> int:
    import signal
    a = _parser().parse_args(argv)
    main_thread = threading.current_thread() is threading.main_thread()
    before = signal.signal(signal.SIGTERM, _terminated) if main_thread else None
    try:
        code = {"train": cmd_train, "eval": cmd_eval, "plot": cmd_plot, "demo": cmd_demo, "sweep": cmd_sweep,
                "report": cmd_report}[a.cmd](a)
        sys.stdout.flush()  # here, not at exit, so that a reader gone away is caught below
        return code
    except BrokenPipeError:
        from reach.files import stdout_closed
        return stdout_closed()
    except _Fail as e:
        print(f"star {a.cmd}: error: {e}", file=sys.stderr)
        return e.code
    except KeyboardInterrupt:
        how = "rerun the same star sweep" if a.cmd == "sweep" else "--resume"
        print(f"\nstar {a.cmd}: interrupted; the last checkpoint is kept (continue with {how})", file=sys.stderr)
        return 130
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, before)


if __name__ == "__main__":
    sys.exit(main())
