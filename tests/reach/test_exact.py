"""exact_bounds: the MILP reference range, attained by its witnesses, inside every sound domain."""

import pytest
import torch

import reach

pytest.importorskip("scipy")

from tests.reach.test_lp import random_box, random_net  # noqa: E402

CASES = [([2, 6, 1], 0), ([3, 8, 8, 2], 1), ([4, 10, 6, 3], 2), ([2, 3, 3, 3, 2], 4)]


@pytest.fixture(scope="module", params=CASES, ids=lambda c: "-".join(map(str, c[0])))
def case(request):
    widths, seed = request.param
    net, box = random_net(widths, seed), random_box(widths[0], seed)
    return net, box, reach.exact_bounds(net, box)


def test_exact_is_attained_by_its_witness_inputs(case):
    net, box, ex = case
    assert ex.lower_witness.shape == ex.upper_witness.shape == (net.output_dim, net.input_dim)
    assert box.contains(ex.lower_witness).all() and box.contains(ex.upper_witness).all()
    j = torch.arange(net.output_dim)
    # equal up to float64 evaluation order (a batch of another size may sum in another order)
    assert torch.allclose(net(ex.lower_witness)[j, j], ex.lower, rtol=1e-12, atol=1e-14)
    assert torch.allclose(net(ex.upper_witness)[j, j], ex.upper, rtol=1e-12, atol=1e-14)


def test_exact_is_proved_by_the_solver_to_its_tolerance(case):
    net, box, ex = case
    assert (ex.solver_lower <= ex.lower).all() and (ex.upper <= ex.solver_upper).all()
    assert ex.gap <= 1e-5 * (1 + float(torch.maximum(ex.lower.abs(), ex.upper.abs()).max()))


@pytest.mark.parametrize("domain", ["lp", "deeppoly+lp", "deeppoly", "zonotope", "interval"])
def test_exact_is_inside_every_sound_domain(case, domain):
    net, box, ex = case
    out = reach.bounds(net, box, domain)
    assert out.contains(ex).item()  # attained values: a sound bound must hold them, no tolerance
    tol = 1e-6 * (1 + out.upper.abs().max())
    assert (out.lower <= ex.solver_lower + tol).all() and (ex.solver_upper <= out.upper + tol).all()


def test_exact_is_below_every_sample():
    net, box = random_net([2, 8, 8, 1], 21), random_box(2, 21, radius=2.0)
    ex = reach.exact_bounds(net, box)
    y = net(box.sample(20000, generator=torch.Generator().manual_seed(0)))
    assert (ex.lower <= y.min(0).values).all() and (y.max(0).values <= ex.upper).all()
    # and the sampled range comes close to it (a 2-D box is densely sampled)
    assert (y.min(0).values - ex.lower).max() < 0.05 * (ex.upper - ex.lower).max()


def test_exact_equals_deeppoly_when_no_neuron_is_unstable():
    net = random_net([3, 6, 2], 6, shift={0: 50.0})
    box = random_box(3, 6, radius=0.3)
    ex, dp = reach.exact_bounds(net, box), reach.bounds(net, box, "deeppoly")
    assert ex.stats["unstable"] == 0
    assert torch.allclose(ex.lower, dp.lower, atol=1e-6) and torch.allclose(ex.upper, dp.upper, atol=1e-6)


def test_exact_refuses_networks_beyond_the_size_limit():
    net, box = random_net([3, 8, 8, 2], 1), random_box(3, 1)
    with pytest.raises(ValueError, match=r"unstable neurons over this box, above the limit of 2"):
        reach.exact_bounds(net, box, max_unstable=2)


def test_a_batch_of_one_box_gives_the_same_exact_range():
    net, box = random_net([3, 8, 8, 2], 1), random_box(3, 1)
    one = reach.exact_bounds(net, box, bigm="deeppoly")
    batched = reach.exact_bounds(net, reach.Box(box.lower.unsqueeze(0), box.upper.unsqueeze(0)), bigm="deeppoly")
    assert torch.equal(batched.lower, one.lower) and torch.equal(batched.upper, one.upper)
    assert batched.lower.shape == (net.output_dim,)
    with pytest.raises(ValueError, match=r"exact_bounds: box must be one box.*\(2, 3\)"):
        reach.exact_bounds(net, reach.Box.stack([box, box]))


def test_highs_prints_nothing(capfd):
    """HiGHS writes its log from C, past sys.stdout: captured at the file descriptor. A time limit
    too short to finish is included (HiGHS reports why it stopped)."""
    net, box = random_net([4, 10, 6, 3], 2), random_box(4, 2)
    reach.exact_bounds(net, box, bigm="deeppoly")
    with pytest.raises(RuntimeError, match="HiGHS did not solve"):
        reach.exact_bounds(net, box, bigm="deeppoly", time_limit=1e-9)
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_a_line_highs_prints_whatever_its_options_stays_off_stdout(capfd, monkeypatch):
    """Some HiGHS releases printf debug lines with every log option off (HiGHS issue 2734:
    "degeneracy? not possible to find non-active constraint to leave basis"); the stand-in
    solver prints one from Python at fd 1 and one from C, and neither reaches stdout."""
    import ctypes
    import os

    import scipy.optimize

    real, libc = scipy.optimize.milp, ctypes.CDLL(None)

    def noisy(*args, **kwargs):
        os.write(1, b"degeneracy? from fd 1\n")
        libc.printf(b"degeneracy? from C stdio\n")
        return real(*args, **kwargs)

    monkeypatch.setattr(scipy.optimize, "milp", noisy)
    net, box = random_net([2, 6, 1], 0), random_box(2, 0)
    print("before", flush=True)
    ex = reach.exact_bounds(net, box, bigm="deeppoly")
    print("after", flush=True)
    out, err = capfd.readouterr()
    assert out == "before\nafter\n" and err == ""
    assert (ex.lower <= ex.upper).all()
