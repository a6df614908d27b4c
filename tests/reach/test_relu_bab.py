"""ReLU-splitting branch and bound (reach.relu_bab, `check(split="relu")`): verdicts against the
exact MILP reference, soundness of the per-subdomain bounds over the inputs that satisfy the
subdomain's split constraints, a property only ReLU splitting proves, and the frontier cap."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

import reach
from reach import Box, LinearProperty
from reach.domains.deeppoly import DeepPoly
from reach.relu_bab import default_max_frontier, hidden_widths, split_given, tighten_hidden, tighten_subdomains
from reach.network import Affine, Network
from reach.testing import check_sound, network_and_box, random_network
from tests.profiles import examples


def _at_most(net, box, t):  # the property y_0 <= t (unsafe: y_0 >= t), as VNN-LIB writes it
    A = torch.zeros(1, net.output_dim, dtype=torch.float64)
    A[0, 0] = -1.0
    return LinearProperty([(A, torch.tensor([-t], dtype=torch.float64))])


CASES = [([3, 8, 8, 1], 0.5), ([5, 12, 12, 1], 0.3), ([6, 16, 8, 8, 1], 0.25), ([8, 10, 10, 1], 0.3)]


# the search's options: as shipped, and each of its bound improvements switched off
OPTIONS = [{}, {"hidden_after": 1}, {"warm_start": False}, {"optimise_hidden": 0}, {"inherit_bounds": False},
           {"optimise": 0, "optimise_hidden": 0, "inherit_bounds": False}, {"scores": "deeppoly"},
           {"beta_hidden": 10, "beta_every": 1, "hidden_after": 1}, {"refine_hidden": 2, "hidden_after": 1}]


@pytest.mark.parametrize("options", OPTIONS, ids=["default", "hidden-first", "cold", "no-hidden", "no-inherit", "plain",
                                                  "deeppoly-scores", "beta-hidden", "refined"])
@pytest.mark.parametrize("widths,radius", CASES)
def test_relu_bab_agrees_with_the_exact_reference(widths, radius, options):
    net = random_network(widths, seed=sum(widths))
    c = torch.from_numpy(np.random.default_rng(1).standard_normal(widths[0]))
    box = Box(c - radius, c + radius)
    ex = reach.exact_bounds(net, box, bigm="deeppoly")
    lo, hi = float(ex.lower[0]), float(ex.upper[0])
    safe = reach.check(net, box, _at_most(net, box, hi + 0.05 * (hi - lo)), split="relu", max_leaves=20_000, **options)
    assert safe.verdict == "holds", safe.stats
    bad = reach.check(net, box, _at_most(net, box, hi - 0.2 * (hi - lo)), split="relu", max_leaves=20_000, **options)
    assert bad.verdict == "violated", bad.stats
    assert float(bad.output[0]) > hi - 0.2 * (hi - lo) and bool(box.contains(bad.counterexample))


def _pre_activations(net, x):
    """Pre-activations of the ReLU layers, (M, H), and the output, as Network.__call__ computes
    them in x's dtype."""
    zs = []
    for p in net.params(x.dtype):
        x = torch.nn.functional.linear(x, p.W, p.b)
        if p.relu:
            zs.append(x)
            x = torch.relu(x)
    return torch.cat(zs, dim=-1), x


