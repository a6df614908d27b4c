"""The packages together: a real `star train` run (point twin, tiny budget) written by the star
CLI, read back and audited by the verify CLI, and its forward model bounded by reach."""

import json
import subprocess
import sys

import pytest

SMALL = [
    "--set", "controller.hidden=32,32", "--set", "tutor.hidden=32,32",
    "--set", "run.eval_every=500", "--set", "run.eval_episodes=2", "--set", "run.start_steps=300",
    "--set", "forward_model.min_pair_steps=2", "--set", "forward_model.stability_window=2",
]


@pytest.fixture(scope="module")
def star_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("int") / "run"
    cmd = [sys.executable, "-m", "star", "train", "--env", "PointMaze-v0", "--algo", "star", "--domain", "deeppoly",
           "--steps", "1000", "--seed", "0", "--out", str(out), *SMALL]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    return out


def test_verify_audits_a_star_run(star_run):
    r = subprocess.run([sys.executable, "-m", "verify", "audit", str(star_run), "--json"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode in (0, 1, 2), r.stderr  # 3 would mean verify cannot read what star wrote
    report = json.loads(r.stdout)
    conditions = {c["condition"] for c in report["checks"]}
    assert {1, 2, 4} <= conditions
    part = next(c for c in report["checks"] if c["condition"] == 1)
    assert part["verdict"] == "holds", part  # star's partitions cover psi-space, disjoint


def test_verify_pair_and_bounds_on_a_star_run(star_run):
    part = json.loads((star_run / "partition.json").read_text())
    r = subprocess.run([sys.executable, "-m", "verify", "pair", str(star_run), "--from", "0", "--to",
                        str(len(part["boxes"]) - 1)], capture_output=True, text=True, timeout=600)
    assert r.returncode in (0, 1, 2), r.stderr
    assert any(v in r.stdout for v in ("holds", "violated", "unknown"))
    d = part["dim"]
    box = json.dumps([[0.0, 1.0]] * d + [[0.0, 0.0]] * d + [[8.0, 8.0]] * d)
    r = subprocess.run([sys.executable, "-m", "verify", "bounds", str(star_run / "forward_model.pt"), "--box", box,
                        "--domain", "interval", "--domain", "zonotope", "--domain", "deeppoly"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "deeppoly" in r.stdout and "zonotope" in r.stdout
