"""Refinement on a hand-built forward model whose right split is known.

F(x, y) = (15 - 10 relu(x - 4), y / 2 + 2): from G_i = [0, 8] x [0, 8], targeting G_j = [10, 20] x [0, 8],
states with x <= 4 land at x' = 15 (inside G_j), states with x >= 4.5 land at x' <= 10 (outside).
The split must separate them: "reach" leaves within x <= 4.5, "no_reach" leaves within x >= 4.5.
"""
import numpy as np
import pytest
import torch

import reach
from star.commander import Commander
from star.config import CommanderConfig, RefineConfig
from star.forward_model import TransitionStore
from star.partition import Partition
from star.refine import analyse_pair, merge_boxes, refine


class HandBuiltModel:
    def network_for_target(self, lo, hi):
        W1 = torch.zeros(32, 2, dtype=torch.float64); b1 = torch.zeros(32, dtype=torch.float64)
        W1[0, 0], b1[0] = 1.0, -4.0                       # h0 = relu(x - 4)
        W1[1, 1] = 1.0                                    # h1 = relu(y) = y on [0, 8]
        W2 = torch.eye(32, dtype=torch.float64)           # relu(h) = h
        W3 = torch.zeros(2, 32, dtype=torch.float64); b3 = torch.tensor([15.0, 2.0], dtype=torch.float64)
        W3[0, 0], W3[1, 1] = -10.0, 0.5
        return reach.Network.from_layers([(W1, b1), (W2, torch.zeros(32, dtype=torch.float64)), (W3, b3)])


def _store_with(p, transitions, target=2):
    """A store holding real k-step transitions (psi, psi') of the pair (box of psi, G_target)."""
    store = TransitionStore(16, 2)
    for psi, nxt in transitions:
        store.add(psi, p.lowers[target], p.uppers[target], nxt, int(p.uids[target]), p.lookup(psi))
    return store


def _setup():
    p = Partition([0, 0], [20, 8], [[0, 0], [8, 0], [10, 0]], [[8, 8], [10, 8], [20, 8]])
    p.check()
    return p


@pytest.mark.parametrize("domain", ["interval", "zonotope", "deeppoly", "alpha-crown", "lp"])
def test_refinement_finds_the_known_split(domain):
    p = _setup()
    cmd = Commander(len(p), CommanderConfig(goal_conditioned=False))
    cmd.q[:] = np.arange(9.0).reshape(3, 1, 3)
    store = _store_with(p, [([2.0, 3.0], [15.0, 3.5])])  # one real transition from x <= 4 into G_j
    cfg = RefineConfig(domain=domain, min_volume_ratio=0.01, max_depth=8)
    results = refine(HandBuiltModel(), p, cmd, store, [(0, 2)], cfg)
    p.check()
    (r,) = results
    assert r.split and len(p) == 3 + len(r.children) - 1
    # the paper's split: the part reaching G_j and the rest, each merged into one box here
    assert sorted(r.verdicts) == ["no_reach", "reach"] and len(r.children) == 2
    for c, v in zip(r.children, r.verdicts):
        if v == "reach":
            assert p.uppers[c, 0] <= 4.5 + 1e-9
        elif v == "no_reach":
            assert p.lowers[c, 0] >= 4.5 - 1e-9
    reach_vol = sum(np.prod(p.uppers[c] - p.lowers[c]) for c, v in zip(r.children, r.verdicts) if v == "reach")
    assert reach_vol >= 4 * 8 - 1e-9  # all of [0, 4] x [0, 8] is found reaching
    # the Q-table grew with the partition and the reaching children got the best value toward G_j
    assert cmd.q.shape == (len(p), 1, len(p))
    best = max(cmd.q[c, 0, 2] for c in r.children)
    assert all(cmd.q[c, 0, 2] == best for c, v in zip(r.children, r.verdicts) if v == "reach")


def test_a_pair_that_reaches_everywhere_is_not_split():
    p = Partition([0, 0], [20, 8], [[0, 0], [4, 0], [10, 0]], [[4, 8], [10, 8], [20, 8]])
    cmd = Commander(len(p), CommanderConfig())
    r = analyse_pair(HandBuiltModel(), p, 0, 2, RefineConfig())
    assert not r.split and set(r.verdicts) == {"reach"}
    refine(HandBuiltModel(), p, cmd, TransitionStore(4, 2), [(0, 2)], RefineConfig())
    assert len(p) == 3 and cmd.reachable[0, 2]



