"""reach.check and reach.split_by_ratio: verdicts, counterexamples, partitions, the ratio test."""

import math

import pytest
import torch

import reach
from reach.property import LinearProperty

from tests.reach.test_lp import random_box, random_net


def sampled_range(net, box, n=20000, seed=0):
    y = net(box.sample(n, generator=torch.Generator().manual_seed(seed)))
    return y.min(0).values, y.max(0).values


def assert_partition(leaves: reach.Box, box: reach.Box, seed=0):
    """Leaves tile the box: inside it, volumes add up, and almost every point is in exactly one."""
    assert box.contains(leaves).all()
    dims = box.width > 0
    vol = torch.prod(leaves.width[:, dims], dim=1).sum()
    assert math.isclose(float(vol), float(torch.prod(box.width[dims])), rel_tol=1e-9)
    x = box.sample(2000, generator=torch.Generator().manual_seed(seed))
    inside = (x.unsqueeze(1) >= leaves.lower) & (x.unsqueeze(1) <= leaves.upper)
    count = inside.all(dim=-1).sum(dim=1)
    assert (count == 1).all()  # a point on a shared face has probability zero


def assert_valid_counterexample(net, box, prop, res):
    x = res.counterexample
    assert x.dtype == torch.float64 and x.shape == (net.input_dim,)
    assert box.contains(x)
    assert torch.equal(x.float().double(), x)  # the same point in float32
    assert prop.violated_by(net(x)) and prop.violated_by(net.to_torch(torch.float32)(x.float()).double())
    assert torch.allclose(res.output, net(x), rtol=0, atol=0)


NETS = [([2, 8, 8, 2], 1), ([3, 10, 10, 2], 2), ([5, 16, 16, 3], 3)]


@pytest.mark.parametrize("widths,seed", NETS)
@pytest.mark.parametrize("split", ["smear", "longest", "sb"])
def test_holds_when_the_target_contains_the_lp_range(widths, seed, split):
    net, box = random_net(widths, seed), random_box(widths[0], seed)
    lp = reach.bounds(net, box, "lp")
    target = reach.Box(lp.lower - 0.05 * lp.width, lp.upper + 0.05 * lp.width)
    res = reach.check(net, box, target, split=split, max_leaves=2048)
    assert res.verdict == "holds", res.stats
    assert res.leaf_verdicts == ["holds"] * len(res.leaf_verdicts) and len(res.leaf_verdicts) == len(res.leaves)
    assert_partition(res.leaves, box)


@pytest.mark.parametrize("widths,seed", NETS)
def test_violated_comes_with_a_valid_counterexample(widths, seed):
    net, box = random_net(widths, seed), random_box(widths[0], seed)
    lo, hi = sampled_range(net, box)
    target = reach.Box(lo + 0.1 * (hi - lo), hi)  # the sampled minimum is outside: violated
    res = reach.check(net, box, target)
    assert res.verdict == "violated"
    assert_valid_counterexample(net, box, LinearProperty.outside_box(target), res)
    assert res.leaf_verdicts.count("violated") == 1
    assert res.leaves[res.leaf_verdicts.index("violated")].contains(res.counterexample)
    assert_partition(res.leaves, box)


@pytest.mark.parametrize("seed", range(8))
def test_holds_is_never_returned_when_sampling_finds_a_violation(seed):
    widths = [[1, 4, 1], [2, 3, 3, 1], [2, 8, 2]][seed % 3]
    net, box = random_net(widths, seed, bias=1.0), random_box(widths[0], seed, radius=2.0)
    lo, hi = sampled_range(net, box, seed=seed)
    g = torch.Generator().manual_seed(seed)
    target = reach.Box(lo + (hi - lo) * torch.rand(lo.shape, generator=g) * 0.02, hi + 0.01)
    sampled_violation = bool((~target.contains(net(box.sample(20000, generator=g)))).any())
    res = reach.check(net, box, target, max_leaves=256)
    if sampled_violation:
        assert res.verdict != "holds"
    if res.verdict == "violated":
        assert_valid_counterexample(net, box, LinearProperty.outside_box(target), res)
    assert_partition(res.leaves, box)


def test_unknown_when_the_leaf_budget_is_spent():
    net, box = random_net([3, 10, 10, 2], 2), random_box(3, 2)
    lp = reach.bounds(net, box, "lp")
    target = reach.Box(lp.lower - 1e-3 * lp.width, lp.upper + 1e-3 * lp.width)  # holds, but hard
    res = reach.check(net, box, target, max_leaves=4)
    assert res.verdict == "unknown" and len(res.leaves) <= 4
    assert "unknown" in res.leaf_verdicts and res.stats["stopped"] == "max_leaves"
    assert_partition(res.leaves, box)


