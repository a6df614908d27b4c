"""How verify turns `reach.check` answers into verdicts, with a stand-in for `reach.check` that
follows its contract (branch `bab`): sampling for counterexamples, one bound for proofs. It
tests verify's side only: `holds`/`unsat` only from a proof, `violated`/`sat` only with a
counterexample verify itself re-checks (onnxruntime for VNN-LIB), anything else unknown."""

from dataclasses import dataclass, field

import numpy as np
import pytest
import torch

import reach
from reach import Box
from verify.cli import main

onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402


class StandInProperty:
    def __init__(self, unsafe):
        self.unsafe = [(torch.as_tensor(A, dtype=torch.float64), torch.as_tensor(b, dtype=torch.float64)) for A, b in unsafe]

    def violated_by(self, y):
        y = torch.as_tensor(y, dtype=torch.float64)
        return torch.stack([((y @ A.T) <= b).all(-1) for A, b in self.unsafe]).any(0)


@dataclass
class StandInResult:
    verdict: str
    counterexample: torch.Tensor | None = None
    output: torch.Tensor | None = None
    leaves: Box | None = None
    leaf_verdicts: list = field(default_factory=list)
    stats: dict = field(default_factory=dict)


def stand_in_check(network, input_box, target, domain="zonotope", *, split_dims=None, seed=0, **_):
    x = input_box.sample(512, torch.Generator().manual_seed(seed))
    y = network(x)
    bad = ~target.contains(y) if isinstance(target, Box) else target.violated_by(y)
    if bad.any():
        return StandInResult("violated", x[bad][0], y[bad][0])
    out = reach.bounds(network, input_box, domain)
    if isinstance(target, Box):
        return StandInResult("holds" if bool(target.contains(out)) else "unknown")
    # each polytope must be excluded by one of its rows: min over the output box of A_k y > b_k
    lo, hi = out.lower, out.upper
    proved = all(bool(((torch.minimum(A * lo, A * hi)).sum(-1) > b).any()) for A, b in target.unsafe)
    return StandInResult("holds" if proved else "unknown")


def lying_check(network, input_box, target, domain="deeppoly", **_):
    return StandInResult("violated", input_box.center)  # a "counterexample" that is not one


@dataclass
class StandInRatio:
    leaves: Box
    verdicts: list
    output_bounds: Box
    stats: dict


def stand_in_split_by_ratio(network, input_box, target, domain="zonotope", *, tau1=0.7, tau2=0.01, split_dims=None, **_):
    left, right = input_box.split(0)
    leaves = Box.stack([left, right])
    out = reach.bounds(network, leaves, domain)
    r = target.inclusion_ratio(out)
    v = ["reach" if x >= tau1 else "no_reach" if x <= tau2 else "unknown" for x in r.tolist()]
    return StandInRatio(leaves, v, out, {})


@pytest.fixture
def stand_in(monkeypatch):
    monkeypatch.setattr(reach, "check", stand_in_check, raising=False)
    monkeypatch.setattr(reach, "split_by_ratio", stand_in_split_by_ratio, raising=False)
    monkeypatch.setattr(reach, "LinearProperty", StandInProperty, raising=False)


def _diff_model(tmp_path):
    """y = x_0 - x_1 as an ONNX MatMul on a (1, 2) input."""
    g = helper.make_graph([helper.make_node("MatMul", ["x", "W"], ["y"])], "g",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 2])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 1])],
                          [numpy_helper.from_array(np.array([[1.0], [-1.0]], dtype=np.float32), "W")])
    p = tmp_path / "diff.onnx"
    onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 13)]), str(p))
    return p


def _prop(tmp_path, threshold):
    p = tmp_path / f"p{threshold}.vnnlib"
    p.write_text("(declare-const X_0 Real)\n(declare-const X_1 Real)\n(declare-const Y_0 Real)\n"
                 "(assert (>= X_0 0))\n(assert (<= X_0 1))\n(assert (>= X_1 0))\n(assert (<= X_1 1))\n"
                 f"(assert (>= Y_0 {threshold}))\n")
    return p


def test_vnnlib_sat_writes_a_counterexample_that_onnxruntime_confirms(stand_in, tmp_path, capsys):
    res = tmp_path / "out.txt"
    assert main(["vnnlib", str(_diff_model(tmp_path)), str(_prop(tmp_path, 0.5)), "--result", str(res)]) == 1
    lines = res.read_text().splitlines()
    assert lines[0] == "sat" and lines[1].startswith("((X_0 ") and lines[3].startswith(" (Y_0 ")
    vals = {l.strip("() ").split()[0]: float(l.strip("() ").split()[1]) for l in lines[1:]}
    assert 0 <= vals["X_0"] <= 1 and 0 <= vals["X_1"] <= 1 and vals["Y_0"] >= 0.5
    assert np.float32(vals["X_0"]) - np.float32(vals["X_1"]) == np.float32(vals["Y_0"])
    assert capsys.readouterr().out == res.read_text()


def test_vnnlib_unsat_only_from_a_proof(stand_in, tmp_path):
    res = tmp_path / "out.txt"
    assert main(["vnnlib", str(_diff_model(tmp_path)), str(_prop(tmp_path, 1.5)), "--result", str(res)]) == 0
    assert res.read_text() == "unsat\n"


def test_a_counterexample_that_does_not_recheck_is_unknown_not_sat(monkeypatch, tmp_path):
    monkeypatch.setattr(reach, "check", lying_check, raising=False)
    monkeypatch.setattr(reach, "LinearProperty", StandInProperty, raising=False)
    res = tmp_path / "out.txt"
    assert main(["vnnlib", str(_diff_model(tmp_path)), str(_prop(tmp_path, 1.5)), "--result", str(res)]) == 2
    assert res.read_text() == "unknown\n"


def test_pair_and_audit_verdicts(stand_in, run_dir, capsys):
    assert main(["pair", str(run_dir), "--from", "0", "--to", "1"]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[0].split()[:4] == ["reachability", "G_0", "->", "G_1"] and " holds " in out
    assert main(["pair", str(run_dir), "--from", "0", "--to", "3"]) == 1
    out = capsys.readouterr().out
    assert " violated " in out and "outside G_3" in out
    assert main(["audit", str(run_dir)]) == 0
    out = capsys.readouterr().out
    assert out.strip().splitlines()[-1].startswith("summary: 6 checks: 6 hold")


def test_pair_violation_that_does_not_recheck_is_unknown(monkeypatch, run_dir, capsys):
    monkeypatch.setattr(reach, "check", lying_check, raising=False)
    monkeypatch.setattr(reach, "split_by_ratio", stand_in_split_by_ratio, raising=False)
    assert main(["pair", str(run_dir), "--from", "0", "--to", "1"]) == 2
    assert "did not re-check" in capsys.readouterr().out
