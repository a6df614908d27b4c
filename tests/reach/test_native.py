"""`Interval(native=True)`: the eager formulas in reach's C++ kernel (reach/native/interval.cpp).
Only the order of the additions inside each product differs from torch's, so its bounds are
the eager ones up to a few units of rounding, its input widening is the eager one exactly, and
it is checked for soundness like every domain: sampled, vertex and gradient-searched points,
float32 and float64, tiny and realistic networks, hypothesis-drawn networks and boxes. Where the
library cannot be built, the torch code runs (and says so once)."""

import warnings

import pytest
import torch
from hypothesis import given, settings

from reach import Box, bounds, get_domain, native
from reach.domains import interval as interval_module
from reach.network import Network
from reach.rounding import gamma
from reach.testing import check_sound, network_and_box, random_network

needs_native = pytest.mark.skipif(native.unavailable() is not None,
                                  reason=f"reach's native kernel cannot be built here: {native.unavailable()}")

NETWORKS = {"15-32-32-5": [15, 32, 32, 5], "5-(6x50)-5": [5, 50, 50, 50, 50, 50, 50, 5], "3-5-2": [3, 5, 2]}


def _batch(n_in, batch, seed, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    c = torch.randn(batch, n_in, generator=g, dtype=torch.float64) * scale
    hw = torch.rand(batch, n_in, generator=g, dtype=torch.float64) * 0.3 * scale
    hw[::5] = 0.0  # zero-width boxes
    return Box(c - hw, c + hw)


def _close(a: torch.Tensor, b: torch.Tensor, dtype, n_terms: int) -> bool:
    """Equal up to the rounding of sums of n_terms in another order: gamma_n of the magnitude."""
    tol = 4 * gamma(n_terms + 4, dtype) * (a.abs() + b.abs() + 1.0)
    return bool(((a - b).abs() <= tol).all())


@needs_native
@pytest.mark.parametrize("sound", [True, False])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("name", list(NETWORKS))
def test_native_interval_computes_the_eager_bounds(name, dtype, sound):
    net = random_network(NETWORKS[name], seed=3)
    eager, fast = (get_domain("interval", sound=sound, dtype=dtype, native=n) for n in (False, True))
    width = max(NETWORKS[name])
    # tile edges (8 float32 / 4 float64 boxes), the threads' split (from 512 boxes a thread)
    for batch in (1, 3, 4, 5, 7, 8, 9, 33, 1100, 2048):
        box = _batch(net.input_dim, batch, seed=batch)
        a, b = eager.run(net, box), fast.run(net, box)
        assert torch.equal(a.input.lower, b.input.lower) and torch.equal(a.input.upper, b.input.upper)
        assert len(a.layer_bounds) == len(b.layer_bounds)
        for (al, ah), (bl, bh) in zip(a.layer_bounds, b.layer_bounds):
            assert al.dtype == bl.dtype == dtype and al.shape == bl.shape
            assert _close(al, bl, dtype, width) and _close(ah, bh, dtype, width), (name, dtype, sound, batch)
        assert torch.equal(a.output.empty, b.output.empty)


@needs_native
def test_native_interval_uses_every_thread_it_is_given_and_the_answer_does_not_depend_on_it():
    net = random_network([15, 32, 32, 5], seed=1)
    box = _batch(15, 5000, seed=2)
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = bounds(net, box, "interval", native=True, dtype=torch.float32)
        torch.set_num_threads(2)
        two = bounds(net, box, "interval", native=True, dtype=torch.float32)
    finally:
        torch.set_num_threads(old)
    assert torch.equal(one.lower, two.lower) and torch.equal(one.upper, two.upper)  # per box, same order


@needs_native
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_native_interval_charges_the_rounding_terms(dtype):
    """At zero-width boxes only the error terms separate the bounds from the outputs: the sound
    native bounds must be wider than its unsound ones by at least the terms the eager code
    charges (a kernel that dropped them, or their outward rounding, fails here), and must hold the
    float32 and float64 outputs."""
    net = random_network([15, 32, 32, 5], seed=5)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(300, 15, generator=g, dtype=torch.float64)
    box = Box(x, x.clone())
    sound = bounds(net, box, "interval", native=True, dtype=dtype)
    loose = bounds(net, box, "interval", native=True, dtype=dtype, sound=False)
    eager = bounds(net, box, "interval", dtype=dtype)
    assert ((loose.lower - sound.lower) > 0).all() and ((sound.upper - loose.upper) > 0).all()
    eager_margin = torch.minimum(eager.upper - eager.lower, sound.upper - sound.lower)
    assert ((sound.upper - sound.lower) >= 0.5 * eager_margin).all()
    for d in (torch.float32, torch.float64):
        y = net(x.to(d)).to(torch.float64)
        assert (sound.lower.to(torch.float64) <= y).all() and (y <= sound.upper.to(torch.float64)).all()


@needs_native
@pytest.mark.parametrize("domain", ["interval", "deeppoly"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("name", ["15-32-32-5", "5-(6x50)-5"])
def test_native_kernels_are_sound_on_sampled_vertex_and_gradient_points(name, dtype, domain):
    net = random_network(NETWORKS[name], seed=7)
    g = torch.Generator().manual_seed(1)
    for c in torch.randn(3, net.input_dim, generator=g, dtype=torch.float64):
        for hw in (1e-3, 0.3):
            r = check_sound(net, Box(c - hw, c + hw), domain, dtype=dtype, native=True, samples=512,
                            pgd_starts=4, pgd_steps=20)
            assert r.ok, f"{r}; input {r.input.tolist()} bounds {r.bounds}"


@needs_native
@settings(max_examples=40, deadline=None)
@given(network_and_box())
def test_native_kernels_are_sound_on_drawn_networks_and_boxes(case):
    net, box = case
    for domain in ("interval", "deeppoly"):
        for dtype in (torch.float32, torch.float64):
            r = check_sound(net, box, domain, dtype=dtype, native=True, samples=256, pgd_starts=2, pgd_steps=10)
            assert r.ok, f"{domain}: {r}; input {r.input.tolist()} bounds {r.bounds}"


@needs_native
def test_native_interval_keeps_batch_shapes_empty_boxes_a_final_relu_and_overflow():
    W1, W2 = torch.randn(6, 3, dtype=torch.float64), torch.randn(2, 6, dtype=torch.float64)
    net = Network.from_layers([(W1, torch.zeros(6, dtype=torch.float64)), (W2, torch.ones(2, dtype=torch.float64))],
                              relu_last=True)
    lo = torch.randn(4, 5, 3, dtype=torch.float64)
    hi = lo + 0.2
    empty = torch.zeros(4, 5, dtype=torch.bool)
    empty[1, 2] = True
    box = Box(lo, hi, empty=empty)
    a, b = bounds(net, box, "interval"), bounds(net, box, "interval", native=True)
    assert b.lower.shape == (4, 5, 2) and bool(b.empty[1, 2]) and int(b.empty.sum()) == 1
    assert _close(a.lower, b.lower, torch.float64, 6) and _close(a.upper, b.upper, torch.float64, 6)
    assert (b.lower >= 0).all()
    # inputs near float32's largest: the products overflow to infinities (never NaN bounds that
    # pass for numbers), where the torch code's do
    huge = Box(torch.tensor([[-3e38, 0.0, 0.0], [0.0, 3e38, -3e38]]), torch.tensor([[3e38, 1.0, 0.0], [1.0, 3e38, 0.0]]))
    a = bounds(net, huge, "interval", dtype=torch.float32)
    b = bounds(net, huge, "interval", dtype=torch.float32, native=True)
    for x, y in ((a.lower, b.lower), (a.upper, b.upper)):
        assert torch.equal(torch.isnan(x), torch.isnan(y)) and torch.equal(torch.isinf(x), torch.isinf(y))


@needs_native
def test_native_interval_on_an_empty_batch():
    net = random_network([4, 9, 3], seed=0)
    out = bounds(net, Box(torch.zeros(0, 4), torch.zeros(0, 4)), "interval", native=True)
    assert out.lower.shape == (0, 3)


@pytest.mark.parametrize("domain,what", [("interval", "Interval(native=True)"), ("deeppoly", "DeepPoly(native=True)")])
def test_without_the_library_the_torch_code_runs_and_says_so_once(monkeypatch, domain, what):
    net = random_network([4, 9, 3], seed=0)
    box = _batch(4, 64, seed=0)
    want = bounds(net, box, domain)
    monkeypatch.setattr(native, "_tried", True)
    monkeypatch.setattr(native, "_lib", None)
    monkeypatch.setattr(native, "_why", "no C++ compiler (set CXX, or install g++ or clang++)")
    monkeypatch.setattr(native, "_warned", set())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        got = bounds(net, box, domain, native=True)
        again = bounds(net, box, f"{domain}-native")
    assert torch.equal(got.lower, want.lower) and torch.equal(again.upper, want.upper)
    said = [str(w.message) for w in caught if "native=True" in str(w.message)]
    assert len(said) == 1 and what in said[0] and "no C++ compiler" in said[0]
    with pytest.raises(TypeError, match="native must be True or False"):
        get_domain(domain, native="yes")


def test_reach_native_0_switches_the_build_off_and_a_shared_cache_folder_is_refused(monkeypatch, tmp_path):
    monkeypatch.setenv("REACH_NATIVE", "0")
    assert native._load() == (None, "switched off by REACH_NATIVE")
    monkeypatch.delenv("REACH_NATIVE")
    shared = tmp_path / "cache"
    shared.mkdir()
    shared.chmod(0o777)
    monkeypatch.setenv("REACH_NATIVE_CACHE", str(shared))
    assert "others may write" in native._private_dir(shared)
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    lib, why = native._load()
    assert lib is None and "does not run" in why




# ---------------------------------------------------------------------------- DeepPoly


def _deeppoly_pair(dtype, sound=True, **options):
    return (get_domain("deeppoly", sound=sound, dtype=dtype, native=n, **options) for n in (False, True))


@needs_native
@pytest.mark.parametrize("sound", [True, False])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("name", list(NETWORKS))
def test_native_deeppoly_computes_the_eager_bounds_and_linear_bounds(name, dtype, sound):
    net = random_network(NETWORKS[name], seed=4)
    eager, fast = _deeppoly_pair(dtype, sound)
    width = max(NETWORKS[name])
    for batch in (1, 3, 8, 65, 1100):  # 1100: two threads' halves
        box = _batch(net.input_dim, batch, seed=batch, scale=0.3)
        a, b = eager.run(net, box), fast.run(net, box)
        assert torch.equal(a.input.lower, b.input.lower) and torch.equal(a.input.upper, b.input.upper)
        for (al, ah), (bl, bh) in zip(a.layer_bounds, b.layer_bounds):
            assert al.dtype == bl.dtype == dtype and al.shape == bl.shape
            # the chains' sums run in another order: a few units of rounding of the bounds' size
            assert _close(al, bl, dtype, 4 * width) and _close(ah, bh, dtype, 4 * width), (name, dtype, sound, batch)
        la, lb = a.extra["linear"], b.extra["linear"]
        for x, y in ((la.lower_A, lb.lower_A), (la.upper_A, lb.upper_A), (la.lower_b, lb.lower_b),
                     (la.upper_b, lb.upper_b)):
            assert x.shape == y.shape and _close(x, y, dtype, 4 * width)
        assert not b.extra["infeasible"].any()


@needs_native
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_native_deeppoly_with_a_property_layer_refine_stable_and_one_layer(dtype):
    net = random_network([6, 20, 20, 4], seed=2)
    C = torch.tensor([[1.0, -1.0, 0.0, 0.0], [0.0, 1.0, 0.0, -1.0]], dtype=torch.float64)
    spec = net.with_spec(C, torch.tensor([0.5, -0.25], dtype=torch.float64))  # an unevaluated last layer
    box = _batch(6, 40, seed=1, scale=0.5)
    for network, options in ((spec, {}), (net, {"refine_stable": True})):
        eager, fast = _deeppoly_pair(dtype, **options)
        a, b = eager.run(network, box), fast.run(network, box)
        for (al, ah), (bl, bh) in zip(a.layer_bounds, b.layer_bounds):
            assert _close(al, bl, dtype, 80) and _close(ah, bh, dtype, 80)
    one = Network.from_layers([(torch.randn(3, 6, dtype=torch.float64), torch.zeros(3, dtype=torch.float64))])
    a, b = (d.run(one, box) for d in _deeppoly_pair(dtype))
    assert _close(a.output.lower, b.output.lower, dtype, 8) and b.extra["linear"] is None


@needs_native
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_native_deeppoly_charges_the_rounding_terms(dtype):
    """At zero-width boxes the bounds are the outputs plus the rounding charges only: the native
    ones must hold the float32 and float64 outputs and be wider than the unsound ones."""
    net = random_network([15, 32, 32, 5], seed=6)
    g = torch.Generator().manual_seed(3)
    x = torch.randn(300, 15, generator=g, dtype=torch.float64)
    box = Box(x, x.clone())
    sound = bounds(net, box, "deeppoly", native=True, dtype=dtype)
    loose = bounds(net, box, "deeppoly", native=True, dtype=dtype, sound=False)
    assert ((loose.lower - sound.lower) > 0).all() and ((sound.upper - loose.upper) > 0).all()
    for d in (torch.float32, torch.float64):
        y = net(x.to(d)).to(torch.float64)
        assert (sound.lower.to(torch.float64) <= y).all() and (y <= sound.upper.to(torch.float64)).all()


@needs_native
def test_native_deeppoly_leaves_what_it_does_not_compute_to_the_torch_code(monkeypatch):
    """Calls with multipliers (`lagrange`) run the torch code (their results must be the eager
    ones exactly); plain calls and calls with known or given bounds, branching scores, slopes or
    output only run the kernel."""
    from reach.domains import deeppoly as deeppoly_module

    net = random_network([5, 12, 12, 3], seed=1)
    box = _batch(5, 20, seed=0, scale=0.5)
    calls = []
    real = deeppoly_module.DeepPoly._run_native
    monkeypatch.setattr(deeppoly_module.DeepPoly, "_run_native",
                        lambda self, *a, **kw: calls.append(1) or real(self, *a, **kw))
    eager, fast = _deeppoly_pair(torch.float64)
    lagrange = [torch.zeros(20, 3, 12, dtype=torch.float64), torch.zeros(20, 3, 12, dtype=torch.float64), None]
    a, b = eager.run(net, box, lagrange=lagrange), fast.run(net, box, lagrange=lagrange)
    assert torch.equal(a.output.lower, b.output.lower) and torch.equal(a.output.upper, b.output.upper)
    assert calls == []
    given_bounds = [None, (torch.full((20, 12), -1.0, dtype=torch.float64), torch.full((20, 12), 1.0, dtype=torch.float64)), None]
    alpha = [torch.full((20, 12), 0.5, dtype=torch.float64), None, None]
    for kw in ({}, {"known": given_bounds}, {"given": given_bounds}, {"branching_scores": True}, {"alpha": alpha},
               {"output_only": True}):
        fast.run(net, box, **kw)
    assert calls == [1] * 6


@needs_native
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_native_deeppoly_takes_slopes_and_output_only_as_the_torch_code(dtype):
    """reach.relu_bab's hidden-layer pass: given lower slopes (any values: clamped to [0, 1], NaN
    to 0) on some layers, the output layer alone back-substituted over given hidden bounds."""
    net = random_network([6, 40, 40, 40, 3], seed=8)
    box = _batch(6, 30, seed=5, scale=0.5)
    eager, fast = _deeppoly_pair(dtype)
    g = torch.Generator().manual_seed(2)
    alpha = [torch.rand(30, 40, generator=g, dtype=torch.float64) * 1.4 - 0.2, None,
             torch.rand(40, generator=g, dtype=torch.float64), None]
    alpha[0][0, :5] = torch.nan
    hidden = [(l - 0.01, h + 0.01) for l, h in eager.run(net, box).layer_bounds[:-1]] + [None]
    for kw in ({"alpha": alpha}, {"output_only": True, "given": hidden}, {"alpha": alpha, "output_only": True}):
        a, b = eager.run(net, box, **kw), fast.run(net, box, **kw)
        for (al, ah), (bl, bh) in zip(a.layer_bounds, b.layer_bounds):
            assert _close(al, bl, dtype, 200) and _close(ah, bh, dtype, 200), kw
        la, lb = a.extra["linear"], b.extra["linear"]
        assert _close(la.lower_A, lb.lower_A, dtype, 200) and _close(la.upper_b, lb.upper_b, dtype, 200)
    plain, sloped = fast.run(net, box), fast.run(net, box, alpha=alpha)
    assert not torch.equal(plain.output.lower, sloped.output.lower)  # the slopes were used
    x = box.lower + (box.upper - box.lower) * torch.rand(200, *box.lower.shape, generator=g, dtype=torch.float64)
    for d in (torch.float32, torch.float64):  # sound for any slopes: sampled points of every box inside
        y = net(x.to(d)).double()
        assert (y >= sloped.output.lower.double()).all() and (y <= sloped.output.upper.double()).all()


def _split_constraints(net, box: Box, seed: int):
    """Per hidden layer, ReLU split constraints as reach.relu_bab makes them, on a tenth of the
    neurons (the rest free, (-inf, inf)): active [0, inf) or inactive (-inf, 0]. For the even
    boxes the phases of the box's centre (so some input satisfies them), for the odd ones random
    phases (mostly none does)."""
    g = torch.Generator().manual_seed(seed)
    B = box.lower.shape[0]
    h = (box.lower + box.upper) / 2
    given = []
    for layer in net.layers:
        z = h @ layer.W.t() + layer.b
        h = torch.relu(z) if layer.relu else z
        if not layer.relu:
            given.append(None)
            continue
        n = layer.W.shape[0]
        own = torch.where(z >= 0, 1, -1)
        drawn = torch.randint(0, 2, (B, n), generator=g) * 2 - 1
        phase = torch.where((torch.arange(B) % 2 == 0)[:, None], own, drawn)
        phase = phase * (torch.rand(B, n, generator=g) < 0.1)
        given.append((torch.where(phase > 0, 0.0, -torch.inf).double(), torch.where(phase < 0, 0.0, torch.inf).double()))
    return given


@needs_native
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("name", ["15-32-32-5", "5-(6x50)-5"])
def test_native_deeppoly_takes_split_constraints_and_gives_branching_scores_as_the_torch_code(name, dtype):
    """reach.relu_bab's calls: split constraints (`given`) intersected in after each layer's chain,
    a box whose constraints cross marked infeasible (the same boxes as the torch code's), and
    BaBSR's intercept scores per hidden layer: the eager values up to the order of the sums, on
    every feasible box; and sound, like every bound here, on points that satisfy the constraints."""
    net = random_network(NETWORKS[name], seed=5)
    width = max(NETWORKS[name])
    eager, fast = _deeppoly_pair(dtype)
    box = _batch(net.input_dim, 40, seed=2, scale=0.5)
    given = _split_constraints(net, box, seed=1)
    a = eager.run(net, box, given=given, branching_scores=True)
    b = fast.run(net, box, given=given, branching_scores=True)
    assert torch.equal(a.extra["infeasible"], b.extra["infeasible"])
    ok = ~b.extra["infeasible"]
    assert 0 < int(ok.sum()) < 40  # some boxes of each kind
    for (al, ah), (bl, bh) in zip(a.layer_bounds, b.layer_bounds):
        assert _close(al[ok], bl[ok], dtype, 4 * width) and _close(ah[ok], bh[ok], dtype, 4 * width)
    sa, sb = a.extra["branching_scores"], b.extra["branching_scores"]
    assert len(sa) == len(sb) == len(net.layers) and sa[-1] is None and sb[-1] is None
    for x, y in zip(sa[:-1], sb[:-1]):
        assert x.shape == y.shape and _close(x[ok], y[ok], dtype, 4 * width)
    assert any(bool((y[ok] > 0).any()) for y in sb[:-1])
    # sound: points of each feasible box whose pre-activations satisfy its constraints
    g = torch.Generator().manual_seed(7)
    for i in torch.nonzero(ok).flatten()[:10].tolist():
        lo, hi = box.lower[i], box.upper[i]
        x = lo + (hi - lo) * torch.rand(4000, lo.numel(), generator=g, dtype=torch.float64)
        keep = torch.ones(len(x), dtype=torch.bool)
        h = x
        for layer, gk in zip(net.layers, given):
            z = h @ layer.W.t() + layer.b
            if gk is not None:
                keep &= ((z >= gk[0][i]) & (z <= gk[1][i])).all(dim=1)
            h = torch.relu(z) if layer.relu else z
        y = h[keep]
        assert (y >= b.output.lower[i].double()).all() and (y <= b.output.upper[i].double()).all()


@needs_native
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_native_deeppoly_takes_known_bounds_as_the_torch_code_does(dtype):
    """reach.check's input splitting passes each leaf its parent's hidden bounds (`known`): the
    kernel intersects them in before choosing the chains' rows, as the torch code does, and a box
    whose known bounds would cross its own keeps its own."""
    net = random_network([5, 30, 30, 30, 4], seed=9)
    parent = _batch(5, 6, seed=4, scale=0.4)
    lo, hi = parent.lower.repeat_interleave(2, 0), parent.upper.repeat_interleave(2, 0)
    mid = (lo + hi) / 2
    hi[0::2, 0], lo[1::2, 0] = mid[0::2, 0], mid[1::2, 0]  # each parent halved along its first input
    kids = Box(lo, hi)
    eager, fast = _deeppoly_pair(dtype)
    pb = eager.run(net, parent).layer_bounds
    known = [(l.repeat_interleave(2, 0), h.repeat_interleave(2, 0)) for l, h in pb[:-1]] + [None]
    known[1] = (known[1][0].clone(), known[1][1].clone())
    known[1][0][3] = known[1][1][3] = 1e6  # box 3: crossing known bounds, ignored for that layer
    a, b = eager.run(net, kids, known=known), fast.run(net, kids, known=known)
    plain = fast.run(net, kids)
    for (al, ah), (bl, bh) in zip(a.layer_bounds, b.layer_bounds):
        assert _close(al, bl, dtype, 120) and _close(ah, bh, dtype, 120)
    width = lambda r: (r.output.upper - r.output.lower).sum()  # noqa: E731
    assert width(b) <= width(plain)


@pytest.mark.parametrize("split", ["smear", "relu", "auto"])
def test_check_with_deeppoly_native_agrees_with_the_exact_reference(split):
    """reach.check with `deeppoly-native` (verify's default domain): input splitting runs the kernel
    with inherited bounds, ReLU splitting runs DeepPoly(native=True), whose split-constrained calls
    are the torch code's; verdicts against the exact MILP bounds."""
    import numpy as np

    import reach
    from reach.property import LinearProperty

    for widths, radius in (([3, 8, 8, 1], 0.5), ([12, 10, 10, 1], 0.2)):
        net = random_network(widths, seed=sum(widths))
        c = torch.from_numpy(np.random.default_rng(1).standard_normal(widths[0]))
        box = Box(c - radius, c + radius)
        ex = reach.exact_bounds(net, box, bigm="deeppoly")
        lo, hi = float(ex.lower[0]), float(ex.upper[0])
        A = torch.zeros(1, 1, dtype=torch.float64)
        A[0, 0] = -1.0
        for t, want in ((hi + 0.05 * (hi - lo), "holds"), (hi - 0.2 * (hi - lo), "violated")):
            prop = LinearProperty([(A, torch.tensor([-t], dtype=torch.float64))])
            r = reach.check(net, box, prop, "deeppoly-native", split=split, max_leaves=20_000)
            assert r.verdict == want, (widths, split, r.stats)
