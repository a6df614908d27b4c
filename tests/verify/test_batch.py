"""`verify batch`: one process, one row per instance, every row written as it is decided, broken
instances as error rows, hard per-instance limits, and never a file it did not write replaced.

The instances are a tiny generated ReLU network (y = 2 max(x0, x1) on [0, 1]^2, conftest.tiny_onnx)
stored gzipped, with properties around its range: Y_0 >= 2.5 is unsat, Y_0 >= 1.5 sat."""

import csv
import io
import os
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

import reach
from verify.batch import RESULT_HEADER, Progress, read_instances, run_batch
from verify.decide import HARD_GRACE_S, Options, decide_vnnlib
from verify.cli import main

from tests.verify.conftest import tiny_onnx, tiny_property

pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

SLOW = 1.25  # a threshold the stand-in below makes take a minute


@pytest.fixture
def bench(tmp_path) -> Path:
    d = tmp_path / "bench"
    (d / "onnx").mkdir(parents=True)
    (d / "vnnlib").mkdir()
    tiny_onnx(d / "onnx" / "tiny.onnx.gz")  # listed as onnx/tiny.onnx, as VNN-COMP lists its .gz files
    tiny_property(d / "vnnlib" / "unsat.vnnlib", 2.5)
    tiny_property(d / "vnnlib" / "sat.vnnlib.gz", 1.5)
    tiny_property(d / "vnnlib" / "slow.vnnlib", SLOW)
    (d / "vnnlib" / "broken.vnnlib").write_text("(declare-const X_0 Real)\n(assert (<= X_0 1)\n")
    return d


def write_instances(d: Path, lines: list[str], name="instances.csv") -> Path:
    p = d / name
    p.write_text("".join(l + "\n" for l in lines))
    return p


UNSAT = "onnx/tiny.onnx,vnnlib/unsat.vnnlib,30"
SAT = "onnx/tiny.onnx,vnnlib/sat.vnnlib.gz,30"


def rows(path: Path) -> list[list[str]]:
    r = list(csv.reader(io.StringIO(path.read_text())))
    assert r[0] == RESULT_HEADER
    return r[1:]


def test_every_instance_gets_one_row_broken_ones_an_error_row_and_the_batch_goes_on(bench, tmp_path, capsys):
    inst = write_instances(bench, [UNSAT, "onnx/tiny.onnx,vnnlib/broken.vnnlib,30", SAT,
                                   "onnx/missing.onnx,vnnlib/unsat.vnnlib,30", "onnx/tiny.onnx,vnnlib/sat.vnnlib,30"])
    out = tmp_path / "results.csv"
    code = main(["batch", str(inst), "--out", str(out), "--no-progress"])
    assert code == 1  # some instance is sat
    got = rows(out)
    assert [(r[0], r[1], r[2]) for r in got] == [
        ("onnx/tiny.onnx", "vnnlib/unsat.vnnlib", "unsat"), ("onnx/tiny.onnx", "vnnlib/broken.vnnlib", "error"),
        ("onnx/tiny.onnx", "vnnlib/sat.vnnlib.gz", "sat"), ("onnx/missing.onnx", "vnnlib/unsat.vnnlib", "error"),
        ("onnx/tiny.onnx", "vnnlib/sat.vnnlib", "sat")]  # the last: found as sat.vnnlib.gz
    assert "never closed" in got[1][5] and "no such file" in got[3][5]
    assert all(float(r[3]) >= 0 and r[4] == "30" for r in got)
    captured = capsys.readouterr()
    errors = [l for l in captured.err.splitlines() if l.startswith("verify: ")]
    assert len(errors) == 2 and "vnnlib/broken.vnnlib (line 2): error: " in errors[0]
    head, vals = captured.out.splitlines()[:2]
    table = dict(zip(head.split()[:-4], vals.split()))
    assert table == {"instances": "5", "decided": "3", "sat": "2", "unsat": "1", "timeout": "0", "unknown": "0",
                     "error": "2"}


def test_exit_code_is_0_when_every_instance_is_unsat_and_2_when_one_is_undecided(bench, tmp_path):
    assert main(["batch", str(write_instances(bench, [UNSAT])), "--out", str(tmp_path / "a.csv")]) == 0
    inst = write_instances(bench, [UNSAT, "onnx/tiny.onnx,vnnlib/broken.vnnlib,30"], "b.csv")
    assert main(["batch", str(inst), "--out", str(tmp_path / "b.csv")]) == 2


@pytest.fixture
def slow_check(monkeypatch):
    """reach.check taking a minute on the SLOW property (sleeping: the alarm must cut into it)."""
    real = reach.check

    def check(net, box, target, *args, **kwargs):
        if float(target.b[0][0]) == -SLOW:
            time.sleep(60)
        return real(net, box, target, *args, **kwargs)

    monkeypatch.setattr(reach, "check", check)


