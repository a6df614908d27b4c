"""`Interval(compile=True)`: the eager formulas through torch.compile. Its bounds are the eager
bounds bit for bit (inductor's CPU code keeps IEEE semantics: reach/domains/interval.py,
`compile_ok`), so the eager soundness argument and tests carry over; these tests check exactly
that, on the benchmark's networks, and check the compiled bounds against sampled, vertex and
gradient-searched points in float32 and float64 too. Where compilation is refused or fails, the
eager code runs."""

import warnings

import pytest
import torch

from reach import Box, bounds, get_domain
from reach.domains import interval as interval_module
from reach.network import Network
from reach.testing import check_sound, random_network

pytestmark = pytest.mark.skipif(interval_module.compile_ok() is not None,
                                reason=f"torch.compile refused here: {interval_module.compile_ok()}")

NETWORKS = {"15-32-32-5": [15, 32, 32, 5], "5-(6x50)-5": [5, 50, 50, 50, 50, 50, 50, 5]}


def _tensors(result):
    return [result.output.lower, result.output.upper, result.output.empty, result.input.lower, result.input.upper] + [
        t for pair in result.layer_bounds for t in pair]


def _batch(n_in, batch, seed):
    g = torch.Generator().manual_seed(seed)
    c = torch.randn(batch, n_in, generator=g, dtype=torch.float64)
    hw = torch.rand(batch, n_in, generator=g, dtype=torch.float64) * 0.3
    hw[::5] = 0.0  # zero-width boxes
    return Box(c - hw, c + hw)


@pytest.mark.parametrize("sound", [True, False])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("name", list(NETWORKS))
def test_compiled_interval_is_the_eager_computation_bit_for_bit(name, dtype, sound):
    net = random_network(NETWORKS[name], seed=3)
    eager, compiled = (get_domain("interval", sound=sound, dtype=dtype, compile=c) for c in (False, True))
    for batch in (1, 333, 2048):  # one box is a graph of its own; 333 and 2048 share the dynamic one
        box = _batch(net.input_dim, batch, seed=batch)
        a, b = eager.run(net, box), compiled.run(net, box)
        assert len(a.layer_bounds) == len(b.layer_bounds)
        for x, y in zip(_tensors(a), _tensors(b)):
            assert x.dtype == y.dtype and torch.equal(x, y), (name, dtype, sound, batch)


def test_compiled_interval_keeps_batch_shapes_empty_boxes_and_a_final_relu():
    W1, W2 = torch.randn(6, 3, dtype=torch.float64), torch.randn(2, 6, dtype=torch.float64)
    net = Network.from_layers([(W1, torch.zeros(6, dtype=torch.float64)), (W2, torch.ones(2, dtype=torch.float64))],
                              relu_last=True)
    lo = torch.randn(4, 5, 3, dtype=torch.float64)
    hi = lo + 0.2
    empty = torch.zeros(4, 5, dtype=torch.bool)
    empty[1, 2] = True  # an empty box in the batch (its bounds are placeholders)
    box = Box(lo, hi, empty=empty)
    a, b = bounds(net, box, "interval"), bounds(net, box, "interval", compile=True)
    assert b.lower.shape == (4, 5, 2) and bool(b.empty[1, 2]) and int(b.empty.sum()) == 1
    assert torch.equal(a.lower, b.lower) and torch.equal(a.upper, b.upper) and (b.lower >= 0).all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("name", list(NETWORKS))
def test_compiled_interval_is_sound_on_sampled_vertex_and_gradient_points(name, dtype):
    net = random_network(NETWORKS[name], seed=7)
    g = torch.Generator().manual_seed(1)
    for c in torch.randn(3, net.input_dim, generator=g, dtype=torch.float64):
        for hw in (1e-3, 0.5):
            r = check_sound(net, Box(c - hw, c + hw), "interval", dtype=dtype, compile=True, samples=512,
                            pgd_starts=4, pgd_steps=20)
            assert r.ok, f"{r}; input {r.input.tolist()} bounds {r.bounds}"


def test_a_refused_or_failing_compilation_runs_the_eager_code(monkeypatch):
    net = random_network([4, 9, 3], seed=0)
    box = _batch(4, 64, seed=0)
    want = bounds(net, box, "interval")
    import torch._inductor.config as inductor_config
    monkeypatch.setattr(inductor_config.cpp, "enable_unsafe_math_opt_flag", True)
    assert "unsafe_math" in interval_module.compile_ok()
    got = bounds(net, box, "interval", compile=True)
    assert torch.equal(got.lower, want.lower) and torch.equal(got.upper, want.upper)
    monkeypatch.setattr(inductor_config.cpp, "enable_unsafe_math_opt_flag", False)

    def broken(*args, **kwargs):  # what a machine without a C++ compiler raises at the first call
        raise RuntimeError("InvalidCxxCompiler: No working C++ compiler found")

    monkeypatch.setattr(interval_module, "_compiled", broken)
    monkeypatch.setattr(interval_module, "_compiled_keys", set())
    monkeypatch.setattr(interval_module, "_compile_failed", None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        got = bounds(net, box, "interval", compile=True)
        again = bounds(net, box, "interval", compile=True)
    assert torch.equal(got.lower, want.lower) and torch.equal(again.upper, want.upper)
    said = [str(w.message) for w in caught if "compile=True" in str(w.message)]
    assert len(said) == 1 and "No working C++ compiler" in said[0]  # warned once, then eager silently
    assert "compilation failed" in interval_module.compile_ok()


def test_compile_must_be_a_bool():
    with pytest.raises(TypeError, match="compile must be True or False, got 'yes'"):
        get_domain("interval", compile="yes")
