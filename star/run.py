"""The run directory: what a run saves, where, and how (every write atomic: tmp + os.replace).

    RUN/config.json          the full config and each value's source
    RUN/partition.json       {"dim", "names", "low", "high", "boxes": [{"lower", "upper"}, ...]}
    RUN/forward_model.pt     F_k as a reach.Network file: (psi, G lower, G upper) (3d) -> psi after k (d)
    RUN/goal_sequences.json  {"episodes": [{"goals", "starts", "final_state_psi", "task_goal", "success"}]}:
                             per Commander decision its target ("goals") and the box holding
                             psi(s) when it was chosen ("starts"), of the latest evaluation
    RUN/qtable.npy           the Commander's Q[start, goal box, target] (goal axis of size 1 if
                             the Commander is not goal-conditioned)
    RUN/visits.npy           how often the Commander targeted each box (Figure 3's colours)
    RUN/refinements.json     {"events": [...]}: every pair the refinement analysed so far (step, start,
                             target, verdict, the parts' verdicts, children, support, why not split)
    RUN/log.csv              one row per evaluation
    RUN/checkpoint.pt        everything needed to resume (agent, buffers, RNGs, counters), data only:
                             read with weights_only=True, numpy arrays stored as tensors
    RUN/snapshots/step_{step:09d}/  partition.json, forward_model.pt, goal_sequences.json as
                             they were at that evaluation (same bytes; agents with a partition
                             only): what `verify history` audits
Partition indices in goal_sequences.json and qtable.npy follow partition.json's order.
"""
from __future__ import annotations

import csv
import io
import json
import pickle
from collections import deque
from pathlib import Path

import numpy as np
import torch

from reach.files import atomic_write_bytes, atomic_write_text  # one implementation, shared

__all__ = ["atomic_write_bytes", "atomic_write_text", "RunDir", "RunDirError"]


class RunDirError(ValueError):
    pass


_NDARRAY = "__ndarray__"  # a numpy array in a checkpoint: {"__ndarray__": tensor}


def _to_plain(x):
    """`x` with numpy arrays as {"__ndarray__": tensor}, numpy scalars as Python numbers and
    deques as lists: what `torch.load(weights_only=True)` reads back."""
    if isinstance(x, np.ndarray):
        return {_NDARRAY: torch.from_numpy(np.ascontiguousarray(x))}
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, dict):
        return {k: _to_plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, deque)):
        out = [_to_plain(v) for v in x]
        return tuple(out) if isinstance(x, tuple) else out
    return x


def _from_plain(x):
    if isinstance(x, dict):
        if len(x) == 1 and _NDARRAY in x:
            return x[_NDARRAY].numpy()
        return {k: _from_plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        out = [_from_plain(v) for v in x]
        return tuple(out) if isinstance(x, tuple) else out
    return x


SNAPSHOTS = "snapshots"  # RUN/snapshots/step_{step:09d}/: the audited files at each evaluation
AUDITED = ("partition.json", "forward_model.pt", "goal_sequences.json")


class RunDir:
    def __init__(self, path):
        self.path = Path(path)

    def __truediv__(self, name: str) -> Path:
        return self.path / name

    def write_config(self, cfg) -> None:
        atomic_write_text(self / "config.json", json.dumps({"config": cfg.to_dict(), "sources": cfg.sources()}, indent=1))

    def read_config(self):
        from .config import Config
        p = self / "config.json"
        if not p.exists():
            raise RunDirError(f"{self.path}: no config.json; is this a run directory?")
        try:
            return Config.from_dict(json.loads(p.read_text())["config"])
        except (json.JSONDecodeError, KeyError, ValueError) as e:
            raise RunDirError(f"{p}: unreadable config ({e})") from None

    def save_checkpoint(self, state: dict) -> None:
        """Data only: tensors, numbers, strings, lists, tuples and dicts, numpy arrays stored as
        tensors (`_to_plain`), so that loading runs no code (`weights_only=True`)."""
        buf = io.BytesIO()
        torch.save(_to_plain(state), buf)
        atomic_write_bytes(self / "checkpoint.pt", buf.getvalue())

    def load_checkpoint(self) -> dict:
        p = self / "checkpoint.pt"
        if not p.exists():
            raise RunDirError(f"{self.path}: no checkpoint.pt to resume from")
        try:
            return _from_plain(torch.load(p, map_location="cpu", weights_only=True))
        except pickle.UnpicklingError:  # code or a class in the pickle: refused, never run
            raise RunDirError(f"{p}: holds objects other than plain data (a pickle with code, or a checkpoint "
                              "from before checkpoints were data only); refused, nothing from it was run") from None
        except Exception as e:  # a truncated or foreign file
            raise RunDirError(f"{p}: unreadable checkpoint ({type(e).__name__})") from None

    def save_artifacts(self, agent, goal_sequences: list[dict], step: int) -> None:
        """The files `verify` audits (those that exist for this algorithm), and for an agent with
        a partition a copy of the three audited files in snapshots/step_{step:09d}/."""
        commander = getattr(agent, "use_commander", False)
        if commander:
            agent.partition.save(self / "partition.json")
            agent.fm.to_network().save(self / "forward_model.pt")
            buf = io.BytesIO()
            np.save(buf, agent.commander.q)
            atomic_write_bytes(self / "qtable.npy", buf.getvalue())
            visits = np.bincount(np.concatenate([e["goals"] for e in goal_sequences] or [np.zeros(0, int)]).astype(int),
                                 minlength=len(agent.partition))
            buf = io.BytesIO()
            np.save(buf, visits)
            atomic_write_bytes(self / "visits.npy", buf.getvalue())
        atomic_write_text(self / "goal_sequences.json", json.dumps({"episodes": goal_sequences}))
        if commander:
            atomic_write_text(self / "refinements.json", json.dumps({"events": agent.refine_events}, default=int))
        if commander:
            # copied from the files just written: a snapshot is exactly this evaluation's top-level files
            snap = self / SNAPSHOTS / f"step_{step:09d}"
            for name in AUDITED:
                atomic_write_bytes(snap / name, (self / name).read_bytes())

    def write_log(self, rows: list[dict]) -> None:
        if not rows:
            return
        out = io.StringIO()
        # The union of the rows' columns: a run resumed from an older checkpoint gains new ones.
        w = csv.DictWriter(out, fieldnames=list(dict.fromkeys(k for r in rows for k in r)), restval="nan")
        w.writeheader()
        w.writerows(rows)
        atomic_write_text(self / "log.csv", out.getvalue())

    def read_log(self) -> list[dict]:
        p = self / "log.csv"
        if not p.exists():
            raise RunDirError(f"{self.path}: no log.csv")
        with open(p) as f:
            return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
