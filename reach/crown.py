"""CROWN's back-substitution as a differentiable function, for *choosing* relaxation parameters.

`back` computes the lower bounds of linear rows over a layer's input, through the layers
before it, over fixed pre-activation bounds, as a function of the ReLUs' lower slopes alpha and
of beta-CROWN's split multipliers: what Adam steps maximise in reach.relu_bab (per subdomain,
and for the hidden layers' bounds) and in the `alpha-crown` domain (per box and output bound).
It assumes exact arithmetic and charges no rounding, so nothing it returns is a bound anyone
may use: every bound used is recomputed by DeepPoly with the chosen parameters, which is sound
for any of them (it clamps alpha to [0, 1] and filters the multipliers' signs).
"""

from __future__ import annotations

import math
import time

import torch

__all__ = ["CHOICE", "Adam", "ascend_slopes", "back", "clamp_slopes", "output_lower"]

# the dtype the optimisers choose slopes and multipliers in: their arithmetic decides nothing
# (DeepPoly recomputes every bound used soundly in its own dtype), so float32's speed is free
CHOICE = torch.float32


def clamp_slopes(alpha: torch.Tensor) -> torch.Tensor:
    """Lower slopes as DeepPoly may use them: in [0, 1], where relu(z) >= alpha z holds for
    every z (NaN becomes 0). Whatever an optimiser proposes goes through here before a sound
    bound uses it."""
    return alpha.nan_to_num(nan=0.0).clamp(0, 1)


