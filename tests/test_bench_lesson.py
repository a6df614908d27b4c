"""`bench_lesson.py learning` writes what docs/lesson.md says: one JSON per runs folder, named
after it, so the summary of one folder never overwrites another's."""
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _fake_run(path: Path, seed: int) -> None:
    path.mkdir(parents=True)
    (path / "config.json").write_text(json.dumps({"config": {"run": {"env_id": "PointMaze-v0", "algo": "lesson",
                                                                      "seed": seed}}}))
    (path / "log.csv").write_text("step,success,eval_distance,wall_s\n5000,0.0,15.5,40.0\n10000,1.0,2.0,80.0\n")


def test_learning_summaries_of_two_folders_go_to_two_files(tmp_path):
    for folder in ("learning", "learning_notime"):
        _fake_run(tmp_path / folder / "PointMaze-v0-lesson-s0", 0)
        r = subprocess.run([sys.executable, "benchmarks/bench_lesson.py", "learning", "--runs", str(tmp_path / folder),
                            "--out", str(tmp_path / "results")], cwd=REPO, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
    files = sorted(p.name for p in (tmp_path / "results").iterdir())
    assert files == ["lesson_learning.json", "lesson_learning_notime.json"]
    curve = json.loads((tmp_path / "results" / "lesson_learning_notime.json").read_text())["curves"][0]
    assert curve["steps"] == [5000, 10000] and curve["success_mean"] == [0.0, 1.0]
