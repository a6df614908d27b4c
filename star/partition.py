"""The abstract goal space: disjoint axis-aligned boxes that cover a box of psi-space.

Boxes are half-open `[lower, upper)` for lookup, except that the covered box's own upper faces
belong to the boxes that touch them, so every point of `[low, high]` is in exactly one box.
States outside `[low, high]` are clipped onto it first (the Commander must always be somewhere).

A split replaces box i by its first child, in place, and appends the other children: indices of
the other boxes never change, which is what the Q-table transfer relies on. Each box also has a
`uid`, never reused, so that data recorded against a box that was later split stays traceable.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from envs.spec import grid_boxes

__all__ = ["Partition", "PartitionError", "parse_cuts"]


class PartitionError(ValueError):
    pass


def parse_cuts(text: str, spec) -> tuple[tuple[float, ...], ...]:
    """The initial grid's cut points per psi dimension: `spec.initial_cuts` (an `envs.OracleSpec`)
    with the dimensions that `text` names replaced, e.g. "x=-4,12; y=-4,12,20,28" (ends included;
    they must be the psi box's, `spec.low` and `spec.high`, so that the grid covers it). "" keeps
    every dimension's. PartitionError naming the part of `text` that is wrong."""
    cuts = {name: c for name, c in zip(spec.names, spec.initial_cuts)}
    low = dict(zip(spec.names, spec.low.tolist()))
    high = dict(zip(spec.names, spec.high.tolist()))
    seen = set()
    for part in (p.strip() for p in text.split(";")):
        if not part:
            continue
        name, eq, values = (x.strip() for x in part.partition("="))
        if not eq:
            raise PartitionError(f"initial cuts: {part!r} is not NAME=c0,c1,...; e.g. "
                                 f"{spec.names[0]}={','.join(f'{c:g}' for c in spec.initial_cuts[0])}")
        if name not in cuts:
            raise PartitionError(f"initial cuts: {part!r}: {name!r} is not a psi dimension of {spec.env_id}; "
                                 f"its dimensions: {', '.join(spec.names)}")
        if name in seen:
            raise PartitionError(f"initial cuts: {part!r}: {name!r} is given twice")
        seen.add(name)
        try:
            c = tuple(float(v) for v in values.split(","))
        except ValueError:
            raise PartitionError(f"initial cuts: {name}={values!r}: not a list of numbers") from None
        if len(c) < 2 or not all(a < b for a, b in zip(c, c[1:])) or not all(map(np.isfinite, c)):
            raise PartitionError(f"initial cuts: {name}={values!r}: expected two or more finite, "
                                 "increasing numbers")
        if c[0] != low[name] or c[-1] != high[name]:
            raise PartitionError(f"initial cuts: {name}={values!r} must start at {low[name]:g} and end at "
                                 f"{high[name]:g} (the psi box of {spec.env_id}), so that the boxes cover it")
        cuts[name] = c
    return tuple(cuts[n] for n in spec.names)


class Partition:
    def __init__(self, low, high, lowers, uppers, names=None, uids=None):
        self.low = np.asarray(low, dtype=np.float64).copy()     # (d,)
        self.high = np.asarray(high, dtype=np.float64).copy()   # (d,)
        self.lowers = np.asarray(lowers, dtype=np.float64).reshape(-1, self.dim).copy()  # (N, d)
        self.uppers = np.asarray(uppers, dtype=np.float64).reshape(-1, self.dim).copy()  # (N, d)
        self.names = tuple(names) if names is not None else tuple(f"psi{i}" for i in range(self.dim))
        self.uids = np.arange(len(self.lowers)) if uids is None else np.asarray(uids, dtype=np.int64).copy()
        self.next_uid = int(self.uids.max()) + 1 if len(self.uids) else 0

    @classmethod
    def from_oracle(cls, spec, cuts: str = "") -> "Partition":
        """The initial partition of an `envs.OracleSpec`: its `initial_boxes`, or with `cuts`
        (`parse_cuts`) the grid of those cut points."""
        boxes = grid_boxes(parse_cuts(cuts, spec)) if cuts.strip() else spec.initial_boxes
        lo = np.array([b[0] for b in boxes])
        hi = np.array([b[1] for b in boxes])
        p = cls(spec.low, spec.high, lo, hi, spec.names)
        p.check()
        return p

    # ----------------------------------------------------------------------------- queries
    @property
    def dim(self) -> int:
        return self.low.shape[0]

    def __len__(self) -> int:
        return len(self.lowers)

    def centers(self) -> np.ndarray:
        return (self.lowers + self.uppers) / 2

    def volumes(self) -> np.ndarray:
        return np.prod(self.uppers - self.lowers, axis=-1)

    def inside(self, states, lowers, uppers) -> np.ndarray:
        """(B, M) bool: state b lies in box m of the boxes (lowers, uppers) (M, d) under `lookup`'s
        rule: half-open `[lower, upper)`, closed on faces on the covered box's upper boundary, after
        clipping the states onto `[low, high]`. So a set of boxes that partition part of this
        partition holds exactly the states `lookup` would assign to it once they replace that part
        (a state on a face between two children belongs to the upper one only)."""
        s = np.clip(np.asarray(states, dtype=np.float64).reshape(-1, self.dim), self.low, self.high)[:, None, :]
        lo = np.asarray(lowers, dtype=np.float64).reshape(-1, self.dim)
        hi = np.asarray(uppers, dtype=np.float64).reshape(-1, self.dim)
        top = hi >= self.high  # (M, d): faces on the covered box's upper boundary
        return ((s >= lo) & ((s < hi) | (top & (s <= hi)))).all(-1)

    def lookup(self, states, chunk: int = 8192) -> np.ndarray:
        """Indices (B,) of the box holding each state of `states` (B, d) (or a single (d,) state
        -> an int). Vectorised over states and boxes."""
        s = np.asarray(states, dtype=np.float64)
        single = s.ndim == 1
        s = s.reshape(-1, self.dim)
        out = np.empty(len(s), dtype=np.int64)
        for a in range(0, len(s), chunk):
            out[a:a + chunk] = self.inside(s[a:a + chunk], self.lowers, self.uppers).argmax(-1)
        return int(out[0]) if single else out

    def distance_to(self, point) -> np.ndarray:
        """(N,) Euclidean distance from `point` to each box (0 inside). A point of k < d values
        (a task goal) is measured over the boxes' first k coordinates."""
        p = np.asarray(point, dtype=np.float64)
        k = p.shape[-1]
        gap = np.maximum(np.maximum(self.lowers[:, :k] - p, p - self.uppers[:, :k]), 0.0)
        return np.sqrt((gap * gap).sum(-1))

    # ----------------------------------------------------------------------------- refinement
    def split(self, i: int, lowers, uppers) -> list[int]:
        """Replace box `i` by the boxes `lowers`/`uppers` (m, d), which must partition it.
        Returns the indices of the children: [i, N, N+1, ...] (the first child keeps i)."""
        lo = np.asarray(lowers, dtype=np.float64).reshape(-1, self.dim)
        hi = np.asarray(uppers, dtype=np.float64).reshape(-1, self.dim)
        if len(lo) < 2:
            raise PartitionError(f"split of box {i} needs at least 2 children, got {len(lo)}")
        tol = 1e-9 * max(1.0, float(np.abs(self.high - self.low).max()))
        if (lo < self.lowers[i] - tol).any() or (hi > self.uppers[i] + tol).any():
            raise PartitionError(f"split of box {i}: a child is not inside it")
        vol = float(np.prod(self.uppers[i] - self.lowers[i]))
        if abs(float(np.prod(hi - lo, -1).sum()) - vol) > 1e-6 * max(vol, 1e-12):
            raise PartitionError(f"split of box {i}: the children's volumes do not add up to the box's")
        n = len(self)
        new_uids = np.arange(self.next_uid, self.next_uid + len(lo))
        self.next_uid += len(lo)
        self.lowers[i], self.uppers[i], self.uids[i] = lo[0], hi[0], new_uids[0]
        self.lowers = np.concatenate([self.lowers, lo[1:]])
        self.uppers = np.concatenate([self.uppers, hi[1:]])
        self.uids = np.concatenate([self.uids, new_uids[1:]])
        return [i, *range(n, n + len(lo) - 1)]

    def check(self) -> None:
        """Raise `PartitionError` unless the boxes are non-empty, inside [low, high], pairwise
        disjoint (interiors) and together cover [low, high] (by volume, given disjointness)."""
        if (self.uppers <= self.lowers).any():
            raise PartitionError(f"box {int(np.argwhere((self.uppers <= self.lowers).any(-1))[0, 0])} is empty")
        if (self.lowers < self.low - 1e-9).any() or (self.uppers > self.high + 1e-9).any():
            raise PartitionError("a box sticks out of the covered box [low, high]")
        ov = np.minimum(self.uppers[:, None], self.uppers[None]) - np.maximum(self.lowers[:, None], self.lowers[None])
        inter = np.where((ov > 0).all(-1), np.prod(np.maximum(ov, 0), -1), 0.0)  # (N, N)
        np.fill_diagonal(inter, 0.0)
        if (inter > 1e-9).any():
            a, b = np.argwhere(inter > 1e-9)[0]
            raise PartitionError(f"boxes {a} and {b} overlap")
        total = float(np.prod(self.high - self.low))
        if abs(self.volumes().sum() - total) > 1e-6 * total:
            raise PartitionError(f"the boxes cover volume {self.volumes().sum():.6g} of {total:.6g}")

    # ----------------------------------------------------------------------------- JSON
    def to_dict(self) -> dict:
        return {"dim": self.dim, "names": list(self.names), "low": self.low.tolist(), "high": self.high.tolist(),
                "boxes": [{"lower": l.tolist(), "upper": u.tolist()} for l, u in zip(self.lowers, self.uppers)]}

    @classmethod
    def from_dict(cls, d: dict) -> "Partition":
        try:
            boxes = d["boxes"]
            lo = np.array([b["lower"] for b in boxes], dtype=float)
            hi = np.array([b["upper"] for b in boxes], dtype=float)
            p = cls(d["low"], d["high"], lo, hi, d.get("names"))
        except (KeyError, TypeError, ValueError) as e:
            raise PartitionError(f"not a partition: {e}") from None
        return p

    def save(self, path) -> None:
        from .run import atomic_write_text
        atomic_write_text(path, json.dumps(self.to_dict(), indent=1))

    @classmethod
    def load(cls, path) -> "Partition":
        return cls.from_dict(json.loads(Path(path).read_text()))

    def state_dict(self) -> dict:
        return {**self.to_dict(), "uids": self.uids.tolist(), "next_uid": self.next_uid}

    @classmethod
    def from_state_dict(cls, s: dict) -> "Partition":
        p = cls.from_dict(s)
        p.uids = np.asarray(s["uids"], dtype=np.int64)
        p.next_uid = int(s["next_uid"])
        return p
