"""The tightness relations of VERIFICATION.md that may be asserted, and its counterexamples."""

import pytest
import torch

from reach import DOMAINS, Box, DeepPoly, Network, Zonotope, bounds, get_domain
from reach.testing import random_network

ALL = ["interval", "zonotope", "deeppoly"]


def stable_cases(n_cases=6):
    """(network, box) pairs with no unstable ReLU: tiny boxes around random points."""
    out = []
    for seed in range(200):
        net = random_network([4, 16, 16, 3], seed=seed)
        c = torch.randn(4, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
        box = Box(c - 1e-3, c + 1e-3)
        res = get_domain("interval").run(net, box)
        if all(((lo >= 0) | (hi <= 0)).all() for lo, hi in res.layer_bounds[:-1]):
            out.append((net, box))
        if len(out) == n_cases:
            return out
    raise AssertionError("could not build networks with no unstable neuron")


@pytest.mark.parametrize("domain", ["zonotope", "deeppoly"])
def test_exact_when_no_relu_is_unstable(domain):
    for net, box in stable_cases():
        v = net(box.vertices())  # the network is affine on the box: extremes at vertices
        exact_lo, exact_hi = v.min(0).values, v.max(0).values
        b = bounds(net, box, domain, sound=False)
        assert torch.allclose(b.lower, exact_lo, rtol=1e-12, atol=1e-12)
        assert torch.allclose(b.upper, exact_hi, rtol=1e-12, atol=1e-12)
        s = bounds(net, box, domain)  # sound: wider only by the float32 error terms
        assert (s.lower <= exact_lo).all() and (s.upper >= exact_hi).all()
        assert torch.allclose(s.lower, exact_lo, rtol=1e-5, atol=1e-5)
        assert torch.allclose(s.upper, exact_hi, rtol=1e-5, atol=1e-5)


def test_interval_is_not_exact_on_those_networks():
    widths = []
    for net, box in stable_cases():
        v = net(box.vertices())
        b = bounds(net, box, "interval", sound=False)
        widths.append(float(((b.upper - b.lower) - (v.max(0).values - v.min(0).values)).max()))
    assert max(widths) > 1e-6


@pytest.mark.parametrize("domain", ALL)
def test_zero_width_box_gives_zero_width_output(domain):
    net = random_network([6, 32, 32, 4], seed=1)
    for seed in range(5):
        x = torch.randn(5, 6, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
        b = bounds(net, Box.point(x), domain, sound=False)
        y = net(x)
        assert torch.allclose(b.lower, y, rtol=1e-12, atol=1e-12) and torch.allclose(b.upper, y, rtol=1e-12, atol=1e-12)
        # sound: as wide as the float32 evaluation error of the network can be (~3e-5 relative
        # here: gamma32 of 35-term dot products, times the magnitudes inside, over 3 layers)
        s = bounds(net, Box.point(x), domain)
        assert (s.upper - s.lower).max() < 1e-4 * (1 + y.abs().max())


def test_first_layer_bounds_are_identical_for_all_domains():
    net = random_network([5, 20, 20, 3], seed=2)
    c = torch.randn(7, 5, dtype=torch.float64)
    box = Box(c - 0.5, c + 0.5)
    ref = get_domain("interval", sound=False).run(net, box).layer_bounds[0]
    for d in ALL:
        lo, hi = get_domain(d, sound=False).run(net, box).layer_bounds[0]
        assert torch.allclose(lo, ref[0], rtol=1e-13, atol=1e-13) and torch.allclose(hi, ref[1], rtol=1e-13, atol=1e-13), d
    # and the first layer is exact: attained at vertices
    W, b = net.layers[0].W, net.layers[0].b
    v = box.vertices() @ W.T + b
    assert torch.allclose(ref[0], v.min(-2).values) and torch.allclose(ref[1], v.max(-2).values)


@pytest.mark.parametrize("sound", [True, False])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_deeppoly_inside_interval_at_every_layer(sound, dtype):
    for seed in range(5):
        net = random_network([8, 32, 32, 32, 4], seed=seed)
        c = torch.randn(64, 8, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
        box = Box(c - 0.3, c + 0.3)
        iv = get_domain("interval", sound=sound, dtype=dtype).run(net, box)
        dp = get_domain("deeppoly", sound=sound, dtype=dtype).run(net, box)
        for (il, ih), (dl, dh) in zip(iv.layer_bounds, dp.layer_bounds):
            assert (dl >= il).all() and (dh <= ih).all()
        zi = get_domain("zonotope", sound=sound, dtype=dtype, intersect_interval=True).run(net, box)
        assert (zi.output.lower >= iv.output.lower).all() and (zi.output.upper <= iv.output.upper).all()


def test_interval_is_monotone_under_splitting():
    net = random_network([4, 32, 32, 3], seed=4)
    c = torch.randn(16, 4, dtype=torch.float64)
    parent = Box(c - 0.4, c + 0.4)
    p = bounds(net, parent, "interval")
    for dim in range(4):
        for child in parent.split(dim):
            ch = bounds(net, child, "interval")
            # monotone up to the rounding of the bound computation itself (one ulp-scale term)
            slack = 1e-12 * (1 + p.upper.abs().maximum(p.lower.abs()))
            assert (ch.lower >= p.lower - slack).all() and (ch.upper <= p.upper + slack).all()


def test_batched_bounds_equal_one_box_at_a_time():
    net = random_network([6, 24, 24, 3], seed=5)
    c = torch.randn(10, 6, dtype=torch.float64)
    box = Box(c - torch.rand(10, 6, dtype=torch.float64), c + torch.rand(10, 6, dtype=torch.float64))
    for d in ALL:
        batch = bounds(net, box, d)
        for i in range(10):
            one = bounds(net, box[i], d)
            assert torch.allclose(one.lower, batch.lower[i], rtol=1e-12, atol=1e-12), d
            assert torch.allclose(one.upper, batch.upper[i], rtol=1e-12, atol=1e-12), d
    nested = Box(c.reshape(2, 5, 6) - 0.1, c.reshape(2, 5, 6) + 0.1)
    assert bounds(net, nested).shape == (2, 5, 3)


# ------------------------------------------------------------- VERIFICATION.md's counterexamples
def neg_relu():
    """y = -relu(x)."""
    return Network.from_layers([(torch.ones(1, 1), torch.zeros(1)), (-torch.ones(1, 1), torch.zeros(1))])


def relu_then_identity():
    """y = relu(x), with the ReLU inside the network (an identity layer after it)."""
    return Network.from_layers([(torch.ones(1, 1), torch.zeros(1)), (torch.ones(1, 1), torch.zeros(1))])


def _b(net, lo, hi, domain, **kw):
    b = get_domain(domain, **kw).run(net, Box([lo], [hi])).output
    return b.lower.item(), b.upper.item()


def test_counterexample_neg_relu_on_minus1_2():
    """x in [-1, 2], y = -relu(x): true [-2, 0]; interval [-2, 0]; zonotope [-2, 0.667];
    back-substitution-only DeepPoly [-2, 1]."""
    net = neg_relu()
    assert _b(net, -1, 2, "interval", sound=False) == pytest.approx((-2.0, 0.0))
    assert _b(net, -1, 2, "zonotope", sound=False) == pytest.approx((-2.0, 2 / 3))
    assert _b(net, -1, 2, "deeppoly", sound=False, concretize_every_layer=False) == pytest.approx((-2.0, 1.0))
    # ours concretises at every layer and intersects with interval: never looser than interval
    assert _b(net, -1, 2, "deeppoly", sound=False) == pytest.approx((-2.0, 0.0))
    assert _b(net, -1, 2, "zonotope", sound=False, intersect_interval=True) == pytest.approx((-2.0, 0.0))
    lo, hi = _b(net, -1, 2, "deeppoly")
    assert lo <= -2.0 and hi >= 0.0 and hi < 1e-6


def test_counterexample_relu_on_minus2_1():
    """x in [-2, 1], y = relu(x): zonotope's lower bound is -0.667, DeepPoly's 0."""
    net = relu_then_identity()
    assert _b(net, -2, 1, "zonotope", sound=False) == pytest.approx((-2 / 3, 1.0))
    assert _b(net, -2, 1, "deeppoly", sound=False) == pytest.approx((0.0, 1.0))
    assert _b(net, -2, 1, "deeppoly", sound=False, concretize_every_layer=False) == pytest.approx((0.0, 1.0))


# ------------------------------------------------------------- entry point errors
def test_unknown_domain_lists_the_available_ones():
    with pytest.raises(ValueError, match=r"unknown domain 'octagon'; available: .*deeppoly"):
        bounds(neg_relu(), Box([0.0], [1.0]), "octagon")


def test_box_dimension_mismatch_is_named():
    with pytest.raises(ValueError, match="dimension 2 but the network expects 1"):
        bounds(neg_relu(), Box([0.0, 0.0], [1.0, 1.0]))


def test_bad_dtype_and_non_box():
    with pytest.raises(ValueError, match="dtype"):
        DeepPoly(dtype=torch.float16)
    with pytest.raises(TypeError, match="reach.Box"):
        Zonotope().run(neg_relu(), torch.zeros(1))


def test_registry_names():
    assert {"interval", "zonotope", "deeppoly"} <= set(DOMAINS)
