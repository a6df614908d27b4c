"""End-to-end: every command through the console script on a run directory built in the test,
and every kind of bad input as one line, exit code 3, no traceback, no code executed."""

import json
import os
import pickle
from pathlib import Path

import pytest

import reach
from verify.cli import main

from tests.verify.conftest import BOXES, tiny_onnx, tiny_property, verify_cli, write_run

# the end-to-end checks run the default domain (deeppoly); set e.g. ["--domain", "zonotope"] to vary
DOMAIN: list[str] = []

_ROOT = Path(__file__).resolve().parents[2]
ACASXU = Path(os.environ.get("ACASXU_DIR") or next(
    (p / "shared/data/acasxu" for p in _ROOT.parents if (p / "shared/data/acasxu").is_dir()),
    _ROOT.parent / "shared/data/acasxu"))
acas = pytest.mark.skipif(not ACASXU.is_dir(), reason=f"ACAS Xu data not found at {ACASXU} (set ACASXU_DIR)")


def bad_input(r, *fragments):
    assert r.returncode == 3, (r.returncode, r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) >= 1 and lines[-1].startswith("verify: error: "), r.stderr
    assert "Traceback" not in r.stderr
    for f in fragments:
        assert f in lines[-1], (f, lines[-1])


# ------------------------------------------------------------------------------ pair and audit
def test_pair_holds_for_neighbouring_partitions(run_dir):
    r = verify_cli("pair", run_dir, "--from", 0, "--to", 1, *DOMAIN)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "holds" in r.stdout.splitlines()[0] and "ratio" in r.stdout


def test_pair_violated_comes_with_a_state_of_G_i_whose_successor_leaves_G_j(run_dir, forward_model):
    r = verify_cli("pair", run_dir, "--from", 0, "--to", 3, "--json", *DOMAIN)
    assert r.returncode == 1, r.stdout + r.stderr
    out = json.loads(r.stdout)
    assert out["verdict"] == "violated"
    s = out["state"]
    assert 0.0 <= s[0] <= 1.0 and 0.0 <= s[1] <= 1.0
    y = forward_model(reach.Box([0.0], [0.0]).lower.new_tensor(s + [3.0, 0.0, 4.0, 1.0]))
    assert not (3.0 <= float(y[0]) <= 4.0 and 0.0 <= float(y[1]) <= 1.0)
    assert out["ratio_verdict"] in ("no_reach", "split", "unknown") and out["ratio"] < 1.0


def test_audit_of_a_reachability_aware_run_holds(run_dir):
    r = verify_cli("audit", run_dir, *DOMAIN)
    assert r.returncode == 0, r.stdout + r.stderr
    lines = r.stdout.strip().splitlines()
    assert lines[0].startswith("(1)") and "holds" in lines[0]
    assert sum(l.startswith("(3)") for l in lines) == 3 and lines[-1].startswith("summary:")


def test_audit_reports_the_violated_conditions_of_a_broken_run(tmp_path, forward_model):
    boxes = [dict(b) for b in BOXES]
    boxes[1] = {"lower": [0.9, 0.0], "upper": [2.0, 1.0]}  # overlaps G_0
    boxes[3] = {"lower": [3.0, 0.0], "upper": [4.0, 0.5]}  # leaves [3, 4] x [0.5, 1] uncovered
    run = write_run(tmp_path / "broken", forward_model, boxes,
                    episodes=[{"goals": [0, 3, 0], "final_state_psi": [0.5, 0.5], "task_goal": [3.5, 0.5]}])
    r = verify_cli("audit", run, "--json", "--max-leaves", 64, *DOMAIN)
    assert r.returncode == 1, r.stdout + r.stderr
    out = json.loads(r.stdout)
    by = {}
    for c in out["checks"]:
        by.setdefault(c["condition"], []).append(c)
    assert by[1][0]["verdict"] == "violated" and by[1][0]["overlaps"] == [[0, 1]]
    assert "no box covers" in by[1][0]["detail"] and by[1][0]["gap"]["lower"][0] == 3.0
    assert by[2][0]["verdict"] == "violated" and by[2][0]["repeats"] == [[0, 2, 0]]
    assert by[4][0]["epsilon"] > 0 and out["exit_code"] == 1
    assert by[3][0]["verdict"] == "violated"  # 0 -> 3


