"""`verify batch`: a whole VNN-COMP benchmark in one process.

    rows = run_batch(read_instances("instances.csv"), root, Options(), timeout_scale=1.0)

The instances file is VNN-COMP's `instances.csv`: one line per instance, `model,property,timeout`
(seconds), paths relative to a root folder (by default the file's own). A name that is not there
is read from NAME.gz, as VNN-COMP publishes its benchmarks (the CSV names `onnx/cartpole.onnx`,
the file is `onnx/cartpole.onnx.gz`).

Each instance is decided by `verify.decide` under its own hard limit (its listed timeout times
`timeout_scale`; an answer after the limit is a timeout; the alarm fires HARD_GRACE_S after it,
so that a search stopped by its own clock keeps its statistics), with the same guarantees as
`verify vnnlib`. A broken instance (a missing or malformed file, a model and property that do
not fit) is an `error` row and the batch goes on; so is a bug, with its traceback on stderr. The process and
its imports start once, and each model is loaded once for all its instances (a small cache), so
the per-instance cost is the property's parsing and the search.

`ResultsFile` is the result CSV (`RESULT_HEADER`), rewritten atomically after every instance: a
killed batch leaves every finished row. It only ever replaces a file it wrote itself.
"""

from __future__ import annotations

import csv
import io
import math
import statistics
import sys
import time
import traceback
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

from reach.files import atomic_write_text, read_user_text
from reach.progress import Pacer, eta_text
from reach.vnnlib import read_vnnlib

from .decide import BAD_INPUT, HARD_GRACE_S, Deadline, Decision, Options, decide, late_is_timeout, load_model, within

__all__ = ["BatchError", "Instance", "Row", "read_instances", "resolve", "ResultsFile", "run_batch", "summary",
           "summary_table", "RESULT_HEADER", "Progress"]

RESULT_HEADER = ["model", "property", "verdict", "seconds", "timeout", "note"]
ROW_VERDICTS = ("sat", "unsat", "timeout", "unknown", "error")


class BatchError(Exception):
    """The batch itself cannot run as asked (its instances file, its --out): bad input."""


@dataclass(frozen=True)
class Instance:
    model: str  # as written in the instances file
    prop: str
    timeout: float  # seconds, as listed
    line: int  # in the instances file

    @property
    def key(self) -> tuple[str, str]:
        return self.model, self.prop


@dataclass
class Row:
    instance: Instance
    verdict: str  # one of ROW_VERDICTS
    seconds: float  # wall time of this instance (model loading included when it was not cached)
    timeout: float  # the limit applied: the listed timeout times the scale
    note: str = ""  # why, for error and timeout rows
    decision: Decision | None = None  # the full answer (counterexample, statistics); None for error rows

    def cells(self) -> list[str]:
        return [self.instance.model, self.instance.prop, self.verdict, f"{self.seconds:.3f}", f"{self.timeout:g}",
                self.note]


def read_instances(path) -> list[Instance]:
    """The instances of a VNN-COMP instances file. A line that is not `model,property,timeout`
    with a finite timeout > 0 is a BatchError naming the file and line; blank lines are skipped."""
    path = Path(path)
    text = read_user_text(path, "instances file", BatchError)
    out = []
    for n, cells in enumerate(csv.reader(io.StringIO(text)), start=1):
        cells = [c.strip() for c in cells]
        if not any(cells):
            continue
        if len(cells) != 3 or not cells[0] or not cells[1]:
            raise BatchError(f"{path}:{n}: expected model,property,timeout, got {','.join(cells)[:120]!r}")
        try:
            t = float(cells[2])
        except ValueError:
            t = math.nan
        if not (math.isfinite(t) and t > 0):
            raise BatchError(f"{path}:{n}: the timeout must be a number of seconds > 0, got {cells[2]!r}")
        out.append(Instance(cells[0], cells[1], t, n))
    if not out:
        raise BatchError(f"{path}: no instances (expected lines model,property,timeout)")
    return out