def _outside_the_subdomain(case, seed, dtype, given_fn=split_given, native=False):
    """None if the subdomain bounds of one random subdomain (DeepPoly with the split constraints
    `given_fn` makes, then with wild slopes and multipliers; `native`: DeepPoly(native=True),
    whose first call runs in the C++ kernel) contain every sampled point that satisfies its
    splits, in float32 and float64 evaluation; else what went wrong."""
    net, box = case
    H = sum(hidden_widths(net))
    if H == 0:
        return None
    gen = torch.Generator().manual_seed(seed)
    x = box.sample(512, gen).reshape(-1, box.dim)  # (M, n)
    z64, _ = _pre_activations(net, x)
    # phases of one sampled point on a random subset of neurons (a subdomain it lies in), some flipped
    fixed = torch.rand(H, generator=gen) < 0.5
    phase = torch.where(z64[0] >= 0, 1, -1)
    flip = torch.rand(H, generator=gen) < 0.1
    phases = torch.where(fixed, torch.where(flip, -phase, phase), 0).to(torch.int8).unsqueeze(0)
    one = Box(box.lower.unsqueeze(0), box.upper.unsqueeze(0))
    res = DeepPoly(dtype=dtype, native=native).run(net, one, given=given_fn(net, phases, dtype))
    lower, upper = res.output.lower[0].double(), res.output.upper[0].double()
    if not bool(res.extra["infeasible"][0]):
        # any lower slopes and multipliers (the optimiser's choice) are sound: draw wild ones, of
        # both signs (DeepPoly keeps only those the bounds allow), on the output chain alone
        alpha = [torch.rand(1, l.W.shape[0], generator=gen, dtype=torch.float64) * 2 - 0.5 if l.relu else None
                 for l in net.layers]
        scale = 10.0 ** float(torch.randint(-3, 3, (1,), generator=gen))
        lagrange = [torch.randn(1, net.output_dim, l.W.shape[0], generator=gen, dtype=torch.float64) * scale
                    if l.relu else None for l in net.layers]
        given_b = [(lo_, hi_) for lo_, hi_ in res.layer_bounds[:-1]] + [None]
        opt = DeepPoly(dtype=dtype, native=native).run(net, one, given=given_b, alpha=alpha, lagrange=lagrange,
                                                       output_only=True)
        sloped = DeepPoly(dtype=dtype, native=native).run(net, one, given=given_b, alpha=alpha, output_only=True)
        lower = torch.maximum(lower, torch.maximum(opt.output.lower[0], sloped.output.lower[0]).double())  # all must hold
        upper = torch.minimum(upper, torch.minimum(opt.output.upper[0], sloped.output.upper[0]).double())
    for ev in (torch.float64, torch.float32):
        z, y = _pre_activations(net, x.to(ev))
        z, y = z.double(), y.double()
        ok = ((z >= 0) | (phases[0] != 1)) & ((z <= 0) | (phases[0] != -1))
        inside = ok.all(dim=1)
        if bool(res.extra["infeasible"][0]):
            if inside.any():
                return f"declared infeasible, but {int(inside.sum())} points satisfy the splits ({ev})"
            continue
        y = y[inside]
        if not bool(((y >= lower) & (y <= upper)).all()):
            return (f"{ev} output outside the subdomain's bounds: {y[~((y >= lower) & (y <= upper)).all(dim=1)][:3]} "
                    f"not in [{lower}, {upper}]")
    return None


@settings(max_examples=examples(60))
@given(network_and_box(min_depth=2, max_depth=4, max_width=12, max_input_dim=6), st.integers(0, 2**31 - 1),
       st.sampled_from([torch.float64, torch.float32]), st.booleans())
def test_subdomain_bounds_contain_every_point_that_satisfies_the_splits(case, seed, dtype, native):
    problem = _outside_the_subdomain(case, seed, dtype, native=native)
    assert problem is None, problem


