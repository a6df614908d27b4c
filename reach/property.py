"""Output properties as unsafe sets: a union of polytopes, as in VNN-LIB (which asserts the unsafe
region). `reach.check` proves that no output of an input box reaches the unsafe set."""

from __future__ import annotations

import math

import torch

from .box import Box
from .rounding import gamma

__all__ = ["LinearProperty"]


def _tensor(x, what: str) -> torch.Tensor:
    try:
        t = torch.as_tensor(x, dtype=torch.float64) if not isinstance(x, torch.Tensor) else x.detach().to(torch.float64)
    except (TypeError, ValueError, RuntimeError) as e:
        raise ValueError(f"LinearProperty: {what} is not a numeric array ({e})") from None
    if not torch.isfinite(t).all():
        raise ValueError(f"LinearProperty: {what} has non-finite entries")
    return t


class LinearProperty:
    """Unsafe set of outputs: the union over j of the polytopes {y : A_j y <= b_j}.

    `unsafe` is a non-empty list of pairs (A_j of shape (k_j, n_out), b_j of shape (k_j,)), all
    with the same n_out. With `strict=True` the polytopes are open ({A_j y < b_j}); that is what
    `outside_box` builds, so an output on the target's boundary is not a violation."""

    def __init__(self, unsafe: list[tuple[torch.Tensor, torch.Tensor]], *, strict: bool = False):
        if isinstance(unsafe, tuple) and len(unsafe) == 2 and not isinstance(unsafe[0], tuple):
            raise ValueError("LinearProperty: pass a list of (A, b) pairs, e.g. [(A, b)], not a single pair")
        try:
            pairs = list(unsafe)
        except TypeError:
            raise ValueError("LinearProperty: `unsafe` must be a list of (A, b) pairs") from None
        if not pairs:
            raise ValueError("LinearProperty: the unsafe set needs at least one polytope (A, b)")
        self.A: list[torch.Tensor] = []
        self.b: list[torch.Tensor] = []
        n_out = None
        for j, pair in enumerate(pairs):
            try:
                A, b = pair
            except (TypeError, ValueError):
                raise ValueError(f"LinearProperty: unsafe[{j}] must be a pair (A, b)") from None
            A = _tensor(A, f"unsafe[{j}] A")
            b = _tensor(b, f"unsafe[{j}] b")
            if A.dim() != 2 or A.shape[0] == 0 or A.shape[1] == 0:
                raise ValueError(f"LinearProperty: unsafe[{j}] A must have shape (k, n_out) with k, n_out >= 1, got {tuple(A.shape)}")
            if b.shape != (A.shape[0],):
                raise ValueError(f"LinearProperty: unsafe[{j}] b has shape {tuple(b.shape)}; expected ({A.shape[0]},) to match A {tuple(A.shape)}")
            if n_out is None:
                n_out = A.shape[1]
            elif A.shape[1] != n_out:
                raise ValueError(f"LinearProperty: unsafe[{j}] A has {A.shape[1]} columns but unsafe[0] has {n_out}; all must be n_out")
            self.A.append(A)
            self.b.append(b)
        self.n_out: int = n_out
        self.strict = bool(strict)
        # rows[j] = the row indices of polytope j, padded with K (a -inf column in `margins`)
        sizes = [A.shape[0] for A in self.A]
        K, kmax = sum(sizes), max(sizes)
        self._rows = torch.full((len(sizes), kmax), K, dtype=torch.long)
        start = 0
        for j, k in enumerate(sizes):
            self._rows[j, :k] = torch.arange(start, start + k)
            start += k

    @property
    def multi_row(self) -> bool:
        """Whether some polytope has two or more rows (what `excluded_by_combination` can help)."""
        return self._rows.shape[1] > 1

    @classmethod
    def outside_box(cls, target: Box) -> "LinearProperty":
        """Unsafe = leaving the box: one open half-space y_i > hi_i and one y_i < lo_i per output."""
        if not isinstance(target, Box) or target.lower.dim() != 1:
            raise ValueError("LinearProperty.outside_box: the target must be a single reach.Box of shape (n_out,)")
        n = target.dim
        eye = torch.eye(n, dtype=torch.float64)
        lo, hi = target.lower.double(), target.upper.double()
        unsafe = [(-eye[i : i + 1], -hi[i : i + 1]) for i in range(n)]  # -y_i < -hi_i
        unsafe += [(eye[i : i + 1], lo[i : i + 1]) for i in range(n)]  # y_i < lo_i
        return cls(unsafe, strict=True)

    # ---------------------------------------------------------------- stacked rows
    @property
    def C(self) -> torch.Tensor:
        """All rows stacked: (K, n_out); `groups[r]` is the polytope of row r."""
        return torch.cat(self.A)

    @property
    def d(self) -> torch.Tensor:
        return torch.cat(self.b)

    @property
    def groups(self) -> torch.Tensor:
        return torch.cat([torch.full((A.shape[0],), j, dtype=torch.long) for j, A in enumerate(self.A)])

    def margins(self, cy: torch.Tensor) -> torch.Tensor:
        """From row values C y (..., K): per polytope the largest `(A_j y - b_j)` row, (..., J).
        A point is in polytope j when its margin is <= 0 (< 0 if strict)."""
        r = cy - self.d.to(cy.dtype)
        if not self.multi_row:
            return r
        pad = torch.cat([r, torch.full_like(r[..., :1], -torch.inf)], dim=-1)
        return pad[..., self._rows].amax(dim=-1)  # (..., J, k_max) -> (..., J)

    def violated_by(self, y: torch.Tensor) -> torch.Tensor:
        """bool (...,): whether each output y (..., n_out) lies in some unsafe polytope."""
        y = torch.as_tensor(y)
        if y.shape[-1] != self.n_out:
            raise ValueError(f"LinearProperty.violated_by: outputs have dimension {y.shape[-1]}, the property {self.n_out}")
        dt = y.dtype if y.is_floating_point() else torch.float64
        m = self.margins(y.to(dt) @ self.C.to(dt).t())
        inside = (m < 0) if self.strict else (m <= 0)
        return inside.any(dim=-1)

    def proved_by(self, lower: torch.Tensor) -> torch.Tensor:
        """bool (...,): whether sound lower bounds of the rows C y (..., K) exclude every polytope
        (some row of each polytope is bounded above its b)."""
        return self.excluded(lower).all(dim=-1)

    def excluded(self, lower: torch.Tensor) -> torch.Tensor:
        """bool (..., J): per polytope, whether the sound lower bounds of the rows C y (..., K)
        put one of its rows above its b. Compared in float64 (float32 bounds convert exactly; b
        rounded to float32 could move below a row's true b)."""
        lower = lower.to(torch.float64)
        r = lower - self.d.to(lower.device)
        sep = (r >= 0) if self.strict else (r > 0)  # the row's constraint cannot hold
        J = len(self.A)
        per = torch.zeros((*r.shape[:-1], J), dtype=torch.float64)
        per = per.scatter_reduce(-1, self.groups.expand(r.shape), sep.to(torch.float64), reduce="amax")
        return per > 0

    def excluded_by_combination(self, lower_A: torch.Tensor, lower_b: torch.Tensor, lo: torch.Tensor,
                                hi: torch.Tensor, steps: int = 40) -> torch.Tensor:
        """bool (B, J): per polytope of two or more rows, whether a convex combination of its
        rows' *linear* lower bounds proves it empty on the box [lo, hi] (B, n), where
        `lower_A x + lower_b <= C y(x)` holds (rows (B, K, n) and (B, K), e.g. DeepPoly's
        `extra["linear"]` over its `Result.input`). If sum_r lam_r (C_r y - d_r) > 0 for every
        reachable y, with lam >= 0, then some row has C_r y > d_r there: y is outside the polytope
        {C_r y <= d_r for its rows r}. The bound of one row, concretised alone, can miss this when
        different rows separate different parts of the box (ACAS Xu's "y_0 is maximal"
        polytopes). lam is chosen on the simplex by `steps` exponentiated-gradient steps on
        min over the box of the combined linear bound (concave in lam), keeping the best, then
        the best is evaluated in float64 with its rounding charged (4 gamma_{n+2k+4} times the sum
        of the magnitudes of every term, k the most rows of any polytope), so only the chosen lam
        is heuristic. All polytopes at once, their rows padded to k with zero rows. Polytopes of
        one row give False (their linear bound is never better than the concretised one)."""
        B, K, n = lower_A.shape
        J, kmax = self._rows.shape
        multi = torch.tensor([A.shape[0] >= 2 for A in self.A], device=lower_A.device)
        if B == 0 or not bool(multi.any()):
            return torch.zeros(B, J, dtype=torch.bool, device=lower_A.device)
        # every polytope's rows side by side, padded with a zero row (its multiplier stays 0)
        rows = self._rows.to(lower_A.device)
        A64 = torch.cat([lower_A.to(torch.float64), lower_A.new_zeros((B, 1, n), dtype=torch.float64)], dim=1)
        c64 = lower_b.to(torch.float64) - self.d.to(device=lower_A.device, dtype=torch.float64)
        c64 = torch.cat([c64, c64.new_zeros((B, 1))], dim=1)
        A, c = A64[:, rows], c64[:, rows]  # (B, J, k_max, n), (B, J, k_max)
        real = (rows < K).to(torch.float64)  # (J, k_max)
        lo, hi = lo.to(torch.float64).unsqueeze(1), hi.to(torch.float64).unsqueeze(1)  # (B, 1, n)

        def value(lam):  # min over the box of sum_r lam_r (lower_A_r x + lower_b_r - d_r): (B, J)
            g = torch.einsum("bjk,bjkn->bjn", lam, A)
            return (lam * c).sum(-1) + torch.minimum(g * lo, g * hi).sum(-1), g

        lam = (real / real.sum(dim=1, keepdim=True)).expand(B, J, kmax)
        best_v = torch.full((B, J), -math.inf, dtype=torch.float64, device=A.device)
        best = lam
        for t in range(steps + 1):
            v, g = value(lam)
            better = v > best_v
            best_v = torch.where(better, v, best_v)
            best = torch.where(better.unsqueeze(-1), lam, best)
            if t == steps:
                break
            grad = c + torch.einsum("bjkn,bjn->bjk", A, torch.where(g > 0, lo, hi))
            scale = grad.abs().amax(dim=-1, keepdim=True).clamp(min=1e-300)
            lam = lam * torch.exp(grad / scale * (2.0 / math.sqrt(t + 1)))
            lam = lam / lam.sum(dim=-1, keepdim=True)
        v, g = value(best)  # once more, for the rounding charge of the lam kept
        mag = torch.maximum(lo.abs(), hi.abs())
        size = (best * c.abs()).sum(-1) + (torch.einsum("bjk,bjkn->bjn", best, A.abs()) * mag).sum(-1)
        # the padded zeros add exactly, but the charge counts them (any summation order)
        charge = 4 * gamma(n + 2 * kmax + 4, torch.float64) * size + 4 * torch.finfo(torch.float64).tiny
        return ((v - charge) > 0) & multi

    def __repr__(self) -> str:
        return f"LinearProperty({len(self.A)} polytopes, {self.C.shape[0]} rows, n_out={self.n_out}{', strict' if self.strict else ''})"