def test_timeout_gives_unknown():
    net, box = random_net([3, 10, 10, 2], 2), random_box(3, 2)
    lp = reach.bounds(net, box, "lp")
    res = reach.check(net, box, reach.Box(lp.lower, lp.upper + 1e-9), timeout=0.0)
    assert res.verdict == "unknown" and res.stats["stopped"] == "timeout"
    assert_partition(res.leaves, box)


def test_an_exception_in_the_domain_is_an_error_not_a_verdict():
    def broken(network, box, *, sound, dtype):
        raise RuntimeError("domain exploded")

    reach.register_domain("test-broken", broken, overwrite=True)
    net, box = random_net([2, 4, 1], 0), random_box(2, 0)
    with pytest.raises(RuntimeError, match="domain exploded"):
        reach.check(net, box, reach.Box([-1e9], [1e9]), domain="test-broken")


def test_any_registered_domain_works():
    def ibp(network, box, *, sound, dtype):
        return reach.bounds(network, box, "interval", sound=sound, dtype=dtype)

    reach.register_domain("test-ibp", ibp, overwrite=True)
    net, box = random_net([2, 6, 1], 4), random_box(2, 4)
    lp = reach.bounds(net, box, "lp")
    res = reach.check(net, box, reach.Box(lp.lower - 0.1, lp.upper + 0.1), domain="test-ibp", split="smear")
    assert res.verdict == "holds"
    r = reach.split_by_ratio(net, box, reach.Box(lp.lower, lp.center), domain="test-ibp")
    assert_partition(r.leaves, box)


def test_linear_property_rows_are_bounded_directly():
    """y0 - y1 <= 0 unsafe; the identity network y = (x0 + 1, x0): y0 - y1 = 1 > 0, never unsafe,
    though the output box [x0 + 1] x [x0] alone overlaps it."""
    net = reach.Network.from_layers([([[1.0, 0.0], [1.0, 0.0]], [1.0, 0.0])])
    prop = LinearProperty([(torch.tensor([[1.0, -1.0]]), torch.tensor([0.0]))])
    res = reach.check(net, reach.Box([-1.0, 0.0], [1.0, 1.0]), prop, max_leaves=1)
    assert res.verdict == "holds" and len(res.leaves) == 1


def test_split_dims_restricts_splitting_and_zero_width_dims_are_kept():
    net, box = random_net([4, 8, 2], 5), random_box(4, 5)
    box = reach.Box(box.lower, torch.cat([box.upper[:2], box.lower[2:]]))  # dims 2, 3 zero-width
    lo, hi = sampled_range(net, box)
    target = reach.Box(lo - 1e-3, hi + 1e-3)
    res = reach.check(net, box, target, split_dims=[0], max_leaves=64)
    assert torch.equal(res.leaves.lower[:, 1:], box.lower[1:].expand(len(res.leaves), -1))
    assert torch.equal(res.leaves.upper[:, 1:], box.upper[1:].expand(len(res.leaves), -1))
    with pytest.raises(ValueError, match="split_dims"):
        reach.check(net, box, target, split_dims=[7])


def test_check_is_deterministic_given_the_seed():
    net, box = random_net([3, 10, 10, 2], 2), random_box(3, 2)
    lo, hi = sampled_range(net, box)
    target = reach.Box(lo + 0.01 * (hi - lo), hi)
    a, b = reach.check(net, box, target, seed=3), reach.check(net, box, target, seed=3)
    assert a.verdict == b.verdict and torch.equal(a.leaves.lower, b.leaves.lower)
    if a.counterexample is not None:
        assert torch.equal(a.counterexample, b.counterexample)


def test_bad_arguments_have_clear_errors():
    net, box = random_net([2, 4, 1], 0), random_box(2, 0)
    with pytest.raises(ValueError, match="unknown split heuristic 'middle'"):
        reach.check(net, box, reach.Box([0.0], [1.0]), split="middle")
    with pytest.raises(ValueError, match="unknown domain"):
        reach.check(net, box, reach.Box([0.0], [1.0]), domain="nope")
    with pytest.raises(ValueError, match="dimension"):
        reach.check(net, box, reach.Box([0.0, 0.0], [1.0, 1.0]))
    with pytest.raises(ValueError, match="at least one polytope"):
        LinearProperty([])
    with pytest.raises(ValueError, match=r"b has shape \(2,\)"):
        LinearProperty([(torch.ones(1, 2), torch.ones(2))])
    with pytest.raises(ValueError, match="columns"):
        LinearProperty([(torch.ones(1, 2), torch.ones(1)), (torch.ones(1, 3), torch.ones(1))])


