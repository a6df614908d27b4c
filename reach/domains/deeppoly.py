"""DeepPoly (Singh et al. 2019) / CROWN-style back-substitution, ERAN flavour.

For every neuron of every layer, linear upper and lower bounds in terms of an earlier layer are
obtained by substituting the ReLU relaxations backwards, layer by layer, down to the input box;
at every layer on the way the bound is concretised on that layer's box and the best kept (ERAN).
The first stage of that chain is interval propagation from the earlier layers' tightened bounds,
so DeepPoly is never looser than interval.

The paper's symbols, per affine layer k (`z_k = W_k x_k + b_k`, `x_{k+1} = relu(z_k)`):
- `l_k, u_k`: concrete bounds of z_k (`AbstractLayer.lower`, `.upper`);
- the ReLU's two linear bounds (`ReluRelaxation`): for an unstable neuron (l < 0 < u) the upper
  line `x <= lambda z + mu` with slope lambda = u / (u - l) and intercept mu = -lambda l, and the
  lower line `x >= alpha z` with the adaptive alpha = 1 if u > -l else 0; stable neurons are
  exact (slopes 1 and 1 when active, 0 and 0 when dead, intercept 0);
- a bound being back-substituted: rows `Lambda` (lam in the code) over some layer's neurons and a
  constant `a`, `Lambda x + a`; its positive part Lambda+ (P) takes the upper line and its
  negative part Lambda- (N) the lower line, so through a ReLU Lambda becomes
  `M = Lambda+ lambda + Lambda- alpha` and the constant gains `Lambda+ (lambda b + mu) + Lambda- alpha b`;
  over a box [lo, hi], `sup Lambda x = Lambda+ hi + Lambda- lo`.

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

import ctypes
import math
import threading
from dataclasses import dataclass
from typing import NamedTuple

import torch

from ..box import Box
from ..crown import clamp_slopes
from .. import native
from ..network import LayerParams, Network
from ..rounding import gamma
from .base import Domain, LayerBounds, Result, interval_relu
from .interval import interval_affine

__all__ = ["DeepPoly", "NativeDeepPoly", "LinearBounds", "ReluRelaxation", "BoxVectors", "Substitution", "AbstractLayer"]


@dataclass
class LinearBounds:
    """Sound linear bounds of the output in terms of the input, valid on `input`:
    `lower_A @ x + lower_b <= f(x) <= upper_A @ x + upper_b` with A of shape (B, n_out, n_in)."""

    lower_A: torch.Tensor
    lower_b: torch.Tensor
    upper_A: torch.Tensor
    upper_b: torch.Tensor


class ReluRelaxation(NamedTuple):
    """DeepPoly's two lines for x = relu(z) on [l, u], per neuron, each (B, n):
    `lower_slope z <= x <= upper_slope z + upper_intercept`. In sound mode the upper slope and
    intercept are rounded up (a steeper line through the same point stays above the ReLU)."""

    upper_slope: torch.Tensor  # lambda = u / (u - l) (unstable), 1 (active), 0 (dead)
    upper_intercept: torch.Tensor  # mu = -lambda l (unstable), 0 (stable)
    lower_slope: torch.Tensor  # alpha: 1 if u > -l else 0, or given (unstable); 1 (active), 0 (dead)


class BoxVectors(NamedTuple):
    """A box [lo, hi] (B, n) as DeepPoly concretises over it: the box widened by a rounding
    slack, [lower, upper] = [c - w, c + w] with c the centre and w the radius plus the slack, so
    that `sup over the box of L x <= L+ upper + L- lower` holds for the computed products
    (_box_vectors). `scaled_*` are the same times 2^s, s >= 0 chosen so that their products stay
    far from the subnormal range and from overflow; `unscale` = 2^-s (1.0 and the same tensors
    when not scaled)."""

    lower: torch.Tensor
    upper: torch.Tensor
    scaled_lower: torch.Tensor
    scaled_upper: torch.Tensor
    unscale: float


class Substitution(NamedTuple):
    """What one step of a chain through layer i needs, computed once per layer for every later
    chain. Rows Lambda over x_{i+1} become `M = Lambda+ lambda + Lambda- alpha` over z_i, then
    `M W_i` over x_i, and the constant gains `Lambda- c_neg + Lambda+ c_pos` with
    `c_neg = alpha (b_i - v_i)`, `c_pos = lambda (b_i + v_i) + mu`, which is
    `M b_i + Lambda+ mu + |M| v_i`: the bias, the upper lines' intercepts and the rounding slack
    v_i (DeepPoly._subst_error; |M| = Lambda+ lambda - Lambda- alpha, as slopes are >= 0).
    Without ReLU the slopes are 1 and the intercept 0. Each vector is stacked with the matching
    concretisation vector of x_{i+1}'s box, so one product serves both: `with_neg` (B, 2, n) =
    [c_neg, scaled lower], `with_pos` (B, 2, n) = [c_pos, scaled upper], `unscale` undoing the
    scaling of the second row."""

    with_neg: torch.Tensor
    with_pos: torch.Tensor
    unscale: float

    def rows(self, output_box: BoxVectors, scaled: bool):
        """(with_neg, with_pos, unscale) with the box rows scaled or not."""
        if scaled:
            return self.with_neg, self.with_pos, self.unscale
        return (torch.stack([self.with_neg[:, 0], output_box.lower], dim=1),
                torch.stack([self.with_pos[:, 0], output_box.upper], dim=1), 1.0)


@dataclass
class AbstractLayer:
    """DeepPoly's abstract element of affine layer k, once its bounds are final: what every
    later chain reads."""

    lower: torch.Tensor  # l_k (B, n_k): concrete bounds of z_k
    upper: torch.Tensor  # u_k
    magnitude: torch.Tensor  # bounds |z_k| (B, n_k), for the rounding terms
    subst_error: torch.Tensor  # v_k (B, n_k): see DeepPoly._subst_error
    relaxation: ReluRelaxation | None  # None for a layer without ReLU
    output_box: BoxVectors  # of x_{k+1}: relu(z_k), or z_k without ReLU
    substitution: Substitution


def _mv(A: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """Batched matrix-vector products against the rows of A: A (B, R, n) or (R, n), X (B, k, n)
    -> (B, k, R), [b, j, r] = A[b, r] . X[b, j]. Computed as X A^T on a transposed view of A,
    which BLAS does several times faster than A X for k this small."""
    if A.dim() == 2:
        return X @ A.t()
    return torch.bmm(X, A.transpose(1, 2))


_CACHE = threading.local()  # per thread and device: a workspace kept between calls (see _Workspace)
_CACHE_MAX = 1 << 23  # elements per buffer; larger workspaces are not kept
_WORKSPACE_MIN = 1 << 15  # elements below which a chain allocates fresh tensors instead


class _Workspace:
    """The allocator of one back-substitution chain's (B, 2R, n) tensors (Lambda, Lambda+, M and
    the next Lambda): `take(shape, *live)` gives a tensor of `shape` in a buffer that holds none
    of the tensors in `live`; three buffers always suffice, since a step has at most two live
    while it writes a third. Fresh tensors of that size cost page faults at every allocation, so
    up to `_CACHE_MAX` elements per buffer the buffers are kept for the thread's next chain:
    nothing returned to a caller may live in them (`holds`). Chains under `_WORKSPACE_MIN`
    elements (one box) are cheaper without the bookkeeping: `take` returns None there, which
    torch's `out=` reads as "allocate"."""

    def __init__(self, size: int, dtype: torch.dtype, device: torch.device):
        if size < _WORKSPACE_MIN:
            self.bufs = []
            return
        if size <= _CACHE_MAX:
            cache = getattr(_CACHE, "bufs", None)
            if cache is None:
                cache = _CACHE.bufs = {}
            bufs = cache.get((dtype, device))
            if bufs is None or bufs[0].numel() < size:
                bufs = cache[(dtype, device)] = [torch.empty(size, dtype=dtype, device=device) for _ in range(3)]
        else:
            bufs = [torch.empty(size, dtype=dtype, device=device) for _ in range(3)]
        self.bufs = bufs

    def take(self, shape: tuple[int, ...], *live: torch.Tensor) -> torch.Tensor | None:
        if not self.bufs:
            return None
        busy = {t.data_ptr() for t in live}
        buf = next(b for b in self.bufs if b.data_ptr() not in busy)
        return buf[: math.prod(shape)].view(shape)

    def holds(self, t: torch.Tensor) -> bool:
        return any(t.data_ptr() == b.data_ptr() for b in self.bufs)


