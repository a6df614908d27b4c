"""The 'lp' and 'deeppoly+lp' domains: sound, inside the other domains, robust to degenerate LPs."""

import pytest
import torch

import reach
from reach.domains import lp as lp_module

pytest.importorskip("cvxpy")

TOL = 1e-6  # LP bounds may exceed another domain's by the dual-bound slack: tol * (1 + |value|)


def random_net(widths, seed, bias=0.3, shift=None):
    """A random MLP; `shift[k]` is added to layer k's bias (to make neurons stable or dead)."""
    g = torch.Generator().manual_seed(seed)
    shift = shift or {}
    layers = [(torch.randn(o, i, generator=g) / i**0.5, torch.randn(o, generator=g) * bias + shift.get(k, 0.0))
              for k, (i, o) in enumerate(zip(widths[:-1], widths[1:]))]
    return reach.Network.from_layers(layers)


def random_box(n, seed, radius=1.0):
    g = torch.Generator().manual_seed(seed + 1000)
    c = torch.randn(n, generator=g, dtype=torch.float64) * 0.5
    r = torch.rand(n, generator=g, dtype=torch.float64) * radius
    return reach.Box(c - r, c + r)


CASES = [([2, 6, 1], 0), ([3, 8, 8, 2], 1), ([4, 10, 6, 3], 2), ([1, 5, 5, 1], 3), ([2, 3, 3, 3, 2], 4)]


def inside(a: reach.Box, b: reach.Box, tol=TOL) -> bool:
    slack = tol * (1 + torch.maximum(b.lower.abs(), b.upper.abs()))
    return bool(((a.lower >= b.lower - slack) & (a.upper <= b.upper + slack)).all())


@pytest.mark.parametrize("widths,seed", CASES)
def test_lp_inside_interval_zonotope_and_deeppoly(widths, seed):
    net, box = random_net(widths, seed), random_box(widths[0], seed)
    lp = reach.bounds(net, box, "lp")
    for other in ("interval", "zonotope", "deeppoly", "deeppoly+lp"):
        assert inside(lp, reach.bounds(net, box, other)), other
    assert inside(reach.bounds(net, box, "deeppoly+lp"), reach.bounds(net, box, "interval"))


@pytest.mark.parametrize("widths,seed", CASES)
@pytest.mark.parametrize("domain", ["lp", "deeppoly+lp"])
def test_lp_is_sound_on_samples_in_float32_and_float64(widths, seed, domain):
    net, box = random_net(widths, seed), random_box(widths[0], seed)
    out = reach.bounds(net, box, domain)
    g = torch.Generator().manual_seed(seed)
    x = torch.cat([box.sample(4000, generator=g), box.vertices()])
    for y in (net(x), net(x.float()).double()):
        assert (out.contains(y)).all()


def test_lp_is_strictly_tighter_than_deeppoly_somewhere():
    """Catches an LP that silently falls back everywhere (e.g. a wrong dual sign)."""
    net, box = random_net([4, 12, 12, 3], 7), random_box(4, 7, radius=1.5)
    lp, dp = reach.bounds(net, box, "lp"), reach.bounds(net, box, "deeppoly")
    assert (lp.width < dp.width - 1e-3).any()
    res = reach.get_domain("lp").run(net, box)
    assert res.extra["lp"]["solves"] > 0 and res.extra["lp"]["fallbacks"] == 0


def test_lp_runs_batches_and_matches_single_boxes():
    net = random_net([3, 8, 8, 2], 1)
    boxes = reach.Box.stack([random_box(3, s) for s in range(3)])
    batch = reach.bounds(net, boxes, "lp")
    for i in range(3):
        one = reach.bounds(net, boxes[i], "lp")
        assert torch.allclose(batch.lower[i], one.lower, atol=1e-7) and torch.allclose(batch.upper[i], one.upper, atol=1e-7)


def test_lp_problems_are_built_once_per_network_and_layer():
    net = random_net([3, 8, 8, 2], 11)
    reach.bounds(net, random_box(3, 1), "lp")
    built = dict(lp_module._PROBLEMS[net])
    reach.bounds(net, random_box(3, 2), "lp")
    assert lp_module._PROBLEMS[net] == built and all(lp_module._PROBLEMS[net][k] is built[k] for k in built)


# ------------------------------------------------------------------ degenerate problems
def test_zero_width_box_gives_sound_near_point_bounds():
    net = random_net([3, 8, 8, 2], 5)
    x = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
    out = reach.bounds(net, reach.Box.point(x), "lp")
    assert out.contains(net(x)) and out.contains(net(x.float()).double())
    assert (out.width < 1e-5).all()


