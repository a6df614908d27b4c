"""`star sweep` and `star report`: the spec is checked before anything starts, the report's
numbers are the late success's mean and spread over seeds, star writes only into its own
folders, and on a local Ray a sweep trains its runs, reports a failed one without stopping the
others, and after being killed finishes only the runs that were missing."""
import contextlib
import io
import json
import math
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import matplotlib.pyplot as plt
import pytest

from star.cli import main
from star.config import Config
from star.progress import Status
from star.report import late_success
from star.run import RunDir
from star.sweep import SpecError, SweepSpec, SweepTable, plan, train_one
from tests.star.test_train import _Clock, _Terminal  # the fake clock and terminal of the progress line's tests

REPO = Path(__file__).resolve().parents[2]

# Small networks and frequent evaluations and checkpoints: a 2000-step run in a few seconds.
SMALL = """
[set]
"controller.hidden" = [32, 32]
"tutor.hidden" = [32, 32]
"controller.batch_size" = 64
"tutor.batch_size" = 32
"run.eval_every" = 500
"run.eval_episodes" = 1
"run.start_steps" = 300
"run.checkpoint_every" = 500
"""


def _spec(tmp_path, head: str, tail: str = SMALL, name="spec.toml") -> Path:
    p = tmp_path / name
    p.write_text(head + "\n" + tail)
    return p


def _listing(path: Path) -> dict:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


# ----------------------------------------------------------------------------- the spec
GOOD = 'envs = ["PointMaze-v0"]\nalgos = ["star"]\nseeds = [0, 1]\nsteps = 2000\n'


@pytest.mark.parametrize("head, tail, fragment", [
    ('envs = ["PointMaze-v9"]\nalgos = ["star"]\nseeds = [0]', "", "envs: unknown env id 'PointMaze-v9'"),
    ('envs = ["PointMaze-v0"]\nalgos = ["starr"]\nseeds = [0]', "", "algos: unknown algorithm 'starr'"),
    ('env = ["PointMaze-v0"]\nalgos = ["star"]\nseeds = [0]', "", "unknown key 'env'"),
    (GOOD, '[set]\n"commander.lrr" = 0.1', "set: unknown config key 'commander.lrr'"),
    (GOOD, '[set]\n"run.eval_episodes" = "many"', "set: config key 'run.eval_episodes': cannot read 'many'"),
    (GOOD, '[set]\n"run.seed" = 3', "set: run.seed is given by the spec's 'seeds'"),
    ('envs = ["PointMaze-v0"]\nalgos = ["star"]\nseeds = "0"', "", "seeds: expected a non-empty list of whole numbers"),
    ('envs = "PointMaze-v0"\nalgos = ["star"]\nseeds = [0]', "", "envs: expected a non-empty list of env ids"),
    ('envs = ["PointMaze-v0"]\nalgos = ["star"]\nseeds = [0]\nsteps = -5', "", "steps: config key 'run.steps'"),
    (GOOD, "[resources]\ncpus = 0", "resources.cpus: expected a finite number > 0, got 0"),
    (GOOD, "[resources]\nthreads = true", "resources.threads: expected a whole number >= 1, got True"),
    (GOOD, "[resources]\nram = 4", "resources: unknown key 'ram'"),
    (GOOD, '[[cell]]\nenv = "PointFall-v0"\nset = { "commander.lr" = 0.5 }', "cell 1.env: unknown env of the spec"),
    (GOOD, '[[cell]]\nalgo = "star"\nset = { "commander.lr" = -1 }', "cell 1.set: config key 'commander.lr'"),
    (GOOD, '[[cell]]\nalgo = "star"\nsteps = 10\nspeed = 2', "cell 1: unknown key 'speed'"),
    (GOOD, "[set\n", "not valid TOML"),
])
def test_a_bad_spec_is_one_line_exit_3_and_creates_nothing(tmp_path, capsys, head, tail, fragment):
    spec = _spec(tmp_path, head, tail)
    out = tmp_path / "sweep"
    assert main(["sweep", str(spec), "--out", str(out)]) == 3
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"star sweep: error: {spec}"), err
    assert fragment in err, err
    assert not out.exists()


def test_a_missing_spec_is_exit_3(tmp_path, capsys):
    assert main(["sweep", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "s")]) == 3
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot read sweep spec" in err


