"""The floating-point error model, in one place.

What `sound=True` guarantees (see docs/reach.md, "Soundness in floating point"): the returned
box contains the output of the network as torch evaluates it in float32 and in float64, for
every input in the box, under IEEE-754 round-to-nearest arithmetic with any summation order,
with or without fused multiply-add, with or without flushing subnormals to zero. It does not
cover reduced-precision modes (TF32, bf16, fp16 autocast) or compiler rewrites that change the
formula itself.

How: a rigorous a-priori error term per matrix product and addition (Higham, "Accuracy and
Stability of Numerical Algorithms", Thm 3.5): a dot product of n terms computed in floating
point with unit roundoff u satisfies |fl(x . w) - x . w| <= gamma_n |x| . |w|, gamma_n =
n u / (1 - n u), whatever the order of the additions. Underflow adds at most one smallest
normal number per operation (this covers flush-to-zero too). Three sources are covered:

1. the network's own evaluation: torch computes each layer `x @ W.T + b` (n + 1 terms) in
   float32 or float64, possibly after casting float64 weights, biases and inputs to float32
   (one more rounding each). Its error is bounded by `gamma32_{n+3} (|W| m + |b|)` plus the
   underflow term, where `m` bounds |x| on the layer's input; the float64 evaluation's error is
   smaller. Every domain treats this as a per-neuron interval added to the bias.
2. the bound computation itself, in the working dtype (float64 by default): every product and
   concretisation has its error pushed into the bound with the same gamma formula, using the
   magnitudes of the quantities involved.
3. the final bounds are moved outward by one ulp (`nextafter`), which covers the rounding of the
   last addition of the error term itself.

The relative terms are ~1e-7 for float32 networks: bounds are wider than the exact range by
about that, and exactly that is what makes them hold for the float32 network.
With `sound=False` every term is zero and nothing is rounded outward.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["ErrorModel", "unit_roundoff", "gamma"]

_NETWORK_EVAL_DTYPE = torch.float32  # the least precise evaluation the guarantee covers


def unit_roundoff(dtype: torch.dtype) -> float:
    """u = 2^-p for a p-bit significand: 2^-24 (float32), 2^-53 (float64)."""
    return torch.finfo(dtype).eps / 2


def gamma(n: int, dtype: torch.dtype) -> float:
    """gamma_n = n u / (1 - n u): the relative error bound of an n-term dot product."""
    nu = n * unit_roundoff(dtype)
    if nu >= 0.5:
        raise ValueError(f"gamma: {n} terms is too many for {dtype} error bounds")
    return nu / (1 - nu)


_INF = {dt: (torch.tensor(math.inf, dtype=dt), torch.tensor(-math.inf, dtype=dt)) for dt in (torch.float32, torch.float64)}


def _tiny(dtype: torch.dtype) -> float:
    return torch.finfo(dtype).tiny  # smallest normal: bounds underflow, flush-to-zero included


@dataclass(frozen=True)
class ErrorModel:
    """Error terms for bound computations carried out in `dtype`; all zero when not `sound`."""

    dtype: torch.dtype
    sound: bool = True

    # --- coefficients (Python floats; multiply magnitudes by them)
    def compute_rel(self, n_terms: int) -> float:
        """Relative error of our own n-term dot products (plus a bias term) in `dtype`, with a
        factor 2 of headroom for the rounding of the error computation itself."""
        return 2.0 * gamma(n_terms + 2, self.dtype) if self.sound else 0.0

    def network_rel(self, n_in: int) -> float:
        """Relative error of the network's own float32/float64 evaluation of a layer with n_in
        inputs (casts of weights, bias and input to float32 included)."""
        return gamma(n_in + 3, _NETWORK_EVAL_DTYPE) if self.sound else 0.0

    def compute_abs(self, n_terms: int) -> float:
        return (n_terms + 2) * _tiny(self.dtype) if self.sound else 0.0

    def network_abs(self, n_in: int) -> float:
        return (n_in + 3) * _tiny(_NETWORK_EVAL_DTYPE) if self.sound else 0.0

    @property
    def u(self) -> float:
        return unit_roundoff(self.dtype) if self.sound else 0.0

    # --- outward rounding of finished bounds
    def up(self, x: torch.Tensor) -> torch.Tensor:
        if not self.sound:
            return x
        return torch.nextafter(x, _INF[x.dtype][0])

    def down(self, x: torch.Tensor) -> torch.Tensor:
        if not self.sound:
            return x
        return torch.nextafter(x, _INF[x.dtype][1])

    def outward(self, lo: torch.Tensor, hi: torch.Tensor, err: torch.Tensor | float = 0.0):
        """[lo - err, hi + err], each end moved one ulp further out (no-op unless sound)."""
        if not self.sound:
            return lo, hi
        return self.down(lo - err), self.up(hi + err)

    # --- the input
    def input_bounds(self, lo: torch.Tensor, hi: torch.Tensor):
        """Widen the input box to hold the float32 rounding of any of its points (a float64
        input cast to float32 moves by at most u32 |x|)."""
        if not self.sound:
            return lo, hi
        u32 = unit_roundoff(_NETWORK_EVAL_DTYPE)
        t = _tiny(_NETWORK_EVAL_DTYPE)
        return self.down(lo - (u32 * lo.abs() + t)), self.up(hi + (u32 * hi.abs() + t))
