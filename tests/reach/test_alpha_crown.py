"""The `alpha-crown` domain: sound like every domain (sampled, vertex and gradient-searched points,
float32 and float64, tiny and realistic networks), never looser than DeepPoly, tighter where
there is something to choose, and caught by these tests when a slope outside [0, 1] is used."""

import json
from pathlib import Path

import pytest
import torch
from hypothesis import given, settings

import reach
import reach.crown as crown_module
import reach.domains.deeppoly as deeppoly_module
from reach import AlphaCrown, Box, bounds, check, get_domain
from reach.testing import candidate_points, check_sound, network_and_box, random_network
from tests.profiles import examples

UNSOUND_RTOL = 1e-9


def _magnitude(net, box):
    res = get_domain("interval").run(net, box)
    return max(float(torch.maximum(lo.abs(), hi.abs()).max()) for lo, hi in res.layer_bounds)


def _check(net, box, samples=48, pgd_starts=2, pgd_steps=8, **options):
    pts = candidate_points(net, box, samples=samples, pgd_starts=pgd_starts, pgd_steps=pgd_steps, seed=0)
    for dtype in (torch.float64, torch.float32):
        r = check_sound(net, box, "alpha-crown", sound=True, dtype=dtype, points=pts, **options)
        assert r.ok, f"{r}; input {r.input.tolist()} bounds {r.bounds}"
    r = check_sound(net, box, "alpha-crown", sound=False, tolerance=UNSOUND_RTOL, atol=UNSOUND_RTOL * _magnitude(net, box),
                    points=pts, eval_dtypes=(torch.float64,), **options)
    assert r.ok, f"{r}; input {r.input.tolist()}"


@settings(max_examples=examples(150), deadline=None)
@given(network_and_box(max_depth=4, max_width=64))
def test_sound_on_random_networks(case):
    net, box = case
    _check(net, box, iters=8)


@settings(max_examples=examples(100), deadline=None)
@given(network_and_box(max_depth=3, max_width=3, max_input_dim=2))
def test_sound_on_tiny_networks_with_wide_boxes(case):
    net, box = case
    _check(net, box, samples=128, pgd_starts=4, pgd_steps=12, iters=8)


