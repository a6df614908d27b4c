"""Polytopes of several rows proved by a convex combination of the rows' linear bounds
(LinearProperty.excluded_by_combination, used by `check`'s input splitting): never a claim the
exact LP refutes, the textbook case single rows miss, and `check`'s verdicts unchanged with
fewer leaves."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st
from scipy.optimize import linprog

import reach
from reach import Box, LinearProperty
from reach.testing import random_network
from tests.profiles import examples


def _lp_feasible(A, c, lo, hi) -> bool:
    """Is there an x in [lo, hi] with A x + c <= 0 on every row (the polytope reachable by the
    linear bounds)? HiGHS, with a small tolerance toward feasible (the safe side here)."""
    res = linprog(np.zeros(A.shape[1]), A_ub=A, b_ub=-c + 1e-9, bounds=list(zip(lo, hi)), method="highs")
    return res.status == 0


@settings(max_examples=examples(300), deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(2, 5), st.integers(1, 6), st.floats(0.0, 3.0))
def test_never_claims_a_polytope_the_exact_lp_reaches(seed, k, n, shift):
    g = torch.Generator().manual_seed(seed)
    B = 16
    A = torch.randn(B, k, n, generator=g, dtype=torch.float64)
    b = torch.randn(B, k, generator=g, dtype=torch.float64) + shift  # larger shift: more often empty
    c = torch.randn(B, n, generator=g, dtype=torch.float64)
    w = torch.rand(B, n, generator=g, dtype=torch.float64)
    lo, hi = c - w, c + w
    prop = LinearProperty([(torch.eye(k, dtype=torch.float64), torch.zeros(k, dtype=torch.float64))])
    got = prop.excluded_by_combination(A, b, lo, hi)[:, 0]
    for i in range(B):
        feasible = _lp_feasible(A[i].numpy(), b[i].numpy(), lo[i].numpy(), hi[i].numpy())
        if feasible:
            assert not bool(got[i]), f"case {i}: claimed empty, but the LP finds a point"


def test_finds_what_no_single_row_shows_and_most_empty_polytopes():
    # x in [-1, 1]: x + 0.5 > 0 for x > -0.5 and -x + 0.5 > 0 for x < 0.5; no row alone holds on
    # the whole box, their average (0.5) does
    A = torch.tensor([[[1.0], [-1.0]]], dtype=torch.float64)
    b = torch.tensor([[0.5, 0.5]], dtype=torch.float64)
    lo, hi = torch.tensor([[-1.0]], dtype=torch.float64), torch.tensor([[1.0]], dtype=torch.float64)
    prop = LinearProperty([(torch.eye(2, dtype=torch.float64), torch.zeros(2, dtype=torch.float64))])
    single = b + torch.minimum(A[..., 0] * lo, A[..., 0] * hi)
    assert not bool(prop.excluded(single)[0, 0])
    assert bool(prop.excluded_by_combination(A, b, lo, hi)[0, 0])
    # random cases where the LP is empty by a clear margin: the chosen combinations find most
    g = torch.Generator().manual_seed(0)
    found = empty = 0
    for _ in range(20):
        A = torch.randn(32, 4, 5, generator=g, dtype=torch.float64)
        b = torch.randn(32, 4, generator=g, dtype=torch.float64) + 1.5
        lo, hi = -torch.ones(32, 5, dtype=torch.float64), torch.ones(32, 5, dtype=torch.float64)
        p4 = LinearProperty([(torch.eye(4, dtype=torch.float64), torch.zeros(4, dtype=torch.float64))])
        got = p4.excluded_by_combination(A, b, lo, hi)[:, 0]
        for i in range(32):
            if not _lp_feasible(A[i].numpy(), b[i].numpy() - 0.05, lo[i].numpy(), hi[i].numpy()):  # empty with margin
                empty += 1
                found += bool(got[i])
    assert empty > 50 and found >= 0.9 * empty, (found, empty)


def _y0_is_maximal(n_out: int) -> LinearProperty:
    """ACAS Xu property 2's form: unsafe when y_0 >= y_j for every j (one polytope, n_out - 1 rows)."""
    A = torch.zeros(n_out - 1, n_out, dtype=torch.float64)
    A[:, 0] = -1.0
    A[torch.arange(n_out - 1), torch.arange(1, n_out)] = 1.0  # y_j - y_0 <= 0
    return LinearProperty([(A, torch.zeros(n_out - 1, dtype=torch.float64))])


