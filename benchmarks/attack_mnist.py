"""A strong signed-gradient attack on mnist_fc instances, apart from `verify`: is an undecided
instance likely sat? Per instance, the smallest property margin found (<= 0 is a counterexample,
kept only when onnxruntime confirms it on the ONNX file), beside the margin at the box centre.

    python3 benchmarks/attack_mnist.py [--budget 20] [--restarts 256] [--steps 100] [--threads 1]
                                       [--out JSON] 256x6/prop_5_0.05 [256x4/prop_7_0.05 ...]

Each instance's first input box and its property, from $VNNCOMP2022_DIR/mnist_fc (default
../shared/data/vnncomp2022/mnist_fc), as `verify vnnlib` reads them. For each polytope of the
unsafe set (mnist_fc: one row y_true - y_j <= 0 per other class j), `--restarts` starting points
(a quarter of them box vertices, the rest uniform) descend that polytope's own margin by `--steps`
projected signed-gradient steps, the step shrinking from a tenth of the box's width; all
polytopes at once, in float32, repeated with new starts until `--budget` seconds have passed.
A far stronger search than the one `reach.check` runs between its rounds, which is budgeted to
never dominate proving. Prints a table and writes JSON (default
benchmarks/results/attack_mnist.json) with the commit.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import reach  # noqa: E402
from bench_vnncomp import start_mnist, write_results  # noqa: E402
from reach.vnnlib import read_vnnlib  # noqa: E402
from verify.decide import load_model, recheck_counterexample  # noqa: E402


def attack(model, box, polys, budget: float, restarts: int, steps: int, seed: int = 0) -> dict:
    """The smallest margin found over `budget` seconds, and a confirmed counterexample if any."""
    prop = reach.LinearProperty(polys)
    f = model.net.to_torch(torch.float32)
    C = prop.C.float()
    lo, hi = box.lower.float(), box.upper.float()
    w, J, n = hi - lo, len(prop.A), lo.numel()
    rows = torch.arange(J)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        centre = float(prop.margins(f(((lo + hi) / 2).unsqueeze(0)) @ C.t()).min())
    best, rounds, t0 = float("inf"), 0, time.perf_counter()
    while time.perf_counter() - t0 < budget:
        x = lo + torch.rand(J, restarts, n, generator=gen) * w
        corners = max(1, restarts // 4)
        x[:, :corners] = torch.where(torch.rand(J, corners, n, generator=gen) < 0.5, lo, hi)
        for step in range(steps):
            x.requires_grad_(True)
            own = prop.margins(f(x) @ C.t())[rows, :, rows]  # (J, restarts): polytope j's margin for its starts
            (g,) = torch.autograd.grad(own.sum(), x)
            with torch.no_grad():
                x = torch.minimum(torch.maximum(x - (0.1 * (1 - step / steps) + 0.005) * w * g.sign(), lo), hi)
                m = prop.margins(f(x) @ C.t()).min(dim=-1).values
            best = min(best, float(m.min()))
            for j, r in torch.nonzero(m <= 0)[:8].tolist():
                ok = recheck_counterexample(model.session, model.input_shape, x[j, r].double().numpy(), box, polys)
                if ok is not None:
                    return {"centre_margin": centre, "best_margin": float(m[j, r]), "sat": True, "rounds": rounds + 1,
                            "seconds": round(time.perf_counter() - t0, 2)}
        rounds += 1
    return {"centre_margin": centre, "best_margin": best, "sat": False, "rounds": rounds,
            "seconds": round(time.perf_counter() - t0, 2)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("instances", nargs="+", help="MODEL/PROPERTY, e.g. 256x6/prop_5_0.05")
    ap.add_argument("--budget", type=float, default=20.0, help="seconds per instance (default 20)")
    ap.add_argument("--restarts", type=int, default=256, help="starting points per polytope and round (default 256)")
    ap.add_argument("--steps", type=int, default=100, help="descent steps per round (default 100)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", help="JSON (default benchmarks/results/attack_mnist.json)")
    args = ap.parse_args(argv)
    if args.budget <= 0 or args.restarts < 1 or args.steps < 1 or args.threads < 1:
        print("attack_mnist: --budget must be > 0 and --restarts, --steps, --threads >= 1", file=sys.stderr)
        return 2
    started = start_mnist(args.instances, args.threads)
    if started is None:
        return 2
    (data, code_version, load0), rows = started, []
    print(f"{'instance':<22} {'centre':>8} {'best':>8} {'sat':>5} {'rounds':>6} {'seconds':>8}")
    for inst in args.instances:
        model_name, prop = inst.split("/")
        model = load_model(data / "onnx" / f"mnist-net_{model_name}.onnx.gz")
        box, polys = read_vnnlib(data / "vnnlib" / f"{prop}.vnnlib.gz").cases[0]
        r = {"model": model_name, "property": prop, **attack(model, box, polys, args.budget, args.restarts, args.steps)}
        rows.append(r)
        print(f"{inst:<22} {r['centre_margin']:>8.4f} {r['best_margin']:>8.4f} {str(r['sat']):>5} {r['rounds']:>6} "
              f"{r['seconds']:>8.1f}", flush=True)
    out = Path(args.out or ROOT / "benchmarks" / "results" / "attack_mnist.json")
    write_results(out, "attack_mnist.py", argv, load0, args.threads,
                  {"commit": code_version, "budget": args.budget, "restarts": args.restarts, "steps": args.steps,
                   "torch_threads": args.threads, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
