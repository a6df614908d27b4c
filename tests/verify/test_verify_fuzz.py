"""Fuzzing verify's readers: whatever corruption of an ONNX model, a VNN-LIB property, a run
directory's files, a box or a replay file, `verify` exits 0..3 with at most a one-line error,
never a traceback, and never changes the file it read (tests/fuzz.py: the corruptions).

Run in-process (main(argv)): a subprocess per example would spend seconds importing torch.
HYPOTHESIS_PROFILE=long python -m pytest tests/verify/test_verify_fuzz.py: ten times the examples."""

import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from tests.fuzz import byte_corruptions, fuzz_settings, json_corruptions, reader_survives, torch_tree_corruptions
from tests.verify.conftest import verify_cli, write_run
from tests.verify.test_bad_input import _cases
from verify.cli import main

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

PROPERTY = """; y_0 >= 10 is unreachable from [0, 1]^2 (|y_0| <= 2.1 there)
(declare-const X_0 Real)
(declare-const X_1 Real)
(declare-const Y_0 Real)
(assert (<= X_0 1.0))
(assert (>= X_0 0.0))
(assert (and (<= X_1 1.0) (>= X_1 0.0)))
(assert (or (>= Y_0 10.0) (<= Y_0 -10.0)))
"""


def _onnx_bytes() -> bytes:
    """A 2-3-1 ReLU network as ONNX: MatMul, Add, Relu, Gemm (the ops the readers fold)."""
    rng = np.random.default_rng(0)
    inits = {"W1": rng.uniform(-0.5, 0.5, (2, 3)), "b1": rng.uniform(-0.1, 0.1, 3),
             "W2": rng.uniform(-0.5, 0.5, (3, 1)), "b2": rng.uniform(-0.1, 0.1, 1)}
    nodes = [helper.make_node("MatMul", ["x", "W1"], ["h0"], name="fc1"),
             helper.make_node("Add", ["h0", "b1"], ["h1"], name="bias1"),
             helper.make_node("Relu", ["h1"], ["h2"], name="relu1"),
             helper.make_node("Gemm", ["h2", "W2", "b2"], ["y"], name="fc2")]
    g = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 2])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 1])],
                          [numpy_helper.from_array(v.astype(np.float32), k) for k, v in inits.items()])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 13)])
    m.ir_version = 8
    return m.SerializeToString()


ONNX = _onnx_bytes()


@pytest.fixture(scope="module")
def pristine_run(tmp_path_factory):
    from tests.verify.conftest import train_forward_model
    return write_run(tmp_path_factory.mktemp("fuzz") / "run", train_forward_model(steps=100))


def _in_tmp(files: dict[str, bytes], like: Path | None = None):
    """A fresh temporary directory (a copy of `like` if given) with `files` written into it."""
    d = Path(tempfile.mkdtemp(prefix="fuzz-"))
    if like is not None:
        shutil.copytree(like, d, dirs_exist_ok=True)
    for name, data in files.items():
        (d / name).write_bytes(data)
    return d


def _inputs(d: Path) -> dict[Path, bytes]:
    return {p: p.read_bytes() for p in d.iterdir() if p.is_file()}


def _verify(argv, d, allowed=(0, 1, 2, 3)):
    try:
        return reader_survives(main, argv, _inputs(d), allowed)
    finally:
        shutil.rmtree(d, ignore_errors=True)


# ------------------------------------------------------------------------------------ ONNX
@fuzz_settings(40)
@given(byte_corruptions(ONNX))
def test_a_corrupt_onnx_model_is_bad_input_or_a_network_never_a_crash(data):
    d = _in_tmp({"m.onnx": data})
    # the corruption may leave a valid, different network: bounds are then computed (exit 0)
    _verify(["bounds", str(d / "m.onnx"), "--box", "[[0, 1], [0, 1]]", "--domain", "interval"], d, allowed=(0, 3))


@fuzz_settings(15)
@given(byte_corruptions(ONNX))
def test_vnnlib_on_a_corrupt_onnx_model_never_crashes(data):
    d = _in_tmp({"m.onnx": data, "p.vnnlib": PROPERTY.encode()})
    _verify(["vnnlib", str(d / "m.onnx"), str(d / "p.vnnlib"), "--timeout", "5", "--result", str(d / "out.txt")], d)


# ------------------------------------------------------------------------------------ VNN-LIB
def _vnnlib_corruptions():
    """Byte damage, or one token replaced (a literal parsers choke on, a paren, a deep nest)."""
    tokens = PROPERTY.replace("(", " ( ").replace(")", " ) ").split()
    subs = ["1e400", "-1e400", "1e308", "-0", "NaN", "inf", "nan", "(", ")", "", "X_9", "Y_0", "X_0", "and", "or",
            "(and " * 3000, "(" * 100_000, "\x00", "é", "1e-400", "+", "*"]

    def swap(i_s):
        i, s = i_s
        out = list(tokens)
        out[i % len(out)] = s
        return " ".join(out).encode()

    return st.one_of(byte_corruptions(PROPERTY.encode()),
                     st.tuples(st.integers(0, len(tokens) - 1), st.sampled_from(subs)).map(swap))


@fuzz_settings(40)
@given(_vnnlib_corruptions())
def test_a_corrupt_vnnlib_property_is_bad_input_or_decided_never_a_crash(data):
    d = _in_tmp({"m.onnx": ONNX, "p.vnnlib": data})
    _verify(["vnnlib", str(d / "m.onnx"), str(d / "p.vnnlib"), "--timeout", "5"], d)


