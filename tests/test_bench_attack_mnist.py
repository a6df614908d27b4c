"""`benchmarks/attack_mnist.py`: its attack reports a counterexample only when onnxruntime
confirms one, and otherwise the smallest margin it reached."""
import importlib.util
from pathlib import Path

import pytest

from tests.verify.conftest import tiny_onnx, tiny_property
from reach.vnnlib import read_vnnlib
from verify.decide import load_model

pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")
REPO = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("attack_mnist", REPO / "benchmarks" / "attack_mnist.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


def test_the_attack_finds_a_counterexample_and_reports_the_margin_where_there_is_none(tmp_path):
    model = load_model(tiny_onnx(tmp_path / "m.onnx.gz"))  # y = 2 max(x0, x1) on [0, 1]^2
    box, polys = read_vnnlib(tiny_property(tmp_path / "hi.vnnlib", 1.9)).cases[0]  # unsafe: y >= 1.9
    r = bench.attack(model, box, polys, budget=5.0, restarts=8, steps=10)
    assert r["sat"] and r["best_margin"] <= 0 and r["centre_margin"] == pytest.approx(0.9, abs=1e-5)
    box, polys = read_vnnlib(tiny_property(tmp_path / "never.vnnlib", 2.5)).cases[0]  # unsafe: y >= 2.5, unsat
    r = bench.attack(model, box, polys, budget=0.5, restarts=8, steps=10)
    assert not r["sat"] and r["best_margin"] == pytest.approx(0.5, abs=1e-5) and r["rounds"] >= 1


def test_an_unknown_instance_is_named_and_exits_2(capsys):
    assert bench.main(["256x4/no_such_prop"]) == 2
    assert "256x4/no_such_prop" in capsys.readouterr().err
