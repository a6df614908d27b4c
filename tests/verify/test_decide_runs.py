"""`verify.decide.decide`'s runs per input box: the proving run, then (input splitting only) the
falsification-minded one; a box searched by ReLU splitting gets its whole share in one run (the
ReLU search attacks every round itself). `reach.check` is recorded, not run."""

from pathlib import Path

import pytest
import torch

import reach
from reach import Box
from reach.bab import AUTO_INPUT_DIMS
from reach.testing import random_network
from reach.vnnlib import VnnlibSpec
from verify.decide import Model, Options, decide


def _record(monkeypatch):
    calls = []

    def check(net, box, target, domain, *, timeout=None, split=None, **kwargs):
        calls.append((domain, split, timeout))
        return reach.CheckResult("unknown", None, None, None, [], {})

    monkeypatch.setattr(reach, "check", check)
    return calls


def _instance(n_inputs: int):
    net = random_network([n_inputs, 6, 2], seed=n_inputs)
    box = Box(torch.zeros(n_inputs, dtype=torch.float64), torch.ones(n_inputs, dtype=torch.float64))
    A = torch.tensor([[1.0, -1.0]], dtype=torch.float64)  # unsafe: y0 <= y1
    spec = VnnlibSpec(n_inputs, 2, [(box, [(A, torch.zeros(1, dtype=torch.float64))])])
    return Model(Path("net.onnx"), net, None, [1, n_inputs]), spec


@pytest.mark.parametrize("split", ["auto", "relu"])
def test_a_box_searched_by_relu_splitting_gets_one_run_with_all_its_time(monkeypatch, split):
    calls = _record(monkeypatch)
    model, spec = _instance(AUTO_INPUT_DIMS + 2)
    decide(model, spec, timeout=10.0, options=Options(split=split))
    assert len(calls) == 1, calls
    domain, got_split, budget = calls[0]
    assert (domain, got_split) == ("deeppoly-native", split) and 9.0 < budget <= 10.0


def test_an_input_split_box_gets_the_proving_run_then_the_falsification_run(monkeypatch):
    calls = _record(monkeypatch)
    model, spec = _instance(AUTO_INPUT_DIMS)  # auto: input splitting
    decide(model, spec, timeout=10.0, options=Options())
    assert [c[:2] for c in calls] == [("deeppoly-native", "auto"), ("interval", "longest")]
    assert 7.0 < calls[0][2] <= 8.0  # 1 - attack_share of the time
    assert 9.0 < calls[1][2] <= 10.0  # what is left (the recorded first run returned at once)
    calls.clear()
    decide(model, spec, timeout=10.0, options=Options(split="smear", attack_share=0.0))
    assert [c[:2] for c in calls] == [("deeppoly-native", "smear")]


def test_effective_split_is_what_check_runs():
    net = random_network([AUTO_INPUT_DIMS + 1, 4, 1], seed=0)
    lo = torch.zeros(AUTO_INPUT_DIMS + 1, dtype=torch.float64)
    wide, thin = Box(lo, lo + 1), Box(lo, torch.cat([torch.ones(AUTO_INPUT_DIMS), torch.zeros(1)]).double())
    assert reach.bab.effective_split(net, wide) == "relu"
    assert reach.bab.effective_split(net, thin) == "smear"  # a zero-width input is not splittable
    assert reach.bab.effective_split(net, wide, "zonotope") == "smear"  # ReLU splitting needs DeepPoly
    assert reach.bab.effective_split(net, wide, split="input") == "smear"
    assert reach.bab.effective_split(net, wide, split="longest") == "longest"
    target = reach.LinearProperty([(torch.ones(1, 1, dtype=torch.float64), torch.tensor([-1e9], dtype=torch.float64))])
    assert reach.check(net, wide, target, split="auto").stats["split"] == "relu"


