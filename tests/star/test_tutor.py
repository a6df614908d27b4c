import torch

from star.tutor import off_policy_correction


def _policy(n_obs, d):
    # The Controller's action is the relative goal itself (its first d input dims after obs).
    return lambda x: x[:, n_obs:n_obs + d]


def test_correction_picks_the_candidate_that_explains_the_actions():
    torch.manual_seed(0)
    B, l, n, d = 4, 5, 3, 2
    psi_idx = torch.tensor([0, 1])
    scale = torch.tensor([10.0, 10.0])
    obs = torch.zeros(B, n)
    true_goal = torch.tensor([[3.0, -2.0]]).repeat(B, 1)
    seq_obs = torch.zeros(B, l, n)
    seq_act = (true_goal[:, None] - seq_obs[..., :2]).clone()  # actions aimed at the true goal
    next_obs = torch.zeros(B, n)
    next_obs[:, :2] = true_goal  # the achieved displacement is the true goal
    stored = torch.tensor([[-8.0, 8.0]]).repeat(B, 1)  # a stale subgoal
    out = off_policy_correction(_policy(n, d), psi_idx, obs, next_obs, stored, seq_obs, seq_act, scale)
    assert torch.allclose(out, true_goal)


def test_correction_keeps_the_original_when_it_is_best():
    B, l, n, d = 3, 4, 2, 2
    psi_idx = torch.tensor([0, 1])
    scale = torch.tensor([10.0, 10.0])
    obs = torch.zeros(B, n)
    goal = torch.tensor([[5.0, 5.0]]).repeat(B, 1)
    seq_obs = torch.zeros(B, l, n)
    seq_act = goal[:, None].repeat(1, l, 1)
    next_obs = torch.full((B, n), -3.0)  # achieved displacement far from the explaining goal
    out = off_policy_correction(_policy(n, d), psi_idx, obs, next_obs, goal, seq_obs, seq_act, scale,
                                n_samples=8, generator=torch.Generator().manual_seed(1))
    assert torch.allclose(out, goal)
