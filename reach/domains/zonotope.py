"""Zonotopes with the DeepZ / Ai2 ReLU transformer.

A batch of zonotopes is `x = c + G^T eps + delta`, eps in [-1, 1]^g, |delta| <= e:
centre c (B, n), generators G (B, g, n) and a box term e (B, n). The box term collects the
floating-point error bounds (reach.rounding); the ReLU's fresh noise symbols are generators, so
correlations between neurons survive the next layers.

ReLU, for an unstable neuron (l < 0 < u): lambda = u / (u - l), and relu(x) - lambda x ranges
over [0, M] with M = max(-lambda l, (1 - lambda) u) on [l, u]; so y = lambda x + M/2 + (M/2)
eps_new. Computing M from the lambda actually used (with M rounded up) keeps the transformer
sound whatever rounding lambda suffered. With `intersect_interval=True` the concrete bounds of
every layer are intersected with interval propagation before choosing lambda and at the output.
"""

from __future__ import annotations

import torch

from ..box import Box
from ..network import Network
from .base import Domain, LayerBounds, Result, interval_relu
from .interval import interval_affine

__all__ = ["Zonotope", "ZonotopeState"]


class ZonotopeState:
    """The zonotope after the last layer: centre (B, n), generators (B, g, n), box term (B, n)."""

    def __init__(self, center: torch.Tensor, generators: torch.Tensor, box_err: torch.Tensor):
        self.center = center
        self.generators = generators
        self.box_err = box_err


class Zonotope(Domain):
    name = "zonotope"

    def __init__(self, sound: bool = True, dtype: torch.dtype = torch.float64, intersect_interval: bool = False):
        super().__init__(sound, dtype)
        self.intersect_interval = intersect_interval

    def _concrete(self, c, G, e) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Sound (lower, upper) of the zonotope, and its generator radius sum_g |G_g|."""
        rad = G.abs().sum(dim=1)
        if not self.sound:
            return c - rad, c + rad, rad
        slack = e + self.err.compute_rel(G.shape[1]) * rad
        lo, hi = self.err.outward(c - rad, c + rad, slack)
        return lo, hi, rad

    def run(self, network: Network, box: Box) -> Result:
        lo, hi, batch_shape, empty = self.prepare(network, box)
        B, n = lo.shape
        c = (lo + hi) / 2
        r = (hi - lo) / 2
        G = torch.diag_embed(r)  # (B, g = n, n)
        rad = r  # an upper bound on sum_g |G_g|, for the error terms only
        e = torch.zeros_like(c)
        if self.sound:  # the centre/radius rounding, at most u |x| per coordinate
            e = 2 * self.err.u * torch.maximum(lo.abs(), hi.abs()) + self.err.compute_abs(1)
        ibp = (lo, hi)
        layer_bounds: list[LayerBounds] = []
        params = network.params(self.dtype)
        for p in params:
            # ---- affine: c' = W c + b, G' = G W^T, e' = |W| e + rounding + the network's error
            if self.sound:
                rel = self.layer_rel(p)
                m = c.abs() + rad  # (+ e) bounds |x| on the layer's input
                e = torch.addmm(p.absb * rel, e * (1 + rel) + rel * m, p.absWT) + self.layer_abs(p)
                e = e * (1 + self.err.compute_rel(p.n_in))  # that product was rounded too
            else:
                e = e @ p.absWT
            c = torch.addmm(p.b, c, p.WT)
            G = torch.matmul(G, p.WT)  # (B, g, n_out)
            z_lo, z_hi, rad = self._concrete(c, G, e)
            if self.intersect_interval:
                ibp = interval_affine(self, p, *ibp)
                z_lo, z_hi = torch.maximum(z_lo, ibp[0]), torch.minimum(z_hi, ibp[1])
            layer_bounds.append((z_lo, z_hi))
            if not p.relu:
                ibp = (z_lo, z_hi)
                continue
            ibp = interval_relu(z_lo, z_hi)
            # ---- ReLU (DeepZ): y = lam x + mu + mu eps_new on unstable neurons
            pos = z_lo >= 0
            neg = z_hi <= 0
            unstable = ~(pos | neg)
            denom = torch.where(unstable, z_hi - z_lo, torch.ones_like(z_hi))
            lam = torch.where(pos, torch.ones_like(c), torch.where(neg, torch.zeros_like(c), z_hi / denom))
            band = torch.maximum(-lam * z_lo, (1 - lam) * z_hi)  # relu(x) - lam x lies in [0, band]
            if self.sound:
                band = self.err.up(band * (1 + 4 * self.err.u))
            mu = torch.where(unstable, band, torch.zeros_like(band)) / 2
            G = G * lam.unsqueeze(1)
            if self.sound:
                u = self.err.u
                e = (lam * e) * (1 + 2 * u) + 2 * u * (lam * (c.abs() + rad) + mu) + self.err.compute_abs(2)
            else:
                e = lam * e
            c = lam * c + mu
            rad = lam * rad * (1 + 2 * self.err.u) + mu
            cols = torch.nonzero(unstable.any(dim=0)).flatten()
            if cols.numel():  # fresh noise symbols, only for neurons unstable somewhere in the batch
                fresh = torch.zeros(B, cols.numel(), c.shape[1], dtype=c.dtype)
                fresh.scatter_(2, cols.view(1, -1, 1).expand(B, -1, 1), mu[:, cols].unsqueeze(-1))
                G = torch.cat([G, fresh], dim=1)
        out_lo, out_hi = interval_relu(*layer_bounds[-1]) if params[-1].relu else layer_bounds[-1]
        out = self.finish(out_lo, out_hi, batch_shape, empty)
        res = Result(out, layer_bounds, Box(lo, hi, _check=False))
        res.extra["zonotope"] = ZonotopeState(c, G, e)
        return res
