"""Short runs on PointMaze-v0 (small networks, tiny budgets)."""
import io
import json
import re
import time

import numpy as np
import pytest
import torch

import gymnasium as gym
import envs  # noqa: F401
import reach
from star.cli import main
from star.config import Config
from star.train import Progress, Trainer

SMALL = {"controller.hidden": (32, 32), "tutor.hidden": (32, 32), "controller.batch_size": 64,
         "tutor.batch_size": 32, "run.eval_every": 500, "run.eval_episodes": 1, "run.start_steps": 300,
         "run.checkpoint_every": 500, "forward_model.min_pair_steps": 2, "forward_model.stability_window": 2,
         "forward_model.stability_sigma": 1e9}


def _cfg(algo="star", steps=1000, **extra):
    return Config.for_env("PointMaze-v0", algo).override({**SMALL, "run.steps": steps, **extra})


def _controller_distance(controller, n=40, horizon=10, random=False, seed=0):
    """Mean final distance to relative subgoals within 5 units after `horizon` steps."""
    env = gym.make("PointMaze-v0")
    rng = np.random.default_rng(seed)
    out = []
    for e in range(n):
        obs, _ = env.reset(seed=seed + e)
        g = obs[:2] + rng.uniform(-5, 5, 2)
        for _ in range(horizon):
            a = rng.uniform(-1, 1, 2) if random else controller.act(obs, g, explore=False)
            obs, *_ = env.step(a)
        out.append(np.linalg.norm(obs[:2] - g))
    return float(np.mean(out))


def test_short_training_improves_the_controller_over_random(tmp_path):
    """4,000 steps on three seeds: on average the Controllers end within 0.6 of a random policy's
    distance to their subgoals, and two of the three within 0.5. (One seed alone is a coin flip
    at this budget: single runs gave ratios from 0.2 to 1.3 across code versions and machines;
    on an AMD EPYC, seeds 0-2 gave 1.05, 0.27, 0.22, where an Intel Xeon had all three below 1.)"""
    ratios = []
    for seed in (0, 1, 2):
        cfg = _cfg(steps=4000, **{"controller.hidden": (64, 64), "controller.batch_size": 128, "run.seed": seed})
        tr = Trainer(cfg, tmp_path / f"run{seed}", progress=False, tensorboard=False).learn()
        trained = _controller_distance(tr.agent.controller)
        random = _controller_distance(tr.agent.controller, random=True)
        ratios.append(trained / random)
    assert np.mean(ratios) < 0.6 and sorted(ratios)[1] < 0.5, ratios


def test_run_directory_holds_what_verify_audits(tmp_path):
    out = tmp_path / "run"
    tr = Trainer(_cfg(steps=1000), out, progress=False).learn()
    for f in ("config.json", "partition.json", "forward_model.pt", "goal_sequences.json", "qtable.npy",
              "log.csv", "checkpoint.pt", "refinements.json"):
        assert (out / f).exists(), f
    part = json.loads((out / "partition.json").read_text())
    d = part["dim"]
    net = reach.Network.load(out / "forward_model.pt")
    assert (net.input_dim, net.output_dim) == (3 * d, d)
    x = torch.randn(5, 3 * d, dtype=torch.float64)
    ref = tr.agent.fm.predict(x[:, :d].numpy(), x[:, d:2 * d].numpy(), x[:, 2 * d:].numpy())
    assert np.allclose(net(x).numpy(), ref, atol=1e-4)
    seqs = json.loads((out / "goal_sequences.json").read_text())["episodes"]
    assert seqs and all(0 <= g < len(part["boxes"]) for e in seqs for g in e["goals"])
    q = np.load(out / "qtable.npy")
    assert q.shape[0] == q.shape[2] == len(part["boxes"])
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["sources"]["refine.tau1"] == "paper Table 3"


