"""What MILP-refined hidden-layer bounds at the root would buy on an mnist_fc instance.

alpha-beta-CROWN's mnist_fc configuration refines the first hidden layers' pre-activation
bounds by mixed-integer programs before its branch and bound. This measures that lever here,
outside the search: DeepPoly's bounds, then `reach.relu_bab.tighten_hidden`'s (alpha-CROWN, what
the ReLU search uses), then, for each unstable neuron of the next `--layers` hidden layers, a
MILP over the input box and every earlier layer (one binary per unstable earlier neuron,
reach.exact's encoding) minimising and maximising its pre-activation with scipy.optimize.milp
(HiGHS) under `--time-limit` seconds per bound; HiGHS's dual bound, widened by 1e-5 (1 + |v|),
replaces the known bound where tighter. The count of unstable neurons per layer before and after,
and the time, are printed and written to JSON.

The widened dual bound trusts HiGHS's tolerances (nothing re-checks it as reach's LP domain does
by weak duality): a measurement of the lever, not a sound domain.

    python3 benchmarks/mnist_milp_refine.py --net 256x4 --prop prop_0_0.05 --time-limit 1 --layers 1
"""

from __future__ import annotations

import argparse
import gzip
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT.parent / "shared" / "data" / "vnncomp2022" / "mnist_fc"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--net", default="256x4", help="mnist_fc network: 256x2, 256x4 or 256x6")
    ap.add_argument("--prop", default="prop_0_0.05", help="property file name without .vnnlib.gz")
    ap.add_argument("--time-limit", type=float, default=1.0, help="HiGHS seconds per bound")
    ap.add_argument("--layers", type=int, default=1, help="hidden layers refined, from the second on")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--out", type=Path, default=None, help="JSON (default benchmarks/results/mnist_milp_refine_NET_PROP.json)")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    from scipy.optimize import Bounds, LinearConstraint, milp

    from reach.domains.deeppoly import DeepPoly
    from reach.exact import _milp_data
    from reach.network import Affine, Network
    from reach.onnx import load_onnx
    from reach.relu_bab import tighten_hidden, unstable_counts
    from reach.vnnlib import parse_vnnlib

    onnx_gz = a.data / "onnx" / f"mnist-net_{a.net}.onnx.gz"
    prop_gz = a.data / "vnnlib" / f"{a.prop}.vnnlib.gz"
    for p in (onnx_gz, prop_gz):
        if not p.is_file():
            print(f"mnist_milp_refine: no such file: {p}", file=sys.stderr)
            return 2
    net = load_onnx(onnx_gz)
    box = parse_vnnlib(gzip.decompress(prop_gz.read_bytes()).decode(), str(prop_gz)).cases[0][0]
    dom = DeepPoly(sound=True)
    t = time.perf_counter()
    root = dom.run(net, box)
    rec = {"net": a.net, "prop": a.prop, "time_limit": a.time_limit, "threads": a.threads,
           "deeppoly": unstable_counts(root.layer_bounds, net)}
    known = tighten_hidden(dom, net, box, root.layer_bounds, 20)
    rec["alpha"], rec["alpha_s"] = unstable_counts(known, net), round(time.perf_counter() - t, 2)
    print(f"{a.net} {a.prop}: unstable per hidden layer, DeepPoly {rec['deeppoly']}, alpha-CROWN {rec['alpha']} "
          f"({rec['alpha_s']} s)", flush=True)
    bounds = [None if k is None else (k[0][0].clone(), k[1][0].clone()) for k in known]
    relu = [k for k, layer in enumerate(net.layers) if layer.relu]
    rec["layers"] = []
    for m in relu[1 : 1 + a.layers]:
        lo, hi = bounds[m]
        rows = torch.nonzero((lo < 0) & (hi > 0)).squeeze(1)
        layer = net.layers[m]
        cut = Network(net.layers[:m] + [Affine(layer.W[rows], layer.b[rows], False)])
        A, rlo, rhi, lb, ub, integ, x_idx, n_bin, nvar = _milp_data(cut, box, bounds[:m])
        last = cut.params(torch.float64)[-1]
        W, b = last.W.numpy(), last.b.numpy()
        cons = [LinearConstraint(A, rlo, rhi)]
        t, optimal = time.perf_counter(), 0
        new_lo, new_hi = lo.clone(), hi.clone()
        for q, j in enumerate(rows.tolist()):
            for sign in (1.0, -1.0):
                c = np.zeros(nvar)
                c[x_idx] = sign * W[q]
                r = milp(c, constraints=cons, integrality=integ, bounds=Bounds(lb, ub),
                         options={"time_limit": a.time_limit, "disp": False, "mip_rel_gap": 1e-4})
                d = getattr(r, "mip_dual_bound", None)
                if d is None or not np.isfinite(d):
                    continue
                optimal += int(r.status == 0)
                v = sign * (d + sign * b[q])
                if sign > 0:
                    new_lo[j] = max(float(new_lo[j]), v - 1e-5 * (1 + abs(v)))
                else:
                    new_hi[j] = min(float(new_hi[j]), v + 1e-5 * (1 + abs(v)))
        bounds[m] = (new_lo, new_hi)
        row = {"layer": m, "binaries": n_bin, "unstable_before": rows.numel(),
               "unstable_after": int(((new_lo < 0) & (new_hi > 0)).sum()), "milps": 2 * rows.numel(),
               "optimal": optimal, "seconds": round(time.perf_counter() - t, 1)}
        rec["layers"].append(row)
        print(f"  layer {m}: {row['binaries']} binaries, unstable {row['unstable_before']} -> {row['unstable_after']}, "
              f"{row['optimal']} of {row['milps']} MILPs optimal within {a.time_limit} s, {row['seconds']} s", flush=True)
    out = a.out or ROOT / "benchmarks" / "results" / f"mnist_milp_refine_{a.net}_{a.prop}.json"
    part = out.with_suffix(".json.part")
    part.write_text(json.dumps(rec, indent=1) + "\n")
    part.replace(out)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
