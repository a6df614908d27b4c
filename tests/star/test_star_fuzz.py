"""Fuzzing star's readers: whatever corruption of a config file (`star train --config`) or of a
run's config.json and checkpoint.pt (`star eval RUN`, `star train --resume RUN`), star exits
0, 2 or 3 with a one-line error, never a traceback, and never changes the file it read
(tests/fuzz.py: the corruptions). A file that survives corruption as a valid one is accepted;
training itself is stubbed out (it would write the run): reaching it counts as accepted.

HYPOTHESIS_PROFILE=long python -m pytest tests/star/test_star_fuzz.py: ten times the examples."""

import json
import shutil
import tempfile
from pathlib import Path
from unittest import mock

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from star.cli import main
from star.config import Config
from star.train import Trainer
from tests.fuzz import byte_corruptions, fuzz_settings, json_corruptions, reader_survives, torch_tree_corruptions
from tests.star.test_run_dir_safety import finished_run  # noqa: F401  (a module fixture: one tiny trained run)

ACCEPTED = 99  # the exit code we report when the corrupted input was read as valid and training would start


class _WouldTrain(Exception):
    pass


def _refuse(*args, **kwargs):
    raise _WouldTrain()


def _star(argv, files: dict[Path, bytes], allowed):
    """star's main(argv) with training stubbed; the checks of tests/fuzz.py."""
    def run(argv):
        try:
            return main(argv)
        except _WouldTrain:
            return ACCEPTED

    with mock.patch.object(Trainer, "learn", _refuse):
        return reader_survives(run, argv, files, allowed)


def _copy(run: Path, edits: dict[str, bytes]) -> Path:
    d = Path(tempfile.mkdtemp(prefix="fuzz-")) / "run"
    shutil.copytree(run, d)
    for name, data in edits.items():
        (d / name).write_bytes(data)
    return d


def _files(d: Path) -> dict[Path, bytes]:
    return {p: p.read_bytes() for p in d.rglob("*") if p.is_file()}


# ------------------------------------------------------------------------------------ --config
CONFIG = json.dumps(Config.for_env("PointMaze-v0", "star").to_dict())
TOML = '[commander]\nepsilon_schedule = "linear"\nepsilon_min = 0.0\n[refine]\nsplit = "sb"\n[run]\nsteps = 1000\n'


@fuzz_settings(40)
@given(st.one_of(json_corruptions(CONFIG).map(lambda b: ("c.json", b)),
                 byte_corruptions(TOML.encode()).map(lambda b: ("c.toml", b))))
def test_a_corrupt_config_file_is_refused_with_exit_2_or_3_or_accepted(name_data):
    name, data = name_data
    d = Path(tempfile.mkdtemp(prefix="fuzz-"))
    try:
        (d / name).write_bytes(data)
        with mock.patch.object(Trainer, "__init__", _refuse):  # nothing built: the config alone is read
            _star(["train", "--env", "PointMaze-v0", "--config", str(d / name), "--out", str(d / "run"),
                   "--no-progress"], {d / name: data}, allowed=(2, 3, ACCEPTED))
    finally:
        shutil.rmtree(d, ignore_errors=True)


# ------------------------------------------------------------------------------------ a run's files
def _checkpoint(run: Path):
    return torch.load(run / "checkpoint.pt", weights_only=True)


def _run_corruptions(run: Path):
    ck = (run / "checkpoint.pt").read_bytes()
    top = {k: v for k, v in _checkpoint(run).items()}
    return st.one_of(
        json_corruptions((run / "config.json").read_text()).map(lambda b: {"config.json": b}),
        byte_corruptions(ck).map(lambda b: {"checkpoint.pt": b}),
        torch_tree_corruptions(top).map(lambda b: {"checkpoint.pt": b}),
    )


@fuzz_settings(30)
@given(data=st.data())
def test_a_corrupt_run_is_refused_with_exit_3_by_resume_or_resumed(finished_run, data):  # noqa: F811
    d = _copy(finished_run, data.draw(_run_corruptions(finished_run)))
    try:
        # the run is finished at 500 steps: a checkpoint read as valid says so (exit 0), or, if the
        # corruption moved its step back, training would start (stubbed)
        _star(["train", "--resume", str(d), "--steps", "500", "--no-progress"], _files(d), allowed=(0, 2, 3, ACCEPTED))
    finally:
        shutil.rmtree(d.parent, ignore_errors=True)


