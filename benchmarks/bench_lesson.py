"""LESSON's figures, in the form of the others': throughput on AntMaze-v0 and learning curves on
the point twins.

    # env steps/s, LESSON beside baselines run in the same process (same machine load):
    python3 benchmarks/bench_lesson.py throughput --steps 3000 --algos lesson,hiro
    # learning curves: the runs come from the shared script, with the same seeds and budget ...
    python3 benchmarks/star_learning.py --envs PointMaze-v0,PointMazeCam-v0 --algos lesson \
        --seeds 0,1,2 --steps 30000 --workers 2 --out runs/learning
    # ... and this summarises every run directory there (any algorithm) into one JSON, named
    # after the folder (runs/learning -> lesson_learning.json):
    python3 benchmarks/bench_lesson.py learning --runs runs/learning
    # what phi became (position or clock) in saved runs:
    python3 benchmarks/bench_lesson.py phi runs/learning/PointMaze-v0-lesson-s*

Throughput measures as `bench_star_throughput.run` does (the paper's per-env config, evaluation
and checkpoints off, 1 torch thread, `Trainer.learn`), so its figures compare with
`throughput_AntMaze-v0.json` (CPU seconds of this process beside wall time: steps per
CPU-second is what a quiet core would give on this shared machine), plus LESSON's time shares (phi, low SAC, high SAC). By default it
sets `lesson.phi_warmup=0` so that a short measurement is LESSON's steady state (phi updated
every step) rather than its warm-up; `--set KEY=VALUE` adds overrides (to every algorithm).
Results go to benchmarks/results/lesson_*.json.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from star.config import Config  # noqa: E402
from star.train import Trainer  # noqa: E402


def run(algo: str, env: str, steps: int, overrides: dict) -> dict:
    cfg = Config.for_env(env, algo).override({"run.steps": steps, "run.eval_every": 10**9,
                                              "run.checkpoint_every": 10**9, **overrides})
    with tempfile.TemporaryDirectory() as d:
        tr = Trainer(cfg, d, progress=False, tensorboard=False)
        t0, c0 = time.perf_counter(), time.process_time()
        tr.learn()
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"algo": algo, "env": env, "steps": steps, "wall_s": round(wall, 1), "steps_per_s": round(steps / wall, 1),
            "cpu_s": round(cpu, 1), "steps_per_cpu_s": round(steps / cpu, 1),
            "load_avg_1min": round(os.getloadavg()[0], 2),
            **{f"{k}_share": round(v / wall, 4) for k, v in tr.agent.timers.items()},
            "overrides": overrides}


def machine() -> dict:
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {"cpus": os.cpu_count(), "processor": platform.processor() or platform.machine(),
            "python": platform.python_version(), "loadavg_at_end": [round(v, 2) for v in load] if load else None}


def cmd_throughput(a) -> None:
    res = []
    for algo in a.algos.split(","):
        over = {"lesson.phi_warmup": 0} if algo == "lesson" else {}
        over.update(kv.split("=", 1) for kv in a.set)
        r = run(algo, a.env, a.steps, over)
        res.append(r)
        print(json.dumps(r), flush=True)
    out = Path(a.out) / f"lesson_throughput_{a.env}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"command": " ".join(sys.argv), "machine": machine(), "results": res}, indent=1))
    print(out)


def cmd_learning(a) -> None:
    root = Path(a.runs)
    groups = defaultdict(dict)  # (env, algo) -> seed -> rows
    for d in sorted(root.glob("*")):
        log, cfgf = d / "log.csv", d / "config.json"
        if not (log.exists() and cfgf.exists()):
            continue
        run_cfg = json.loads(cfgf.read_text())["config"]["run"]
        rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(open(log))]
        groups[(run_cfg["env_id"], run_cfg["algo"])][run_cfg["seed"]] = rows
    if not groups:
        raise SystemExit(f"bench_lesson learning: no run directories with log.csv under {root}")
    summary = []
    for (env, algo), seeds in sorted(groups.items()):
        steps = sorted(set.intersection(*(set(r["step"] for r in rows) for rows in seeds.values())))
        by = {s: {int(r["step"]): r for r in rows} for s, rows in seeds.items()}
        summary.append({
            "env": env, "algo": algo, "seeds": sorted(seeds), "steps": [int(s) for s in steps],
            "success_mean": [round(sum(by[s][int(t)]["success"] for s in seeds) / len(seeds), 3) for t in steps],
            "success_per_seed": {str(s): [by[s][int(t)]["success"] for t in steps] for s in seeds},
            "eval_distance_mean": [round(sum(by[s][int(t)]["eval_distance"] for s in seeds) / len(seeds), 2)
                                   for t in steps],
            "wall_s_per_seed": {str(s): rows[-1]["wall_s"] for s, rows in seeds.items()}})
        print(json.dumps({k: summary[-1][k] for k in ("env", "algo", "seeds", "steps", "success_mean",
                                                        "eval_distance_mean")}))
    out = Path(a.out) / f"lesson_{root.resolve().name}.json"  # runs/learning -> lesson_learning.json
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"command": " ".join(sys.argv), "machine": machine(), "runs": str(root),
                               "curves": summary}, indent=1))
    print(out)


def _r2(z, f) -> float:
    """The share of z's variance explained by an affine function of f."""
    import numpy as np
    a = np.c_[f, np.ones(len(f))]
    coef, *_ = np.linalg.lstsq(a, z, rcond=None)
    return float(1 - (z - a @ coef).var(0).sum() / z.var(0).sum())


