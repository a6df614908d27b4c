"""A STAR run directory built in the test session (until `star` writes real ones).

psi-space is [0, 4] x [0, 1], partitioned into four unit boxes G_0..G_3 along x. The synthetic
k-step dynamics move a state towards the target box's centre c: s' = c + 0.2 (s - c). A small
torch MLP learns them from samples and is saved as the forward model. So G_i -> G_{i+1} holds
(|s' - c| <= 0.2 * 1.5 = 0.3 < 0.5 in x), while G_0 -> G_3 is violated (up to 0.2 * 3.5 = 0.7).
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from reach import Network

REPO = Path(__file__).resolve().parents[2]
LOW, HIGH = [0.0, 0.0], [4.0, 1.0]
BOXES = [{"lower": [float(i), 0.0], "upper": [float(i + 1), 1.0]} for i in range(4)]


def dynamics(s, lo, hi):
    c = (lo + hi) / 2
    return c + 0.2 * (s - c)


def train_forward_model(steps: int = 400, seed: int = 0) -> Network:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny batches: extra threads only contend (13 s instead of 0.4 s on 2 busy cores)
    try:
        return _train(steps, seed)
    finally:
        torch.set_num_threads(threads)


def _train(steps: int, seed: int) -> Network:
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    m = torch.nn.Sequential(torch.nn.Linear(6, 32), torch.nn.ReLU(), torch.nn.Linear(32, 32), torch.nn.ReLU(),
                            torch.nn.Linear(32, 2))
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    lo_all = torch.tensor([b["lower"] for b in BOXES])
    hi_all = torch.tensor([b["upper"] for b in BOXES])
    for _ in range(steps):
        s = torch.rand(256, 2, generator=g) * torch.tensor([4.0, 1.0])
        k = torch.randint(0, 4, (256,), generator=g)
        lo, hi = lo_all[k], hi_all[k]
        loss = ((m(torch.cat([s, lo, hi], 1)) - dynamics(s, lo, hi)) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return Network.from_torch(m)


def write_run(path: Path, net: Network, boxes=BOXES, episodes=None) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    (path / "config.json").write_text(json.dumps({"env": "synthetic", "k": 1}))
    (path / "partition.json").write_text(json.dumps(
        {"dim": 2, "names": ["x", "y"], "low": LOW, "high": HIGH, "boxes": boxes}))
    net.save(path / "forward_model.pt")
    episodes = episodes if episodes is not None else [
        {"goals": [0, 1, 2, 3], "final_state_psi": [3.6, 0.5], "task_goal": [3.5, 0.5]}]
    (path / "goal_sequences.json").write_text(json.dumps({"episodes": episodes}))
    return path


@pytest.fixture(scope="session")
def forward_model() -> Network:
    return train_forward_model()


@pytest.fixture
def run_dir(tmp_path, forward_model) -> Path:
    return write_run(tmp_path / "run", forward_model)


def verify_cli(*args, timeout=120):
    """The console script `verify` (= verify.cli:main), run as a separate process."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "verify", *map(str, args)], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout, env=env)
