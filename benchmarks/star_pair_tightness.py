"""Why a run's pairs stay undecided: for pairs (G_i, G_j) of a saved STAR run, the output bounds
of F_k over G_i in each domain against the range of F_k on sampled points of G_i, and the ratio
test's leaf verdicts at several minimum volume ratios.

    python3 benchmarks/star_pair_tightness.py RUN 2:4 1:3 2:0 [--ratios 0.125,0.05,0.01] [--tag NAME]

Prints a table per pair; writes benchmarks/results/pair_tightness{tag}.json.
"""
from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import torch

import reach

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run")
    ap.add_argument("pairs", nargs="+", help="I:J partition indices")
    ap.add_argument("--domains", default="interval,zonotope,deeppoly")
    ap.add_argument("--ratios", default="0.125,0.05,0.01", help="refine.min_volume_ratio values")
    ap.add_argument("--samples", type=int, default=20000)
    ap.add_argument("--tag", default="")
    a = ap.parse_args(argv)
    run = Path(a.run)
    boxes = json.loads((run / "partition.json").read_text())["boxes"]
    net = reach.Network.load(run / "forward_model.pt")
    gen = torch.Generator().manual_seed(0)
    out = []
    for spec in a.pairs:
        i, j = (int(x) for x in spec.split(":"))
        gi, gj = boxes[i], boxes[j]
        d = len(gi["lower"])
        lo = torch.tensor(gi["lower"] + gj["lower"] + gj["upper"], dtype=torch.float64)
        hi = torch.tensor(gi["upper"] + gj["lower"] + gj["upper"], dtype=torch.float64)
        target = reach.Box(torch.tensor(gj["lower"], dtype=torch.float64), torch.tensor(gj["upper"], dtype=torch.float64))
        x = lo + (hi - lo) * torch.rand(a.samples, len(lo), dtype=torch.float64, generator=gen)
        y = net(x)
        s_lo, s_hi = y.min(0).values, y.max(0).values
        row = {"pair": [i, j], "G_i": gi, "G_j": gj, "sampled": [s_lo.tolist(), s_hi.tolist()], "domains": {}}
        print(f"pair G_{i} -> G_{j}: sampled F_k range {[round(v, 1) for v in s_lo.tolist()]} .. "
              f"{[round(v, 1) for v in s_hi.tolist()]}")
        print("| domain | width / sampled width (per psi dim) | " + " | ".join(f"leaves at min volume {r}" for r in a.ratios.split(",")) + " |")
        print("|---|---|" + "---|" * len(a.ratios.split(",")))
        for dom in a.domains.split(","):
            b = reach.bounds(net, reach.Box(lo, hi), domain=dom)
            wr = ((b.upper - b.lower) / (s_hi - s_lo).clamp(min=1e-12)).tolist()
            counts = {}
            for r in a.ratios.split(","):
                res = reach.split_by_ratio(net, reach.Box(lo, hi), target, dom, min_volume_ratio=float(r), max_depth=30,
                                           split_dims=list(range(d)))
                counts[r] = dict(Counter(res.verdicts))
            row["domains"][dom] = {"bounds": [b.lower.tolist(), b.upper.tolist()], "width_ratio": wr, "leaves": counts}
            print(f"| {dom} | {' '.join(f'{w:.1f}x' for w in wr)} | "
                  + " | ".join(", ".join(f"{k} {v}" for k, v in sorted(c.items())) for c in counts.values()) + " |")
        print()
        out.append(row)
    path = ROOT / "benchmarks" / "results" / f"pair_tightness{a.tag}.json"
    path.write_text(json.dumps({"run": str(run), "pairs": out}, indent=1))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
