"""The run directory: what a run saves, where, and how (every write atomic: tmp + os.replace).

    RUN/config.json          the full config and each value's source
    RUN/partition.json       {"dim", "names", "low", "high", "boxes": [{"lower", "upper"}, ...]}
    RUN/forward_model.pt     F_k as a reach.Network file: (psi, G lower, G upper) (3d) -> psi after k (d)
    RUN/goal_sequences.json  {"episodes": [{"goals", "starts", "final_state_psi", "task_goal", "success"}]}:
                             per Commander decision its target ("goals") and the box holding
                             psi(s) when it was chosen ("starts"), of the latest evaluation; with
                             run.eval_variants also {"variants": {name: [episodes as above]}}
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
    RUN/.lock                {"pid", "host", "started"} of the process writing the run, while it writes
Partition indices in goal_sequences.json and qtable.npy follow partition.json's order.

One writer per run directory (`RunDir.lock`): the lock file appears atomically, already holding
its JSON (written to a temporary file, then hard-linked to RUN/.lock, which fails if one is
there), and its writer holds an `fcntl.flock` on it while it lives. A second writer is refused
(`RunLockedError`) naming the holder. A lock whose flock is free and whose pid is not alive on
this host was left by a killed process: it is reported and taken over. A lock from another host
cannot be checked from here: it is refused, with what to do.

What marks a run directory (`RunDir.kind`): config.json holding {"config": {...}, "sources":
{...}}, the first file a run writes. A directory with anything else in it (besides a stale
.lock) is someone else's and is never written into.
"""
from __future__ import annotations

import contextlib
import csv
import fcntl
import io
import json
import os
import pickle
import shutil
import socket
import sys
import tempfile
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from reach.files import atomic_write_bytes, atomic_write_text, json_loads  # one implementation, shared

__all__ = ["atomic_write_bytes", "atomic_write_text", "RunDir", "RunDirError", "RunLockedError", "Standing"]


class RunDirError(ValueError):
    pass


class RunLockedError(RunDirError):
    """Another process writes this run directory (or may: a lock from another host)."""


LOCK = ".lock"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def _holder(info: dict) -> str:
    return f"pid {info.get('pid', '?')} on {info.get('host', '?')} since {info.get('started', '?')}"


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
# Everything a run writes in RUN (tb/: TensorBoard's event files): what `RunDir.clear` may remove.
RUN_FILES = frozenset({"config.json", *AUDITED, "qtable.npy", "visits.npy", "refinements.json", "log.csv",
                       "checkpoint.pt", SNAPSHOTS, "tb"})


@dataclass(frozen=True)
class Standing:
    """`RunDir.standing()`: what is in a run directory and how far its run got."""
    kind: str            # RunDir.kind(): "absent", "empty", "file", "run" or "foreign"
    step: int | None     # the step of log.csv's last row (None: no evaluation yet)
    budget: int | None   # config.json's run.steps (None: unreadable)
    checkpoint: bool     # checkpoint.pt exists: the run can be resumed

    @property
    def finished(self) -> bool:
        return self.step is not None and self.budget is not None and self.step >= self.budget