@fuzz_settings(20)
@given(data=st.data())
def test_a_corrupt_run_is_refused_with_exit_3_by_eval_or_evaluated(finished_run, data):  # noqa: F811
    d = _copy(finished_run, data.draw(_run_corruptions(finished_run)))
    try:
        _star(["eval", str(d), "--episodes", "1"], _files(d), allowed=(0, 3))
    finally:
        shutil.rmtree(d.parent, ignore_errors=True)


# ------------------------------------------------------------------------------------ what fuzzing found
def _edit_checkpoint(fn):
    def edit(run: Path):
        s = _checkpoint(run)
        fn(s)
        torch.save(s, run / "checkpoint.pt")
    return edit


def _edit_config(fn):
    def edit(run: Path):
        d = json.loads((run / "config.json").read_text())
        fn(d)
        (run / "config.json").write_text(json.dumps(d))
    return edit


FOUND = [  # each escaped `star eval` (and the first three `star train --resume`) as a traceback
    (_edit_checkpoint(lambda s: s.update(step="x")), "checkpoint.pt: step is 'x', expected a whole number"),
    (_edit_checkpoint(lambda s: s.update(step=None)), "checkpoint.pt: step is 'None'"),
    (_edit_checkpoint(lambda s: s.update(agent="x")), "checkpoint.pt: the agent's state is a str"),
    (_edit_checkpoint(lambda s: s.pop("agent")), "checkpoint.pt: not a complete checkpoint (missing agent)"),
    (_edit_checkpoint(lambda s: s.update(agent={})), "checkpoint.pt: does not fit the agent of"),
    # the long profile's find: loaded unchecked, evaluation then failed on total_steps += 1
    (_edit_checkpoint(lambda s: s["agent"].update(total_steps="x")),
     "checkpoint.pt: agent.total_steps is a string, expected a number"),
    (_edit_config(lambda d: d["config"]["controller"].update(hidden=[16, 16])), "checkpoint.pt: does not fit the agent"),
    (_edit_config(lambda d: d["config"]["run"].update(env_id="AntMaze-v0")), "a checkpoint of PointMaze-v0 / star"),
    (_edit_config(lambda d: d.update(config=[1])), "config.json: unreadable config (expected an object"),
]


@pytest.mark.parametrize("edit, fragment", FOUND)
def test_star_eval_of_a_corrupt_run_is_one_line_exit_3(finished_run, tmp_path, capsys, edit, fragment):  # noqa: F811
    run = tmp_path / "run"
    shutil.copytree(finished_run, run)
    edit(run)
    assert main(["eval", str(run), "--episodes", "1"]) == 3
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1 and fragment in err, err


@pytest.mark.parametrize("edit, fragment", FOUND[:3])
def test_star_resume_of_a_corrupt_checkpoint_is_one_line_exit_3(finished_run, tmp_path, capsys, edit, fragment):  # noqa: F811
    run = tmp_path / "run"
    shutil.copytree(finished_run, run)
    edit(run)
    assert main(["train", "--resume", str(run), "--steps", "500", "--no-progress"]) == 3
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1 and fragment in err, err


@pytest.mark.parametrize("episodes", ["0", "-3"])
def test_star_eval_of_no_episodes_is_a_usage_error(finished_run, capsys, episodes):  # noqa: F811
    assert main(["eval", str(finished_run), "--episodes", episodes]) == 2  # was: success NaN, a numpy warning
    assert f"--episodes: expected a whole number >= 1, got {episodes}" in capsys.readouterr().err


def test_star_resume_of_an_agent_state_holding_a_value_of_another_kind_is_one_line_exit_3(finished_run, tmp_path,  # noqa: F811
                                                                                           capsys):
    run = tmp_path / "run"
    shutil.copytree(finished_run, run)
    _edit_checkpoint(lambda s: s["agent"]["controller"].update(total_updates=[1]))(run)
    with mock.patch.object(Trainer, "learn", _refuse):  # --steps 1000: were it accepted, training would start
        assert main(["train", "--resume", str(run), "--steps", "1000", "--no-progress"]) == 3
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert "checkpoint.pt: agent.controller.total_updates is a list, expected a number" in err, err
