"""The Tutor: TD3 choosing a subgoal in psi-space every l steps, conditioned on a context.

In STAR the context is the Commander's target box (lower, upper) and the reward
-||psi(s_{t+l}) - Center(G)|| (paper Sec. 3.1); HIRO's high level is the same class with the task
goal as context and the extrinsic reward summed over the window. The action is a subgoal
relative to psi(s_t), in [-subgoal_scale, subgoal_scale].

HIRO's off-policy correction (Nachum et al., 2018): when a batch is sampled, each stored subgoal
is replaced by the candidate that makes the Controller's stored actions most likely under its
current policy (Gaussian log-likelihood, i.e. smallest squared error): the original subgoal, the
achieved displacement psi(s_{t+l}) - psi(s_t), and samples around the latter.

Hindsight target boxes (`tutor.relabel`, ours; STAR only): the Tutor's reward depends on the
window's end state and its target box alone, and the levels below never see the box, so a stored
window is an equally true sample for any other box. A share `relabel` of each sampled batch gets
a box drawn uniformly from the contexts the agent passes (the partition's boxes and the goal's
g* +- 1 box) and the reward that box gives; the rest keeps its own. The Tutor otherwise learns a
box only from the windows the Commander sent it there: on PointFall-v0 at 80k steps, 149 of its
8,000 windows had the goal's box as target on the far platform.

`tutor.context=relative` (ours; STAR only): the agent passes the box as (lower - psi(s), upper -
psi(s)), the window's end as seen from its end state; relabelled rows get the new box seen from
their own states. Both options are off by default and measured in docs/results.md.

`tutor.clip_subgoal` (ours; every Tutor): the Controller is given psi(s) + offset clipped to the
psi box (`Tutor.subgoal`), the offset stays the Tutor's action, and the off-policy correction
scores its candidates clipped, as the Controller saw them. Unclipped, a subgoal may lie beyond
the maze's outer wall, where the Controller's reward -||g - psi(s')|| is spent pushing into the
wall: on PointFall-v0 a Tutor sent to the goal asked for y = 35 at the top wall (y <= 27.5), and
the point came to rest at x = 5, 5.0 from the goal (success needs < 5).
"""
from __future__ import annotations

import numpy as np
import torch

from .td3 import TD3, ReplayBuffer

__all__ = ["Tutor", "box_reward", "off_policy_correction"]


def box_reward(psi_next: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor, scale: float) -> torch.Tensor:
    """STAR's Tutor reward for reaching psi_next (B, d) when sent to the boxes [lower, upper]
    (B, d) (paper Sec. 3.1): -||psi_next - Center(G)|| * scale, (B,); the batched twin of
    `HierarchicalAgent.tutor_reward` (which computes it in float64 as each window closes)."""
    return -torch.linalg.vector_norm(psi_next - (lower + upper) / 2, dim=-1) * scale


