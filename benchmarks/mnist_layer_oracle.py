"""Where a deep mnist_fc network's bounds are lost, and what tighter hidden-layer bounds would buy.

    python3 benchmarks/mnist_layer_oracle.py [--probe 20] [--probe-timeout 5] [--threads 1]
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
neuron, `--probe-timeout` seconds each. Prints tables and writes JSON (default
benchmarks/results/mnist_layer_oracle.json) with the commit. Data from $VNNCOMP2022_DIR/mnist_fc
(default ../shared/data/vnncomp2022/mnist_fc).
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
from reach.network import Affine, Network  # noqa: E402
from reach.onnx import load_onnx  # noqa: E402
from reach.relu_bab import tighten_hidden  # noqa: E402
from reach.vnnlib import read_vnnlib  # noqa: E402


def cut_after(net: Network, k: int, rows=slice(None)) -> Network:
    """The network whose outputs are layer k's pre-activations (those of `rows`)."""
    layer = net.layers[k]
    return Network(net.layers[:k] + [Affine(layer.W[rows], layer.b[rows], False)])


def attacked_ranges(net: Network, box: reach.Box, k: int, points: int = 20_000, starts: int = 4, steps: int = 60,
                    seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """(lower, upper), each (n_k,): the least and greatest pre-activation of each of layer k's
    neurons found at `points` sampled inputs (half uniform, half vertices) and by `steps` projected
    signed-gradient steps per neuron and direction from the box centre and `starts` - 1 random
    starts. Values that inputs of the box reach: inside every sound bound."""
    lo_b, hi_b = box.lower.double(), box.upper.double()
    g = torch.Generator().manual_seed(seed)
    half = points // 2
    x = torch.cat([lo_b + torch.rand(half, lo_b.numel(), generator=g, dtype=torch.float64) * (hi_b - lo_b),
                   torch.where(torch.rand(points - half, lo_b.numel(), generator=g) < 0.5, lo_b, hi_b)])
    pre = cut_after(net, k).to_torch(torch.float64).requires_grad_(False)
    z = pre(x)
    low, high = z.min(0).values, z.max(0).values
    n = z.shape[1]
    for sign in (1.0, -1.0):
        for s in range(starts):
            x0 = ((lo_b + hi_b) / 2).expand(n, -1).clone() if s == 0 else \
                lo_b + torch.rand(n, lo_b.numel(), generator=g, dtype=torch.float64) * (hi_b - lo_b)
            step = (hi_b - lo_b) / 4
            for _ in range(steps):
                x0.requires_grad_(True)
                zz = pre(x0).diagonal()  # neuron j at its own point j
                (grad,) = torch.autograd.grad((sign * zz).sum(), x0)
                with torch.no_grad():
                    x0 = torch.minimum(torch.maximum(x0 + step * grad.sign(), lo_b), hi_b)
                    step = step * 0.93
                    zz = pre(x0).diagonal()
                    low, high = torch.minimum(low, zz), torch.maximum(high, zz)
    return low, high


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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("instances", nargs="+", help="MODEL/PROPERTY, e.g. 256x6/prop_5_0.05")
    ap.add_argument("--probe", type=int, default=20, help="neurons probed per layer (hidden layers 1, 2; 0: none)")
    ap.add_argument("--probe-timeout", type=float, default=5.0, help="seconds per probed neuron (default 5)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", help="JSON (default benchmarks/results/mnist_layer_oracle.json)")
    args = ap.parse_args(argv)
    if args.probe < 0 or args.probe_timeout <= 0 or args.threads < 1:
        print("mnist_layer_oracle: --probe must be >= 0, --probe-timeout > 0 and --threads >= 1", file=sys.stderr)
        return 2
    started = start_mnist(args.instances, args.threads)
    if started is None:
        return 2
    (data, code_version, load0), out_rows = started, []
    for inst in args.instances:
        model_name, prop_name = inst.split("/")
        net = load_onnx(data / "onnx" / f"mnist-net_{model_name}.onnx.gz")
        box, polys = read_vnnlib(data / "vnnlib" / f"{prop_name}.vnnlib.gz").cases[0]
        t = time.perf_counter()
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
        out_rows.append({"model": model_name, "property": prop_name, "layers": res["layers"], "oracle": res["oracle"],
                         "probes": probes})
    out = Path(args.out or ROOT / "benchmarks" / "results" / "mnist_layer_oracle.json")
    write_results(out, "mnist_layer_oracle.py", argv, load0, args.threads,
                  {"commit": code_version, "probe": args.probe, "probe_timeout": args.probe_timeout,
                   "torch_threads": args.threads, "rows": out_rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
