"""`alpha-crown`: DeepPoly with its ReLUs' lower slopes chosen per box and per output bound.

DeepPoly's lower line of an unstable ReLU, `relu(z) >= alpha z`, holds for every alpha in
[0, 1], on all of R. DeepPoly fixes alpha by a rule (1 if u > -l, else 0); alpha-CROWN (Xu et
al., "Fast and complete: enabling complete neural network verification with rapid and
massively parallel incomplete verifiers", ICLR 2021) chooses it by gradient steps on the bound
it gives. Here, for a batch of boxes:

1. DeepPoly runs as usual: sound bounds of every layer.
2. On the boxes with an unstable ReLU, each of the 2 m output bounds (the lower and the upper
   bound of each of the m outputs) gets its own slopes for every hidden ReLU, chosen by `iters`
   Adam steps (learning rate `lr`) on reach.crown's differentiable CROWN bound over step 1's
   hidden-layer bounds. That arithmetic is float32 and charges no rounding: it only chooses.
3. DeepPoly recomputes the output layer soundly with each output bound's slopes (one box per
   output bound, `output_only`, step 1's hidden-layer bounds given), and each output's bounds
   are intersected over those 2 m runs and with step 1's.

Soundness is DeepPoly's: every bound kept comes from a DeepPoly run, with slopes it clamps to
[0, 1] and the floating-point model of docs/reach.md, and an intersection of sound bounds is
sound. So the result is never looser than `deeppoly`'s: the optimiser can only tighten, and an
optimiser that goes wrong (a slope outside [0, 1], a NaN) costs tightness, not soundness.

The hidden layers' bounds stay DeepPoly's: choosing slopes for them too (alpha-CROWN's
intermediate bounds) needs 2 n_k rows per layer and box; reach.relu_bab.tighten_hidden does it
for one box, where the ReLU search needs it. Cost: `iters` forward and backward passes of the
CROWN bound on (B, 2 m, n_k) tensors, then one DeepPoly output pass over 2 m B boxes, in passes
of at most `budget_bytes`.
"""

from __future__ import annotations

import math

import torch

from ..box import Box
from ..crown import CHOICE, ascend_slopes, back
from ..network import Network
from .base import Domain, Result, interval_relu
from .deeppoly import DeepPoly

__all__ = ["AlphaCrown"]


