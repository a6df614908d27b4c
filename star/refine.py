"""Refinement of the partition by reachability analysis of the forward model (paper Sec. 3.2).

For a visited, stable pair (G_i, G_j), G_i != G_j: bound F_k(G_i, G_j) with `reach` in the chosen
domain, label the leaves of `reach.split_by_ratio` by the ratio test (reach if V(R ∩ G_j)/V(R)
>= tau1, or over V(G_j) with `ratio_denominator="goal"`; no-reach if V(R ∩ G_j)/V(G_j) <= tau2;
unknown where the minimum volume stops the splitting), then split G_i into the part that reaches
G_j and the rest (paper: "two sets of intervals, subsets of G_i, that either satisfy the
reachability property or not"; unknown counts as not reaching, as in the reference code). Each
part is merged into as few boxes as the leaves allow (`merge_boxes`), and the split is made only
if at least `min_support` real transitions of the pair start in the reaching part and end in
G_j (reference code): a split is never made on the model's extrapolation alone. A pair whose
verdict is known is not analysed again (`reanalyse`).

The target box enters F_k as constant inputs (the degenerate bounds of G_j): they are folded
into the first layer's bias (`ForwardModel.network_for_target`), which is exact, so the analysed
input box is G_i itself, of full dimension, and the volume ratios are those of G_i.

The verdicts are heuristic (the ratio test), the bounds they are computed from are sound for F_k.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

import reach
from .commander import UNKNOWN
from .config import RefineConfig

__all__ = ["PairResult", "analyse_pair", "merge_boxes", "refine"]


@dataclass
class PairResult:
    start: int                 # index of G_i at analysis time
    target: int                # index of G_j
    lowers: np.ndarray         # (L, d) the boxes partitioning G_i (leaves, or merged parts)
    uppers: np.ndarray
    verdicts: list[str]        # per box: "reach" | "no_reach" | "unknown"
    children: list[int] = field(default_factory=list)  # partition indices after the split (if any)
    support: int = -1          # real transitions from the reaching part into G_j (-1: not counted)
    note: str = ""             # why a mixed pair was not split

    @property
    def split(self) -> bool:
        return len(set(self.verdicts)) > 1

    @property
    def verdict(self) -> str:
        """The pair's verdict as a whole: reach / no_reach when every part agrees, else unknown."""
        kinds = set(self.verdicts)
        return kinds.pop() if len(kinds) == 1 else "unknown"


def analyse_pair(fm, partition, i: int, j: int, cfg: RefineConfig) -> PairResult:
    """Branch and bound of the ratio test for (G_i, G_j) in one batched call: the leaves."""
    net = fm.network_for_target(partition.lowers[j], partition.uppers[j])
    box = reach.Box(torch.as_tensor(partition.lowers[i]), torch.as_tensor(partition.uppers[i]))
    target = reach.Box(torch.as_tensor(partition.lowers[j]), torch.as_tensor(partition.uppers[j]))
    res = reach.split_by_ratio(net, box, target, cfg.domain, tau1=cfg.tau1, tau2=cfg.tau2,
                               min_volume_ratio=cfg.min_volume_ratio, max_depth=cfg.max_depth, split=cfg.split,
                               denominator=cfg.ratio_denominator)
    leaves = res.leaves
    return PairResult(i, j, leaves.lower.reshape(-1, partition.dim).numpy().astype(np.float64),
                      leaves.upper.reshape(-1, partition.dim).numpy().astype(np.float64), list(res.verdicts))