def test_outside_box_boundary_is_not_a_violation():
    p = LinearProperty.outside_box(reach.Box([0.0, 0.0], [1.0, 2.0]))
    y = torch.tensor([[0.5, 1.0], [1.0, 2.0], [0.0, 0.0], [1.1, 0.0], [0.5, -0.1]])
    assert p.violated_by(y).tolist() == [False, False, False, True, True]


# ------------------------------------------------------------------ the ratio test
IDENTITY = reach.Network.from_layers([([[1.0]], [0.0])])


def leaves_as_list(r):
    return [(round(float(lo), 6), round(float(hi), 6), v) for lo, hi, v in zip(r.leaves.lower[:, 0], r.leaves.upper[:, 0], r.verdicts)]


def test_ratio_test_hand_worked_half_target():
    r = reach.split_by_ratio(IDENTITY, reach.Box([0.0], [1.0]), reach.Box([0.0], [0.5]))
    assert sorted(leaves_as_list(r)) == [(0.0, 0.5, "reach"), (0.5, 1.0, "no_reach")]


def test_ratio_test_goal_denominator_hand_worked():
    """y = x on [0, 1], T = [0.5, 2] (V(T) = 1.5). Over V(R) (default) [0.5, 1] lands inside T: reach.
    Over V(T) (STAR App. D's wording) no leaf can reach: its ratio is its width / 1.5 <= 1/3 < 0.7,
    so [0.5, 1] is split down to the minimum volume and stays unknown; [0, 0.5] misses T either way."""
    box, target = reach.Box([0.0], [1.0]), reach.Box([0.5], [2.0])
    assert sorted(leaves_as_list(reach.split_by_ratio(IDENTITY, box, target))) == [
        (0.0, 0.5, "no_reach"), (0.5, 1.0, "reach")]
    r = reach.split_by_ratio(IDENTITY, box, target, denominator="goal", min_volume_ratio=0.1)
    leaves = sorted(leaves_as_list(r))
    assert leaves[0] == (0.0, 0.5, "no_reach")
    assert {v for *_, v in leaves[1:]} == {"unknown"} and leaves[-1][1] == 1.0
    assert_partition(r.leaves, box)
    # a big R covering T is "reach" over V(T): the whole box at once
    assert leaves_as_list(reach.split_by_ratio(IDENTITY, box, reach.Box([0.0], [0.3]), denominator="goal")) == [
        (0.0, 1.0, "reach")]
    with pytest.raises(ValueError, match="denominator"):
        reach.split_by_ratio(IDENTITY, box, target, denominator="target")


def test_ratio_test_hand_worked_target_at_0_3():
    """y = x on [0, 1], T = [0, 0.3], tau1 = 0.7, tau2 = 0.01, leaves down to 1/16 of the volume:
    [0, .5] has 60% of R in T -> split; [.25, .5] 20% -> split; [.25, .375] 40% -> split;
    [.25, .3125] 80% -> reach; the rest misses T."""
    r = reach.split_by_ratio(IDENTITY, reach.Box([0.0], [1.0]), reach.Box([0.0], [0.3]), min_volume_ratio=0.05)
    assert sorted(leaves_as_list(r)) == [
        (0.0, 0.25, "reach"), (0.25, 0.3125, "reach"), (0.3125, 0.375, "no_reach"),
        (0.375, 0.5, "no_reach"), (0.5, 1.0, "no_reach"),
    ]
    assert_partition(r.leaves, reach.Box([0.0], [1.0]))
    assert r.output_bounds.contains(r.leaves).all()  # y = x: each output bound holds its leaf


def test_ratio_test_stops_at_the_minimum_volume_and_the_depth():
    box, target = reach.Box([0.0], [1.0]), reach.Box([0.0], [0.3])
    r = reach.split_by_ratio(IDENTITY, box, target, tau1=1.01, tau2=-1.0, min_volume_ratio=0.1)
    assert r.verdicts == ["unknown"] * 8 and torch.allclose(r.leaves.width, torch.tensor(0.125, dtype=torch.float64))
    r = reach.split_by_ratio(IDENTITY, box, target, tau1=1.01, tau2=-1.0, min_volume_ratio=0.0, max_depth=2)
    assert len(r.verdicts) == 4