class AlphaCrown(Domain):
    """`AlphaCrown(sound=True, dtype=torch.float64, iters=20, lr=0.1, budget_bytes=2**28,
    **deeppoly_options).run(network, box)`: the bounds described in the module docstring.
    `iters=0` is DeepPoly itself. Options not listed go to DeepPoly (`refine_stable`,
    `concretize_every_layer`)."""

    name = "alpha-crown"

    def __init__(self, sound: bool = True, dtype: torch.dtype = torch.float64, iters: int = 20, lr: float = 0.1,
                 budget_bytes: int = 1 << 28, **deeppoly_options):
        super().__init__(sound, dtype)
        if isinstance(iters, bool) or not isinstance(iters, int) or iters < 0:
            raise ValueError(f"alpha-crown: iters must be an integer >= 0, got {iters!r}")
        if isinstance(lr, bool) or not isinstance(lr, (int, float)) or not (math.isfinite(lr) and lr > 0):
            raise ValueError(f"alpha-crown: lr must be a finite number > 0, got {lr!r}")
        if isinstance(budget_bytes, bool) or not isinstance(budget_bytes, int) or budget_bytes < 1:
            raise ValueError(f"alpha-crown: budget_bytes must be an integer >= 1, got {budget_bytes!r}")
        self.iters, self.lr, self.budget_bytes = iters, float(lr), budget_bytes
        self.deeppoly = DeepPoly(sound=sound, dtype=dtype, **deeppoly_options)

    def run(self, network: Network, box: Box) -> Result:
        base = self.deeppoly.run(network, box)
        hidden = [k for k, layer in enumerate(network.layers[:-1]) if layer.relu]
        if self.iters == 0 or not hidden:
            return base
        unstable = torch.zeros(base.input.lower.shape[0], dtype=torch.bool, device=base.input.lower.device)
        for k in hidden:
            lo, hi = base.layer_bounds[k]
            unstable |= ((lo < 0) & (hi > 0)).any(dim=1)
        todo = unstable & ~box.empty.reshape(-1)
        if not bool(todo.any()):
            return base
        z_lo, z_hi = (t.clone() for t in base.layer_bounds[-1])
        idx = torch.nonzero(todo).squeeze(1)
        flat_lo, flat_hi = box.lower.reshape(-1, box.dim), box.upper.reshape(-1, box.dim)
        for part in torch.split(idx, self._boxes_per_pass(network)):
            lo, hi = self._optimised(network, base, part, flat_lo[part], flat_hi[part])
            new_lo, new_hi = torch.maximum(z_lo[part], lo), torch.minimum(z_hi[part], hi)
            # in unsound mode, crossed bounds come from rounding neither charges: keep DeepPoly's
            crossed = (new_lo > new_hi) & (not self.sound)
            z_lo[part] = torch.where(crossed, z_lo[part], new_lo)
            z_hi[part] = torch.where(crossed, z_hi[part], new_hi)
        x_lo, x_hi = interval_relu(z_lo, z_hi) if network.layers[-1].relu else (z_lo, z_hi)
        out = self.finish(x_lo, x_hi, box.batch_shape, box.empty.reshape(-1))
        res = Result(out, base.layer_bounds[:-1] + [(z_lo, z_hi)], base.input)
        res.extra.update(base.extra)
        res.extra["optimised"] = todo
        return res

    def _boxes_per_pass(self, network: Network) -> int:
        """Boxes whose 2 m output bounds are optimised and recomputed in one pass: about 8 float64
        numbers per output bound and neuron of the widest layer (DeepPoly's chain buffers over 2 m
        boxes) and per output bound and hidden neuron (slopes, gradients, Adam's moments)."""
        rows = 2 * network.output_dim
        widest = max(max(layer.W.shape) for layer in network.layers)
        hidden = sum(layer.W.shape[0] for layer in network.layers[:-1] if layer.relu)
        per_box = 8 * 8 * rows * (2 * rows * widest + hidden)
        return max(1, self.budget_bytes // per_box)

    def _optimised(self, network: Network, base: Result, part: torch.Tensor, box_lo, box_hi):
        """Sound bounds (P, m) of the last layer's pre-activation for the boxes `part`, from their
        2 m output bounds' own slopes (steps 2 and 3 of the module docstring)."""
        P, m = part.shape[0], network.output_dim
        R = 2 * m
        device = base.input.lower.device
        params = network.params(CHOICE, device)
        last = params[-1]
        rows = last.W_pm.expand(P, -1, -1)  # [W; -W]: the lower bounds of y and of -y
        const = last.b_pm.expand(P, -1)
        over = [(lo[part].to(CHOICE), hi[part].to(CHOICE)) for lo, hi in base.layer_bounds]
        x_lo, x_hi = base.input.lower[part].to(CHOICE), base.input.upper[part].to(CHOICE)
        alpha = []
        for k, p in enumerate(params):
            if p.relu and k < len(params) - 1:
                lo, hi = over[k]
                start = (hi > -lo).to(CHOICE)  # DeepPoly's own choice, to start from
                alpha.append(start.unsqueeze(1).expand(-1, R, -1).clone().requires_grad_(True))
            else:
                alpha.append(None)
        ascend_slopes(alpha, lambda: back(params, len(params) - 1, rows, const, x_lo, x_hi, over, alpha),
                      self.iters, self.lr)
        rep = lambda t: t.repeat_interleave(R, dim=0)  # noqa: E731: box b's R copies, bound r = copy r
        boxes = Box(rep(box_lo), rep(box_hi), _check=False)
        given = [(rep(lo[part]), rep(hi[part])) for lo, hi in base.layer_bounds[:-1]] + [None]
        slopes = [None if a is None else a.detach().reshape(P * R, -1) for a in alpha]
        with torch.no_grad():
            out = self.deeppoly.run(network, boxes, given=given, alpha=slopes, output_only=True)
        lo, hi = out.layer_bounds[-1]
        if not self.sound:
            # a run whose given bounds crossed its own by rounding (the same bounds summed in
            # another order, neither charging it) marks its box infeasible and leaves
            # placeholders: not a bound. In sound mode two sound enclosures of a non-empty box
            # cannot cross; if they did (a bug), the result would cross too and show it.
            bad = out.extra["infeasible"].unsqueeze(1)
            lo = torch.where(bad, -math.inf, lo)
            hi = torch.where(bad, math.inf, hi)
        # each run is sound for every output; bound r's slopes were chosen for one of them
        return lo.view(P, R, m).amax(dim=1), hi.view(P, R, m).amin(dim=1)
