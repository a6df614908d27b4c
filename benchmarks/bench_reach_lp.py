"""Benchmark of the LP domains, the exact MILP reference and branch and bound.

    python3 benchmarks/bench_reach_lp.py [--quick]

Prints a table and writes benchmarks/results/reach_lp.json:
1. tightness: mean output width of every domain relative to the exact (MILP) range, on random
   15-32-32-5 networks (STAR's forward-model size) and small random networks;
2. LP time per network and box (first call, which builds the DPP problems, and later calls);
3. branch and bound: time to decide inclusion problems with DeepPoly, splitting into up to
   1,024 leaves, on 15-32-32-5 and on random 5-(6x50)-5 networks (ACAS Xu size).
Random networks: weights N(0, 1/fan_in), biases N(0, 0.1^2), fixed seeds.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import reach  # noqa: E402

DOMAINS = ["interval", "zonotope", "deeppoly", "deeppoly+lp", "lp"]


def random_net(widths, seed):
    g = torch.Generator().manual_seed(seed)
    return reach.Network.from_layers(
        [(torch.randn(o, i, generator=g) / i**0.5, torch.randn(o, generator=g) * 0.1) for i, o in zip(widths[:-1], widths[1:])]
    )


def random_box(n, seed, radius):
    g = torch.Generator().manual_seed(seed + 7)
    c = torch.rand(n, generator=g, dtype=torch.float64) - 0.5
    return reach.Box(c - radius, c + radius)


def tightness(widths, radius, seeds):
    rows = {d: [] for d in DOMAINS}
    lp_first, lp_again, exact_t = [], [], []
    for s in seeds:
        net, box = random_net(widths, s), random_box(widths[0], s, radius)
        t = time.perf_counter()
        ex = reach.exact_bounds(net, box)
        exact_t.append(time.perf_counter() - t)
        w_ex = ex.width.clamp(min=1e-12)
        for d in DOMAINS:
            t = time.perf_counter()
            out = reach.bounds(net, box, d)
            dt = time.perf_counter() - t
            if d == "lp":
                lp_first.append(dt)
                t = time.perf_counter()
                reach.bounds(net, random_box(widths[0], s + 100, radius), "lp")
                lp_again.append(time.perf_counter() - t)
            rows[d].append(float((out.width / w_ex).mean()))
    return {
        "network": "-".join(map(str, widths)), "box_radius": radius, "networks": len(seeds),
        "width_over_exact": {d: statistics.mean(v) for d, v in rows.items()},
        "lp_seconds_first_call": statistics.median(lp_first),
        "lp_seconds_cached": statistics.median(lp_again),
        "exact_seconds": statistics.median(exact_t),
    }


def bab(widths, radius, seeds, max_leaves=1024, domain="deeppoly"):
    """Two inclusion problems per network: "decide", a target halfway between the sampled range
    and DeepPoly's bound of the whole box (holds; needs splitting, may exhaust 1,024 leaves), and
    "near", a target 5% outside the sampled range towards DeepPoly's bound (usually violated:
    the time to find and confirm a counterexample)."""
    out = []
    for s in seeds:
        net, box = random_net(widths, s), random_box(widths[0], s, radius)
        ref = reach.bounds(net, box, "deeppoly")
        y = net(box.sample(20000, generator=torch.Generator().manual_seed(s)))
        lo, hi = y.min(0).values, y.max(0).values
        # holds: halfway between the sampled range and DeepPoly's bound of the whole box
        holds_t = reach.Box(torch.minimum(lo, (lo + ref.lower) / 2), torch.maximum(hi, (hi + ref.upper) / 2))
        tight_t = reach.Box(lo + 0.05 * (ref.lower - lo), hi + 0.05 * (ref.upper - hi))
        for name, target in (("decide", holds_t), ("near", tight_t)):
            reach.check(net, box, target, domain=domain, max_leaves=8)  # warm-up (allocations)
            t = time.perf_counter()
            r = reach.check(net, box, target, domain=domain, max_leaves=max_leaves)
            dt = time.perf_counter() - t
            out.append({"network": "-".join(map(str, widths)), "seed": s, "problem": name, "verdict": r.verdict,
                        "leaves": len(r.leaves), "rounds": r.stats["rounds"], "seconds": dt})
    return out


def lp_timing(widths, radius, seeds):
    """LP tightening of one box, with many unstable neurons: first call (builds the problems) and
    a second box on the same network (Parameters re-set only)."""
    first, again, solves = [], [], []
    for s in seeds:
        net = random_net(widths, s)
        t = time.perf_counter()
        res = reach.get_domain("lp").run(net, random_box(widths[0], s, radius))
        first.append(time.perf_counter() - t)
        t = time.perf_counter()
        res = reach.get_domain("lp").run(net, random_box(widths[0], s + 50, radius))
        again.append(time.perf_counter() - t)
        solves.append(res.extra["lp"]["solves"])
    return {"network": "-".join(map(str, widths)), "box_radius": radius, "seconds_first_call": statistics.median(first),
            "seconds_cached": statistics.median(again), "lp_solves_per_box": statistics.mean(solves)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer networks")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (1: on a shared 2-core machine, 2 threads spin against other jobs)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    n = 2 if args.quick else 5
    results = {
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                    "python": platform.python_version(), "torch": torch.__version__},
        "tightness": [
            tightness([15, 32, 32, 5], 0.02, range(n)),
            tightness([4, 16, 16, 2], 0.3, range(n)),
            tightness([3, 10, 10, 10, 2], 0.5, range(n)),
        ],
        "lp_timing": [lp_timing([15, 32, 32, 5], r, range(n)) for r in (0.1, 0.3)],
        "bab": bab([15, 32, 32, 5], 0.2, range(n)) + bab([5] + [50] * 6 + [5], 0.25, range(max(1, n // 2))),
    }
    print(f"{'network':>16} {'radius':>6} " + " ".join(f"{d:>12}" for d in DOMAINS) + f" {'lp 1st s':>9} {'lp s':>7} {'milp s':>7}")
    for r in results["tightness"]:
        print(f"{r['network']:>16} {r['box_radius']:>6} " + " ".join(f"{r['width_over_exact'][d]:>12.3f}" for d in DOMAINS)
              + f" {r['lp_seconds_first_call']:>9.3f} {r['lp_seconds_cached']:>7.3f} {r['exact_seconds']:>7.2f}")
    print(f"\n{'LP timing':>16} {'radius':>6} {'1st call s':>10} {'cached s':>9} {'solves':>7}")
    for r in results["lp_timing"]:
        print(f"{r['network']:>16} {r['box_radius']:>6} {r['seconds_first_call']:>10.3f} {r['seconds_cached']:>9.3f} {r['lp_solves_per_box']:>7.1f}")
    print(f"\n{'network':>16} {'seed':>4} {'problem':>8} {'verdict':>8} {'leaves':>6} {'rounds':>6} {'seconds':>8}")
    for r in results["bab"]:
        print(f"{r['network']:>16} {r['seed']:>4} {r['problem']:>8} {r['verdict']:>8} {r['leaves']:>6} {r['rounds']:>6} {r['seconds']:>8.3f}")
    path = Path(__file__).resolve().parent / "results" / "reach_lp.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results, indent=1))
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
