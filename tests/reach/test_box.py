import math

import numpy as np
import pytest
import torch

from reach import Box


def box2():
    return Box([0.0, -1.0], [2.0, 1.0])  # float64


# ------------------------------------------------------------------ construction and errors
def test_lists_and_arrays_become_float64():
    b = Box([0, 1], np.array([1.0, 2.0]))
    assert b.dtype == torch.float64 and b.dim == 2 and b.batch_shape == ()


def test_shape_mismatch_is_named():
    with pytest.raises(ValueError, match=r"shape \(2,\).*shape \(3,\)"):
        Box([0.0, 0.0], [1.0, 1.0, 1.0])


def test_inverted_bounds_name_first_bad_index_and_values():
    with pytest.raises(ValueError, match=r"lower\[1, 0\] = 3.0 > upper\[1, 0\] = 2.0"):
        Box([[0.0, 0.0], [3.0, 0.0]], [[1.0, 1.0], [2.0, 1.0]])


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_values_are_rejected(bad):
    with pytest.raises(ValueError, match=r"lower\[1\] = .* is not finite"):
        Box([0.0, bad], [1.0, 1.0])
    with pytest.raises(ValueError, match=r"upper\[0\] = .* is not finite"):
        Box([0.0, 0.0], [bad, 1.0])


def test_scalars_and_zero_dimension_are_rejected():
    with pytest.raises(ValueError, match="at least one dimension"):
        Box(0.0, 1.0)
    with pytest.raises(ValueError, match="dimension n"):
        Box(torch.zeros(3, 0), torch.zeros(3, 0))


def test_negative_radius_rejected():
    with pytest.raises(ValueError, match="negative"):
        Box.from_center_radius([0.0], [-1.0])


# ------------------------------------------------------------------ geometry
def test_center_width_volume():
    b = box2()
    assert torch.equal(b.center, torch.tensor([1.0, 0.0]))
    assert torch.equal(b.width, torch.tensor([2.0, 2.0]))
    assert b.volume().item() == 4.0
    assert b.log_volume().item() == pytest.approx(math.log(4.0))


def test_log_volume_does_not_underflow_in_30_dims():
    b = Box(torch.zeros(30), torch.full((30,), 1e-12))
    assert b.volume().item() == 0.0  # underflows, as documented
    assert b.log_volume().item() == pytest.approx(30 * math.log(1e-12))


def test_intersection_and_explicit_empty():
    a = Box(torch.tensor([[0.0, 0.0], [0.0, 0.0]]), torch.tensor([[2.0, 2.0], [1.0, 1.0]]))
    b = Box(torch.tensor([[1.0, 1.0], [2.0, 0.0]]), torch.tensor([[3.0, 3.0], [3.0, 1.0]]))
    c = a.intersect(b)
    assert torch.equal(c.empty, torch.tensor([False, True]))
    assert torch.equal(c[0].lower, torch.tensor([1.0, 1.0])) and torch.equal(c[0].upper, torch.tensor([2.0, 2.0]))
    assert torch.equal(c.volume(), torch.tensor([1.0, 0.0]))
    assert c.log_volume()[1].item() == -math.inf
    assert not c[1].contains(torch.tensor([2.0, 0.5])).item()  # empty holds no point
    assert (c[1].lower <= c[1].upper).all()


def test_contains_points_and_boxes():
    b = box2()
    pts = torch.tensor([[0.0, -1.0], [2.0, 1.0], [2.0000001, 0.0], [1.0, 1.5]], dtype=torch.float64)
    assert b.contains(pts).tolist() == [True, True, False, False]
    assert b.contains(Box([0.5, 0.0], [1.0, 0.5])).item()
    assert not b.contains(Box([0.5, 0.0], [2.5, 0.5])).item()
    with pytest.raises(ValueError, match="dimension 3"):
        b.contains(torch.zeros(3))


def test_inclusion_ratio_hand_cases():
    b = box2()  # volume 4
    other = Box([1.0, 0.0], [3.0, 2.0])  # volume 4, overlap [1,2]x[0,1] = 1
    assert b.inclusion_ratio(other).item() == pytest.approx(0.25)
    assert other.inclusion_ratio(b).item() == pytest.approx(0.25)
    assert b.inclusion_ratio(Box([5.0, 5.0], [6.0, 6.0])).item() == 0.0
    assert b.inclusion_ratio(b).item() == 1.0
    # flat `other`: the ratio is taken over its non-flat dims; flat coordinates must be inside
    assert b.inclusion_ratio(Box([1.0, 0.0], [3.0, 0.0])).item() == pytest.approx(0.5)
    assert b.inclusion_ratio(Box([1.0, 5.0], [3.0, 5.0])).item() == 0.0
    assert b.inclusion_ratio(Box.point([1.0, 0.0])).item() == 1.0


