"""`star report DIR`: the results of the runs in a folder (a sweep's --out, or any folder of star
runs): per env x algorithm the late success of each seed and its mean +- std, per run its
numbers, and the learning curves in the layout of the paper's Figure 2.

    DIR/results.json         {"star_report": 1, "groups": [...], "runs": [...], "left_out": [...], "failed": [...]}
    DIR/results.md           the two tables (also printed), the runs left out and the failed ones
    DIR/learning_curves.png  one panel per env, per algorithm the mean success over its seeds and
                             one standard deviation around it (star.plot.learning_curves)

"Late" success is the mean success over the evaluations in the last 40% of a run (at least
one evaluation): the paper compares the algorithms late in training, and one evaluation (5
episodes on the point twins) is too noisy a figure on its own. Only complete runs (log.csv
reaching config.json's run.steps) enter the tables and the figure; the others are listed as
left out with their step, and a sweep's failed runs with their error.

What is ours in DIR (`folder_kind`): star runs (subfolders holding our config.json), the files
above, sweep.json (star sweep's record), locks and atomic writes' temporary files, and folders of
`star plot`'s figures only (older benchmarks/star_learning.py runs left one per env). results.json
and sweep.json carry a mark; results.md and learning_curves.png are ours only beside our
results.json. Anything else makes DIR someone else's: never written into.
"""
from __future__ import annotations

import json
import statistics
from collections import defaultdict
from pathlib import Path

import envs
from reach.files import json_loads
from .algos import ALGOS
from .run import LOCK, RunDir, RunDirError, atomic_write_text

__all__ = ["LATE_FRACTION", "late_success", "late_collapse", "summarize", "variant_groups", "group_table",
           "find_runs", "group", "markdown", "write_report", "folder_kind", "check_folder", "REPORT_FILES", "SWEEP_FILE",
           "MARK", "SWEEP_MARK"]

LATE_FRACTION = 0.4
MARK, SWEEP_MARK = "star_report", "star_sweep"  # the keys that mark results.json and sweep.json as ours
SWEEP_FILE = "sweep.json"
REPORT_FILES = ("results.json", "results.md", "learning_curves.png")
_ENV_ORDER, _ALGO_ORDER = list(envs.ENV_IDS), list(ALGOS)


def _mean(xs) -> float:
    return sum(xs) / len(xs) if xs else float("nan")


def late_success(success: list[float], fraction: float = LATE_FRACTION) -> float:
    """The mean of the last `fraction` of the evaluations (rounded, at least one): the "late"
    success. NaN for a run with no evaluation."""
    n = len(success)
    return _mean(success[n - max(1, round(fraction * n)):]) if n else float("nan")


def _number(x):
    """A log.csv value for JSON: whole numbers as int, NaN (a column a run does not log) as None."""
    if x is None or x != x:
        return None
    return int(x) if float(x).is_integer() else x