_SHARED_STEP_MIN = 16  # boxes from which a chain's shared first step is one product (_shared_relu_step)
_SHARED_STEP_MAX_IN = 64  # ... for layers of at most this many inputs: it does 2x the multiply-adds
_SHARED_STEP_MAX_Q = 1 << 22  # ... and a Q of at most this many elements (its own memory pass)


def _shared_step_pays(B: int, R2: int, W: torch.Tensor) -> bool:
    """Whether `_shared_relu_step` is faster than forming M: it saves M's three passes over the
    batch's largest tensor (B, 2R, n) but does twice the multiply-adds of M W and forms
    Q (2n, 2R, n_in) first, so it pays for many boxes over narrow layers only. Measured, one
    thread: 15-32-32-5 and 5-(6x50)-5 at 1,024-4,096 boxes 1.3-2x faster with it; mnist_fc
    256x4 (layers of 784 and 256 inputs) 15x slower at 16 boxes (Q 67 M elements), 2.5x at 64."""
    n, n_in = W.shape
    return B >= _SHARED_STEP_MIN and n_in <= _SHARED_STEP_MAX_IN and 2 * n * R2 * n_in <= _SHARED_STEP_MAX_Q


def _shared_relu_step(P: torch.Tensor, N: torch.Tensor, relax: ReluRelaxation, W: torch.Tensor,
                      out: torch.Tensor | None) -> torch.Tensor:
    """`M W` for rows shared by the batch, Lambda = P + N (2R, n) with P >= 0 >= N, through a ReLU
    layer: M = P diag(lambda_b) + N diag(alpha_b) differs per box b only by the slopes, so
    (M W)[b, r, j] = sum_i lambda_bi (P_ri W_ij) + alpha_bi (N_ri W_ij) is one product of the
    slopes [lambda, alpha] (B, 2n) with the shared Q = [P^T * W; N^T * W] (2n, 2R n_in), instead of
    forming M (B, 2R, n), which costs three passes over the batch's largest tensor.
    Rounding: for each (r, i) at most one of P_ri, N_ri is nonzero, and a zero term is an exact
    zero in any order of summation (x + 0 = x, fma(a, 0, c) = c), so each coefficient is a sum of
    at most n products of two roundings each (Q's and the slope's): within gamma_{n+1} A |W| of
    the exact M W, A = |M|. DeepPoly._subst_error charges G A |W| m for this step with
    G = (gamma_n + gamma_3)(1 + gamma_3) >= gamma_{n+1} (for (n + 1) u < 1/2), and the u A zmax
    it charges for M's own rounding is not needed here: the bound stays sound."""
    n, n_in = W.shape
    R2 = P.shape[0]
    Wt = W.unsqueeze(1)  # (n, 1, n_in)
    Q = torch.cat([P.t().unsqueeze(-1) * Wt, N.t().unsqueeze(-1) * Wt], dim=0)  # (2n, 2R, n_in)
    S = torch.cat([relax.upper_slope, relax.lower_slope], dim=1)  # (B, 2n)
    Qv = Q.view(2 * n, R2 * n_in)
    if out is None:
        return torch.mm(S, Qv).view(-1, R2, n_in)
    torch.mm(S, Qv, out=out.view(S.shape[0], R2 * n_in))
    return out