def test_a_budget_ending_inside_an_episode_still_leaves_its_evaluation_and_artefacts(tmp_path):
    # Episodes are 500 steps: 600 ends inside the second one. Before, nothing but config.json and
    # the checkpoint at 500 was written, so `verify audit` and `star plot` had nothing to read.
    out = tmp_path / "run"
    Trainer(_cfg(steps=600, **{"run.eval_every": 5000}), out, progress=False, tensorboard=False).learn()
    rows = (out / "log.csv").read_text().splitlines()
    assert rows[-1].startswith("600,"), rows
    for f in ("partition.json", "forward_model.pt", "goal_sequences.json"):
        assert (out / f).exists(), f
    # The checkpoint is the episode start at 500: a resume continues from there exactly.
    assert Trainer.resume(out, steps=1000, progress=False).step == 500


def test_every_evaluation_leaves_a_snapshot_and_the_start_boxes(tmp_path):
    """What `verify history` reads: one snapshot per evaluation (log.csv row), the latest byte
    for byte the top-level files, and per Commander decision its start box beside its target."""
    from verify.run import load_run, snapshots

    out = tmp_path / "run"
    tr = Trainer(_cfg(steps=1000), out, progress=False, tensorboard=False).learn()
    snaps = snapshots(out)
    assert list(snaps) == [r["step"] for r in tr.rows] and len(snaps) >= 2
    latest = snaps[max(snaps)]
    assert latest.name == f"step_{max(snaps):09d}"
    for f in ("partition.json", "forward_model.pt", "goal_sequences.json"):
        assert (latest / f).read_bytes() == (out / f).read_bytes(), f
    for step, path in snaps.items():
        run = load_run(path)  # verify's own checks: starts are partition indices, one per goal
        assert run.episodes and all(ep.starts is not None and len(ep.starts) == len(ep.goals) > 0
                                    for ep in run.episodes), step
    # the first decision of an evaluation episode starts where the eval env put the agent
    env = gym.make("PointMaze-v0", goal_mode="eval")
    obs, _ = env.reset(seed=10_000 + tr.cfg.run.seed, options={"goal_mode": "eval"})
    ep0 = json.loads((out / "goal_sequences.json").read_text())["episodes"][0]
    assert ep0["starts"][0] == tr.agent.partition.lookup(obs[tr.agent.psi_idx])


def test_resume_continues_steps_and_buffers(tmp_path):
    full = Trainer(_cfg(steps=1500), tmp_path / "full", progress=False).learn()
    Trainer(_cfg(steps=1000), tmp_path / "cut", progress=False).learn()  # "killed" after 1000 steps
    resumed = Trainer.resume(tmp_path / "cut", progress=False, steps=1500)
    assert resumed.step == 1000
    resumed.learn()
    assert resumed.step == full.step == 1500
    for a, b in ((full.agent.controller.td3.buffer, resumed.agent.controller.td3.buffer),
                 (full.agent.tutor.td3.buffer, resumed.agent.tutor.td3.buffer)):
        assert a.size == b.size
        for k in a.data:
            assert torch.equal(a.data[k][: a.size], b.data[k][: b.size]), k
    assert np.array_equal(full.agent.commander.q, resumed.agent.commander.q)
    assert [r["step"] for r in resumed.rows] == [r["step"] for r in full.rows]


@pytest.mark.parametrize("algo", ["gara", "hiro", "hrac"])
def test_baselines_run(tmp_path, algo):
    tr = Trainer(_cfg(algo, steps=1000, **{"hrac.train_every": 400}), tmp_path / algo, progress=False).learn()
    assert tr.step == 1000 and tr.rows


