"""The point twins' comparison (issue "STAR's refinement loop, made right"): every run found under
the given folders (their log.csv and config.json), grouped by env x algo.

    python3 benchmarks/star_comparison.py runs/base80k runs/star80k [--audit] [--tag _80k]
                                          [--stored benchmarks/results/star_comparison_80k.json:hiro,hrac,lesson]

Per run: the mean success over the evaluations of the last 40% of the run ("late"), and over
the middle 20% and the last 20% (a late collapse is the last 20% below the middle 20%); per
env x algo: the per-seed lates and their mean +- std. STAR's targets are checked (late >= 0.9 /
0.8 / 0.7 on PointMaze / PointFall / PointMazeCam, no seed below 0.6, no late collapse, ahead of
every baseline on at least two tasks). With --audit, `verify history` runs on every STAR and
GARA run and the final evaluation's condition-3 checks are counted (Definition 3: the fraction
of the Commander's (start, target) transitions on its evaluation trajectories that hold); runs
made with run.eval_variants also get `verify audit --variant NAME` on their final evaluation, and
a table of condition 3 per env x evaluation (summed over seeds).

With --stored FILE:ALGOS, the runs of those algorithms are read from an earlier comparison's
JSON (its per-run summaries, which keep every evaluation's success) instead of run folders: for
baselines whose folders are not at hand. They count in the tables and the targets, are marked
with the file they came from (a figure from older code), and are not drawn.

Prints markdown tables; writes benchmarks/results/star_comparison{tag}.json and, through
`star plot`, the learning curves of all runs (one column per env, mean +- std over seeds, one
colour per algo) and each run's Figure 3 view in benchmarks/results/star_comparison{tag}/.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

from star.report import find_runs, group, group_table, summarize, variant_groups

ROOT = Path(__file__).resolve().parents[1]
TARGETS = {"PointMaze-v0": 0.9, "PointFall-v0": 0.8, "PointMazeCam-v0": 0.7}
ORDER = ["star", "gara", "hiro", "hrac", "lesson"]


EPS = 1e-9  # a mean of per-seed fractions is a float sum: 8 / 10 comes out 0.7999999999999999


def at_least(value: float, target: float) -> bool:
    """value >= target, for means of fractions (so a mean at the target's value meets it)."""
    return value >= target - EPS


def ahead_of(value: float, other: float) -> bool:
    """value > other by more than the float error of a mean (a tie is not ahead)."""
    return value > other + EPS


def audit(run: str, domain: str) -> dict | None:
    js = Path(run) / "audit_history.json"
    if js.exists() and js.stat().st_mtime >= (Path(run) / "log.csv").stat().st_mtime:  # done since the run ended
        snaps = json.loads(js.read_text())["snapshots"]
        return snaps[-1] if snaps else None
    p = subprocess.run([sys.executable, "-m", "verify", "history", run, "--domain", domain, "--force",
                        "--out", str(Path(run) / "audit_history.png"), "--json", str(js)],
                       cwd=ROOT, capture_output=True, text=True)
    if not js.exists():
        print(f"verify history {run}: {p.stderr.strip()[-300:]}", file=sys.stderr)
        return None
    snaps = json.loads(js.read_text())["snapshots"]
    return snaps[-1] if snaps else None


def audit_variant(run: str, name: str, domain: str) -> dict | None:
    """Condition 3's counts on the final evaluation of variant `name` (`verify audit --variant`),
    kept in RUN/audit_final_NAME.json."""
    js = Path(run) / f"audit_final_{name}.json"
    if js.exists() and js.stat().st_mtime >= (Path(run) / "log.csv").stat().st_mtime:
        return json.loads(js.read_text())
    p = subprocess.run([sys.executable, "-m", "verify", "audit", run, "--variant", name, "--domain", domain, "--json"],
                       cwd=ROOT, capture_output=True, text=True)
    try:
        out = json.loads(p.stdout)
    except ValueError:
        print(f"verify audit {run} --variant {name}: {p.stderr.strip()[-300:]}", file=sys.stderr)
        return None
    c3 = [c["verdict"] for c in out["checks"] if c["condition"] == 3]
    res = {"condition_3": {v: c3.count(v) for v in ("holds", "violated", "unknown")},
           "fraction_held": c3.count("holds") / len(c3) if c3 else None}
    js.write_text(json.dumps(res))
    return res


def condition3_table(runs: list[dict]) -> tuple[str, list[dict]]:
    """Condition 3 on the final evaluations, per env x algo x evaluation ("own", then each
    variant), summed over the audited seeds."""
    acc = defaultdict(lambda: {"holds": 0, "violated": 0, "unknown": 0, "seeds": 0})
    for r in runs:
        per = {"own": (r.get("audit_final") or {}).get("condition_3")}
        per |= {k: (v or {}).get("condition_3") for k, v in (r.get("audit_final_variants") or {}).items()}
        for ev, c3 in per.items():
            if c3:
                a = acc[(r["env"], r["algo"], ev)]
                a["seeds"] += 1
                for k in ("holds", "violated", "unknown"):
                    a[k] += c3.get(k, 0)
    lines = ["| env | algo | evaluation | seeds | cond. 3 held / violated / unknown | fraction held |",
             "|---|---|---|---|---|---|"]
    rows = []
    for (env, algo, ev), a in sorted(acc.items(), key=lambda kv: (kv[0][0], kv[0][1], kv[0][2] != "own", kv[0][2])):
        n = a["holds"] + a["violated"] + a["unknown"]
        frac = a["holds"] / n if n else None
        rows.append({"env": env, "algo": algo, "evaluation": ev, **a, "fraction_held": frac})
        lines.append(f"| {env} | {algo.upper()} | {ev} | {a['seeds']} | {a['holds']} / {a['violated']} / "
                     f"{a['unknown']} | {'-' if frac is None else f'{frac:.2f}'} |")
    return "\n".join(lines), rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("roots", nargs="+")
    ap.add_argument("--audit", action="store_true", help="run verify history on the STAR and GARA runs")
    ap.add_argument("--domain", default="deeppoly", help="domain of the audit (verify's default)")
    ap.add_argument("--tag", default="")
    ap.add_argument("--no-plot", action="store_true")
    ap.add_argument("--stored", action="append", default=[], metavar="FILE:ALGOS",
                    help="runs of ALGOS (comma-separated) from an earlier star_comparison JSON")
    a = ap.parse_args(argv)
    runs = [summarize(run) for r in a.roots for run in find_runs(r) if (run / "log.csv").exists()]
    stored = []
    for spec in a.stored:
        path, _, algos = spec.rpartition(":")
        if not path or not algos:
            ap.error(f"--stored {spec!r}: expected FILE:ALGOS, e.g. benchmarks/results/star_comparison_80k.json:hiro,hrac")
        try:
            old = json.loads(Path(path).read_text())["runs"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            ap.error(f"--stored {path}: not a star_comparison JSON ({type(e).__name__}: {e})")
        keep = set(algos.split(","))
        stored += [{**r, "stored_from": path} for r in old if r.get("algo") in keep]
        print(f"stored: {sum(r.get('algo') in keep for r in old)} runs of {algos} from {path}", file=sys.stderr)
    runs += stored
    for r in runs:
        if not r["complete"]:
            print(f"left out (still running or stopped early): {r['run']} at {r['steps']} steps", file=sys.stderr)
    runs = [r for r in runs if r["complete"]]
    groups = defaultdict(list)
    for r in runs:
        groups[(r["env"], r["algo"])].append(r)
    if a.audit:
        for r in runs:
            if r["algo"] in ("star", "gara"):
                r["audit_final"] = audit(r["run"], a.domain)
                if r.get("variants") and "stored_from" not in r:
                    r["audit_final_variants"] = {v: audit_variant(r["run"], v, a.domain) for v in r["variants"]}

    envs = sorted({e for e, _ in groups}, key=lambda e: list(TARGETS).index(e) if e in TARGETS else 99)
    table = {(g["env"], g["algo"]): (g["mean"], g["std"], g["late"]) for g in group(runs)}
    print(group_table(group(runs)))  # the table `star report` writes
    for path in sorted({r["stored_from"] for r in stored}):
        algos = sorted({r["algo"].upper() for r in stored if r["stored_from"] == path})
        print(f"\n{', '.join(algos)}: stored runs from {path}, older code than these runs (docs/results.md names its commit)")
    print()
    print("| env | algo | seed | steps | boxes | analysed pairs | splits | final audit: cond. 3 held / violated / unknown |")
    print("|---|---|---|---|---|---|---|---|")
    for r in sorted(runs, key=lambda r: (envs.index(r["env"]), ORDER.index(r["algo"]) if r["algo"] in ORDER else 9, r["seed"])):
        if r["algo"] not in ("star", "gara"):
            continue
        au = r.get("audit_final")
        c3 = (au or {}).get("condition_3") or {}
        cell = "-" if not au else (f"{c3.get('holds', 0)} / {c3.get('violated', 0)} / {c3.get('unknown', 0)}"
                                   + (f" ({au['fraction_held']:.2f})" if au.get("fraction_held") is not None else ""))
        print(f"| {r['env']} | {r['algo'].upper()} | {r['seed']} | {r['steps']} | {r['boxes']} | "
              f"{r['analysed_pairs']} | {r['splits']} | {cell} |")
    print()
    verdicts = {}
    ahead = 0
    for env in envs:
        if (env, "star") not in table:
            continue
        m, _, lates = table[(env, "star")]
        base = {al: table[(env, al)][0] for e, al in table if e == env and al != "star"}
        is_ahead = bool(base) and all(ahead_of(m, v) for v in base.values())
        ahead += is_ahead
        coll = sum(r["collapse"] for r in groups[(env, "star")])
        verdicts[env] = {"target": TARGETS.get(env), "mean": m, "met": at_least(m, TARGETS.get(env, 0)),
                         "min_seed": min(lates), "no_seed_below_0.6": at_least(min(lates), 0.6),
                         "late_collapses": coll, "ahead_of_every_baseline": is_ahead,
                         "best_baseline": max(base.items(), key=lambda kv: kv[1]) if base else None}
        print(f"- STAR on {env}: late {m:.2f} (target {TARGETS.get(env)}: {'met' if verdicts[env]['met'] else 'missed'}), "
              f"lowest seed {min(lates):.2f}, {coll} late collapse(s), "
              f"{'ahead of' if is_ahead else 'not ahead of'} every baseline"
              + (f" (best baseline {verdicts[env]['best_baseline'][0].upper()} {verdicts[env]['best_baseline'][1]:.2f})" if base else ""))
    print(f"- STAR ahead of every baseline on {ahead} of {len(verdicts)} tasks (target: at least 2)")
    variants = variant_groups(runs)
    if variants:
        print("\nEvaluation variants (the same runs, each evaluation repeated under other Commander decision rules):\n")
        print(group_table(variants))
    cond3 = []
    if a.audit:
        text, cond3 = condition3_table(runs)
        print("\nCondition 3 on the final evaluations (Definition 3; summed over seeds):\n")
        print(text)
    out = ROOT / "benchmarks" / "results" / f"star_comparison{a.tag}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    part = out.with_name(out.name + ".part")  # atomic: a reader never sees half a file
    part.write_text(json.dumps({"roots": a.roots, "runs": runs, "star": verdicts,
                                "star_ahead_on": ahead, "variants": variants, "condition_3": cond3}, indent=1))
    part.replace(out)
    print(f"\nwrote {out}")
    if not a.no_plot:  # one figure, one column per env (the paper's Figure 2 layout), plus Figure 3 views
        subprocess.run([sys.executable, "-m", "star", "plot", *[r["run"] for r in runs if "stored_from" not in r], "--out",
                        str(out.with_suffix(""))], cwd=ROOT, check=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
