"""Output properties as unsafe sets: a union of polytopes, as in VNN-LIB (which asserts the unsafe
region). `reach.check` proves that no output of an input box reaches the unsafe set."""

from __future__ import annotations

import torch

from .box import Box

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
        self._single_rows = kmax == 1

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
        if self._single_rows:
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
        r = lower - self.d.to(lower.dtype)
        sep = (r >= 0) if self.strict else (r > 0)  # the row's constraint cannot hold
        J = len(self.A)
        per = torch.zeros((*r.shape[:-1], J), dtype=torch.float64)
        per = per.scatter_reduce(-1, self.groups.expand(r.shape), sep.to(torch.float64), reduce="amax")
        return (per > 0).all(dim=-1)

    def __repr__(self) -> str:
        return f"LinearProperty({len(self.A)} polytopes, {self.C.shape[0]} rows, n_out={self.n_out}{', strict' if self.strict else ''})"