@pytest.mark.parametrize("widths", [[15, 32, 32, 5], [5, 50, 50, 50, 50, 50, 50, 5]], ids=["star-fwd", "acas-size"])
@pytest.mark.parametrize("half_width", [0.05, 0.5])
def test_sound_on_realistic_networks(widths, half_width):
    net = random_network(widths, seed=7)
    centers = torch.randn(2, widths[0], generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    for c in centers:
        _check(net, Box(c - half_width, c + half_width), samples=512, pgd_starts=4, pgd_steps=20)


@settings(max_examples=examples(60), deadline=None)
@given(network_and_box(max_depth=4, max_width=32))
def test_never_looser_than_deeppoly(case):
    net, box = case
    for dtype in (torch.float64, torch.float32):
        d = bounds(net, box, "deeppoly", dtype=dtype)
        a = bounds(net, box, "alpha-crown", dtype=dtype, iters=5)
        assert (a.lower >= d.lower).all() and (a.upper <= d.upper).all()
        assert torch.equal(a.empty, d.empty)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_tighter_than_deeppoly_on_an_acas_sized_network(dtype):
    """Fails if the domain returns DeepPoly's bounds: the slopes chosen must matter."""
    net = random_network([5, 50, 50, 50, 50, 50, 50, 5], seed=7)
    c = torch.randn(16, 5, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    box = Box(c - 0.2, c + 0.2)
    d = bounds(net, box, "deeppoly", dtype=dtype)
    a = bounds(net, box, "alpha-crown", dtype=dtype)
    ratio = float((a.upper - a.lower).mean() / (d.upper - d.lower).mean())
    assert ratio < 0.95, ratio  # measured 0.90 (20 Adam steps)


def test_batches_equal_single_boxes_and_keep_shape():
    net = random_network([6, 24, 24, 3], seed=2)
    c = torch.randn(3, 4, 6, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    box = Box(c - 0.3, c + 0.3)
    out = bounds(net, box, "alpha-crown")
    assert out.lower.shape == (3, 4, 3)
    one = bounds(net, Box(box.lower[1, 2], box.upper[1, 2]), "alpha-crown")
    # each box's slopes are its own (Adam's steps are per parameter); the arithmetic of a batch
    # of one may differ in the last bits from that of the batch
    assert torch.allclose(out.lower[1, 2], one.lower, rtol=1e-9, atol=1e-9)
    assert torch.allclose(out.upper[1, 2], one.upper, rtol=1e-9, atol=1e-9)
    # small passes (budget_bytes) give the same bounds
    small = AlphaCrown(budget_bytes=1).run(net, box).output
    assert torch.allclose(small.lower, out.lower, rtol=1e-9, atol=1e-9)


def test_empty_boxes_stable_networks_and_no_hidden_layer():
    net = random_network([4, 16, 2], seed=0)
    lo = torch.zeros(3, 4, dtype=torch.float64)
    empty = torch.tensor([False, True, False])
    box = Box(lo - 0.5, lo + 0.5, empty=empty, _check=False)
    out = bounds(net, box, "alpha-crown")
    assert out.empty.tolist() == [False, True, False]
    assert torch.isfinite(out.lower).all()
    affine = reach.Network([reach.Affine(torch.randn(2, 4, dtype=torch.float64), torch.zeros(2, dtype=torch.float64), False)])
    b = Box(lo - 1, lo + 1)
    assert torch.equal(bounds(affine, b, "alpha-crown").lower, bounds(affine, b, "deeppoly").lower)
    point = Box.point(torch.randn(5, 4, dtype=torch.float64))  # zero-width: nothing unstable
    res = AlphaCrown().run(net, point)
    assert "optimised" not in res.extra  # DeepPoly's result as it is


def test_options_are_checked():
    for bad in ({"iters": -1}, {"iters": 2.5}, {"iters": True}, {"lr": 0.0}, {"lr": float("nan")}, {"budget_bytes": 0}):
        with pytest.raises(ValueError, match="alpha-crown"):
            AlphaCrown(**bad)
    assert "alpha-crown" in reach.DOMAINS
    assert AlphaCrown(iters=0).run(random_network([3, 8, 2], seed=0), Box(torch.zeros(3) - 1, torch.zeros(3) + 1)).extra.get(
        "optimised") is None


def test_deeppoly_clamps_whatever_slopes_it_is_given():
    """The optimiser's slopes are never trusted: out-of-range and NaN slopes stay sound."""
    net = random_network([4, 32, 32, 3], seed=5)
    c = torch.randn(4, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    box = Box(c - 0.6, c + 0.6)
    pts = torch.cat(list(candidate_points(net, box, samples=4096, seed=0).values()))
    y = net(pts)
    widths = [layer.W.shape[0] for layer in net.layers]
    for value in (1.7, -2.0, float("nan"), float("inf")):
        slopes = [torch.full((1, w), value, dtype=torch.float64) if layer.relu else None
                  for w, layer in zip(widths, net.layers)]
        out = reach.DeepPoly().run(net, box, alpha=slopes).output
        assert torch.isfinite(out.lower).all() and torch.isfinite(out.upper).all()
        assert (y >= out.lower).all() and (y <= out.upper).all(), value


def test_a_planted_wrong_slope_is_caught(monkeypatch):
    """With the clamp to [0, 1] taken out (in the optimiser, reach.crown, and in DeepPoly) the
    optimiser's slopes leave the range where relu(z) >= alpha z holds, and the soundness check
    finds outputs outside the bounds: the tests above can see that bug."""
    monkeypatch.setattr(crown_module, "clamp_slopes", lambda a: a)
    monkeypatch.setattr(deeppoly_module, "clamp_slopes", lambda a: a)
    caught = 0
    for seed in range(6):
        net = random_network([4, 32, 32, 3], seed=seed)
        c = torch.randn(4, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
        r = check_sound(net, Box(c - 0.5, c + 0.5), "alpha-crown", iters=30, lr=2.0, samples=512)
        caught += not r.ok
    assert caught >= 3, caught


def test_check_and_split_by_ratio_accept_it():
    net = random_network([3, 16, 16, 2], seed=1)
    box = Box(torch.full((3,), -0.5, dtype=torch.float64), torch.full((3,), 0.5, dtype=torch.float64))
    hi = bounds(net, box, "alpha-crown").upper
    y = net(box.sample(20_000, torch.Generator().manual_seed(0)))
    target = Box(torch.full((2,), -1e6, dtype=torch.float64), (hi + y.max(0).values) / 2 + 1e-3)  # between
    res = check(net, box, target, domain="alpha-crown", timeout=60)
    assert res.verdict in ("holds", "violated")
    dp = check(net, box, target, domain="deeppoly", timeout=60)
    assert res.verdict == dp.verdict


def test_the_case_ci_found_a_crossing_in_unsound_mode():
    """Regression (a hypothesis example from CI, kept in tests/reach/data): a 5-13-1-4-1 network
    on a box flat in four of its inputs. In sound=False mode DeepPoly's bounds are exact there
    (zero width); the recomputation's interval chain, summed in another order, crossed them by
    rounding, so the run marked its box infeasible, and its placeholder bounds were intersected
    in: lower 0.178 > upper -0.162 around the output 0.137. In unsound mode such runs are now
    ignored (in sound mode two sound enclosures cannot cross)."""
    data = Path(__file__).parent / "data"
    net = reach.Network.load(data / "alpha_crown_flat_box.pt")
    corners = json.loads((data / "alpha_crown_flat_box.json").read_text())
    box = Box(torch.tensor([float.fromhex(v) for v in corners["lower"]], dtype=torch.float64),
              torch.tensor([float.fromhex(v) for v in corners["upper"]], dtype=torch.float64))
    _check(net, box, iters=8)
    out = bounds(net, box, "alpha-crown", sound=False, iters=1)
    y = net(box.sample(1000, torch.Generator().manual_seed(0)))
    assert (y >= out.lower - 1e-9).all() and (y <= out.upper + 1e-9).all()


def test_the_written_out_adam_steps_as_torch_optim_adam():
    """reach.crown.Adam (no torch._dynamo import, one foreach call per update) takes the steps
    torch.optim.Adam takes, bit for bit, on a few small tensors, one of them without a gradient."""
    from reach.crown import Adam

    torch.manual_seed(0)
    ps = [torch.randn(5, 7, requires_grad=True), torch.randn(3, requires_grad=True), torch.randn(2, requires_grad=True)]
    qs = [p.detach().clone().requires_grad_(True) for p in ps]
    start = ps[0].detach().clone()
    ours, theirs = Adam(ps, lr=0.1), torch.optim.Adam(qs, lr=0.1)
    for _ in range(30):
        for opt, xs in ((ours, ps), (theirs, qs)):
            opt.zero_grad()
            (xs[0].sin().sum() * xs[1].cos().sum()).backward()  # xs[2] gets no gradient
            opt.step()
    assert all(torch.equal(p, q) for p, q in zip(ps, qs))
    assert bool(((ps[0] - start).abs() > 0).all())  # every coordinate moved


def test_adam_keep_goes_on_with_the_kept_rows_as_if_the_others_were_there():
    """Adam.keep(mask) (the ReLU search drops a subdomain from its Adam steps once its bound is
    estimated above d): after it, the kept rows take the steps the full batch would have given
    them, bit for bit, when each row's loss is its own; the gradient already computed for this
    step comes along."""
    from reach.crown import Adam

    torch.manual_seed(1)
    a0, b0 = torch.randn(6, 4), torch.randn(6, 3, 4)
    full = [a0.clone().requires_grad_(True), b0.clone().requires_grad_(True)]
    part = [a0.clone().requires_grad_(True), b0.clone().requires_grad_(True)]
    mask = torch.tensor([True, False, True, True, False, True])

    def loss(a, b):  # one term per row: row i's loss depends on row i only
        return ((a.sin()[:, None, :] * b).sum(dim=(1, 2)) ** 2).sum()

    f_opt, p_opt = Adam(full, lr=0.05), Adam(part, lr=0.05)
    for t in range(12):
        for opt, xs in ((f_opt, full), (p_opt, part)):
            opt.zero_grad()
            loss(*xs).backward()
        if t == 4:
            part = p_opt.keep(mask)
            assert part[0].shape == (4, 4) and part[0].grad is not None and part[0].is_leaf
        f_opt.step()
        p_opt.step()
    assert torch.equal(full[0][mask], part[0]) and torch.equal(full[1][mask], part[1])
    assert not torch.equal(full[0][mask], a0[mask])