def off_policy_correction(policy, psi_idx, obs, next_obs, goal, seq_obs, seq_act, scale,
                          n_samples: int = 8, generator: torch.Generator | None = None,
                          bounds: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
    """The best subgoal candidate per transition.

    obs, next_obs: (B, n); goal: (B, d) stored relative subgoals; seq_obs: (B, l, n) the states
    of the window, seq_act: (B, l, A) the Controller's actions; policy: (.., n + d) -> (.., A).
    `bounds` (low, high) of shape (d,): the absolute subgoals are clipped to them before they are
    scored, as the Controller saw them (`tutor.clip_subgoal`).
    Returns (B, d), on the device of `obs`; the samples' noise is drawn on the CPU (`generator`
    is a CPU one) and copied there."""
    B, l, n = seq_obs.shape
    psi0, psi1 = obs[:, psi_idx], next_obs[:, psi_idx]
    achieved = torch.maximum(torch.minimum(psi1 - psi0, scale), -scale)
    noise = torch.randn(B, n_samples, goal.shape[1], generator=generator).to(obs.device) * (0.5 * scale)
    samples = torch.maximum(torch.minimum(achieved[:, None] + noise, scale), -scale)
    cands = torch.cat([goal[:, None], achieved[:, None], samples], 1)  # (B, C, d)
    C = cands.shape[1]
    target = psi0[:, None] + cands  # (B, C, d) absolute subgoals
    if bounds is not None:
        target = torch.maximum(torch.minimum(target, bounds[1]), bounds[0])
    rel = target[:, :, None] - seq_obs[:, None, :, psi_idx]  # (B, C, l, d)
    x = torch.cat([seq_obs[:, None].expand(B, C, l, n), rel], -1)  # (B, C, l, n + d)
    with torch.no_grad():
        pred = policy(x.reshape(B * C * l, -1)).reshape(B, C, l, -1)
    sq = ((seq_act[:, None] - pred) ** 2).sum((-1, -2))  # (B, C): -2 x log-likelihood + const
    best = sq.argmin(1)
    return cands[torch.arange(B, device=best.device), best]


class Tutor:
    def __init__(self, obs_dim: int, ctx_dim: int, psi_idx, subgoal_scale, l: int, ctrl_act_dim: int,
                 cfg, seed: int = 0, device: str | torch.device = "cpu", psi_box=None):
        self.obs_dim, self.ctx_dim, self.l, self.cfg = obs_dim, ctx_dim, l, cfg
        self.psi_idx = np.asarray(psi_idx)
        self.d = len(psi_idx)
        dev = torch.device(device)
        scale = torch.as_tensor(subgoal_scale, dtype=torch.float32)
        self.scale = scale.to(dev)
        self._psi_idx = torch.as_tensor(self.psi_idx).to(dev)
        self.correction, self.n_samples = cfg.correction, cfg.correction_samples
        self.relabel = float(cfg.relabel)
        self.relative = cfg.context == "relative"  # box contexts as (lower, upper) - psi(s)
        if cfg.clip_subgoal and psi_box is None:
            raise ValueError("tutor.clip_subgoal needs the psi box (psi_box=(low, high))")
        # (low, high) the absolute subgoals are clipped to (`tutor.clip_subgoal`), else None
        self.clip = None if not cfg.clip_subgoal else tuple(np.asarray(b, dtype=np.float64) for b in psi_box)
        self._clip_t = None if self.clip is None else tuple(torch.as_tensor(b, dtype=torch.float32).to(dev)
                                                             for b in self.clip)
        self.score_dtype = getattr(torch, cfg.correction_dtype)
        self.td3 = TD3(obs_dim + ctx_dim, self.d, scale, cfg, seed, dev)
        self.td3.buffer = ReplayBuffer(cfg.buffer_size, {
            "x": obs_dim + ctx_dim, "a": self.d, "r": 1, "x2": obs_dim + ctx_dim, "done": 1,
            "seq_obs": l * obs_dim, "seq_act": l * ctrl_act_dim}, cfg.batch_size, seed + 1, dev)
        self.ctrl_act_dim = ctrl_act_dim
        self.gen = torch.Generator().manual_seed(seed + 2)
        self._x = np.zeros(obs_dim + ctx_dim, np.float32)
        self._x2 = np.zeros(obs_dim + ctx_dim, np.float32)

    def _fill(self, out, obs, ctx):
        out[: self.obs_dim] = obs
        out[self.obs_dim:] = ctx
        return out

    def act(self, obs, ctx, explore: bool) -> np.ndarray:
        """A relative subgoal (d,)."""
        return self.td3.act(self._fill(self._x, obs, ctx), self.cfg.expl_noise if explore else 0.0)

    def subgoal(self, psi: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """The absolute subgoal the Controller is given for the offset `delta` chosen at psi: psi +
        delta, clipped to the psi box where `clip_subgoal` is set (the offset stays the action)."""
        g = psi + delta
        return g if self.clip is None else np.minimum(np.maximum(g, self.clip[0]), self.clip[1])

    def observe(self, obs, ctx, subgoal, reward, next_obs, next_ctx, seq_obs, seq_act, done=False) -> None:
        self.td3.buffer.add(x=self._fill(self._x, obs, ctx), a=subgoal, r=np.array([reward], np.float32),
                            x2=self._fill(self._x2, next_obs, next_ctx), done=np.array([float(done)], np.float32),
                            seq_obs=np.asarray(seq_obs).reshape(-1), seq_act=np.asarray(seq_act).reshape(-1))

    def update(self, controller, contexts: np.ndarray | None = None) -> None:
        """`updates_per_step` TD3 steps on batches of the buffer, each corrected (`correction`)
        and, where `relabel` > 0 and `contexts` (m, 2d) boxes (lower, upper) are given, a share of
        its rows relabelled to those boxes (module docstring)."""
        buf = self.td3.buffer
        if buf.size < self.cfg.batch_size:
            return
        for _ in range(max(1, int(self.cfg.updates_per_step))):
            b = buf.sample()
            if self.correction:
                B = b["x"].shape[0]
                b["a"].copy_(off_policy_correction(
                    self._scorer(controller), self._psi_idx, b["x"][:, : self.obs_dim],
                    b["x2"][:, : self.obs_dim], b["a"], b["seq_obs"].view(B, self.l, self.obs_dim),
                    b["seq_act"].view(B, self.l, self.ctrl_act_dim), self.scale, self.n_samples, self.gen,
                    self._clip_t))
            if self.relabel > 0 and contexts is not None and len(contexts):
                self._relabel(b, torch.as_tensor(contexts, dtype=torch.float32))
            self.td3.update(b)

    def _relabel(self, b: dict, contexts: torch.Tensor) -> None:
        """In place: rows drawn with probability `relabel` get a box of `contexts` (uniform) as
        their context, before and after the window, and that box's reward for their end state.
        Draws on the CPU generator `gen` (saved in the checkpoint)."""
        B, n = b["x"].shape[0], self.obs_dim
        rows = (torch.rand(B, generator=self.gen) < self.relabel).nonzero().squeeze(1)
        if rows.numel() == 0:
            return
        ctx = contexts[torch.randint(0, contexts.shape[0], (rows.numel(),), generator=self.gen)]
        dev = b["x"].device
        rows, ctx = rows.to(dev), ctx.to(dev)
        psi2 = b["x2"][rows][:, self._psi_idx]
        if self.relative:  # each row's box seen from its own state, before and after the window
            b["x"][rows, n:] = ctx - b["x"][rows][:, self._psi_idx].repeat(1, 2)
            b["x2"][rows, n:] = ctx - psi2.repeat(1, 2)
        else:
            b["x"][rows, n:] = ctx
            b["x2"][rows, n:] = ctx
        b["r"][rows, 0] = box_reward(psi2, ctx[:, : self.d], ctx[:, self.d:], self.cfg.reward_scale)

    def _scorer(self, controller):
        """The Controller's policy for scoring candidates; in bfloat16 by default (on CPUs with
        AMX the pass is several times faster; it only ranks candidates, it trains nothing)."""
        return lambda x: controller.policy_batch(x, self.score_dtype)

    def state_dict(self) -> dict:
        return {"td3": self.td3.state_dict(), "gen": self.gen.get_state()}

    def load_state_dict(self, s: dict) -> None:
        self.td3.load_state_dict(s["td3"])
        self.gen.set_state(s["gen"])
