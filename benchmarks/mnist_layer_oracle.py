"""Where a deep mnist_fc network's bounds are lost, and what tighter hidden-layer bounds would buy.

    python3 benchmarks/mnist_layer_oracle.py [--probe 20] [--probe-timeout 5] [--threads 1]
                                             [--refine 1,2,3 [--refine-leaves 1000] [--refine-timeout S]
                                              [--slack 0.1] [--search S]]
                                             [--out JSON] 256x6/prop_5_0.05 [...]

For each instance's first input box, per hidden layer: the unstable neurons by DeepPoly, by
`tighten_hidden` (the ReLU search's hidden-layer bounds) and by each neuron's *attacked range*
(projected signed-gradient ascent and descent of that neuron's pre-activation from the box centre
and random starts, and 20,000 sampled points: a range every input reaches, so inside the true
one), and the bounds' width against that range. Then an **unsound oracle**: DeepPoly's lower
bound of the property's rows when hidden layers 1..m are given their attacked ranges (clipped to
the sound bounds) instead of their bounds; > 0 means exact bounds of those layers, if they were
no wider than the attacks' ranges, would prove the box without a split. It says how deep exact
intermediate bounds (a MILP per neuron, as alpha-beta-CROWN's mnist_fc configuration uses) would
have to go; it is never a verdict. Last, a sound probe of what such bounds cost here: for the first
`--probe` neurons of hidden layers 1 and 2 that the attacks never see change sign but the bounds
call unstable, `reach.check(..., split="relu")` of that sign on the network cut after the
neuron, `--probe-timeout` seconds each. With `--refine LAYERS`, what such bounds cost when every
neuron gets them, soundly, by the library's own refinement (`verify --refine-hidden`'s:
reach.neuron_bounds.refine_hidden_bounds with reach.relu_bab.NeuronProver), one hidden layer at
a time: each neuron the bounds call unstable gets its bounds tried near its attacked range
(widened by `--slack` of its width), each by a ReLU search on the network cut after it with the
earlier layers' refined bounds given (`--refine-leaves` subdomains per bound, verify's default,
or `--refine-timeout` seconds); then the later layers' bounds are tightened again over the
refined ones, and the property's lowest row bound (sound: > 0 proves the box) is reported per
layer. Unlike verify, no share of a time limit stops it. With `--search S`, then the ReLU search
of `verify` (`reach.check(..., "deeppoly-native", split="relu")`) for S seconds with the refined
bounds as its `hidden_bounds`, and the seconds from the attacks' start to its verdict. Prints
tables and writes JSON (default benchmarks/results/mnist_layer_oracle.json) with the commit.
Data from $VNNCOMP2022_DIR/mnist_fc (default ../shared/data/vnncomp2022/mnist_fc).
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
from reach.domains.deeppoly import DeepPoly  # noqa: E402
from reach.network import Network  # noqa: E402
from reach.neuron_bounds import attacked_ranges, cut_after, refine_hidden_bounds  # noqa: E402
from reach.onnx import load_onnx  # noqa: E402
from reach.relu_bab import NeuronProver, tighten_hidden  # noqa: E402
from reach.vnnlib import read_vnnlib  # noqa: E402
from verify.decide import REFINE_LEAVES_CAP_S, Options  # noqa: E402


def _unstable(lo, hi) -> int:
    return int(((lo < 0) & (hi > 0)).sum())


def layers_and_oracle(net: Network, box: reach.Box, prop: reach.LinearProperty, iters: int = 20, **attack) -> dict:
    """Per hidden layer: unstable neurons by DeepPoly / tighten_hidden / the attacked ranges, and
    the median width of the tightened bounds over the attacked range; the attacked ranges
    themselves (`ranges`, per ReLU layer index); and the oracle's lowest row bound with the
    attacked ranges given for hidden layers 1..m, m = 1 .. depth - 1 (UNSOUND: an estimate)."""
    spec = net.with_spec(prop.C)
    one = reach.Box(box.lower.unsqueeze(0), box.upper.unsqueeze(0))
    dom = DeepPoly(sound=True)
    root = dom.run(spec, one)
    known = tighten_hidden(dom, spec, one, root.layer_bounds, iters)
    relu = [k for k, layer in enumerate(spec.layers) if layer.relu]
    rows, ranges = [], {}
    for i, k in enumerate(relu):
        a_lo, a_hi = attacked_ranges(net, box, k, **attack)
        t_lo, t_hi = known[k][0][0], known[k][1][0]
        ranges[k] = (torch.maximum(a_lo, t_lo), torch.minimum(a_hi, t_hi))
        ratio = (t_hi - t_lo) / (a_hi - a_lo).clamp(min=1e-12)
        rows.append({"hidden_layer": i, "neurons": int(a_lo.numel()),
                     "unstable_deeppoly": _unstable(*root.layer_bounds[k]), "unstable_tightened": _unstable(t_lo, t_hi),
                     "unstable_attacked": _unstable(a_lo, a_hi), "width_over_attacked_median": float(ratio.median())})
    oracle = []
    for m in range(1, len(relu)):
        given = [None] * len(spec.layers)
        for i, k in enumerate(relu):
            given[k] = (ranges[k][0].unsqueeze(0), ranges[k][1].unsqueeze(0)) if 1 <= i <= m else known[k]
        lower = dom.run(spec, one, given=given).output.lower[0]
        oracle.append({"attacked_hidden_layers": f"1..{m}", "lowest_row_bound": float(lower.min())})
    return {"layers": rows, "oracle": oracle, "ranges": ranges, "known": known, "relu": relu}


def stability_probe(net: Network, box: reach.Box, k: int, ranges, known, count: int, timeout: float) -> dict:
    """For the first `count` neurons of layer k that the bounds `known` call unstable and the
    attacked `ranges` never see change sign: reach.check that the sign the attacks saw holds on the
    whole box (sound), on the network cut after that neuron. Counts and seconds."""
    a_lo, a_hi = ranges
    t_lo, t_hi = known[0][0], known[1][0]
    cand = [j for j in range(a_lo.numel()) if t_lo[j] < 0 < t_hi[j] and not a_lo[j] < 0 < a_hi[j]]
    results = []
    for j in cand[:count]:
        cut = cut_after(net, k, slice(j, j + 1))
        inactive = bool(a_hi[j] <= 0)  # then z >= 0 is the unsafe side, else z <= 0
        unsafe = reach.LinearProperty([(torch.tensor([[-1.0 if inactive else 1.0]], dtype=torch.float64),
                                        torch.zeros(1, dtype=torch.float64))])
        t = time.perf_counter()
        r = reach.check(cut, box, unsafe, "deeppoly", split="relu", timeout=timeout)
        results.append({"neuron": j, "phase": "inactive" if inactive else "active", "verdict": r.verdict,
                        "seconds": round(time.perf_counter() - t, 3)})
    secs = sorted(r["seconds"] for r in results)
    return {"candidates": len(cand), "probed": len(results), "proved": sum(r["verdict"] == "holds" for r in results),
            "median_s": secs[len(secs) // 2] if secs else None, "neurons": results}


def refine_layers(net: Network, box: reach.Box, prop: reach.LinearProperty, res: dict, layers, per_bound: float,
                  slack: float, leaves: int | None, iters: int = 20, native: bool = True) -> tuple[list[dict], list]:
    """`--refine`: what `verify --refine-hidden` does to hidden layers `layers`, one layer at a
    time so that the property's lowest row bound (sound: > 0 proves the box) can be read after
    each: reach.neuron_bounds.refine_hidden_bounds with the prover of check_relu(refine_hidden=)
    (reach.relu_bab.NeuronProver), from tighten_hidden's bounds, without the time share verify
    gives it. Returns the library's row per layer, with the lowest row bound before and after,
    and the refined bounds (DeepPoly's `given`). `native`: DeepPoly's kernel where it builds
    (verify's default domain), else the torch code."""
    spec = net.with_spec(prop.C)
    one = reach.Box(box.lower.unsqueeze(0), box.upper.unsqueeze(0))
    dom = DeepPoly(sound=True, native=native)
    prove = NeuronProver(box, dom.dtype, leaves, native=native)
    given, out, gen, t_all = res["known"], [], torch.Generator().manual_seed(0), time.perf_counter()
    before = float(dom.run(spec, one, given=given).output.lower[0].min())  # over tighten_hidden's bounds alone
    for i in layers:
        given, rows = refine_hidden_bounds(net, spec, box, given, [i], prove, per_bound=per_bound, slack=slack,
                                           dom=dom, iters=iters, gen=gen)
        row = rows[0]
        row["lowest_row_bound"] = float(dom.run(spec, one, given=given).output.lower[0].min())
        row["lowest_row_bound_before"] = before
        row["total_seconds"] = round(time.perf_counter() - t_all, 2)
        out.append(row)
    return out, given


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("instances", nargs="+", help="MODEL/PROPERTY, e.g. 256x6/prop_5_0.05")
    ap.add_argument("--probe", type=int, default=20, help="neurons probed per layer (hidden layers 1, 2; 0: none)")
    ap.add_argument("--probe-timeout", type=float, default=5.0, help="seconds per probed neuron (default 5)")
    ap.add_argument("--refine", default="", help="hidden layers to refine by a search per neuron, e.g. 1,2,3 "
                    "(default: none)")
    ap.add_argument("--refine-leaves", type=int, default=Options.refine_leaves,
                    help=f"subdomains per refined bound, verify's --refine-leaves (default {Options.refine_leaves}; "
                         "0: --refine-timeout decides)")
    ap.add_argument("--refine-timeout", type=float, default=None,
                    help=f"seconds per refined bound (default {REFINE_LEAVES_CAP_S:g}, verify's guard, with "
                         "--refine-leaves; 1 without)")
    ap.add_argument("--slack", type=float, default=0.1,
                    help="a refined bound is tried this share of the attacked range outside it (default 0.1)")
    ap.add_argument("--search", type=float, default=0.0,
                    help="after --refine, seconds of the ReLU search with the refined bounds (default 0: none)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", help="JSON (default benchmarks/results/mnist_layer_oracle.json)")
    args = ap.parse_args(argv)
    if args.probe < 0 or args.probe_timeout <= 0 or args.threads < 1:
        print("mnist_layer_oracle: --probe must be >= 0, --probe-timeout > 0 and --threads >= 1", file=sys.stderr)
        return 2
    try:
        refine = [int(x) for x in args.refine.split(",")] if args.refine else []
    except ValueError:
        refine = None
    if args.refine_timeout is None:
        args.refine_timeout = REFINE_LEAVES_CAP_S if args.refine_leaves else 1.0
    if refine is None or any(i < 1 for i in refine) or refine != sorted(set(refine)) or args.refine_timeout <= 0 \
            or args.refine_leaves < 0 or args.slack < 0 or args.search < 0 or (args.search and not refine):
        print(f"mnist_layer_oracle: --refine takes increasing hidden layers >= 1 (got {args.refine!r}), "
              f"--refine-timeout > 0, --refine-leaves >= 0, --slack >= 0 and --search >= 0 (with --refine; got "
              f"{args.search:g})", file=sys.stderr)
        return 2
    started = start_mnist(args.instances, args.threads)
    if started is None:
        return 2
    (data, code_version, load0), out_rows = started, []
    for inst in args.instances:
        model_name, prop_name = inst.split("/")
        net = load_onnx(data / "onnx" / f"mnist-net_{model_name}.onnx.gz")
        box, polys = read_vnnlib(data / "vnnlib" / f"{prop_name}.vnnlib.gz").cases[0]
        hidden = sum(layer.relu for layer in net.layers)
        if refine and refine[-1] >= hidden:
            print(f"mnist_layer_oracle: {inst} has hidden layers 0..{hidden - 1}; --refine {args.refine} asks for "
                  f"{refine[-1]}", file=sys.stderr)
            return 2
        t = started_at = time.perf_counter()
        res = layers_and_oracle(net, box, reach.LinearProperty(polys))
        print(f"\n{inst} ({time.perf_counter() - t:.1f} s)")
        print(f"{'hidden layer':>12} {'unstable: deeppoly':>19} {'tightened':>9} {'attacked':>8} "
              f"{'width / attacked':>16}")
        for r in res["layers"]:
            print(f"{r['hidden_layer']:>12} {r['unstable_deeppoly']:>19} {r['unstable_tightened']:>9} "
                  f"{r['unstable_attacked']:>8} {r['width_over_attacked_median']:>16.2f}")
        print("oracle (UNSOUND), lowest row bound with the attacked ranges for hidden layers:")
        for o in res["oracle"]:
            print(f"  {o['attacked_hidden_layers']:>5}: {o['lowest_row_bound']:.3f}")
        probes = {}
        for i in (1, 2):
            if args.probe and i < len(res["relu"]):
                k = res["relu"][i]
                p = stability_probe(net, box, k, res["ranges"][k], res["known"][k], args.probe, args.probe_timeout)
                probes[str(i)] = p
                print(f"probe, hidden layer {i}: {p['proved']} of {p['probed']} proved stable (of {p['candidates']} "
                      f"candidates), median {p['median_s']} s", flush=True)
        refined, search = [], None
        if refine:
            refined, given = refine_layers(net, box, reach.LinearProperty(polys), res, refine, args.refine_timeout,
                                           args.slack, args.refine_leaves or None)
            budget = f"{args.refine_leaves} subdomains" if args.refine_leaves else f"{args.refine_timeout:g} s"
            print(f"refined by a search per bound ({budget} each, slack {args.slack:g}; lowest row bound over "
                  f"tighten_hidden's bounds {refined[0]['lowest_row_bound_before']:.3f}):")
            print(f"{'hidden layer':>12} {'unstable':>8} {'tried':>5} {'proved':>6} {'stable':>6} {'s':>6} "
                  f"{'unstable after, per layer':>28} {'lowest row':>10} {'total s':>7}")
            for r in refined:
                print(f"{r['hidden_layer']:>12} {r['candidates']:>8} {r['tried']:>5} {r['proved']:>6} "
                      f"{r['stabilised']:>6} {r['seconds']:>6.1f} {str(r['unstable_after']):>28} "
                      f"{r['lowest_row_bound']:>10.3f} {r['total_seconds']:>7.1f}")
            if args.search:
                t = time.perf_counter()
                r = reach.check(net, box, reach.LinearProperty(polys), "deeppoly-native", split="relu",
                                timeout=args.search, max_leaves=Options.max_leaves,  # verify's
                                hidden_bounds=[given[k] for k in res["relu"]])
                search = {"verdict": r.verdict, "seconds": round(time.perf_counter() - t, 2),
                          "subdomains": r.stats.get("leaves"), "closed": r.stats.get("closed"),
                          "stopped": r.stats.get("stopped"),
                          "seconds_from_start": round(time.perf_counter() - started_at, 2)}
                print(f"search with the refined bounds: {search['verdict']} in {search['seconds']:.1f} s, "
                      f"{search['subdomains']} subdomains, {search['closed']:.4f} of the tree closed; "
                      f"{search['seconds_from_start']:.1f} s from the attacks' start")
        out_rows.append({"model": model_name, "property": prop_name, "layers": res["layers"], "oracle": res["oracle"],
                         "probes": probes, "refined": refined, "search": search})
    out = Path(args.out or ROOT / "benchmarks" / "results" / "mnist_layer_oracle.json")
    write_results(out, "mnist_layer_oracle.py", argv, load0, args.threads,
                  {"commit": code_version, "probe": args.probe, "probe_timeout": args.probe_timeout,
                   "refine": refine, "refine_timeout": args.refine_timeout, "refine_leaves": args.refine_leaves,
                   "slack": args.slack, "search": args.search,
                   "torch_threads": args.threads, "rows": out_rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