def test_all_neurons_stable_is_exact():
    net = random_net([3, 6, 6, 2], 6, shift={0: 50.0, 1: 50.0})  # all active: affine on the box
    box = random_box(3, 6, radius=0.3)
    out = reach.bounds(net, box, "lp")
    y = net(box.vertices())
    assert torch.allclose(out.lower, y.min(0).values, atol=1e-6) and torch.allclose(out.upper, y.max(0).values, atol=1e-6)


def test_dead_layer_gives_the_constant_output():
    net = random_net([3, 6, 6, 2], 8, shift={1: -100.0})  # a dead layer: the output is the last bias
    out = reach.bounds(net, random_box(3, 8), "lp")
    b = net.layers[-1].b
    assert out.contains(b) and (out.width < 1e-5).all()


def test_a_failed_solve_falls_back_to_the_known_bound(monkeypatch):
    net, box = random_net([3, 8, 8, 2], 9), random_box(3, 9)
    dp = reach.bounds(net, box, "deeppoly")

    def not_optimal(self, P, g, stats):
        stats["fallbacks"] += 1
        return False

    monkeypatch.setattr(lp_module.LP, "_solve", not_optimal)
    res = reach.get_domain("lp").run(net, box)
    assert res.extra["lp"]["fallbacks"] > 0
    assert inside(dp, res.output, 0.0) and inside(res.output, dp, 0.0)


def test_strict_mode_raises_on_a_non_optimal_status(monkeypatch):
    import cvxpy as cp

    net, box = random_net([3, 8, 8, 2], 9), random_box(3, 9)
    real = cp.Problem.solve

    def inaccurate(self, *a, **k):
        v = real(self, *a, **k)
        self._status = cp.OPTIMAL_INACCURATE
        return v

    monkeypatch.setattr(cp.Problem, "solve", inaccurate)
    with pytest.raises(lp_module.LPSolveError, match="optimal_inaccurate"):
        reach.get_domain("lp", strict=True).run(net, box)
    res = reach.get_domain("lp").run(net, box)  # default: fall back, counted, still sound
    assert res.extra["lp"]["fallbacks"] > 0
    assert res.extra["lp"]["statuses"] == {cp.OPTIMAL_INACCURATE: res.extra["lp"]["fallbacks"]}


def test_unsound_mode_is_tighter_and_matches_the_primal_value():
    net, box = random_net([3, 8, 8, 2], 3), random_box(3, 3)
    tight, sound = reach.bounds(net, box, "lp", sound=False), reach.bounds(net, box, "lp")
    assert inside(tight, sound, 0.0)
    assert (sound.width - tight.width).max() < 1e-4


# ------------------------------------------------------------------ property tests (reach.testing)
from hypothesis import HealthCheck, given, settings  # noqa: E402

from tests.profiles import examples  # noqa: E402
from reach.testing import candidate_points, check_sound, network_and_box  # noqa: E402


@settings(max_examples=examples(40), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(network_and_box(max_depth=3, max_width=8, max_input_dim=3))
def test_lp_domains_are_sound_on_random_networks(case):
    """Random scales (1e-6 to 1e3), dead neurons, thin, wide, point and far boxes: the solver
    meets badly conditioned problems here; a fallback must keep the bound sound."""
    net, box = case
    pts = candidate_points(net, box, samples=64, pgd_starts=2, pgd_steps=8, seed=0)
    for name in ("lp", "deeppoly+lp"):
        r = check_sound(net, box, name, points=pts)
        assert r.ok, f"{r}; input {r.input.tolist()} bounds {r.bounds}"


@settings(max_examples=examples(40), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(network_and_box(max_depth=3, max_width=3, max_input_dim=2))
def test_lp_domains_are_sound_on_tiny_networks_with_wide_boxes(case):
    net, box = case
    pts = candidate_points(net, box, samples=128, pgd_starts=4, pgd_steps=12, seed=0)
    for name in ("lp", "deeppoly+lp"):
        r = check_sound(net, box, name, points=pts)
        assert r.ok, f"{r}; input {r.input.tolist()} bounds {r.bounds}"


def test_strict_lp_failures_raise_the_error_reach_exports():
    """docs/reach.md documents `reach.LPSolveError`: it is the one `strict=True` raises."""
    assert reach.LPSolveError is lp_module.LPSolveError and "LPSolveError" in reach.__all__
