"""DeepPoly (Singh et al. 2019) / CROWN-style back-substitution, ERAN flavour.

For every neuron of every layer, linear upper and lower bounds in terms of an earlier layer are
obtained by substituting the ReLU relaxations backwards, layer by layer, down to the input box;
at every layer on the way the bound is concretised on that layer's box and the best kept (ERAN).
The first stage of that chain is interval propagation from the earlier layers' tightened bounds,
so DeepPoly is never looser than interval.

ReLU relaxation of an unstable neuron (l < 0 < u): upper line y <= u (x - l) / (u - l), lower
line y >= alpha x with the adaptive alpha = 1 if u > -l else 0. Stable neurons are exact.

Batched: all boxes and all neurons of a layer go through one chain of tensor operations. Lower
bounds are computed as upper bounds of the negated rows, so one tensor of shape (B, 2R, n)
carries both. By default the chain is run only for neurons that are unstable in some box of the
batch (the others' interval bounds already fix their exact ReLU); `refine_stable=True` runs it
for every neuron.

Floating point: every substitution step pushes the rounding of its products, and the network's
own evaluation error, into the constant term using the concrete bounds of the layer it passes
(reach.rounding); concretisation adds its own rounding term and rounds outward.
"""

from __future__ import annotations

import torch

from ..box import Box
from ..network import LayerParams, Network
from ..rounding import gamma
from .base import Domain, LayerBounds, Result, interval_relu
from .interval import interval_affine

__all__ = ["DeepPoly", "LinearBounds"]


class LinearBounds:
    """Sound linear bounds of the output in terms of the input, valid on `input`:
    `lower_A @ x + lower_b <= f(x) <= upper_A @ x + upper_b` with A of shape (B, n_out, n_in)."""

    def __init__(self, lower_A, lower_b, upper_A, upper_b):
        self.lower_A, self.lower_b, self.upper_A, self.upper_b = lower_A, lower_b, upper_A, upper_b


