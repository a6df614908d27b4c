"""Where a STAR run's refinement stands: per visited pair (G_i, G_j) its Commander transitions
against `forward_model.min_pair_steps`, its stability errors against sigma, the pairs analysed
and the splits made, and, for pairs not yet modelled, the budget at which the busiest would be.

    python3 benchmarks/star_refinement_report.py RUN [--top 12] [--tag NAME]

Reads RUN/config.json, RUN/log.csv and RUN/checkpoint.pt (through `star.run.RunDir`, the
project's own loader). Prints tables; writes benchmarks/results/refinement_report{tag}.json.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np

from star.run import RunDir

ROOT = Path(__file__).resolve().parents[1]


def _num(x) -> str:
    return "-" if x is None else f"{x:.3g}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run")
    ap.add_argument("--top", type=int, default=12)
    ap.add_argument("--tag", default="")
    a = ap.parse_args(argv)
    run = RunDir(a.run)
    cfg = run.read_config()
    state = run.load_checkpoint()
    agent, steps = state["agent"], int(state["step"])
    rows = list(csv.DictReader(open(run / "log.csv")))
    fmc = cfg.forward_model
    st, part = agent["store"], agent["partition"]
    n = int(st["size"])
    uid_to_index = {int(u): k for k, u in enumerate(part["uids"])}
    pairs = Counter(zip(np.asarray(st["start"][:n]).tolist(), np.asarray(st["target_uid"][:n]).tolist()))
    errors = agent["fm"]["errors"]
    table = []
    for (i, tu), count in pairs.most_common():
        j = uid_to_index.get(int(tu))
        key = f"{int(part['uids'][i])},{int(tu)}" if 0 <= i < len(part["uids"]) else None
        e = errors.get(key, [])
        table.append({"start": int(i), "target": j, "target_uid": int(tu), "transitions": int(count),
                      "modelled": count >= fmc.min_pair_steps, "errors": len(e),
                      "max_error": max(e) if e else None,
                      "stable": len(e) == fmc.stability_window and max(e) < fmc.stability_sigma,
                      "self": j == i})
    events = agent.get("refine_events", [])
    cross = [t for t in table if not t["self"] and t["target"] is not None]
    busiest = cross[0] if cross else None
    projected = (int(steps * fmc.min_pair_steps / busiest["transitions"]) if busiest and busiest["transitions"] else None)
    print(f"{a.run}: {steps} steps, {len(part['boxes'])} boxes, {n} Commander transitions stored, "
          f"epsilon {agent['commander']['epsilon']:.3f}; a pair is modelled at {fmc.min_pair_steps} transitions, "
          f"stable when its last {fmc.stability_window} errors are < {fmc.stability_sigma}")
    print(f"last evaluation: success {rows[-1]['success'] if rows else '-'}, Controller distance "
          f"{float(rows[-1]['ctrl_dist']):.2f}" if rows else "no evaluation yet")
    print("\n| pair (start -> target) | transitions | modelled | errors kept | max error | stable |")
    print("|---|---|---|---|---|---|")
    for t in table[: a.top]:
        name = f"G_{t['start']} -> G_{t['target']}" if t["target"] is not None else f"G_{t['start']} -> (split box uid {t['target_uid']})"
        print(f"| {name}{' (self)' if t['self'] else ''} | {t['transitions']} | {'yes' if t['modelled'] else 'no'} | "
              f"{t['errors']} | {_num(t['max_error'])} | {'yes' if t['stable'] else 'no'} |")
    print(f"\n{len(events)} pair analyses, {sum(bool(e['children']) for e in events)} splits")
    for e in events[:10]:
        print(f"  step {e['step']}: G_{e['start']} -> G_{e['target']}: {e['verdict']}, parts {e['parts']}, "
              f"children {e['children']}{', ' + e['note'] if e['note'] else ''}")
    if busiest and not busiest["modelled"]:
        print(f"\nno cross pair modelled yet: the busiest, G_{busiest['start']} -> G_{busiest['target']}, has "
              f"{busiest['transitions']} of {fmc.min_pair_steps} transitions; at this rate it is modelled near "
              f"{projected} steps (then {fmc.stability_window} more errors below sigma before its analysis)")
    out = ROOT / "benchmarks" / "results" / f"refinement_report{a.tag}.json"
    out.write_text(json.dumps({"run": a.run, "steps": steps, "boxes": len(part["boxes"]), "pairs": table,
                               "events": events, "busiest_cross_pair_projected_modelled_at": projected,
                               "log": rows}, indent=1, default=float))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