def test_audit_human_output_is_one_aligned_line_per_check(tmp_path, forward_model):
    run = write_run(tmp_path / "r", forward_model, episodes=[{"goals": [2], "task_goal": [3.5, 0.5]}])
    r = verify_cli("audit", run, "--max-epsilon", 0.01)
    assert r.returncode == 1, r.stdout + r.stderr  # epsilon on G_2 w.r.t. the goal exceeds 0.01
    lines = r.stdout.strip().splitlines()
    assert [l[:3] for l in lines[:-1]] == ["(1)", "(2)", "(4)"]
    cols = {l.index(v) for l in lines[:-1] for v in ("holds", "violated") if f" {v} " in l}
    assert len(cols) == 1  # verdicts aligned in one column
    assert "epsilon = " in lines[2] and "> --max-epsilon 0.01" in lines[2]


# ------------------------------------------------------------------------------ bounds
def test_bounds_one_row_per_domain_with_time(run_dir):
    box = json.dumps([[0, 1], [0, 1], [1, 1], [0, 0], [2, 2], [1, 1]])
    r = verify_cli("bounds", run_dir / "forward_model.pt", "--box", box)
    assert r.returncode == 0, r.stderr
    rows = r.stdout.strip().splitlines()[1:]
    assert sorted(row.split()[0] for row in rows) == sorted(reach.DOMAINS)
    assert all(" ms " in row for row in rows)


def test_bounds_json_from_a_box_file_and_chosen_domains(run_dir, tmp_path):
    f = tmp_path / "box.json"
    f.write_text(json.dumps({"lower": [0, 0, 1, 0, 2, 1], "upper": [1, 1, 1, 0, 2, 1]}))
    r = verify_cli("bounds", run_dir / "forward_model.pt", "--box", f, "--domain", "interval", "--domain",
                   "deeppoly", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert [b["domain"] for b in out["bounds"]] == ["interval", "deeppoly"]
    assert all(l <= u for b in out["bounds"] for l, u in zip(b["lower"], b["upper"]))


@acas
def test_bounds_of_an_onnx_network():
    r = verify_cli("bounds", ACASXU / "ACASXU_run2a_1_1_batch_2000.onnx", "--box",
                   json.dumps([[0.6, 0.68], [-0.5, 0.5], [-0.5, 0.5], [0.45, 0.5], [-0.5, -0.45]]), "--domain", "interval")
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines()[1].split()[0] == "interval"


# ------------------------------------------------------------------------------ vnnlib
@acas
@pytest.mark.parametrize("net, prop, expected, code", [
    ("1_1", 1, "unsat", 0),
    ("2_1", 2, "sat", 1),
    pytest.param("1_9", 7, "sat", 1, marks=pytest.mark.slow),  # 40-90 s on 2 busy cores
])
def test_vnnlib_known_acasxu_results(tmp_path, net, prop, expected, code):
    res = tmp_path / "result.txt"
    r = verify_cli("vnnlib", ACASXU / f"ACASXU_run2a_{net}_batch_2000.onnx", ACASXU / f"prop_{prop}.vnnlib",
                   "--timeout", 116, "--result", res, *DOMAIN, timeout=300)
    assert r.returncode == code, r.stdout + r.stderr
    text = res.read_text()
    assert text.splitlines()[0] == expected
    if expected == "sat":
        body = text.split("\n", 1)[1]
        assert body.startswith("((X_0 ") and body.rstrip().endswith(")") and "(Y_4 " in body


@acas
def test_vnnlib_relu_splitting_refutes_with_an_onnxruntime_checked_counterexample(tmp_path):
    res = tmp_path / "result.txt"
    r = verify_cli("vnnlib", ACASXU / "ACASXU_run2a_2_1_batch_2000.onnx", ACASXU / "prop_2.vnnlib",
                   "--timeout", 60, "--split", "relu", "--result", res, "--verbose", timeout=200)
    assert r.returncode == 1 and res.read_text().splitlines()[0] == "sat", r.stdout + r.stderr
    r = verify_cli("vnnlib", ACASXU / "ACASXU_run2a_2_1_batch_2000.onnx", ACASXU / "prop_2.vnnlib",
                   "--split", "relu", "--domain", "interval")
    bad_input(r, "--split relu needs --domain deeppoly")


@acas
def test_vnnlib_dimension_mismatch_is_bad_input(tmp_path):
    p = tmp_path / "p.vnnlib"
    p.write_text("(declare-const X_0 Real)(declare-const Y_0 Real)(assert (<= X_0 1))(assert (>= X_0 0))"
                 "(assert (<= Y_0 0))")
    res = tmp_path / "res.txt"
    r = verify_cli("vnnlib", ACASXU / "ACASXU_run2a_1_1_batch_2000.onnx", p, "--result", res)
    bad_input(r, "p.vnnlib", "1 inputs")
    assert res.read_text().strip() == "error"


def test_vnnlib_malformed_property_names_the_line(tmp_path):
    from tests.verify.conftest import REPO  # noqa: F401
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper
    import numpy as np
    g = helper.make_graph([helper.make_node("MatMul", ["x", "W"], ["y"])], "g",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 1])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 1])],
                          [numpy_helper.from_array(np.ones((1, 1), dtype=np.float32), "W")])
    m = tmp_path / "m.onnx"
    onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 13)]), str(m))
    p = tmp_path / "bad.vnnlib"
    p.write_text("(declare-const X_0 Real)\n(declare-const Y_0 Real)\n(assert (<= X_0 1)\n")
    bad_input(verify_cli("vnnlib", m, p), "bad.vnnlib:3:", "never closed")


