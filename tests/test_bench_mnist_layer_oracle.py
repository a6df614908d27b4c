"""`benchmarks/mnist_layer_oracle.py`: its attacked ranges are values inputs reach (inside the
exact range the MILP reference computes, and nearly all of it on small networks), and its probe
calls a neuron stable only where the exact range says so."""
import importlib.util
from pathlib import Path

import pytest
import torch

from reach import Box, LinearProperty
from reach.exact import exact_bounds
from reach.testing import random_network

pytest.importorskip("scipy")
REPO = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("mnist_layer_oracle", REPO / "benchmarks" / "mnist_layer_oracle.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

ATTACK = {"points": 2000, "starts": 2, "steps": 30}


def _case(seed):
    net = random_network([5, 12, 12, 12, 3], seed=seed)
    c = torch.randn(5, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
    row = torch.tensor([[1.0, -1.0, 0.0]], dtype=torch.float64)
    prop = LinearProperty([(row, torch.zeros(1, dtype=torch.float64))])
    return net, Box(c - 0.6, c + 0.6), prop


def _exact_pre(net, box, k):
    """The exact range of layer k's pre-activations (the MILP reference on the network cut there)."""
    return exact_bounds(bench.cut_after(net, k), box, bigm="deeppoly")


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_attacked_ranges_are_reached_values_close_to_the_exact_range(seed):
    net, box, prop = _case(seed)
    res = bench.layers_and_oracle(net, box, prop, iters=5, **ATTACK)
    assert [r["hidden_layer"] for r in res["layers"]] == [0, 1, 2] and len(res["oracle"]) == 2
    for k in res["relu"]:
        lo, hi = bench.attacked_ranges(net, box, k, **ATTACK)
        ex = _exact_pre(net, box, k)
        assert bool((lo >= ex.lower - 1e-7).all() & (hi <= ex.upper + 1e-7).all()), k  # reached: never beyond
        share = (hi - lo) / (ex.upper - ex.lower).clamp(min=1e-12)
        assert float(share.median()) > 0.95, (k, share)  # and nearly all of it
        t_lo, t_hi = res["known"][k][0][0], res["known"][k][1][0]  # the sound bounds enclose them
        assert bool((t_lo <= ex.lower + 1e-7).all() & (t_hi >= ex.upper - 1e-7).all())


def test_the_probe_proves_a_sign_only_where_the_exact_range_has_it():
    proved = 0
    for seed in range(4):
        net, box, prop = _case(seed)
        res = bench.layers_and_oracle(net, box, prop, iters=5, **ATTACK)
        k = res["relu"][1]
        p = bench.stability_probe(net, box, k, res["ranges"][k], res["known"][k], count=5, timeout=5.0)
        ex = _exact_pre(net, box, k)
        for r in p["neurons"]:
            if r["verdict"] == "holds":
                proved += 1
                j = r["neuron"]
                assert float(ex.upper[j]) <= 1e-9 if r["phase"] == "inactive" else float(ex.lower[j]) >= -1e-9
    assert proved >= 1, proved


def test_an_unknown_instance_is_named_and_exits_2(capsys, monkeypatch, tmp_path):
    assert bench.main(["256x6/no_such_prop"]) == 2
    assert "256x6/no_such_prop" in capsys.readouterr().err
    monkeypatch.setenv("VNNCOMP2022_DIR", str(tmp_path))  # no mnist_fc folder at all: named with the instance
    assert bench.main(["256x6/prop_5_0.05"]) == 2
    err = capsys.readouterr().err
    assert str(tmp_path) in err and "256x6/prop_5_0.05" in err and "VNNCOMP2022_DIR" in err


def _refined(seed, slack):
    net, box, prop = _case(seed)
    res = bench.layers_and_oracle(net, box, prop, iters=5, **ATTACK)
    rows, given = bench.refine_layers(net, box, prop, res, [1, 2], per_bound=2.0, slack=slack, leaves=200, iters=5)
    misses = 0  # exact values outside the refined bounds
    for k in res["relu"][1:]:
        ex = _exact_pre(net, box, k)
        lo, hi = given[k][0][0], given[k][1][0]
        misses += int(((lo > ex.lower + 1e-7) | (hi < ex.upper - 1e-7)).sum())
    return net, box, prop, res, rows, given, misses


def test_refined_bounds_enclose_the_exact_ranges_and_some_are_tighter():
    tightened = 0
    for seed in range(3):
        net, box, prop, res, rows, given, misses = _refined(seed, 0.1)
        assert [r["hidden_layer"] for r in rows] == [1, 2]
        assert misses == 0, seed  # sound
        for k in res["relu"][1:]:
            lo, hi = given[k][0][0], given[k][1][0]
            was_lo, was_hi = res["known"][k][0][0], res["known"][k][1][0]
            assert bool((lo >= was_lo).all() & (hi <= was_hi).all())  # never looser than before
            tightened += int(((lo > was_lo) | (hi < was_hi)).sum())
        exact_rows = exact_bounds(net.with_spec(prop.C), box, bigm="deeppoly")
        assert rows[-1]["lowest_row_bound"] <= float(exact_rows.lower.min()) + 1e-7  # a sound bound of the property
        assert sum(r["proved"] for r in rows) <= sum(r["tried"] for r in rows)
    assert tightened >= 1, tightened  # the refinement does something


def test_a_planted_search_that_proves_every_bound_is_caught(monkeypatch):
    monkeypatch.setattr(bench, "NeuronProver", lambda *a, **k: (lambda cut, prop, hidden, seconds: True))
    assert sum(_refined(seed, 0.0)[-1] for seed in range(3)) >= 1  # the enclosure check above would fail


def test_bad_refine_arguments_exit_2_with_the_value_named(capsys):
    for bad in (["--refine", "0"], ["--refine", "2,1"], ["--refine", "x"], ["--refine", "1", "--slack", "-1"],
                ["--refine", "1", "--refine-timeout", "0"], ["--refine", "1", "--refine-leaves", "-1"],
                ["--search", "10"], ["--refine", "1", "--search", "-1"]):
        assert bench.main([*bad, "256x6/prop_5_0.05"]) == 2
        err = capsys.readouterr().err
        assert "--refine" in err, bad