def test_no_split_without_a_real_transition_from_the_reaching_part():
    """The model alone says [0, 4.5] x [0, 8] reaches G_j, but no transition seen from there went
    into G_j: no split (reference code), the pair stays undecided. Before: split regardless."""
    p = _setup()
    cmd = Commander(len(p), CommanderConfig())
    store = _store_with(p, [([6.0, 3.0], [9.0, 3.5]), ([2.0, 3.0], [9.0, 3.0])])
    (r,) = refine(HandBuiltModel(), p, cmd, store, [(0, 2)], RefineConfig(min_volume_ratio=0.01, max_depth=8))
    assert len(p) == 3 and not r.children and r.support == 0 and "real transitions" in r.note
    assert cmd.known[0, 2] == 0
    (r,) = refine(HandBuiltModel(), p, cmd, store, [(0, 2)], RefineConfig(min_volume_ratio=0.01, max_depth=8, min_support=0))
    assert r.children


def test_support_counts_a_state_where_the_partition_puts_it():
    """The reaching part is [0, 4.5] x [0, 8]; a real transition into G_j from x = 4.5 exactly starts
    on its upper face, which after the split belongs to the other child (boxes are half-open), so
    it is no support: no split. Before: the closed test counted it and split on the model alone
    (PointFall-v0: every platform state has z = 4.5, and the empty slab z in [3, 4.5) of a
    bridge box was made a box and targeted)."""
    p = _setup()
    cfg = RefineConfig(min_volume_ratio=0.01, max_depth=8)
    store = _store_with(p, [([4.5, 3.0], [15.0, 3.5])])
    cmd = Commander(len(p), CommanderConfig())
    (r,) = refine(HandBuiltModel(), p, cmd, store, [(0, 2)], cfg)
    assert r.support == 0 and not r.children and len(p) == 3 and "real transitions" in r.note
    store = _store_with(p, [([4.5 - 1e-9, 3.0], [15.0, 3.5])])  # just inside: support, split
    (r,) = refine(HandBuiltModel(), p, cmd, store, [(0, 2)], cfg)
    assert r.support == 1 and len(r.children) == 2
    child = [c for c, v in zip(r.children, r.verdicts) if v == "reach"][0]
    assert p.lookup([4.5, 3.0]) != child and p.lookup([4.5 - 1e-9, 3.0]) == child


def test_partition_inside_is_lookups_membership():
    p = Partition([0, 0], [20, 8], [[0, 0], [8, 0], [10, 0]], [[8, 8], [10, 8], [20, 8]])
    pts = np.array([[0, 0], [8, 3], [10, 8], [20, 8], [7.999, 8], [25, -1], [10, 4]], float)
    ins = p.inside(pts, p.lowers, p.uppers)
    assert (ins.sum(-1) == 1).all()  # every point (clipped) in exactly one box
    assert (ins.argmax(-1) == p.lookup(pts)).all()
    assert p.lookup(pts).tolist() == [0, 1, 2, 2, 0, 2, 2]


def test_leaves_mode_keeps_every_leaf_and_two_mode_merges():
    p = _setup()
    cfg = RefineConfig(min_volume_ratio=0.01, max_depth=8, split_mode="leaves")
    store = _store_with(p, [([2.0, 3.0], [15.0, 3.5])])
    (r,) = refine(HandBuiltModel(), p, Commander(3, CommanderConfig()), store, [(0, 2)], cfg)
    assert len(r.children) > 2  # the bisection's leaves, one box each
    p.check()


def test_self_pairs_and_decided_pairs_are_not_analysed():
    """A self pair (G_i, G_i) is no abstract transition: never analysed. A pair whose verdict is
    known is analysed once (reference code), unless refine.reanalyse. Before: both analysed."""
    p = Partition([0, 0], [20, 8], [[0, 0], [4, 0], [10, 0]], [[4, 8], [10, 8], [20, 8]])
    cmd = Commander(len(p), CommanderConfig())
    store = TransitionStore(4, 2)
    assert refine(HandBuiltModel(), p, cmd, store, [(0, 0), (1, 1)], RefineConfig()) == []
    assert len(refine(HandBuiltModel(), p, cmd, store, [(0, 2)], RefineConfig())) == 1 and cmd.known[0, 2] == 1
    assert refine(HandBuiltModel(), p, cmd, store, [(0, 2)], RefineConfig()) == []
    assert len(refine(HandBuiltModel(), p, cmd, store, [(0, 2)], RefineConfig(reanalyse=True))) == 1


def test_merge_boxes_merges_same_group_faces_only():
    lo = [[0, 0], [1, 0], [0, 1], [1, 1]]
    hi = [[1, 1], [2, 1], [1, 2], [2, 2]]
    mlo, mhi, g = merge_boxes(lo, hi, [0, 0, 0, 1])
    assert sorted(g) == [0, 0, 1] and len(mlo) == 3
    vol = {gr: 0.0 for gr in g}
    for a, b, gr in zip(mlo, mhi, g):
        vol[gr] += float(np.prod(b - a))
    assert vol == {0: 3.0, 1: 1.0}
    mlo, mhi, g = merge_boxes(lo, hi, [0, 0, 0, 0])
    assert len(mlo) == 1 and mlo[0].tolist() == [0, 0] and mhi[0].tolist() == [2, 2]
