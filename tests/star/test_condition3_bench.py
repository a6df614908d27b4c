"""`benchmarks/star_condition3.py` measures the fraction of G_i that F_k maps into G_j, sampled
and proved on cells, for each moving pair of a run's evaluation."""
import json
import subprocess
import sys
from pathlib import Path

import torch

import reach

REPO = Path(__file__).resolve().parents[2]


def test_a_shift_maps_all_of_g0_into_g1_and_none_of_g1_into_g0(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    boxes = [{"lower": [0.0], "upper": [1.0]}, {"lower": [1.0], "upper": [3.0]}]
    (run / "partition.json").write_text(json.dumps({"dim": 1, "names": ["x"], "low": [0.0], "high": [3.0],
                                                    "boxes": boxes}))
    (run / "goal_sequences.json").write_text(json.dumps({"episodes": [
        {"starts": [0, 1, 1], "goals": [1, 0, 1], "final_state_psi": [1.5], "task_goal": [1.5], "success": True}]}))
    # F_k(psi, G lower, G upper) = psi + 1.5: [0, 1] -> [1.5, 2.5], inside G_1 (with room for the
    # bounds' outward rounding); [1, 3] -> [2.5, 4.5], outside G_0
    reach.Network.from_layers([(torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64),
                                torch.tensor([1.5], dtype=torch.float64))]).save(run / "forward_model.pt")
    r = subprocess.run([sys.executable, "benchmarks/star_condition3.py", str(run), "--max-cells", "8",
                        "--samples", "1000", "--tag", "_t", "--out", str(tmp_path)],
                       cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    rows = json.loads((tmp_path / "condition3_t.json").read_text())["runs"][0]["pairs"]
    assert [p["pair"] for p in rows] == [[0, 1], [1, 0]]  # moving pairs, once each; the self target is none
    assert rows[0]["sampled_fraction_in_G_j"] == 1.0 and rows[0]["proved_fraction"] == 1.0
    assert rows[0]["whole_box_proved"] and rows[0]["cells"] == 8
    assert rows[1]["sampled_fraction_in_G_j"] == 0.0 and rows[1]["proved_fraction"] == 0.0
    assert not rows[1]["whole_box_proved"]


def test_a_folder_that_is_no_run_is_a_one_line_error(tmp_path):
    r = subprocess.run([sys.executable, "benchmarks/star_condition3.py", str(tmp_path), "--out", str(tmp_path)],
                       cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "not a finished STAR run" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run([sys.executable, "benchmarks/star_condition3.py", "--decisions", str(tmp_path), "--out",
                        str(tmp_path)], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "cannot replay" in r.stderr and "Traceback" not in r.stderr


def test_a_run_saved_without_start_boxes_is_refused_by_name(tmp_path):
    (tmp_path / "partition.json").write_text(json.dumps({"dim": 1, "names": ["x"], "low": [0.0], "high": [1.0],
                                                         "boxes": [{"lower": [0.0], "upper": [1.0]}]}))
    (tmp_path / "goal_sequences.json").write_text(json.dumps({"episodes": [{"goals": [0]}]}))
    reach.Network.from_layers([(torch.ones(1, 3, dtype=torch.float64), torch.zeros(1, dtype=torch.float64))]
                              ).save(tmp_path / "forward_model.pt")
    r = subprocess.run([sys.executable, "benchmarks/star_condition3.py", str(tmp_path), "--out", str(tmp_path)],
                       cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "no start boxes" in r.stderr and "Traceback" not in r.stderr


def test_decisions_replay_the_last_evaluation_of_a_real_run(tmp_path):
    """`--decisions` replays a finished run's last evaluation from its checkpoint (the same goal
    sequences as goal_sequences.json) and gives one row per moving decision; a proved cell exists
    only where F_k maps the decision's state into the target, and is at most the whole box."""
    from star.config import Config
    from star.train import Trainer

    small = {"controller.hidden": (32, 32), "tutor.hidden": (32, 32), "controller.batch_size": 64,
             "tutor.batch_size": 32, "run.eval_every": 500, "run.eval_episodes": 2, "run.start_steps": 300,
             "run.checkpoint_every": 500, "run.steps": 1000, "run.goal_sequence_episodes": 2}
    run = tmp_path / "PointMaze-v0-star-s0"
    Trainer(Config.for_env("PointMaze-v0", "star").override(small), run, progress=False, tensorboard=False).learn()
    r = subprocess.run([sys.executable, "benchmarks/star_condition3.py", "--decisions", str(run), "--tag", "_d",
                        "--out", str(tmp_path)], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    out = json.loads((tmp_path / "condition3_decisions_d.json").read_text())["runs"][0]
    assert "error" not in out, out
    saved = json.loads((run / "goal_sequences.json").read_text())["episodes"]
    moving = sum(s != g for e in saved for s, g in zip(e["starts"], e["goals"]))
    assert out["decisions"] == sum(len(e["goals"]) for e in saved) and len(out["moving"]) == moving
    for row in out["moving"]:
        assert row["pair"][0] != row["pair"][1]
        assert 0.0 <= row["proved_cell_share"] <= 1.0
        assert row["model_maps_psi_into_G_j"] or row["proved_cell_share"] == 0.0
        assert not row["whole_box_proved"] or row["proved_cell_share"] == 1.0
