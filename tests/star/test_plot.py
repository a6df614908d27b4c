"""`star plot`: its figure is written, and its step axis is readable."""
import matplotlib.pyplot as plt
import pytest

from star.cli import main
from star.config import Config
from star.plot import steps_label
from star.run import RunDir


@pytest.mark.parametrize("x, label", [(0, "0"), (500, "500"), (1000, "1k"), (2500, "2.5k"), (20_000, "20k"),
                                      (123_456, "123k"), (999_999, "1M"), (1_000_000, "1M"),
                                      (1_500_000, "1.5M"), (12_500_000, "12.5M")])
def test_step_ticks_are_short_in_thousands_and_millions(x, label):
    assert steps_label(x) == label
    assert steps_label(x, 3) == label  # as matplotlib's FuncFormatter calls it


def _fake_run(path, steps):
    """A run directory with config.json and log.csv only: all `star plot` reads."""
    run = RunDir(path)
    run.write_config(Config.for_env("PointMaze-v0").override({"run.steps": steps[-1]}))
    run.write_log([{"step": s, "episode": i, "success": i / len(steps), "ctrl_dist": 1.0 / (i + 1),
                    "boxes": 1 + i} for i, s in enumerate(steps)])
    return path


def test_plot_writes_the_learning_curves_with_the_step_axis_in_units(tmp_path, capsys, monkeypatch):
    run = _fake_run(tmp_path / "run", [250_000 * k for k in range(1, 21)])  # to 5M steps
    figures = []
    close = plt.close
    monkeypatch.setattr(plt, "close", lambda fig=None: (figures.append(fig), close(fig)))
    assert main(["plot", str(run), "--out", str(tmp_path / "out")]) == 0
    png = tmp_path / "out" / "learning_curves.png"
    assert str(png) in capsys.readouterr().out.split()
    assert png.stat().st_size > 1000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    ax = figures[0].axes[-1]
    assert "k = thousand, M = million" in ax.get_xlabel()
    ax.figure.canvas.draw()
    ticks = [t.get_text() for t in ax.get_xticklabels() if t.get_text()]
    assert ticks and all(t[-1] in "kM0" and len(t) <= 5 for t in ticks), ticks


def test_plot_draws_an_evaluation_variants_success_and_refuses_a_run_without_it(tmp_path, capsys, monkeypatch):
    run = RunDir(_fake_run(tmp_path / "run", [5_000, 10_000, 15_000]))
    log = run.read_log()
    run.write_log([{**r, "success_direct": 1.0, "eval_distance_direct": 0.5} for r in log])
    drawn = []
    plot = plt.Axes.plot
    monkeypatch.setattr(plt.Axes, "plot", lambda ax, x, y, *a, **k: (drawn.append((ax.get_ylabel(), list(y))),
                                                                     plot(ax, x, y, *a, **k)))
    assert main(["plot", str(run.path), "--out", str(tmp_path / "out"), "--variant", "direct"]) == 0
    assert [1.0, 1.0, 1.0] in [y for _, y in drawn]      # the variant's success, not the run's 0, 1/3, 2/3
    assert [0.0, 1 / 3, 2 / 3] not in [y for _, y in drawn]
    other = _fake_run(tmp_path / "other", [5_000])
    assert main(["plot", str(run.path), str(other), "--variant", "direct"]) == 3
    err = capsys.readouterr().err
    assert "no evaluation variant 'direct'" in err and "other" in err and "its variants: none" in err


def test_a_reader_that_goes_away_ends_the_command_quietly(tmp_path):
    # `star plot ... | head`: the pipe's reader is gone before the paths are printed; the figures
    # are written, and the command ends with 141 (128 + SIGPIPE) and no traceback.
    import subprocess
    import sys
    from pathlib import Path

    run = _fake_run(tmp_path / "run", [5_000, 10_000])
    p = subprocess.Popen([sys.executable, "-m", "star", "plot", str(run), "--out", str(tmp_path / "out")],
                         cwd=Path(__file__).resolve().parents[2], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()
    err = p.communicate(timeout=120)[1].decode()
    assert p.returncode == 141, err
    assert "Traceback" not in err and "Exception ignored" not in err, err
    assert (tmp_path / "out" / "learning_curves.png").stat().st_size > 1000