# ------------------------------------------------------------------------------------ run directories
RUN_JSON = ["partition.json", "goal_sequences.json", "config.json"]


@fuzz_settings(60)
@given(data=st.data(), name=st.sampled_from(RUN_JSON))
def test_a_corrupt_run_json_file_is_bad_input_or_audited_never_a_crash(pristine_run, data, name):
    bad = data.draw(json_corruptions((pristine_run / name).read_text()), label=name)
    d = _in_tmp({name: bad}, like=pristine_run)
    _verify(["audit", str(d), "--domain", "interval", "--max-leaves", "16", "--timeout", "5"], d)


def _model_payload(run: Path) -> dict:
    return torch.load(run / "forward_model.pt", weights_only=True)


@fuzz_settings(40)
@given(data=st.data())
def test_a_corrupt_forward_model_is_bad_input_or_audited_never_a_crash(pristine_run, data):
    raw = (pristine_run / "forward_model.pt").read_bytes()
    bad = data.draw(st.one_of(byte_corruptions(raw), torch_tree_corruptions(_model_payload(pristine_run))))
    d = _in_tmp({"forward_model.pt": bad}, like=pristine_run)
    _verify(["audit", str(d), "--domain", "interval", "--max-leaves", "16", "--timeout", "5"], d)


BOX = json.dumps({"lower": [0.0, 0.0, 0.0, 0.0, 1.0, 1.0], "upper": [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]})


@fuzz_settings(30)
@given(data=st.data())
def test_a_corrupt_box_file_is_bad_input_or_bounded_never_a_crash(pristine_run, data):
    bad = data.draw(json_corruptions(BOX))
    d = _in_tmp({"box.json": bad, "forward_model.pt": (pristine_run / "forward_model.pt").read_bytes()})
    _verify(["bounds", str(d / "forward_model.pt"), "--box", str(d / "box.json"), "--domain", "interval"], d,
            allowed=(0, 3))


# ------------------------------------------------------------------------------------ replay files
def _replay_text() -> str:
    d = Path(tempfile.mkdtemp(prefix="fuzz-"))
    try:
        return _cases(d / "c.json").read_text()
    finally:
        shutil.rmtree(d)


REPLAY = _replay_text()


@fuzz_settings(40)
@given(json_corruptions(REPLAY))
def test_a_corrupt_replay_file_is_bad_input_or_replayed_never_a_violation(data):
    d = _in_tmp({"cases.json": data})
    # 1 would say a domain is unsound: on a corrupted case that is bad input taken as a verdict
    _verify(["soundness", "--replay", str(d / "cases.json")], d, allowed=(0, 3))


# ------------------------------------------------------------------------------------ one real process
def test_a_corrupt_partition_through_the_console_script_is_one_line_exit_3(pristine_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(pristine_run, run)
    (run / "partition.json").write_text('{"dim": 2, "low": [0, 0], "high": [4, 1], "boxes": [{"lower": [0, "0"]')
    before = _inputs(run)
    r = verify_cli("audit", run)
    assert r.returncode == 3 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith(f"verify: error: {run / 'partition.json'}: ")
    assert _inputs(run) == before


# ------------------------------------------------------------------------------------ what fuzzing found
def _onnx_with(edit) -> bytes:
    m = onnx.load_from_string(ONNX)
    edit(m)
    return m.SerializeToString()


def _undefined_type(m):
    m.graph.initializer[0].data_type = 0


def _short_data(m):
    m.graph.initializer[1].raw_data = m.graph.initializer[1].raw_data[:8]  # 2 floats for dims (3,)


@pytest.mark.parametrize("edit, fragment", [
    (lambda m: setattr(m.graph.input[0].type.tensor_type, "elem_type", TensorProto.INT8), "element type INT8"),
    (_undefined_type, "initializer 'W1' is not a readable tensor"),
    (_short_data, "initializer 'b1' is not a readable tensor"),
])
@pytest.mark.parametrize("command", ["bounds", "vnnlib"])
def test_an_onnx_file_with_a_corrupt_type_or_tensor_is_one_line_exit_3(tmp_path, capsys, edit, fragment, command):
    """Found by the fuzz test: onnxruntime's InvalidGraph (an int8 input) and numpy's TypeError /
    ValueError (an undefined element type, raw data shorter than the dims) escaped as tracebacks."""
    m, p = tmp_path / "m.onnx", tmp_path / "p.vnnlib"
    m.write_bytes(_onnx_with(edit))
    p.write_text(PROPERTY)
    argv = {"bounds": ["bounds", str(m), "--box", "[[0, 1], [0, 1]]"], "vnnlib": ["vnnlib", str(m), str(p)]}[command]
    assert main(argv) == 3
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.startswith(f"verify: error: {m}: ") and fragment in err, err


def test_a_forward_model_with_its_first_byte_flipped_is_one_line_exit_3(pristine_run, tmp_path, capsys):
    """Found by the fuzz test: torch's weights_only reader raised IndexError (pop from empty list)."""
    run = tmp_path / "run"
    shutil.copytree(pristine_run, run)
    b = bytearray((run / "forward_model.pt").read_bytes())
    b[0] ^= 1
    (run / "forward_model.pt").write_bytes(bytes(b))
    assert main(["audit", str(run)]) == 3
    err = capsys.readouterr().err
    assert err.startswith(f"verify: error: {run / 'forward_model.pt'}: not a readable torch file") and \
        len(err.strip().splitlines()) == 1, err
