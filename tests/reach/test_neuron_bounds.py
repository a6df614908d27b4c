"""Hidden-layer bounds by a search per neuron (reach.neuron_bounds, `check(refine_hidden=m)`):
attacked ranges are values inputs reach; refined bounds contain every pre-activation of sampled,
vertex and gradient-searched inputs (float32 and float64) and the exact ranges of the MILP
reference, never looser than what they start from and tighter somewhere; a planted prover that
proves every bound is caught by the same checks; the search with them keeps the exact verdicts."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

import reach
from reach import Box, LinearProperty
from reach.domains.deeppoly import DeepPoly
from reach.neuron_bounds import attacked_ranges, bound_property, cut_after, refine_hidden_bounds
from reach.relu_bab import NeuronProver, tighten_hidden
from reach.testing import check_sound, network_and_box, random_network
from tests.profiles import examples

ATTACK = {"points": 2000, "starts": 2, "steps": 30}


def _prove(box):
    """The sound prover check_relu gives refine_hidden_bounds, through the public reach.check."""
    def prove(cut, prop, hidden, seconds):
        return reach.check(cut, box, prop, "deeppoly", split="relu", timeout=seconds, hidden_bounds=hidden,
                           max_leaves=100_000).verdict == "holds"
    return prove


def _start(net, box, prop=None, dtype=torch.float64, native=False):
    """(spec, dom, known): tighten_hidden's bounds over the box, as check_relu's hidden pass has them."""
    C = torch.eye(net.output_dim, dtype=torch.float64) if prop is None else prop.C
    spec = net.with_spec(C)
    dom = DeepPoly(sound=True, dtype=dtype, native=native)
    one = Box(box.lower.reshape(1, -1), box.upper.reshape(1, -1))
    return spec, dom, tighten_hidden(dom, spec, box, dom.run(spec, one).layer_bounds, 5)


def _case(seed, widths=(5, 12, 12, 12, 3), radius=0.6):
    net = random_network(list(widths), seed=seed)
    c = torch.from_numpy(np.random.default_rng(seed).standard_normal(widths[0]))
    return net, Box(c - radius, c + radius)


def _misses(net, box, known):
    """How many bounds in `known` cut off part of the exact pre-activation range of their neuron
    (the MILP reference, with 1e-7 of tolerance)."""
    misses = 0
    for k, layer in enumerate(net.layers):
        if layer.relu:
            ex = reach.exact_bounds(cut_after(net, k), box, bigm="deeppoly")
            lo, hi = known[k][0][0], known[k][1][0]
            misses += int(((lo > ex.lower + 1e-7) | (hi < ex.upper - 1e-7)).sum())
    return misses


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_attacked_ranges_are_values_inside_the_exact_range(seed):
    net, box = _case(seed)
    for k, layer in enumerate(net.layers):
        if layer.relu:
            lo, hi = attacked_ranges(net, box, k, gen=torch.Generator().manual_seed(seed), **ATTACK)
            ex = reach.exact_bounds(cut_after(net, k), box, bigm="deeppoly")
            assert bool((lo >= ex.lower - 1e-7).all() & (hi <= ex.upper + 1e-7).all()), k
            assert bool((lo <= hi).all())


def test_refined_bounds_enclose_the_exact_ranges_and_some_are_tighter():
    tighter = 0
    for seed in range(3):
        net, box = _case(seed)
        spec, dom, known = _start(net, box)
        refined, rows = refine_hidden_bounds(net, spec, box, known, [1, 2], _prove(box), per_bound=2.0, dom=dom,
                                             iters=5, attack=ATTACK)
        assert [r["hidden_layer"] for r in rows] == [1, 2] and all(r["proved"] <= r["tried"] for r in rows)
        assert _misses(net, box, refined) == 0, seed  # sound
        for k, layer in enumerate(spec.layers):
            if layer.relu:
                (lo, hi), (was_lo, was_hi) = refined[k], known[k]
                assert bool((lo >= was_lo).all() & (hi <= was_hi).all())  # never looser
                tighter += int(((lo > was_lo) | (hi < was_hi)).sum())
    assert tighter >= 5, tighter  # and it does something


def test_a_planted_prover_that_proves_every_bound_is_caught():
    """With every try 'proved' and no slack the thresholds are the attacked ranges themselves,
    inside the true ranges: the enclosure check above finds exact values outside them."""
    caught = 0
    for seed in range(3):
        net, box = _case(seed)
        spec, dom, known = _start(net, box)
        refined, _ = refine_hidden_bounds(net, spec, box, known, [1, 2], lambda *a: True, slack=0.0, dom=dom,
                                          iters=5, attack=ATTACK)
        caught += _misses(net, box, refined) > 0
    assert caught >= 2, caught


def test_a_neuron_a_proof_makes_stable_gets_no_second_try():
    """The side the attacks see a neuron on is tried first; once proved, that bound makes it
    stable (its ReLU 0 or the identity), so its other bound is not tried and stays as it was.
    With a prover that proves everything: one try per neuron seen on one side, two otherwise."""
    from reach.neuron_bounds import _threshold

    net, box = _case(2, (5, 20, 20, 20, 3), 1.5)  # 6 of hidden layer 1's 20 unstable neurons seen on one side
    spec, dom, known = _start(net, box)
    calls = []

    def planted(cut, prop, hidden, seconds):
        sign, b = float(prop.C.reshape(-1)[0]), float(prop.b[0].reshape(-1)[0])  # unsafe: sign * z <= b
        calls.append(("upper", -b) if sign < 0 else ("lower", b))
        return True

    refined, (row,) = refine_hidden_bounds(net, spec, box, known, [1], planted, dom=dom, iters=5, attack=ATTACK)
    k = [m for m, layer in enumerate(spec.layers) if layer.relu][1]
    a_lo, a_hi = attacked_ranges(net, box, k, gen=torch.Generator().manual_seed(0), **ATTACK)
    lo, hi = known[k][0][0], known[k][1][0]
    expected, one_sided = [], 0
    for j in torch.nonzero((lo < 0) & (hi > 0)).squeeze(1).tolist():
        order = ("lower", "upper") if a_lo[j] >= 0 else ("upper", "lower")
        tries = [(side, _threshold(side, float(a_lo[j]), float(a_hi[j]), 0.1)) for side in order]
        tries = [(side, t) for side, t in tries if (t < hi[j] if side == "upper" else t > lo[j])]
        if a_hi[j] <= 0 or a_lo[j] >= 0:
            one_sided += 1
            tries = tries[:1]
            side, t = tries[0]
            got = float(refined[k][0][0, j]), float(refined[k][1][0, j])
            assert got == ((float(lo[j]), t) if side == "upper" else (t, float(hi[j])))  # the other bound untouched
        expected += tries
    assert one_sided >= 3 and row["stabilised"] == one_sided and row["tried"] == len(calls)
    assert [c[0] for c in calls] == [e[0] for e in expected]
    assert [c[1] for c in calls] == pytest.approx([e[1] for e in expected], rel=1e-12, abs=1e-12)


@settings(max_examples=examples(20), deadline=None)
@given(network_and_box(min_depth=3, max_depth=4, max_width=10, max_input_dim=5), st.integers(0, 2**31 - 1),
       st.sampled_from([torch.float64, torch.float32]), st.booleans())
def test_refined_bounds_contain_every_pre_activation(case, seed, dtype, native):
    """Sampled points, the box's vertices and gradient-searched extremes of every hidden layer's
    pre-activations (reach.testing.check_sound on the network cut there) lie within the refined
    bounds, as the network evaluates them in float32 and float64; torch code and kernel."""
    net, box = case
    box1 = Box(box.lower.reshape(-1), box.upper.reshape(-1))
    spec, dom, known = _start(net, box1, dtype=dtype, native=native)
    relu = [k for k, layer in enumerate(spec.layers) if layer.relu]
    refined, _ = refine_hidden_bounds(net, spec, box1, known, range(1, len(relu)), _prove(box1), per_bound=0.5,
                                      dom=dom, iters=3, attack={"points": 200, "starts": 2, "steps": 10},
                                      gen=torch.Generator().manual_seed(seed % 1000))
    for k in relu:
        lo, hi = refined[k]
        report = check_sound(cut_after(net, k), box, lambda n, b: Box(lo[0], hi[0], _check=False), seed=seed % 1000,
                             samples=512)
        assert report.ok, f"layer {k}: {report}"


def test_bound_property_is_the_unsafe_side_of_the_bound():
    y = torch.tensor([[-1.0], [0.5], [2.0]], dtype=torch.float64)
    assert bound_property("upper", 0.5).violated_by(y).tolist() == [False, True, True]  # z <= 0.5 fails at z >= 0.5
    assert bound_property("lower", 0.5).violated_by(y).tolist() == [True, True, False]


def test_the_deadline_stops_the_tries_and_keeps_the_bounds_sound():
    net, box = _case(1)
    spec, dom, known = _start(net, box)
    calls = []

    def prove(*args):
        calls.append(args)
        return False
    refined, rows = refine_hidden_bounds(net, spec, box, known, [1, 2], prove, dom=dom, iters=2, attack=ATTACK,
                                         deadline=0.0)  # long past
    assert not calls and rows[0]["stopped"] == "deadline" and len(rows) == 1
    assert _misses(net, box, refined) == 0


def _at_most(net, t):
    A = torch.zeros(1, net.output_dim, dtype=torch.float64)
    A[0, 0] = -1.0
    return LinearProperty([(A, torch.tensor([-t], dtype=torch.float64))])


def test_check_with_refined_bounds_keeps_the_exact_verdicts_and_reports_them():
    for seed in (1, 2):
        net, box = _case(seed, (6, 20, 20, 20, 1), 0.4)
        ex = reach.exact_bounds(net, box, bigm="deeppoly")
        lo, hi = float(ex.lower[0]), float(ex.upper[0])
        safe = reach.check(net, box, _at_most(net, hi + 0.02 * (hi - lo)), split="relu", refine_hidden=2,
                           hidden_after=1, max_leaves=20_000)
        assert safe.verdict == "holds", safe.stats
        assert [r["hidden_layer"] for r in safe.stats["refined"]] == [1, 2], safe.stats
        bad = reach.check(net, box, _at_most(net, hi - 0.2 * (hi - lo)), split="relu", refine_hidden=2, hidden_after=1,
                          max_leaves=20_000)
        assert bad.verdict == "violated" and float(bad.output[0]) > hi - 0.2 * (hi - lo)


def test_refined_bounds_reach_the_later_subdomains(monkeypatch):
    """Every DeepPoly call of the search after the refinement is within the refined bounds."""
    from reach import neuron_bounds, relu_bab

    net, box = _case(4, (6, 20, 20, 20, 1), 0.4)
    ex = reach.exact_bounds(net, box, bigm="deeppoly")
    prop = _at_most(net, float(ex.upper[0]) + 0.02 * float(ex.upper[0] - ex.lower[0]))
    out, seen = {}, []
    real_refine, real_bound = neuron_bounds.refine_hidden_bounds, relu_bab._bound

    def refine(*args, **kwargs):
        out["known"] = real_refine(*args, **kwargs)[0]
        return out["known"], []

    def bound(dom, spec, input_box, phases, known=None):
        if "known" in out:
            seen.append(known)
        return real_bound(dom, spec, input_box, phases, known)
    monkeypatch.setattr(neuron_bounds, "refine_hidden_bounds", lambda *a, **k: refine(*a, **k))
    monkeypatch.setattr(relu_bab, "_bound", bound)
    r = reach.check(net, box, prop, split="relu", refine_hidden=2, hidden_after=1, max_leaves=20_000)
    assert r.verdict == "holds" and "known" in out and seen
    for known in seen:
        for k, b in enumerate(out["known"]):
            if b is not None:
                assert bool((known[k][0] >= b[0]).all() & (known[k][1] <= b[1]).all())


def test_bad_refine_options_are_refused():
    net, box = _case(0)
    prop = _at_most(net, 1e9)
    for bad, words in [({"refine_hidden": -1}, "refine_hidden"), ({"refine_hidden": 1, "refine_per_bound": 0}, "refine"),
                       ({"refine_hidden": 1, "refine_slack": -0.1}, "refine"),
                       ({"refine_hidden": 1, "refine_leaves": 0}, "refine_leaves"),
                       ({"refine_hidden": 1, "refine_workers": 0}, "refine_workers")]:
        with pytest.raises(ValueError, match=words):
            reach.check(net, box, prop, split="relu", **bad)
    with pytest.raises(ValueError, match="ReLU splitting only"):
        reach.check(net, box, prop, split="smear", refine_hidden=1)
    with pytest.raises(ValueError, match="refine_workers applies to ReLU splitting only"):
        reach.check(net, box, prop, split="smear", refine_workers=2)


def test_worker_processes_give_the_bounds_of_one_process():
    """A layer's neurons tried in two processes at once: with a budget in subdomains, the same
    tries, proofs and bounds as in this process (each neuron's search is the same search)."""
    net, box = _case(0)
    spec, dom, known = _start(net, box)
    prove = NeuronProver(box, leaves=200)
    one, rows1 = refine_hidden_bounds(net, spec, box, known, [1, 2], prove, per_bound=30.0, dom=dom, iters=5,
                                      attack=ATTACK)
    two, rows2 = refine_hidden_bounds(net, spec, box, known, [1, 2], prove, per_bound=30.0, dom=dom, iters=5,
                                      attack=ATTACK, workers=2)
    keys = ("candidates", "tried", "proved", "stabilised", "stopped", "unstable_after")
    assert [{k: r[k] for k in keys} for r in rows1] == [{k: r[k] for k in keys} for r in rows2]
    assert sum(r["proved"] for r in rows2) >= 1  # something was sent and proved
    for a, b in zip(one, two):
        assert (a is None) == (b is None) and (a is None or (torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])))
    assert _misses(net, box, two) == 0
    with pytest.raises(ValueError, match="does not pickle"):  # a closure cannot reach another process
        refine_hidden_bounds(net, spec, box, known, [1], lambda *a: True, dom=dom, iters=5, attack=ATTACK, workers=2)


