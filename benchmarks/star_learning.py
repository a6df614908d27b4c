"""Learning curves on the point twins: STAR, GARA and HIRO, several seeds, success on the
evaluation goal against env steps; then `star plot` over the runs.

    python3 benchmarks/star_learning.py --envs PointMaze-v0,PointMazeCam-v0 --algos star,gara,hiro \
        --seeds 0,1,2 --steps 30000 --workers 2 --out runs/learning [--set KEY=VALUE ...]

Runs that already finished (a log.csv reaching --steps) are skipped, so it can be rerun to
fill in what did not fit. Each run is `python3 -m star train ...` in a subprocess.
"""
from __future__ import annotations

import argparse
import csv
import itertools
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def done(out: Path, steps: int) -> bool:
    log = out / "log.csv"
    if not log.exists():
        return False
    rows = list(csv.DictReader(open(log)))
    return bool(rows) and float(rows[-1]["step"]) >= steps


def one(env, algo, seed, steps, root: Path, sets=()):
    out = root / f"{env}-{algo}-s{seed}"
    if done(out, steps):
        return out, 0.0, "skipped"
    cmd = [sys.executable, "-m", "star", "train", "--env", env, "--algo", algo, "--seed", str(seed),
           "--steps", str(steps), "--no-progress"]
    for kv in sets:
        cmd += ["--set", kv]
    cmd += ["--resume", str(out)] if (out / "checkpoint.pt").exists() else ["--out", str(out)]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    return out, time.perf_counter() - t0, (p.stdout.strip() or p.stderr.strip()[-300:])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--envs", default="PointMaze-v0,PointMazeCam-v0")
    ap.add_argument("--algos", default="star,gara,hiro")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--steps", type=int, default=30_000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="runs/learning")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override passed to every run (repeatable), e.g. commander.step_size=visits")
    a = ap.parse_args()
    root = Path(a.out)
    jobs = list(itertools.product(a.envs.split(","), a.algos.split(","), [int(s) for s in a.seeds.split(",")]))
    with ThreadPoolExecutor(a.workers) as ex:
        for out, wall, msg in ex.map(lambda j: one(*j, a.steps, root, a.set), jobs):
            print(f"{out}  {wall:7.1f}s  {msg}", flush=True)
    for env in a.envs.split(","):
        runs = [str(p) for p in sorted(root.glob(f"{env}-*")) if (p / "log.csv").exists()]
        if runs:
            subprocess.run([sys.executable, "-m", "star", "plot", *runs, "--out", str(root / env)], cwd=ROOT)


if __name__ == "__main__":
    main()
