"""Bounds on the device of the boxes, and the arithmetic the error model assumes.

The CPU tests run everywhere: they switch torch's float32 matrix products to bf16 / TF32 (which
`torch.set_float32_matmul_precision("medium")` does on CPUs too) and check that the bounds still
hold, because every domain runs with IEEE products (reach.rounding.ieee_matmuls), and that the
caller's settings come back. The CUDA tests run only where a GPU is present: every domain on
boxes on the GPU gives bounds on the GPU, sound against the network evaluated on the CPU and on
the GPU, in float32 and float64, with TF32 switched on by the caller. `REACH_TEST_DEVICE=cpu`
runs those same tests with the CPU as "the device" (a dry run of the test code where no GPU is
at hand; it proves nothing about GPUs)."""

import os

import pytest
import torch
from hypothesis import given, settings

import reach
from reach import Box, get_domain
from reach.rounding import ieee_matmuls, reduced_precision_matmuls
from reach.testing import candidate_points, check_sound, network_and_box, random_network
from tests.profiles import examples

DOMAINS = [("interval", {}), ("zonotope", {}), ("zonotope", {"intersect_interval": True}), ("deeppoly", {}),
           ("deeppoly", {"concretize_every_layer": False}), ("alpha-crown", {"iters": 5})]
DEVICE = torch.device(os.environ.get("REACH_TEST_DEVICE", "cuda"))
needs_cuda = pytest.mark.skipif(DEVICE.type == "cuda" and not torch.cuda.is_available(),
                                reason="no CUDA device: the GPU checks run only where one is present")


def _on(box):
    return Box(box.lower.to(DEVICE), box.upper.to(DEVICE))


def _on_device(t):
    return t.device.type == DEVICE.type


def _precision_state():
    if hasattr(torch.backends.cuda.matmul, "fp32_precision"):  # torch >= 2.9
        return (torch.backends.cuda.matmul.fp32_precision, torch.backends.mkldnn.matmul.fp32_precision)
    return (torch.get_float32_matmul_precision(), torch.backends.cuda.matmul.allow_tf32)


@pytest.fixture
def reduced_precision(request):
    """torch's float32 matmul precision set as the test asks, and reset to the default after."""
    torch.set_float32_matmul_precision(request.param)
    try:
        yield request.param
    finally:
        torch.set_float32_matmul_precision("highest")