def _mv(A: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Batched matrix-vector product: A (B, R, n) or (R, n), x (B, n) -> (B, R)."""
    if A.dim() == 2:
        return x @ A.t()
    return torch.bmm(A, x.unsqueeze(-1)).squeeze(-1)


def _mv2(A: torch.Tensor, x1: torch.Tensor, x2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A @ x1 and A @ x2 in one product."""
    if A.dim() == 2:
        y = torch.stack([x1, x2], dim=1) @ A.t()  # (B, 2, R)
        return y[:, 0], y[:, 1]
    y = torch.bmm(A, torch.stack([x1, x2], dim=-1))  # (B, R, 2)
    return y[..., 0], y[..., 1]


class DeepPoly(Domain):
    name = "deeppoly"

    def __init__(
        self,
        sound: bool = True,
        dtype: torch.dtype = torch.float64,
        refine_stable: bool = False,
        concretize_every_layer: bool = True,
    ):
        super().__init__(sound, dtype)
        self.refine_stable = refine_stable
        # False gives plain back-substitution (CROWN-style): concretised on the input box only,
        # not intersected with interval bounds; it can then be looser than interval.
        self.concretize_every_layer = concretize_every_layer

    # ------------------------------------------------------------------ per-layer quantities
    def _stage(self, lo: torch.Tensor, hi: torch.Tensor):
        """Concretisation vectors of a layer box: (c - w, 2 w) with w = radius + rounding slack,
        so that sup over the box of L x equals L (c - w) + 2 L+ w (|L| = 2 L+ - L)."""
        c = (lo + hi) / 2
        w = (hi - lo) / 2
        if self.sound:
            n = lo.shape[-1]
            w = w + 5 * gamma(n + 2, self.dtype) * torch.maximum(lo.abs(), hi.abs()) + self.err.compute_abs(n)
        return c - w, 2 * w

    def _relaxation(self, z_lo: torch.Tensor, z_hi: torch.Tensor):
        """ReLU lines: x <= su z + tu, x >= sl z. Returns su, tu, sl, each (B, n)."""
        pos = z_lo >= 0
        unstable = (z_lo < 0) & (z_hi > 0)
        one = pos.to(z_lo.dtype)
        denom = torch.where(unstable, z_hi - z_lo, torch.ones_like(z_hi))
        su = z_hi / denom
        if self.sound:  # a steeper upper line stays valid; its intercept is rounded up
            u = self.err.u
            su = self.err.up(su * (1 + 2 * u))
            tu = self.err.up(-su * z_lo * (1 + u))
        else:
            tu = -su * z_lo
        su = torch.where(unstable, su, one)
        tu = torch.where(unstable, tu, torch.zeros_like(tu))
        sl = torch.where(unstable, (z_hi > -z_lo).to(z_lo.dtype), one)
        return su, tu, sl

    def _subst_error(self, p: LayerParams, mag: torch.Tensor) -> torch.Tensor | float:
        """v: per-neuron slack such that |M| @ v bounds, when a form M (in terms of z = W x + b)
        is substituted through this layer, the rounding of M, of M @ W and M @ b, and M times the
        network's own error on z."""
        if not self.sound:
            return torch.zeros_like(mag)
        n = max(p.n_in, p.n_out)
        rel = 4 * gamma(n + 4, self.dtype) + 2 * self.err.u
        if p.evaluated:
            rel += self.err.network_rel(p.n_in) * (1 + 4 * self.err.u)
            return rel * mag + self.layer_abs(p) * 2
        return rel * mag + self.err.compute_abs(n) * 2

    # ------------------------------------------------------------------ the chain
    def _backsubstitute(self, params, k, rows, state, keep_linear=False):
        """Upper bounds of the stacked rows [z_k[rows]; -z_k[rows]], (B, 2R), best over stages."""
        p = params[k]
        eps_k = state["eps"][k]
        if rows is None:  # every neuron
            W, b, e = p.W, p.b, eps_k
        elif rows.dim() == 1:  # the same neurons for every box
            W, b, e = p.W[rows], p.b[rows], eps_k[:, rows]
        else:  # rows (B, R): a different set of neurons per box
            W, b, e = p.W[rows], p.b[rows], eps_k.gather(1, rows)  # (B, R, n), (B, R), (B, R)
        # (2R, n), shared by the batch until the first relaxation, or (B, 2R, n)
        lam = torch.cat([W, -W], dim=-2)
        a = torch.cat([b, -b], dim=-1) + torch.cat([e, e], dim=1)  # (B, 2R)
        best = None
        for i in range(k - 1, -1, -1):
            # lam is in terms of x_{i+1} = act(z_i); relax that activation, then substitute z_i
            q = params[i]
            P = lam.clamp(min=0)
            v = state["v"][i]
            if q.relu:
                su, tu, sl = state["relax"][i]
                d = su - sl
                x1 = sl * (q.b - v)
                x2 = tu + d * q.b + (su + sl) * v
            else:
                x1 = q.b - v
                x2 = 2 * v
            if i + 1 < k and self.concretize_every_layer:  # on x_{i+1}'s box (stage k-1: interval, known)
                cw, w2 = state["stage"][i + 1]
                s1, c1 = _mv2(lam, x1, cw)
                s2, c2 = _mv2(P, x2, w2)
                best = self._keep_best(best, c1, c2, a)
            else:
                s1 = _mv(lam, x1)
                s2 = _mv(P, x2)
            a_new = a + s1 + s2
            if self.sound:
                a_new = a_new + 2 * self.err.u * (a.abs() + s1.abs() + s2.abs())
            a = a_new
            if q.relu:
                M = lam * sl.unsqueeze(1)  # (B, 2R, n_{i+1})
                M.addcmul_(P, d.unsqueeze(1))
            else:
                M = lam
            lam = torch.matmul(M, q.W)  # (B, 2R, n_i)
        P = lam.clamp(min=0)
        cw, w2 = state["stage"][0]
        c1 = _mv(lam, cw)
        c2 = _mv(P, w2)
        best = self._keep_best(best, c1, c2, a)
        linear = (lam, a) if keep_linear else None
        return best, linear

    def _keep_best(self, best, c1, c2, a):
        val = c1 + c2 + a
        if self.sound:
            val = self.err.up(val + 2 * self.err.u * (c1.abs() + c2.abs() + a.abs()))
        return val if best is None else torch.minimum(best, val)

    @staticmethod
    def _rows(unstable: torch.Tensor) -> torch.Tensor:
        """The neurons to back-substitute for: those unstable in some box, shared by the batch
        (1-D), or, when boxes have few unstable neurons each but many in all, per box: (B, R)
        indices with each box's unstable neurons first, padded with distinct stable ones."""
        union = torch.nonzero(unstable.any(dim=0)).flatten()
        if unstable.shape[0] == 1:
            return union
        r_max = int(unstable.sum(dim=1).max())
        if 2 * r_max >= union.numel():
            return union
        order = torch.argsort((~unstable).to(torch.int8), dim=1, stable=True)
        return order[:, :r_max]

    # ------------------------------------------------------------------ entry point
    def run(self, network: Network, box: Box, given: list[LayerBounds | None] | None = None) -> Result:
        """`given[k]`, if set, are known sound bounds of layer k's pre-activation (e.g. from LP)
        that are intersected in before the relaxation is chosen."""
        lo, hi, batch_shape, empty = self.prepare(network, box)
        params = network.params(self.dtype)
        L = len(params)
        state = {"B": lo.shape[0], "eps": [], "v": [], "relax": [], "stage": [self._stage(lo, hi)]}
        x_lo, x_hi = lo, hi
        ibp = (lo, hi)  # plain interval propagation alongside, intersected in at every layer
        layer_bounds: list[LayerBounds] = []
        linear = None
        for k, p in enumerate(params):
            if self.sound:
                mag = self.magnitude(p, x_lo, x_hi)
                eps = self.network_error(p, mag)  # 0.0 (a float) for unevaluated layers (with_spec)
                state["eps"].append(eps if isinstance(eps, torch.Tensor) else torch.zeros_like(mag))
            else:
                mag = torch.zeros(x_lo.shape[0], p.n_out, dtype=self.dtype)
                state["eps"].append(mag)
            state["v"].append(self._subst_error(p, mag))
            z_lo, z_hi = interval_affine(self, p, x_lo, x_hi, mag if self.sound else None)
            if k > 0 and self.concretize_every_layer:
                ibp = interval_affine(self, p, *ibp)
                z_lo, z_hi = torch.maximum(z_lo, ibp[0]), torch.minimum(z_hi, ibp[1])
            last = k == L - 1
            if k > 0:
                unstable = (z_lo < 0) & (z_hi > 0)
                every = last or not p.relu or self.refine_stable
                rows = None if every else self._rows(unstable)
                if rows is None or rows.numel():
                    best, lin = self._backsubstitute(params, k, rows, state, keep_linear=last)
                    R = p.n_out if rows is None else rows.shape[-1]
                    new_hi, new_lo = best[:, :R], -best[:, R:]
                    if rows is None:
                        old_hi, old_lo, keep = z_hi, z_lo, None
                    elif rows.dim() == 1:
                        old_hi, old_lo, keep = z_hi[:, rows], z_lo[:, rows], unstable[:, rows]
                    else:
                        old_hi, old_lo, keep = z_hi.gather(1, rows), z_lo.gather(1, rows), unstable.gather(1, rows)
                    if self.concretize_every_layer:
                        new_hi = torch.minimum(old_hi, new_hi)
                        new_lo = torch.maximum(old_lo, new_lo)
                    if keep is not None:
                        # only where unstable in this box, so a box's bounds do not depend on
                        # which other boxes share its batch
                        new_hi = torch.where(keep, new_hi, old_hi)
                        new_lo = torch.where(keep, new_lo, old_lo)
                    if rows is None:
                        z_hi, z_lo = new_hi, new_lo
                    elif rows.dim() == 1:
                        z_hi[:, rows] = new_hi
                        z_lo[:, rows] = new_lo
                    else:
                        z_hi = z_hi.scatter(1, rows, new_hi)
                        z_lo = z_lo.scatter(1, rows, new_lo)
                    if lin is not None:
                        lam, a = lin
                        linear = LinearBounds(-lam[:, R:], -a[:, R:], lam[:, :R], a[:, :R])
            if given is not None and given[k] is not None:
                g_lo, g_hi = given[k]
                z_lo, z_hi = torch.maximum(z_lo, g_lo.to(self.dtype)), torch.minimum(z_hi, g_hi.to(self.dtype))
            layer_bounds.append((z_lo, z_hi))
            if k == 0:
                ibp = (z_lo, z_hi)
            if p.relu:
                state["relax"].append(self._relaxation(z_lo, z_hi))
                x_lo, x_hi = interval_relu(z_lo, z_hi)
                ibp = interval_relu(*ibp)
            else:
                state["relax"].append(None)
                x_lo, x_hi = z_lo, z_hi
            state["stage"].append(self._stage(x_lo, x_hi))
        out = self.finish(x_lo, x_hi, batch_shape, empty)
        res = Result(out, layer_bounds, Box(lo, hi, _check=False))
        res.extra["linear"] = linear
        return res