def _intersect_known(z_lo: torch.Tensor, z_hi: torch.Tensor, bounds: LayerBounds, dtype: torch.dtype) -> LayerBounds:
    """[z_lo, z_hi] within `bounds` (sound bounds of the same pre-activation, in any dtype: rounded
    outward to `dtype`), per box; a box whose intersection would be empty keeps [z_lo, z_hi]."""
    g = Box(bounds[0].to(z_lo.device), bounds[1].to(z_lo.device), _check=False).to(dtype)
    lo, hi = torch.maximum(z_lo, g.lower), torch.minimum(z_hi, g.upper)
    bad = (lo > hi).any(dim=1, keepdim=True)
    return torch.where(bad, z_lo, lo), torch.where(bad, z_hi, hi)


def _matmul(M: torch.Tensor, W: torch.Tensor, out: torch.Tensor | None) -> torch.Tensor:
    """M (..., n) @ W (n, m) as one matrix product over M's rows, into `out` if given."""
    rows = M.view(-1, M.shape[-1])
    if out is None:
        return torch.mm(rows, W).view(*M.shape[:-1], W.shape[1])
    torch.mm(rows, W, out=out.view(-1, W.shape[1]))
    return out


_native_cache = native.PerNetwork()  # DeepPoly._native_arrays per parameter list


class _NativeExtras(ctypes.Structure):
    """Extras<T> in deeppoly.cpp: what a call adds to the boxes (null pointers where absent)."""

    _fields_ = [("known_lo", ctypes.c_void_p), ("known_hi", ctypes.c_void_p), ("given_lo", ctypes.c_void_p),
                ("given_hi", ctypes.c_void_p), ("infeasible", ctypes.c_void_p), ("scores", ctypes.c_void_p),
                ("alpha", ctypes.c_void_p), ("layout", ctypes.c_void_p)]