@pytest.mark.parametrize("reduced_precision", ["medium", "high"], indirect=True)
@pytest.mark.parametrize("name,opts", DOMAINS)
def test_float32_bounds_hold_when_the_caller_enables_reduced_precision_matmuls(reduced_precision, name, opts):
    """Zero-width boxes: the bounds are the output itself up to the rounding terms (~1e-6), so
    products in bf16 (~1e-2 off, "medium" on this project's CPUs) would put them outside."""
    assert reduced_precision_matmuls(), "the precision setting did not take"
    net = random_network([15, 32, 32, 5], seed=3)
    c = torch.randn(64, 15, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    with ieee_matmuls():  # the reference outputs, as the network runs in IEEE arithmetic
        ys = [net(c), net(c.float()).double()]
    before = _precision_state()
    out = get_domain(name, dtype=torch.float32, **opts).run(net, Box(c, c)).output
    assert _precision_state() == before, "the caller's matmul precision was not restored"
    assert torch.get_float32_matmul_precision() == reduced_precision
    for y in ys:
        assert (y >= out.lower).all() and (y <= out.upper).all(), (name, opts)


@pytest.mark.parametrize("name,opts", DOMAINS)
def test_bounds_inside_a_bf16_autocast_region_are_float32_and_sound(name, opts):
    net = random_network([15, 32, 32, 5], seed=3)
    c = torch.randn(64, 15, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    ys = [net(c), net(c.float()).double()]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = get_domain(name, dtype=torch.float32, **opts).run(net, Box(c, c)).output
        assert torch.is_autocast_enabled("cpu")
    assert out.lower.dtype == torch.float32
    for y in ys:
        assert (y >= out.lower).all() and (y <= out.upper).all(), (name, opts)


def test_ieee_matmuls_switches_reduced_precision_off_and_restores_it():
    torch.manual_seed(0)
    A, B = torch.randn(256, 256), torch.randn(256, 256)
    exact = A.double() @ B.double()
    ieee_err = float(((A @ B).double() - exact).abs().max())
    for setting in ("medium", "high"):
        torch.set_float32_matmul_precision(setting)
        try:
            state = _precision_state()
            with ieee_matmuls():
                assert reduced_precision_matmuls() == []
                assert float(((A @ B).double() - exact).abs().max()) == ieee_err
            assert _precision_state() == state and torch.get_float32_matmul_precision() == setting
        finally:
            torch.set_float32_matmul_precision("highest")
    torch.backends.cuda.matmul.allow_tf32 = True
    try:
        assert reduced_precision_matmuls() == ["cuda: tf32"]
        with ieee_matmuls():
            assert reduced_precision_matmuls() == []
        assert torch.backends.cuda.matmul.allow_tf32
    finally:
        torch.backends.cuda.matmul.allow_tf32 = False
    assert reduced_precision_matmuls() == []


def test_a_plug_in_domain_subclass_runs_with_ieee_matmuls_too():
    class Probe(reach.Domain):
        name = "probe"

        def run(self, network, box):
            self.seen = reduced_precision_matmuls()
            return get_domain("interval").run(network, box)

    torch.set_float32_matmul_precision("medium")
    try:
        p = Probe()
        net = random_network([3, 4, 2], seed=0)
        p.run(net, Box(torch.zeros(3, dtype=torch.float64), torch.ones(3, dtype=torch.float64)))
        assert p.seen == [] and reduced_precision_matmuls() != []
    finally:
        torch.set_float32_matmul_precision("highest")


# ---------------------------------------------------------------------------- on a GPU
def _cuda_bound_fn(name, opts, dtype):
    """A bound function for check_sound: the box moved to the GPU, bounds computed there (and
    checked to be there), returned on the CPU."""

    def fn(network, box):
        out = get_domain(name, dtype=dtype, **opts).run(network, _on(box)).output
        assert _on_device(out.lower) and _on_device(out.upper) and _on_device(out.empty), (name, opts)
        return Box(out.lower.cpu(), out.upper.cpu(), _check=False)

    fn.__name__ = f"{name} on {DEVICE}"
    return fn


def _check_on_cuda(net, box, samples=48, pgd_starts=2, pgd_steps=8):
    pts = candidate_points(net, box, samples=samples, pgd_starts=pgd_starts, pgd_steps=pgd_steps, seed=0)
    for name, opts in DOMAINS:
        for dtype in (torch.float64, torch.float32):
            fn = _cuda_bound_fn(name, opts, dtype)
            r = check_sound(net, box, fn, points=pts)  # evaluated on the CPU
            assert r.ok, f"{r} (options {opts}, {dtype}); input {r.input.tolist()}"
            b = fn(net, box)
            for x in pts.values():  # and as the network runs on the GPU
                for ev in (torch.float64, torch.float32):
                    y = net(x.to(DEVICE, ev)).double().cpu()
                    assert (y >= b.lower).all() and (y <= b.upper).all(), (name, opts, dtype, ev)


@needs_cuda
@settings(max_examples=examples(300), deadline=None)
@given(network_and_box(max_depth=4, max_width=64))
def test_every_domain_is_sound_on_cuda(case):
    net, box = case
    _check_on_cuda(net, box)


@needs_cuda
@pytest.mark.parametrize("widths", [[15, 32, 32, 5], [5, 50, 50, 50, 50, 50, 50, 5]], ids=["star-fwd", "acas-size"])
def test_every_domain_is_sound_on_cuda_on_realistic_networks_with_tf32_switched_on(widths):
    net = random_network(widths, seed=7)
    torch.backends.cuda.matmul.allow_tf32 = True  # what a training script on an Ampere GPU may do
    try:
        for half_width in (0.0, 1e-3, 0.05):
            c = torch.randn(widths[0], generator=torch.Generator().manual_seed(1), dtype=torch.float64)
            _check_on_cuda(net, Box(c - half_width, c + half_width), samples=256, pgd_starts=4, pgd_steps=20)
        assert torch.backends.cuda.matmul.allow_tf32
    finally:
        torch.backends.cuda.matmul.allow_tf32 = False


@needs_cuda
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_big_batches_on_cuda_are_sound_and_close_to_the_cpu_bounds(dtype):
    """The workspace, per-box neuron selection and subnormal-scaling paths, on the GPU: every box
    of a 1,024-box batch against sampled and corner points, and the bounds near the CPU's (the
    same formulas; only the summation order differs)."""
    widths = [6, 48, 48, 48, 4]
    net = random_network(widths, seed=11)
    g = torch.Generator().manual_seed(2)
    c = torch.randn(1024, widths[0], generator=g, dtype=torch.float64)
    hw = torch.rand(1024, widths[0], generator=g, dtype=torch.float64) * 0.3
    box = Box(c - hw, c + hw)
    x = torch.cat([box.sample(24, g), box.vertices()[:, ::5]], dim=1)
    ys = [net(x), net(x.float()).double(), net(x.to(DEVICE)).cpu(), net(x.to(DEVICE).float()).double().cpu()]
    for name, opts in DOMAINS:
        gpu = get_domain(name, dtype=dtype, **opts).run(net, _on(box)).output
        assert _on_device(gpu.lower)
        lo, hi = gpu.lower.cpu().unsqueeze(1), gpu.upper.cpu().unsqueeze(1)
        for y in ys:
            assert (y >= lo).all() and (y <= hi).all(), (name, opts)
        cpu = get_domain(name, dtype=dtype, **opts).run(net, box).output
        tol = 1e-3 if dtype == torch.float32 else 1e-9
        scale = 1 + cpu.upper.abs().amax()
        assert torch.allclose(gpu.lower.cpu(), cpu.lower, rtol=tol, atol=tol * scale), (name, opts)
        assert torch.allclose(gpu.upper.cpu(), cpu.upper, rtol=tol, atol=tol * scale), (name, opts)


@needs_cuda
def test_lp_domains_and_relu_split_constraints_run_on_cuda_boxes():
    pytest.importorskip("cvxpy")
    net = random_network([4, 8, 8, 2], seed=5)
    c = torch.randn(2, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    box = Box(c - 0.2, c + 0.2)
    for name in ("lp", "deeppoly+lp"):
        gpu = reach.bounds(net, _on(box), name)
        cpu = reach.bounds(net, box, name)
        assert _on_device(gpu.lower) and torch.allclose(gpu.lower.cpu(), cpu.lower, rtol=1e-6, atol=1e-6), name
        assert torch.allclose(gpu.upper.cpu(), cpu.upper, rtol=1e-6, atol=1e-6), name
    from reach.relu_bab import hidden_widths, split_given
    phases = torch.zeros(2, sum(hidden_widths(net)), dtype=torch.int8, device=DEVICE)
    phases[0, 0], phases[1, 3] = 1, -1
    res = reach.DeepPoly().run(net, _on(box), given=split_given(net, phases), branching_scores=True)
    assert _on_device(res.output.lower) and _on_device(res.extra["infeasible"])
    assert all(s is None or _on_device(s) for s in res.extra["branching_scores"])
    assert _on_device(res.extra["linear"].lower_A)
