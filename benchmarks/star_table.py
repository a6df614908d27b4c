"""Print a markdown table of success at given steps for the runs under a folder (log.csv)."""
import csv
import sys
from collections import defaultdict
from pathlib import Path

root = Path(sys.argv[1])
steps = [int(s) for s in (sys.argv[2] if len(sys.argv) > 2 else "5000,10000,15000,20000").split(",")]
extra = [Path(p) for p in sys.argv[3:]]
groups = defaultdict(list)
for log in sorted(list(root.glob("*/log.csv")) + [p / "log.csv" for p in extra]):
    import json
    cfg = json.loads((log.parent / "config.json").read_text())["config"]["run"]
    rows = {int(float(r["step"])): float(r["success"]) for r in csv.DictReader(open(log))}
    groups[(cfg["env_id"], cfg["algo"])].append((cfg["seed"], rows))
print("| env | algo | seeds | " + " | ".join(f"{s // 1000}k" for s in steps) + " |")
print("|---|---|---|" + "---|" * len(steps))
for (env, algo), runs in sorted(groups.items()):
    cells = []
    for s in steps:
        v = [r[s] for _, r in runs if s in r]
        cells.append(" ".join(f"{x:.1f}" for x in v) if v else "-")
    print(f"| {env} | {algo.upper()} | {','.join(str(sd) for sd, _ in runs)} | " + " | ".join(cells) + " |")
