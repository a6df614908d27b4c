"""Refinement of the partition by reachability analysis of the forward model (paper Sec. 3.2).

For a visited, stable pair (G_i, G_j): bound F_k(G_i, G_j) with `reach` in the chosen domain,
apply the ratio test (reach if V(R ∩ G_j)/V(R) >= tau1, no-reach if V(R ∩ G_j)/V(G_j) <= tau2),
and split G_i where undecided, by `reach.split_by_ratio` (one batched branch and bound per pair).
If the leaves do not all share one verdict, G_i is replaced by the leaves.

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
from .config import RefineConfig

__all__ = ["PairResult", "analyse_pair", "refine"]


@dataclass
class PairResult:
    start: int                 # index of G_i at analysis time
    target: int                # index of G_j
    lowers: np.ndarray         # (L, d) the leaves partitioning G_i
    uppers: np.ndarray
    verdicts: list[str]        # per leaf: "reach" | "no_reach" | "unknown"
    children: list[int] = field(default_factory=list)  # partition indices after the split (if any)

    @property
    def split(self) -> bool:
        return len(set(self.verdicts)) > 1


def analyse_pair(fm, partition, i: int, j: int, cfg: RefineConfig) -> PairResult:
    """Branch and bound of the ratio test for (G_i, G_j) in one batched call."""
    net = fm.network_for_target(partition.lowers[j], partition.uppers[j])
    box = reach.Box(torch.as_tensor(partition.lowers[i]), torch.as_tensor(partition.uppers[i]))
    target = reach.Box(torch.as_tensor(partition.lowers[j]), torch.as_tensor(partition.uppers[j]))
    kw = dict(tau1=cfg.tau1, tau2=cfg.tau2, min_volume_ratio=cfg.min_volume_ratio, max_depth=cfg.max_depth,
              split=cfg.split)
    if cfg.ratio_denominator == "goal":  # the paper's text: tau1 over V(G_j); reach implements the code's V(R)
        res = split_by_ratio_goal_denominator(net, box, target, cfg.domain, **kw)
    else:
        res = reach.split_by_ratio(net, box, target, cfg.domain, **kw)
    leaves = res.leaves
    return PairResult(i, j, leaves.lower.reshape(-1, partition.dim).numpy().astype(np.float64),
                      leaves.upper.reshape(-1, partition.dim).numpy().astype(np.float64), list(res.verdicts))


def refine(fm, partition, commander, store, pairs, cfg: RefineConfig) -> list[PairResult]:
    """Analyse `pairs` [(i, j)] (visited and stable) and split the partition where the analysis
    says so, keeping the Commander's Q-table and the transition store in step. Pairs whose boxes
    were already split in this round are skipped (their indices now name other sets). A self
    pair (G_i, G_i) is analysed like any other: it separates the states that stay in G_i."""
    results, touched = [], set()
    for i, j in pairs:
        if i in touched or j in touched:
            continue
        r = analyse_pair(fm, partition, i, j, cfg)
        if r.split and len(partition) + len(r.verdicts) - 1 <= cfg.max_boxes:
            r.children = partition.split(i, r.lowers, r.uppers)
            commander.on_split(i, r.children, j, r.verdicts)
            store.on_split(partition, i)
            touched.update(r.children)
        else:
            commander.record_reachability(i, j, r.verdicts[0] if not r.split else "unknown")
        results.append(r)
    return results


# --------------------------------------------------------------------------------- paper variant
@dataclass
class _Ratio:
    leaves: "reach.Box"
    verdicts: list[str]
    output_bounds: "reach.Box"
    stats: dict


def split_by_ratio_goal_denominator(network, input_box, target, domain="zonotope", *, tau1=0.7, tau2=0.01,
                                    min_volume_ratio=0.05, max_depth=10, split="smear", denominator="goal", **_):
    """`refine.ratio_denominator = "goal"` only: the ratio test with tau1 over V(G_j), as the
    paper's appendix writes it, which `reach.split_by_ratio` does not offer. Breadth first, one
    batched `reach.bounds` call per depth; splits at the midpoint of the widest edge relative to
    the input box (no smear). Same result type as `reach.split_by_ratio`."""
    lo, hi = input_box.lower.reshape(1, -1), input_box.upper.reshape(1, -1)
    width0 = (hi - lo)[0]
    v0 = float(torch.prod(width0))
    done_lo, done_hi, done_v, done_out = [], [], [], []
    tlo, thi = target.lower, target.upper
    for depth in range(max_depth + 1):
        out = reach.bounds(network, reach.Box(lo, hi), domain=domain)
        tb = reach.Box(tlo.expand_as(out.lower), thi.expand_as(out.upper))
        in_goal = out.inclusion_ratio(tb)  # V(R ∩ G_j) / V(G_j)
        ratio_r = tb.inclusion_ratio(out) if denominator == "reached" else in_goal  # / V(R)
        verdict = np.where(ratio_r.numpy() >= tau1, "reach", np.where(in_goal.numpy() <= tau2, "no_reach", "unknown"))
        small = (torch.prod(hi - lo, -1) / 2 < min_volume_ratio * v0).numpy() | (depth == max_depth)
        final = (verdict != "unknown") | small
        for k in np.flatnonzero(final):
            done_lo.append(lo[k]); done_hi.append(hi[k]); done_v.append(str(verdict[k])); done_out.append((out.lower[k], out.upper[k]))
        keep = torch.as_tensor(~final)
        if not keep.any():
            break
        lo, hi = lo[keep], hi[keep]
        dim = ((hi - lo) / width0).argmax(-1)
        mid = ((lo + hi) / 2).gather(1, dim[:, None])[:, 0]
        rows = torch.arange(len(lo))
        lhi, rlo = hi.clone(), lo.clone()
        lhi[rows, dim], rlo[rows, dim] = mid, mid
        lo, hi = torch.cat([lo, rlo]), torch.cat([lhi, hi])
    leaves = reach.Box(torch.stack(done_lo), torch.stack(done_hi))
    ob = reach.Box(torch.stack([o[0] for o in done_out]), torch.stack([o[1] for o in done_out]))
    return _Ratio(leaves, done_v, ob, {"fallback": True})
