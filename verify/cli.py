"""`verify`: audit a STAR run and decide network properties from the command line.

    verify pair RUN --from I --to J [--domain D]     Definition 1 for (G_I, G_J)
    verify audit RUN [--domain D] [--json]           Definition 3, condition by condition
    verify history RUN [--domain D] [--out PNG]      Definition 3 at each saved snapshot, charted
    verify bounds MODEL --box BOX [--domain D ...]   output bounds per domain, timed
    verify vnnlib MODEL.onnx PROP.vnnlib [--timeout S] [--result FILE]
    verify batch INSTANCES.csv [--root DIR] [--out results.csv] [--timeout-scale F]   a benchmark, one process

Exit codes: 0 every check holds / unsat; 1 some check violated / sat; 2 unknown or timeout;
3 bad input (a one-line `verify: error: FILE: problem` on stderr, never a traceback). `batch`
combines its rows the same way (an `error` row, a broken instance, counts as undecided: 2); 3 is
for the batch itself (its instances file, --out).
"""

from __future__ import annotations

# Only the standard library at the top: `verify --help` and usage errors must not wait for torch
# (2-4 s on a busy machine). Each command imports what it needs when it runs
# (tests/verify/test_startup.py holds this).
import argparse
import io
import json
import math
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

EXIT_HOLDS, EXIT_VIOLATED, EXIT_UNKNOWN, EXIT_BAD_INPUT = 0, 1, 2, 3
EXIT_INTERNAL = 4  # a bug: never Python's own 1 for an uncaught exception, which would read as "violated"
_EXIT = {"holds": EXIT_HOLDS, "unsat": EXIT_HOLDS, "violated": EXIT_VIOLATED, "sat": EXIT_VIOLATED}


class InputError(Exception):
    """A user mistake: reported as one line, exit code 3."""


def _bad_input_types() -> tuple[type, ...]:
    """The exceptions that mean bad input (exit 3, one line), imported only once one is raised."""
    from reach import NetworkFormatError
    from reach.vnnlib import VnnlibError

    from .decide import InstanceError
    from .run import RunFormatError
    return InputError, RunFormatError, NetworkFormatError, VnnlibError, InstanceError


