"""Soundness of every domain: no sampled, vertex or gradient-found input, evaluated in float32 or
float64, has an output outside the bounds. Property tests over random networks and boxes (the
strategies of reach.testing), plus realistic networks."""

import pytest
import torch
from hypothesis import given, settings

from tests.profiles import examples
from reach import Box, bounds, get_domain
from reach.testing import candidate_points, check_sound, network_and_box, random_network

DOMAINS = [("interval", {}), ("zonotope", {}), ("zonotope", {"intersect_interval": True}), ("deeppoly", {}),
           ("interval-native", {}), ("deeppoly-native", {})]  # the C++ kernels (the torch code where unbuilt)
UNSOUND_RTOL = 1e-9  # sound=False holds in exact arithmetic: checked against float64 evaluation,
# with an absolute slack relative to the largest magnitude inside the network (rounding scale)


def _magnitude(net, box):
    res = get_domain("interval").run(net, box)
    return max(float(torch.maximum(lo.abs(), hi.abs()).max()) for lo, hi in res.layer_bounds)


def _check_all(net, box, samples=48, pgd_starts=2, pgd_steps=8):
    pts = candidate_points(net, box, samples=samples, pgd_starts=pgd_starts, pgd_steps=pgd_steps, seed=0)
    atol = UNSOUND_RTOL * _magnitude(net, box)
    for name, opts in DOMAINS:
        for dtype in (torch.float64, torch.float32):
            r = check_sound(net, box, name, sound=True, dtype=dtype, points=pts, **opts)
            assert r.ok, f"{r} (options {opts}); input {r.input.tolist()} bounds {r.bounds}"
        r = check_sound(
            net, box, name, sound=False, tolerance=UNSOUND_RTOL, atol=atol, points=pts, eval_dtypes=(torch.float64,),
            **opts,
        )
        assert r.ok, f"{r} (options {opts}); input {r.input.tolist()}"


@settings(max_examples=examples(2000))
@given(network_and_box(max_depth=4, max_width=64))
def test_every_domain_is_sound_on_random_networks(case):
    net, box = case
    _check_all(net, box)


@settings(max_examples=examples(300))
@given(network_and_box(max_depth=3, max_width=3, max_input_dim=2))
def test_every_domain_is_sound_on_tiny_networks_with_wide_boxes(case):
    """Tiny networks are where unsound relaxations show (VERIFICATION.md)."""
    net, box = case
    _check_all(net, box, samples=128, pgd_starts=4, pgd_steps=12)


@pytest.mark.parametrize(
    "widths", [[15, 32, 32, 5], [5, 50, 50, 50, 50, 50, 50, 5], [30, 64, 64, 30]], ids=["star-fwd", "acas-size", "wide"]
)
@pytest.mark.parametrize("half_width", [1e-3, 0.05, 0.5])
def test_realistic_networks_float32_and_float64(widths, half_width):
    net = random_network(widths, seed=7)
    g = torch.Generator().manual_seed(1)
    centers = torch.randn(3, widths[0], generator=g, dtype=torch.float64)
    for c in centers:
        box = Box(c - half_width, c + half_width)
        _check_all(net, box, samples=512, pgd_starts=4, pgd_steps=20)


def test_float32_module_outputs_inside_sound_bounds():
    """The float32 torch module itself (not reach's evaluation) stays inside: 100k samples."""
    net = random_network([15, 32, 32, 5], seed=3)
    m = net.to_torch(torch.float32)
    box = Box(torch.full((15,), -0.2, dtype=torch.float64), torch.full((15,), 0.3, dtype=torch.float64))
    x = box.sample(100_000, torch.Generator().manual_seed(0)).float()
    y = m(x).double()
    for name, opts in DOMAINS:
        for dtype in (torch.float64, torch.float32):
            b = bounds(net, box, name, dtype=dtype, **opts)
            assert (y >= b.lower).all() and (y <= b.upper).all(), name