@pytest.mark.parametrize("native", [False, True], ids=["torch", "native"])
def test_a_planted_wrong_split_is_caught(native):
    """Split constraints with their signs swapped (an active neuron clamped as inactive and the
    reverse) give bounds that miss points of the subdomain, or call it infeasible while points
    satisfy it: the check above sees that bug, in the torch code and in the kernel."""
    swapped = lambda net, phases, dtype: split_given(net, -phases, dtype)  # noqa: E731
    caught = 0
    for seed in range(20):
        net = random_network([3, 8, 8, 1], seed=seed)
        c = torch.randn(3, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
        case = (net, Box(c - 0.8, c + 0.8))
        assert _outside_the_subdomain(case, seed, torch.float64, native=native) is None
        caught += _outside_the_subdomain(case, seed, torch.float64, swapped, native=native) is not None
    assert caught >= 5, caught  # 11 of 20 (deterministic): the others' swapped bounds still cover the points drawn


@settings(max_examples=examples(40))
@given(network_and_box(min_depth=3, max_depth=5, max_width=16, max_input_dim=6), st.integers(0, 2**31 - 1),
       st.sampled_from([torch.float64, torch.float32]), st.booleans())
def test_tightened_hidden_bounds_contain_every_pre_activation(case, seed, dtype, native):
    """tighten_hidden's bounds lie within DeepPoly's and still contain the pre-activations of
    sampled points, the box's vertices and gradient-searched extremes (reach.testing.check_sound
    on the network cut after each ReLU layer), as the network evaluates them in float32 and
    float64; with the torch code and with the kernel (`native`: its slopes and output-only calls)."""
    net, box = case
    one = Box(box.lower.unsqueeze(0), box.upper.unsqueeze(0))
    dom = DeepPoly(dtype=dtype, native=native)
    res = dom.run(net, one)
    known = tighten_hidden(dom, net, one, res.layer_bounds, iters=10)
    relu = [k for k, layer in enumerate(net.layers) if layer.relu]
    assert [k for k, b in enumerate(known) if b is not None] == relu
    for k in relu:
        lo, hi = known[k]
        assert bool((lo >= res.layer_bounds[k][0].double()).all() & (hi <= res.layer_bounds[k][1].double()).all())
        layer = net.layers[k]
        cut = Network(net.layers[:k] + [Affine(layer.W, layer.b, False)])  # output: layer k's pre-activation
        report = check_sound(cut, box, lambda n, b: Box(lo[0], hi[0], _check=False), seed=seed % 1000,
                             samples=1024)
        assert report.ok, f"layer {k}: {report}"


def test_tightened_hidden_bounds_are_tighter_where_deeppoly_is_loose():
    net = random_network([6, 24, 24, 24, 1], seed=3)
    box = Box(torch.full((1, 6), -0.5, dtype=torch.float64), torch.full((1, 6), 0.5, dtype=torch.float64))
    dom = DeepPoly()
    res = dom.run(net, box)
    known = tighten_hidden(dom, net, box, res.layer_bounds, iters=30)
    width = lambda b: float((b[1] - b[0]).sum())  # noqa: E731
    assert width(known[2]) < 0.95 * width(res.layer_bounds[2]), (width(known[2]), width(res.layer_bounds[2]))
    assert width(known[0]) == width(res.layer_bounds[0])  # the first layer's are left as they are


def _needs_relu_splits(fraction=0.1):
    """A network and property that DeepPoly and interval leave unknown but that hold (the
    threshold `fraction` of the way from the true maximum to DeepPoly's bound)."""
    net = random_network([4, 12, 12, 1], seed=4)
    box = Box(torch.full((4,), -0.4, dtype=torch.float64), torch.full((4,), 0.4, dtype=torch.float64))
    ex = reach.exact_bounds(net, box, bigm="deeppoly")
    dp = reach.bounds(net, box, "deeppoly")
    lo, hi = float(ex.lower[0]), float(ex.upper[0])
    t = hi + fraction * (float(dp.upper[0]) - hi)  # above the true maximum, below DeepPoly's bound
    return net, box, _at_most(net, box, t)


def test_a_property_that_needs_relu_splits_is_proved():
    net, box, prop = _needs_relu_splits()
    for dom in ("interval", "deeppoly"):
        assert not bool(prop.proved_by(reach.bounds(net.with_spec(prop.C), box, dom).lower).all()), dom
    r = reach.check(net, box, prop, split="relu", max_leaves=50_000)
    assert r.verdict == "holds", r.stats
    assert r.stats["splits"] > 0 and r.stats["split"] == "relu"


def test_the_frontier_cap_returns_unknown_instead_of_growing():
    net, box, prop = _needs_relu_splits(fraction=1e-4)  # many subdomains to prove
    r = reach.check(net, box, prop, split="relu", max_frontier=4, batch_size=1)
    assert r.verdict == "unknown" and r.stats["stopped"] == "max_frontier"
    assert r.stats["max_open"] <= 4
    r = reach.check(net, box, prop, split="relu", max_leaves=5)
    assert r.verdict == "unknown" and r.stats["stopped"] == "max_leaves" and r.stats["leaves"] <= 5
    r = reach.check(net, box, prop, split="smear", max_frontier=4, batch_size=2)  # input splitting too
    assert r.verdict == "unknown" and r.stats["stopped"] == "max_frontier"


def test_the_frontier_memory_budget_caps_both_searches():
    net, box, prop = _needs_relu_splits(fraction=1e-4)
    for split in ("relu", "smear"):  # one byte holds no subdomain: the cap's floor, two open ones
        r = reach.check(net, box, prop, split=split, frontier_bytes=1, batch_size=1)
        assert r.verdict == "unknown" and r.stats["stopped"] == "max_frontier" and r.stats["max_open"] <= 2, split
    per = 1 << 20  # a budget in bytes is what many subdomains hold, not a count
    assert default_max_frontier(net, 8 * per, rows=1, inherit=True) >= \
        8 * default_max_frontier(net, per, rows=1, inherit=True) - 8
    with pytest.raises(ValueError, match="frontier_bytes"):
        reach.check(net, box, prop, split="relu", frontier_bytes=0)


def test_auto_splits_the_input_for_few_inputs_and_relus_for_many():
    net, box, prop = _needs_relu_splits()
    assert reach.check(net, box, prop, split="auto", max_leaves=2).stats["split"] == "smear"
    wide = random_network([12, 8, 1], seed=0)
    wbox = Box(torch.zeros(12, dtype=torch.float64), torch.full((12,), 0.1, dtype=torch.float64))
    r = reach.check(wide, wbox, _at_most(wide, wbox, 1e6), split="auto")
    assert r.stats["split"] == "relu" and r.verdict == "holds"
    assert reach.check(wide, wbox, _at_most(wide, wbox, 1e6), "interval", split="auto").stats["split"] == "smear"
    with pytest.raises(ValueError, match="needs domain='deeppoly'"):
        reach.check(wide, wbox, _at_most(wide, wbox, 1e6), "interval", split="relu")


def test_float64_bounds_given_to_a_float32_deeppoly_are_rounded_outward():
    """Given bounds tighter than DeepPoly's own reach a float32 DeepPoly rounded outward: the
    layer's bounds it uses still contain the given float64 interval (round to nearest would cut
    up to half an ulp off it)."""
    net = random_network([3, 6, 1], seed=0)
    box = Box(torch.full((1, 3), -1.0, dtype=torch.float64), torch.full((1, 3), 1.0, dtype=torch.float64))
    own = DeepPoly(dtype=torch.float64).run(net, box).layer_bounds[0]
    mid = (own[0] + own[1]) / 2
    g_lo, g_hi = mid - 0.1 - 1e-9, mid + 0.1 + 1e-9  # inside DeepPoly's own, not float32 numbers
    assert bool((g_lo.float().double() != g_lo).all())
    res = DeepPoly(dtype=torch.float32).run(net, box, given=[(g_lo, g_hi), None])
    lo, hi = res.layer_bounds[0]
    assert bool((lo.double() <= g_lo).all() & (hi.double() >= g_hi).all())


def test_tightened_hidden_bounds_do_not_depend_on_the_memory_budget():
    """Rows optimised in passes of one (a tiny budget) give the bounds of one pass over all: each
    row's slopes are its own, so the passes only bound memory."""
    net = random_network([6, 24, 24, 24, 1], seed=3)
    box = Box(torch.full((1, 6), -0.5, dtype=torch.float64), torch.full((1, 6), 0.5, dtype=torch.float64))
    dom = DeepPoly()
    res = dom.run(net, box)
    whole = tighten_hidden(dom, net, box, res.layer_bounds, iters=10)
    passes = tighten_hidden(dom, net, box, res.layer_bounds, iters=10, budget_bytes=1, chunk=5)
    for a, b in zip(whole, passes):
        if a is not None:
            torch.testing.assert_close(a[0], b[0], rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(a[1], b[1], rtol=1e-5, atol=1e-6)


def _search_misses(monkeypatch, within=None, **options):
    """Runs a real ReLU search (`check(split="relu")`, inherited bounds on) while recording every
    subdomain's hidden-layer bounds as `_bound` returns them (its split constraints, the bounds it
    inherited and tighten_hidden's); then counts the (subdomain, point) pairs where a sampled
    point or vertex of the box that satisfies the subdomain's splits has a pre-activation outside
    those bounds. `within` replaces `_within` (to plant a bug). Returns (misses, subdomains seen,
    deepest split count)."""
    from reach import relu_bab

    net, box, prop = _needs_relu_splits(fraction=0.01)
    seen, original = [], relu_bab._bound

    def recording(dom, spec, input_box, phases, known=None):
        out = original(dom, spec, input_box, phases, known)
        seen.append((phases.clone(), out[1].double(), out[2].double(), out[0].extra["infeasible"].clone()))
        return out

    monkeypatch.setattr(relu_bab, "_bound", recording)
    if within is not None:
        monkeypatch.setattr(relu_bab, "_within", within)
    reach.check(net, box, prop, split="relu", max_leaves=300, **options)
    corners = torch.cartesian_prod(*[torch.stack([box.lower[i], box.upper[i]]) for i in range(box.dim)])
    x = torch.cat([box.sample(4000, torch.Generator().manual_seed(0)).reshape(-1, box.dim), corners])
    misses, depth = 0, 0
    for ev in (torch.float64, torch.float32):
        z = _pre_activations(net, x.to(ev))[0].double()  # (M, H)
        for phases, lo, hi, infeasible in seen:
            p = phases.unsqueeze(1)  # (B, 1, H)
            sat = (((z >= 0) | (p != 1)) & ((z <= 0) | (p != -1))).all(dim=-1)  # (B, M)
            out = ((z < lo.unsqueeze(1)) | (z > hi.unsqueeze(1))).any(dim=-1)  # (B, M)
            misses += int((sat & (out | infeasible.unsqueeze(1))).sum())
            depth = max(depth, int((phases != 0).sum(dim=1).max()))
    return misses, sum(s[0].shape[0] for s in seen), depth


def test_inherited_bounds_hold_in_every_subdomain_of_a_real_search(monkeypatch):
    misses, subdomains, depth = _search_misses(monkeypatch)
    assert subdomains > 20 and depth >= 3, (subdomains, depth)  # the search went deep enough to inherit
    assert misses == 0, misses


def test_retightened_subdomain_bounds_hold_in_every_subdomain_of_a_real_search(monkeypatch):
    """The same, with each subdomain's own hidden bounds (beta_hidden) from the first rounds on:
    every bound `_bound` returned, the retightened subdomains' included, holds."""
    misses, subdomains, depth = _search_misses(monkeypatch, beta_hidden=10, beta_every=1, hidden_after=1)
    assert subdomains > 20 and depth >= 3, (subdomains, depth)
    assert misses == 0, misses


def test_a_planted_over_tight_inheritance_is_caught(monkeypatch):
    """Inherited bounds narrowed by a quarter of their width on each side (a child trusting bounds
    its parent did not prove): the check above sees the points they leave out."""
    from reach import relu_bab

    original = relu_bab._within

    def narrowed(known, inherited, spec):
        if inherited is not None:
            w = inherited[1] - inherited[0]
            inherited = (inherited[0] + 0.25 * w, inherited[1] - 0.25 * w)
        return original(known, inherited, spec)

    misses, _, _ = _search_misses(monkeypatch, narrowed)
    assert misses > 0


def _chain_inputs(seed):
    """A spec network, its box, DeepPoly's (unsound-mode) result on it and the params, float64."""
    net = random_network([5, 12, 10, 8, 3], seed=seed)
    c = torch.from_numpy(np.random.default_rng(seed).standard_normal(5))
    box = Box(c - 0.4, c + 0.4)
    eye = torch.eye(3, dtype=torch.float64)  # unsafe: any output >= 0, one row each
    prop = LinearProperty([(-eye[r:r + 1], torch.zeros(1, dtype=torch.float64)) for r in range(3)])
    spec = net.with_spec(prop.C)
    res = DeepPoly(sound=False).run(spec, Box(box.lower.unsqueeze(0), box.upper.unsqueeze(0)), branching_scores=True)
    return spec, box, res, spec.params(torch.float64)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_crown_intercept_scores_are_deeppolys_for_its_slopes(seed):
    """reach.crown.back's BaBSR scores, with DeepPoly's adaptive slopes and every row weighted 1,
    are the scores DeepPoly's own chain reports (the two chains are the same algebra), so the
    optimised chain's scores in the ReLU search mean what its DeepPoly scores mean."""
    from reach.crown import output_lower
    spec, box, res, params = _chain_inputs(seed)
    bounds = [(l, u) for l, u in res.layer_bounds]
    alpha = [(u > -l).double() if layer.relu else None for (l, u), layer in zip(bounds, spec.layers)]
    per = []
    output_lower(params, box.lower.unsqueeze(0), box.upper.unsqueeze(0), bounds, alpha, None, None, scores=per)
    relu = [k for k, layer in enumerate(spec.layers) if layer.relu]
    ours = per[::-1]
    assert len(ours) == len(relu)
    for k, mine in zip(relu, ours):
        torch.testing.assert_close(mine, res.extra["branching_scores"][k], rtol=1e-9, atol=1e-12)
    assert any(bool((m > 0).any()) for m in ours), "no unstable neuron: the test would compare zeros"


def test_crown_intercept_scores_weigh_each_row():
    """Row weights are linear: the scores with weights w are sum_r w_r (scores of row r alone), and
    a row weighted 0 adds nothing (the ReLU search weighs only the rows still unproved)."""
    from reach.crown import output_lower
    spec, box, res, params = _chain_inputs(3)
    bounds = [(l, u) for l, u in res.layer_bounds]
    alpha = [(0.3 * torch.ones_like(l)) if layer.relu else None for (l, u), layer in zip(bounds, spec.layers)]
    R = params[-1].W.shape[0]

    def scores(w):
        per = []
        output_lower(params, box.lower.unsqueeze(0), box.upper.unsqueeze(0), bounds, alpha, None, None, scores=per,
                     row_weights=w)
        return torch.cat(per, dim=1)

    assert R == 3
    w = torch.tensor([[0.0, 2.0, 0.5]], dtype=torch.float64)
    alone = [scores(torch.eye(R, dtype=torch.float64)[r:r + 1]) for r in range(R)]
    torch.testing.assert_close(scores(w), sum(w[0, r] * alone[r] for r in range(R)))
    torch.testing.assert_close(scores(None), sum(alone))
    assert bool((alone[1] > 0).any())


def test_unknown_branching_scores_are_refused():
    net = random_network([3, 8, 8, 1], seed=0)
    box = Box(torch.zeros(3, dtype=torch.float64), torch.ones(3, dtype=torch.float64))
    with pytest.raises(ValueError, match="branching scores 'fsb'"):
        reach.check(net, box, _at_most(net, box, 0.0), split="relu", scores="fsb")


def _subdomains(net, box, z, gen, B):
    """B phase vectors (B, H), each the phases of one sampled point (a row of z) on a random
    half of the neurons, so that each subdomain holds at least that point (as float64 evaluates it)."""
    H = z.shape[1]
    pick = torch.randint(0, z.shape[0], (B,), generator=gen)
    fixed = torch.rand(B, H, generator=gen) < 0.5
    return torch.where(fixed, torch.where(z[pick] >= 0, 1, -1), 0).to(torch.int8)


def _subdomain_bounds_problem(case, seed, dtype, native, tighten=tighten_subdomains):
    """None if `tighten`'s bounds (tighten_subdomains' signature) of three random subdomains lie
    within their DeepPoly bounds and contain the pre-activations of every sampled point and box
    vertex that satisfies a subdomain's splits, in float32 and float64 evaluation; else what
    went wrong."""
    net, box = case
    gen = torch.Generator().manual_seed(seed)
    corners = torch.cartesian_prod(*[torch.stack([box.lower[i], box.upper[i]]) for i in range(box.dim)])
    x = torch.cat([box.sample(1024, gen).reshape(-1, box.dim), corners.reshape(-1, box.dim)])
    phases = _subdomains(net, box, _pre_activations(net, x)[0], gen, 3)
    B = phases.shape[0]
    dom = DeepPoly(dtype=dtype, native=native)
    many = Box(box.lower.expand(B, -1), box.upper.expand(B, -1), _check=False)
    res = dom.run(net, many, given=split_given(net, phases, dtype))
    tight = tighten(dom, net, box, phases, res.layer_bounds, iters=5)
    relu = [k for k, layer in enumerate(net.layers) if layer.relu]
    if [k for k, b in enumerate(tight) if b is not None] != relu:
        return "bounds for other layers than the ReLU layers"
    lo = torch.cat([tight[k][0] for k in relu], dim=1)
    hi = torch.cat([tight[k][1] for k in relu], dim=1)
    if not bool((lo >= torch.cat([res.layer_bounds[k][0] for k in relu], dim=1).double()).all()
                & (hi <= torch.cat([res.layer_bounds[k][1] for k in relu], dim=1).double()).all()):
        return "bounds outside DeepPoly's"
    infeasible = res.extra["infeasible"]
    for ev in (torch.float64, torch.float32):
        z = _pre_activations(net, x.to(ev))[0].double()  # (M, H)
        p = phases.unsqueeze(1)
        sat = (((z >= 0) | (p != 1)) & ((z <= 0) | (p != -1))).all(dim=-1) & ~infeasible.unsqueeze(1)  # (B, M)
        out = ((z < lo.unsqueeze(1)) | (z > hi.unsqueeze(1))).any(dim=-1)
        if bool((sat & out).any()):
            return f"{int((sat & out).sum())} (subdomain, point) pairs outside the bounds ({ev})"
    return None


@settings(max_examples=examples(40))
@given(network_and_box(min_depth=3, max_depth=5, max_width=16, max_input_dim=6), st.integers(0, 2**31 - 1),
       st.sampled_from([torch.float64, torch.float32]), st.booleans())
def test_subdomain_hidden_bounds_contain_every_point_that_satisfies_the_splits(case, seed, dtype, native):
    """tighten_subdomains' bounds (slopes and split multipliers per subdomain), with the torch
    code and with the kernel's first call (`native`)."""
    problem = _subdomain_bounds_problem(case, seed, dtype, native)
    assert problem is None, problem


def test_a_planted_over_tight_subdomain_bound_is_caught():
    """tighten_subdomains' bounds narrowed by a quarter of their width on each side: the check
    above finds the points they leave out on most of 20 random cases."""
    def narrowed(*args, **kwargs):
        out = tighten_subdomains(*args, **kwargs)
        return [None if b is None else (b[0] + 0.25 * (b[1] - b[0]), b[1] - 0.25 * (b[1] - b[0])) for b in out]

    caught = 0
    for k in range(20):
        net = random_network([4, 12, 12, 12, 1], seed=k)
        c = torch.from_numpy(np.random.default_rng(k).standard_normal(4))
        case = (net, Box(c - 0.5, c + 0.5))
        assert _subdomain_bounds_problem(case, k, torch.float64, False) is None
        caught += _subdomain_bounds_problem(case, k, torch.float64, False, narrowed) is not None
    assert caught >= 10, caught


def test_split_multipliers_tighten_a_subdomains_hidden_bounds():
    """On a network whose first layer's neurons are all fixed, the subdomains' own bounds of the
    later layers come out narrower than their DeepPoly bounds (which already make those ReLUs
    exact): what the optimised slopes and the multipliers add. The test fails if
    tighten_subdomains returns what it was given."""
    net = random_network([6, 24, 24, 24, 1], seed=3)
    box = Box(torch.full((6,), -0.5, dtype=torch.float64), torch.full((6,), 0.5, dtype=torch.float64))
    x = box.sample(256, torch.Generator().manual_seed(0)).reshape(-1, 6)
    z = _pre_activations(net, x)[0]
    phases = torch.zeros(4, z.shape[1], dtype=torch.int8)
    phases[:, :24] = torch.where(z[:4, :24] >= 0, 1, -1).to(torch.int8)  # every first-layer neuron fixed
    dom = DeepPoly()
    many = Box(box.lower.expand(4, -1), box.upper.expand(4, -1), _check=False)
    res = dom.run(net, many, given=split_given(net, phases))
    tight = tighten_subdomains(dom, net, box, phases, res.layer_bounds, iters=30)
    width = lambda b: float((b[1] - b[0]).sum())  # noqa: E731
    assert width(tight[2]) < 0.95 * width(res.layer_bounds[2]), (width(tight[2]), width(res.layer_bounds[2]))
    assert width(tight[0]) == width(res.layer_bounds[0])  # the first layer's are left as they are


def test_bad_subdomain_tightening_options_are_refused():
    net, box, prop = _needs_relu_splits()
    with pytest.raises(ValueError, match="beta_hidden must be >= 0 and beta_every >= 1"):
        reach.check(net, box, prop, split="relu", beta_hidden=-1)
    with pytest.raises(ValueError, match="got 10 and 0"):
        reach.check(net, box, prop, split="relu", beta_hidden=10, beta_every=0)


def _exact_hidden(net, box):
    """Per hidden ReLU layer the exact pre-activation range (the MILP reference on the network cut
    there), widened by 1e-6 relative for the solver's tolerance: bounds that hold."""
    out = []
    for k, layer in enumerate(net.layers):
        if layer.relu:
            ex = reach.exact_bounds(Network(net.layers[:k] + [Affine(layer.W, layer.b, False)]), box, bigm="deeppoly")
            pad = 1e-6 * (1 + torch.maximum(ex.lower.abs(), ex.upper.abs()))
            out.append((ex.lower - pad, ex.upper + pad))
    return out


def _exact_case(widths, radius, seed):
    net = random_network(widths, seed=seed)
    c = torch.from_numpy(np.random.default_rng(seed).standard_normal(widths[0]))
    box = Box(c - radius, c + radius)
    ex = reach.exact_bounds(net, box, bigm="deeppoly")
    return net, box, float(ex.lower[0]), float(ex.upper[0]), _exact_hidden(net, box)


@pytest.mark.parametrize("widths,radius", CASES)
def test_supplied_exact_hidden_bounds_keep_the_exact_verdicts(widths, radius):
    net, box, lo, hi, exact = _exact_case(widths, radius, sum(widths))
    safe = reach.check(net, box, _at_most(net, box, hi + 0.01 * (hi - lo)), split="relu", max_leaves=20_000,
                       hidden_bounds=exact)
    assert safe.verdict == "holds", safe.stats
    bad = reach.check(net, box, _at_most(net, box, hi - 0.2 * (hi - lo)), split="relu", max_leaves=20_000,
                      hidden_bounds=exact)
    assert bad.verdict == "violated" and float(bad.output[0]) > hi - 0.2 * (hi - lo)


def test_supplied_exact_hidden_bounds_shorten_the_search():
    plain = told = 0  # subdomains; tighter bounds need not shorten every search, but these two by 18 -> 12
    for seed in (1, 2):
        net, box, lo, hi, exact = _exact_case([6, 20, 20, 20, 1], 0.4, seed)
        prop = _at_most(net, box, hi + 0.02 * (hi - lo))
        plain += reach.check(net, box, prop, split="relu", max_leaves=20_000).stats["leaves"]
        told += reach.check(net, box, prop, split="relu", max_leaves=20_000, hidden_bounds=exact).stats["leaves"]
    assert told < plain, (told, plain)  # the bounds are used: fails if check ignores them


def test_supplied_hidden_bounds_reach_every_subdomain_from_the_first_round(monkeypatch):
    """Bounds supplied for the first hidden layer that cut its range to a sliver are what every
    subdomain's DeepPoly call sees (they are trusted: here they are deliberately wrong, and the
    search must not widen them back)."""
    net = random_network([4, 10, 10, 1], seed=3)
    box = Box(torch.full((4,), -0.5, dtype=torch.float64), torch.full((4,), 0.5, dtype=torch.float64))
    seen = []
    real = reach.relu_bab._bound

    def spy(dom, spec, input_box, phases, known=None):
        seen.append(known)
        return real(dom, spec, input_box, phases, known)
    monkeypatch.setattr(reach.relu_bab, "_bound", spy)
    lo, hi = torch.full((10,), -1e-3, dtype=torch.float64), torch.full((10,), 1e-3, dtype=torch.float64)
    reach.check(net, box, _at_most(net, box, 1e9), split="relu", hidden_bounds=[(lo, hi), None], max_leaves=50)
    assert seen and all(k is not None and bool((k[0][0] >= -1e-3).all() & (k[0][1] <= 1e-3).all()) for k in seen)


def test_bad_hidden_bounds_are_refused():
    net = random_network([4, 6, 5, 1], seed=0)
    box = Box(torch.zeros(4, dtype=torch.float64), torch.ones(4, dtype=torch.float64))
    prop = _at_most(net, box, 1e9)
    ok = (torch.zeros(6, dtype=torch.float64), torch.ones(6, dtype=torch.float64))
    cases = [([ok], "one entry"), ([ok, ok], "shape"), ([(ok[1], ok[0]), None], "lower > upper at neuron 0"),
             ([(torch.full((6,), float("nan")), ok[1]), None], "NaN"), ([ok[0], None], "a pair")]
    for bounds, words in cases:
        with pytest.raises(ValueError, match=words):
            reach.check(net, box, prop, split="relu", hidden_bounds=bounds)
    with pytest.raises(ValueError, match="ReLU splitting only"):
        reach.check(net, box, prop, split="smear", hidden_bounds=[ok, None])


def test_the_last_rounds_shrink_so_the_search_ends_near_its_timeout(monkeypatch):
    """The DeepPoly call is the one step the clock cannot stop (the kernel's): with each
    subdomain's bound made to cost 0.3 s, a full batch of 2 costs 0.6 s, so a search that began a
    full batch just before its 3 s would end past 3.6 s; it ends within half a batch of 3 s, its
    last batches smaller."""
    import time as _time

    from reach import relu_bab

    net, box, prop = _needs_relu_splits(fraction=1e-4)  # 29 subdomains to prove it
    sizes, real = [], relu_bab._bound

    def slow(dom, spec, input_box, phases, known=None):
        sizes.append(phases.shape[0])
        _time.sleep(0.3 * phases.shape[0])
        return real(dom, spec, input_box, phases, known)
    monkeypatch.setattr(relu_bab, "_bound", slow)
    t = _time.perf_counter()
    r = reach.check(net, box, prop, split="relu", timeout=3.0, batch_size=2, optimise_hidden=0)
    assert r.verdict == "unknown" and r.stats["stopped"] == "timeout", r.stats
    assert _time.perf_counter() - t < 3.3 + 0.2, sizes  # 0.2: what the rest of a round costs
    assert max(sizes) == 2 and sizes[-1] == 1, sizes