def test_refine_hidden_reaches_the_relu_search_only(monkeypatch):
    """Options.refine_hidden is passed to a ReLU-split box's check and to no input-split one
    (where reach.check refuses it)."""
    seen = []

    def check(net, box, target, domain, *, timeout=None, split=None, **kwargs):
        seen.append((split, kwargs.get("refine_hidden"), kwargs.get("refine_after"), kwargs.get("refine_leaves"),
                     kwargs.get("refine_workers")))
        return reach.CheckResult("unknown", None, None, None, [], {})
    monkeypatch.setattr(reach, "check", check)
    options = Options(refine_hidden=1, refine_after=5.0, workers=2)
    decide(*_instance(AUTO_INPUT_DIMS + 2), timeout=10.0, options=options)
    decide(*_instance(AUTO_INPUT_DIMS), timeout=10.0, options=options)
    assert seen == [("auto", 1, 5.0, 1000, 2), ("auto", None, None, None, None), ("longest", None, None, None, None)]
    seen.clear()
    decide(*_instance(AUTO_INPUT_DIMS + 2), timeout=10.0, options=Options(refine_leaves=0))
    assert seen == [("auto", 1, 0.0, None, 1)]  # 0: reach's time budget per bound
    with pytest.raises(ValueError, match="refine_hidden"):
        Options(refine_hidden=-1)
    with pytest.raises(ValueError, match="refine_leaves"):
        Options(refine_leaves=-1)


def test_the_refinement_s_rows_per_hidden_layer_reach_the_decision_info(monkeypatch):
    """What reach.check reports of its per-neuron bounds (stats "refined": one row per hidden
    layer) is summed and kept per layer in the decision's info, timeouts included: where a hard
    instance spent its time."""
    common = {"attack_s": 0.4, "unstable_before": 40, "unstable_after": [0, 12, 30]}
    rows = [{"hidden_layer": 1, "candidates": 40, "tried": 70, "proved": 60, "stabilised": 25, "stopped": None,
             "seconds": 12.5, **common},
            {"hidden_layer": 2, "candidates": 30, "tried": 20, "proved": 5, "stabilised": 4, "stopped": "deadline",
             "seconds": 30.0, **common}]

    def check(net, box, target, domain, **kwargs):
        return reach.CheckResult("unknown", None, None, None, [], {"leaves": 9, "refine_s": 42.5, "refined": rows})
    monkeypatch.setattr(reach, "check", check)
    d = decide(*_instance(AUTO_INPUT_DIMS + 2), timeout=0.5, options=Options(refine_hidden=2))
    assert (d.info["refine_s"], d.info["refine_proved"], d.info["refine_tried"]) == (42.5, 65, 90)
    assert d.info["refine_layers"] == [
        {"hidden_layer": 1, "proved": 60, "tried": 70, "stabilised": 25, "candidates": 40, "seconds": 12.5,
         "stopped": None},
        {"hidden_layer": 2, "proved": 5, "tried": 20, "stabilised": 4, "candidates": 30, "seconds": 30.0,
         "stopped": "deadline"}]


def test_the_frontier_budget_reaches_the_search_and_an_open_search_says_why(monkeypatch):
    seen = []

    def check(net, box, target, domain, **kwargs):
        seen.append(kwargs)
        return reach.CheckResult("unknown", None, None, None, [], {"stopped": "max_frontier", "closed": 0.123456})

    monkeypatch.setattr(reach, "check", check)
    model, spec = _instance(AUTO_INPUT_DIMS + 2)
    d = decide(model, spec, timeout=None, options=Options(frontier_mb=3))
    assert [kw["frontier_bytes"] for kw in seen] == [3 << 20]
    assert d.verdict == "unknown" and d.info["stopped"] == ["max_frontier"] and d.info["closed"] == [0.1235]
    with pytest.raises(ValueError, match=r"frontier_mb \(megabytes\) and workers must be >= 1"):
        Options(frontier_mb=0)
