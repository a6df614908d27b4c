"""Cost of one pairwise refinement (`star.refine.analyse_pair`, one `reach.split_by_ratio` call)
on a (32, 32) forward model trained briefly on synthetic k-step data of PointMaze-v0's psi box,
per domain; and that cost against one 500-step Ant Maze episode of training.

    python3 benchmarks/bench_star_refine.py [--repeats 20] [--episode-cpu-s 5.9]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

import envs  # noqa: E402
from star.config import ForwardModelConfig, RefineConfig  # noqa: E402
from star.forward_model import ForwardModel  # noqa: E402
from star.partition import Partition  # noqa: E402
from star.refine import analyse_pair  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--episode-cpu-s", type=float, default=5.9, help="CPU seconds of one training episode (500 steps)")
    a = ap.parse_args()
    torch.set_num_threads(1)
    spec = envs.oracle("PointMaze-v0")
    p = Partition.from_oracle(spec)
    fm = ForwardModel(spec.low, spec.high, ForwardModelConfig(epochs=20))
    rng = np.random.default_rng(0)
    psi = rng.uniform(spec.low, spec.high, (2000, 2))
    j = rng.integers(len(p), size=2000)
    tgt = np.concatenate([p.lowers[j], p.uppers[j]], 1)
    nxt = np.clip(psi + 0.6 * (p.centers()[j] - psi) + rng.normal(0, 1, psi.shape), spec.low, spec.high)
    fm.train(np.concatenate([psi, tgt], 1), nxt)
    out = []
    for domain in ("interval", "zonotope", "deeppoly"):
        times, leaves = [], []
        for r in range(a.repeats):
            i, jj = r % len(p), (r + 1) % len(p)
            c0 = time.process_time()
            res = analyse_pair(fm, p, i, jj, RefineConfig(domain=domain))
            times.append(time.process_time() - c0)
            leaves.append(len(res.verdicts))
        ms = 1e3 * float(np.median(times))
        row = {"domain": domain, "median_ms_per_pair": round(ms, 2), "mean_leaves": float(np.mean(leaves)),
               "share_of_episode_if_17_pairs": round(17 * ms / 1e3 / a.episode_cpu_s, 4)}
        out.append(row)
        print(json.dumps(row), flush=True)
    Path("benchmarks/results").mkdir(parents=True, exist_ok=True)
    Path("benchmarks/results/refine_cost.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
