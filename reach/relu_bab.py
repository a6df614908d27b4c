"""Branch and bound on ReLU phases, batched: `check(..., split="relu")` (reach.bab) lands here.

A subdomain is the input box plus split constraints on hidden neurons: neuron j of layer i is
fixed *active* (its pre-activation z_ij >= 0, the ReLU is the identity) or *inactive*
(z_ij <= 0, the ReLU outputs 0). The subdomains of a split partition the inputs: every input,
as the network evaluates it (float32 or float64), has each z_ij >= 0 or <= 0, so its output is
covered by the child with that phase. A subdomain is proved when DeepPoly, run with the
constraints (`DeepPoly.run(given=...)`: the pre-activation bounds of a split neuron clamped to
[max(l, 0), u] or [l, min(u, 0)] before its relaxation is chosen, so it is exact there and
every later layer's back-substitution sees the exact ReLU), excludes every unsafe polytope, or
when its clamped bounds cross (l > u: no input satisfies its constraints).

Subdomains that bound leaves unproved get a second one (`_optimised`): alpha-CROWN lower slopes
and beta-CROWN multipliers of the split constraints, chosen by a few Adam steps on a plain
differentiable CROWN bound (`reach.crown.output_lower`, in float32 without rounding terms: it only chooses), then applied
in one sound DeepPoly call on the output chain, which accepts any values (it clamps alpha to
[0, 1], keeps multipliers of the allowed sign only and charges their rounding). The box vertices
minimising the optimised linear bounds are tried as counterexamples. Without the multipliers a
subdomain whose neurons are all fixed is bounded over the whole box, not over the polytope its
constraints cut out; with them (at the optimum) over that polytope. One that stays unproved
with nothing left to split stops the search ("nothing to split"). Warm start: a child's Adam
steps start from its parent's final slopes and multipliers (the new split's multiplier at 0),
kept beside the frontier in float32, so the optimisation goes on down the tree instead of
restarting at every subdomain. A subdomain whose rows the estimate puts above d leaves the
batch with the slopes and multipliers of that step (`reach.crown.Adam.keep`), so the later
steps cost what the open ones need.

Hidden layers' bounds (`tighten_hidden`, alpha-CROWN's intermediate bounds), once, over the
whole box, when HIDDEN_AFTER = 4 rounds of bounds and attacks neither prove nor refute the
property: each unstable neuron's lower and upper bound gets its own lower slopes for the ReLUs
before it, chosen by Adam steps, then recomputed soundly by DeepPoly (one box per neuron bound,
so one slope vector each) and intersected with what was known; later layers start from the
tighter ones. Every subdomain lies in the box, so these bounds hold in each: from the next
round on they are intersected into every subdomain's DeepPoly call beside its split
constraints. (Measured on mnist_fc 256x4 at 0.05, prop 0: 404 unstable neurons at the root with
DeepPoly, 204 after.) Per subdomain (`beta_hidden` > 0, off by default: `tighten_subdomains`),
the same for each open subdomain's own bounds, with beta-CROWN multipliers of its splits in
each neuron's chain (so a layer's bounds see the half-spaces earlier splits cut out of the box),
every `beta_every` levels, inherited by its children: on mnist_fc it proves many subdomains
outright but costs several times a subdomain's bound (docs/reach.md).

Branching: BaBSR's intercept score (Bunel et al., "Branch and bound for piecewise linear neural
network verification", JMLR 2020): for an unstable neuron, the amount by which the intercept of
its upper line, -u l / (u - l), lowers the back-substituted lower bounds of the property's rows,
sum_r [lam_r]_+ (-u l / (u - l)) with lam_r the row's coefficient on the neuron's ReLU output.
By default (`scores="combined"`) the score is the sum of two such scores: DeepPoly's chain's
(`branching_scores`, its adaptive slopes, every row) and the same read off the optimised bound's
chain (`reach.crown.back`, the subdomain's chosen slopes and multipliers) over the rows that
bound leaves unproved; `scores="deeppoly"` is the first alone (the search before 2026-12-24).
Measured on mnist_fc (docs/reach.md, "Combined scores"): the sum decides 256x4 / prop 10 at
0.05, which DeepPoly's alone does not in 300 s, and closes more of the hard trees, but proves
the easier ones with more subdomains (prop 14 at 0.05 in 168 s against 76 s). BaBSR's second
(bias) term is left out. Ties, and neurons whose intercept does not reach the property (score
0), fall back to the intercept itself, scaled down, so the widest relaxation among them is
split. The choice of neuron never touches soundness: the two children of any split partition the
subdomain's inputs.

Memory: the frontier is a (N, H) int8 tensor of phases (H hidden neurons; 0 free, +1 active,
-1 inactive), at most `max_frontier` rows; hitting that cap, like `max_leaves` (subdomains
created) or the timeout, stops with "unknown". Subdomains are taken last-in first-out (depth
first), which keeps the frontier short. Counterexamples are searched on the whole input box
(reach.bab's falsifier, the same confirmation in float32 and float64) every round.

Nothing here catches exceptions (cf. reach.bab).
"""

from __future__ import annotations

import math
import time
from types import SimpleNamespace

import torch

from .box import Box
from .crown import CHOICE, Adam, ascend_slopes, back, output_lower
from .domains.deeppoly import DeepPoly
from .network import Affine, Network
from .property import LinearProperty

__all__ = ["SCORES", "check_relu", "per_layer", "relu_batch_size", "split_given", "tighten_hidden", "unstable_counts"]


def hidden_widths(network: Network) -> list[int]:
    """Widths of the layers followed by a ReLU: the neurons that can be split."""
    return [layer.W.shape[0] for layer in network.layers if layer.relu]


NATIVE_BATCH_MAX = 192  # subdomains per round with the native kernel (relu_batch_size)


