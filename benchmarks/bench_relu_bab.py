"""ReLU branch and bound (`reach.check(split="relu")`) on mnist_fc instances, as shipped and with
each of its bound improvements switched off: subdomains created, seconds, verdict and the share
of the search tree closed (`stats["closed"]`), per instance, variant and domain.

    python3 benchmarks/bench_relu_bab.py [--timeout 100] [--threads 1] [--out JSON]
                                         [--variants shipped,no inherit] [--instances 256x4/prop_8_0.03]
                                         [--domains deeppoly,deeppoly-native]

Each instance's first input box and its property, from $VNNCOMP2022_DIR/mnist_fc (default
../shared/data/vnncomp2022/mnist_fc), as `verify vnnlib` reads them; the search alone, without
verify's time split between a proving and a falsifying run. Variants (keyword arguments of
`reach.check`): "shipped" (the defaults), "no hidden" (optimise_hidden=0), "cold"
(warm_start=False), "no inherit" (inherit_bounds=False: children do not start from their
parent's hidden-layer bounds) and "plain" (optimise=20, optimise_hidden=0, warm_start=False,
inherit_bounds=False: the search as it was before c975c1d, except that its choices now run in
float32), "deeppoly scores" (scores="deeppoly": BaBSR's scores from DeepPoly's chain alone, not
plus the optimised bound's over its unproved rows, the default), "hidden 60" (optimise_hidden=60: three times the Adam steps
of the hidden layers' bounds) and "beta hidden" (beta_hidden=10, beta_every=5: every fifth level, each open
subdomain's own hidden bounds with its split multipliers, reach.relu_bab.tighten_subdomains). Domains: those ReLU splitting takes (reach.bab.RELU_DOMAINS; default deeppoly-native,
verify's default: its split-constrained bounds and branching scores in the C++ kernel).
Prints a table and writes JSON (default benchmarks/results/relu_bab.json) with the commit.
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
from reach.bab import RELU_DOMAINS  # noqa: E402
from reach.onnx import load_onnx  # noqa: E402
from reach.vnnlib import read_vnnlib  # noqa: E402

INSTANCES = [("256x4", "prop_8_0.03"), ("256x4", "prop_11_0.05"), ("256x4", "prop_6_0.05"), ("256x4", "prop_0_0.05")]
VARIANTS = {"shipped": {}, "no hidden": {"optimise_hidden": 0}, "cold": {"warm_start": False},
            "no inherit": {"inherit_bounds": False},
            "plain": {"optimise": 20, "optimise_hidden": 0, "warm_start": False, "inherit_bounds": False},
            "deeppoly scores": {"scores": "deeppoly"}, "hidden 60": {"optimise_hidden": 60},
            "optimise 20": {"optimise": 20}, "optimise 10": {"optimise": 10},
            "optimise 80": {"optimise": 80}, "optimise 160": {"optimise": 160},
            "beta hidden": {"beta_hidden": 10, "beta_every": 5},
            "float32": {"dtype": torch.float32}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--timeout", type=float, default=100.0, help="seconds per search (default 100)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--out", help="JSON (default benchmarks/results/relu_bab.json)")
    ap.add_argument("--variants", help=f"comma-separated subset of: {', '.join(VARIANTS)} (default: all)")
    ap.add_argument("--instances", help="comma-separated MODEL/PROPERTY, any of mnist_fc's (e.g. 256x6/prop_1_0.03; "
                                        f"default: {', '.join(m + '/' + p for m, p in INSTANCES)})")
    ap.add_argument("--domains", default="deeppoly-native",
                    help=f"comma-separated subset of: {', '.join(RELU_DOMAINS)} (default deeppoly-native)")
    args = ap.parse_args(argv)
    variants = list(VARIANTS) if args.variants is None else [v.strip() for v in args.variants.split(",")]
    names = [m + "/" + p for m, p in INSTANCES]
    instances = names if args.instances is None else [i.strip() for i in args.instances.split(",")]
    domains = [d.strip() for d in args.domains.split(",")]
    bad = [v for v in variants if v not in VARIANTS] + [d for d in domains if d not in RELU_DOMAINS]
    if bad:
        print(f"unknown variant or domain: {', '.join(bad)}", file=sys.stderr)
        return 2
    if args.timeout <= 0 or args.threads < 1:
        print(f"--timeout must be > 0 and --threads >= 1, got {args.timeout} and {args.threads}", file=sys.stderr)
        return 2
    started = start_mnist(instances, args.threads)
    if started is None:
        return 2
    (data, code_version, load0), rows = started, []
    print(f"{'instance':<22} {'variant':<10} {'domain':<15} {'verdict':<9} {'subdomains':>10} {'seconds':>8} {'closed':>7}")
    for model, prop in (i.split("/") for i in instances):
        net = load_onnx(data / "onnx" / f"mnist-net_{model}.onnx.gz")
        box, polys = read_vnnlib(data / "vnnlib" / f"{prop}.vnnlib.gz").cases[0]
        target = reach.LinearProperty(polys)
        for name in variants:
            for domain in domains:
                kw = VARIANTS[name]
                t = time.perf_counter()
                r = reach.check(net, box, target, domain, split="relu", timeout=args.timeout, max_leaves=10**7, **kw)
                row = {"model": model, "property": prop, "variant": name, "domain": domain,
                       "options": {k: (v if isinstance(v, (int, float, str, bool)) else str(v)) for k, v in kw.items()},
                       "verdict": r.verdict, "subdomains": int(r.stats["leaves"]),
                       "seconds": round(time.perf_counter() - t, 2), "closed": round(float(r.stats["closed"]), 4),
                       "unstable_root": r.stats.get("unstable_root"),
                       "unstable_tightened": r.stats.get("unstable_tightened")}
                rows.append(row)
                print(f"{model + ' ' + prop:<22} {name:<10} {domain:<15} {r.verdict:<9} {row['subdomains']:>10} "
                      f"{row['seconds']:>8.2f} {row['closed']:>7.3f}", flush=True)
    out = Path(args.out or ROOT / "benchmarks" / "results" / "relu_bab.json")
    write_results(out, "bench_relu_bab.py", argv, load0, args.threads,
                  {"commit": code_version, "timeout": args.timeout, "torch_threads": args.threads, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
