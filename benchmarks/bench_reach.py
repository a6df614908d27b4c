"""Throughput and tightness of reach's domains, sound mode.

    python3 benchmarks/bench_reach.py [--quick] [--threads N] [--cpu-time] [--json benchmarks/results/reach.json]
                                      [--domains deeppoly,interval] [--networks 15-32-32-5] [--dtypes float32]
                                      [--batches 1,1024]

For a 15-32-32-5 network (STAR's forward model size) and a 5-(6x50)-5 network (ACAS Xu size),
at batch 1 and 4096 (1024 for the ACAS size too), float32 and float64: boxes/s (median of
repeated calls after a warm-up; with --cpu-time the best process CPU time instead, steadier on a
shared machine) and the mean output width. "deeppoly/backsub" is DeepPoly
without per-layer concretisation (CROWN's bound), the reference for width; "alpha-crown" is DeepPoly with the output bounds' slopes optimised
per box (20 Adam steps); "interval/compiled"
is `Interval(compile=True)` (the same bounds through torch.compile; its compilation happens in
the warm-up call, outside the timing); "interval/native" is `Interval(native=True)` (the same
formulas in reach's C++ kernel, reach/native; built at the first call, outside the timing), and
"deeppoly/native" is `DeepPoly(native=True)`.
Prints a table and writes JSON.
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
from reach import Box, get_domain, native  # noqa: E402
from reach.testing import random_network  # noqa: E402

NETWORKS = {"15-32-32-5": [15, 32, 32, 5], "5-(6x50)-5": [5, 50, 50, 50, 50, 50, 50, 5]}
DOMAINS = [
    ("interval", {}),
    ("interval/compiled", {"compile": True}),  # the same bounds through torch.compile (its warm-up call compiles)
    ("interval/native", {"native": True}),  # the same formulas in reach's C++ kernel (built before the timing)
    ("zonotope", {}),
    ("deeppoly", {}),
    ("deeppoly/native", {"native": True}),  # the same bounds in reach's C++ kernel
    ("deeppoly/backsub", {"concretize_every_layer": False}),
    ("alpha-crown", {}),  # DeepPoly's output layer with slopes chosen by 20 Adam steps per box and bound
]


def boxes(n_in: int, batch: int, half_width: float, seed: int = 0) -> Box:
    g = torch.Generator().manual_seed(seed)
    c = torch.randn(batch, n_in, generator=g, dtype=torch.float64)
    return Box(c - half_width, c + half_width)


def time_call(fn, min_time: float, min_reps: int = 5, cpu_time: bool = False, sync=None) -> float:
    """Median wall-clock seconds per call or, with `cpu_time`, the least process CPU time.
    `sync`, if given, runs after each call and is timed with it (torch.cuda.synchronize: a GPU
    call returns before its kernels finish)."""
    clock = time.process_time if cpu_time else time.perf_counter
    sync = sync or (lambda: None)
    fn()  # warm-up (allocations, caches)
    sync()
    times = []
    start = time.perf_counter()
    while len(times) < min_reps or time.perf_counter() - start < min_time:
        t0 = clock()
        fn()
        sync()
        times.append(clock() - t0)
    return min(times) if cpu_time else statistics.median(times)


def subset(arg: str | None, choices: list[str], flag: str) -> list[str]:
    """The comma-separated names of `arg` (all `choices` if None), each checked against them."""
    if arg is None:
        return choices
    picked = [a.strip() for a in arg.split(",") if a.strip()]
    bad = [a for a in picked if a not in choices]
    if bad:
        raise SystemExit(f"{flag}: unknown {', '.join(bad)}; choose from {', '.join(choices)}")
    return picked


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter timing loops")
    ap.add_argument("--json", default="benchmarks/results/reach.json")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    ap.add_argument("--cpu-time", action="store_true", help="best process CPU time, not median wall clock "
                    "(for loaded machines; with --threads 1 it is the single-core cost)")
    ap.add_argument("--domains", default=None, help=f"comma-separated subset of {', '.join(d for d, _ in DOMAINS)}")
    ap.add_argument("--networks", default=None, help=f"comma-separated subset of {', '.join(NETWORKS)}")
    ap.add_argument("--dtypes", default="float32,float64", help="comma-separated subset of float32,float64")
    ap.add_argument("--batches", default=None, help="comma-separated batch sizes to keep (default: all: 1, 1024, 4096)")
    args = ap.parse_args(argv)
    domains = subset(args.domains, [d for d, _ in DOMAINS], "--domains")
    networks = subset(args.networks, list(NETWORKS), "--networks")
    dtypes = [getattr(torch, d) for d in subset(args.dtypes, ["float32", "float64"], "--dtypes")]
    if args.threads:
        torch.set_num_threads(args.threads)
    min_time = 0.3 if args.quick else 1.5
    load_start = os.getloadavg()
    rows = []
    for net_name, widths in NETWORKS.items():
        if net_name not in networks:
            continue
        net = random_network(widths, seed=0)
        batches = [1, 1024, 4096] if widths[0] == 5 else [1, 4096]
        if args.batches:
            batches = [b for b in batches if str(b) in args.batches.split(",")]
        half = 0.05 if widths[0] == 5 else 0.1
        for batch in batches:
            box = boxes(widths[0], batch, half)
            for dtype in dtypes:
                for name, opts in DOMAINS:
                    if name not in domains:
                        continue
                    dom = get_domain(name.split("/")[0], sound=True, dtype=dtype, **opts)
                    t = time_call(lambda: dom.run(net, box), min_time, cpu_time=args.cpu_time)
                    out = dom.run(net, box).output
                    rows.append({
                        "network": net_name, "domain": name, "batch": batch,
                        "dtype": str(dtype).removeprefix("torch."),
                        "seconds_per_call": t, "boxes_per_s": batch / t, "ms_per_call": 1e3 * t,
                        "mean_width": float((out.upper - out.lower).mean()),
                    })
                    r = rows[-1]
                    print(f"{net_name:>11} {name:>17} {r['dtype']:>7} B={batch:<5} "
                          f"{r['boxes_per_s']:>12,.0f} boxes/s {r['ms_per_call']:>9.3f} ms  width {r['mean_width']:.4g}",
                          flush=True)
    meta = {
        "machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
        "torch": torch.__version__, "threads": torch.get_num_threads(), "sound": True,
        "timing": "best process CPU time" if args.cpu_time else "median wall clock",
        "box half-widths": {"15-32-32-5": 0.1, "5-(6x50)-5": 0.05},
        "load average (1, 5, 15 min) at start and end": [list(load_start), list(os.getloadavg())],
    }
    if any(d.endswith("/native") for d in domains):  # where the kernel cannot be built the rows are the torch code's
        meta["native"] = native.unavailable() or "reach's C++ kernel ran"
        if native.unavailable():
            print(f"native: {native.unavailable()}; the /native rows are the torch code's")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(args.json).with_suffix(".tmp")
    tmp.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    os.replace(tmp, args.json)
    print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