def relu_batch_size(network: Network, budget_bytes: int = 1 << 28, native: bool = False) -> int:
    """Subdomains (or input leaves) per DeepPoly call: the torch code's back-substitution holds
    three (B, 2R, n) float64 buffers; R and n are taken as the widest layers, so a call stays
    under `budget_bytes`. With the native kernel (`native`: DeepPoly(native=True) in the ReLU
    search) the hidden layers' chains run one box at a time in the kernel, and what runs in torch
    is output-only (the optimised bound, R the output rows), so the budget allows far more
    subdomains; they are capped at NATIVE_BATCH_MAX = 192, measured on mnist_fc 256x4 prop 0 at
    0.05 (40 s, one thread, loaded machine): share of the tree closed 0.42 with 9 subdomains per
    round (the torch budget), 0.61 with 32, 0.66 with 96, 0.71 with 192, 0.72 with 384."""
    w = max(max(layer.W.shape) for layer in network.layers)
    if native:
        rows = network.layers[-1].W.shape[0]
        return max(1, min(NATIVE_BATCH_MAX, budget_bytes // (3 * 2 * rows * w * 8)))
    return max(1, min(1024, budget_bytes // (3 * 2 * w * w * 8)))


def per_layer(flat: torch.Tensor, network: Network, dim: int = 1) -> list:
    """A tensor over the hidden neurons (H of them along `dim`, layer after layer, as the phase
    vectors are) as one slice per layer: that layer's neurons for a ReLU layer, None elsewhere."""
    out, start = [], 0
    for layer in network.layers:
        if layer.relu:
            out.append(flat.narrow(dim, start, layer.W.shape[0]))
            start += layer.W.shape[0]
        else:
            out.append(None)
    return out


def flat_hidden(layer_bounds: list, network: Network) -> tuple[torch.Tensor, torch.Tensor]:
    """The inverse of `per_layer` for layer bounds: the ReLU layers' (lower, upper) side by side,
    each (B, H)."""
    relu = [b for b, layer in zip(layer_bounds, network.layers) if layer.relu]
    return torch.cat([b[0] for b in relu], dim=1), torch.cat([b[1] for b in relu], dim=1)


def unstable_counts(bounds: list, network: Network) -> list[int]:
    """Unstable neurons (l < 0 < u) per ReLU layer, from per-layer (lower, upper) bounds."""
    return [int(((b[0] < 0) & (b[1] > 0)).sum()) for b, layer in zip(bounds, network.layers) if layer.relu]


def split_given(network: Network, phases: torch.Tensor, dtype=torch.float64):
    """DeepPoly's `given` for a batch of phase vectors (B, H): per layer, (lower, upper) of
    shape (B, n_k) that are 0 where the split fixes the sign and -inf / +inf elsewhere; None for
    the layers without ReLU (the spec layer, the output)."""
    inf = torch.tensor(math.inf, dtype=dtype, device=phases.device)
    zero = torch.zeros((), dtype=dtype, device=phases.device)
    given = [None if p is None else (torch.where(p > 0, zero, -inf), torch.where(p < 0, zero, inf))
             for p in per_layer(phases, network)]
    return given


def _bound(dom: DeepPoly, spec: Network, input_box: Box, phases: torch.Tensor, known=None):
    """One DeepPoly call for the subdomains `phases` (B, H), each also within the bounds `known`
    (tighten_hidden's, or None): the result, and per subdomain the flat (B, H) pre-activation
    bounds and branching scores of the hidden neurons."""
    B = phases.shape[0]
    box = Box(input_box.lower.expand(B, -1), input_box.upper.expand(B, -1), _check=False)
    res = dom.run(spec, box, given=_merge(split_given(spec, phases, dom.dtype), known), branching_scores=True)
    lo, hi = flat_hidden(res.layer_bounds, spec)
    idx = [k for k, layer in enumerate(spec.layers) if layer.relu]
    score = torch.cat([res.extra["branching_scores"][k] for k in idx], dim=1)
    return res, lo, hi, score


# rounds of the ReLU search before the hidden layers' bounds are tightened (check_relu)
HIDDEN_AFTER = 4
RETIGHTEN_CHUNK = 32  # subdomains per tighten_subdomains call in the search (beta_hidden)

def tighten_hidden(dom: DeepPoly, spec: Network, input_box: Box, layer_bounds, iters: int = 20, lr: float = 0.1,
                   deadline: float | None = None, chunk: int = 64, budget_bytes: int = 1 << 28):
    """Sound, tighter pre-activation bounds of the hidden layers over the whole input box
    (alpha-CROWN's intermediate bounds): layer by layer from the second ReLU layer on, each
    unstable neuron's lower and upper bound gets its own lower slopes for the ReLUs before it,
    chosen by `iters` Adam steps on `reach.crown.back` (each row's own bound), then recomputed soundly by
    DeepPoly on the network cut after that layer (one box per row, the row's slopes as `alpha`,
    the earlier layers' bounds `given`, `output_only`), and intersected with what was known.
    Every later layer's bounds then start from the tighter ones. `layer_bounds`: a DeepPoly
    result's, batch of one. Returns `given` for DeepPoly.run: (lower, upper) of shape (1, n_k)
    per ReLU layer, None elsewhere. Sound for any slopes: an unfinished optimisation (the
    `deadline`, perf_counter seconds) only leaves bounds looser. Memory: the rows are optimised
    in passes of at most `budget_bytes` (all at once on mnist_fc's networks), and bounded
    soundly `chunk` boxes at a time."""
    params = spec.params(CHOICE)
    bounds = [(l.detach().double().clone(), u.detach().double().clone()) for l, u in layer_bounds]
    relu = [k for k, layer in enumerate(spec.layers) if layer.relu]
    x_lo, x_hi = input_box.lower.to(CHOICE).reshape(1, -1), input_box.upper.to(CHOICE).reshape(1, -1)
    for m in relu[1:]:  # the first layer's bounds are one affine map of the box: nothing to choose
        l, u = bounds[m]
        rows = torch.nonzero((l[0] < 0) & (u[0] > 0)).squeeze(1)
        if rows.numel() == 0:
            continue
        if deadline is not None and time.perf_counter() > deadline:
            break
        k = rows.numel()
        layer = spec.layers[m]
        W64 = torch.cat([layer.W[rows], -layer.W[rows]])  # lower bounds of z and of -z (exact negation)
        b64 = torch.cat([layer.b[rows], -layer.b[rows]])
        W, b = W64.to(CHOICE), b64.to(CHOICE)
        chosen_over = [(lo_.to(CHOICE), hi_.to(CHOICE)) for lo_, hi_ in bounds]
        # rows per optimisation pass: their slopes, gradients, Adam's moments and the chain's
        # temporaries (about 8 numbers per row and neuron) within `budget_bytes`
        per_row = 8 * 4 * (sum(params[i].n_out for i in range(m) if params[i].relu) + spec.input_dim)
        block = max(1, budget_bytes // per_row)
        sound = torch.empty(2 * k, dtype=torch.float64)
        for q0 in range(0, 2 * k, block):
            q1 = min(2 * k, q0 + block)
            alpha = [((bounds[i][1] > -bounds[i][0]).to(CHOICE).expand(q1 - q0, -1).unsqueeze(0).clone()
                      .requires_grad_(True) if i < m and params[i].relu else None) for i in range(len(params))]
            ascend_slopes(alpha, lambda: back(params, m, W[q0:q1].unsqueeze(0), b[q0:q1].unsqueeze(0), x_lo, x_hi,
                                              chosen_over, alpha), iters, lr, deadline)
            for r0 in range(q0, q1, chunk):  # one box per row, so each row has its own slopes
                r1 = min(q1, r0 + chunk)
                cut = Network(spec.layers[:m] + [Affine(W64[r0:r1], b64[r0:r1], False)])
                c = r1 - r0
                box = Box(input_box.lower.reshape(1, -1).expand(c, -1), input_box.upper.reshape(1, -1).expand(c, -1),
                          _check=False)
                given = [(lo_.expand(c, -1), hi_.expand(c, -1)) for lo_, hi_ in bounds[:m]] + [None]
                slopes = [None if a is None else a.detach()[0, r0 - q0 : r1 - q0].double() for a in alpha[:m]] + [None]
                with torch.no_grad():
                    out = dom.run(cut, box, given=given, alpha=slopes, output_only=True)
                sound[r0:r1] = out.output.lower.diagonal().double()
        l, u = l.clone(), u.clone()
        l[0, rows] = torch.maximum(l[0, rows], sound[:k])
        u[0, rows] = torch.minimum(u[0, rows], -sound[k:])
        bounds[m] = (l, u)
    return [bounds[k] if layer.relu else None for k, layer in enumerate(spec.layers)]


def tighten_subdomains(dom: DeepPoly, spec: Network, input_box: Box, phases: torch.Tensor, layer_bounds,
                       iters: int = 10, lr: float = 0.1, deadline: float | None = None):
    """Sound, tighter pre-activation bounds of the hidden layers of each subdomain `phases`
    (B, H), its own (beta-CROWN's intermediate bounds): layer by layer from the second ReLU
    layer on, the lower and upper bound of every neuron unstable and unsplit in a subdomain
    gets that subdomain's lower slopes for the ReLUs before it (shared by its rows) and, per
    row, multipliers of its split constraints, chosen by `iters` Adam steps on
    `reach.crown.back` (each row's own bound), then recomputed soundly: one DeepPoly call per
    layer on the network cut after it, the subdomains' earlier bounds given, their slopes as
    `alpha` and multipliers as `lagrange` (`output_only`), intersected with what was known.
    Later layers start from the tighter ones. The multipliers are what tighten_hidden lacks:
    they let a layer's bounds see the half-spaces that the splits of earlier layers cut out of
    the input box, not only the exact ReLUs they make. `layer_bounds`: a DeepPoly result's for
    the subdomains (B, n_k) per layer, their constraints clamped in. Returns `given` for
    DeepPoly.run: per ReLU layer (lower, upper) of shape (B, n_k), None elsewhere. Sound for any
    slopes and multipliers (DeepPoly clamps the slopes to [0, 1] and keeps multipliers of the
    sign the bounds allow), so the optimiser, which runs in CHOICE without rounding, decides
    nothing; past `deadline` the layers left keep the bounds they had."""
    B = phases.shape[0]
    params = spec.params(CHOICE)
    bounds = [(l.detach().double().clone(), u.detach().double().clone()) for l, u in layer_bounds]
    phase = per_layer(phases, spec)
    signs = [None if p_ is None else p_.to(CHOICE) for p_ in phase]
    relu = [k for k, layer in enumerate(spec.layers) if layer.relu]
    x_lo, x_hi = input_box.lower.to(CHOICE).expand(B, -1), input_box.upper.to(CHOICE).expand(B, -1)
    box = Box(input_box.lower.expand(B, -1), input_box.upper.expand(B, -1), _check=False)
    for m in relu[1:]:  # the first layer's bounds are one affine map of the box: nothing to choose
        if deadline is not None and time.perf_counter() > deadline:
            break
        l, u = bounds[m]
        todo = (l < 0) & (u > 0) & (phase[m] == 0)  # (B, n_m)
        k = int(todo.sum(dim=1).max())
        if k == 0:
            continue
        # per subdomain its own rows, padded to k (a padded slot repeats a row, weight 0)
        order = torch.argsort(todo.to(torch.int8), dim=1, descending=True, stable=True)[:, :k]  # (B, k)
        weight = torch.gather(todo, 1, order).to(CHOICE)
        layer = spec.layers[m]
        W, b = layer.W.to(CHOICE), layer.b.to(CHOICE)
        Lam = torch.cat([W[order], -W[order]], dim=1)  # (B, 2k, n): lower bounds of z and of -z
        const = torch.cat([b[order], -b[order]], dim=1)
        weight = torch.cat([weight, weight], dim=1)
        over = [(lo_.to(CHOICE), hi_.to(CHOICE)) for lo_, hi_ in bounds]
        alpha = [((over[i][1] > -over[i][0]).to(CHOICE).clone().requires_grad_(True) if i < m and params[i].relu
                  else None) for i in range(len(params))]
        beta = [(torch.zeros(B, 2 * k, params[i].n_out, dtype=CHOICE).requires_grad_(True)
                 if i < m and params[i].relu and bool((phase[i] != 0).any()) else None) for i in range(len(params))]
        ascend_slopes(alpha, lambda: back(params, m, Lam, const, x_lo, x_hi, over, alpha, beta, signs) * weight,
                      iters, lr, deadline, multipliers=beta)
        # the sound call: the rows unstable in any subdomain, each subdomain's multipliers of its
        # own rows scattered there (0 for the rows it did not optimise)
        rows = torch.nonzero(todo.any(dim=0)).squeeze(1)
        n = rows.numel()
        slot = torch.full((layer.W.shape[0],), -1, dtype=torch.long)
        slot[rows] = torch.arange(n)
        col = slot[order]  # (B, k): each optimised row's place among `rows`
        lagrange = []
        w = weight[:, :k].bool()  # the optimised (subdomain, row) slots
        bidx = torch.arange(B).unsqueeze(1).expand(B, k)
        for i in range(m):
            if beta[i] is None:
                lagrange.append(None)
                continue
            mu = torch.zeros(B, 2 * n, params[i].n_out, dtype=torch.float64)
            bi = beta[i].detach().double() * signs[i].double().unsqueeze(1)
            mu[bidx[w], col[w]] = bi[:, :k][w]
            mu[bidx[w], n + col[w]] = bi[:, k:][w]
            lagrange.append(mu)
        cut = Network(spec.layers[:m] + [Affine(torch.cat([layer.W[rows], -layer.W[rows]]),
                                                torch.cat([layer.b[rows], -layer.b[rows]]), False)])
        given = [bounds[i] for i in range(m)] + [None]
        slopes = [None if a is None else a.detach().double() for a in alpha[:m]] + [None]
        with torch.no_grad():
            out = dom.run(cut, box, given=given, alpha=slopes, lagrange=lagrange + [None], output_only=True)
        sound = torch.where(out.extra["infeasible"].unsqueeze(1), -math.inf, out.output.lower.double())  # (B, 2n)
        l, u = l.clone(), u.clone()
        l[:, rows] = torch.maximum(l[:, rows], sound[:, :n])
        u[:, rows] = torch.minimum(u[:, rows], -sound[:, n:])
        bounds[m] = (l, u)
    return [bounds[k] if layer.relu else None for k, layer in enumerate(spec.layers)]


def _retightened(dom: DeepPoly, spec: Network, input_box: Box, phases, res, lo, hi, score, todo, iters: int,
                 deadline: float | None):
    """The round's DeepPoly result with the subdomains `todo` (bool (B,)) bounded again over
    hidden-layer bounds of their own (tighten_subdomains), RETIGHTEN_CHUNK at a time until
    `deadline`: (result, flat lo, hi, scores, infeasible, how many were), the others' rows as
    they were."""
    layer_bounds = [(l.clone(), u.clone()) for l, u in res.layer_bounds]
    lower, infeasible = res.output.lower.clone(), res.extra["infeasible"].clone()
    lo, hi, score = lo.clone(), hi.clone(), score.clone()
    idx = torch.nonzero(todo).squeeze(1)
    done = 0
    for c0 in range(0, idx.numel(), RETIGHTEN_CHUNK):  # in chunks: fewer rows each, and the clock checked between
        if deadline is not None and time.perf_counter() > deadline:
            break
        rows = idx[c0:c0 + RETIGHTEN_CHUNK]
        sub = [(l[rows], u[rows]) for l, u in res.layer_bounds]
        tight = tighten_subdomains(dom, spec, input_box, phases[rows], sub, iters, deadline=deadline)
        res2, lo2, hi2, score2 = _bound(dom, spec, input_box, phases[rows], tight)
        for (l, u), (l2, u2) in zip(layer_bounds, res2.layer_bounds):
            l[rows], u[rows] = l2.to(l.dtype), u2.to(u.dtype)
        lower[rows] = res2.output.lower.to(lower.dtype)
        infeasible[rows] = res2.extra["infeasible"]
        lo[rows], hi[rows], score[rows] = lo2.to(lo.dtype), hi2.to(hi.dtype), score2.to(score.dtype)
        done += rows.numel()
    merged = SimpleNamespace(layer_bounds=layer_bounds, output=SimpleNamespace(lower=lower),
                             extra={**res.extra, "infeasible": infeasible})  # what the search reads of a result
    return merged, lo, hi, score, infeasible, done


def _merge(given, known):
    """Split constraints `given` (split_given) intersected with bounds `known` for every
    subdomain (tighten_hidden's, batch of one)."""
    if known is None:
        return given
    return [g if kb is None else (torch.maximum(g[0], kb[0]), torch.minimum(g[1], kb[1]))
            for g, kb in zip(given, known)]


def _optimised(dom: DeepPoly, spec: Network, input_box: Box, phases, res, prop, iters: int, lr: float = 0.1,
               init=None, deadline: float | None = None, with_scores: bool = False):
    """Output lower bounds (B, R) from DeepPoly with alpha-CROWN lower slopes and beta-CROWN
    multipliers of the split constraints, chosen by `iters` Adam steps on `reach.crown.output_lower` (the
    property's rows not yet proved weigh in), then applied in one sound DeepPoly call
    (`output_only`, the hidden layers' bounds of `res` given). Sound whatever the optimiser
    finds: DeepPoly keeps only multipliers of allowed sign and clamps alpha to [0, 1].
    `init`: (alpha (B, H), beta (B, R, H)) to start from (the parent's, warm start), or None for
    DeepPoly's adaptive slopes and zero multipliers. Fewer steps once the perf_counter clock
    passes `deadline`. Returns the bounds, the bound minimisers (attack candidates), the final
    (alpha, beta), float32, for the children, and with `with_scores` BaBSR's intercept scores
    (B, H) of the optimised chain over the rows it leaves below d (reach.crown.back's `scores`),
    float32 (else None)."""
    B = phases.shape[0]
    params = spec.params(CHOICE)
    bounds = [(l.detach().to(CHOICE), u.detach().to(CHOICE)) for l, u in res.layer_bounds]
    signs = [None if p is None else p.to(CHOICE) for p in per_layer(phases, spec)]
    x_lo = input_box.lower.to(CHOICE).expand(B, -1)
    x_hi = input_box.upper.to(CHOICE).expand(B, -1)
    R = params[-1].W.shape[0]
    if init is not None:
        init_a, init_b = per_layer(init[0], spec), per_layer(init[1], spec, dim=2)
    alpha, beta, opt_vars = [], [], []
    for k, layer in enumerate(spec.layers):
        if layer.relu:
            l, u = bounds[k]
            if init is None:
                a = (u > -l).to(CHOICE)  # DeepPoly's adaptive choice to start from
                b = torch.zeros(B, R, l.shape[1], dtype=CHOICE)
            else:
                a = init_a[k].to(CHOICE).clone()
                b = init_b[k].to(CHOICE).clone()
            a.requires_grad_(True)
            b.requires_grad_(True)
            opt_vars += [a, b]
        else:
            a = b = None
        alpha.append(a)
        beta.append(b)
    opt = Adam(opt_vars, lr=lr)
    d = prop.d.to(CHOICE)
    # the subdomains still optimised: one whose rows are all above d (by the unsound estimate)
    # keeps the slopes and multipliers it had there and leaves the batch, so the later steps
    # cost what the open ones need (each subdomain's loss is its own, so the others' steps are
    # unchanged; kept in the batch it would drift on its moments)
    full = [v.detach().clone() for v in opt_vars]  # (B, ...) each: where every subdomain ends
    act = torch.arange(B)  # the rows of `full` still optimised
    relu_k = [k for k, layer in enumerate(spec.layers) if layer.relu]
    cur_bounds, cur_signs, cur_lo, cur_hi = bounds, signs, x_lo, x_hi
    for _ in range(iters):
        if deadline is not None and time.perf_counter() > deadline:
            break
        with torch.enable_grad():
            lower = output_lower(params, cur_lo, cur_hi, cur_bounds, alpha, beta, cur_signs)
            short = (lower - d).clamp(max=0)
            open_ = (short < 0).any(dim=1)
            if not bool(open_.any()):  # every row above d (by the unsound estimate): stop here
                break
            loss = -short.sum()  # push the rows that are not yet above d
            opt.zero_grad()
            loss.backward()
        if not bool(open_.all()):
            with torch.no_grad():
                for f, v in zip(full, opt.params):
                    f[act[~open_]] = v.detach()[~open_]
            act = act[open_]
            kept = opt.keep(open_)
            for j, k in enumerate(relu_k):
                alpha[k], beta[k] = kept[2 * j], kept[2 * j + 1]
            cur_bounds = [(l[open_], u[open_]) for l, u in cur_bounds]
            cur_signs = [None if sg is None else sg[open_] for sg in cur_signs]
            cur_lo, cur_hi = cur_lo[open_], cur_hi[open_]
        opt.step()
        with torch.no_grad():
            for a, b in zip(alpha, beta):
                if a is not None:
                    a.clamp_(0, 1)
                    b.clamp_(min=0)
    with torch.no_grad():
        for f, v in zip(full, opt.params):
            f[act] = v.detach()
    for j, k in enumerate(relu_k):
        alpha[k], beta[k] = full[2 * j], full[2 * j + 1]
    with torch.no_grad():
        est, positive = output_lower(params, x_lo, x_hi, bounds, alpha, beta, signs, minimisers=True)
        scores = None
        if with_scores:
            per = []  # from the last ReLU layer down
            output_lower(params, x_lo, x_hi, bounds, alpha, beta, signs, scores=per, row_weights=(est <= d).to(CHOICE))
            scores = torch.cat(per[::-1], dim=1)
        candidates = torch.where(positive, input_box.lower.unsqueeze(0).unsqueeze(0),
                                 input_box.upper.unsqueeze(0).unsqueeze(0))  # vertices of the box as given
        lagrange = [None if b is None else (b * s.unsqueeze(1)).double() for b, s in zip(beta, signs)]
        given = [(l, u) for l, u in res.layer_bounds[:-1]] + [None]
        box = Box(input_box.lower.expand(B, -1), input_box.upper.expand(B, -1), _check=False)
        out = dom.run(spec, box, given=given, alpha=[None if a is None else a.detach().double() for a in alpha],
                      lagrange=lagrange, output_only=True)
        final = (torch.cat([a for a in alpha if a is not None], dim=1).float(),
                 torch.cat([b for b in beta if b is not None], dim=2).float())
    # two sound enclosures of the subdomain's pre-activations that cross mean it is empty: proved
    # (said explicitly: DeepPoly's bounds past the crossing are placeholders)
    lower = torch.where(out.extra["infeasible"].unsqueeze(1), math.inf, out.output.lower)
    return lower, candidates, final, scores


def _choose_neurons(lo, hi, score, phases) -> torch.Tensor:
    """(B,) the neuron to split per subdomain (-1 where none is unstable and free)."""
    free = (phases == 0) & (lo < 0) & (hi > 0)
    intercept = torch.where(free, -hi * lo / (hi - lo).clamp(min=1e-300), 0.0)
    s = torch.where(free, score + 1e-9 * intercept / intercept.amax(dim=1, keepdim=True).clamp(min=1e-300), -1.0)
    best = s.argmax(dim=1)
    return torch.where(free.any(dim=1), best, -1)


SCORES = ("combined", "deeppoly")  # check_relu(scores=): the branching scores


class _Sub:
    def __init__(self, layer_bounds):
        self.layer_bounds = layer_bounds


def _subresult(res, mask):
    return _Sub([(l[mask], u[mask]) for l, u in res.layer_bounds])


FRONTIER_BYTES = 1 << 28  # default memory for the open frontier (256 MB), both searches; check(frontier_bytes=)


def default_max_frontier(network: Network, budget_bytes: int = FRONTIER_BYTES, rows: int = 0,
                         inherit: bool = False) -> int:
    """Open subdomains kept at most: `budget_bytes` of int8 phase vectors, with `rows` > 0
    (the property's rows) of the warm starts they carry (float32 slopes (H) and multipliers
    (rows x H)), and with `inherit` of their parents' float64 bounds (2 H)."""
    H = max(1, sum(hidden_widths(network)))
    per = H + (4 * H * (1 + rows) if rows else 0) + (16 * H if inherit else 0)
    return max(2, budget_bytes // per)


def _within(known, inherited, spec: Network):
    """`known` (per layer, batch of one, or None) intersected with the subdomains' inherited
    flat bounds `inherited` ((B, H) lower, (B, H) upper, or None): per layer (B, n_k) or None."""
    if inherited is None:
        return known
    own = list(zip(per_layer(inherited[0], spec), per_layer(inherited[1], spec)))
    if known is None:
        return [None if o[0] is None else o for o in own]
    return [None if o[0] is None else (o[0] if k is None else torch.maximum(o[0], k[0]),
                                       o[1] if k is None else torch.minimum(o[1], k[1]))
            for o, k in zip(own, known)]


def supplied_bounds(hidden_bounds, spec: Network) -> list | None:
    """check(hidden_bounds=...) as DeepPoly's `given` for `spec`: one entry per hidden ReLU layer
    of the network, in order, each None or (lower, upper) of that layer's width (shape (n,) or
    (1, n)); returned per layer of `spec` as float64 (1, n) pairs, None elsewhere. ValueError
    naming the layer for a wrong count, shape, NaN or lower > upper."""
    if hidden_bounds is None:
        return None
    relu = [k for k, layer in enumerate(spec.layers) if layer.relu]
    if not isinstance(hidden_bounds, (list, tuple)) or len(hidden_bounds) != len(relu):
        got = len(hidden_bounds) if isinstance(hidden_bounds, (list, tuple)) else type(hidden_bounds).__name__
        raise ValueError(f"check: hidden_bounds needs one entry (None or (lower, upper)) per hidden ReLU layer: "
                         f"{len(relu)} for this network, got {got}")
    out = [None] * len(spec.layers)
    for i, (k, entry) in enumerate(zip(relu, hidden_bounds)):
        if entry is None:
            continue
        if not isinstance(entry, (list, tuple)) or len(entry) != 2:
            raise ValueError(f"check: hidden_bounds[{i}] must be None or a pair (lower, upper)")
        n = spec.layers[k].W.shape[0]
        pair = []
        for name, v in zip(("lower", "upper"), entry):
            v = torch.as_tensor(v, dtype=torch.float64)
            if v.numel() != n or v.dim() > 2 or (v.dim() == 2 and v.shape[0] != 1):
                raise ValueError(f"check: hidden_bounds[{i}] {name} has shape {tuple(v.shape)}; hidden layer {i} "
                                 f"has {n} neurons: expected ({n},) or (1, {n})")
            if bool(torch.isnan(v).any()):
                raise ValueError(f"check: hidden_bounds[{i}] {name} holds NaN")
            pair.append(v.reshape(1, n).clone())
        bad = torch.nonzero(pair[0][0] > pair[1][0]).squeeze(1)
        if bad.numel():
            j = int(bad[0])
            raise ValueError(f"check: hidden_bounds[{i}] has lower > upper at neuron {j} "
                             f"({float(pair[0][0, j])!r} > {float(pair[1][0, j])!r})")
        out[k] = (pair[0], pair[1])
    return out


REFINE_SHARE = 0.6  # check_relu(refine_hidden=): the per-neuron bounds' share of the time left when they start
REFINE_MAX_LEAVES = 1_000_000  # subdomains per per-neuron bound search unless refine_leaves says (time decides)


class NeuronProver:
    """The `prove(cut, prop, hidden, seconds)` that check_relu(refine_hidden=) gives
    reach.neuron_bounds.refine_hidden_bounds: this search on the cut network over `input_box`,
    without a falsifier (the attacked ranges are what inputs reach: a threshold beyond them has no
    counterexample to look for), hidden pass, warm start or combined scores, within `hidden`
    (the earlier layers' bounds), stopping at `seconds` or `leaves` subdomains (None:
    REFINE_MAX_LEAVES); bounds in `dtype`, `domain_options` as check_relu's (e.g. native=True).
    A class, not a closure, so that it pickles for refine_hidden_bounds' worker processes."""

    def __init__(self, input_box: Box, dtype=torch.float64, leaves: int | None = None, **domain_options):
        self.input_box, self.dtype, self.leaves, self.domain_options = input_box, dtype, leaves, domain_options

    def __call__(self, cut: Network, prop: LinearProperty, hidden, seconds: float) -> bool:
        return check_relu(cut, self.input_box, prop, None, max_leaves=self.leaves or REFINE_MAX_LEAVES,
                          max_frontier=None, timeout=seconds, batch_size=64, t0=time.perf_counter(), optimise=20,
                          optimise_hidden=0, warm_start=False, scores="deeppoly", hidden_bounds=hidden,
                          dtype=self.dtype, **self.domain_options)[0] == "holds"

    def __repr__(self):
        return f"NeuronProver(leaves={self.leaves}, dtype={self.dtype}, {self.domain_options})"


def _refined(network, spec, input_box, known, layers, dom, domain_options, stats, per_bound, slack, iters, end,
             leaves=None, workers=1):
    """check_relu(refine_hidden=): `known` with hidden layers `layers` refined per neuron
    (reach.neuron_bounds), each bound proved by `NeuronProver`; within REFINE_SHARE of the time
    to `end`; each search stops at `per_bound` seconds or `leaves` subdomains; in `workers`
    processes."""
    from .neuron_bounds import refine_hidden_bounds  # it imports this module

    t = time.perf_counter()
    deadline = None if end is None else t + REFINE_SHARE * max(0.0, end - t)
    prove = NeuronProver(input_box, dom.dtype, leaves, **domain_options)
    refined, rows = refine_hidden_bounds(network, spec, input_box, known, layers, prove, per_bound=per_bound,
                                         slack=slack, deadline=deadline, dom=dom, iters=iters, workers=workers)
    stats["refine_s"] = round(time.perf_counter() - t, 3)
    stats["refined"] = rows
    stats["unstable_refined"] = unstable_counts(refined, spec)
    return refined


def check_relu(network: Network, input_box: Box, prop: LinearProperty, falsifier, *, max_leaves: int,
               max_frontier: int | None, timeout: float | None, batch_size: int | None, t0: float,
               frontier_bytes: int = FRONTIER_BYTES, optimise: int = 40, optimise_hidden: int = 20,
               hidden_after: int = HIDDEN_AFTER, warm_start: bool = True,
               inherit_bounds: bool = True, scores: str = "combined", beta_hidden: int = 0, beta_every: int = 5,
               hidden_bounds=None, refine_hidden: int = 0, refine_per_bound: float = 1.0, refine_slack: float = 0.1,
               refine_after: float = 0.0, refine_leaves: int | None = None, refine_workers: int = 1,
               **domain_options):
    """The ReLU-splitting search; `check` has validated the arguments. Returns (verdict,
    counterexample, output, stats). `optimise`: Adam steps of the output bound's slopes and
    multipliers per unproved subdomain; `optimise_hidden`: of the hidden layers' bounds
    (tighten_hidden), once, over the whole box, if `hidden_after` rounds of bounds and attacks
    neither prove nor refute it (0: off);
    `warm_start`: each child's optimisation starts from its parent's final slopes and
    multipliers (the new split's multipliers at 0) instead of from DeepPoly's choice;
    `inherit_bounds`: each child's hidden-layer bounds are intersected with its parent's (sound:
    the child's inputs are a subset of the parent's), kept beside the frontier in float64;
    `scores`: the branching scores, "combined" or "deeppoly" (SCORES; module docstring);
    `beta_hidden`: once the hidden layers' bounds are tightened over the box, every subdomain
    the first DeepPoly call leaves unproved gets hidden-layer bounds of its own from this many
    Adam steps (tighten_subdomains: slopes and split multipliers per subdomain) and is bounded
    again with them, before the optimised bound, if its number of splits is a multiple of
    `beta_every` (its children inherit the bounds); 0: off, the default (docs/reach.md,
    "Hidden bounds of each subdomain, with its split multipliers"). `hidden_bounds`
    (supplied_bounds): pre-activation bounds of the hidden layers that the caller guarantees for
    every input of the box, e.g. from a sound search per neuron; every subdomain's bounds are
    intersected with them from the first round on, and the hidden layers' pass starts from them.
    The verdict is sound only if they hold: they are not checked. `refine_hidden` = m > 0: once
    the hidden layers' pass has run and the search is still open `refine_after` seconds after
    `t0`, hidden ReLU layers 1..m (the second on) get bounds by a search per neuron
    (reach.neuron_bounds: each bound tried at the neuron's attacked range widened by
    `refine_slack` of its width, by this search on the network cut after the neuron for
    `refine_per_bound` seconds, or `refine_leaves` subdomains if given: a budget the load of the
    machine does not move), within REFINE_SHARE of the time left, in `refine_workers` processes
    (neuron_bounds.worker_pool, started with the search); every subdomain is bounded within them
    from then on. Sound: a bound is used only once this search proves it.
    `falsifier` None: no counterexample search (what the per-neuron searches run)."""
    if scores not in SCORES:
        raise ValueError(f"check: unknown branching scores {scores!r}; choose one of {', '.join(SCORES)}")
    if beta_hidden < 0 or beta_every < 1:
        raise ValueError(f"check: beta_hidden must be >= 0 and beta_every >= 1, got {beta_hidden} and {beta_every}")
    if refine_hidden < 0 or refine_per_bound <= 0 or refine_slack < 0 or refine_after < 0 or \
            (refine_leaves is not None and refine_leaves < 1) or refine_workers < 1:
        raise ValueError(f"check: refine_hidden, refine_slack and refine_after must be >= 0, refine_per_bound > 0, "
                         f"refine_leaves None or >= 1 and refine_workers >= 1, got {refine_hidden}, {refine_slack}, "
                         f"{refine_after}, {refine_per_bound}, {refine_leaves} and {refine_workers}")
    spec = network.with_spec(prop.C)
    supplied = supplied_bounds(hidden_bounds, spec)
    dom = DeepPoly(sound=True, dtype=domain_options.pop("dtype", torch.float64), **domain_options)
    relu_layers = [k for k, layer in enumerate(spec.layers) if layer.relu]
    refine_todo = list(range(1, min(refine_hidden, len(relu_layers) - 1) + 1))  # hidden layers 1..m that exist
    if refine_todo and refine_workers > 1:
        from .neuron_bounds import worker_pool  # it imports this module

        worker_pool(refine_workers)  # the processes start (import torch, this package) while the search runs
    H = sum(hidden_widths(network))
    warm_start = warm_start and optimise > 0
    R = prop.C.shape[0]
    if max_frontier is None:
        cap = default_max_frontier(network, frontier_bytes, rows=R if warm_start else 0, inherit=inherit_bounds)
    else:
        cap = max_frontier
    B_max = relu_batch_size(spec, native=dom.native) if batch_size is None else batch_size
    frontier = torch.zeros(1, H, dtype=torch.int8)  # (N, H): the root, no split
    stats = {"rounds": 0, "domain_calls": 0, "domain_boxes": 0, "attack_points": 0, "splits": 0,
             "proved": 0, "infeasible": 0, "max_open": 1, "closed": 0.0}
    created = 1
    lo_box, hi_box = input_box.lower.unsqueeze(0), input_box.upper.unsqueeze(0)
    known = supplied  # bounds every subdomain lies within (the caller's, then also tighten_hidden's)
    hidden_done = False  # tighten_hidden has run
    warm = None  # with warm_start, after the root: (alpha (N, H), beta (N, R, H)) beside the frontier
    inherited = None  # with inherit_bounds, after the root: the parents' (lower (N, H), upper (N, H))
    bound_s = None  # seconds per subdomain of the last DeepPoly call
    while frontier.shape[0]:
        if timeout is not None and time.perf_counter() - t0 > timeout:
            stats["stopped"] = "timeout"
            break
        stats["rounds"] += 1
        B = B_max
        if timeout is not None and bound_s is not None:
            # the DeepPoly call is the one step no clock stops (the kernel's, or one long torch op):
            # near the end, fewer subdomains, so that it ends within about half the time left
            B = max(1, min(B_max, int(0.5 * (t0 + timeout - time.perf_counter()) / bound_s)))
        phases, frontier = frontier[-B:], frontier[:-B]  # depth first: the newest
        init = None
        if warm is not None:
            init, warm = (warm[0][-B:], warm[1][-B:]), (warm[0][:-B], warm[1][:-B])
        own = None
        if inherited is not None:
            own = (inherited[0][-B:], inherited[1][-B:])
            inherited = (inherited[0][:-B], inherited[1][:-B])
        t_bound = time.perf_counter()
        res, lo, hi, score = _bound(dom, spec, input_box, phases, _within(known, own, spec))
        bound_s = (time.perf_counter() - t_bound) / phases.shape[0]
        stats["domain_calls"] += 1
        stats["domain_boxes"] += phases.shape[0]
        infeasible = res.extra["infeasible"]
        proved = infeasible | prop.proved_by(res.output.lower)
        again = None  # the unproved subdomains whose hidden bounds are retightened this round
        if beta_hidden > 0 and hidden_done:
            again = ~proved & ((phases != 0).sum(dim=1) % beta_every == 0)
        if again is not None and bool(again.any()):
            res, lo, hi, score, infeasible, n_again = _retightened(dom, spec, input_box, phases, res, lo, hi, score,
                                                                   again, beta_hidden,
                                                                   None if timeout is None else t0 + timeout)
            stats["domain_calls"] += 1
            stats["retightened"] = stats.get("retightened", 0) + n_again
            proved = infeasible | prop.proved_by(res.output.lower)
        if optimise > 0 and not bool(proved.all()):  # alpha/beta-optimised bounds for the others
            todo = ~proved
            sub = _subresult(res, todo)
            low, candidates, final, opt_scores = _optimised(dom, spec, input_box, phases[todo], sub, prop, optimise,
                                                init=None if init is None else (init[0][todo], init[1][todo]),
                                                deadline=None if timeout is None else t0 + timeout,
                                                with_scores=scores == "combined")
            if warm_start:
                ends = (torch.zeros(phases.shape[0], H), torch.zeros(phases.shape[0], R, H))
                ends[0][todo], ends[1][todo] = final
            found = None if falsifier is None else falsifier.confirm(candidates.reshape(-1, candidates.shape[-1]))
            if found is not None:
                stats["leaves"] = created
                stats["found_by"] = "bound minimiser"
                return "violated", found[0], found[1], stats
            better = prop.proved_by(torch.maximum(low, res.output.lower[todo]))
            if scores == "combined":
                score = score.clone()
                score[todo] += opt_scores.to(score.dtype)
            stats["proved_by_optimised"] = stats.get("proved_by_optimised", 0) + int(better.sum())
            proved = proved.clone()
            proved[todo] = better
        stats["proved"] += int(proved.sum())
        # the share of the search tree closed: a subdomain with t splits is 2^-t of it
        stats["closed"] += float((2.0 ** -(phases[proved] != 0).sum(dim=1).double()).sum())
        stats["infeasible"] += int(infeasible.sum())
        found = None if falsifier is None else falsifier.search(lo_box, hi_box)
        # once, when the search has cost about what it costs (a subdomain is bounded 1 + optimise times)
        if found is None and falsifier is not None and not bool(proved.all()) and \
                falsifier.targeted_due(stats["domain_boxes"] * (1 + optimise)):
            found = falsifier.targeted()
        stats["attack_points"] = 0 if falsifier is None else falsifier.points
        if found is not None:
            stats["leaves"] = created
            return "violated", found[0], found[1], stats
        todo = ~proved
        if not todo.any():
            continue
        phases, lo, hi, score = phases[todo], lo[todo], hi[todo], score[todo]
        if warm_start:
            ends = (ends[0][todo], ends[1][todo])
        if optimise_hidden > 0 and not hidden_done and stats["rounds"] >= hidden_after:
            # still open after a few rounds of bounds and attacks (which refute most sat instances
            # in a fraction of this pass's time): tighten the hidden layers' bounds once, over the
            # whole box, so they hold in every subdomain from the next round on
            t = time.perf_counter()
            root = _bound(dom, spec, input_box, torch.zeros(1, H, dtype=torch.int8), supplied)[0]
            known = _merge(tighten_hidden(dom, spec, input_box, root.layer_bounds, optimise_hidden,
                                          deadline=None if timeout is None else t0 + timeout), supplied)
            hidden_done = True
            stats["tighten_hidden_s"] = round(time.perf_counter() - t, 3)
            stats["unstable_root"] = unstable_counts(root.layer_bounds, spec)
            stats["unstable_tightened"] = unstable_counts(known, spec)
        if refine_todo and hidden_done and time.perf_counter() - t0 >= refine_after:
            known = _refined(network, spec, input_box, known, refine_todo, dom, domain_options, stats,
                             refine_per_bound, refine_slack, optimise_hidden,
                             None if timeout is None else t0 + timeout, refine_leaves, refine_workers)
            refine_todo = []
        j = _choose_neurons(lo, hi, score, phases)
        if bool((j < 0).any()):
            stats["stopped"] = "nothing to split"  # a subdomain with every unstable neuron fixed
            break
        n = phases.shape[0]
        if created + n > max_leaves:
            stats["stopped"] = "max_leaves"
            break
        if frontier.shape[0] + 2 * n > cap:
            stats["stopped"] = "max_frontier"
            break
        rows = torch.arange(n)
        active, inactive = phases.clone(), phases.clone()
        active[rows, j] = 1
        inactive[rows, j] = -1
        frontier = torch.cat([frontier, inactive, active])
        if warm_start:
            if warm is None:
                warm = (torch.zeros(0, H), torch.zeros(0, R, H))
            warm = (torch.cat([warm[0], ends[0], ends[0]]), torch.cat([warm[1], ends[1], ends[1]]))
        if inherit_bounds:  # this subdomain's bounds (its constraints and what it inherited) hold in both children
            if inherited is None:
                inherited = (lo[:0], hi[:0])
            inherited = (torch.cat([inherited[0], lo, lo]), torch.cat([inherited[1], hi, hi]))
        created += n
        stats["splits"] += n
        stats["max_open"] = max(stats["max_open"], frontier.shape[0])
    stats["leaves"] = created
    if frontier.shape[0] == 0 and "stopped" not in stats:
        return "holds", None, None, stats
    return "unknown", None, None, stats