def test_cells_override_only_the_runs_they_match_and_a_later_cell_wins(tmp_path):
    spec = SweepSpec.from_file(_spec(tmp_path, 'envs = ["PointMaze-v0", "PointFall-v0"]\nalgos = ["star", "hiro"]\n'
                                     'seeds = [0, 1]\nsteps = 3000\n[resources]\nthreads = 2\n', SMALL + """
[[cell]]
env = "PointFall-v0"
algo = "star"
steps = 4000
set = { "commander.lr" = 0.02 }
[[cell]]
env = "PointFall-v0"
seed = 1
set = { "commander.lr" = 0.03 }
"""))
    runs = {r.name: r.cfg for r in spec.runs()}
    assert len(runs) == 8
    assert runs["PointFall-v0-star-s0"].commander.lr == 0.02 and runs["PointFall-v0-star-s0"].run.steps == 4000
    assert runs["PointFall-v0-star-s1"].commander.lr == 0.03  # the later cell wins
    assert runs["PointFall-v0-hiro-s1"].commander.lr == 0.03 and runs["PointFall-v0-hiro-s1"].run.steps == 3000
    assert runs["PointFall-v0-hiro-s0"].commander.lr == Config.for_env("PointFall-v0", "hiro").commander.lr
    assert runs["PointMaze-v0-star-s0"].commander.lr == Config.for_env("PointMaze-v0").commander.lr
    assert all(c.run.threads == 2 and c.run.eval_every == 500 for c in runs.values())
    assert {c.run.seed for c in runs.values()} == {0, 1}


def test_a_rule_across_keys_is_checked_per_run_before_anything_starts(tmp_path):
    with pytest.raises(SpecError, match="run PointMaze-v0-star-s0: config keys 'commander.epsilon_min'"):
        SweepSpec.from_file(_spec(tmp_path, GOOD, '[set]\n"commander.epsilon_min" = 0.9\n'
                                  '"commander.epsilon_start" = 0.5\n'))


def test_the_shipped_specs_and_the_one_in_the_docs_are_valid(tmp_path):
    shipped = sorted((REPO / "benchmarks" / "sweeps").glob("*.toml"))
    assert [p.name for p in shipped] == ["demo.toml", "paper.toml", "point_twins_80k.toml"]
    sizes = {p.stem: len(SweepSpec.from_file(p).runs()) for p in shipped}
    assert sizes == {"demo": 4, "paper": 75, "point_twins_80k": 45}  # the paper's 3 x 5 x 5
    doc = (REPO / "docs" / "star.md").read_text().split("### The spec", 1)[1]
    block = doc.split("```toml\n", 1)[1].split("```", 1)[0]
    runs = {r.name: r.cfg for r in SweepSpec.from_file(_spec(tmp_path, block, "")).runs()}
    assert runs["PointFall-v0-star-s1"].run.steps == 100_000 and runs["PointMaze-v0-star-s1"].run.steps == 80_000


# ----------------------------------------------------------------------------- the report
def test_late_success_is_the_mean_over_the_last_40_percent_of_evaluations():
    assert late_success([1, 0, 0, 0, 0, 0, 1, 1, 1, 0]) == 0.75    # 10 evaluations: the last 4
    assert late_success([0] * 10 + [1] * 6) == 1.0                  # 16: the last 6 (docs/results.md)
    assert late_success([0] * 11 + [1] * 5) == pytest.approx(5 / 6)
    assert late_success([0.4]) == 0.4                               # at least one evaluation
    assert math.isnan(late_success([]))


def _fake_run(path: Path, env: str, algo: str, seed: int, success: list[float], budget: int | None = None,
              every: int = 1000) -> RunDir:
    """A run directory as a finished (or, with a larger `budget`, unfinished) run leaves it: the
    files `star report` reads."""
    run = RunDir(path)
    steps = [every * (i + 1) for i in range(len(success))]
    run.write_config(Config.for_env(env, algo).override({"run.seed": seed, "run.steps": budget or steps[-1]}))
    run.write_log([{"step": s, "episode": i, "success": v, "boxes": 4 + i, "analysed_pairs": i, "splits": 0}
                   for i, (s, v) in enumerate(zip(steps, success))])
    return run


