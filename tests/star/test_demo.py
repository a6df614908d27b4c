"""`star demo`, the README's first command, end to end on a short budget: it trains, saves its
run directory and draws it. Before this test, the demo's plotting step raised AttributeError
(the plot command had grown a `--variant` option the demo's call did not pass), after the
whole training run, and nothing covered the command past its argument checks."""
from pathlib import Path

from star.cli import main


def test_the_demo_trains_saves_its_run_and_draws_it(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--steps", "1000"]) == 0
    printed = [Path(line) for line in capsys.readouterr().out.splitlines() if line.endswith((".png", ".pdf", ".svg"))]
    assert printed and all(p.is_file() and p.stat().st_size > 0 for p in printed), printed
    for name in ("config.json", "log.csv", "partition.json", "checkpoint.pt", "goal_sequences.json"):
        assert (out / name).is_file(), name
