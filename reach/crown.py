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

import time

import torch

__all__ = ["CHOICE", "ascend_slopes", "back", "clamp_slopes", "output_lower"]

# the dtype the optimisers choose slopes and multipliers in: their arithmetic decides nothing
# (DeepPoly recomputes every bound used soundly in its own dtype), so float32's speed is free
CHOICE = torch.float32


def clamp_slopes(alpha: torch.Tensor) -> torch.Tensor:
    """Lower slopes as DeepPoly may use them: in [0, 1], where relu(z) >= alpha z holds for
    every z (NaN becomes 0). Whatever an optimiser proposes goes through here before a sound
    bound uses it."""
    return alpha.nan_to_num(nan=0.0).clamp(0, 1)


def ascend_slopes(alpha: list, bound, iters: int, lr: float, deadline: float | None = None) -> None:
    """`iters` Adam steps (learning rate `lr`) raising `bound()`, summed, in the slopes `alpha`
    (tensors that require grad, or None), each step followed by `clamp_slopes`; fewer if the
    perf_counter clock passes `deadline`. Works in place on `alpha`."""
    opt = torch.optim.Adam([a for a in alpha if a is not None], lr=lr)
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


def back(params, m: int, Lam, const, x_lo, x_hi, bounds, alpha, beta=None, signs=None, minimisers=False):
    """CROWN back-substitution of the rows `Lam` (B, R, n) over layer m's input, plus `const`
    (B, R), through layers m-1 .. 0 over fixed pre-activation bounds: their lower bounds (B, R)
    over the input box, differentiable in the lower slopes `alpha[k]` ((B, n_k), shared by the
    rows, or (B, R, n_k), one per row) and the split multipliers `beta[k]` (B, R, n_k) >= 0 (the
    term -beta s z, s = +1 active / -1 inactive). Exact arithmetic assumed (it runs in CHOICE): this only
    *chooses* alpha and beta; the bounds used are DeepPoly's, recomputed soundly with them.
    `minimisers=True` also returns where each row's final coefficients are positive, (B, R,
    n_in): the box vertex at the lower end there and the upper end elsewhere minimises the row's
    linear bound (an attack candidate)."""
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


def output_lower(params, x_lo, x_hi, bounds, alpha, beta, signs, minimisers=False):
    """Lower bounds (B, R) of the rows of the network's last layer (`back` from it)."""
    B = x_lo.shape[0]
    return back(params, len(params) - 1, params[-1].W.expand(B, -1, -1), params[-1].b.expand(B, -1), x_lo, x_hi,
                 bounds, alpha, beta, signs, minimisers)