def resolve(root: Path, name: str) -> Path:
    """root/name, or root/name.gz when only that exists (VNN-COMP's published layout)."""
    p = root / name
    if not p.exists() and p.with_name(p.name + ".gz").exists():
        return p.with_name(p.name + ".gz")
    return p


# ---------------------------------------------------------------------------------------- results
class ResultsFile:
    """The result CSV of a batch, rewritten atomically after every row (`add`).

    An existing file is resumed when it is a `verify batch` result (its first line is
    RESULT_HEADER) whose rows are all instances of this batch: its rows are kept and `done`
    holds their instances, which the batch skips. Anything else that exists is refused, naming
    the reason, unless `force` (then the file is started afresh)."""

    def __init__(self, path, instances: list[Instance], force: bool = False):
        self.path = Path(path)
        self.rows: list[list[str]] = []
        if self.path.is_dir():
            raise BatchError(f"{self.path}: is a directory; give a file path for --out")
        if self.path.exists() and not force:
            self.rows = self._resumable(instances)
        self.done = {(r[0], r[1]) for r in self.rows}

    def _resumable(self, instances: list[Instance]) -> list[list[str]]:
        refuse = "; give --force to replace it, or another --out"
        try:
            text = self.path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise BatchError(f"{self.path}: exists and cannot be read ({getattr(e, 'strerror', None) or e}){refuse}") \
                from None
        rows = list(csv.reader(io.StringIO(text)))
        if not rows or rows[0] != RESULT_HEADER:
            raise BatchError(f"{self.path}: exists and is not a verify batch result (its first line is not "
                             f"{','.join(RESULT_HEADER)}){refuse}")
        known = {i.key for i in instances}
        rows = rows[1:]
        for n, r in enumerate(rows, start=2):
            if len(r) != len(RESULT_HEADER) or r[2] not in ROW_VERDICTS:
                raise BatchError(f"{self.path}:{n}: not a result row ({','.join(r)[:120]!r}){refuse}")
            if (r[0], r[1]) not in known:
                raise BatchError(f"{self.path}:{n}: holds a result for {r[0]} / {r[1]}, which is not an instance of "
                                 f"this batch (a result of another benchmark?){refuse}")
        return rows

    def add(self, row: Row) -> None:
        self.rows.append(row.cells())
        self.write()

    def write(self) -> None:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(RESULT_HEADER)
        w.writerows(self.rows)
        try:
            atomic_write_text(self.path, buf.getvalue())
        except OSError as e:
            raise BatchError(f"{self.path}: cannot write the results ({e.strerror})") from None


# ---------------------------------------------------------------------------------------- progress
class Progress:
    """The progress line on stderr, paced as `star train`'s (reach.progress.Pacer): on a terminal
    one live line rewritten with "\\r" at most once a second, anywhere else (a file, a pipe, a CI
    log) a plain line every `every_s` seconds. `stream` and `clock` are there for tests."""

    def __init__(self, total: int, enabled: bool = True, every_s: float = 10.0, stream=None,
                 clock=time.perf_counter):
        self.total, self.enabled = total, enabled
        self.pacer = Pacer(every_s, stream, clock)
        self.t0 = clock()
        self.pacer.restart(self.t0)

    @property
    def stream(self):
        return self.pacer.stream

    def __call__(self, done: int, counts: dict[str, int], current: str = "", force: bool = False) -> None:
        if not self.enabled:
            return
        now = self.pacer.clock()
        if not self.pacer.due(force, now):
            return
        elapsed = now - self.t0
        eta = elapsed / done * (self.total - done) if done else math.inf
        tally = "  ".join(f"{v} {counts.get(v, 0)}" for v in ROW_VERDICTS)
        line = f"{done:>5d}/{self.total} instances  {tally}  elapsed {eta_text(elapsed)}  ETA {eta_text(eta)}"
        if current:
            line += f"  now {current}"
        self.pacer.write_line(line)

    def close(self) -> None:
        if self.enabled:
            self.pacer.end_line()


