"""The run directory's safety: one writer at a time, `--out` never writes into someone's files,
`--resume` never silently becomes another run (docs/star.md, "Files when a run is killed or
two writers collide")."""
import json
import multiprocessing as mp
import os
import shutil
import signal
import socket
import subprocess
import time

import pytest
import torch

from star.cli import _terminated, main
from star.config import Config
from star.run import LOCK, RunDir, RunLockedError
from star.train import Trainer

TINY = {"controller.hidden": (32, 32), "tutor.hidden": (32, 32), "controller.batch_size": 64,
        "tutor.batch_size": 32, "run.eval_every": 500, "run.eval_episodes": 1, "run.start_steps": 300,
        "run.checkpoint_every": 500, "forward_model.min_pair_steps": 2, "forward_model.stability_window": 2,
        "forward_model.stability_sigma": 1e9}
FORK = mp.get_context("fork")  # the children inherit the imports: no second torch start-up


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def _dead_pid() -> int:
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A finished 500-step PointMaze run (one episode: an evaluation and a checkpoint at its end)."""
    out = tmp_path_factory.mktemp("finished") / "run"
    cfg = Config.for_env("PointMaze-v0", "star").override({**TINY, "run.steps": 500})
    Trainer(cfg, out, progress=False, tensorboard=False).learn()
    return out


@pytest.fixture
def run_copy(finished_run, tmp_path):
    dst = tmp_path / "run"
    shutil.copytree(finished_run, dst)
    return dst


# ------------------------------------------------------------------------------------ one writer
def _contend(out, barrier, results):
    barrier.wait()
    try:
        with RunDir(out).lock():
            results.put(("proceeded", os.getpid()))
            time.sleep(0.5)  # hold it while the other one tries
    except RunLockedError as e:
        results.put(("refused", str(e)))


def test_of_two_writers_started_together_exactly_one_proceeds(tmp_path):
    out = tmp_path / "run"
    barrier, results = FORK.Barrier(2), FORK.Queue()
    procs = [FORK.Process(target=_contend, args=(out, barrier, results)) for _ in range(2)]
    for p in procs:
        p.start()
    got = sorted(results.get(timeout=20) for _ in procs)
    for p in procs:
        p.join(10)
    assert [g[0] for g in got] == ["proceeded", "refused"], got
    winner, message = got[0][1], got[1][1]
    assert f"pid {winner} on {socket.gethostname()} since " in message
    assert not (out / LOCK).exists()  # released when the winner left its block


def test_a_second_star_train_is_refused_naming_the_holder(tmp_path, capsys):
    out = tmp_path / "run"
    with RunDir(out).lock():  # another writer (locks are per open file: this process counts as one)
        assert main(["train", "--env", "PointMaze-v0", "--out", str(out), "--no-progress"]) == 3
        line = _one_line(capsys.readouterr().err)
        assert "another process writes this run" in line and f"pid {os.getpid()}" in line
        assert main(["demo", "--out", str(out)]) == 3
        assert "another process writes this run" in _one_line(capsys.readouterr().err)
    assert sorted(p.name for p in out.iterdir()) == []  # the refused ones wrote nothing


def test_a_lock_left_by_a_dead_process_is_reported_and_taken_over(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    dead = _dead_pid()
    (out / LOCK).write_text(json.dumps({"pid": dead, "host": socket.gethostname(), "started": "2024-01-01T00:00:00"}))
    with RunDir(out).lock():
        assert json.loads((out / LOCK).read_text())["pid"] == os.getpid()
    line = _one_line(capsys.readouterr().err)
    assert "stale lock" in line and f"pid {dead}" in line
    assert RunDir(out).kind() == "empty"


def test_a_lock_of_a_live_process_or_another_host_is_not_taken_over(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    lock = out / LOCK
    lock.write_text(json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "started": "x"}))
    with pytest.raises(RunLockedError, match="another process writes this run"):
        with RunDir(out).lock():
            pass
    lock.write_text(json.dumps({"pid": _dead_pid(), "host": "elsewhere.example", "started": "x"}))
    with pytest.raises(RunLockedError, match="another host.*remove"):
        with RunDir(out).lock():
            pass
    assert lock.exists()  # neither was touched


@pytest.mark.parametrize("exc", [RuntimeError, KeyboardInterrupt])
def test_the_lock_is_released_on_errors_and_interrupts(tmp_path, exc):
    run = RunDir(tmp_path / "run")
    with pytest.raises(exc):
        with run.lock():
            with run.lock():  # re-entrant on the same RunDir (the CLI holds it, Trainer.learn takes it again)
                raise exc()
    assert not (run / LOCK).exists()


def _hold_until_killed(out, ready):
    signal.signal(signal.SIGTERM, _terminated)  # what star's main installs
    try:
        with RunDir(out).lock():
            ready.set()
            time.sleep(20)
    except KeyboardInterrupt:
        os._exit(130)
    os._exit(0)


def test_the_lock_is_released_on_sigterm(tmp_path):
    out = tmp_path / "run"
    ready = FORK.Event()
    p = FORK.Process(target=_hold_until_killed, args=(out, ready))
    p.start()
    assert ready.wait(20)
    assert (out / LOCK).exists()
    os.kill(p.pid, signal.SIGTERM)
    p.join(10)
    assert p.exitcode == 130 and not (out / LOCK).exists()


# ------------------------------------------------------------------------------------ --out
def test_out_is_refused_on_someone_elses_files_and_on_a_file(tmp_path, capsys):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("my thesis")
    (mine / "config.json").write_text('{"lr": 1}')  # a config.json, but not one star wrote
    assert main(["train", "--env", "PointMaze-v0", "--out", str(mine)]) == 3
    assert "not a star run" in _one_line(capsys.readouterr().err)
    assert sorted(p.name for p in mine.iterdir()) == ["config.json", "notes.txt"]  # not even a lock
    assert (mine / "config.json").read_text() == '{"lr": 1}'
    f = tmp_path / "a_file"
    f.write_text("data")
    assert main(["train", "--env", "PointMaze-v0", "--out", str(f)]) == 3
    assert "is a file" in _one_line(capsys.readouterr().err) and f.read_text() == "data"


def test_out_on_a_run_of_ours_points_to_resume(run_copy, capsys):
    before = {p.name: p.read_bytes() for p in run_copy.iterdir() if p.is_file()}
    assert main(["train", "--env", "PointMaze-v0", "--out", str(run_copy)]) == 3
    line = _one_line(capsys.readouterr().err)
    assert "finished run (500 steps)" in line and f"--resume {run_copy}" in line
    cfg = json.loads((run_copy / "config.json").read_text())
    cfg["config"]["run"]["steps"] = 2000  # the same run, budgeted longer: unfinished
    (run_copy / "config.json").write_text(json.dumps(cfg))
    before["config.json"] = (run_copy / "config.json").read_bytes()
    assert main(["train", "--env", "PointMaze-v0", "--out", str(run_copy)]) == 3
    line = _one_line(capsys.readouterr().err)
    assert "unfinished run (step 500 of 2000)" in line and f"--resume {run_copy}" in line
    assert {p.name: p.read_bytes() for p in run_copy.iterdir() if p.is_file()} == before


def test_an_empty_directory_or_one_with_only_a_stale_lock_is_a_place_to_start(tmp_path):
    d = tmp_path / "d"
    assert RunDir(d).kind() == "absent"
    d.mkdir()
    assert RunDir(d).kind() == "empty"
    (d / LOCK).write_text("{}")
    assert RunDir(d).kind() == "empty"


# ------------------------------------------------------------------------------------ --resume
def test_resume_of_a_finished_run_to_fewer_steps_writes_nothing(run_copy, capsys):
    before = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in run_copy.iterdir() if p.is_file()}
    assert main(["train", "--resume", str(run_copy), "--steps", "300", "--no-progress"]) == 2
    assert "already at step 500" in _one_line(capsys.readouterr().err)
    assert main(["train", "--resume", str(run_copy), "--no-progress"]) == 0  # at its budget: nothing to do
    assert "already at step 500" in _one_line(capsys.readouterr().err)
    assert {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in run_copy.iterdir() if p.is_file()} == before


@pytest.mark.parametrize("flags, fragment", [
    (["--seed", "3"], "--seed 3 differs from the run's 0"),
    (["--env", "PointFall-v0"], "--env PointFall-v0 differs from the run's 'PointMaze-v0'"),
    (["--algo", "gara"], "--algo gara differs"),
    (["--domain", "interval"], "--domain interval differs"),
    (["--set", "commander.lr=0.5"], "commander.lr cannot change on --resume"),
    (["--config", "x.json"], "--config x.json is not applied"),
])
def test_resume_refuses_flags_that_would_make_it_another_run(run_copy, capsys, flags, fragment):
    config = (run_copy / "config.json").read_bytes()
    assert main(["train", "--resume", str(run_copy), "--steps", "1000", *flags]) == 2
    assert fragment in _one_line(capsys.readouterr().err)
    assert (run_copy / "config.json").read_bytes() == config


def _edit_checkpoint(run, fn):
    p = run / "checkpoint.pt"
    s = torch.load(p, weights_only=True)
    fn(s)
    torch.save(s, p)


@pytest.mark.parametrize("edit, fragment", [
    (lambda s: s.pop("torch_rng"), "missing torch_rng"),
    (lambda s: s.update(env_id="AntMaze-v0"), "a checkpoint of AntMaze-v0 / star"),
    (lambda s: (s.pop("env_id"), s["agent"].pop(next(iter(s["agent"])))), "does not fit the agent"),
])
def test_resume_of_a_checkpoint_that_is_not_this_runs_is_one_line_exit_3(run_copy, capsys, edit, fragment):
    _edit_checkpoint(run_copy, edit)
    assert main(["train", "--resume", str(run_copy), "--steps", "1000", "--no-progress"]) == 3
    assert fragment in _one_line(capsys.readouterr().err)
    assert not (run_copy / LOCK).exists()
