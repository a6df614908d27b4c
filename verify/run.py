"""Reading a STAR run directory: the one place that knows its layout.

    RUN/config.json          free-form training configuration (read if present)
    RUN/partition.json       {"dim": d, "names": [...], "low": [...], "high": [...],
                              "boxes": [{"lower": [...], "upper": [...]}, ...]}
                             psi-space boxes meant to partition the box [low, high]
    RUN/forward_model.pt     a reach.Network (Network.save): input (psi(s), G lower, G upper),
                             3d values; output the predicted psi(s') after k steps, d values
    RUN/goal_sequences.json  {"episodes": [{"goals": [i0, i1, ...], "starts": [j0, j1, ...],
                              "final_state_psi": [...], "task_goal": [...], "success": bool}, ...]}:
                             per Commander decision the partition index it chose ("goals") and
                             the index of the box holding psi(s) then ("starts", same length;
                             absent in older runs); "success" optional; with the training
                             option run.eval_variants also {"variants": {NAME: [episodes as
                             above]}}: the same evaluation under other Commander decision rules
    RUN/snapshots/step_{step:09d}/  partition.json, forward_model.pt and goal_sequences.json as
                             they were at the evaluation after `step` training steps (each one
                             a run directory of its own for `load_run`)

Every problem is a `RunFormatError` whose message starts with the file's path. Nothing here
executes code from the files: JSON is parsed, the model goes through `reach.Network.load`
(weights_only, pickles with code refused).
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import torch

from reach import Box, Network, NetworkFormatError
from reach.files import json_loads

__all__ = ["RunFormatError", "Partition", "Episode", "Run", "load_run", "load_partition", "load_goal_sequences",
           "snapshots"]


class RunFormatError(ValueError):
    """A run directory's file that is missing, corrupt or inconsistent. `path` names the file."""

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")


@dataclass
class Partition:
    """The abstraction: N boxes in psi-space (`boxes`, a Box of shape (N, d)) over [low, high]."""

    boxes: Box  # (N, d)
    low: torch.Tensor  # (d,)
    high: torch.Tensor  # (d,)
    names: list[str]

    @property
    def dim(self) -> int:
        return self.boxes.dim

    def __len__(self) -> int:
        return len(self.boxes)

    def box(self, i: int) -> Box:
        return self.boxes[i]


@dataclass
class Episode:
    goals: list[int]  # the Commander's target at each decision
    final_state_psi: list[float] | None
    task_goal: list[float] | None
    starts: list[int] | None = None  # the box holding psi(s) at each decision; None in older runs
    success: bool | None = None


@dataclass
class Run:
    path: Path
    partition: Partition
    model: Network
    episodes: list[Episode]
    config: dict = field(default_factory=dict)


def _read_json(path: Path):
    if not path.exists():
        raise RunFormatError(path, "no such file")
    if path.is_dir():
        raise RunFormatError(path, "is a directory, expected a JSON file")
    try:
        return json_loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise RunFormatError(path, "not a text file (not UTF-8 JSON)") from None
    except json.JSONDecodeError as e:
        raise RunFormatError(path, f"not valid JSON (line {e.lineno}: {e.msg})") from None