# ---------------------------------------------------------------------------------------- the batch
class _Models:
    """Loaded models by path, the last few kept: a benchmark lists each model's instances together."""

    def __init__(self, size: int = 4):
        self.size, self.cache = size, OrderedDict()

    def get(self, path: Path):
        if path in self.cache:
            self.cache.move_to_end(path)
            return self.cache[path]
        model = load_model(path)
        self.cache[path] = model
        if len(self.cache) > self.size:
            self.cache.popitem(last=False)
        return model


def _decide_one(models: _Models, root: Path, inst: Instance, limit: float, options: Options, t0: float) -> Decision:
    model = models.get(resolve(root, inst.model))
    prop = resolve(root, inst.prop)
    spec = read_vnnlib(prop)
    return decide(model, spec, limit, options, t0=t0, prop_path=prop)


def run_batch(instances: list[Instance], root, options: Options | None = None, timeout_scale: float = 1.0, *,
              skip=frozenset(), on_row=None, progress: Progress | None = None) -> list[Row]:
    """Decide every instance not in `skip` (keys (model, property)), in order; `on_row(row)` is
    called after each. Returns the rows. KeyboardInterrupt propagates (the rows given to
    `on_row` so far are complete)."""
    root, options = Path(root), options or Options()
    models, rows = _Models(), []
    counts: dict[str, int] = {}
    todo = [i for i in instances if i.key not in skip]
    for n, inst in enumerate(todo):
        if progress:
            progress(n, counts, f"{inst.model} / {inst.prop}")
        limit = inst.timeout * timeout_scale
        t0 = time.perf_counter()
        note, decision = "", None
        try:
            decision = within(limit + HARD_GRACE_S, _decide_one, models, root, inst, limit, options, t0)
            verdict = decision.verdict
        except Deadline:
            verdict, note = "timeout", f"time limit {limit:g} s reached"
        except BAD_INPUT as e:
            verdict, note = "error", str(e)
        except Exception as e:  # a bug: reported, and the batch goes on with the next instance
            verdict, note = "error", f"internal error: {type(e).__name__}: {e}"
            traceback.print_exc(file=sys.stderr)
        seconds = time.perf_counter() - t0
        if verdict in ("sat", "unsat") and seconds > limit:  # an answer after the limit is a timeout
            note = f"answered {verdict} after the time limit of {limit:g} s"
            decision = late_is_timeout(decision, seconds, limit)
            verdict = "timeout"
        if verdict == "error":
            print(f"verify: {inst.model} / {inst.prop} (line {inst.line}): error: {note}", file=sys.stderr)
        row = Row(inst, verdict, seconds, limit, note, decision)
        rows.append(row)
        counts[verdict] = counts.get(verdict, 0) + 1
        if on_row:
            on_row(row)
    if progress:
        progress(len(todo), counts, force=True)
    return rows


def summary(cells: list[list[str]]) -> dict:
    """Counts and times over result rows (as written: model, property, verdict, seconds, ...)."""
    verdicts = [r[2] for r in cells]
    seconds = [float(r[3]) for r in cells]
    out = {"instances": len(cells), "decided": sum(v in ("sat", "unsat") for v in verdicts)}
    out.update({v: verdicts.count(v) for v in ROW_VERDICTS})
    out["total_s"] = round(sum(seconds), 3)
    out["median_s"] = round(statistics.median(seconds), 3) if seconds else None
    return out


def summary_table(s: dict) -> str:
    head = ["instances", "decided", *ROW_VERDICTS, "total s", "median s"]
    vals = [str(s["instances"]), str(s["decided"]), *(str(s[v]) for v in ROW_VERDICTS), f"{s['total_s']:.1f}",
            "-" if s["median_s"] is None else f"{s['median_s']:.2f}"]
    widths = [max(len(h), len(v)) for h, v in zip(head, vals)]
    return "\n".join("  ".join(c.rjust(w) for c, w in zip(line, widths)) for line in (head, vals))