class Adam:
    """Adam (Kingma and Ba 2015) as torch.optim.Adam computes it with its defaults (betas 0.9 and
    0.999, eps 1e-8, no weight decay, no amsgrad): `zero_grad()`, `step()`. Written out because
    the optimisers here hold a few small tensors: torch.optim.Adam's first construction in a
    process imports torch._dynamo (1.3-2.8 s measured here: most of a `verify vnnlib` process's
    start where the ReLU search runs), and its step spends about 1 ms in Python on them. One
    `torch._foreach_*` call per update over all the tensors."""

    def __init__(self, params, lr: float, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        self.params = [p for p in params]
        self.lr, (self.b1, self.b2), self.eps, self.t = lr, betas, eps, 0
        self.m = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        self.v = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    def keep(self, mask: torch.Tensor) -> list:
        """Go on with the rows `mask` (a bool or index tensor over dim 0, the batch) of every
        tensor, each row's moments, gradient and step count as they were: returns the new leaf tensors
        (they require grad), which the caller uses from here on in place of the old ones. Rows
        are independent under Adam, so the kept rows take exactly the steps they would have
        taken with the others still there."""
        kept = []
        for p in self.params:
            q = p.detach()[mask].requires_grad_(True)
            if p.grad is not None:
                q.grad = p.grad[mask]
            kept.append(q)
        self.params = kept
        self.m = [m[mask] for m in self.m]
        self.v = [v[mask] for v in self.v]
        return self.params

    @torch.no_grad()
    def step(self) -> None:
        if not self.params:
            return
        self.t += 1
        grads = [torch.zeros_like(p) if p.grad is None else p.grad for p in self.params]
        torch._foreach_lerp_(self.m, grads, 1 - self.b1)  # m = b1 m + (1 - b1) g
        torch._foreach_mul_(self.v, self.b2)
        torch._foreach_addcmul_(self.v, grads, grads, 1 - self.b2)  # v = b2 v + (1 - b2) g^2
        denom = torch._foreach_sqrt(self.v)
        torch._foreach_div_(denom, math.sqrt(1 - self.b2 ** self.t))
        torch._foreach_add_(denom, self.eps)
        torch._foreach_addcdiv_(self.params, self.m, denom, -self.lr / (1 - self.b1 ** self.t))


def ascend_slopes(alpha: list, bound, iters: int, lr: float, deadline: float | None = None,
                  multipliers: list = ()) -> None:
    """`iters` Adam steps (learning rate `lr`) raising `bound()`, summed, in the slopes `alpha`
    (tensors that require grad, or None) and the split `multipliers` (the same, kept >= 0), each
    step followed by `clamp_slopes`; fewer if the perf_counter clock passes `deadline`. Works in
    place on both."""
    opt = Adam([a for a in alpha if a is not None] + [q for q in multipliers if q is not None], lr=lr)
    for _ in range(iters):
        if deadline is not None and time.perf_counter() > deadline:
            break
        with torch.enable_grad():
            loss = -bound().sum()
            opt.zero_grad()
            loss.backward()
        opt.step()
        with torch.no_grad():
            for a in alpha:
                if a is not None:
                    a.copy_(clamp_slopes(a))
            for q in multipliers:
                if q is not None:
                    q.clamp_(min=0)


def back(params, m: int, Lam, const, x_lo, x_hi, bounds, alpha, beta=None, signs=None, minimisers=False,
         scores: list | None = None, row_weights=None):
    """CROWN back-substitution of the rows `Lam` (B, R, n) over layer m's input, plus `const`
    (B, R), through layers m-1 .. 0 over fixed pre-activation bounds: their lower bounds (B, R)
    over the input box, differentiable in the lower slopes `alpha[k]` ((B, n_k), shared by the
    rows, or (B, R, n_k), one per row) and the split multipliers `beta[k]` (B, R, n_k) >= 0 (the
    term -beta s z, s = +1 active / -1 inactive). Exact arithmetic assumed (it runs in CHOICE): this only
    *chooses* alpha and beta; the bounds used are DeepPoly's, recomputed soundly with them.
    `minimisers=True` also returns where each row's final coefficients are positive, (B, R,
    n_in): the box vertex at the lower end there and the upper end elsewhere minimises the row's
    linear bound (an attack candidate). `scores`, a list, receives per ReLU layer i (from m-1
    down) BaBSR's intercept score of its neurons, (B, n_i): what the upper lines' intercepts
    cost the rows' lower bounds, sum_r w_r [-Lam_ri]_+ (-u_i l_i / (u_i - l_i)), with the rows
    weighted by `row_weights` (B, R) (default 1)."""
    for i in range(m - 1, -1, -1):
        p = params[i]
        if p.relu:
            l, u = bounds[i]
            unstable = (l < 0) & (u > 0)
            one = (l >= 0).to(l.dtype)
            su = torch.where(unstable, u / (u - l).clamp(min=torch.finfo(l.dtype).tiny), one)
            tu = torch.where(unstable, -su * l, torch.zeros_like(l))
            a = alpha[i] if alpha[i].dim() == 3 else alpha[i].unsqueeze(1)
            sl = torch.where(unstable.unsqueeze(1), a, one.unsqueeze(1))
            neg = Lam.clamp(max=0)
            if scores is not None:
                cost = -neg if row_weights is None else -neg * row_weights.unsqueeze(-1)
                scores.append((cost * tu.unsqueeze(1)).sum(dim=1))
            const = const + (neg * tu.unsqueeze(1)).sum(dim=-1)
            Lam = Lam.clamp(min=0) * sl + neg * su.unsqueeze(1)
            if beta is not None and beta[i] is not None:
                Lam = Lam - beta[i] * signs[i].unsqueeze(1)
        const = const + Lam @ p.b
        Lam = Lam @ p.W
    c, w = (x_lo + x_hi) / 2, (x_hi - x_lo) / 2
    lower = const + (Lam @ c.unsqueeze(-1)).squeeze(-1) - (Lam.abs() @ w.unsqueeze(-1)).squeeze(-1)
    if minimisers:
        return lower, Lam > 0
    return lower


def output_lower(params, x_lo, x_hi, bounds, alpha, beta, signs, minimisers=False, scores=None, row_weights=None):
    """Lower bounds (B, R) of the rows of the network's last layer (`back` from it)."""
    B = x_lo.shape[0]
    return back(params, len(params) - 1, params[-1].W.expand(B, -1, -1), params[-1].b.expand(B, -1), x_lo, x_hi,
                 bounds, alpha, beta, signs, minimisers, scores, row_weights)