def _middle_and_last20(success: list[float]) -> tuple[float, float]:
    """The mean success over the middle 20% of the evaluations (at least the middle one) and over
    the last 20% (at least the last one); NaN for a run with no evaluation."""
    n = len(success)
    mid = success[int(0.4 * n):int(0.6 * n)] or success[n // 2:n // 2 + 1]
    return _mean(mid), (_mean(success[n - max(1, round(0.2 * n)):]) if n else float("nan"))


def late_collapse(success: list[float]) -> bool:
    """A late collapse: the last 20% of the evaluations below the middle 20%."""
    mid, last20 = _middle_and_last20(success)
    return bool(success) and last20 < mid


def summarize(run: RunDir) -> dict:
    """One run's numbers from its config.json and log.csv (RunDirError if unreadable): its
    success at every evaluation, the late success, the middle 20% and last 20% of evaluations (a
    "late collapse" is the last 20% below the middle 20%), the refinement counters of its
    last evaluation, and (with run.eval_variants) each variant's success and late success."""
    cfg = run.read_config()
    rows = run.read_log() if (run / "log.csv").exists() else []
    succ = [r["success"] for r in rows]
    n = len(succ)
    mid, last20 = _middle_and_last20(succ)
    last = rows[-1] if rows else {}
    step = int(last.get("step", 0))
    # run.eval_variants: each variant's success at the same evaluations (log columns success_NAME)
    names = [k.removeprefix("success_") for k in (rows[0] if rows else {}) if k.startswith("success_")]
    variants = {}
    for nm in names:
        vs = [r[f"success_{nm}"] for r in rows]
        variants[nm] = {"success": vs, "late": late_success(vs), "collapse": late_collapse(vs)}
    return {"run": str(run.path), "name": run.path.name, "env": cfg.run.env_id, "algo": cfg.run.algo,
            "seed": cfg.run.seed, "budget": cfg.run.steps, "steps": step, "complete": step >= cfg.run.steps,
            "evaluations": n, "eval_steps": [int(r["step"]) for r in rows], "success": succ,
            "late": late_success(succ), "middle20": mid, "last20": last20,
            "collapse": late_collapse(succ), "last_success": succ[-1] if succ else float("nan"),
            **{k: _number(last.get(k)) for k in ("boxes", "analysed_pairs", "splits", "wall_s")},
            **({"variants": variants} if variants else {})}


def find_runs(root) -> list[RunDir]:
    """The star runs directly under `root` (subfolders holding our config.json), by name."""
    root = Path(root)
    return [RunDir(p) for p in sorted(root.iterdir()) if p.is_dir() and RunDir(p).kind() == "run"]


def _order(s: dict):
    env, algo = s["env"], s["algo"]
    return (_ENV_ORDER.index(env) if env in _ENV_ORDER else len(_ENV_ORDER), env,
            _ALGO_ORDER.index(algo) if algo in _ALGO_ORDER else len(_ALGO_ORDER), algo)


def group(summaries: list[dict]) -> list[dict]:
    """Per env x algorithm (envs and algorithms in the packages' order), over its complete runs:
    the seeds, their late success, its mean and its standard deviation over seeds (the sample
    one, n - 1; 0 for one seed), and how many runs collapsed late."""
    groups = defaultdict(list)
    for s in summaries:
        if s["complete"]:
            groups[(s["env"], s["algo"])].append(s)
    out = []
    for (env, algo), rs in sorted(groups.items(), key=lambda kv: _order(kv[1][0])):
        out.append({"env": env, "algo": algo, **_over_seeds(rs)})
    return out


def _over_seeds(rs: list[dict]) -> dict:
    """Runs' summaries (one per seed) as a group's figures: seeds, late per seed, mean, std (the
    sample one; 0 for one seed), late collapses, runs."""
    rs = sorted(rs, key=lambda r: r["seed"])
    lates = [r["late"] for r in rs]
    return {"seeds": [r["seed"] for r in rs], "late": lates, "mean": _mean(lates),
            "std": statistics.stdev(lates) if len(lates) > 1 else 0.0,
            "collapses": sum(r["collapse"] for r in rs), "runs": len(rs)}


def group_table(groups: list[dict]) -> str:
    """`group`'s rows (or `variant_groups`', with their evaluation column) as a markdown table."""
    ev = bool(groups) and "evaluation" in groups[0]
    lines = [f"| env | algo | {'evaluation | ' if ev else ''}seeds | late success per seed (last 40% of evaluations) "
             f"| mean +- std | late collapses |", "|---|---|---|---|---|---|" + ("---|" if ev else "")]
    for g in groups:
        lines.append(f"| {g['env']} | {g['algo'].upper()} | {g['evaluation'] + ' | ' if ev else ''}"
                     f"{','.join(map(str, g['seeds']))} | {' '.join(f'{x:.2f}' for x in g['late'])} | "
                     f"{g['mean']:.2f} +- {g['std']:.2f} | {g['collapses']} of {g['runs']} |")
    return "\n".join(lines)


def variant_groups(summaries: list[dict]) -> list[dict]:
    """For runs made with run.eval_variants: per env x algorithm x evaluation ("own": the run's
    evaluation, then each variant by name), over the complete runs, what `group` gives: the seeds,
    their late success, mean, std and late collapses. The same runs and episodes, other decision
    rules: a paired comparison, seed for seed. [] when no run has variants."""
    rows = []
    for s in summaries:
        if not s["complete"] or not s.get("variants"):
            continue
        rows.append({**s, "algo": (s["algo"], "own")})
        rows += [{**s, "algo": (s["algo"], name), "late": v["late"], "collapse": v["collapse"]}
                 for name, v in s["variants"].items()]
    groups = defaultdict(list)
    for r in rows:
        groups[(r["env"], *r["algo"])].append(r)
    out = []
    for (env, algo, ev), rs in sorted(groups.items(), key=lambda kv: (*_order({**kv[1][0], "algo": kv[0][1]}),
                                                                      kv[0][2] != "own", kv[0][2])):
        out.append({"env": env, "algo": algo, "evaluation": ev, **_over_seeds(rs)})
    return out


def _cell(x) -> str:
    return "-" if x is None else str(x)


def run_table(summaries: list[dict]) -> str:
    lines = ["| env | algo | seed | steps | evaluations | late success | last success | boxes | analysed pairs "
             "| splits |", "|---|---|---|---|---|---|---|---|---|---|"]
    for s in sorted((s for s in summaries if s["complete"]), key=lambda s: (*_order(s), s["seed"])):
        lines.append(f"| {s['env']} | {s['algo'].upper()} | {s['seed']} | {s['steps']} | {s['evaluations']} | "
                     f"{s['late']:.2f} | {s['last_success']:.2f} | {_cell(s['boxes'])} | "
                     f"{_cell(s['analysed_pairs'])} | {_cell(s['splits'])} |")
    return "\n".join(lines)


def markdown(summaries: list[dict], failed: dict[str, str] | None = None) -> str:
    """The report as markdown: the table per env x algorithm, the table per run, then the runs
    left out (incomplete) and the failed ones (`failed`: run name -> error)."""
    parts = [group_table(group(summaries)), run_table(summaries)]
    variants = variant_groups(summaries)
    if variants:
        parts.append("Evaluation variants (run.eval_variants: the same runs, each evaluation repeated under "
                     "other Commander decision rules):\n\n" + group_table(variants))
    left = [f"- {s['name']}: at step {s['steps']} of {s['budget']}" for s in summaries if not s["complete"]]
    if left:
        parts.append("Left out (not complete):\n" + "\n".join(left))
    if failed:
        parts.append("Failed:\n" + "\n".join(f"- {name}: {err}" for name, err in sorted(failed.items())))
    return "\n\n".join(parts) + "\n"


def _no_nan(x):
    """`x` with NaN (no evaluation, a column not logged) as None: results.json is strict JSON."""
    if isinstance(x, float) and x != x:
        return None
    if isinstance(x, dict):
        return {k: _no_nan(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_no_nan(v) for v in x]
    return x


def _read_marked(path: Path, mark: str) -> dict | None:
    """The JSON object in `path` if it carries `mark` (one of our files), else None."""
    try:
        d = json_loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    return d if isinstance(d, dict) and mark in d else None


def folder_kind(root) -> tuple[str, str | None]:
    """What `root` is for star sweep and star report: ("absent" | "file" | "empty" | "runs" |
    "foreign", the first entry that is not ours, for "foreign"). "runs": everything in it is ours
    (see the module's docstring), whether or not it holds a run yet."""
    root = Path(root)
    if not root.exists():
        return "absent", None
    if not root.is_dir():
        return "file", None
    names = sorted(p.name for p in root.iterdir()
                   if p.name != LOCK and not (p.name.startswith(".") and p.name.endswith(".tmp")))
    if not names:
        return "empty", None
    ours = {SWEEP_FILE: SWEEP_MARK, "results.json": MARK}
    for name in names:
        p = root / name
        if name in ours and p.is_file():
            if _read_marked(p, ours[name]) is None:
                return "foreign", name
        elif name in REPORT_FILES and p.is_file():
            if "results.json" not in names:
                return "foreign", name
        elif not (p.is_dir() and (RunDir(p).kind() in ("run", "empty") or _plot_folder(p))):
            return "foreign", name
    return "runs", None


def _plot_folder(p: Path) -> bool:
    """A folder holding only `star plot`'s figures, as benchmarks/star_learning.py left one per env
    beside its runs before it became a sweep: read by nobody here, never written into."""
    names = [q.name for q in p.iterdir()]
    return bool(names) and all(n == "learning_curves.png" or (n.startswith("figure3_") and n.endswith(".png"))
                               for n in names)


def check_folder(root, what: str) -> None:
    """RunDirError, saying what to do, unless `root` is a folder star may write results into."""
    kind, entry = folder_kind(root)
    if kind == "file":
        raise RunDirError(f"{root} is a file, not a folder of runs")
    if kind == "foreign":
        if RunDir(root).kind() == "run":
            raise RunDirError(f"{root} is one star run, not a folder of runs; {what} takes the folder that holds "
                              f"runs (a sweep's --out), e.g. {Path(root).parent}")
        raise RunDirError(f"{root} holds {entry!r}, which is not star's (a star run folder, sweep.json or the "
                          f"report's files); {what} never writes into someone else's folder: give another one")


def write_report(root, failed: dict[str, str] | None = None) -> tuple[str, list[Path]]:
    """The report of the runs under `root` written into it (results.json, results.md and, when
    some run is complete, learning_curves.png, each atomically); returns the markdown and the
    files written. RunDirError if `root` is not ours (`check_folder`) or holds no run."""
    from .plot import learning_curves  # matplotlib: only when a report is drawn
    root = Path(root)
    check_folder(root, "star report")
    if not root.exists():
        raise RunDirError(f"{root}: no such folder")
    runs = find_runs(root) if root.is_dir() else []
    if not runs:
        raise RunDirError(f"{root}: no star runs in it (a sweep's --out holds one folder per run); "
                          "run star sweep SPEC --out DIR first")
    summaries = [summarize(r) for r in runs]
    if failed is None:
        sweep = _read_marked(root / SWEEP_FILE, SWEEP_MARK) or {}
        failed = {name: r.get("error", "") for name, r in (sweep.get("runs") or {}).items()
                  if isinstance(r, dict) and r.get("status") == "failed"}
    text = markdown(summaries, failed)
    data = {MARK: 1, "late_fraction": LATE_FRACTION, "groups": group(summaries), "runs": summaries,
            **({"variant_groups": vg} if (vg := variant_groups(summaries)) else {}),
            "left_out": [s["name"] for s in summaries if not s["complete"]], "failed": failed}
    atomic_write_text(root / "results.json", json.dumps(_no_nan(data), indent=1, allow_nan=False))
    atomic_write_text(root / "results.md", text)
    files = [root / "results.json", root / "results.md"]
    complete = [r for r, s in zip(runs, summaries) if s["complete"]]
    if complete:
        files.append(learning_curves(complete, root, curves=("success",)))
    return text, files

