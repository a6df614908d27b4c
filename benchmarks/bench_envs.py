"""Env throughput: steps per second, single process, random actions; and the maze figure.

    python3 benchmarks/bench_envs.py                 # table + benchmarks/results/envs.json
    python3 benchmarks/bench_envs.py --figure docs/figures/mazes.png

Random actions are drawn in advance (one array per run) so that the figure measures the env,
not `action_space.sample()`. Single envs are made with `gymnasium.make` (TimeLimit and the
order/passive checkers included); episodes reset when truncated.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import gymnasium as gym  # noqa: E402

import envs  # noqa: E402

TARGETS = {"AntMaze-v0": 2_500, "PointMaze-v0": 50_000, "PointMaze-v0 x1024": 1_000_000}


def bench_single(env_id: str, steps: int) -> float:
    env = gym.make(env_id)
    env.reset(seed=0)
    low, high = env.action_space.low, env.action_space.high
    actions = np.random.default_rng(0).uniform(low, high, (steps, *low.shape)).astype(np.float32)
    start = time.perf_counter()
    for a in actions:
        if env.step(a)[3]:
            env.reset()
    return steps / (time.perf_counter() - start)


def bench_vector(env_id: str, num_envs: int, steps: int) -> float:
    vec = envs.make_point_vec(env_id, num_envs, seed=0)
    vec.reset()
    shape = vec.action_space.shape
    actions = np.random.default_rng(0).uniform(-1, 1, (16, *shape))
    start = time.perf_counter()
    for t in range(steps):
        vec.step(actions[t % 16])
    return steps * num_envs / (time.perf_counter() - start)


def write_maze_figure(path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(11, 4.4), constrained_layout=True)
    for ax, env_id, title in zip(axes, envs.ANT_IDS, ("Ant Maze", "Ant Fall", "Ant Maze Cam")):
        envs.draw_maze(ax, env_id, legend=True)
        ax.set_title(f"{title} ({env_id} / {env_id.replace('Ant', 'Point')})", fontsize=9)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    print(f"wrote {path} ({path.stat().st_size // 1024} KiB)")


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ant-steps", type=int, default=5_000)
    parser.add_argument("--point-steps", type=int, default=50_000)
    parser.add_argument("--vec-steps", type=int, default=500)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "envs.json")
    parser.add_argument("--figure", type=Path, help="write the maze layout figure here and exit")
    args = parser.parse_args()
    if args.figure:
        write_maze_figure(args.figure)
        return

    rows = []
    for env_id in envs.ENV_IDS:
        steps = args.ant_steps if env_id.startswith("Ant") else args.point_steps
        rows.append((env_id, 1, bench_single(env_id, steps)))
    for env_id in envs.POINT_IDS:
        for n in (64, 1024):
            rows.append((f"{env_id} x{n}", n, bench_vector(env_id, n, args.vec_steps)))

    print(f"{'env':<26}{'envs':>6}{'env-steps/s':>14}{'target':>12}")
    for name, n, rate in rows:
        target = TARGETS.get(name)
        mark = "" if target is None else f"{target:>10,}{' ok' if rate >= target else ' MISS'}"
        print(f"{name:<26}{n:>6}{rate:>14,.0f}  {mark}")
    result = {
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "cpus": os.cpu_count(), "processor": platform.processor()},
        "command": " ".join(["python3", *sys.argv]),
        "steps_per_second": {name: round(rate) for name, _, rate in rows},
        "targets": TARGETS,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