def test_smear_splits_the_dimension_the_output_depends_on():
    """y = 2 x0 on [0, 1] x [0, 4], T = [0, 1]: one split of x0 decides; the longest edge is x1."""
    net = reach.Network.from_layers([([[2.0, 0.0]], [0.0])])
    box, target = reach.Box([0.0, 0.0], [1.0, 4.0]), reach.Box([0.0], [1.0])
    smear = reach.split_by_ratio(net, box, target, split="smear")
    assert len(smear.verdicts) == 2 and sorted(smear.verdicts) == ["no_reach", "reach"]
    longest = reach.split_by_ratio(net, box, target, split="longest")
    assert len(longest.verdicts) > 2
    sb = reach.split_by_ratio(net, box, target, split="sb")
    assert len(sb.verdicts) == 2


def test_ratio_volumes_are_over_split_dims_only():
    """STAR's forward-model input: psi(s) (split) and a zero-width goal corner (not split)."""
    net = reach.Network.from_layers([([[1.0, 1.0, 1.0]], [0.0])])
    box = reach.Box([0.0, 0.0, 0.5], [1.0, 1.0, 0.5])
    r = reach.split_by_ratio(net, box, reach.Box([0.5], [1.0]), split_dims=[0, 1], min_volume_ratio=0.2)
    assert len(r.verdicts) > 1
    assert (r.leaves.lower[:, 2] == 0.5).all() and (r.leaves.upper[:, 2] == 0.5).all()
    assert (torch.prod(r.leaves.width[:, :2], dim=1) >= 0.2 - 1e-12).all()
    assert_partition(r.leaves, box)


def test_never_holds_inside_the_exact_range_and_the_witness_region_is_found():
    """The exact minimum is attained at its witness: a target that cuts 1% off the exact range
    cannot hold, and the search should find a violation (the witness is a starting hint)."""
    net, box = random_net([2, 6, 6, 1], 12), random_box(2, 12)
    ex = reach.exact_bounds(net, box)
    cut = 0.01 * (ex.upper - ex.lower)
    for target in (reach.Box(ex.lower + cut, ex.upper + 1.0), reach.Box(ex.lower - 1.0, ex.upper - cut)):
        res = reach.check(net, box, target, max_leaves=512)
        assert res.verdict == "violated"
        assert_valid_counterexample(net, box, LinearProperty.outside_box(target), res)
    pad = 0.02 * (ex.upper - ex.lower) + 1e-6
    res = reach.check(net, box, reach.Box(ex.solver_lower - pad, ex.solver_upper + pad), max_leaves=4096)
    assert res.verdict == "holds"  # the exact range is inside, with room for DeepPoly to prove it


def test_polytopes_with_several_rows():
    """Unions of multi-row polytopes; each verdict must agree with dense sampling."""
    net, box = random_net([2, 8, 8, 2], 13), random_box(2, 13)
    lo, hi = sampled_range(net, box)
    both_high = (-torch.eye(2), -(hi - 0.2 * (hi - lo)))  # y0 and y1 both in their top 20%
    impossible = (-torch.eye(2), -(hi + 1.0))
    low0 = (torch.tensor([[1.0, 0.0]]), lo[:1] + 0.5 * (hi[:1] - lo[:1]))  # y0 in its lower half
    y = net(box.sample(50000, generator=torch.Generator().manual_seed(1)))
    for unsafe, expect in (([impossible], "holds"), ([impossible, low0], "violated"), ([both_high, impossible], "violated")):
        prop = LinearProperty(unsafe)
        assert bool(prop.violated_by(y).any()) == (expect == "violated")
        res = reach.check(net, box, prop, max_leaves=2048)
        assert res.verdict == expect
        if expect == "violated":
            assert_valid_counterexample(net, box, prop, res)


def _batch_of_one(box: reach.Box) -> reach.Box:
    return reach.Box(box.lower.unsqueeze(0), box.upper.unsqueeze(0))


@pytest.mark.parametrize("split", ["smear", "relu"])
def test_a_batch_of_one_box_is_checked_as_that_box(split):
    """reach.bounds takes (1, n); so does check, with the same answer as for (n,) (input box and
    target), while a batch of two is refused, naming its shape."""
    net, box = random_net([3, 10, 10, 2], 2), random_box(3, 2)
    lo, hi = sampled_range(net, box)
    for target in (reach.Box(lo - 1.0, hi + 1.0), reach.Box(lo + 0.1 * (hi - lo), hi)):  # holds, violated
        one = reach.check(net, box, target, split=split)
        batched = reach.check(net, _batch_of_one(box), _batch_of_one(target), split=split)
        assert batched.verdict == one.verdict and one.verdict in ("holds", "violated")
        if one.counterexample is not None:
            assert torch.equal(batched.counterexample, one.counterexample)
            assert batched.counterexample.shape == (net.input_dim,)
    two = reach.Box.stack([box, box])
    with pytest.raises(ValueError, match=r"check: input_box must be one box.*\(2, 3\)"):
        reach.check(net, two, reach.Box(lo, hi))