class RunDir:
    def __init__(self, path):
        self.path = Path(path)
        self._lock_fd: int | None = None
        self._lock_depth = 0

    def __truediv__(self, name: str) -> Path:
        return self.path / name

    # ----------------------------------------------------------------------------- one writer
    @contextlib.contextmanager
    def lock(self):
        """Hold RUN/.lock while the block writes the run (creating RUN if needed); re-entrant on
        this object. Released on return, on any exception (KeyboardInterrupt included; the CLI
        turns SIGTERM into one). Raises RunLockedError if another live process holds it."""
        if self._lock_depth:
            self._lock_depth += 1
            try:
                yield self
            finally:
                self._lock_depth -= 1
            return
        self._acquire()
        self._lock_depth = 1
        try:
            yield self
        finally:
            self._lock_depth = 0
            self._release()

    def _acquire(self) -> None:
        if self.path.exists() and not self.path.is_dir():
            raise RunDirError(f"{self.path}: is a file, not a run directory")
        self.path.mkdir(parents=True, exist_ok=True)
        lock = self / LOCK
        info = {"pid": os.getpid(), "host": socket.gethostname(),
                "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        fd, tmp = tempfile.mkstemp(dir=self.path, prefix=f"{LOCK}.", suffix=".tmp")
        try:
            os.write(fd, json.dumps(info).encode())
            os.fsync(fd)
            with contextlib.suppress(OSError):  # a filesystem without flock: the pid check alone decides
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # held through the link: no unlocked moment
            for _ in range(3):
                try:
                    os.link(tmp, lock)  # atomic, and fails if a lock is there
                    self._lock_fd, fd = fd, None
                    return
                except FileExistsError:
                    self._take_over_if_stale(lock)
            raise RunLockedError(f"{lock}: could not take the lock (it keeps changing hands)")
        finally:
            os.unlink(tmp)
            if fd is not None:
                os.close(fd)

    def _take_over_if_stale(self, lock: Path) -> None:
        """Remove `lock` if its writer is dead; else raise RunLockedError naming it."""
        try:
            fd = os.open(lock, os.O_RDONLY)
        except FileNotFoundError:  # released meanwhile: try again
            return
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                flock_free = True
            except BlockingIOError:
                flock_free = False
            except OSError:  # no flock on this filesystem: the pid check alone decides
                flock_free = True
            try:
                info = json.loads(os.read(fd, 4096).decode())
                info = info if isinstance(info, dict) else {}
            except (ValueError, UnicodeDecodeError):
                info = {}
            pid, here = info.get("pid"), info.get("host") == socket.gethostname()
            alive = here and isinstance(pid, int) and not isinstance(pid, bool) and _pid_alive(pid)
            if not flock_free or alive:
                raise RunLockedError(f"{self.path}: another process writes this run ({_holder(info)}); "
                                     "wait for it to end, or use another --out")
            if not here:
                raise RunLockedError(f"{lock}: locked by {_holder(info)}, another host, which cannot be checked "
                                     f"from here; if that process is gone, remove {lock}")
            # Dead writer. Unlink only the file we checked (it may have been replaced meanwhile).
            with contextlib.suppress(FileNotFoundError):
                if os.stat(lock).st_ino == os.fstat(fd).st_ino:
                    os.unlink(lock)
                    print(f"star: {lock}: stale lock of {_holder(info)} (that process is gone); taken over",
                          file=sys.stderr)
        finally:
            os.close(fd)

    def _release(self) -> None:
        fd, self._lock_fd = self._lock_fd, None
        if fd is None:
            return
        try:
            lock = self / LOCK
            with contextlib.suppress(FileNotFoundError):
                if os.stat(lock).st_ino == os.fstat(fd).st_ino:
                    os.unlink(lock)
        finally:
            os.close(fd)

    # ----------------------------------------------------------------------------- what is there
    def kind(self) -> str:
        """What `path` is, for a writer about to start a run there: "absent", "empty" (a lock and
        a lock's temporary file do not count), "file", "run" (a run of ours: config.json as `write_config`
        writes it) or "foreign" (anything else: never written into)."""
        if not self.path.exists():
            return "absent"
        if not self.path.is_dir():
            return "file"
        names = {p.name for p in self.path.iterdir() if p.name != LOCK and not p.name.startswith(LOCK + ".")}
        if not names:
            return "empty"
        try:
            d = json_loads((self / "config.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return "foreign"
        ours = isinstance(d, dict) and isinstance(d.get("config"), dict) and isinstance(d.get("sources"), dict)
        return "run" if ours else "foreign"

    def standing(self) -> "Standing":
        """How far the run in `path` got, for a command about to start or continue it: what is
        there (`kind`), log.csv's last step, config.json's budget and whether a checkpoint exists."""
        kind = self.kind()
        if kind != "run":
            return Standing(kind, None, None, False)
        try:
            budget = self.read_config().run.steps
        except RunDirError:
            budget = None
        return Standing(kind, self.last_logged_step(), budget, (self / "checkpoint.pt").exists())

    def clear(self) -> None:
        """Remove what a run writes (the files listed at the top of this module, `tb/`,
        `snapshots/`), the lock held by this object excepted, so that the run can start again at
        step 0. Refused (RunDirError, nothing removed) if anything else is there: only files a
        run writes are ever removed. For a run that stopped before its first checkpoint."""
        names = {p.name for p in self.path.iterdir()} - {LOCK}
        other = sorted(n for n in names if n not in RUN_FILES and not (n.startswith(".") and n.endswith(".tmp")))
        if other:
            raise RunDirError(f"{self.path}: holds {', '.join(other[:3])}, which a run does not write; "
                              "not removed (remove the run yourself to start it again)")
        for n in names:
            p = self / n
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()

    def last_logged_step(self) -> int | None:
        """The step of log.csv's last row (None without one): how far the run got."""
        try:
            rows = self.read_log()
        except (RunDirError, OSError, ValueError):
            return None
        return int(rows[-1]["step"]) if rows and "step" in rows[-1] else None

    def write_config(self, cfg) -> None:
        atomic_write_text(self / "config.json", json.dumps({"config": cfg.to_dict(), "sources": cfg.sources()}, indent=1))

    def read_config(self):
        from .config import Config
        p = self / "config.json"
        if not p.exists():
            raise RunDirError(f"{self.path}: no config.json; is this a run directory?")
        try:
            d = json_loads(p.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError) as e:  # JSONDecodeError is a ValueError
            raise RunDirError(f"{p}: unreadable config ({e})") from None
        if not isinstance(d, dict) or not isinstance(d.get("config"), dict):
            raise RunDirError(f"{p}: unreadable config (expected an object with a 'config' object, as star writes it)")
        try:
            return Config.from_dict(d["config"])
        except (KeyError, TypeError, ValueError) as e:  # ConfigError is a ValueError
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

    def save_artifacts(self, agent, goal_sequences: list[dict], step: int, variants: dict | None = None) -> None:
        """The files `verify` audits (those that exist for this algorithm), and for an agent with
        a partition a copy of the three audited files in snapshots/step_{step:09d}/. `variants`:
        {name: goal sequences} of the evaluation variants (run.eval_variants), kept in
        goal_sequences.json beside "episodes" (which is what `verify` audits)."""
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
        seqs = {"episodes": goal_sequences, **({"variants": variants} if variants else {})}
        atomic_write_text(self / "goal_sequences.json", json.dumps(seqs))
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