def test_inclusion_ratio_high_dimension_no_underflow():
    a = Box(torch.zeros(30), torch.full((30,), 1e-12))
    half = Box(torch.zeros(30), torch.cat([torch.full((1,), 0.5e-12), torch.full((29,), 1e-12)]))
    assert a.inclusion_ratio(half).item() == pytest.approx(1.0)
    assert half.inclusion_ratio(a).item() == pytest.approx(0.5)


def test_split_midpoint_and_at_and_batched_dims():
    left, right = box2().split(0)
    assert torch.equal(left.upper, torch.tensor([1.0, 1.0])) and torch.equal(right.lower, torch.tensor([1.0, -1.0]))
    assert (left.volume() + right.volume()).item() == box2().volume().item()
    left, right = box2().split(1, at=0.25)
    assert left.upper[1].item() == 0.25 == right.lower[1].item()
    batch = Box(torch.zeros(3, 2), torch.ones(3, 2))
    l, r = batch.split(torch.tensor([0, 1, 0]))
    assert l.upper.tolist() == [[0.5, 1.0], [1.0, 0.5], [0.5, 1.0]]
    assert torch.equal(r.lower, torch.tensor([[0.5, 0.0], [0.0, 0.5], [0.5, 0.0]]))


def test_split_errors():
    with pytest.raises(ValueError, match="out of range"):
        box2().split(2)
    with pytest.raises(ValueError, match="outside the box"):
        box2().split(0, at=3.0)


def test_sample_stays_inside_and_is_seeded():
    b = Box(torch.tensor([[0.0, 1e8], [-1.0, -1.0]]), torch.tensor([[1e-300, 1e8 + 1], [1.0, 1.0]]))
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    s = b.sample(1000, g1)
    assert s.shape == (2, 1000, 2)
    assert b.contains(s.transpose(0, 1)).all()
    assert torch.equal(s, b.sample(1000, g2))
    with pytest.raises(ValueError, match="n must be >= 0"):
        b.sample(-1)


def test_vertices():
    v = box2().vertices()
    assert v.shape == (4, 2)
    assert {tuple(x) for x in v.tolist()} == {(0.0, -1.0), (2.0, -1.0), (0.0, 1.0), (2.0, 1.0)}
    with pytest.raises(ValueError, match="too many"):
        Box(torch.zeros(21), torch.ones(21)).vertices()


def test_json_round_trip_keeps_float64_exactly():
    g = torch.Generator().manual_seed(0)
    lo = torch.randn(5, 3, generator=g, dtype=torch.float64)
    b = Box(lo, lo + torch.rand(5, 3, generator=g, dtype=torch.float64) / 3)
    b2 = Box.from_json(b.to_json())
    assert b2 == b
    e = b.intersect(Box(lo + 10, lo + 11))
    assert Box.from_json(e.to_json()) == e  # the empty mask survives
    b32 = Box(torch.tensor([0.1], dtype=torch.float32), torch.tensor([0.2], dtype=torch.float32))
    assert Box.from_json(b32.to_json()) == b32


def test_json_errors():
    with pytest.raises(ValueError, match="not valid JSON"):
        Box.from_json("{")
    with pytest.raises(ValueError, match="'lower' and 'upper'"):
        Box.from_json('{"lower": [0]}')
    with pytest.raises(ValueError, match="not finite"):
        Box.from_json('{"lower": [NaN], "upper": [1]}')
    with pytest.raises(ValueError, match="dtype"):
        Box.from_json('{"lower": [0], "upper": [1], "dtype": "int8"}')


def test_to_float32_rounds_outward():
    b = Box(torch.tensor([0.1], dtype=torch.float64), torch.tensor([0.2], dtype=torch.float64))
    b32 = b.to(torch.float32)
    assert b32.lower.double().item() <= 0.1 and b32.upper.double().item() >= 0.2


def test_indexing_and_stack():
    b = Box(torch.zeros(4, 2), torch.ones(4, 2))
    assert b[1:3].batch_shape == (2,)
    assert Box.stack([b, box2()]).batch_shape == (5,)
    with pytest.raises(TypeError):
        box2()[0]
    with pytest.raises(TypeError, match="selects boxes of the batch"):
        b[..., :1]
    with pytest.raises(TypeError, match="selects boxes of the batch"):
        b[0, 1]
