"""Bad input is exit 3 and one line, never a traceback with exit 1 (which means "violated"):
hostile nesting, booleans for numbers, out-of-range options, malformed replay cases."""
import json
import time

import pytest

import verify.decide
from reach.vnnlib import read_vnnlib
from verify.cli import main
from verify.soundness import _net_to_dict

from tests.verify.test_cli import ACASXU, acas

DEEP = "[" * 100_000 + "]" * 100_000  # far past Python's recursion limit


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("verify: error: "), err
    return lines[0]


def _cases(path, **edit):
    """A replay file of one well-formed case with `edit` applied (None deletes a key)."""
    from reach import Network
    import torch
    net = Network.from_torch(torch.nn.Sequential(torch.nn.Linear(2, 3), torch.nn.ReLU(), torch.nn.Linear(3, 1)))
    case = {"domain": "interval", "violation": 1.0, "found_by": "sampling", "input": [0.5, 0.5], "output_index": 0,
            "eval_dtype": "float64", "network": _net_to_dict(net), "box": {"lower": [0.0, 0.0], "upper": [1.0, 1.0]}}
    for k, v in edit.items():
        if v is None:
            del case[k]
        else:
            case[k] = v
    path.write_text(json.dumps({"format": "verify.soundness", "version": 1, "cases": [case]}))
    return path


@pytest.mark.parametrize("where", ["partition", "box", "replay"])
def test_deeply_nested_json_is_bad_input_not_a_recursion_error(run_dir, tmp_path, capsys, where):
    deep = tmp_path / "deep.json"
    deep.write_text(DEEP)
    argv = {"partition": ["audit", str(run_dir)],
            "box": ["bounds", str(run_dir / "forward_model.pt"), "--box", str(deep)],
            "replay": ["soundness", "--replay", str(deep)]}[where]
    if where == "partition":
        (run_dir / "partition.json").write_text(DEEP)
    assert main(argv) == 3
    assert "nested too deeply" in _one_error_line(capsys)


@pytest.mark.parametrize("box", ['[[true, 1], [0, 1], [0, 1], [0, 1], [0, 1], [0, 1]]',
                                 '{"lower": [0, 0, 0, 0, 0, false], "upper": [1, 1, 1, 1, 1, 1]}'])
def test_a_boolean_is_not_read_as_a_number_in_a_box(run_dir, capsys, box):
    assert main(["bounds", str(run_dir / "forward_model.pt"), "--box", box]) == 3
    assert "is a boolean, expected a number" in _one_error_line(capsys)


@pytest.mark.parametrize("argv, fragment", [
    (["pair", "RUN", "--from", "0", "--to", "1", "--max-leaves", "0"], "--max-leaves: expected a whole number >= 1"),
    (["audit", "RUN", "--max-leaves", "-5"], "--max-leaves: expected a whole number >= 1, got '-5'"),
    (["pair", "RUN", "--from", "0", "--to", "1", "--tau1", "nan"], "--tau1: expected a ratio in [0, 1], got 'nan'"),
    (["audit", "RUN", "--tau2", "1.5"], "--tau2: expected a ratio in [0, 1]"),
    (["audit", "RUN", "--max-epsilon", "nan"], "--max-epsilon: expected a finite number >= 0, got 'nan'"),
    (["soundness", "--examples", "-3"], "--examples: expected a whole number >= 1, got '-3'"),
    (["vnnlib", "M", "P", "--attack-share", "inf"], "--attack-share: expected a share of the time in [0, 1]"),
    (["vnnlib", "M", "P", "--split", "middle"], "--split: unknown split 'middle'; choose one of"),
    (["vnnlib", "M", "P", "--refine-hidden", "-1"], "--refine-hidden: expected a whole number >= 0, got '-1'"),
    (["batch", "I.csv", "--refine-hidden", "x"], "--refine-hidden: expected a whole number, got 'x'"),
    (["vnnlib", "M", "P", "--refine-leaves", "-1"], "--refine-leaves: expected a whole number >= 0, got '-1'"),
    (["vnnlib", "M", "P", "--frontier-mb", "0"], "--frontier-mb: expected a whole number >= 1, got '0'"),
    (["vnnlib", "M", "P", "--workers", "0"], "--workers: expected a whole number >= 1, got '0'"),
    (["batch", "I.csv", "--frontier-mb", "1.5"], "--frontier-mb: expected a whole number"),
    (["batch", "I.csv", "--timeout-scale", "0"], "--timeout-scale: expected a finite factor > 0, got '0'"),
    (["batch", "I.csv", "--timeout-scale", "inf"], "--timeout-scale: expected a finite factor > 0, got 'inf'"),
])
def test_out_of_range_options_are_usage_errors(run_dir, capsys, argv, fragment):
    argv = [str(run_dir) if a == "RUN" else a for a in argv]
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 3  # verify's usage errors are bad input (2 means "unknown" here)
    err = capsys.readouterr().err
    assert fragment in err and "Traceback" not in err


@pytest.mark.parametrize("edit, fragment", [
    ({"domain": None}, "case 0 has no 'domain'"),
    ({"domain": ["interval"]}, 'domain ["interval"] is not a domain name'),
    ({"input": [0.5]}, "the input has 1 values but the network has 2 inputs"),
    ({"input": [0.5, True]}, "input[1] is a boolean"),
    ({"box": {"lower": [0.0], "upper": [1.0]}}, "the box has shape (1,) but the network has 2 inputs"),
    ({"network": {"weights": [], "biases": [[0.0]], "relu": [False]}}, "differ in length"),
    ({"input": [2.0, 0.5]}, "the saved input lies outside the saved box"),
])
def test_malformed_replay_cases_are_bad_input_not_violations(tmp_path, capsys, edit, fragment):
    assert main(["soundness", "--replay", str(_cases(tmp_path / "c.json", **edit))]) == 3
    assert fragment in _one_error_line(capsys)


def test_a_well_formed_replay_case_still_replays(tmp_path, capsys):
    assert main(["soundness", "--replay", str(_cases(tmp_path / "c.json"))]) == 0
    assert "not reproduced" in capsys.readouterr().out


@acas
def test_vnnlib_timeout_covers_loading(tmp_path, monkeypatch, capsys):
    def slow_read(path):  # a property that takes long to load (as 100k asserts did: 46 s)
        time.sleep(30)
        return read_vnnlib(path)

    monkeypatch.setattr(verify.decide, "read_vnnlib", slow_read)
    result = tmp_path / "result.txt"
    t0 = time.perf_counter()
    code = main(["vnnlib", str(ACASXU / "ACASXU_run2a_1_1_batch_2000.onnx"), str(ACASXU / "prop_1.vnnlib"),
                 "--timeout", "0.5", "--result", str(result)])
    assert time.perf_counter() - t0 < 10
    assert code == 2 and result.read_text() == "timeout\n"
    assert capsys.readouterr().out == "timeout\n"