def _numbers(path, what: str, v, d: int | None) -> list[float]:
    if not isinstance(v, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        raise RunFormatError(path, f"{what} must be a list of numbers, got {json.dumps(v)[:80]}")
    if d is not None and len(v) != d:
        raise RunFormatError(path, f"{what} has {len(v)} values but the partition's dimension is {d}")
    bad = [i for i, x in enumerate(v) if not math.isfinite(x)]
    if bad:
        raise RunFormatError(path, f"{what}[{bad[0]}] = {v[bad[0]]} is not finite")
    return [float(x) for x in v]


def load_partition(path: str | Path) -> Partition:
    path = Path(path)
    d = _read_json(path)
    if not isinstance(d, dict):
        raise RunFormatError(path, "expected a JSON object with dim, low, high and boxes")
    for key in ("dim", "low", "high", "boxes"):
        if key not in d:
            raise RunFormatError(path, f"missing key {key!r}")
    dim = d["dim"]
    if not isinstance(dim, int) or isinstance(dim, bool) or dim < 1:
        raise RunFormatError(path, f"dim must be a positive integer, got {dim!r}")
    low = _numbers(path, "low", d["low"], dim)
    high = _numbers(path, "high", d["high"], dim)
    inv = [i for i in range(dim) if low[i] >= high[i]]
    if inv:
        i = inv[0]
        raise RunFormatError(path, f"psi-space bounds inverted or empty in dimension {i}: low {low[i]} >= high {high[i]}")
    boxes = d["boxes"]
    if not isinstance(boxes, list) or not boxes:
        raise RunFormatError(path, "boxes must be a non-empty list of {lower, upper} objects")
    lows, highs = [], []
    for k, b in enumerate(boxes):
        if not isinstance(b, dict) or "lower" not in b or "upper" not in b:
            raise RunFormatError(path, f"box {k} must be an object with 'lower' and 'upper'")
        lo = _numbers(path, f"box {k} lower", b["lower"], dim)
        hi = _numbers(path, f"box {k} upper", b["upper"], dim)
        for i in range(dim):
            if lo[i] > hi[i]:
                raise RunFormatError(path, f"box {k} has inverted bounds in dimension {i}: lower {lo[i]} > upper {hi[i]}")
        lows.append(lo)
        highs.append(hi)
    names = d.get("names") or [f"psi_{i}" for i in range(dim)]
    if not isinstance(names, list) or len(names) != dim or not all(isinstance(n, str) for n in names):
        raise RunFormatError(path, f"names must be a list of {dim} strings")
    return Partition(Box(lows, highs), torch.tensor(low, dtype=torch.float64), torch.tensor(high, dtype=torch.float64), names)


def load_goal_sequences(path: str | Path, partition: Partition, variant: str | None = None) -> list[Episode]:
    """The evaluation episodes of `path`; with `variant`, those of the evaluation variant of that
    name (star's run.eval_variants) instead of the run's own."""
    path = Path(path)
    d = _read_json(path)
    if not isinstance(d, dict) or not isinstance(d.get("episodes"), list):
        raise RunFormatError(path, "expected a JSON object with an 'episodes' list")
    episodes = d["episodes"]
    if variant is not None:
        named = d.get("variants")
        if not isinstance(named, dict) or variant not in named:
            have = ", ".join(sorted(named)) if isinstance(named, dict) and named else "none"
            raise RunFormatError(path, f"no evaluation variant {variant!r} (the run has: {have})")
        episodes = named[variant]
        if not isinstance(episodes, list):
            raise RunFormatError(path, f"variant {variant!r}: expected a list of episodes")
    out = []
    for e, ep in enumerate(episodes):
        if not isinstance(ep, dict) or not isinstance(ep.get("goals"), list):
            raise RunFormatError(path, f"episode {e} must be an object with a 'goals' list")
        goals = _indices(path, e, "goal", ep["goals"], partition)
        starts = ep.get("starts")
        if starts is not None:
            if not isinstance(starts, list):
                raise RunFormatError(path, f"episode {e}: 'starts' must be a list of partition indices")
            starts = _indices(path, e, "start", starts, partition)
            if len(starts) != len(goals):
                raise RunFormatError(path, f"episode {e}: {len(starts)} starts for {len(goals)} goals "
                                           "(one start box per Commander decision)")
        success = ep.get("success")
        if success is not None and not isinstance(success, bool):
            raise RunFormatError(path, f"episode {e}: success must be true or false, got {json.dumps(success)[:40]}")
        fin = ep.get("final_state_psi")
        task = ep.get("task_goal")
        fin = _numbers(path, f"episode {e} final_state_psi", fin, partition.dim) if fin is not None else None
        if task is not None:
            # the task goal is compared with the first len(task_goal) psi coordinates (x, y[, z]:
            # every env's psi starts with the goal's coordinates; Cam's adds the heading)
            task = _numbers(path, f"episode {e} task_goal", task, None)
            if not 1 <= len(task) <= partition.dim:
                raise RunFormatError(
                    path, f"episode {e} task_goal has {len(task)} values; expected 1 to {partition.dim} "
                    "(the goal's coordinates are the first psi coordinates)")
        out.append(Episode(goals, fin, task, starts, success))
    return out


def _indices(path, e: int, what: str, v: list, partition: Partition) -> list[int]:
    for g in v:
        if not isinstance(g, int) or isinstance(g, bool):
            raise RunFormatError(path, f"episode {e}: {what} {g!r} is not a partition index")
        if not 0 <= g < len(partition):
            raise RunFormatError(path, f"episode {e}: {what} {g} is not a partition index "
                                       f"(the partition has {len(partition)} boxes)")
    return v


def load_model(path: str | Path, partition: Partition | None = None) -> Network:
    """The forward model; with a partition, its shape is checked against (3d -> d)."""
    path = Path(path)
    try:
        net = Network.load(path)
    except NetworkFormatError as e:
        msg = str(e)
        prefix = f"{path}: "
        raise RunFormatError(path, msg[len(prefix):] if msg.startswith(prefix) else msg) from None
    if partition is not None:
        d = partition.dim
        if net.input_dim != 3 * d or net.output_dim != d:
            raise RunFormatError(
                path,
                f"the forward model maps {net.input_dim} -> {net.output_dim} values, but the partition's dimension "
                f"is {d}: expected {3 * d} inputs (psi(s), G lower, G upper) and {d} outputs",
            )
    return net


def load_run(run_dir: str | Path, *, need_model: bool = True, need_goals: bool = True,
             variant: str | None = None) -> Run:
    run_dir = Path(run_dir)
    if not run_dir.exists():
        raise RunFormatError(run_dir, "no such run directory")
    if not run_dir.is_dir():
        raise RunFormatError(run_dir, "not a directory (expected a STAR run directory)")
    partition = load_partition(run_dir / "partition.json")
    model = load_model(run_dir / "forward_model.pt", partition) if need_model else None
    episodes = load_goal_sequences(run_dir / "goal_sequences.json", partition, variant) if need_goals else []
    config = {}
    if (run_dir / "config.json").exists():
        config = _read_json(run_dir / "config.json")
        if not isinstance(config, dict):
            raise RunFormatError(run_dir / "config.json", "expected a JSON object")
    return Run(run_dir, partition, model, episodes, config)


def snapshots(run_dir: str | Path) -> dict[int, Path]:
    """The run's snapshot directories by training step, in step order (empty if it has none)."""
    root = Path(run_dir) / "snapshots"
    if not root.is_dir():
        return {}
    found = {}
    for p in root.iterdir():
        m = re.fullmatch(r"step_([0-9]+)", p.name)
        if m and p.is_dir():
            found[int(m.group(1))] = p
    return dict(sorted(found.items()))