def test_a_budget_in_subdomains_gives_the_same_bounds_however_slow_the_machine(monkeypatch):
    """refine_leaves (and a per-bound time that never binds): the refined bounds do not depend on
    how long each DeepPoly call takes; here every call is made 20 ms slower."""
    import time as _time

    from reach import neuron_bounds, relu_bab

    net, box = _case(4, (6, 20, 20, 20, 1), 0.4)
    ex = reach.exact_bounds(net, box, bigm="deeppoly")
    prop = _at_most(net, float(ex.upper[0]) + 0.02 * float(ex.upper[0] - ex.lower[0]))
    real_refine, real_bound, got = neuron_bounds.refine_hidden_bounds, relu_bab._bound, []

    def refine(*args, **kwargs):
        out = real_refine(*args, **kwargs)
        got.append(out[0])
        return out
    monkeypatch.setattr(neuron_bounds, "refine_hidden_bounds", refine)
    options = dict(split="relu", refine_hidden=2, hidden_after=1, refine_leaves=8, refine_per_bound=60.0)
    reach.check(net, box, prop, **options)

    def slow(*args, **kwargs):
        _time.sleep(0.02)
        return real_bound(*args, **kwargs)
    monkeypatch.setattr(relu_bab, "_bound", slow)
    reach.check(net, box, prop, **options)
    assert len(got) == 2
    for a, b in zip(*got):
        if a is not None:
            assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