# ------------------------------------------------------------------------------ bad input
class _Evil:
    def __reduce__(self):
        import os as _os
        return (_os.system, (f"touch {self.marker}",))


def test_pickle_masquerading_as_a_model_is_refused_without_running_it(run_dir, tmp_path):
    marker = tmp_path / "pwned"
    evil = _Evil()
    evil.marker = marker
    with open(run_dir / "forward_model.pt", "wb") as f:
        pickle.dump({"format": "reach.Network", "x": evil}, f)
    for args in (["pair", run_dir, "--from", 0, "--to", 1], ["audit", run_dir],
                 ["bounds", run_dir / "forward_model.pt", "--box", "[[0,1]]"]):
        r = verify_cli(*args)
        bad_input(r, "forward_model.pt", "refused")
    assert not marker.exists()


@pytest.mark.parametrize("damage, fragments", [
    (lambda d: (d / "partition.json").unlink(), ["partition.json", "no such file"]),
    (lambda d: (d / "partition.json").write_text("{not json"), ["partition.json", "not valid JSON"]),
    (lambda d: (d / "forward_model.pt").write_bytes(b"\x00garbage" * 50), ["forward_model.pt", "refused"]),
    (lambda d: (d / "forward_model.pt").unlink(), ["forward_model.pt", "no such file"]),
    (lambda d: (d / "goal_sequences.json").write_text('{"episodes": [{"goals": [0, 9]}]}'),
     ["goal_sequences.json", "goal 9 is not a partition index"]),
])
def test_missing_or_corrupt_run_files(run_dir, capsys, damage, fragments):
    damage(run_dir)
    assert main(["audit", str(run_dir)]) == 3
    err = capsys.readouterr().err.strip()
    assert err.startswith("verify: error: ") and len(err.splitlines()) == 1
    for f in fragments:
        assert f in err


def _edit_partition(run_dir, fn):
    p = run_dir / "partition.json"
    d = json.loads(p.read_text())
    fn(d)
    p.write_text(json.dumps(d))  # json writes NaN as the literal NaN, which Python reads back


@pytest.mark.parametrize("edit, fragments", [
    (lambda d: d["boxes"][1].__setitem__("lower", [float("nan"), 0.0]), ["box 1 lower[0] = nan is not finite"]),
    (lambda d: d["boxes"][2].__setitem__("upper", [1.5, 1.0]), ["box 2 has inverted bounds in dimension 0"]),
    (lambda d: d.__setitem__("high", [-1.0, 1.0]), ["psi-space bounds inverted"]),
    (lambda d: d.update(dim=3, low=[0, 0, 0], high=[4, 1, 1], names=["x", "y", "z"],
                        boxes=[{"lower": [0, 0, 0], "upper": [4, 1, 1]}]), ["forward_model.pt", "maps 6 -> 2", "9 inputs"]),
])
def test_bad_partitions_and_model_mismatch_in_process(run_dir, capsys, edit, fragments):
    _edit_partition(run_dir, edit)
    assert main(["audit", str(run_dir)]) == 3
    err = capsys.readouterr().err.strip()
    assert err.startswith("verify: error: ") and len(err.splitlines()) == 1
    for f in fragments:
        assert f in err


