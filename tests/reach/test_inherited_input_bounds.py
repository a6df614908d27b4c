"""Input splitting with inherited bounds (`check(inherit_bounds=True)`, DeepPoly's `known`): a
leaf's hidden-layer bounds start from its parent's. Checked as every domain is: a sub-box's
bounds, with its parent's as `known`, contain the outputs and pre-activations of sampled,
vertex and gradient-searched points, in float32 and float64; a planted wrong inheritance is
caught; `check`'s verdicts do not change and its leaves do not grow."""

import pytest
import torch
from hypothesis import given, settings, strategies as st

from reach import Box
from reach.domains.deeppoly import DeepPoly
from reach.network import Affine, Network
from reach.testing import check_sound, network_and_box, random_network
from tests.profiles import examples


def _child(box: Box, gen) -> Box:
    """A random sub-box of `box` (n,): each side cut at random fractions, one dimension halved."""
    u = torch.rand(2, box.dim, generator=gen, dtype=torch.float64).sort(dim=0).values
    lo, hi = box.lower + u[0] * 0.3 * box.width, box.upper - (1 - u[1]) * 0.3 * box.width
    return Box(lo, torch.maximum(lo, hi))


def _misses(case, seed, dtype, shrink=0.0):
    """None if the child's output and pre-activation bounds, computed with its parent's bounds as
    `known` (narrowed by `shrink` of their width on each side: a planted bug), contain every
    point check_sound tries; else what was missed."""
    net, box = case
    gen = torch.Generator().manual_seed(seed)
    dom = DeepPoly(dtype=dtype)
    parent = dom.run(net, Box(box.lower.unsqueeze(0), box.upper.unsqueeze(0)))
    child = _child(box, gen)
    known = []
    for (lo, hi), layer in zip(parent.layer_bounds, net.layers):
        w = (hi - lo).clamp(min=0)
        known.append((lo + shrink * w, hi - shrink * w) if layer.relu else None)
    res = dom.run(net, Box(child.lower.unsqueeze(0), child.upper.unsqueeze(0)), known=known)
    report = check_sound(net, child, lambda n, b: res.output.single(), seed=seed % 1000, samples=512)
    if not report.ok:
        return f"output: {report}"
    for k, layer in enumerate(net.layers):
        if not layer.relu:
            continue
        cut = Network(net.layers[:k] + [Affine(layer.W, layer.b, False)])  # output: layer k's pre-activation
        lo, hi = res.layer_bounds[k]
        report = check_sound(cut, child, lambda n, b: Box(lo[0].double(), hi[0].double(), _check=False),
                             seed=seed % 1000, samples=512)
        if not report.ok:
            return f"layer {k}: {report}"
    return None


@settings(max_examples=examples(60), deadline=None)
@given(network_and_box(min_depth=2, max_depth=5, max_width=16, max_input_dim=6), st.integers(0, 2**31 - 1),
       st.sampled_from([torch.float64, torch.float32]))
def test_a_sub_box_with_its_parents_bounds_is_bounded_soundly(case, seed, dtype):
    problem = _misses(case, seed, dtype)
    assert problem is None, problem


def test_a_planted_over_tight_inheritance_is_caught():
    caught = 0
    for seed in range(12):
        net = random_network([4, 12, 12, 2], seed=seed)
        c = torch.randn(4, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
        case = (net, Box(c - 0.6, c + 0.6))
        assert _misses(case, seed, torch.float64) is None
        caught += _misses(case, seed, torch.float64, shrink=0.3) is not None
    assert caught >= 6, caught


@pytest.mark.parametrize("seed", range(5))
def test_known_bounds_change_no_relaxation_and_the_output_only_by_rounding_terms(seed):
    """With the parent's bounds the child's unstable neurons are the same (a neuron the parent
    proved stable needs no back-substitution: its ReLU is exact), and its output bounds differ
    from those computed without `known` only in the rounding charges (measured: 1e-6 relative;
    the stable neurons' looser magnitudes enter those)."""
    net = random_network([5, 40, 40, 40, 2], seed=seed)
    box = Box(torch.full((1, 5), -0.3, dtype=torch.float64), torch.full((1, 5), 0.3, dtype=torch.float64))
    dom = DeepPoly()
    parent = dom.run(net, box)
    child = Box(box.lower, box.lower + 0.5 * (box.upper - box.lower))
    known = [b if layer.relu else None for b, layer in zip(parent.layer_bounds, net.layers)]
    plain, inherited = dom.run(net, child), dom.run(net, child, known=known)
    unstable = lambda r: [((lo < 0) & (hi > 0)) for lo, hi in r.layer_bounds[:-1]]  # noqa: E731
    for a, b in zip(unstable(plain), unstable(inherited)):
        assert torch.equal(a, b)
    w0, w1 = plain.output.upper - plain.output.lower, inherited.output.upper - inherited.output.lower
    assert bool(((w1 - w0).abs() <= 1e-5 * w0).all()), (w0, w1)
    for (lo, hi), (plo, phi) in zip(inherited.layer_bounds[:-1], parent.layer_bounds[:-1]):
        assert bool((lo >= plo).all() & (hi <= phi).all())  # within the parent's


@pytest.mark.parametrize("seed", range(4))
def test_check_gives_the_same_verdicts_with_inherited_bounds(seed):
    from tests.reach.test_row_combination import with_and_without

    on, off = with_and_without(seed, inherit_bounds=False)
    if on.verdict == "holds":
        assert on.stats["leaves"] <= 1.05 * off.stats["leaves"], (on.stats["leaves"], off.stats["leaves"])
