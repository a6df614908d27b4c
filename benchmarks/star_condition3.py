"""Why condition 3 fails on a run's evaluation trajectories: for each (start, target) pair the
Commander's last evaluation moved along, how much of G_i the forward model itself maps into G_j
(sampled: an upper limit for what any sound analysis can prove, since condition 3 is a property
of F_k) and how much DeepPoly proves on a grid of cells of G_i (what a refinement that splits
G_i into cells could certify).

    python3 benchmarks/star_condition3.py RUN [RUN ...] [--max-cells 32768] [--samples 50000] [--tag NAME] [--out DIR]
    python3 benchmarks/star_condition3.py --decisions RUN [RUN ...] [--tag NAME] [--out DIR]

Prints a table; writes DIR/condition3{tag}.json (DIR: benchmarks/results). A pair whose sampled fraction
is below 1 is violated by F_k, not only unproven: `verify audit` then finds a counterexample.

`--decisions`: what a refinement of the start boxes could do at best. The run's last evaluation
is replayed from its checkpoint (the same episodes: checked against goal_sequences.json, a run
whose checkpoint does not replay it is reported and skipped), recording the state psi of every
Commander decision. Per moving decision (start box G_i != target G_j): whether F_k maps psi
itself into G_j (if not, every part of G_i that holds psi has a counterexample, psi: no
refinement of G_i can make condition 3 hold for this decision; only another target could),
whether the real state k steps later is in G_j, and the largest box around psi that DeepPoly
proves F_k maps into G_j, found by halving G_i along its longest edge toward psi (at most 40
times), as a share of V(G_i): the cell a refinement would have to cut out for this decision.
Writes DIR/condition3_decisions{tag}.json.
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


def proved_cell(net, Gi, Gj, psi: torch.Tensor, depth: int = 40) -> float:
    """The share of V(G_i) of the largest box around psi, among G_i halved along its longest edge
    toward psi up to `depth` times, that DeepPoly proves F_k maps into G_j (0.0 if none is)."""
    lo, hi = Gi.lower.clone(), Gi.upper.clone()
    share = 1.0
    for _ in range(depth + 1):
        if bool(Gj.contains(reach.bounds(net, reach.Box(lo, hi), domain="deeppoly"))):
            return share
        e = int(torch.argmax(hi - lo))
        mid = (lo[e] + hi[e]) / 2
        if psi[e] < mid:
            hi[e] = mid
        else:
            lo[e] = mid
        share /= 2
    return 0.0


def replay_decisions(run: Path) -> dict:
    """The run's last evaluation replayed from its checkpoint, with every Commander decision's psi
    (see the module's docstring); a dict for the JSON, with "error" where it cannot be replayed."""
    import numpy as np

    from star.run import RunDir
    from star.train import Trainer, evaluate, load_agent, read_checkpoint

    rd = RunDir(run)
    cfg = rd.read_config()
    tr = Trainer(cfg, rd, progress=False, tensorboard=False)
    load_agent(rd, tr.agent, read_checkpoint(rd, cfg))
    agent, part = tr.agent, tr.agent.partition
    decisions = []
    own = agent._decide

    def decide(obs, psi, explore):
        own(obs, psi, explore)
        decisions.append({"episode": episode[0], "psi": np.asarray(psi, float).copy(), "start": int(agent.cmd["start"]),
                          "target": int(agent.cmd["target"])})

    agent._decide = decide
    episode = [0]
    seqs = []
    for e in range(cfg.run.eval_episodes):  # evaluate's episodes, one at a time so decisions know theirs
        episode[0] = e
        _, _, s = evaluate(agent, tr.eval_env, 1, seed=10_000 + cfg.run.seed + e, record=1)
        seqs += s
    saved = load_run(run, need_model=False).episodes
    if [(list(e.starts), list(e.goals)) for e in saved] != [(q["starts"], q["goals"]) for q in seqs[:len(saved)]]:
        return {"run": str(run), "error": "the checkpoint does not replay the last evaluation's goal sequences"}
    rows, nets = [], {}  # F_k(., G_j) per target, made once
    for n, d in enumerate(decisions):
        if d["start"] == d["target"]:
            continue
        nxt = decisions[n + 1] if n + 1 < len(decisions) and decisions[n + 1]["episode"] == d["episode"] else None
        end = nxt["psi"] if nxt is not None else np.asarray(seqs[d["episode"]]["final_state_psi"], float)
        lo_j, hi_j = part.lowers[d["target"]], part.uppers[d["target"]]
        Gi = reach.Box(torch.as_tensor(part.lowers[d["start"]]), torch.as_tensor(part.uppers[d["start"]]))
        Gj = reach.Box(torch.as_tensor(lo_j), torch.as_tensor(hi_j))
        net = nets.get(d["target"]) or nets.setdefault(d["target"], agent.fm.network_for_target(lo_j, hi_j))
        psi = torch.as_tensor(d["psi"])
        model_in = bool(Gj.contains(net(psi.unsqueeze(0)))[0])
        # proved_cell tries the whole of G_i first; where F_k maps psi outside G_j no part holding psi is provable
        share = proved_cell(net, Gi, Gj, psi) if model_in else 0.0
        rows.append({"episode": d["episode"], "pair": [d["start"], d["target"]], "psi": d["psi"].tolist(),
                     "model_maps_psi_into_G_j": model_in,
                     "real_state_k_steps_later_in_G_j": bool(part.lookup(end[None])[0] == d["target"]),
                     "window_complete": nxt is not None,
                     "proved_cell_share": share, "whole_box_proved": share == 1.0})
    return {"run": str(run), "decisions": len(decisions), "moving": rows}


def _decisions_main(a) -> int:
    out = []
    print("| run | moving decisions | F_k maps psi into G_j | real state in G_j after k steps | a proved cell around psi | its median share of G_i | whole G_i proved |")
    print("|---|---|---|---|---|---|---|")
    for run in map(Path, a.runs):
        try:
            r = replay_decisions(run)
        except (ValueError, OSError) as e:  # RunDirError, ConfigError, RunFormatError: the folder, not a bug
            print(f"star_condition3: {run}: cannot replay its last evaluation ({e})", file=sys.stderr)
            return 2
        out.append(r)
        if "error" in r:
            print(f"| {run.name} | {r['error']} | | | | | |")
            continue
        m = r["moving"]
        n = len(m)
        cells = sorted(x["proved_cell_share"] for x in m if x["proved_cell_share"] > 0)
        med = cells[len(cells) // 2] if cells else 0.0
        def c(key):  # noqa: E306
            return sum(bool(x[key]) for x in m)
        print(f"| {run.name} | {n} | {c('model_maps_psi_into_G_j')} | {c('real_state_k_steps_later_in_G_j')} | "
              f"{len(cells)} | {med:.2e} | {c('whole_box_proved')} |")
    path = Path(a.out) / f"condition3_decisions{a.tag}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps({"runs": out}, indent=1))
    print(f"wrote {path}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--decisions", action="store_true",
                    help="replay the last evaluation from each run's checkpoint: per Commander decision, what a "
                         "refinement of its start box could certify")
    ap.add_argument("--max-cells", type=int, default=32768, help="grid cells per pair (the same count per psi dimension)")
    ap.add_argument("--samples", type=int, default=50000)
    ap.add_argument("--tag", default="")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results"), help="folder of the JSON")
    a = ap.parse_args(argv)
    if a.max_cells < 1 or a.samples < 1:
        ap.error(f"--max-cells and --samples must be at least 1 (got {a.max_cells}, {a.samples})")
    if a.decisions:
        return _decisions_main(a)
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