def cmd_phi(a) -> None:
    """What phi became in saved LESSON runs: how much of it the position (x, y, quadratic) and the
    time feature (the observation's last dim) explain, over the states in phi's ring."""
    import gymnasium as gym
    import numpy as np
    import torch

    import envs  # noqa: F401
    from star.algos import make_agent
    from star.run import RunDir
    rows = []
    for p in a.runs:
        run = RunDir(p)
        cfg, state = run.read_config(), run.load_checkpoint()
        if cfg.run.algo != "lesson":
            continue
        agent = make_agent("lesson", cfg, gym.make(cfg.run.env_id))
        agent.load_state_dict(state["agent"])
        x = agent.rep.store.obs[: agent.rep.store.size]
        with torch.no_grad():
            z = agent.rep.encode(x).numpy()
        x = x.numpy()
        xy = x[:, :2]
        rows.append({"run": str(p), "env": cfg.run.env_id, "seed": cfg.run.seed, "phi_input": cfg.lesson.phi_input,
                     "step": state["step"], "phi_loss": round(agent.rep.loss, 4),
                     "r2_xy_quadratic": round(_r2(z, np.c_[xy, xy**2, xy[:, :1] * xy[:, 1:]]), 3),
                     "r2_time": round(_r2(z, x[:, -1:]), 3)})
        print(json.dumps(rows[-1]), flush=True)
    out = Path(a.out) / "lesson_phi.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"command": " ".join(sys.argv), "runs": rows}, indent=1))
    print(out)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("throughput")
    t.add_argument("--steps", type=int, default=3000)
    t.add_argument("--env", default="AntMaze-v0")
    t.add_argument("--algos", default="lesson,hiro")
    t.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    t.add_argument("--out", default=str(HERE / "results"))
    lr = sub.add_parser("learning")
    lr.add_argument("--runs", default="runs/learning",
                    help="folder of run directories; the JSON is named after it: runs/X -> lesson_X.json")
    lr.add_argument("--out", default=str(HERE / "results"))
    ph = sub.add_parser("phi", help="what phi learned in saved runs (position vs time feature)")
    ph.add_argument("runs", nargs="+")
    ph.add_argument("--out", default=str(HERE / "results"))
    a = ap.parse_args()
    {"throughput": cmd_throughput, "learning": cmd_learning, "phi": cmd_phi}[a.cmd](a)


if __name__ == "__main__":
    main()
