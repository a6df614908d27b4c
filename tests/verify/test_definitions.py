"""verify.definitions: the exact partition check, distinct goals and the exact reward epsilon."""

import math

import torch

from reach import Box
from verify.definitions import abstract_trajectory, distinct_goals, forward_input_box, partition_check, reward_epsilon

LOW, HIGH = torch.tensor([0.0, 0.0]), torch.tensor([2.0, 2.0])


def boxes(*bs):
    return Box([b[0] for b in bs], [b[1] for b in bs])


def test_a_grid_partition_holds_and_shared_faces_are_not_overlaps():
    p = partition_check(boxes(([0, 0], [1, 2]), ([1, 0], [2, 1]), ([1, 1], [2, 2])), LOW, HIGH)
    assert p.holds and not p.overlaps and p.gap is None


def test_overlap_is_named_with_its_region():
    p = partition_check(boxes(([0, 0], [1.5, 2]), ([1, 0], [2, 2])), LOW, HIGH)
    assert not p.holds and [(i, j) for i, j, _ in p.overlaps] == [(0, 1)]
    region = p.overlaps[0][2]
    assert region.lower.tolist() == [1.0, 0.0] and region.upper.tolist() == [1.5, 2.0]
    assert "boxes 0 and 1 overlap" in p.describe()


def test_gap_is_found_exactly_even_when_volumes_would_round():
    # three boxes leave a hole of width 2^-40 in x: volume arithmetic could miss it, the sweep does not
    h = 2.0 ** -40
    p = partition_check(boxes(([0, 0], [1, 2]), ([1 + h, 0], [2, 1]), ([1, 1], [2, 2])), LOW, HIGH)
    assert not p.holds and p.gap is not None
    assert p.gap.lower.tolist() == [1.0, 0.0] and p.gap.upper.tolist() == [1 + h, 1.0]
    assert "no box covers" in p.describe()


def test_box_outside_psi_space_is_reported():
    p = partition_check(boxes(([0, 0], [1, 2]), ([1, 0], [2.5, 2])), LOW, HIGH)
    assert not p.holds and p.outside == [(1, 0)]


def test_repeated_goal_partitions_violate_condition_2():
    assert distinct_goals([0, 1, 2]) == []
    assert distinct_goals([0, 1, 0, 2, 1, 0]) == [(0, 2, 0), (1, 4, 1)]


def test_forward_input_box_fixes_the_target_corners():
    b = forward_input_box(Box([0.0, 0.0], [1.0, 1.0]), Box([2.0, 3.0], [4.0, 5.0]))
    assert b.lower.tolist() == [0, 0, 2, 3, 4, 5] and b.upper.tolist() == [1, 1, 2, 3, 4, 5]


def test_reward_epsilon_is_exact_on_a_box():
    box = Box([0.0, 0.0], [1.0, 1.0])
    rb = reward_epsilon(box, [3.0, 0.5], g_m=[0.5, 0.5])
    far = math.hypot(3.0, 0.5)
    assert math.isclose(rb.r_range[0], -far) and math.isclose(rb.r_range[1], -2.0)
    assert math.isclose(rb.epsilon, far - 2.5, rel_tol=1e-12) and rb.epsilon >= far - 2.5
    # attained: the farthest corner (0, 0) or (0, 1) is at reward -far, g_m at -2.5
    pts = box.sample(2000, torch.Generator().manual_seed(0))
    r = -torch.linalg.vector_norm(torch.tensor([3.0, 0.5]) - pts, dim=-1)
    assert float((r + 2.5).abs().max()) <= rb.epsilon
    assert reward_epsilon(box, [0.5, 0.5]).epsilon == math.hypot(0.5, 0.5)  # goal inside: r_max = 0


def test_abstract_trajectory_collapses_consecutive_repeats_only():
    assert abstract_trajectory([3, 1, 1, 1]) == [3, 1]
    assert abstract_trajectory([0, 0, 1, 0]) == [0, 1, 0]
    assert abstract_trajectory([]) == []
    assert distinct_goals(abstract_trajectory([3, 1, 1, 1])) == []
    assert distinct_goals(abstract_trajectory([0, 0, 1, 1, 0])) == [(0, 2, 0)]


def test_reward_epsilon_uses_the_goal_coordinates_only():
    """Cam's psi is (x, y, cos h, sin h) while its task goal is (x, y): the heading is no part
    of the reward."""
    box4 = Box([0.0, 0.0, -1.0, -1.0], [2.0, 2.0, 1.0, 1.0])
    box2 = Box([0.0, 0.0], [2.0, 2.0])
    a = reward_epsilon(box4, [3.0, 1.0], [1.0, 1.0, 0.5, -0.5])
    b = reward_epsilon(box2, [3.0, 1.0], [1.0, 1.0])
    assert a.epsilon == b.epsilon and a.r_range == b.r_range


def test_ratio_volumes_split_g_i_by_leaf_verdict():
    """F_k(psi, G_j) = psi (identity on the psi part, as ReLU(x) - ReLU(-x)): from G_i = [0, 2]^2
    toward G_j = [0, 1] x [0, 2], half of G_i reaches and half does not; the fractions of V(G_i)
    per leaf verdict sum to 1 over many leaves."""
    from reach import Network
    from verify.definitions import pairwise_reachability

    d = 2
    W1 = torch.zeros(2 * d, 3 * d, dtype=torch.float64)
    W1[:d, :d] = torch.eye(d)
    W1[d:, :d] = -torch.eye(d)
    W2 = torch.cat([torch.eye(d), -torch.eye(d)], dim=1).double()
    net = Network.from_layers([(W1, torch.zeros(2 * d)), (W2, torch.zeros(d))])
    r = pairwise_reachability(net, Box([0.0, 0.0], [2.0, 2.0]), Box([0.0, 0.0], [1.0, 2.0]), "interval")
    assert r.verdict == "violated"
    assert math.isclose(sum(r.volumes.values()), 1.0, rel_tol=1e-9)
    assert r.volumes.get("reach", 0.0) >= 0.4 and r.volumes.get("no_reach", 0.0) >= 0.4


def test_condition_3_pairs_are_the_moving_decisions_start_to_target_each_once():
    from verify.definitions import commander_transitions, consecutive_goals

    # a target re-issued over two k-step windows is one pair; staying in the goal's box is none
    assert commander_transitions([0, 0, 1, 2, 2], [1, 1, 2, 2, 2]) == [(0, 1), (1, 2)]
    assert commander_transitions([3, 3], [3, 3]) == []
    # the older reading misses the first move and pairs goals the state was never between
    assert consecutive_goals(abstract_trajectory([1, 1, 2, 2, 2])) == [(1, 2)]
    assert commander_transitions([1, 1, 2, 3], [0, 0, 3, 3]) == [(1, 0), (2, 3)]
    assert consecutive_goals(abstract_trajectory([0, 0, 3, 3])) == [(0, 3)]
