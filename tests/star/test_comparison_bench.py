"""`benchmarks/star_comparison.py --audit` counts condition 3 on the final evaluation of the run's
own evaluation and of each evaluation variant, summed over seeds per env x algo x evaluation."""
import json
import subprocess
import sys
from pathlib import Path

import torch

import reach

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "benchmarks"))

import star_comparison  # noqa: E402


def test_condition3_table_sums_each_evaluation_over_seeds():
    runs = [{"env": "PointMaze-v0", "algo": "star", "audit_final": {"condition_3": {"holds": 1, "violated": 3}},
             "audit_final_variants": {"fwd": {"condition_3": {"holds": 2, "violated": 0, "unknown": 1}}}},
            {"env": "PointMaze-v0", "algo": "star", "audit_final": {"condition_3": {"holds": 0, "violated": 4}},
             "audit_final_variants": {"fwd": None}},   # a failed audit counts no seed
            {"env": "PointMaze-v0", "algo": "hiro"}]
    text, rows = star_comparison.condition3_table(runs)
    got = {r["evaluation"]: (r["seeds"], r["holds"], r["violated"], r["unknown"], r["fraction_held"]) for r in rows}
    assert got == {"own": (2, 1, 7, 0, 1 / 8), "fwd": (1, 2, 0, 1, 2 / 3)}
    assert [r["evaluation"] for r in rows] == ["own", "fwd"]
    assert "| PointMaze-v0 | STAR | fwd | 1 | 2 / 0 / 1 | 0.67 |" in text


def test_audit_variant_reads_the_variants_episodes_through_verify(tmp_path):
    # G_0 = [0, 1], G_1 = [1, 3]; F_k(psi) = psi + 1.5 maps G_0 into G_1 and G_1 outside G_0: the
    # own evaluation went 0 -> 1 (holds), the variant "back" 1 -> 0 (violated)
    run = tmp_path / "run"
    run.mkdir()
    boxes = [{"lower": [0.0], "upper": [1.0]}, {"lower": [1.0], "upper": [3.0]}]
    (run / "partition.json").write_text(json.dumps({"dim": 1, "names": ["x"], "low": [0.0], "high": [3.0],
                                                    "boxes": boxes}))
    ep = {"final_state_psi": [1.5], "task_goal": [1.5], "success": True}
    (run / "goal_sequences.json").write_text(json.dumps({
        "episodes": [{"starts": [0], "goals": [1], **ep}], "variants": {"back": [{"starts": [1], "goals": [0], **ep}]}}))
    (run / "log.csv").write_text("step\n")
    reach.Network.from_layers([(torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64),
                                torch.tensor([1.5], dtype=torch.float64))]).save(run / "forward_model.pt")
    res = star_comparison.audit_variant(str(run), "back", "deeppoly")
    assert res == {"condition_3": {"holds": 0, "violated": 1, "unknown": 0}, "fraction_held": 0.0}
    assert json.loads((run / "audit_final_back.json").read_text()) == res
    assert star_comparison.audit_variant(str(run), "none_such", "deeppoly") is None
    r = subprocess.run([sys.executable, "-m", "verify", "audit", str(run), "--json"], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert [c["verdict"] for c in json.loads(r.stdout)["checks"] if c["condition"] == 3] == ["holds"]


def test_a_mean_at_the_targets_value_meets_it_and_a_tie_is_not_ahead():
    # ten seeds' late successes in thirtieths summing to 8: the float mean is 0.7999999999999999
    lates = [1.0, 1.0, 17 / 30, 8 / 30, 1.0, 1.0, 10 / 30, 1.0, 1.0, 25 / 30]
    m = sum(lates) / len(lates)
    assert m < 0.8  # what the plain comparison saw
    assert star_comparison.at_least(m, 0.8)
    assert not star_comparison.at_least(0.79, 0.8)
    assert not star_comparison.ahead_of(m, 0.8) and star_comparison.ahead_of(0.81, m)
