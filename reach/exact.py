"""The exact output range of a small ReLU network over a box, by mixed-integer programming.

`exact_bounds(network, box)` is the reference that tells how tight the domains are. Each output
is minimised and maximised by a MILP with one binary d per unstable neuron (Tjeng et al. 2019):
    a >= 0, a >= z, a <= z - l (1 - d), a <= u d,   d in {0, 1},
where [l, u] are sound LP-tightened bounds of z (`deeppoly+lp`) (the big-M constants); stable neurons are exact
(a = z or a = 0). scipy.optimize.milp (HiGHS) solves it.

What comes back is an `ExactBox`: `lower[j]` and `upper[j]` are *attained* values: the network,
evaluated in float64, at the inputs `lower_witness[j]` and `upper_witness[j]` (points of the box).
So [lower, upper] is inside the true range, and the true range is inside
[solver_lower, solver_upper], HiGHS's own bounds (its dual bound of the MILP, which is exact up
to its tolerances: relative gap `mip_rel_gap`, default 1e-9 here, and feasibility 1e-6 on the
big-M rows). `gap` = max of (lower - solver_lower, solver_upper - upper) says how far from proven
exact the answer is; it is ~1e-9 relative on the networks of the tests.

For small networks only: more than `max_unstable` unstable neurons (default 200) over the box
raises ValueError, because the MILP's cost can double with every binary.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys

import numpy as np
import torch

from .box import Box
from .network import Network

__all__ = ["ExactBox", "exact_bounds", "MAX_UNSTABLE"]

MAX_UNSTABLE = 200


@contextlib.contextmanager
def _stdout_fd_silenced():
    """File descriptor 1 sent to /dev/null for the duration: HiGHS's C++ code prints some
    messages with printf whatever its log options (e.g. "degeneracy? not possible to find
    non-active constraint to leave basis", HiGHS issue 2734, fixed only in later releases), and a
    reference tool must not write into a caller's stdout (a CSV, a VNN-COMP result). C's stdio
    buffer is flushed before fd 1 comes back, so nothing printed inside leaks out later.
    Process-wide while it lasts: another thread's stdout is hidden too (exact_bounds is a
    reference for tests and studies, never on a path that prints)."""
    libc = None
    with contextlib.suppress(OSError, AttributeError, TypeError):
        libc = ctypes.CDLL(None)
    with contextlib.suppress(AttributeError, ValueError, OSError):
        sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:  # no fd 1 to protect
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        if libc is not None:
            with contextlib.suppress(AttributeError, OSError):
                libc.fflush(None)
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


class ExactBox(Box):
    """A Box of attained output values with, per output, the input attaining each bound:
    `lower_witness`, `upper_witness` of shape (n_out, n_in) (float64), and the solver's bounds
    `solver_lower`, `solver_upper` (n_out,) enclosing the true range."""

    __slots__ = ("lower_witness", "upper_witness", "solver_lower", "solver_upper", "stats")

    @property
    def gap(self) -> float:
        return float(torch.maximum(self.lower - self.solver_lower, self.solver_upper - self.upper).max())


def _milp_data(network: Network, box: Box, layer_bounds):
    """Variables [x0 | z_i, a_i, d_i per hidden layer | x_L]: returns the constraint rows, the
    variable bounds and integrality, and index maps."""
    from scipy import sparse

    layers = network.params(torch.float64)
    idx = 0

    def take(n):
        nonlocal idx
        r = np.arange(idx, idx + n)
        idx += n
        return r

    lb, ub, integ = [], [], []
    rows, cols, vals, rlo, rhi = [], [], [], [], []
    nrow = 0

    def add_row(entries, lo, hi):
        nonlocal nrow
        for c, v in entries:
            rows.append(nrow)
            cols.append(c)
            vals.append(v)
        rlo.append(lo)
        rhi.append(hi)
        nrow += 1

    x_idx = take(network.input_dim)
    lb += box.lower.double().tolist()
    ub += box.upper.double().tolist()
    integ += [0] * network.input_dim
    n_unstable = 0
    for i, p in enumerate(layers[:-1]):
        W, b = p.W.numpy(), p.b.numpy()
        l, u = (t.reshape(-1).double().numpy() for t in layer_bounds[i])
        z_idx = take(p.n_out)
        lb += l.tolist()
        ub += u.tolist()
        integ += [0] * p.n_out
        for j in range(p.n_out):  # z_j - W_j x = b_j   (building the MILP is not a batched path)
            nz = np.nonzero(W[j])[0]
            add_row([(z_idx[j], 1.0)] + [(x_idx[c], -W[j, c]) for c in nz], b[j], b[j])
        if not p.relu:
            x_idx = z_idx
            continue
        a_idx = take(p.n_out)
        lb += np.maximum(l, 0).tolist()
        ub += np.maximum(u, 0).tolist()
        integ += [0] * p.n_out
        for j in range(p.n_out):
            if l[j] >= 0:  # active: a = z
                add_row([(a_idx[j], 1.0), (z_idx[j], -1.0)], 0.0, 0.0)
            elif u[j] <= 0:  # inactive: a = 0 (its bounds already say so)
                pass
            else:
                n_unstable += 1
                d = take(1)[0]
                lb.append(0.0)
                ub.append(1.0)
                integ.append(1)
                add_row([(a_idx[j], 1.0), (z_idx[j], -1.0)], 0.0, np.inf)  # a >= z
                add_row([(a_idx[j], 1.0), (z_idx[j], -1.0), (d, -l[j])], -np.inf, -l[j])  # a <= z - l (1 - d)
                add_row([(a_idx[j], 1.0), (d, -u[j])], -np.inf, 0.0)  # a <= u d
        x_idx = a_idx
    A = sparse.csr_array((vals, (rows, cols)), shape=(nrow, idx)) if nrow else None
    return A, np.array(rlo), np.array(rhi), np.array(lb), np.array(ub), np.array(integ), x_idx, n_unstable, idx


def exact_bounds(network: Network, box: Box, *, max_unstable: int = MAX_UNSTABLE, mip_rel_gap: float = 1e-9,
                 time_limit: float | None = None, bigm: str = "lp") -> ExactBox:
    """The exact range of each output of `network` over one box `box` ((n_in,), or a batch of one,
    (1, n_in), as `reach.bounds` takes it; the result is (n_out,) either way), as an
    `ExactBox` (module docstring). Raises ValueError beyond `max_unstable` unstable neurons and
    RuntimeError when HiGHS does not prove optimality (time limit, numerical trouble).
    `bigm`: "lp" (default: LP-tightened bounds as big-M) or "deeppoly" (no cvxpy needed)."""
    from scipy.optimize import Bounds, LinearConstraint, milp

    from .domains import get_domain

    if not isinstance(box, Box):
        raise ValueError(f"exact_bounds: expected a reach.Box of shape ({network.input_dim},), got {type(box).__name__}")
    box = box.single("exact_bounds: box")
    if box.dim != network.input_dim:
        raise ValueError(f"exact_bounds: the box has dimension {box.dim} but the network expects {network.input_dim}")
    box = box.to(torch.float64)
    # sound bounds, so valid big-M constants; LP-tightened ones (when cvxpy is there) make far fewer
    # unstable neurons and a much tighter MILP relaxation
    res = get_domain("deeppoly", sound=True).run(network, box)
    if bigm == "lp":
        res = get_domain("deeppoly+lp", sound=True).run(network, box)
    lb_layers = [(lo[0], hi[0]) for lo, hi in res.layer_bounds]
    unstable = sum(
        int(((lo < 0) & (hi > 0)).sum()) for (lo, hi), p in zip(lb_layers[:-1], network.layers[:-1]) if p.relu
    )
    if unstable > max_unstable:
        raise ValueError(
            f"exact_bounds: {unstable} unstable neurons over this box, above the limit of {max_unstable} "
            "(one binary each; the MILP may take exponential time). Use a smaller box or network, "
            "or pass max_unstable=... knowingly."
        )
    A, rlo, rhi, lb, ub, integ, x_idx, n_unstable, nvar = _milp_data(network, box, lb_layers)
    last = network.params(torch.float64)[-1]
    W, b = last.W.numpy(), last.b.numpy()
    n_out, n_in = network.output_dim, network.input_dim
    cons = [LinearConstraint(A, rlo, rhi)] if A is not None else []
    options = {"mip_rel_gap": mip_rel_gap, "disp": False}  # HiGHS logs to stdout when disp is on: keep it off
    if time_limit is not None:
        options["time_limit"] = time_limit
    wit = torch.zeros(2, n_out, n_in, dtype=torch.float64)
    solver = torch.zeros(2, n_out, dtype=torch.float64)
    for j in range(n_out):
        for s, sign in enumerate((1.0, -1.0)):
            c = np.zeros(nvar)
            c[x_idx] = sign * W[j]
            with _stdout_fd_silenced():  # and prints some lines even with disp off
                r = milp(c, constraints=cons, integrality=integ, bounds=Bounds(lb, ub), options=options)
            if r.status != 0 or r.x is None:
                raise RuntimeError(f"exact_bounds: HiGHS did not solve output {j} ({'min' if s == 0 else 'max'}): {r.message}")
            x = torch.from_numpy(r.x[: n_in].copy())
            wit[s, j] = torch.minimum(torch.maximum(x, box.lower), box.upper)  # feasibility tolerance
            dual = getattr(r, "mip_dual_bound", None)
            dual = r.fun if dual is None or not np.isfinite(dual) else dual
            solver[s, j] = sign * (dual + sign * b[j])
    y = network(wit.reshape(-1, n_in)).reshape(2, n_out, n_out)
    attained = torch.diagonal(y, dim1=1, dim2=2)  # (2, n_out): output j at its own witness
    relu_out = network.layers[-1].relu
    s_lo, s_hi = solver[0], solver[1]
    if relu_out:  # the MILP bounded the pre-activation; the ReLU is monotone
        s_lo, s_hi = s_lo.clamp(min=0), s_hi.clamp(min=0)
    out = ExactBox(attained[0], attained[1])
    out.lower_witness, out.upper_witness = wit[0], wit[1]
    out.solver_lower, out.solver_upper = torch.minimum(s_lo, attained[0]), torch.maximum(s_hi, attained[1])
    out.stats = {"unstable": n_unstable, "variables": nvar, "milps": 2 * n_out}
    return out