class DeepPoly(Domain):
    """`native=True`: the same computation in reach's C++ kernel (reach/native/deeppoly.cpp, built
    for this CPU at first use), one box at a time with its own unstable neurons, for boxes on the
    CPU and calls without multipliers (`lagrange`) and with `concretize_every_layer` (known and
    given bounds, split constraints, slopes, branching scores and output-only calls are taken);
    anything else runs the torch code."""

    name = "deeppoly"

    def __init__(
        self,
        sound: bool = True,
        dtype: torch.dtype = torch.float64,
        refine_stable: bool = False,
        concretize_every_layer: bool = True,
        native: bool = False,
    ):
        super().__init__(sound, dtype)
        if not isinstance(native, bool):
            raise TypeError(f"deeppoly: native must be True or False, got {native!r}")
        self.native = native
        self.refine_stable = refine_stable
        # False gives plain back-substitution (CROWN-style): concretised on the input box only,
        # not intersected with interval bounds; it can then be looser than interval.
        self.concretize_every_layer = concretize_every_layer

    # ------------------------------------------------------------------ per-layer quantities
    def _box_vectors(self, lo: torch.Tensor, hi: torch.Tensor) -> BoxVectors:
        """The concretisation vectors of a layer box (BoxVectors), w = radius + rounding slack.
        The slack 5 gamma_{n+2} max(|lo|, |hi|) covers the rounding of c, of the radius and of
        c +- w (a few u |x|) and the n-term products L+ upper and L- lower (gamma_n |L| |x|):
        the widened box's corners stay that far outside [lo, hi]."""
        c = (lo + hi) / 2
        w = (hi - lo) / 2
        if self.sound:
            n = lo.shape[-1]
            w = w + 5 * gamma(n + 2, self.dtype) * torch.maximum(lo.abs(), hi.abs()) + self.err.compute_abs(n)
        lower, upper = c - w, c + w
        # the same vectors times 2^s, for the products with Lambda- and Lambda+ (_backsubstitute):
        # m 2^s <= 2^T keeps them far from overflow, and lifts the error floor (n + 2) tiny far
        # above the subnormal range
        if lower.numel() < 4096:  # too small for subnormals to cost anything
            return BoxVectors(lower, upper, lower, upper, 1.0)
        m = float(torch.maximum(lower.abs().amax(), upper.abs().amax()))
        if not (0.0 < m < math.inf):
            return BoxVectors(lower, upper, lower, upper, 1.0)
        T = 64 if self.dtype == torch.float32 else 256
        s = max(0, min(T, T - math.frexp(m)[1]))
        if s == 0:
            return BoxVectors(lower, upper, lower, upper, 1.0)
        f = math.ldexp(1.0, s)
        return BoxVectors(lower, upper, lower * f, upper * f, math.ldexp(1.0, -s))

    def _relaxation(self, z_lo: torch.Tensor, z_hi: torch.Tensor) -> ReluRelaxation:
        """The ReLU's upper and lower lines on [z_lo, z_hi] (ReluRelaxation)."""
        pos = z_lo >= 0
        unstable = (z_lo < 0) & (z_hi > 0)
        one = pos.to(z_lo.dtype)
        denom = torch.where(unstable, z_hi - z_lo, 1.0)
        su = z_hi / denom
        if self.sound:  # a steeper upper line stays valid; its intercept is rounded up
            u = self.err.u
            su = self.err.up(su * (1 + 2 * u))
            tu = self.err.up(-su * z_lo * (1 + u))
        else:
            tu = -su * z_lo
        su = torch.where(unstable, su, one)
        tu = torch.where(unstable, tu, 0.0)
        sl = torch.where(unstable, (z_hi > -z_lo).to(z_lo.dtype), one)
        return ReluRelaxation(upper_slope=su, upper_intercept=tu, lower_slope=sl)

    def _subst_error(self, p: LayerParams, mag: torch.Tensor, eps: torch.Tensor, z_lo: torch.Tensor,
                     z_hi: torch.Tensor) -> torch.Tensor:
        """v (B, n): per-neuron slack such that `|M| v`, added to the constant when rows M over
        z = W x + b (this layer's output) are substituted through the layer, covers every rounding
        of that step and the network's own error on z. With n = n_out, n' = n_in, u the unit
        roundoff, G = (gamma_n + gamma_3)(1 + gamma_3), zmax = max(|l|, |u|) >= |z|, m >= |x|
        and A = Lambda+ lambda - Lambda- alpha = |M*| (M* the exact M of the rows Lambda):
        - M: each entry is one product, P_j lambda_j or N_j alpha_j (the other term is an exact
          0), so |M - M*| <= u A, and lam x <= M z + u A zmax + Lambda+ mu (ReLU lines);
        - M z = M W x + M b + M delta with |delta| <= eps (the network's error): |M| eps <= (1 + u) A eps;
        - fl(M W) is off by gamma_n |M| |W| per coefficient: gamma_n (1 + u) A |W| m on the bound;
        - the constant's n-term products Lambda- c_neg + Lambda+ c_pos and the rounding of
          c_neg, c_pos: G (A |b| + A v + Lambda+ mu), and Lambda+ mu <= (1 + 6u) A zmax
          (mu = up(-lambda l (1 + u)), |l| <= zmax);
        so A v >= u A zmax + (1 + u) A eps + G A (|W| m + |b|) + G A v + G (1 + 6u) A zmax holds
        with v = (u zmax + (1 + u) eps + G (mag / (1 - gamma_{n'+1}) + (1 + 6u) zmax)) / (1 - G),
        mag = fl(|W| m + |b|) >= (1 - gamma_{n'+1})(|W| m + |b|). Without ReLU M = Lambda exactly
        and there is no intercept: v = (eps + G mag / (1 - gamma_{n'+1})) / (1 - G). Computed
        with a factor (1 + 8u) for its own few roundings, plus the underflow terms as before.
        Nothing here depends on the slopes' values, so it holds for any alpha in [0, 1]."""
        if not self.sound:
            return torch.zeros_like(mag)
        u = self.err.u
        G = (gamma(p.n_out, self.dtype) + gamma(3, self.dtype)) * (1 + gamma(3, self.dtype))
        up = (1 + 8 * u) / (1 - G)
        per_mag = G / (1 - gamma(p.n_in + 1, self.dtype))
        if p.relu:
            zmax = torch.maximum(z_lo.abs(), z_hi.abs())
            v = (zmax * (u + G * (1 + 6 * u)) + mag * per_mag + eps * (1 + u)) * up
        else:
            v = (mag * per_mag + eps) * up
        tiny = self.layer_abs(p) if p.evaluated else self.err.compute_abs(max(p.n_in, p.n_out))
        return v + 2 * tiny

    def _substitution(self, p: LayerParams, relax: ReluRelaxation | None, v: torch.Tensor,
                      output_box: BoxVectors) -> Substitution:
        """Layer i's Substitution: c_neg = alpha (b - v) and c_pos = lambda (b + v) + mu, so that
        Lambda- c_neg + Lambda+ c_pos = M b + Lambda+ mu + |M| v (see Substitution)."""
        if relax is not None:
            su, tu, sl = relax
            c_neg = sl * (p.b - v)
            c_pos = su * (p.b + v) + tu
        else:  # x_{i+1} = z_i: slopes 1, no intercept
            c_neg, c_pos = p.b - v, p.b + v
        return Substitution(torch.stack([c_neg, output_box.scaled_lower], dim=1),
                            torch.stack([c_pos, output_box.scaled_upper], dim=1), output_box.unscale)

    # ------------------------------------------------------------------ the chain
    def _backsubstitute(self, params, k, rows, layers: list[AbstractLayer], eps_k, input_box: BoxVectors,
                        keep_linear=False, scaled=True, scores=None, lagrange=None):
        """Upper bounds of the stacked rows [z_k[rows]; -z_k[rows]], (B, 2R), best over stages,
        from `layers` (the abstract elements of layers 0..k-1) and `eps_k`, the network's own
        evaluation error of z_k (B, n_k).
        `scores`, a list, receives per layer i (from k-1 down) what the upper lines' intercepts
        cost the lower bounds of the rows, summed over rows: sum_r [lam_{R+r}]_+ mu_i, (B, n_i),
        or None for a layer without ReLU (BaBSR's intercept score, reach.relu_bab).
        `lagrange[i]`, (B, R, n_i) or None: multipliers mu added to the negated rows' coefficients
        of z_i (beta-CROWN's split terms: -z_r <= -z_r + mu . z_i wherever mu_j z_ij >= 0 on the
        inputs bounded). Only signs that layer i's bounds allow are kept (mu_j >= 0 where
        l_ij >= 0, <= 0 where u_ij <= 0, 0 elsewhere), so any mu gives a sound bound; the
        rounding of the added products is charged to the constant term.
        `scaled`: concretise with the pre-scaled box vectors (BoxVectors); should any bound
        come out non-finite, the chain is recomputed without them, so that an overflow of the
        scaled products can never show."""
        p = params[k]
        # lam: rows [W; -W] of the neurons bounded, (2R, n) shared by the batch until the first
        # relaxation, or (B, 2R, n) with per-box rows; a: [b; -b] + [e; e], (B, 2R)
        if rows is None:  # every neuron
            lam, a = p.W_pm, p.b_pm + torch.cat([eps_k, eps_k], dim=1)
        elif rows.dim() == 1:  # the same neurons for every box
            pm = torch.cat([rows, rows + p.n_out])
            e = eps_k[:, rows]
            lam, a = p.W_pm[pm], p.b_pm[pm] + torch.cat([e, e], dim=1)
        else:  # rows (B, R): a different set of neurons per box
            pm = torch.cat([rows, rows + p.n_out], dim=1)  # (B, 2R)
            e = eps_k.gather(1, rows)
            lam, a = p.W_pm[pm], p.b_pm[pm] + torch.cat([e, e], dim=1)
        B, R2 = a.shape
        width = max(max(q.n_in, q.n_out) for q in params[:k])
        ws = _Workspace(B * R2 * width, lam.dtype, lam.device)
        best = None
        for i in range(k - 1, -1, -1):
            # lam is in terms of x_{i+1} = act(z_i); relax that activation, then substitute z_i
            q, layer = params[i], layers[i]
            # Lambda = Lambda+ + Lambda-: the upper line for the positive coefficients, the lower
            # line for the negative ones, and nothing that cancels in floating point
            P = torch.clamp(lam, min=0, out=ws.take(lam.shape, lam))
            N = torch.clamp(lam, max=0, out=ws.take(lam.shape, lam, P))
            # rows [c_neg, lower] and [c_pos, upper] (x_{i+1}'s box, maybe pre-scaled)
            Xn, Xp, inv = layer.substitution.rows(layer.output_box, scaled)
            if i + 1 < k and self.concretize_every_layer:  # on x_{i+1}'s box (stage k-1: interval, known)
                y1 = _mv(N, Xn)  # (B, 2, 2R): N c_neg, N lower
                y2 = _mv(P, Xp)  # P c_pos, P upper
                if inv != 1.0:
                    y1[:, 1] *= inv
                    y2[:, 1] *= inv
                s1, c1, s2, c2 = y1[:, 0], y1[:, 1], y2[:, 0], y2[:, 1]
                best = self._keep_best(best, c1, c2, a)
            else:
                s1 = _mv(N, Xn[:, :1])[:, 0]
                s2 = _mv(P, Xp[:, :1])[:, 0]
            a_new = a + s1 + s2
            if self.sound:
                a_new = a_new + 2 * self.err.u * (a.abs() + s1.abs() + s2.abs())
            a = a_new
            if q.relu:
                relax = layer.relaxation
                if scores is not None:  # P's rows R.. are the negated rows: their upper = -lower bound
                    scores.append((P.narrow(-2, R2 // 2, R2 // 2) * relax.upper_intercept.unsqueeze(1)).sum(dim=-2))
                split_terms = lagrange is not None and lagrange[i] is not None
                if lam.dim() == 2 and not split_terms and _shared_step_pays(B, R2, q.W):
                    # rows shared by the batch: M W in one product, M never formed (_shared_relu_step)
                    lam = _shared_relu_step(P, N, relax, q.W, ws.take((B, R2, q.n_in), P, N))
                    continue
                # (B, 2R, n_{i+1}); lam is dead, its buffer takes M
                M = torch.mul(P, relax.upper_slope.unsqueeze(1), out=ws.take((B, R2, q.n_out), P, N))
                M.addcmul_(N, relax.lower_slope.unsqueeze(1))  # adds an exact 0 wherever P is nonzero
                if split_terms:
                    a = self._add_lagrange(M, a, lagrange[i], layer, q)
            else:
                M = lam
                if scores is not None:
                    scores.append(None)
            lam = _matmul(M, q.W, ws.take((*M.shape[:-1], q.n_in), M))  # (B, 2R, n_i); lam and P are dead
        P = torch.clamp(lam, min=0, out=ws.take(lam.shape, lam))
        N = torch.clamp(lam, max=0, out=ws.take(lam.shape, lam, P))
        lower, upper = (input_box.scaled_lower, input_box.scaled_upper) if scaled else input_box[:2]
        inv = input_box.unscale if scaled else 1.0
        c1 = _mv(N, lower.unsqueeze(1))[:, 0]
        c2 = _mv(P, upper.unsqueeze(1))[:, 0]
        if inv != 1.0:
            c1 = c1 * inv
            c2 = c2 * inv
        best = self._keep_best(best, c1, c2, a)
        was_scaled = input_box.unscale != 1.0 or any(layers[i].output_box.unscale != 1.0 for i in range(k - 1))
        if scaled and was_scaled and not bool(torch.isfinite(best).all()):
            if scores is not None:
                scores.clear()
            return self._backsubstitute(params, k, rows, layers, eps_k, input_box, keep_linear, scaled=False,
                                        scores=scores, lagrange=lagrange)
        if keep_linear and ws.holds(lam):
            lam = lam.clone()  # out of the workspace, which the next chain reuses
        linear = (lam, a) if keep_linear else None
        return best, linear

    def _add_lagrange(self, M, a, mu, layer: AbstractLayer, q: LayerParams):
        """M (B, 2R, n_i) += mu on the negated rows (in place), and the constant a (B, 2R) gets
        mu . b_i (the bias part of mu . z_i, which the substitution of lam does not see) plus
        the rounding: |mu| v_i (products with W and the network's error, as for M), the
        addition M + mu (u (|M| + |mu|) |z_i|) and the n_i-term sum mu . b_i (gamma |mu| |b_i|)."""
        R = a.shape[1] // 2
        mu = mu.to(device=M.device, dtype=M.dtype)
        mu = torch.where((layer.lower >= 0).unsqueeze(1), mu.clamp(min=0),
                         torch.where((layer.upper <= 0).unsqueeze(1), mu.clamp(max=0), torch.zeros_like(mu)))
        low = M[:, R:]
        extra = (mu * q.b).sum(dim=-1)
        if self.sound:
            mag = layer.magnitude.unsqueeze(1)  # bounds |z_i|
            u = self.err.u
            g = 2 * gamma(q.n_out + 2, self.dtype)
            err = (mu.abs() * (layer.subst_error.unsqueeze(1) + 2 * u * mag + g * q.absb)).sum(dim=-1)
            err = err + 2 * u * (low.abs() * mag).sum(dim=-1)
            extra = extra + 2 * err  # twice: covers the rounding of these sums themselves
        low.add_(mu)
        a = a.clone()
        a[:, R:] = self.err.up(a[:, R:] + extra)
        return a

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

    def _tighten(self, z_lo, z_hi, best, rows, unstable):
        """Layer bounds with the chain's bounds `best` (B, 2R) of `rows` written in: intersected
        with the interval bounds when concretising at every layer, and, with per-neuron `rows`,
        only where the neuron is unstable in the box, so that a box's bounds do not depend on
        which other boxes share its batch."""
        R = z_lo.shape[1] if rows is None else rows.shape[-1]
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
            new_hi = torch.where(keep, new_hi, old_hi)
            new_lo = torch.where(keep, new_lo, old_lo)
        if rows is None:
            return new_lo, new_hi
        if rows.dim() == 1:  # not in place: the caller may still hold the interval bounds
            return z_lo.index_copy(1, rows, new_lo), z_hi.index_copy(1, rows, new_hi)
        return z_lo.scatter(1, rows, new_lo), z_hi.scatter(1, rows, new_hi)

    # ------------------------------------------------------------------ native kernel
    def _native_arrays(self, lib, params: list[LayerParams]):
        """The per-network arguments of reach_deeppoly_*: widths, ReLU flags, weight and bias
        pointers, per layer the coefficients this class computes in Python (Coef in
        deeppoly.cpp, 11 doubles), and the weights laid out for the kernel's loops (made once
        here: for mnist_fc's 784-input layers that was most of a one-box call)."""
        L, e, dt = len(params), self.err, self.dtype
        u = e.u
        coef = []
        for p in params:
            if self.sound:
                G = (gamma(p.n_out, dt) + gamma(3, dt)) * (1 + gamma(3, dt))
                tiny = self.layer_abs(p) if p.evaluated else e.compute_abs(max(p.n_in, p.n_out))
                coef += [self.layer_rel(p), self.layer_abs(p),
                         e.network_rel(p.n_in) if p.evaluated else 0.0, e.network_abs(p.n_in) if p.evaluated else 0.0,
                         u + G * (1 + 6 * u), G / (1 - gamma(p.n_in + 1, dt)), 1 + u, (1 + 8 * u) / (1 - G), 2 * tiny,
                         5 * gamma(p.n_out + 2, dt), e.compute_abs(p.n_out)]
            else:
                coef += [0.0] * 11
        n0 = params[0].n_in
        scalars = [5 * gamma(n0 + 2, dt) if self.sound else 0.0, e.compute_abs(n0), u]
        Ws = [p.W.contiguous() for p in params]
        bs = [p.b.contiguous() for p in params]
        dims = (ctypes.c_int32 * (L + 1))(n0, *(p.n_out for p in params))
        W = (ctypes.c_void_p * L)(*(w.data_ptr() for w in Ws))
        b = (ctypes.c_void_p * L)(*(b.data_ptr() for b in bs))
        f32 = self.dtype == torch.float32
        layout = native.Owned((lib.reach_deeppoly_layout_f32 if f32 else lib.reach_deeppoly_layout_f64)(L, dims, W, b),
                              lib.reach_deeppoly_layout_free_f32 if f32 else lib.reach_deeppoly_layout_free_f64)
        return (dims, (ctypes.c_int32 * L)(*(int(p.relu) for p in params)), W, b,
                (ctypes.c_double * len(coef))(*coef), (ctypes.c_double * 3)(*scalars), layout, Ws, bs)

    def _run_native(self, network: Network, box: Box, known=None, given=None, branching_scores=False, alpha=None,
                    output_only=False) -> Result | None:
        """`run` in the native kernel, or None where it cannot run (then the torch code does)."""
        lib = native.library_for("DeepPoly(native=True)")
        if lib is None:
            return None
        lo, hi, batch_shape, empty = self.prepare(network, box)
        if lo.device.type != "cpu":
            return None
        params = network.params(self.dtype, lo.device)
        dims, relu, W, b, coef, scalars, layout, _, _ = _native_cache.get(
            params, self.sound, lambda: self._native_arrays(lib, params))
        lo, hi = lo.contiguous(), hi.contiguous()
        B, L, n_out = lo.shape[0], len(params), params[-1].n_out
        zs = [(torch.empty(B, p.n_out, dtype=self.dtype), torch.empty(B, p.n_out, dtype=self.dtype)) for p in params]
        z_lo = (ctypes.c_void_p * L)(*(z[0].data_ptr() for z in zs))
        z_hi = (ctypes.c_void_p * L)(*(z[1].data_ptr() for z in zs))
        chained = L > 1  # a one-layer network has no chain: its bounds are interval's, no linear bounds
        lin_A = torch.empty(B, 2 * n_out, lo.shape[1] if chained else 0, dtype=self.dtype)
        lin_a = torch.empty(B, 2 * n_out if chained else 0, dtype=self.dtype)
        keep = []  # what the pointers below name, alive through the call
        extras = _NativeExtras(layout=layout.ptr)

        def address(arr):
            keep.append(arr)
            return ctypes.addressof(arr)

        if known is not None:
            k_lo, k_hi = self._per_layer_bounds(known, params, B, lo.device, keep, "known", skip_last=True)
            extras.known_lo, extras.known_hi = address(k_lo), address(k_hi)
        infeasible = torch.zeros(B, dtype=torch.uint8)
        if given is not None:
            g_lo, g_hi = self._per_layer_bounds(given, params, B, lo.device, keep, "given")
            extras.given_lo, extras.given_hi = address(g_lo), address(g_hi)
            extras.infeasible = infeasible.data_ptr()
        scores = None
        if branching_scores:
            scores = [torch.zeros(B, p.n_out, dtype=self.dtype) if (p.relu and k < L - 1) else None
                      for k, p in enumerate(params)]
            extras.scores = address((ctypes.c_void_p * L)(*(0 if t is None else t.data_ptr() for t in scores)))
        if alpha is not None:
            slopes = (ctypes.c_void_p * L)()
            for k, a in enumerate(alpha[:L]):
                if a is None or not params[k].relu:
                    continue
                a = clamp_slopes(a.detach().to(device=lo.device, dtype=self.dtype)).expand(B, params[k].n_out).contiguous()
                keep.append(a)
                slopes[k] = a.data_ptr()
            extras.alpha = address(slopes)
        fn = lib.reach_deeppoly_f32 if self.dtype == torch.float32 else lib.reach_deeppoly_f64
        flags = int(self.sound) | (2 * int(self.refine_stable)) | (4 * int(output_only))
        rc = fn(B, L, dims, relu, W, b, coef, scalars, lo.data_ptr(), hi.data_ptr(), z_lo, z_hi, lin_A.data_ptr(),
                lin_a.data_ptr(), ctypes.byref(extras), flags, torch.get_num_threads())
        if rc != 0:
            raise RuntimeError(f"deeppoly: the native kernel refused its arguments (code {rc})")
        x_lo, x_hi = interval_relu(*zs[-1]) if params[-1].relu else zs[-1]
        res = Result(self.finish(x_lo, x_hi, batch_shape, empty), zs, Box(lo, hi, _check=False))
        res.extra["linear"] = (LinearBounds(-lin_A[:, n_out:], -lin_a[:, n_out:], lin_A[:, :n_out], lin_a[:, :n_out])
                               if chained else None)
        res.extra["infeasible"] = infeasible.bool()
        if scores is not None:
            res.extra["branching_scores"] = scores
        return res

    def _per_layer_bounds(self, bounds, params, B: int, device, keep: list, what: str, skip_last: bool = False):
        """Per-layer (lower, upper) bounds as the kernel reads them: two arrays of L pointers, null
        where a layer has none, each (B, n_k) in this dtype, rounded outward; the tensors go to
        `keep`, which the caller holds through the call."""
        L = len(params)
        lo_p, hi_p = (ctypes.c_void_p * L)(), (ctypes.c_void_p * L)()
        for k, kb in enumerate(bounds[:L]):
            if kb is None or (skip_last and k == L - 1):
                continue
            g = Box(kb[0].to(device), kb[1].to(device), _check=False).to(self.dtype)  # rounded outward
            n = params[k].n_out
            if g.lower.shape[-1] != n:
                raise ValueError(f"deeppoly: {what}[{k}] has {g.lower.shape[-1]} neurons, layer {k} has {n}")
            pair = (g.lower.expand(B, n).contiguous(), g.upper.expand(B, n).contiguous())
            keep.append(pair)
            lo_p[k], hi_p[k] = pair[0].data_ptr(), pair[1].data_ptr()
        return lo_p, hi_p

    # ------------------------------------------------------------------ entry point
    def run(self, network: Network, box: Box, given: list[LayerBounds | None] | None = None,
            branching_scores: bool = False, alpha: list | None = None, lagrange: list | None = None,
            output_only: bool = False, known: list[LayerBounds | None] | None = None) -> Result:
        """`given[k]`, if set, are known sound bounds of layer k's pre-activation (e.g. from LP)
        that are intersected in before the relaxation is chosen; or constraints on it (ReLU
        splits, reach.relu_bab: [0, inf) active, (-inf, 0] inactive), which restrict the bounds
        to the inputs whose pre-activation, as the network evaluates it, satisfies them. A box
        whose bounds cross after the intersection holds no such input: it is marked in
        `extra["infeasible"]` (B,) and its bounds from there on are meaningless (set to 0 to stay
        finite). `branching_scores=True` puts the output chain's intercept scores per layer
        (see _backsubstitute) in `extra["branching_scores"]`.

        For reach.relu_bab's optimised bound (alpha-/beta-CROWN's parameters, any values sound):
        `alpha[k]` (B, n_k), lower slopes of layer k's unstable neurons, clamped to [0, 1]
        (relu(z) >= alpha z for those); `lagrange[k]` (B, n_out, n_k), multipliers of the
        output chain (_backsubstitute); `output_only=True` back-substitutes the output layer only,
        the hidden layers keeping interval bounds intersected with `given` (pass sound ones).

        `known[k]`, if set, are sound bounds of layer k's pre-activation already proved for every
        box of the batch (reach.check's input splitting passes each leaf its parent's): they are
        intersected in *before* the neurons to back-substitute are chosen, so a neuron they show
        stable is not back-substituted (it keeps the interval bounds intersected with them; its
        ReLU is exact either way). Where the two would cross (rounding; a wrong `known`), the
        box keeps its own bounds."""
        if self.native and self.concretize_every_layer and lagrange is None and box.lower.device.type == "cpu":
            res = self._run_native(network, box, known, given, branching_scores, alpha, output_only)
            if res is not None:
                return res
        lo, hi, batch_shape, empty = self.prepare(network, box)
        params = network.params(self.dtype, lo.device)
        L = len(params)
        input_box = self._box_vectors(lo, hi)
        layers: list[AbstractLayer] = []
        x_lo, x_hi = lo, hi
        # plain interval propagation alongside, intersected in at every layer (so never looser
        # than interval); None while it is x's box itself (up to the first tightened layer),
        # where it would only repeat the same computation
        ibp = None
        layer_bounds: list[LayerBounds] = []
        linear = None
        infeasible = torch.zeros(lo.shape[0], dtype=torch.bool, device=lo.device)
        scores = [] if branching_scores else None
        for k, p in enumerate(params):
            if self.sound:
                mag = self.magnitude(p, x_lo, x_hi)
                eps = self.network_error(p, mag)  # 0.0 (a float) for unevaluated layers (with_spec)
                if not isinstance(eps, torch.Tensor):
                    eps = torch.zeros_like(mag)
            else:
                mag = torch.zeros(x_lo.shape[0], p.n_out, dtype=self.dtype, device=x_lo.device)
                eps = mag
            z_lo, z_hi = interval_affine(self, p, x_lo, x_hi, mag if self.sound else None)
            if ibp is not None:
                ibp_z = interval_affine(self, p, *ibp)
                z_lo, z_hi = torch.maximum(z_lo, ibp_z[0]), torch.minimum(z_hi, ibp_z[1])
            else:
                ibp_z = (z_lo, z_hi)
            tightened = False  # z's bounds made tighter than ibp_z here
            last = k == L - 1
            if known is not None and known[k] is not None and not last:
                z_lo, z_hi = _intersect_known(z_lo, z_hi, known[k], self.dtype)
            if k > 0 and (last or not output_only):
                unstable = (z_lo < 0) & (z_hi > 0)
                every = last or not p.relu or self.refine_stable
                rows = None if every else self._rows(unstable)
                if rows is None or rows.numel():
                    best, lin = self._backsubstitute(params, k, rows, layers, eps, input_box, keep_linear=last,
                                                     scores=scores if last else None,
                                                     lagrange=lagrange if last else None)
                    z_lo, z_hi = self._tighten(z_lo, z_hi, best, rows, unstable)
                    tightened = True
                    if lin is not None:
                        lam, a = lin
                        R = p.n_out if rows is None else rows.shape[-1]
                        linear = LinearBounds(-lam[:, R:], -a[:, R:], lam[:, :R], a[:, :R])
            if given is not None and given[k] is not None:
                g_lo, g_hi = given[k]
                # in this dtype, rounded outward (float64 bounds given to a float32 DeepPoly)
                g = Box(g_lo.to(z_lo.device), g_hi.to(z_lo.device), _check=False).to(self.dtype)
                z_lo = torch.maximum(z_lo, g.lower)
                z_hi = torch.minimum(z_hi, g.upper)
                tightened = k > 0  # layer 0's given bounds start the interval chain too
                crossed = (z_lo > z_hi).any(dim=1)
                if bool(crossed.any()):
                    infeasible |= crossed
                    z_lo = torch.where(infeasible.unsqueeze(1), 0.0, z_lo)
                    z_hi = torch.where(infeasible.unsqueeze(1), 0.0, z_hi)
            layer_bounds.append((z_lo, z_hi))
            x_lo, x_hi = interval_relu(z_lo, z_hi) if p.relu else (z_lo, z_hi)
            if last:  # no chain passes through the output layer
                break
            if k == 0:
                ibp_z = (z_lo, z_hi)
            if self.concretize_every_layer and (ibp is not None or tightened):
                ibp = interval_relu(*ibp_z) if p.relu else ibp_z
            relax = None
            if p.relu:
                relax = self._relaxation(z_lo, z_hi)
                if alpha is not None and alpha[k] is not None:
                    unstable_k = (z_lo < 0) & (z_hi > 0)
                    relax = relax._replace(
                        lower_slope=torch.where(unstable_k, clamp_slopes(alpha[k].to(device=z_lo.device, dtype=self.dtype)),
                                                relax.lower_slope))
            output_box = self._box_vectors(x_lo, x_hi)
            # what substituting through this layer needs, for every later layer's chain
            v = self._subst_error(p, mag, eps, z_lo, z_hi)
            substitution = self._substitution(p, relax, v, output_box)
            layers.append(AbstractLayer(z_lo, z_hi, mag, v, relax, output_box, substitution))
        out = self.finish(x_lo, x_hi, batch_shape, empty)
        res = Result(out, layer_bounds, Box(lo, hi, _check=False))
        res.extra["linear"] = linear
        res.extra["infeasible"] = infeasible
        if scores is not None:  # collected from layer L-2 down; None where no ReLU
            res.extra["branching_scores"] = scores[::-1] + [None]
        return res


class NativeDeepPoly(DeepPoly):
    """`deeppoly-native`: `DeepPoly(native=True)` under a name of its own, so that everything that
    takes a domain name (STAR's `refine.domain`, `verify --domain`) can ask for the kernel."""

    name = "deeppoly-native"

    def __init__(self, sound: bool = True, dtype: torch.dtype = torch.float64, refine_stable: bool = False,
                 concretize_every_layer: bool = True):
        super().__init__(sound, dtype, refine_stable=refine_stable, concretize_every_layer=concretize_every_layer,
                         native=True)
