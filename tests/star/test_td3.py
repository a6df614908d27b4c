import numpy as np
import torch

from star.config import TD3Config
from star.td3 import TD3, TwinCritic


def test_twin_critic_is_two_independent_mlps():
    c = TwinCritic(5, (7, 6))
    x = torch.randn(4, 5)
    q = c(x)
    assert q.shape == (2, 4, 1)
    for h in range(2):
        y = x
        for i, (W, b) in enumerate(zip(c.weights, c.biases)):
            y = y @ W[h] + b[h]
            if i < len(c.weights) - 1:
                y = torch.relu(y)
        assert torch.allclose(q[h], y, atol=1e-6)
    assert torch.allclose(c(x, heads=1)[0], q[0])


def test_buffer_is_preallocated_and_sampling_reuses_tensors():
    t = TD3(3, 1, 1.0, TD3Config(hidden=(8,), batch_size=4, buffer_size=10))
    ptrs = {k: v.data_ptr() for k, v in t.buffer.data.items()}
    for i in range(15):
        t.buffer.add(x=np.full(3, i), a=[0.0], r=[float(i)], x2=np.zeros(3), done=[0.0])
    assert t.buffer.size == 10 and t.buffer.ptr == 5
    assert {k: v.data_ptr() for k, v in t.buffer.data.items()} == ptrs
    b1 = t.buffer.sample()
    p = b1["x"].data_ptr()
    assert t.buffer.sample()["x"].data_ptr() == p
    assert t.buffer.data["r"].min() == 5.0  # the oldest five were overwritten
    assert t.buffer.data["x"].dtype == torch.float32


def test_td3_learns_a_one_step_bandit():
    torch.manual_seed(0)
    cfg = TD3Config(hidden=(32, 32), batch_size=64, buffer_size=2000, actor_lr=1e-3, gamma=0.0)
    t = TD3(1, 1, 1.0, cfg)
    rng = np.random.default_rng(0)
    for _ in range(1000):
        a = rng.uniform(-1, 1, 1)
        t.buffer.add(x=[0.0], a=a, r=[-(a[0] - 0.5) ** 2], x2=[0.0], done=[1.0])
    for _ in range(600):
        t.update()
    assert abs(t.act(np.array([0.0]))[0] - 0.5) < 0.15