def test_a_slow_instance_is_a_timeout_row_at_its_limit_and_the_next_one_is_decided(bench, tmp_path, slow_check):
    inst = write_instances(bench, ["onnx/tiny.onnx,vnnlib/slow.vnnlib,4", UNSAT, SAT])
    out = tmp_path / "r.csv"
    t0 = time.perf_counter()
    assert main(["batch", str(inst), "--out", str(out), "--timeout-scale", "0.25"]) == 1
    assert time.perf_counter() - t0 < 30
    slow, unsat, sat = rows(out)
    assert slow[2] == "timeout" and slow[4] == "1" and 1.0 <= float(slow[3]) < 2.0  # 4 s x 0.25, hard
    assert "time limit 1 s reached" in slow[5]
    assert (unsat[2], sat[2]) == ("unsat", "sat")  # no alarm left behind to cut these short


def overrunning_check(monkeypatch, verdict):
    """reach.check answering `verdict` 0.2 s after its own time budget on the SLOW property, as a
    search stopped by its own clock (or a last DeepPoly call that overruns) does."""
    real = reach.check

    def check(net, box, target, *args, timeout=None, **kwargs):
        if float(target.b[0][0]) != -SLOW:
            return real(net, box, target, *args, timeout=timeout, **kwargs)
        time.sleep(timeout + 0.2)
        return SimpleNamespace(verdict=verdict, counterexample=None, stats={"leaves": 7, "stopped": "timeout"})

    monkeypatch.setattr(reach, "check", check)


@pytest.mark.parametrize("answer, late", [("unknown", None), ("holds", "unsat")])
def test_a_search_stopped_by_its_own_clock_is_a_timeout_that_keeps_its_statistics(bench, monkeypatch, answer, late):
    """The alarm fires HARD_GRACE_S after the limit: the search's own return comes first, so the
    timeout row carries how far it got; an answer after the limit is still a timeout."""
    overrunning_check(monkeypatch, answer)
    inst = write_instances(bench, ["onnx/tiny.onnx,vnnlib/slow.vnnlib,1"])
    t0 = time.perf_counter()
    (row,) = run_batch(read_instances(inst), bench, Options(attack_share=0.0))
    assert row.verdict == "timeout" and 1.0 <= row.seconds < 1.0 + HARD_GRACE_S + 0.1
    assert time.perf_counter() - t0 < 1.0 + HARD_GRACE_S + 0.5
    assert row.decision is not None and row.decision.info["leaves"] == 7
    assert row.decision.info.get("late") == late
    d = decide_vnnlib(bench / "onnx" / "tiny.onnx.gz", bench / "vnnlib" / "slow.vnnlib", 1.0, Options(attack_share=0.0))
    assert d.verdict == "timeout" and d.info["leaves"] == 7 and d.info.get("late") == late


def test_each_row_is_on_disk_before_the_next_instance_starts(bench, tmp_path, monkeypatch, capsys):
    out = tmp_path / "r.csv"
    real, seen = reach.check, []

    def check(net, box, target, *args, **kwargs):
        seen.append(len(rows(out)) if out.exists() else 0)
        if len(seen) == 3:
            raise KeyboardInterrupt  # killed during the third instance
        return real(net, box, target, *args, **kwargs)

    monkeypatch.setattr(reach, "check", check)
    inst = write_instances(bench, [UNSAT, SAT, UNSAT.replace("30", "29"), SAT.replace("30", "29")])
    assert main(["batch", str(inst), "--out", str(out), "--attack-share", "0"]) == 130
    assert seen == [0, 1, 2]
    assert [r[2] for r in rows(out)] == ["unsat", "sat"]


def test_a_previous_result_is_resumed_and_only_the_missing_instances_run(bench, tmp_path):
    inst = write_instances(bench, [UNSAT, SAT])
    out = tmp_path / "r.csv"
    out.write_text(",".join(RESULT_HEADER) + "\n" + "onnx/tiny.onnx,vnnlib/unsat.vnnlib,unsat,123.000,30,\n")
    assert main(["batch", str(inst), "--out", str(out)]) == 1
    assert [(r[1], r[2], r[3]) for r in rows(out)][0] == ("vnnlib/unsat.vnnlib", "unsat", "123.000")  # kept as it was
    assert [r[2] for r in rows(out)] == ["unsat", "sat"]