class _Formatter(argparse.HelpFormatter):
    """Fills "{domains}" and "{splits}" in an option's help when the help is printed, so that
    building the parser imports nothing from reach (and so no torch)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "{domains}" in text:
            import reach
            text = text.replace("{domains}", ", ".join(sorted(reach.DOMAINS)))
        if "{splits}" in text:
            from reach.bab import CHECK_SPLITS
            text = text.replace("{splits}", ", ".join(CHECK_SPLITS))
        return text


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", _Formatter)
        super().__init__(*args, **kwargs)

    def error(self, message):  # argparse exits 2 on usage errors; 2 means "unknown" here
        self.print_usage(sys.stderr)
        print(f"verify: error: {message}", file=sys.stderr)
        sys.exit(EXIT_BAD_INPUT)


def _domain(name: str) -> str:
    import reach

    if name not in reach.DOMAINS:
        raise argparse.ArgumentTypeError(reach.DOMAINS.unknown(name))
    return name


def _positive(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {s!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {s!r}")
    return v


def _whole_at_least(lo: int):
    """An argparse type: a whole number >= lo."""
    def parse(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {s!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"expected a whole number >= {lo}, got {s!r}")
        return v
    return parse


_positive_int = _whole_at_least(1)
_count = _whole_at_least(0)


def _number_in(lo: float, hi: float, what: str):
    """An argparse type: a finite float in [lo, hi] (NaN and infinities refused)."""
    def parse(s: str) -> float:
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {s!r}") from None
        if not (math.isfinite(v) and lo <= v <= hi):
            raise argparse.ArgumentTypeError(f"expected {what}, got {s!r}")
        return v
    return parse


_ratio = _number_in(0.0, 1.0, "a ratio in [0, 1]")
_share = _number_in(0.0, 1.0, "a share of the time in [0, 1]")
_epsilon = _number_in(0.0, math.inf, "a finite number >= 0")
_factor = _number_in(math.nextafter(0.0, 1.0), math.inf, "a finite factor > 0")


def _exit_of(verdicts: list[str]) -> int:
    if any(v in ("violated", "sat") for v in verdicts):
        return EXIT_VIOLATED
    if all(v in ("holds", "unsat") for v in verdicts):
        return EXIT_HOLDS
    return EXIT_UNKNOWN


def _table(rows: list[list[str]]) -> str:
    """Rows of cells, every column but the last padded to its widest cell."""
    if not rows:
        return ""
    ncol = max(len(r) for r in rows)
    widths = [max(len(r[c]) for r in rows if c < len(r)) for c in range(ncol - 1)]
    out = []
    for r in rows:
        cells = [c.ljust(widths[i]) if i < len(r) - 1 else c for i, c in enumerate(r)]
        out.append("  ".join(cells).rstrip())
    return "\n".join(out)


def _split(name: str) -> str:
    from reach.bab import CHECK_SPLITS

    if name not in CHECK_SPLITS:
        raise argparse.ArgumentTypeError(f"unknown split {name!r}; choose one of {', '.join(CHECK_SPLITS)}")
    return name


def _vec(v) -> list[float]:
    import torch

    return [float(x) for x in torch.as_tensor(v).reshape(-1).tolist()]


def _fmt(v) -> str:
    return "(" + ", ".join(f"{x:.6g}" for x in _vec(v)) + ")"


# ---------------------------------------------------------------------------------------- pair
def _pair_result(run, i: int, j: int, args):
    from . import definitions as defs

    part = run.partition
    for k in (i, j):
        if not 0 <= k < len(part):
            raise InputError(f"{run.path / 'partition.json'}: no partition {k} (it has {len(part)} boxes, 0..{len(part) - 1})")
    return defs.pairwise_reachability(
        run.model, part.box(i), part.box(j), args.domain, timeout=args.timeout, max_leaves=args.max_leaves,
        tau1=args.tau1, tau2=args.tau2,
    )


def _pair_detail(r, i: int, j: int) -> str:
    if r.verdict == "holds":
        return f"F_k(psi, G_{j}) in G_{j} for every psi in G_{i} (proved)"
    if r.verdict == "violated":
        return f"psi = {_fmt(r.state)} in G_{i} predicts {_fmt(r.successor)} outside G_{j}"
    return r.note or "neither proved nor refuted within the limits"


def _ratio_detail(r, i: int, j: int, tau1: float, tau2: float) -> str:
    vol = ", ".join(f"{k} {100 * v:.1f}%" for k, v in sorted(r.volumes.items()))
    return (f"V(F(G_{i}) ∩ G_{j}) / V(F(G_{i})) = {r.ratio:.4f} (tau1 {tau1}, tau2 {tau2}); "
            f"share of V(G_{i}) by leaf verdict: {vol or 'none'}")


def _pair_json(r, i: int, j: int) -> dict:
    return {
        "from": i, "to": j, "verdict": r.verdict,
        "state": _vec(r.state) if r.state is not None else None,
        "successor": _vec(r.successor) if r.successor is not None else None,
        "output_bounds": r.output_bounds.to_dict() if r.output_bounds is not None else None,
        "ratio": r.ratio, "ratio_verdict": r.ratio_verdict, "volume_fractions": r.volumes,
        "seconds": r.seconds, "note": r.note,
        "stats": {k: v for k, v in r.stats.items() if isinstance(v, (int, float, str, bool))},
    }


def cmd_pair(args) -> int:
    from . import definitions as defs
    from .run import load_run

    run = load_run(args.run, need_goals=False)
    # Definition 1 is about the abstract states of a partition: overlapping boxes are bad input
    # here (`verify audit` reports them as condition (1) instead)
    rep = defs.partition_check(run.partition.boxes, run.partition.low, run.partition.high)
    if rep.overlaps:
        raise InputError(f"{run.path / 'partition.json'}: not a partition: {rep.describe()}")
    r = _pair_result(run, args.from_, args.to, args)
    if args.json:
        print(json.dumps({"domain": args.domain, **_pair_json(r, args.from_, args.to)}, indent=2))
    else:
        head = f"G_{args.from_} -> G_{args.to}"
        print(_table([
            ["reachability", head, r.verdict, _pair_detail(r, args.from_, args.to)],
            ["ratio", head, r.ratio_verdict or "-", _ratio_detail(r, args.from_, args.to, args.tau1, args.tau2)],
            ["time", "", f"{r.seconds:.3f} s", f"domain {args.domain}"],
        ]))
    return _EXIT.get(r.verdict, EXIT_UNKNOWN)


# ---------------------------------------------------------------------------------------- audit
READINGS = {  # condition (3)'s pairs, by what the run saved (docs/verify.md, Definition 3)
    "start_target": "(start, target) of each Commander decision",
    "consecutive_goals": "consecutive goals (no 'starts' saved: an older run)",
    "mixed": "(start, target) where 'starts' are saved, else consecutive goals",
}


@dataclass
class Audit:
    """Definition 3 on one run: one row per check, and which pairs condition (3) checked."""

    checks: list[dict]
    reading: str | None  # a READINGS key; None when the run has no episode

    def counts(self, condition: int | None = None) -> dict[str, int]:
        verdicts = [c["verdict"] for c in self.checks if condition is None or c["condition"] == condition]
        return {v: verdicts.count(v) for v in ("holds", "violated", "unknown")}

    @property
    def exit_code(self) -> int:
        return _exit_of([c["verdict"] for c in self.checks])


def audit_run(run, args) -> Audit:
    """Every check of Definition 3 on a loaded run, with the options of `verify audit` in args
    (domain, timeout, max_leaves, tau1, tau2, max_epsilon). Each distinct pair is decided once."""
    from . import definitions as defs

    part = run.partition
    checks: list[dict] = []

    def add(cond: int, what: str, verdict: str, detail: str, **data):
        checks.append({"condition": cond, "check": what, "verdict": verdict, "detail": detail, **data})

    rep = defs.partition_check(part.boxes, part.low, part.high)
    add(1, "partition", "holds" if rep.holds else "violated", rep.describe(part.names),
        overlaps=[[i, j] for i, j, _ in rep.overlaps], outside=rep.outside,
        gap=rep.gap.to_dict() if rep.gap is not None else None)

    if not run.episodes:
        add(2, "trajectories", "unknown", "goal_sequences.json holds no episode: conditions 2-4 not checked")
    pairs_done: dict[tuple[int, int], defs.PairResult] = {}
    readings = set()
    for e, ep in enumerate(run.episodes):
        traj = defs.abstract_trajectory(ep.goals)
        of = f"{len(traj)} goals ({len(ep.goals)} Commander decisions)"
        rep2 = defs.distinct_goals(traj)
        if rep2:
            a, b, g = rep2[0]
            add(2, f"ep {e} goals", "violated", f"{of}: partition {g} is goal {a} and again goal {b}" +
                (f" (+{len(rep2) - 1} more repeats)" if len(rep2) > 1 else ""), episode=e, repeats=rep2,
                trajectory=traj)
        else:
            add(2, f"ep {e} goals", "holds", f"{of}, distinct partitions", episode=e, trajectory=traj)
        if ep.starts is not None:
            reading, pairs = "start_target", defs.commander_transitions(ep.starts, ep.goals)
        else:
            reading, pairs = "consecutive_goals", defs.consecutive_goals(traj)
        readings.add(reading)
        for i, j in pairs:
            if (i, j) not in pairs_done:
                pairs_done[(i, j)] = _pair_result(run, i, j, args)
            r = pairs_done[(i, j)]
            add(3, f"ep {e} {i} -> {j}", r.verdict, _pair_detail(r, i, j), episode=e, reading=reading,
                pair=_pair_json(r, i, j))
        if ep.goals:
            if ep.task_goal is None:
                add(4, f"ep {e} reward", "unknown", "no task_goal saved for this episode", episode=e)
            else:
                g = ep.goals[-1]
                rb = defs.reward_epsilon(part.box(g), ep.task_goal, ep.final_state_psi)
                bad = args.max_epsilon is not None and rb.epsilon > args.max_epsilon
                limit = f" > --max-epsilon {args.max_epsilon}" if bad else (
                    f" <= --max-epsilon {args.max_epsilon}" if args.max_epsilon is not None else "")
                add(4, f"ep {e} reward", "violated" if bad else "holds",
                    f"epsilon = {rb.epsilon:.6g}{limit} on G_{g} (r in [{rb.r_range[0]:.6g}, {rb.r_range[1]:.6g}], "
                    f"reference: {rb.reference})", episode=e, goal=g, epsilon=rb.epsilon, r_range=list(rb.r_range))
    reading = readings.pop() if len(readings) == 1 else ("mixed" if readings else None)
    return Audit(checks, reading)


_OVERALL = {EXIT_HOLDS: "reachability-aware", EXIT_VIOLATED: "NOT reachability-aware", EXIT_UNKNOWN: "undecided"}


def cmd_audit(args) -> int:
    from .run import load_run

    run = load_run(args.run, variant=args.variant)
    a = audit_run(run, args)
    counts, code = a.counts(), a.exit_code
    if args.json:
        print(json.dumps({"run": str(run.path), "variant": args.variant, "domain": args.domain,
                          "condition_3_reading": a.reading,
                          "checks": a.checks, "summary": counts, "exit_code": code}, indent=2))
    else:
        rows = [[f"({c['condition']})", c["check"], c["verdict"], c["detail"]] for c in a.checks]
        print(_table(rows))
        reading = f"; condition (3) on {READINGS[a.reading]}" if a.reading else ""
        print(f"summary: {len(a.checks)} checks: {counts['holds']} hold, {counts['violated']} violated, "
              f"{counts['unknown']} unknown; abstraction {_OVERALL[code]} (domain {args.domain}){reading}")
    return code


# ---------------------------------------------------------------------------------------- history
def _history_row(step: int, run, a: Audit) -> dict:
    c3 = a.counts(3)
    n = sum(c3.values())
    succ = [ep.success for ep in run.episodes if ep.success is not None]
    return {"step": step, "boxes": len(run.partition), "condition_3": c3,
            "fraction_held": c3["holds"] / n if n else None, "success": sum(succ) / len(succ) if succ else None,
            "condition_3_reading": a.reading, "summary": a.counts(), "exit_code": a.exit_code}


def _new_file(path: Path, force: bool) -> Path:
    """A path this command may write: refused if something is there, unless --force."""
    if path.is_dir():
        raise InputError(f"{path}: is a directory; give a file path")
    if path.exists() and not force:
        raise InputError(f"{path}: already exists; give --force to overwrite it, or another path")
    return path


def _chart_format(path: Path) -> str:
    fmt = path.suffix.lstrip(".").lower()
    if fmt not in ("png", "pdf", "svg"):
        raise InputError(f"{path}: the chart is written as .png, .pdf or .svg, not {path.suffix or 'without a suffix'}")
    return fmt


def _draw_history(rows: list[dict], path: Path, title: str) -> bool:
    """Condition (3)'s held / violated / unknown counts against steps, the fraction held on a
    second axis. False (nothing written) without matplotlib."""
    try:
        from matplotlib.figure import Figure  # the Agg canvas, no pyplot: no global backend state
    except ImportError:
        return False
    steps = [r["step"] for r in rows]
    fig = Figure(figsize=(7.5, 4.2), layout="constrained")
    ax = fig.add_subplot()
    for verdict, colour in (("holds", "tab:green"), ("violated", "tab:red"), ("unknown", "tab:gray")):
        ax.plot(steps, [r["condition_3"][verdict] for r in rows], marker="o", color=colour, label=verdict)
    ax.set_xlabel("training step")
    ax.set_ylabel("condition (3) checks")
    ax.set_ylim(bottom=0)
    ax.yaxis.get_major_locator().set_params(integer=True)
    frac = ax.twinx()
    frac.plot(steps, [math.nan if r["fraction_held"] is None else r["fraction_held"] for r in rows], ls="--",
              marker=".", color="tab:blue", label="fraction held")
    frac.set_ylim(0, 1.05)
    frac.set_ylabel("fraction of condition (3) checks held")
    handles = ax.get_legend_handles_labels()[0] + frac.get_legend_handles_labels()[0]
    ax.legend(handles=handles, loc="best", fontsize="small")
    ax.set_title(title, fontsize="medium")
    from reach.files import atomic_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, format=_chart_format(path), dpi=120)
    atomic_write_bytes(path, buf.getvalue())
    return True


def cmd_history(args) -> int:
    from reach.files import atomic_write_text

    from .run import RunFormatError, load_run, snapshots

    run_dir = Path(args.run)
    if not run_dir.is_dir():
        raise RunFormatError(run_dir, "no such run directory" if not run_dir.exists() else "not a directory")
    snaps = snapshots(run_dir)
    if not snaps:
        raise InputError(f"{run_dir / 'snapshots'}: no step_*/ snapshot (saved by an older star, or by an algorithm "
                         "without a partition); `verify audit` checks the run's final files")
    out = _new_file(Path(args.out) if args.out else run_dir / "audit_history.png", args.force)
    _chart_format(out)
    js = _new_file(Path(args.json) if args.json else out.with_suffix(".json"), args.force)
    if js.resolve() == out.resolve():
        raise InputError(f"{js}: --json and --out name the same file")
    rows = []
    for step, path in snaps.items():  # in step order
        run = load_run(path, variant=args.variant)
        rows.append(_history_row(step, run, audit_run(run, args)))
    table = [["step", "boxes", "held", "violated", "unknown", "fraction held", "success"]]
    for r in rows:
        c3 = r["condition_3"]
        table.append([str(r["step"]), str(r["boxes"]), str(c3["holds"]), str(c3["violated"]), str(c3["unknown"]),
                      "-" if r["fraction_held"] is None else f"{r['fraction_held']:.2f}",
                      "-" if r["success"] is None else f"{r['success']:.2f}"])
    print(_table(table))
    code = rows[-1]["exit_code"]  # the abstraction as training left it
    readings = sorted({r["condition_3_reading"] for r in rows if r["condition_3_reading"]})
    try:
        atomic_write_text(js, json.dumps({"run": str(run_dir), "variant": args.variant, "domain": args.domain,
                                          "snapshots": rows,
                                          "exit_code": code}, indent=2))
        drawn = _draw_history(rows, out, f"{run_dir.resolve().name}: Definition 3 condition (3) over training "
                                         f"(domain {args.domain})")
    except OSError as e:
        raise InputError(f"{e.filename or js}: cannot write ({e.strerror})") from None
    print(f"latest (step {rows[-1]['step']}): abstraction {_OVERALL[code]}; condition (3) on "
          f"{' / '.join(READINGS[k] for k in readings) or 'no pairs'}; wrote {js}" + (f" and {out}" if drawn else ""))
    if not drawn:
        print("verify: matplotlib is not installed: no chart (the numbers are in the JSON file)", file=sys.stderr)
    return code


# ---------------------------------------------------------------------------------------- bounds
def _load_network(path: str):
    from reach import Network
    from reach.onnx import load_onnx

    p = Path(path)
    if p.suffix.lower() == ".onnx":
        return load_onnx(p)
    return Network.load(p)


def _parse_box(spec: str, n: int):
    """--box: a JSON file or inline JSON, either {"lower": [...], "upper": [...]} or [[lo, hi], ...]."""
    from reach import Box
    from reach.files import json_loads, read_user_text

    p = Path(spec)
    where = spec if len(spec) < 60 else spec[:57] + "..."
    text = spec
    if not spec.lstrip().startswith(("{", "[")):
        where = str(p)
        text = read_user_text(p, "box file", InputError, hint=" (give a JSON file or inline JSON)")
    try:
        d = json_loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"{where}: the box is not valid JSON ({e.msg} at line {e.lineno})") from None
    try:
        if isinstance(d, list):
            if not all(isinstance(r, list) and len(r) == 2 for r in d):
                raise ValueError("a list box must be [[lower, upper], ...]")
            d = {"lower": [r[0] for r in d], "upper": [r[1] for r in d]}
        box = Box.from_dict(d)
    except (ValueError, TypeError) as e:
        raise InputError(f"{where}: bad box: {e}") from None
    if box.lower.dim() != 1:
        raise InputError(f"{where}: expected a single box, got shape {tuple(box.shape)}")
    if box.dim != n:
        raise InputError(f"{where}: the box has dimension {box.dim} but the model has {n} inputs")
    return box


def cmd_bounds(args) -> int:
    import reach

    net = _load_network(args.model)
    box = _parse_box(args.box, net.input_dim)
    rows, out = [], []
    for name in args.domain or sorted(reach.DOMAINS):
        t0 = time.perf_counter()
        b = reach.bounds(net, box, name)
        dt = time.perf_counter() - t0
        rows.append([name, f"{dt * 1000:.1f} ms", " ".join(f"[{l:.6g}, {u:.6g}]" for l, u in zip(_vec(b.lower), _vec(b.upper)))])
        out.append({"domain": name, "seconds": dt, "lower": _vec(b.lower), "upper": _vec(b.upper)})
    if args.json:
        print(json.dumps({"model": args.model, "box": box.to_dict(), "bounds": out}, indent=2))
    else:
        print(_table([["domain", "time", "output bounds"]] + rows))
    return EXIT_HOLDS


# ---------------------------------------------------------------------------------------- vnnlib
def _decide_options(args):
    """decide.Options from the command line; a contradiction in them is bad input."""
    from .decide import Options

    try:
        return Options(domain=args.domain, split=args.split, max_leaves=args.max_leaves, attack_share=args.attack_share,
                       refine_hidden=args.refine_hidden, refine_leaves=args.refine_leaves,
                       frontier_mb=args.frontier_mb, workers=args.workers)
    except ValueError as e:
        raise InputError(str(e)) from None


def cmd_vnnlib(args) -> int:
    from . import decide

    options = _decide_options(args)
    try:
        with decide.torch_threads(args.threads):
            d = decide.decide_vnnlib(args.model, args.property, args.timeout, options)
    except decide.BAD_INPUT as e:
        if args.result:
            _write_result(args.result, "error")
        raise InputError(str(e)) from None
    except Exception:  # a bug, not bad input: the result file still says so, and the traceback shows it
        if args.result:
            _write_result(args.result, "error")
        raise
    text = d.result_text()
    if args.result:
        _write_result(args.result, text)
    sys.stdout.write(text)
    if d.verdict == "unknown" and d.info.get("stopped"):
        print(f"verify: unknown: {_why_open(d.info['stopped'], args)}", file=sys.stderr)
    if args.verbose:
        print(f"; {json.dumps(d.info)}", file=sys.stderr)
    return {"unsat": EXIT_HOLDS, "sat": EXIT_VIOLATED}.get(d.verdict, EXIT_UNKNOWN)


def _why_open(stopped: list, args) -> str:
    """What ended the searches that left an instance open, in words, with the option that moves it."""
    words = {"max_frontier": f"its open subdomains filled --frontier-mb {args.frontier_mb} MB",
             "max_leaves": f"it reached --max-leaves {args.max_leaves}",
             "nothing to split": "a subdomain with every unstable neuron fixed stayed unproved",
             "timeout": "its share of the time ran out"}
    return "; ".join(dict.fromkeys(f"a search stopped: {words.get(s, s)}" for s in stopped))


def _write_result(path: str, text: str) -> None:
    from reach.files import atomic_write_text

    try:
        atomic_write_text(path, text if text.endswith("\n") else text + "\n")
    except OSError as e:
        raise InputError(f"{path}: cannot write the result file ({e.strerror})") from None


# ---------------------------------------------------------------------------------------- batch
def cmd_batch(args) -> int:
    from . import batch

    options = _decide_options(args)
    if Path(args.out).resolve() == Path(args.instances).resolve():
        raise InputError(f"{args.out}: --out names the instances file itself; give another path")
    try:
        instances = batch.read_instances(args.instances)
        out = batch.ResultsFile(args.out, instances, force=args.force)
    except batch.BatchError as e:
        raise InputError(str(e)) from None
    root = Path(args.root) if args.root else Path(args.instances).parent
    if not root.is_dir():
        raise InputError(f"{root}: no such folder (--root: where the instances' paths start)")
    if out.done:
        print(f"verify: {args.out}: resuming: {len(out.done)} of {len(instances)} instances already have a row",
              file=sys.stderr)
    progress = batch.Progress(sum(i.key not in out.done for i in instances), enabled=not args.no_progress)
    from .decide import torch_threads

    try:
        with torch_threads(args.threads):
            batch.run_batch(instances, root, options, args.timeout_scale, skip=out.done, on_row=out.add,
                            progress=progress)
    except batch.BatchError as e:  # the results file could not be written
        raise InputError(str(e)) from None
    finally:
        progress.close()
    s = batch.summary(out.rows)
    print(batch.summary_table(s))
    print(f"results: {args.out}")
    verdicts = [r[2] for r in out.rows]
    if "sat" in verdicts:
        return EXIT_VIOLATED
    return EXIT_HOLDS if all(v == "unsat" for v in verdicts) else EXIT_UNKNOWN


# ---------------------------------------------------------------------------------------- soundness
def cmd_soundness(args) -> int:
    import reach

    from . import soundness

    if args.replay:
        try:
            results = soundness.replay(soundness.load_cases(args.replay), args.replay)
        except ValueError as e:
            raise InputError(str(e)) from None
        rows = [[f"case {k}", c["domain"], "violated" if not rep.ok else "not reproduced",
                 str(rep)] for k, (c, rep) in enumerate(results)]
        print(_table(rows) if rows else f"{args.replay}: no cases")
        return EXIT_VIOLATED if any(not rep.ok for _, rep in results) else EXIT_HOLDS
    model = _load_network(args.model) if args.model else None
    domains = args.domain or sorted(reach.DOMAINS)
    stats, cases = soundness.campaign(domains, args.examples, args.seed, model)
    if cases:
        try:
            soundness.save_cases(args.save, cases)
        except OSError as e:
            raise InputError(f"{args.save}: cannot write the cases ({e.strerror})") from None
    if args.json:
        print(json.dumps({"stats": stats, "saved": args.save if cases else None}, indent=2))
    else:
        rows = [["domain", "examples", "points", "violations", "worst"]]
        rows += [[d, str(s["examples"]), str(s["points"]), str(s["violations"]), f"{s['worst']:.3g}"]
                 for d, s in stats.items()]
        print(_table(rows))
        if cases:
            print(f"{len(cases)} violating cases saved to {args.save} (replay: verify soundness --replay {args.save})")
    return EXIT_VIOLATED if cases else EXIT_HOLDS


# ---------------------------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="verify", description="Audit STAR runs and decide network properties (docs/verify.md).",
                epilog="exit codes: 0 holds/unsat, 1 violated/sat, 2 unknown/timeout, 3 bad input")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    def common(q, default="deeppoly"):
        q.add_argument("--domain", type=_domain, default=default,
                       help=f"abstract domain, one of: {{domains}} (default {default})")

    def pair_opts(q):
        q.add_argument("--timeout", type=_positive, default=None, help="seconds per pairwise check")
        q.add_argument("--max-leaves", type=_positive_int, default=4096, help="input-splitting budget per check")
        q.add_argument("--tau1", type=_ratio, default=0.7, help="ratio at or above which a part reaches G_j")
        q.add_argument("--tau2", type=_ratio, default=0.01, help="ratio at or below which a part does not")

    def vnnlib_opts(q):
        q.add_argument("--max-leaves", type=_positive_int, default=1_000_000,
                       help="leaf (subdomain) budget per input box (default 1e6: the timeout decides)")
        q.add_argument("--split", default="auto", type=_split, metavar="SPLIT",
                       help="one of {splits}. input (= smear), longest, smear, sb: split the input box; relu: split "
                            "ReLU phases; auto (default): input for up to 10 inputs, relu above")
        q.add_argument("--attack-share", type=_share, default=0.2,
                       help="share of the time for a second, falsification-minded run (interval, longest edge; "
                            "default 0.2) after input splitting; 0 disables. A ReLU-split box gets one run")
        q.add_argument("--refine-hidden", type=_count, default=1, metavar="M",
                       help="ReLU splitting: once the search is still open after its hidden-layer pass, hidden "
                            "layers 1..M (the second ReLU layer on) get bounds by a sound search per neuron "
                            "(default 1; 0: off; docs/verify.md)")
        q.add_argument("--refine-leaves", type=_count, default=1000, metavar="N",
                       help="with --refine-hidden: each bound's search stops at N subdomains, reproducible "
                            "whatever the load (default 1000; 0: at 1 s of wall time instead)")
        q.add_argument("--frontier-mb", type=_positive_int, default=256, metavar="MB",
                       help="memory for one search's open leaves or subdomains; reaching it ends the search "
                            "with unknown (default 256)")
        q.add_argument("--workers", type=_positive_int, default=1, metavar="N",
                       help="with --refine-hidden: processes that prove the per-neuron bounds at once (default 1; "
                            "2 gives one instance both cores of a 2-core machine, as VNN-COMP runs it)")
        q.add_argument("--threads", type=_positive_int, default=1,
                       help="torch threads for the search (default 1: faster on these small networks, see "
                            "docs/verify.md, Threads)")

    def max_epsilon(q):
        q.add_argument("--max-epsilon", type=_epsilon, default=None, help="fail condition (4) when epsilon exceeds this")

    def variant(q):
        q.add_argument("--variant", metavar="NAME", default=None,
                       help="audit the episodes of the evaluation variant NAME (star's run.eval_variants) "
                            "instead of the run's own")

    q = sub.add_parser("pair", help="pairwise reachability (Definition 1) for G_I -> G_J")
    q.add_argument("run")
    q.add_argument("--from", dest="from_", type=int, required=True, metavar="I")
    q.add_argument("--to", type=int, required=True, metavar="J")
    common(q)
    pair_opts(q)
    q.add_argument("--json", action="store_true", help="machine-readable output")
    q.set_defaults(fn=cmd_pair)

    q = sub.add_parser("audit", help="reachability-aware abstraction (Definition 3), condition by condition")
    q.add_argument("run")
    common(q)
    pair_opts(q)
    max_epsilon(q)
    variant(q)
    q.add_argument("--json", action="store_true", help="machine-readable output")
    q.set_defaults(fn=cmd_audit)

    q = sub.add_parser("history", help="Definition 3 audited at each snapshot of a run, tabulated and charted")
    q.add_argument("run")
    common(q)
    pair_opts(q)
    max_epsilon(q)
    variant(q)
    q.add_argument("--out", metavar="PATH.png", help="the chart (.png, .pdf or .svg; default RUN/audit_history.png)")
    q.add_argument("--json", metavar="PATH", help="the numbers as JSON (default: beside the chart, suffix .json)")
    q.add_argument("--force", action="store_true", help="overwrite --out / --json if they exist")
    q.set_defaults(fn=cmd_history)

    q = sub.add_parser("bounds", help="output bounds of a model over a box, one row per domain")
    q.add_argument("model", help="a reach network file (Network.save) or an .onnx file")
    q.add_argument("--box", required=True, help='JSON file or inline JSON: {"lower": [...], "upper": [...]} or [[lo, hi], ...]')
    q.add_argument("--domain", type=_domain, action="append", help="repeat for several (default: all)")
    q.add_argument("--json", action="store_true")
    q.set_defaults(fn=cmd_bounds)

    q = sub.add_parser("vnnlib", help="decide a VNN-LIB property of an ONNX network")
    q.add_argument("model")
    q.add_argument("property")
    q.add_argument("--timeout", type=_positive, default=None, help="seconds (VNN-COMP instance timeout)")
    q.add_argument("--result", help="write the VNN-COMP result file here")
    vnnlib_opts(q)
    q.add_argument("--verbose", action="store_true", help="print statistics to stderr")
    common(q, default="deeppoly-native")
    q.set_defaults(fn=cmd_vnnlib)

    q = sub.add_parser("batch", help="decide every instance of a VNN-COMP instances.csv in one process")
    q.add_argument("instances", metavar="INSTANCES.csv", help="lines model,property,timeout (VNN-COMP's instances.csv)")
    q.add_argument("--root", metavar="DIR", help="where the instances' paths start (default: the CSV's folder)")
    q.add_argument("--out", default="results.csv", metavar="FILE",
                   help="result CSV, one row per instance, written after each (default results.csv); an earlier "
                        "verify batch result of the same instances is resumed, any other existing file refused")
    q.add_argument("--force", action="store_true", help="replace --out even if it is not a resumable result")
    q.add_argument("--timeout-scale", type=_factor, default=1.0, metavar="F",
                   help="each instance's limit is its listed timeout times F (default 1)")
    q.add_argument("--no-progress", action="store_true", help="no progress line on stderr")
    vnnlib_opts(q)
    common(q, default="deeppoly-native")
    q.set_defaults(fn=cmd_batch)

    q = sub.add_parser("soundness", help="property-based search for unsound bounds (reach.testing)")
    q.add_argument("--domain", type=_domain, action="append", help="repeat for several (default: all)")
    q.add_argument("--model", help="draw boxes for this model (reach file or .onnx) instead of random networks")
    q.add_argument("--examples", type=_positive_int, default=100, help="cases drawn (default 100)")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--save", default="soundness-cases.json", help="where violating cases go")
    q.add_argument("--replay", help="re-check the cases saved in this file instead of drawing new ones")
    q.add_argument("--json", action="store_true")
    q.set_defaults(fn=cmd_soundness)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        code = args.fn(args)
        sys.stdout.flush()  # here, not at exit, so that a reader gone away is caught below
        return code
    except BrokenPipeError:
        from reach.files import stdout_closed
        return stdout_closed()
    except KeyboardInterrupt:
        print("verify: interrupted", file=sys.stderr)
        return 130
    except Exception as e:
        if not isinstance(e, _bad_input_types()):
            traceback.print_exc(file=sys.stderr)
            print(f"verify: internal error ({type(e).__name__}): a bug in verify, not a verdict; "
                  "please report it with the traceback above", file=sys.stderr)
            return EXIT_INTERNAL
        print(f"verify: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