def _close_call(seed: int):
    """A 5-24-24-5 network and box where y_0 comes within 5% of its range of being maximal
    (y_0's bias moved there, by sampling), so that proving needs splits."""
    net = random_network([5, 24, 24, 5], seed=seed)
    c = torch.randn(5, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    box = Box(c - 0.4, c + 0.4)
    y = net(box.sample(20_000, torch.Generator().manual_seed(1)))
    gap = y[:, 0] - y[:, 1:].amax(dim=1)  # > 0: y_0 maximal
    shift = -float(gap.max()) - 0.05 * float(gap.max() - gap.min())
    *body, last = net.layers
    b = last.b.clone()
    b[0] += shift
    return reach.Network(body + [reach.Affine(last.W, b, last.relu)]), box


def with_and_without(seed: int, **off):
    """`check` on the close call of `seed` (y_0 maximal on 5 outputs, input splitting) as shipped
    and with the options `off` (e.g. combine_rows=False): the two results, verdicts compared."""
    net, box = _close_call(seed)
    prop = _y0_is_maximal(5)
    with_ = reach.check(net, box, prop, split="smear", max_leaves=100_000)
    without = reach.check(net, box, prop, split="smear", max_leaves=100_000, **off)
    assert with_.verdict == without.verdict, (with_.verdict, without.verdict)
    return with_, without


@pytest.mark.parametrize("seed", range(5))
def test_check_gives_the_same_verdicts_with_fewer_leaves(seed):
    with_, without = with_and_without(seed, combine_rows=False)
    if with_.verdict == "holds":  # seeds 0, 1, 3 (2 and 4: the attack finds what sampling missed)
        assert with_.stats["leaves"] <= without.stats["leaves"]
    if seed == 3:  # measured: 58 against 81 leaves; the combination must be doing the proving
        assert with_.stats["proved_by_combination"] > 0 and with_.stats["leaves"] < 0.8 * without.stats["leaves"]


@pytest.mark.parametrize("seed", range(3))
def test_polytopes_of_different_sizes_are_decided_as_each_alone(seed):
    """The polytopes are combined side by side, padded to the largest: each one's answer is the
    one a property holding it alone gives (the padding and the neighbours change nothing)."""
    g = torch.Generator().manual_seed(seed)
    sizes, n_out, n, B = [1, 3, 2, 4], 3, 4, 64
    polys = [(torch.randn(k, n_out, generator=g, dtype=torch.float64), torch.randn(k, generator=g, dtype=torch.float64))
             for k in sizes]
    prop = LinearProperty(polys)
    K = sum(sizes)
    A = torch.randn(B, K, n, generator=g, dtype=torch.float64)
    b = torch.randn(B, K, generator=g, dtype=torch.float64) + 1.0
    lo = -torch.rand(B, n, generator=g, dtype=torch.float64)
    hi = torch.rand(B, n, generator=g, dtype=torch.float64)
    got = prop.excluded_by_combination(A, b + prop.d, lo, hi)  # rows' margins C y - d bounded below by A x + b
    assert got.shape == (B, len(sizes))
    assert not bool(got[:, 0].any())  # one row: never by combination
    start = 0
    for j, (k, pj) in enumerate(zip(sizes, polys)):
        alone = LinearProperty([pj]).excluded_by_combination(A[:, start : start + k], (b + prop.d)[:, start : start + k],
                                                            lo, hi)[:, 0]
        start += k
        assert torch.equal(got[:, j], alone), j
    assert bool(got[:, 1:].any())  # some of the cases are decided (the test compares something)