def test_the_targeted_attack_confirms_what_it_returns_and_runs_once():
    from reach.bab import _Falsifier
    from reach.testing import random_network

    net = random_network([4, 16, 16, 3], seed=0)
    box = reach.Box(torch.full((4,), -1.0, dtype=torch.float64), torch.full((4,), 1.0, dtype=torch.float64))
    ex = reach.exact_bounds(net, box)
    # two polytopes: y_1 near its exact maximum (a small region), and y_2 above its maximum (empty)
    q1 = float(ex.upper[1]) - 0.02 * float(ex.upper[1] - ex.lower[1])
    A1 = torch.tensor([[0.0, -1.0, 0.0]], dtype=torch.float64)
    A2 = torch.tensor([[0.0, 0.0, -1.0]], dtype=torch.float64)
    prop = LinearProperty([(A1, torch.tensor([-q1], dtype=torch.float64)),
                           (A2, torch.tensor([-float(ex.upper[2]) - 1.0], dtype=torch.float64))])
    fal = _Falsifier(net, prop, box, 64, torch.Generator().manual_seed(0))
    hit = fal.targeted()
    assert hit is not None
    x, out = hit
    assert bool(box.contains(x)) and bool(prop.violated_by(net(x))) and bool(prop.violated_by(net(x.float()).double()))
    assert fal.targeted() is None  # once per search
    safe = LinearProperty([(A2, torch.tensor([-float(ex.upper[2]) - 1.0], dtype=torch.float64))])
    assert _Falsifier(net, safe, box, 64, torch.Generator().manual_seed(0)).targeted() is None


def test_the_targeted_attack_waits_until_the_search_has_cost_as_much():
    from reach.bab import _Falsifier
    from reach.testing import random_network

    net = random_network([5, 50, 50, 50, 5], seed=0)
    box = reach.Box(torch.full((5,), -1.0, dtype=torch.float64), torch.full((5,), 1.0, dtype=torch.float64))
    prop = LinearProperty([(torch.eye(5, dtype=torch.float64)[:1], torch.zeros(1, dtype=torch.float64))])
    fal = _Falsifier(net, prop, box, 64, torch.Generator().manual_seed(0))
    # the attack: 12,201 samples (2^26 multiply-adds / 5,500 weights) + 3 x 100 steps x 1 polytope
    # x 8 points = 14,601 forward passes; a bounded box counts 150 (the hidden neurons)
    assert not fal.targeted_due(1) and not fal.targeted_due(97)
    assert fal.targeted_due(98)
    fal.targeted()
    assert not fal.targeted_due(10**9)  # once


@pytest.mark.parametrize("split", ["smear", "relu"])
def test_a_counterexample_of_the_targeted_attack_marks_the_leaf_holding_it(monkeypatch, split):
    """With the round's search switched off only the targeted attack can refute, in a later round
    than the first: the verdict comes with a valid counterexample and, for input splitting,
    exactly one violated leaf, which holds it, the leaves still tiling the box."""
    from reach.bab import _Falsifier

    monkeypatch.setattr(_Falsifier, "search", lambda self, lo, hi: None)
    net, box = random_net([3, 10, 10, 2], 2), random_box(3, 2)
    lo, hi = sampled_range(net, box)
    target = reach.Box(lo + 0.05 * (hi - lo), hi)  # violated: y_0 reaches below lo + 5%
    r = reach.check(net, box, target, "deeppoly", split=split, max_leaves=10_000)
    assert r.verdict == "violated", r.stats
    assert_valid_counterexample(net, box, LinearProperty.outside_box(target), r)
    if split == "smear":  # (ReLU splitting refutes it in its first round, by the bound's own minimisers)
        assert r.stats["rounds"] > 1 and r.leaf_verdicts.count("violated") == 1
        i = r.leaf_verdicts.index("violated")
        assert bool(reach.Box(r.leaves.lower[i], r.leaves.upper[i]).contains(r.counterexample))
        assert_partition(r.leaves, box)