def test_report_gives_mean_and_std_over_seeds_and_draws_one_panel_per_env(tmp_path, capsys, monkeypatch):
    root = tmp_path / "sweep"
    for seed, late in ((0, 1.0), (1, 0.5), (2, 0.0)):  # 5 evaluations: the late success is the last 2
        _fake_run(root / f"PointMaze-v0-star-s{seed}", "PointMaze-v0", "star", seed, [0, 0, 0, late, late])
    _fake_run(root / "PointMaze-v0-hiro-s0", "PointMaze-v0", "hiro", 0, [0, 0, 1, 1, 0])
    _fake_run(root / "PointFall-v0-gara-s0", "PointFall-v0", "gara", 0, [0, 1, 1, 1, 1])
    _fake_run(root / "PointFall-v0-gara-s1", "PointFall-v0", "gara", 1, [0, 1], budget=5000)  # unfinished
    (root / "PointMaze-v0").mkdir()  # star plot's figures, one folder per env, as star_learning.py wrote them
    (root / "PointMaze-v0" / "learning_curves.png").write_bytes(b"png")
    (root / "PointMaze-v0" / "figure3_PointMaze-v0-star-s0.png").write_bytes(b"png")
    figures = []
    close = plt.close
    monkeypatch.setattr(plt, "close", lambda fig=None: (figures.append(fig), close(fig)))
    assert main(["report", str(root)]) == 0
    out = capsys.readouterr().out
    assert "| PointMaze-v0 | STAR | 0,1,2 | 1.00 0.50 0.00 | 0.50 +- 0.50 | 0 of 3 |" in out
    assert "| PointMaze-v0 | HIRO | 0 | 0.50 | 0.50 +- 0.00 | 1 of 1 |" in out  # last 20% (0) below middle (1)
    assert "| PointFall-v0 | GARA | 0 | 1.00 | 1.00 +- 0.00 | 0 of 1 |" in out
    assert "- PointFall-v0-gara-s1: at step 2000 of 5000" in out
    data = json.loads((root / "results.json").read_text())
    star = next(g for g in data["groups"] if g["algo"] == "star")
    assert star["mean"] == pytest.approx(0.5) and star["std"] == pytest.approx(statistics.stdev([1.0, 0.5, 0.0]))
    assert data["left_out"] == ["PointFall-v0-gara-s1"]
    assert (root / "results.md").read_text() == out
    assert (root / "learning_curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    [fig] = figures  # Figure 2's layout: one panel per env, one curve per algorithm in it
    assert sorted(ax.get_title() for ax in fig.axes) == ["PointFall-v0", "PointMaze-v0"]
    maze = next(ax for ax in fig.axes if ax.get_title() == "PointMaze-v0")
    assert sorted(line.get_label() for line in maze.get_lines()) == ["HIRO (n=1)", "STAR (n=3)"]


def _beside_a_run(name: str):
    """A folder holding a star run and a file of someone else's: still not ours to write into."""
    def make(d: Path):
        _fake_run(d / "PointMaze-v0-star-s5", "PointMaze-v0", "star", 5, [1.0])
        (d / name).parent.mkdir(exist_ok=True)
        (d / name).write_text("mine")
    return make


@pytest.mark.parametrize("make, fragment", [
    (lambda d: d.mkdir(), "no star runs in it"),
    (lambda d: None, "no such folder"),
    (_beside_a_run("notes.txt"), "holds 'notes.txt', which is not star's"),
    (_beside_a_run("results.md"), "holds 'results.md', which is not star's"),  # ours only beside our results.json
    (_beside_a_run("results.json"), "holds 'results.json', which is not star's"),  # without our mark
    (_beside_a_run("plots/a.png"), "holds 'plots', which is not star's"),  # figures, but not star plot's
    (lambda d: d.write_text("a file"), "is a file, not a folder of runs"),
    (lambda d: _fake_run(d, "PointMaze-v0", "star", 0, [1.0]), "is one star run, not a folder of runs"),
])
def test_report_on_an_empty_missing_or_foreign_folder_is_one_line_exit_3_and_writes_nothing(tmp_path, capsys, make,
                                                                                            fragment):
    d = tmp_path / "d"
    make(d)
    before = _listing(tmp_path)
    assert main(["report", str(d)]) == 3
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("star report: error:") and fragment in err, err
    assert _listing(tmp_path) == before


def test_sweep_refuses_someone_elses_folder_before_it_starts(tmp_path, capsys):
    out = tmp_path / "sweep"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert main(["sweep", str(_spec(tmp_path, GOOD)), "--out", str(out)]) == 3
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "holds 'notes.txt', which is not star's" in err
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


# ----------------------------------------------------------------------------- what a rerun does
def test_plan_skips_finished_runs_resumes_checkpointed_ones_and_refuses_other_configs(tmp_path):
    spec = SweepSpec.from_file(_spec(tmp_path, 'envs = ["PointMaze-v0"]\nalgos = ["star"]\nseeds = [0, 1, 2, 3, 4, 5]\n'
                                     'steps = 2000\n'))
    runs = spec.runs()
    out = tmp_path / "sweep"
    cfg = {r.name: r.cfg for r in runs}

    def make(name, success, checkpoint, **over):
        run = RunDir(out / name)
        run.write_config(cfg[name].override(over))
        run.write_log([{"step": 500 * (i + 1), "success": s} for i, s in enumerate(success)])
        if checkpoint:
            (run / "checkpoint.pt").write_bytes(b"")
    make("PointMaze-v0-star-s0", [0, 0, 0, 1], True)                    # finished
    make("PointMaze-v0-star-s1", [0, 0], True)                          # interrupted after a checkpoint
    make("PointMaze-v0-star-s2", [0], True, **{"commander.lr": 0.5})    # another config
    make("PointMaze-v0-star-s3", [0], False)                            # no checkpoint, a sweep started it
    make("PointMaze-v0-star-s4", [0], False)                            # no checkpoint, nobody knows whose
    got = {p.run.name: p for p in plan(out, runs, started={"PointMaze-v0-star-s3"})}
    assert {n: p.action for n, p in got.items()} == {
        "PointMaze-v0-star-s0": "skip", "PointMaze-v0-star-s1": "resume", "PointMaze-v0-star-s2": "refuse",
        "PointMaze-v0-star-s3": "restart", "PointMaze-v0-star-s4": "refuse", "PointMaze-v0-star-s5": "new"}
    assert "commander.lr is 0.5 there, 0.1 in the spec" in got["PointMaze-v0-star-s2"].why
    assert "stopped before its first checkpoint" in got["PointMaze-v0-star-s4"].why
    # the budget, the threads and the checkpoint period are not the run's identity: a longer sweep resumes
    every_1000 = SMALL.replace('"run.checkpoint_every" = 500', '"run.checkpoint_every" = 1000')
    longer = SweepSpec.from_file(_spec(tmp_path, 'envs = ["PointMaze-v0"]\nalgos = ["star"]\nseeds = [0]\n'
                                       'steps = 4000\n[resources]\nthreads = 2', every_1000))
    assert [p.action for p in plan(out, longer.runs(), set())] == ["resume"]


def test_clearing_a_run_to_start_it_again_removes_only_what_a_run_writes(tmp_path):
    run = _fake_run(tmp_path / "r", "PointMaze-v0", "star", 0, [0.0])
    (run / "tb").mkdir()
    (run / "tb" / "events").write_bytes(b"x")
    run.clear()
    assert list(run.path.iterdir()) == []
    run = _fake_run(tmp_path / "r2", "PointMaze-v0", "star", 0, [0.0])
    (run / "my_notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="my_notes.txt, which a run does not write"):
        run.clear()
    assert sorted(p.name for p in run.path.iterdir()) == ["config.json", "log.csv", "my_notes.txt"]


def test_a_run_started_again_trains_from_step_0_and_keeps_no_file_of_before(tmp_path):
    """What a sweep does with a run it started that stopped before its first checkpoint
    (`train_one`, action "restart", run here without Ray)."""
    [run] = SweepSpec.from_file(_spec(tmp_path, GOOD.replace("[0, 1]", "[0]").replace("2000", "600"))).runs()
    stale = _fake_run(tmp_path / run.name, "PointMaze-v0", "star", 0, [1.0, 1.0], every=250)
    (stale / "snapshots" / "step_000000250").mkdir(parents=True)
    outcome = train_one(str(stale.path), run.cfg, "restart")
    assert outcome["status"] == "finished" and outcome["from_step"] == 0 and outcome["step"] == 600, outcome
    assert [r["step"] for r in stale.read_log()] == [500, 600]  # this run's evaluations, none of before
    assert not (stale / "snapshots" / "step_000000250").exists() and (stale / "checkpoint.pt").exists()


# ----------------------------------------------------------------------------- the live table
def _drive(table, n=200):
    for i in range(1, n + 1):
        table.update({"a": Status(10 * i, 2000, 50.0, float("nan"), 4), "b": Status(5 * i, 2000, 25.0, 0.5, 0)})
        table.draw()
        if i == n // 2:
            table.event("a", "finished", "finished at step 1000")


def test_sweep_table_off_a_terminal_is_plain_lines_every_interval():
    out = io.StringIO()
    _drive(SweepTable(["a", "b", "c"], every_s=10.0, stream=out, clock=_Clock(0.5)))  # 100 s
    text = out.getvalue()
    assert "\r" not in text and "\x1b" not in text
    lines = text.splitlines()
    summaries = [ln for ln in lines if ln.startswith("sweep: ")]
    assert 9 <= len(summaries) <= 11, len(summaries)  # every 10 s of 100 s
    assert "a: finished at step 1000" in lines
    assert summaries[-1] == "sweep: 1 of 3 finished, 1 running, 1 waiting"
    assert any(ln.startswith("b  ") and "steps/s" in ln and "eval success 0.50" in ln for ln in lines)


def test_sweep_table_on_a_terminal_is_one_live_block_below_the_events():
    out = _Terminal()
    _drive(SweepTable(["a", "b", "c"], stream=out, clock=_Clock(0.1)))  # 20 s: at most one redraw a second
    text = out.getvalue()
    assert 18 <= text.count("\x1b[J") <= 22
    last = text.rsplit("\x1b[J", 1)[1]  # what is on the screen at the end, below the events
    assert last.splitlines()[-1] == "sweep: 1 of 3 finished, 1 running, 1 waiting"
    assert "a: finished at step 1000\n" in text and "a: finished" not in last


# ----------------------------------------------------------------------------- on a local Ray
def _sweep(args, timeout=240, **kw):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    return subprocess.Popen([sys.executable, "-m", "star", "sweep", *map(str, args)], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _late_from_log(run: Path) -> float:
    success = [r["success"] for r in RunDir(run).read_log()]
    n = len(success)
    return sum(success[n - max(1, round(0.4 * n)):]) / max(1, round(0.4 * n))


def test_a_sweep_on_local_ray_trains_its_runs_reports_them_and_a_failed_run_stops_nothing(tmp_path):
    spec_path = _spec(tmp_path, 'envs = ["PointMaze-v0"]\nalgos = ["star"]\nseeds = [0, 1, 2]\nsteps = 2000\n')
    out = tmp_path / "sweep"
    broken = RunDir(out / "PointMaze-v0-star-s2")  # the spec's own run, interrupted, its checkpoint corrupt
    broken.write_config(SweepSpec.from_file(spec_path).runs()[2].cfg)
    broken.write_log([{"step": 500, "success": 0.0}])
    (broken / "checkpoint.pt").write_bytes(b"not a checkpoint")
    before = _listing(broken.path)
    t0 = time.perf_counter()
    p = _sweep([spec_path, "--out", out, "--cpus", 2])
    stdout, stderr = p.communicate(timeout=240)
    wall = time.perf_counter() - t0
    assert p.returncode == 1, stderr[-3000:]
    assert "Traceback" not in stderr and "\r" not in stderr, stderr[-3000:]
    lines = stderr.splitlines()
    assert any(ln.startswith(f"PointMaze-v0-star-s2: failed: {broken / 'checkpoint.pt'}: ") for ln in lines), lines
    for seed in (0, 1):
        assert any(ln.startswith(f"PointMaze-v0-star-s{seed}: finished at step 2000 (a new run)") for ln in lines)
        assert RunDir(out / f"PointMaze-v0-star-s{seed}").last_logged_step() == 2000
    assert _listing(broken.path) == before  # a failed run's files are left as they were
    rec = json.loads((out / "sweep.json").read_text())
    assert {n: r["status"] for n, r in rec["runs"].items()} == {
        "PointMaze-v0-star-s0": "finished", "PointMaze-v0-star-s1": "finished", "PointMaze-v0-star-s2": "failed"}
    data = json.loads((out / "results.json").read_text())
    [g] = data["groups"]
    lates = [_late_from_log(out / f"PointMaze-v0-star-s{s}") for s in (0, 1)]
    assert g["seeds"] == [0, 1] and g["late"] == pytest.approx(lates) and g["mean"] == pytest.approx(sum(lates) / 2)
    assert data["failed"]["PointMaze-v0-star-s2"].startswith(str(broken / "checkpoint.pt"))
    assert "| PointMaze-v0 | STAR | 0,1 |" in stdout and "Failed:\n- PointMaze-v0-star-s2:" in stdout
    assert (out / "learning_curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    print(f"two-run sweep with a failed third: {wall:.1f} s")


def test_a_run_asking_more_cpus_than_the_local_ray_has_is_refused_instead_of_waiting_forever(tmp_path):
    spec_path = _spec(tmp_path, GOOD + "[resources]\ncpus = 2\n")
    p = _sweep([spec_path, "--out", tmp_path / "sweep", "--cpus", 1])
    _, stderr = p.communicate(timeout=120)
    assert p.returncode == 3, stderr[-3000:]
    assert stderr.splitlines()[-1] == ("star sweep: error: resources.cpus = 2, but this machine's Ray has 1 CPUs: "
                                       "no run could start; lower it or give --cpus")


def test_a_sweep_killed_after_its_first_run_finishes_only_the_missing_run_when_rerun(tmp_path):
    """One CPU: the runs go one after the other. The whole sweep (driver, Ray, the run in
    progress) is killed with SIGKILL once one run has finished and the other has a checkpoint;
    the rerun skips the finished run, leaving its files untouched, and continues the other from
    its checkpoint: its log rows up to there are the killed run's own (wall times included), so it
    was not started over."""
    spec_path = _spec(tmp_path, 'envs = ["PointMaze-v0"]\nalgos = ["star"]\nseeds = [0, 1]\nsteps = 2000\n')
    out = tmp_path / "sweep"
    names = ["PointMaze-v0-star-s0", "PointMaze-v0-star-s1"]
    p = _sweep([spec_path, "--out", out, "--cpus", 1, "--no-progress"], start_new_session=True)
    done = other = None
    try:
        deadline = time.monotonic() + 200
        while time.monotonic() < deadline and p.poll() is None:
            steps = {n: RunDir(out / n).last_logged_step() for n in names}
            done = next((n for n in names if steps[n] == 2000), None)
            other = next((n for n in names if n != done), None)
            if done and (out / other / "checkpoint.pt").exists() and (steps[other] or 0) < 2000:
                break
            time.sleep(0.1)
        else:
            pytest.fail(f"the sweep ended or stalled before the moment to kill it: {p.communicate()[1][-3000:]}")
    finally:
        # At once, and the worker that holds the other run's lock too: Ray starts its workers in
        # sessions of their own, so killing the driver's leaves a worker that goes on training
        # until it notices that Ray is gone; on a quiet machine it could finish the run first.
        holder = None
        with contextlib.suppress(OSError, ValueError, TypeError, KeyError):
            holder = int(json.loads((out / other / ".lock").read_text())["pid"]) if other else None
        for kill in (lambda: os.killpg(p.pid, signal.SIGKILL), lambda: holder and os.kill(holder, signal.SIGKILL)):
            with contextlib.suppress(ProcessLookupError, PermissionError):
                kill()
        p.communicate(timeout=60)
    kept_done = _listing(out / done)  # a finished run: the kill left it as it was
    mtimes = {f: (out / done / f).stat().st_mtime_ns for f in ("log.csv", "checkpoint.pt", "config.json")}
    ckpt_rows = RunDir(out / other).read_log()
    assert RunDir(out / other).last_logged_step() < 2000

    q = _sweep([spec_path, "--out", out, "--cpus", 1, "--no-progress"])
    stdout, stderr = q.communicate(timeout=240)
    assert q.returncode == 0, stderr[-3000:]
    lines = stderr.splitlines()
    assert f"{done}: skipped, finished before (2000 steps)" in lines, lines
    resumed = [ln for ln in lines if ln.startswith(f"{other}: finished at step 2000 (resumed from step ")]
    assert resumed, lines
    assert _listing(out / done) == kept_done
    assert {f: (out / done / f).stat().st_mtime_ns for f in mtimes} == mtimes
    from_step = int(resumed[0].split("resumed from step ")[1].split(")")[0])
    rows = RunDir(out / other).read_log()
    assert 500 <= from_step < 2000 and rows[-1]["step"] == 2000
    kept = [r for r in ckpt_rows if r["step"] <= from_step]
    assert kept and rows[:len(kept)] == kept  # the killed run's rows, wall times and all
    assert "| PointMaze-v0 | STAR | 0,1 |" in stdout