@pytest.mark.parametrize("scale,dead", [(1.0, 0.0), (1e-6, 0.0), (1e3, 0.3), (1.0, 0.5)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_large_batches_are_sound_and_match_single_boxes(scale, dead, dtype):
    """Big batches take other code paths (reused workspaces, subnormal scaling, the generator
    layout of the zonotope): every box of a 1,024-box batch is checked against sampled and
    corner points in float32 and float64, and a few boxes against their one-box bounds."""
    widths = [6, 48, 48, 48, 4]
    net = random_network(widths, seed=11, scale=scale, dead_fraction=dead)
    g = torch.Generator().manual_seed(2)
    c = torch.randn(1024, widths[0], generator=g, dtype=torch.float64) * (1 + 10 * (scale > 10))
    hw = torch.rand(1024, widths[0], generator=g, dtype=torch.float64) * 0.3
    hw[::7] = 0.0  # some zero-width boxes in the batch
    box = Box(c - hw, c + hw)
    x = torch.cat([box.sample(24, g), box.vertices()[:, ::5]], dim=1)  # (1024, N, 6)
    y64 = net(x)
    y32 = net(x.float()).double()
    for name, opts in DOMAINS:
        out = bounds(net, box, name, dtype=dtype, **opts)
        lo, hi = out.lower.unsqueeze(1), out.upper.unsqueeze(1)
        for y in (y64, y32):
            assert (y >= lo).all() and (y <= hi).all(), (name, opts)
        for i in (0, 7, 500):
            one = bounds(net, box[i], name, dtype=dtype, **opts)
            tol = 1e-4 if dtype == torch.float32 else 1e-9
            scale_i = 1 + out.upper[i].abs().max()
            assert torch.allclose(one.lower, out.lower[i], rtol=tol, atol=tol * scale_i), (name, i)
            assert torch.allclose(one.upper, out.upper[i], rtol=tol, atol=tol * scale_i), (name, i)


@pytest.mark.parametrize("flush", [False, True], ids=["subnormals", "flush-to-zero"])
@pytest.mark.parametrize("scale", [1e-39, 1e-310], ids=["float32-subnormal", "float64-subnormal"])
def test_sound_where_values_underflow_with_and_without_flush_to_zero(scale, flush):
    """Weights, biases and layer outputs in the subnormal range of float32 (1e-39) or float64
    (1e-310), products underflowing. star's training flushes subnormals to zero (run.flush_denormal): the
    bounds, computed and checked under that setting, still hold (one smallest normal per
    operation in reach/rounding.py)."""
    net = random_network([4, 16, 16, 16, 3], seed=5, scale=scale)
    box = Box(torch.full((4,), -1.0, dtype=torch.float64), torch.full((4,), 1.5, dtype=torch.float64))
    try:
        torch.set_flush_denormal(flush)
        pts = candidate_points(net, box, samples=256, pgd_starts=2, pgd_steps=8, seed=0)
        for name, opts in DOMAINS:
            for dtype in (torch.float64, torch.float32):
                r = check_sound(net, box, name, sound=True, dtype=dtype, points=pts, **opts)
                assert r.ok, f"{r} ({name} {opts}, flush {flush})"
    finally:
        torch.set_flush_denormal(False)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_deeppoly_linear_bounds_hold_at_zero_width_boxes(dtype):
    """DeepPoly's linear bounds (extra["linear"]) of a zero-width box are the network's own
    linear map up to the rounding charges alone (every ReLU is stable): evaluated exactly enough
    (float64) at the box's point they must still enclose the float64 and float32 outputs. Unlike
    the sampled checks above, no interval intersection or concretisation slack hides an
    under-charged substitution step: dropping DeepPoly._subst_error's slack makes this fail
    (16 of 600 bounds), a quarter of it does not."""
    import numpy as np
    bad = []
    for seed in range(150):
        rng = np.random.default_rng(seed)
        width = int(rng.choice([8, 32, 128, 256]))
        widths = [int(rng.integers(2, 20))] + [width] * int(rng.integers(2, 6)) + [int(rng.integers(1, 6))]
        net = random_network(widths, seed=seed, scale=float(rng.choice([1.0, 3.0, 0.3])))
        c = torch.from_numpy(rng.standard_normal((32, widths[0])) * float(rng.choice([1, 10, 100])))
        ys = [net(c), net(c.float()).double()]
        for opts in ({}, {"concretize_every_layer": False}):
            lin = get_domain("deeppoly", dtype=dtype, **opts).run(net, Box(c, c)).extra["linear"]
            up = (lin.upper_A.double() @ c.unsqueeze(-1)).squeeze(-1) + lin.upper_b.double()
            lo = (lin.lower_A.double() @ c.unsqueeze(-1)).squeeze(-1) + lin.lower_b.double()
            for y in ys:
                if not ((lo <= y).all() and (y <= up).all()):
                    bad.append((seed, widths, opts, float(torch.minimum(up - y, y - lo).min())))
    assert not bad, bad[:5]


def test_deeppoly_shared_first_step_is_m_times_w():
    """DeepPoly's first chain step for rows shared by a batch (reach.domains.deeppoly.
    _shared_relu_step) computes M W = (P diag(lambda) + N diag(alpha)) W without forming M:
    the same matrix as the explicit product, and each box's slopes used for its own rows only."""
    from reach.domains.deeppoly import ReluRelaxation, _shared_relu_step

    g = torch.Generator().manual_seed(5)
    lam = torch.randn(12, 9, generator=g, dtype=torch.float64)
    P, N = lam.clamp(min=0), lam.clamp(max=0)
    W = torch.randn(9, 4, generator=g, dtype=torch.float64)
    su = torch.rand(20, 9, generator=g, dtype=torch.float64)
    sl = (torch.rand(20, 9, generator=g) > 0.5).to(torch.float64)
    relax = ReluRelaxation(su, torch.zeros_like(su), sl)
    explicit = (P * su.unsqueeze(1) + N * sl.unsqueeze(1)) @ W
    assert torch.allclose(_shared_relu_step(P, N, relax, W, None), explicit, rtol=1e-13, atol=1e-13)
    out = torch.empty(20, 12, 4, dtype=torch.float64)
    assert _shared_relu_step(P, N, relax, W, out) is out and torch.allclose(out, explicit, rtol=1e-13, atol=1e-13)
    swapped = relax._replace(upper_slope=sl, lower_slope=su)  # a planted bug is visible
    assert not torch.allclose(_shared_relu_step(P, N, swapped, W, None), explicit, rtol=1e-6, atol=1e-6)


def test_deeppoly_takes_the_shared_first_step_for_narrow_layers_only(monkeypatch):
    """The shared step does twice the multiply-adds of forming M and builds Q (2n, 2R, n_in)
    first: for layers of more than 64 inputs (mnist_fc's 784 and 256: 15x slower at 16 boxes) the
    chain forms M, whatever the batch; narrow layers in batches of 16 or more take it. Either
    way the bounds are the same up to rounding."""
    from reach.domains import deeppoly as deeppoly_module

    real, taken = deeppoly_module._shared_relu_step, []
    monkeypatch.setattr(deeppoly_module, "_shared_relu_step", lambda *a: taken.append(a[3].shape) or real(*a))
    for widths, expect in (([100, 80, 80, 3], False), ([10, 30, 30, 3], True)):
        net = random_network(widths, seed=1)
        g = torch.Generator().manual_seed(0)
        c = torch.randn(20, widths[0], generator=g, dtype=torch.float64)
        batch = Box(c - 0.05, c + 0.05)
        taken.clear()
        together = bounds(net, batch, "deeppoly")
        assert bool(taken) == expect, (widths, taken)
        alone = [bounds(net, Box(c[i] - 0.05, c[i] + 0.05), "deeppoly") for i in range(3)]
        for i, one in enumerate(alone):
            assert torch.allclose(together.lower[i], one.lower, rtol=1e-9, atol=1e-9)
            assert torch.allclose(together.upper[i], one.upper, rtol=1e-9, atol=1e-9)


@settings(max_examples=examples(300))
@given(network_and_box(max_depth=4, max_width=64))
def test_deeppoly_is_sound_on_random_networks_in_batches(case):
    """Batches of 16 boxes or more take DeepPoly's shared first step (_shared_relu_step), which
    single boxes never do: the case's box, in a batch with 19 of its sub-boxes, is checked against
    its sampled, vertex and gradient-searched points, in float32 and float64."""
    net, box = case
    lo, hi = box.lower.reshape(-1), box.upper.reshape(-1)
    g = torch.Generator().manual_seed(3)
    a = lo + (hi - lo) * torch.rand(19, lo.numel(), generator=g, dtype=lo.dtype)
    b = lo + (hi - lo) * torch.rand(19, lo.numel(), generator=g, dtype=lo.dtype)
    batch = Box(torch.cat([lo[None], torch.minimum(a, b)]), torch.cat([hi[None], torch.maximum(a, b)]))
    found = candidate_points(net, Box(lo, hi), samples=48, pgd_starts=2, pgd_steps=8, seed=0)
    pts = torch.cat(list(found.values()))
    for dtype in (torch.float64, torch.float32):
        out = bounds(net, batch, "deeppoly", dtype=dtype)
        for y in (net(pts), net(pts.float()).double()):
            assert (y >= out.lower[0]).all() and (y <= out.upper[0]).all(), dtype