def merge_boxes(lowers, uppers, groups) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Merge boxes of the same group that share a whole face (their union is a box) until no
    two do. Boxes are (L, d), `groups` L labels; returns the merged lowers, uppers and groups.
    Exact on the leaves of a bisection (their faces are the same floats)."""
    lo, hi, g = [np.array(x, float) for x in lowers], [np.array(x, float) for x in uppers], list(groups)
    merged = True
    while merged:
        merged = False
        for a in range(len(lo)):
            for b in range(a + 1, len(lo)):
                if g[a] != g[b]:
                    continue
                same = (lo[a] == lo[b]) & (hi[a] == hi[b])
                if same.sum() != len(same) - 1:
                    continue
                k = int(np.flatnonzero(~same)[0])
                if hi[a][k] == lo[b][k] or hi[b][k] == lo[a][k]:
                    lo[a][k], hi[a][k] = min(lo[a][k], lo[b][k]), max(hi[a][k], hi[b][k])
                    del lo[b], hi[b], g[b]
                    merged = True
                    break
            if merged:
                break
    return np.array(lo), np.array(hi), g


def _two_parts(r: PairResult) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """G_i as the part reaching G_j and the rest, each merged: (lowers, uppers, verdicts), the
    reaching boxes first. A rest box is "no_reach" if all its leaves are, else "unknown"."""
    reaching = [v == "reach" for v in r.verdicts]
    lo, hi, grp = merge_boxes(r.lowers, r.uppers, [0 if x else 1 for x in reaching])
    order = np.argsort(grp, kind="stable")
    lo, hi, grp = lo[order], hi[order], [grp[k] for k in order]
    verdicts = []
    for a, b, gr in zip(lo, hi, grp):
        if gr == 0:
            verdicts.append("reach")
            continue
        inside = [(ll >= a - 1e-12).all() and (uu <= b + 1e-12).all() for ll, uu in zip(r.lowers, r.uppers)]
        leaf_v = {v for v, inn in zip(r.verdicts, inside) if inn}
        verdicts.append("no_reach" if leaf_v == {"no_reach"} else "unknown")
    return lo, hi, verdicts


def support(store, partition, i: int, j: int, lowers, uppers) -> int:
    """Real transitions of the pair (G_i, G_j) that start in one of the boxes (lowers, uppers) and
    end in G_j, a state counted where the partition puts it (`Partition.inside`, `lookup`:
    half-open boxes): a part whose only states lie on its upper face holds none of them once it
    is a box (PointFall's platform states all have z = 4.5, the midpoint of [3, 6]; closed boxes
    gave the empty slab z in [3, 4.5) the support of the states above it)."""
    rows = store.rows(i, int(partition.uids[j]))
    if not len(rows):
        return 0
    psi, nxt = store.psi[rows], store.psi_next[rows]
    start_in = partition.inside(psi, lowers, uppers).any(-1)
    end_in = partition.lookup(nxt) == j
    return int((start_in & end_in).sum())


def box_rewards(partition, goal_dim: int) -> np.ndarray:
    """(N, N): [t, g] minus the gap between boxes t and g over the goal's coordinates (the first
    `goal_dim`): the paper's Commander reward, -(distance of g* to the box a window ended in), for
    a window ending in G_t with g* at the point of G_g nearest to it (0 when they touch)."""
    lo, hi = partition.lowers[:, :goal_dim], partition.uppers[:, :goal_dim]
    gap = np.maximum(np.maximum(lo[:, None] - hi[None], lo[None] - hi[:, None]), 0.0)
    return -np.sqrt((gap * gap).sum(-1))


def refine(fm, partition, commander, store, pairs, cfg: RefineConfig, goal_dim: int | None = None) -> list[PairResult]:
    """Analyse `pairs` [(i, j)] (visited and stable) and split the partition where the analysis
    says so, keeping the Commander's Q-table and the transition store in step. Self pairs and,
    unless `cfg.reanalyse`, pairs whose verdict is known are skipped, and so are pairs whose
    boxes were already split in this round (their indices now name other sets). `goal_dim`: the
    task goal's coordinates (the first of psi), for the children's values toward each other
    (`commander.sibling_init`)."""
    results, touched = [], set()
    for i, j in pairs:
        if i == j or i in touched or j in touched:
            continue
        if not cfg.reanalyse and commander.known[i, j] != UNKNOWN:
            continue
        r = analyse_pair(fm, partition, i, j, cfg)
        if r.split and cfg.split_mode == "two":
            if "reach" in r.verdicts:
                r.lowers, r.uppers, r.verdicts = _two_parts(r)
            else:  # nothing reaches: no reachability-aware split to make
                r.note = "no part reaches G_j"
        if r.split and not r.note:
            reach_lo = r.lowers[[v == "reach" for v in r.verdicts]]
            reach_hi = r.uppers[[v == "reach" for v in r.verdicts]]
            r.support = support(store, partition, i, j, reach_lo, reach_hi)
            if r.support < cfg.min_support:
                r.note = f"{r.support} real transitions from the reaching part into G_j (< {cfg.min_support})"
            elif len(partition) + len(r.verdicts) - 1 > cfg.max_boxes:
                r.note = f"refine.max_boxes = {cfg.max_boxes} reached"
        if r.split and not r.note:
            r.children = partition.split(i, r.lowers, r.uppers)
            sib = box_rewards(partition, goal_dim) if goal_dim and commander.cfg.sibling_init == "bellman" else None
            commander.on_split(i, r.children, j, r.verdicts, box_reward=sib)
            store.on_split(partition, i)
            touched.update(r.children)
        else:
            commander.record_reachability(i, j, r.verdict)
        results.append(r)
    return results