def test_overlapping_partition_is_bad_input_for_pair(run_dir):
    _edit_partition(run_dir, lambda d: d["boxes"][1].__setitem__("lower", [0.5, 0.0]))
    bad_input(verify_cli("pair", run_dir, "--from", 0, "--to", 1), "partition.json", "boxes 0 and 1 overlap")


@pytest.mark.parametrize("box, fragment", [
    ('{"lower": [0, NaN, 0, 0, 0, 0], "upper": [1, 1, 1, 1, 1, 1]}', "not finite"),
    ("[[1, 0], [0, 1], [0, 1], [0, 1], [0, 1], [0, 1]]", "each lower bound must be <= its upper bound"),
    ("[[0, 1]]", "dimension 1 but the model has 6 inputs"),
    ("missing_box.json", "no such box file"),
    ("[[0, 1]", "not valid JSON"),
])
def test_bad_boxes_for_bounds(run_dir, capsys, box, fragment):
    assert main(["bounds", str(run_dir / "forward_model.pt"), "--box", box]) == 3
    err = capsys.readouterr().err.strip()
    assert err.startswith("verify: error: ") and fragment in err and len(err.splitlines()) == 1


def test_usage_errors_exit_3_and_unknown_domain_lists_the_choices(run_dir):
    r = verify_cli("pair", run_dir, "--from", 0, "--to", 1, "--domain", "nope")
    assert r.returncode == 3 and "unknown domain 'nope'" in r.stderr and "deeppoly" in r.stderr
    r = verify_cli("pair", run_dir, "--from", 0, "--to", 7)
    bad_input(r, "no partition 7")
    bad_input(verify_cli("audit", run_dir / "nowhere"), "nowhere", "no such run directory")


def test_a_bug_exits_4_with_its_traceback_never_1_which_reads_as_violated(monkeypatch, capsys):
    import verify.cli as cli

    def broken(args):
        raise RuntimeError("planted bug")

    parser = cli.build_parser()
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    for action in parser._subparsers._group_actions[0].choices.values():
        action.set_defaults(fn=broken)
    assert main(["bounds", "m.pt", "--box", "[[0, 1]]"]) == cli.EXIT_INTERNAL == 4
    err = capsys.readouterr().err
    assert "Traceback" in err and "RuntimeError: planted bug" in err
    assert err.strip().splitlines()[-1].startswith("verify: internal error (RuntimeError): a bug in verify, not a verdict")


def test_a_reader_that_goes_away_ends_the_command_quietly(run_dir):
    # `verify bounds ... | head`: the reader is gone before the table is printed: exit 141
    # (128 + SIGPIPE), no traceback, no "internal error".
    import subprocess
    import sys

    from tests.verify.conftest import REPO

    box = json.dumps([[0, 1], [0, 1], [1, 1], [0, 0], [2, 2], [1, 1]])
    p = subprocess.Popen([sys.executable, "-m", "verify", "bounds", str(run_dir / "forward_model.pt"), "--box", box],
                         cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()
    err = p.communicate(timeout=120)[1].decode()
    assert p.returncode == 141, err
    assert "Traceback" not in err and "internal error" not in err and "Exception ignored" not in err, err


def test_vnnlib_says_what_left_an_instance_open(tmp_path, capsys):
    pytest.importorskip("onnx")
    m, p = tiny_onnx(tmp_path / "tiny.onnx"), tiny_property(tmp_path / "p.vnnlib", 2.5)  # unsat, DeepPoly: y <= 3
    code = main(["vnnlib", str(m), str(p), "--split", "relu", "--max-leaves", "1"])
    out, err = capsys.readouterr()
    assert code == 2 and out.strip() == "unknown"
    assert "verify: unknown: a search stopped: it reached --max-leaves 1" in err
    assert main(["vnnlib", str(m), str(p), "--split", "relu"]) == 0  # with room, the same search proves it
    assert "stopped" not in capsys.readouterr().err
