import os
import pickle

import numpy as np
import pytest
import torch
from torch import nn

from reach import Network, NetworkFormatError
from reach.testing import random_network


def mlp():
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(3, 8), nn.ReLU(), nn.Sequential(nn.Linear(8, 8), nn.ReLU()), nn.Identity(), nn.Linear(8, 2))


def test_from_torch_matches_module_in_float32_and_float64():
    m = mlp()
    net = Network.from_torch(m)
    assert net.widths == [3, 8, 8, 2] and [l.relu for l in net.layers] == [True, True, False]
    x = torch.randn(100, 3)
    assert torch.equal(net(x), m(x))  # same float32 kernel, bit for bit
    assert torch.allclose(net(x.double()), m.double()(x.double()))


def test_from_torch_handles_relu_first_flatten_dropout_and_single_linear():
    m = nn.Sequential(nn.ReLU(), nn.Flatten(), nn.Linear(2, 2), nn.Dropout(0.5), nn.ReLU(), nn.ReLU())
    net = Network.from_torch(m.eval())
    x = torch.tensor([[-1.0, 2.0]])
    assert torch.allclose(net(x), m(x))
    assert len(Network.from_torch(nn.Linear(4, 1)).layers) == 1


def test_unsupported_layer_is_named():
    with pytest.raises(ValueError, match=r"unsupported layer '1' of type Tanh"):
        Network.from_torch(nn.Sequential(nn.Linear(2, 2), nn.Tanh()))
    with pytest.raises(ValueError, match="no Linear layer"):
        Network.from_torch(nn.Sequential(nn.ReLU()))


def test_shape_mismatch_in_torch_module_is_named():
    with pytest.raises(ValueError, match=r"layer '2' \(Linear 5 -> 1\) does not fit the previous layer's 4 outputs"):
        Network.from_torch(nn.Sequential(nn.Linear(2, 4), nn.ReLU(), nn.Linear(5, 1)))


def test_from_layers_and_its_errors():
    net = Network.from_layers([(np.eye(2), np.zeros(2)), (np.ones((1, 2)), np.zeros(1))])
    assert net(torch.tensor([[-1.0, 2.0]], dtype=torch.float64)).item() == 2.0
    with pytest.raises(ValueError, match=r"layer 0 has 2 outputs but layer 1 expects 3 inputs"):
        Network.from_layers([(np.eye(2), np.zeros(2)), (np.ones((1, 3)), np.zeros(1))])
    with pytest.raises(ValueError, match=r"layer 0 bias has shape \(3,\)"):
        Network.from_layers([(np.eye(2), np.zeros(3))])
    with pytest.raises(ValueError, match="must be 2-D"):
        Network.from_layers([(np.ones(2), np.zeros(2))])
    with pytest.raises(ValueError, match="non-finite"):
        Network.from_layers([(np.array([[np.nan]]), np.zeros(1))])
    with pytest.raises(ValueError, match=r"\(W, b\) pair"):
        Network.from_layers([np.eye(3)])
    with pytest.raises(ValueError, match="at least one"):
        Network([])


def test_input_dimension_is_checked_on_evaluation():
    with pytest.raises(ValueError, match="dimension 2 but the network expects 3"):
        Network.from_torch(mlp())(torch.zeros(2))


@pytest.mark.parametrize("suffix", [".pt", ".npz"])
def test_save_load_round_trip(tmp_path, suffix):
    net = random_network([4, 16, 3], seed=1)
    net.meta["psi_dims"] = [0, 1]
    path = tmp_path / f"model{suffix}"
    net.save(path)
    back = Network.load(path)
    assert [torch.equal(a.W, b.W) and torch.equal(a.b, b.b) and a.relu == b.relu for a, b in zip(net.layers, back.layers)]
    assert all(torch.equal(a.W, b.W) and torch.equal(a.b, b.b) for a, b in zip(net.layers, back.layers))
    if suffix == ".pt":
        assert back.meta == {"psi_dims": [0, 1]}
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]  # atomic: no leftovers


class Exploit:
    def __reduce__(self):
        return (os.system, ("touch /tmp/reach_pwned",))


def test_loading_a_pickle_with_code_never_runs_it(tmp_path):
    path = tmp_path / "model.pt"
    if os.path.exists("/tmp/reach_pwned"):
        os.unlink("/tmp/reach_pwned")
    torch.save({"format": "reach.Network", "x": Exploit()}, path)
    with pytest.raises(NetworkFormatError, match=str(path)):
        Network.load(path)
    raw = tmp_path / "raw.pkl"
    raw.write_bytes(pickle.dumps(Exploit()))
    with pytest.raises(NetworkFormatError, match="raw.pkl"):
        Network.load(raw)
    assert not os.path.exists("/tmp/reach_pwned")


def test_load_errors_name_the_file(tmp_path):
    with pytest.raises(NetworkFormatError, match="no such file"):
        Network.load(tmp_path / "missing.pt")
    with pytest.raises(NetworkFormatError, match="directory"):
        Network.load(tmp_path)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00garbage" * 10)
    with pytest.raises(NetworkFormatError, match="junk.pt"):
        Network.load(junk)
    other = tmp_path / "state.pt"
    torch.save(mlp().state_dict(), other)
    with pytest.raises(NetworkFormatError, match="not a reach network file"):
        Network.load(other)
    bad = tmp_path / "bad.pt"
    torch.save({"format": "reach.Network", "weights": [torch.zeros(2, 2)], "biases": [], "relu": [True]}, bad)
    with pytest.raises(NetworkFormatError, match="malformed"):
        Network.load(bad)
    npz = tmp_path / "obj.npz"
    np.savez(npz, W0=np.array([object()], dtype=object))
    with pytest.raises(NetworkFormatError, match="obj.npz"):
        Network.load(npz)


def test_with_spec_bounds_a_property_directly():
    net = random_network([2, 8, 3], seed=2)
    C = torch.tensor([[1.0, -1.0, 0.0]], dtype=torch.float64)
    spec = net.with_spec(C)
    x = torch.randn(10, 2, dtype=torch.float64)
    assert torch.allclose(spec(x), net(x) @ C.T)
    assert spec.layers[-1].evaluated is False
    with pytest.raises(ValueError, match=r"shape \(k, 3\)"):
        net.with_spec(torch.ones(1, 2))


def test_to_torch_round_trip():
    net = random_network([3, 5, 2], seed=3)
    m = net.to_torch(torch.float64)
    x = torch.randn(7, 3, dtype=torch.float64)
    assert torch.allclose(m(x), net(x))