def test_cli_errors_are_one_line_with_exit_codes(tmp_path, capsys):
    assert main(["train", "--env", "Nope-v0", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown environment" in err[0]
    assert main(["train", "--env", "PointMaze-v0", "--set", "commander.nope=1"]) == 2
    bad = tmp_path / "bad.toml"
    bad.write_text("this is = = not toml")
    assert main(["train", "--env", "PointMaze-v0", "--config", str(bad)]) == 3
    assert main(["eval", str(tmp_path / "missing")]) == 3
    with pytest.raises(SystemExit) as e:
        main(["train", "--algo", "nope"])
    assert e.value.code == 2


def test_config_from_file_and_overrides(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('[commander]\nlr = 0.5\n[refine]\ndomain = "interval"\n')
    cfg = Config.from_file(f, env_id="AntFall-v0")
    assert cfg.commander.lr == 0.5 and cfg.refine.domain == "interval"
    assert cfg.forward_model.min_pair_steps == 10_000  # Ant Fall's paper value is kept
    assert cfg.sources()["commander.lr"] == "user override"
    assert Config.for_env("AntFall-v0").sources()["commander.lr"] == "paper App. C.1"
    assert cfg.override({"run.steps": "5e6"}).run.steps == 5_000_000


def test_tensorboard_log_is_written_and_readable(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = tmp_path / "tb-run"
    Trainer(_cfg(steps=1000), out, progress=False).learn()
    acc = EventAccumulator(str(out / "tb"))
    acc.Reload()
    tags = acc.Tags()["scalars"]
    assert tags, "no scalar in the TensorBoard log"
    csv_header = (out / "log.csv").read_text().splitlines()[0].split(",")
    assert set(tags) <= set(csv_header)  # the same quantities as the CSV log
    some = acc.Scalars(tags[0])
    assert some and some[-1].step <= 1000


class _Exploit:
    """Unpickling this writes a marker file: the proof that code from a checkpoint ran."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_a_checkpoint_carrying_code_is_refused_and_never_run(tmp_path):
    """`star train --resume` and `star eval` read checkpoint.pt with weights_only=True: a pickle
    with code is refused with one line naming the file (exit 3), the code never runs. Before:
    weights_only=False, the marker was written."""
    out = tmp_path / "run"
    Trainer(_cfg(steps=600), out, progress=False, tensorboard=False).learn()
    marker = tmp_path / "pwned"
    torch.save({"agent": _Exploit(str(marker))}, out / "checkpoint.pt")
    for argv in (["train", "--resume", str(out), "--no-progress"], ["eval", str(out)]):
        assert main(argv) == 3
        assert not marker.exists()


def test_checkpoint_round_trip_keeps_numpy_values(tmp_path):
    from star.run import RunDir
    run = RunDir(tmp_path)
    state = {"a": np.arange(6, dtype=np.int64).reshape(2, 3), "b": [np.zeros(2, bool), (np.float64(1.5), 2)],
             "rng": np.random.default_rng(3).bit_generator.state, "t": torch.ones(2)}
    back = run.load_checkpoint() if run.save_checkpoint(state) is None else None
    assert np.array_equal(back["a"], state["a"]) and back["a"].dtype == np.int64
    assert back["b"][0].dtype == bool and back["b"][1] == (1.5, 2)
    assert back["rng"] == state["rng"] and torch.equal(back["t"], state["t"])


class _Clock:
    """A clock that advances `dt` seconds each time it is read."""

    def __init__(self, dt):
        self.t, self.dt = 0.0, dt

    def __call__(self):
        self.t += self.dt
        return self.t


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_progress_off_a_terminal_is_one_plain_line_per_interval():
    """To a file or a pipe: a line every `every_s` seconds, each ending in a newline, never a
    carriage return; each still says steps, steps/s, ETA, the last success and the boxes."""
    out = io.StringIO()
    p = Progress(1000, stream=out, every_s=10.0, clock=_Clock(0.5))  # 1000 calls: 500 s
    for step in range(1, 1001):
        p(step, 0.25 if step > 500 else float("nan"), 7, force=step == 1000)
    p.close()
    text = out.getvalue()
    assert "\r" not in text and text.endswith("\n")
    lines = text.splitlines()
    assert 49 <= len(lines) <= 51, len(lines)  # 500 s / 10 s, and the forced last line
    assert all(re.search(r"\d+/1000 steps .* steps/s +ETA \S+ +eval success (-|0\.25) +boxes 7$", ln)
               for ln in lines), lines[:3]
    assert lines[-1].lstrip().startswith("1000/1000") and "eval success 0.25" in lines[-1]


def test_progress_on_a_terminal_is_one_live_line():
    out = _Terminal()
    p = Progress(1000, stream=out, clock=_Clock(0.1))  # 100 s: at most one rewrite a second
    for step in range(1, 1001):
        p(step, float("nan"), 3)
    p.close()
    text = out.getvalue()
    assert text.count("\n") == 1 and text.endswith("\n")
    assert 95 <= text.count("\r") <= 101


def test_training_with_stderr_to_a_pipe_writes_no_carriage_return(tmp_path, capsys):
    """What `star train` and `star demo` write when stderr is captured (capsys is not a
    terminal). Before, it was one long line of "\\r"-separated updates."""
    t0 = time.perf_counter()
    Trainer(_cfg(steps=600), tmp_path / "run", progress=True, tensorboard=False).learn()
    wall = time.perf_counter() - t0
    err = capsys.readouterr().err
    assert "\r" not in err and err.endswith("\n")
    lines = err.splitlines()
    assert 1 <= len(lines) <= wall / 10 + 2, lines
    assert lines[-1].lstrip().startswith("600/600 steps")


# log.csv columns that are timings (differ between any two runs); the rest must be equal.
_TIMINGS = {"wall_s", "refine_s", "forward_model_s", "commander_s", "eval_s"}


def test_state_dict_round_trips_through_load_state_dict(tmp_path):
    """A trainer's state_dict(), loaded into a fresh Trainer on another directory, continues as
    the uninterrupted run: the same log rows (timings aside), parameters, buffers and Q-table.
    Before, state_dict() lacked env_rng_before_reset (added only to checkpoint files) and
    load_state_dict raised KeyError."""
    full = Trainer(_cfg(steps=1000), tmp_path / "full", progress=False, tensorboard=False).learn()
    first = Trainer(_cfg(steps=500), tmp_path / "first", progress=False, tensorboard=False).learn()
    assert first.step == 500  # one whole episode: the state is at an episode start
    state = first.state_dict()  # before the next Trainer, which reseeds torch's global RNG
    second = Trainer(_cfg(steps=1000), tmp_path / "second", progress=False, tensorboard=False)
    second.load_state_dict(state)
    assert second.step == 500
    second.learn()
    strip = lambda rows: [{k: v for k, v in r.items() if k not in _TIMINGS} for r in rows]  # noqa: E731
    assert strip(second.rows) == strip(full.rows) and len(full.rows) == 2
    for a, b in ((full.agent.controller.td3, second.agent.controller.td3), (full.agent.tutor.td3, second.agent.tutor.td3)):
        for k, v in a.actor.state_dict().items():
            assert torch.equal(v, b.actor.state_dict()[k]), k
        assert a.buffer.size == b.buffer.size and all(torch.equal(a.buffer.data[k][: a.buffer.size],
                                                                  b.buffer.data[k][: b.buffer.size]) for k in a.buffer.data)
    assert np.array_equal(full.agent.commander.q, second.agent.commander.q)


def test_a_state_taken_inside_an_episode_is_refused_with_why(tmp_path):
    tr = Trainer(_cfg(steps=600), tmp_path / "a", progress=False, tensorboard=False).learn()  # episodes are 500 steps
    fresh = Trainer(_cfg(steps=1000), tmp_path / "b", progress=False, tensorboard=False)
    with pytest.raises(ValueError, match="inside an episode .*step 600.* began at step 500"):
        fresh.load_state_dict(tr.state_dict())
