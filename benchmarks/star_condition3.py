"""Why condition 3 fails on a run's evaluation trajectories: for each (start, target) pair the
Commander's last evaluation moved along, how much of G_i the forward model itself maps into G_j
(sampled: an upper limit for what any sound analysis can prove, since condition 3 is a property
of F_k) and how much DeepPoly proves on a grid of cells of G_i (what a refinement that splits
G_i into cells could certify).

    python3 benchmarks/star_condition3.py RUN [RUN ...] [--max-cells 32768] [--samples 50000] [--tag NAME] [--out DIR]

Prints a table; writes DIR/condition3{tag}.json (DIR: benchmarks/results). A pair whose sampled fraction
is below 1 is violated by F_k, not only unproven: `verify audit` then finds a counterexample.
"""
from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import torch

import reach
from reach.files import atomic_write_text
from verify.definitions import commander_transitions, forward_input_box
from verify.run import RunFormatError, load_run

ROOT = Path(__file__).resolve().parents[1]


def pair_row(net, partition, i: int, j: int, max_cells: int, samples: int, gen) -> dict:
    Gi, Gj = partition.box(i), partition.box(j)
    d = partition.dim
    cells = max(1, int(round(max_cells ** (1 / d) + 1e-9)))
    while cells > 1 and cells ** d > max_cells:
        cells -= 1
    lo, hi = Gi.lower, Gi.upper
    const = torch.cat([Gj.lower, Gj.upper])  # F_k's target inputs
    x = lo + (hi - lo) * torch.rand(samples, d, dtype=torch.float64, generator=gen)
    sampled = Gj.contains(net(torch.cat([x, const.expand(samples, -1)], 1))).double().mean().item()
    w = (hi - lo) / cells
    offs = torch.tensor(list(itertools.product(range(cells), repeat=d)), dtype=torch.float64)
    cl = lo + offs * w
    ch = torch.minimum(cl + w, hi)
    n = len(cl)
    b = reach.bounds(net, reach.Box(torch.cat([cl, const.expand(n, -1)], 1), torch.cat([ch, const.expand(n, -1)], 1)),
                     domain="deeppoly")
    whole = reach.bounds(net, forward_input_box(Gi, Gj), domain="deeppoly")
    return {"pair": [i, j], "G_i": {"lower": lo.tolist(), "upper": hi.tolist()},
            "G_j": {"lower": Gj.lower.tolist(), "upper": Gj.upper.tolist()}, "sampled_fraction_in_G_j": sampled,
            "cells": n, "cells_per_dim": cells, "proved_fraction": Gj.contains(b).double().mean().item(),
            "whole_box_proved": bool(Gj.contains(whole))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--max-cells", type=int, default=32768, help="grid cells per pair (the same count per psi dimension)")
    ap.add_argument("--samples", type=int, default=50000)
    ap.add_argument("--tag", default="")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results"), help="folder of the JSON")
    a = ap.parse_args(argv)
    if a.max_cells < 1 or a.samples < 1:
        ap.error(f"--max-cells and --samples must be at least 1 (got {a.max_cells}, {a.samples})")
    gen = torch.Generator().manual_seed(0)
    out = []
    print("| run | pair | V(G_i ∩ F_k^-1(G_j)) / V(G_i), sampled | proved by DeepPoly on cells | whole box proved |")
    print("|---|---|---|---|---|")
    for run in map(Path, a.runs):
        try:
            r = load_run(run)
        except RunFormatError as e:
            print(f"star_condition3: {run}: not a finished STAR run ({e})", file=sys.stderr)
            return 2
        if any(e.starts is None for e in r.episodes):
            print(f"star_condition3: {run}: goal_sequences.json has no start boxes (an older run); "
                  "its pairs cannot be read", file=sys.stderr)
            return 2
        pairs = list(dict.fromkeys(p for e in r.episodes for p in commander_transitions(e.starts, e.goals)))
        rows = [pair_row(r.model, r.partition, i, j, a.max_cells, a.samples, gen) for i, j in pairs]
        for w in rows:
            print(f"| {run.name} | G_{w['pair'][0]} -> G_{w['pair'][1]} | {w['sampled_fraction_in_G_j']:.3f} | "
                  f"{w['proved_fraction']:.3f} ({w['cells']} cells) | {'yes' if w['whole_box_proved'] else 'no'} |")
        out.append({"run": str(run), "pairs": rows})
    path = Path(a.out) / f"condition3{a.tag}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps({"max_cells": a.max_cells, "samples": a.samples, "runs": out}, indent=1))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