@pytest.mark.parametrize("content, fragment", [
    ("my,own,notes\n", "is not a verify batch result"),
    (",".join(RESULT_HEADER) + "\nonnx/other.onnx,vnnlib/unsat.vnnlib,unsat,1.0,30,\n",
     "not an instance of this batch"),
    (",".join(RESULT_HEADER) + "\nonnx/tiny.onnx,vnnlib/unsat.vnnlib,maybe,1.0,30,\n", "not a result row"),
])
def test_an_existing_file_it_did_not_write_is_refused_unless_force(bench, tmp_path, capsys, content, fragment):
    inst = write_instances(bench, [UNSAT])
    out = tmp_path / "r.csv"
    out.write_text(content)
    assert main(["batch", str(inst), "--out", str(out)]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("verify: error: ") and fragment in err[-1] and "--force" in err[-1]
    assert out.read_text() == content  # untouched
    assert main(["batch", str(inst), "--out", str(out), "--force"]) == 0
    assert [r[2] for r in rows(out)] == ["unsat"]


def test_the_instances_file_is_never_the_output_even_with_force(bench, capsys):
    inst = write_instances(bench, [UNSAT])
    before = inst.read_text()
    assert main(["batch", str(inst), "--out", str(inst), "--force"]) == 3
    assert "--out names the instances file itself" in capsys.readouterr().err and inst.read_text() == before


@pytest.mark.parametrize("lines, fragment", [
    (["onnx/tiny.onnx,vnnlib/unsat.vnnlib"], "instances.csv:1: expected model,property,timeout"),
    ([UNSAT, "onnx/tiny.onnx,vnnlib/unsat.vnnlib,-3"], "instances.csv:2: the timeout must be a number of seconds > 0"),
    (["onnx/tiny.onnx,vnnlib/unsat.vnnlib,nan"], "must be a number of seconds > 0, got 'nan'"),
    ([""], "no instances"),
])
def test_a_bad_instances_file_is_bad_input_before_any_work(bench, tmp_path, capsys, lines, fragment):
    out = tmp_path / "r.csv"
    assert main(["batch", str(write_instances(bench, lines)), "--out", str(out)]) == 3
    assert fragment in capsys.readouterr().err and not out.exists()


def test_progress_line_follows_the_project_convention():
    class Stream(io.StringIO):
        def __init__(self, tty):
            super().__init__()
            self.tty = tty

        def isatty(self):
            return self.tty

    now = [0.0]
    log = Stream(False)
    p = Progress(10, stream=log, clock=lambda: now[0])
    for t in (1.0, 5.0, 10.5, 12.0):
        now[0] = t
        p(3, {"sat": 1, "unsat": 2}, "m / p")
    assert log.getvalue().count("\n") == 1 and "3/10 instances  sat 1  unsat 2" in log.getvalue()
    live = Stream(True)
    p = Progress(10, stream=live, clock=lambda: now[0])
    now[0] += 1.5
    p(4, {})
    p.close()
    assert live.getvalue().startswith("\r") and live.getvalue().endswith("\n") and "ETA" in live.getvalue()


_ROOT = Path(__file__).resolve().parents[2]
RL = Path(os.environ.get("VNNCOMP2022_DIR") or next(
    (p / "shared/data/vnncomp2022" for p in _ROOT.parents if (p / "shared/data/vnncomp2022").is_dir()),
    _ROOT.parent / "shared/data/vnncomp2022")) / "rl_benchmarks"


@pytest.mark.skipif(not (RL / "instances.csv").is_file(), reason=f"rl_benchmarks not found at {RL} (set VNNCOMP2022_DIR)")
def test_published_gzipped_rl_benchmarks_instances_are_decided_as_published(tmp_path):
    """Two instances of VNN-COMP 2022 rl_benchmarks as published (.onnx.gz, .vnnlib.gz under the
    names instances.csv gives without .gz): cartpole case_unsafe_0 is unsat, case_safe_99 sat
    (nnenum's 2022 result, with a counterexample)."""
    inst = tmp_path / "two.csv"
    inst.write_text("onnx/cartpole.onnx,vnnlib/cartpole_case_unsafe_0.vnnlib,30\n"
                    "onnx/cartpole.onnx,vnnlib/cartpole_case_safe_99.vnnlib,30\n")
    out = tmp_path / "r.csv"
    assert main(["batch", str(inst), "--root", str(RL), "--out", str(out)]) == 1
    assert [r[2] for r in rows(out)] == ["unsat", "sat"]


def test_the_search_runs_on_the_threads_asked_for_and_the_process_keeps_its_own(bench, tmp_path, monkeypatch):
    import torch

    real, seen = reach.check, []

    def check(*args, **kwargs):
        seen.append(torch.get_num_threads())
        return real(*args, **kwargs)

    monkeypatch.setattr(reach, "check", check)
    before = torch.get_num_threads()
    inst = write_instances(bench, [UNSAT])
    assert main(["batch", str(inst), "--out", str(tmp_path / "a.csv")]) == 0
    assert main(["batch", str(inst), "--out", str(tmp_path / "b.csv"), "--threads", "2"]) == 0
    assert main(["vnnlib", str(bench / "onnx" / "tiny.onnx.gz"), str(bench / "vnnlib" / "unsat.vnnlib"),
                 "--threads", "3"]) == 0
    assert set(seen[:1]) == {1} and seen[-1] == 3 and 2 in seen
    assert torch.get_num_threads() == before
