"""Env steps/s of STAR, GARA, HIRO and HRAC on AntMaze-v0 with the paper's network sizes, and
where the time goes (refinement, Commander, forward model; a cProfile of STAR).

    python3 benchmarks/bench_star_throughput.py --steps 20000 [--algos star,hiro] [--threads 2] [--out DIR] [--tag T]

Each algorithm runs in this process one after the other (`--threads` torch threads, default 1), evaluation off, with
the paper's per-env config. The machine is shared: figures are noisy, so CPU seconds of this
process are reported beside wall time (steps per CPU-second is what a quiet core would give).
"""
from __future__ import annotations

import argparse
import cProfile
import io
import os
import json
import pstats
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from star.config import Config  # noqa: E402
from star.train import Trainer  # noqa: E402
from reach.files import atomic_write_text  # noqa: E402


def run(algo: str, env: str, steps: int, profile: bool, threads: int = 1):
    cfg = Config.for_env(env, algo).override({"run.steps": steps, "run.eval_every": 10**9,
                                              "run.checkpoint_every": 10**9, "run.threads": threads})
    with tempfile.TemporaryDirectory() as d:
        tr = Trainer(cfg, d, progress=False)
        prof = cProfile.Profile() if profile else None
        t0, c0 = time.perf_counter(), time.process_time()
        if prof:
            prof.enable()
        tr.learn()
        if prof:
            prof.disable()
        wall = time.perf_counter() - t0
        cpu = time.process_time() - c0
    tm = tr.agent.timers
    out = {"algo": algo, "env": env, "steps": steps, "threads": threads, "wall_s": round(wall, 1), "steps_per_s": round(steps / wall, 1),
           "cpu_s": round(cpu, 1), "steps_per_cpu_s": round(steps / cpu, 1),
           "load_avg_1min": round(os.getloadavg()[0], 2),
           **{f"{k}_share": round(v / wall, 4) for k, v in tm.items()}, "boxes": tr.agent.partition_size()}
    if prof:
        s = io.StringIO()
        pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(14)
        out["profile"] = s.getvalue()
    return out


def table(rows) -> str:
    head = "| algo | steps | threads | wall s | env steps/s | CPU s | Commander share | refinement share |"
    lines = [head, "|" + "---|" * 8]
    for r in rows:
        cmd = f"{100 * r['commander_share']:.2f} %" if r["algo"] in ("star", "gara") else "-"
        ref = f"{100 * r['refine_share']:.2f} %" if r["algo"] in ("star", "gara") else "-"
        lines.append(f"| {r['algo']} | {r['steps']} | {r['threads']} | {r['wall_s']} | {r['steps_per_s']} | "
                     f"{r['cpu_s']} | {cmd} | {ref} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument("--env", default="AntMaze-v0")
    ap.add_argument("--algos", default="star,gara,hiro,hrac")
    ap.add_argument("--profile", action="store_true", help="cProfile the STAR run")
    ap.add_argument("--out", default="benchmarks/results", help="a directory (the JSON's name says env and tag)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--tag", default="")
    a = ap.parse_args()
    out = Path(a.out)
    if out.suffix == ".json" or out.is_file():
        ap.error(f"--out is a directory, got the file name {a.out!r}; name the file with --tag")
    res = []
    for algo in a.algos.split(","):
        r = run(algo, a.env, a.steps, a.profile and algo == "star", a.threads)
        res.append(r)
        print(json.dumps({k: v for k, v in r.items() if k != "profile"}), flush=True)
        if "profile" in r:
            print(r["profile"], flush=True)
    print(table(res))
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"throughput_{a.env}{a.tag}.json"
    atomic_write_text(path, json.dumps(res, indent=1))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
