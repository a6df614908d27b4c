"""benchmarks/star_face_states.py: stored states on internal box faces, per run."""
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import star_face_states  # noqa: E402


def _run(tmp_path, psi, psi_next, snapshot_boxes=None):
    run = tmp_path / "PointFall-v0-star-s0"
    run.mkdir()
    arr = lambda a: {"__ndarray__": torch.tensor(a, dtype=torch.float64)}
    store = {"psi": arr(psi + [[0.0, 0.0]]), "psi_next": arr(psi_next + [[0.0, 0.0]]), "size": len(psi), "ptr": len(psi)}
    torch.save({"agent": {"store": store}}, run / "checkpoint.pt")
    part = lambda boxes: json.dumps({"dim": 2, "names": ["x", "z"], "low": [0, 0], "high": [8, 6],
                                     "boxes": [{"lower": lo, "upper": hi} for lo, hi in boxes]})
    (run / "partition.json").write_text(part([([0, 0], [8, 3]), ([0, 3], [8, 6])]))
    if snapshot_boxes:
        (run / "snapshots" / "step_000005000").mkdir(parents=True)
        (run / "snapshots" / "step_000005000" / "partition.json").write_text(part(snapshot_boxes))
    return run


def test_states_on_a_face_of_a_snapshot_box_are_counted(tmp_path, capsys):
    snap = [([0, 0], [8, 3]), ([0, 3], [8, 4.5]), ([0, 4.5], [8, 6])]  # z cut at 4.5 once
    run = _run(tmp_path, [[1.0, 4.5], [2.0, 4.5]], [[3.0, 0.5], [5.0, 4.5]], snap)
    n, faces, hits = star_face_states.face_states(run)
    assert n == 4 and faces == 2 and hits == {(1, 4.5): 3}  # the outer faces (0, 8, 6) are not internal
    assert star_face_states.main([str(run)]) == 0
    assert "psi[1] = 4.5: 3" in capsys.readouterr().out


def test_no_state_on_a_face_and_a_bad_folder(tmp_path, capsys):
    run = _run(tmp_path, [[1.0, 4.5]], [[3.0, 0.5]])
    assert star_face_states.face_states(run)[2] == {}
    assert star_face_states.main([str(run)]) == 0 and "on a face: none" in capsys.readouterr().out
    assert star_face_states.main([str(tmp_path)]) == 2
    assert "not a finished STAR/GARA run" in capsys.readouterr().err
