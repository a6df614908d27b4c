"""Branch and bound over the input box, batched: the frontier of open leaves is bounded by one
domain call per round, and the leaves not proved get one batched counterexample search.

Two semantics, two functions:
- `check(network, input_box, target)`: decide whether every output of the input box lies in the
  target (a Box, or a `LinearProperty` unsafe set): "holds" (proved on every leaf), "violated"
  (a concrete counterexample, re-evaluated in float32 and float64) or "unknown" (budget spent).
- `split_by_ratio(network, input_box, target)`: STAR's refinement test. With R a leaf's output
  bound and T the target: "reach" if V(R ∩ T) / V(R) >= tau1, "no_reach" if
  V(R ∩ T) / V(T) <= tau2, else split, down to a minimum volume ratio and a maximum depth.

Split heuristics, by name (`split=`): "longest" (widest splittable edge), "smear" (ReluVal: the
interval bound of |d output / d x_i| times the width, summed over the property's rows), "sb"
(bound improvement: each candidate dimension is split and both halves are bounded with the
interval domain in one batched call; the dimension whose worse half is best wins).

`split="relu"` branches on ReLU phases instead (reach.relu_bab: subdomains are the input box
plus split constraints, DeepPoly with the constraints, BaBSR's intercept score); `split="input"`
is "smear"; `split="auto"` (the default of `verify vnnlib`) chooses input splitting for up to
`AUTO_INPUT_DIMS` splittable inputs and ReLU splitting above (with the deeppoly domain only).

Input leaves are always split at the midpoint, so the leaves are an exact partition of the input box
(disjoint up to shared faces; volumes add up).

Nothing here catches exceptions: an error inside the search propagates to the caller, it is
never turned into a verdict (cf. alpha-beta-CROWN issue 83).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Sequence

import torch

from .box import Box
from .domains import get_domain
from .network import Network
from .property import LinearProperty
from .domains.deeppoly import DeepPoly
from .relu_bab import FRONTIER_BYTES, check_relu, flat_hidden, hidden_widths, per_layer, relu_batch_size

__all__ = ["check", "CheckResult", "effective_split", "split_by_ratio", "RatioResult", "SPLITS", "CHECK_SPLITS",
           "AUTO_INPUT_DIMS", "RATIO_DENOMINATORS"]

SPLITS = ("longest", "smear", "sb")  # input-splitting heuristics
CHECK_SPLITS = SPLITS + ("input", "relu", "auto")  # what check(split=) accepts: "input" is "smear"
AUTO_INPUT_DIMS = 10  # split="auto": input splitting up to this many splittable inputs, ReLU splitting above
RATIO_DENOMINATORS = ("reached", "goal")  # split_by_ratio's tau1 test: over V(R) or over V(T)


@dataclass
class CheckResult:
    verdict: str  # "holds" | "violated" | "unknown"
    counterexample: torch.Tensor | None  # (n_in,) float64 input, re-checked in float32 and float64
    output: torch.Tensor | None  # network(counterexample) in float64
    leaves: Box  # (N, n_in) the leaves produced
    leaf_verdicts: list[str]  # per leaf: "holds" | "violated" | "unknown"
    stats: dict = field(default_factory=dict)


@dataclass
class RatioResult:
    leaves: Box  # (N, n_in), a partition of input_box
    verdicts: list[str]  # per leaf: "reach" | "no_reach" | "unknown"
    output_bounds: Box  # (N, n_out) bound of each leaf's outputs
    stats: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------- validation
def _single_box(box, what: str, n: int) -> Box:
    if not isinstance(box, Box):
        raise TypeError(f"{what} must be a reach.Box, got {type(box).__name__}")
    box = box.single(what)
    if box.dim != n:
        raise ValueError(f"{what} has dimension {box.dim} but the network needs {n}")
    return box.to(torch.float64)


def _effective(network: Network, mask: torch.Tensor, domain: str, split: str) -> str:
    if split == "auto":
        relu_ok = domain in RELU_DOMAINS and sum(hidden_widths(network)) > 0
        return "relu" if relu_ok and int(mask.sum()) > AUTO_INPUT_DIMS else "smear"
    return "smear" if split == "input" else split


def effective_split(network: Network, input_box: Box, domain: str = "deeppoly", split: str = "auto",
                    split_dims: Sequence[int] | None = None) -> str:
    """The heuristic `check(network, input_box, ..., domain, split=split)` runs: "auto" resolved
    (ReLU splitting for more than AUTO_INPUT_DIMS splittable inputs with a ReLU domain, else
    "smear"), "input" as "smear", any other name as given (`check` validates it)."""
    box = _single_box(input_box, "effective_split: input_box", network.input_dim)
    return _effective(network, _split_mask(box, split_dims), domain, split)


def _split_mask(input_box: Box, split_dims: Sequence[int] | None) -> torch.Tensor:
    """bool (n_in,): the dimensions that may be split (those of split_dims with width > 0)."""
    n = input_box.dim
    if split_dims is None:
        mask = torch.ones(n, dtype=torch.bool)
    else:
        dims = list(split_dims)
        bad = [d for d in dims if not (isinstance(d, int) and 0 <= d < n)]
        if bad:
            raise ValueError(f"split_dims must be input dimensions in [0, {n}), got {bad}")
        mask = torch.zeros(n, dtype=torch.bool)
        mask[dims] = True
    return mask & (input_box.width > 0)


# ---------------------------------------------------------------------------- split heuristics
def _interval_jacobian(net: Network, layer_bounds, B: int) -> torch.Tensor:
    """max |d out_r / d x_i| over the boxes, (B, n_out, n_in): an interval Jacobian (ReluVal),
    backwards from the last layer, ReLU derivatives in [1{l >= 0}, 1{u > 0}]."""
    params = net.params(torch.float64)
    p = params[-1]
    J_lo = p.W.expand(B, -1, -1)
    J_hi = J_lo
    for k in range(len(params) - 2, -1, -1):
        q = params[k]
        if q.relu:  # columns scaled by the derivative interval [d_lo, d_hi] of layer k's ReLU
            z_lo, z_hi = layer_bounds[k]
            # d is 1 (active), 0 (dead) or in [0, 1] (unstable): then the interval takes in 0
            active = (z_lo >= 0).unsqueeze(1)
            alive = (z_hi > 0).unsqueeze(1)
            J_lo = torch.where(alive, torch.where(active, J_lo, J_lo.clamp(max=0)), 0.0)
            J_hi = torch.where(alive, torch.where(active, J_hi, J_hi.clamp(min=0)), 0.0)
        mid, rad = (J_lo + J_hi) / 2, (J_hi - J_lo) / 2
        mid, rad = mid @ q.W, rad @ q.W.abs()  # (B, R, n_k)
        J_lo, J_hi = mid - rad, mid + rad
    return torch.maximum(J_lo.abs(), J_hi.abs())


def _layer_bounds(net: Network, res, lo, hi):
    if len(res.layer_bounds) == len(net.layers):
        return res.layer_bounds
    return get_domain("interval").run(net, Box(lo, hi, _check=False)).layer_bounds  # a user's domain


def _choose_dims(split: str, net: Network, lo, hi, mask, res, objective) -> torch.Tensor:
    """The dimension to split for each box (N,), among `mask`. `objective(lower, upper)` of the
    interval bounds of `net` scores a box for "sb" (larger is better)."""
    width = hi - lo
    neg = torch.tensor(-math.inf, dtype=width.dtype)
    if split == "longest":
        score = width
    elif split == "smear":
        J = _interval_jacobian(net, _layer_bounds(net, res, lo, hi), lo.shape[0])  # (N, R, n)
        score = J.sum(dim=1) * width
        score = torch.where(score > 0, score, width * 1e-300)  # a flat gradient still splits wide edges
    elif split == "sb":
        N, n = lo.shape
        dims = torch.nonzero(mask).flatten()
        D = dims.numel()
        l = lo.unsqueeze(1).expand(N, D, n).clone()
        h = hi.unsqueeze(1).expand(N, D, n).clone()
        mid = (lo[:, dims] + hi[:, dims]) / 2  # (N, D)
        ar = torch.arange(D)
        hl = h.clone()
        hl[:, ar, dims] = mid
        lr = l.clone()
        lr[:, ar, dims] = mid
        kids = Box(torch.cat([l, lr]).reshape(-1, n), torch.cat([hl, h]).reshape(-1, n), _check=False)
        out = get_domain("interval").run(net, kids).output
        val = objective(out.lower, out.upper).reshape(2, N, D).min(dim=0).values  # the worse half
        score = torch.full((N, n), -math.inf, dtype=lo.dtype)
        score[:, dims] = val
        score = torch.where(width > 0, score, neg)
        score = score + 1e-12 * width / width.max(dim=1, keepdim=True).values.clamp(min=1e-300)  # ties: wider
    else:
        raise ValueError(f"unknown split heuristic {split!r}; choose one of {', '.join(SPLITS)}")
    score = torch.where(mask.unsqueeze(0) & (width > 0), score, neg)
    return score.argmax(dim=1)


def _halve(lo, hi, dims):
    """Midpoint split of each box (N, n) along dims (N,): the children, (2N, n), left halves first."""
    left, right = Box(lo, hi, _check=False).split(dims)
    return torch.cat([left.lower, right.lower]), torch.cat([left.upper, right.upper])


# ---------------------------------------------------------------------------- counterexamples
class _Falsifier:
    """Batched search for an input whose output is unsafe: uniform samples and the box centres,
    then projected signed-gradient steps on the property margin; candidates are confirmed in
    float32 and float64 (`confirm`)."""

    def __init__(self, network: Network, prop: LinearProperty, input_box: Box, samples: int, gen,
                 steps: int = 6, starts: int = 2):
        self.net, self.prop, self.box = network, prop, input_box
        self.f32 = network.to_torch(torch.float32)
        self.C32 = prop.C.float()
        self.samples, self.gen, self.steps, self.starts = samples, gen, steps, starts
        self.points = 0
        self.targeted_done = False

    def _margin(self, x):  # (..., n_in) -> (...,): <= 0 inside some unsafe polytope
        return self.prop.margins(self.net(x) @ self.C32.t()).min(dim=-1).values

    def confirm(self, x: torch.Tensor):
        """Candidates x (M, n_in): rounded to float32-representable points, kept inside the input
        box, and unsafe both when the network runs in float64 and in float32. Returns a
        (counterexample, output) pair or None."""
        x32 = x.float()
        lo, hi = self.box.lower, self.box.upper
        inf = torch.tensor(math.inf, dtype=torch.float32)
        x32 = torch.where(x32.double() < lo, torch.nextafter(x32, inf), x32)
        x32 = torch.where(x32.double() > hi, torch.nextafter(x32, -inf), x32)
        xd = x32.double()
        with torch.no_grad():
            y64 = self.net(xd)
            y32 = self.f32(x32).double()
        ok = self.box.contains(xd) & self.prop.violated_by(y64) & self.prop.violated_by(y32)
        for i in torch.nonzero(ok).flatten()[:16].tolist():
            # once more alone: a batch of another size may sum in another order
            x1 = xd[i].clone()
            with torch.no_grad():
                y1 = self.net(x1)
                y1_32 = self.f32(x1.float()).double()
            if self.prop.violated_by(y1) and self.prop.violated_by(y1_32):
                return x1, y1
        return None

    def search(self, lo, hi):
        """Over the leaves (N, n_in): a confirmed (counterexample, output, leaf index) or None.

        Per leaf: `samples` uniform points and the centre (one forward pass, no gradient), then
        projected signed-gradient steps from the `starts` most promising of them."""
        N, n = lo.shape
        # `samples` per leaf, but at most 64 x samples points per round: small leaves need few
        S = max(2, min(self.samples, (64 * self.samples) // N)) if self.samples > 0 else 1
        lo, hi = lo.float(), hi.float()  # the search runs in float32 (as the network is deployed)
        w = (hi - lo).unsqueeze(1)
        with torch.no_grad():
            u = torch.rand(N, S, n, generator=self.gen, dtype=torch.float64).float()
            x = torch.minimum(lo.unsqueeze(1) + u * w, hi.unsqueeze(1))
            x[:, 0] = (lo + hi) / 2
            m = self._margin(x)  # (N, S)
        self.points += N * S
        found = self._confirm_hits(x, m, lo, hi)
        if found is not None or self.steps == 0:
            return found
        k = min(self.starts, S)
        best = m.topk(k, dim=1, largest=False).indices  # (N, k)
        return self._descend(torch.gather(x, 1, best.unsqueeze(-1).expand(N, k, n)), lo, hi, self.steps)

    TARGETED = {"steps": 100, "restarts": 8, "sample_flops": 1 << 26}

    def _targeted_samples(self, sample_flops: int) -> int:
        per_point = sum(layer.W.numel() for layer in self.net.layers)
        return max(64, min(65536, sample_flops // max(1, per_point)))

    def targeted_due(self, boxes_bounded: int) -> bool:
        """Whether the targeted attack should run now, after the search has bounded
        `boxes_bounded` boxes or subdomains: once, when that work has cost about as much as the
        attack will (so it never dominates a search it does not shorten: on ACAS Xu's easy
        instances it took 70% of the time when it ran in the first round). Deterministic: the
        costs are counted in forward passes of the network, a DeepPoly box or subdomain as many
        as the network has hidden neurons (its back-substitution runs one row per unstable
        neuron), the attack as its samples plus three per descent step and point."""
        if self.targeted_done:
            return False
        t = self.TARGETED
        cost = self._targeted_samples(t["sample_flops"]) + 3 * t["steps"] * len(self.prop.A) * t["restarts"]
        return boxes_bounded * max(1, sum(hidden_widths(self.net))) >= cost

    def targeted(self, steps: int = TARGETED["steps"], restarts: int = TARGETED["restarts"],
                 sample_flops: int = TARGETED["sample_flops"]):
        """A stronger search, once per `check`, over the whole input box. First a wide sample:
        as many uniform points as `sample_flops` multiply-adds of the network allow (5,162 on
        ACAS Xu's networks, 126 on mnist_fc 256x6; 64 to 65,536). Then, for each
        polytope of the unsafe set, its `restarts` best points (the centre among the candidates)
        descend that polytope's own margin by projected signed-gradient steps, all polytopes at
        once. The round's search samples 64 points and descends the smallest margin only, which
        follows whichever polytope is nearest at its start; this finds counterexamples it misses
        (mnist_fc 256x4 / prop 8 at 0.05: found in its first steps, where 300 s of the search found
        none). Not enough for ACAS Xu 1_9 / prop 7, whose counterexample region none of 65,536
        samples nor 512 descents x 300 steps per polytope hit (the search finds it on small
        leaves after about 60,000). Returns a confirmed (counterexample, output) or None."""
        if self.targeted_done or steps < 0 or restarts <= 0:
            return None
        self.targeted_done = True
        lo, hi = self.box.lower.float(), self.box.upper.float()
        J, n = len(self.prop.A), lo.shape[0]
        w = hi - lo
        M = self._targeted_samples(sample_flops)
        with torch.no_grad():
            x = lo + torch.rand(1, M, n, generator=self.gen, dtype=torch.float64).float() * w
            x[:, 0] = (lo + hi) / 2
            per = self.prop.margins(self.net(x) @ self.C32.t())  # (1, M, J)
        self.points += M
        found = self._confirm_hits(x, per.min(dim=-1).values, lo.unsqueeze(0), hi.unsqueeze(0))
        if found is not None:
            return found[0], found[1]
        k = min(restarts, M)
        starts = per[0].topk(k, dim=0, largest=False).indices.t()  # (J, k): each polytope's best points
        found = self._descend(x[0][starts], lo.expand(J, n), hi.expand(J, n), steps, own=True)  # from (J, k, n)
        return None if found is None else (found[0], found[1])

    def _descend(self, x, lo, hi, steps: int, own: bool = False):
        """Projected signed-gradient steps from the points x (N, k, n), row i inside [lo_i, hi_i]
        ((N, n) each), with a step that shrinks from a quarter of the box's width; after each,
        the hits are confirmed. The objective is the smallest margin over the unsafe polytopes,
        or with `own` (N = J) polytope i's margin for row i. A confirmed (counterexample,
        output, row index) or None."""
        w, lo_, hi_ = (hi - lo).unsqueeze(1), lo.unsqueeze(1), hi.unsqueeze(1)
        rows = torch.arange(x.shape[0])
        for step in range(steps):
            x = x.detach().requires_grad_(True)
            per = self.prop.margins(self.net(x) @ self.C32.t())  # (N, k, J)
            objective = per[rows, :, rows] if own else per.min(dim=-1).values
            (g,) = torch.autograd.grad(objective.sum(), x)
            alpha = 0.25 * (1 - step / steps) + 0.02
            x = torch.minimum(torch.maximum(x.detach() - alpha * w * torch.sign(g), lo_), hi_)
            with torch.no_grad():
                m = self._margin(x)
            self.points += x.shape[0] * x.shape[1]
            found = self._confirm_hits(x, m, lo, hi)
            if found is not None:
                return found
        return None

    def _confirm_hits(self, x, m, lo, hi):
        hit = m <= 1e-5 * (1 + m.abs())  # near-misses too: `confirm` decides in float32 and float64
        if not hit.any():
            return None
        idx = torch.nonzero(hit)
        found = self.confirm(x[idx[:, 0], idx[:, 1]])
        if found is None:
            return None
        inside = Box(lo.double(), hi.double(), _check=False).contains(found[0])
        return found[0], found[1], int(torch.nonzero(inside)[0]) if inside.any() else int(idx[0, 0])


# ---------------------------------------------------------------------------- check
RELU_DOMAINS = ("deeppoly", "deeppoly-native")  # the domains ReLU splitting can run (reach.relu_bab's DeepPoly)


def check(network: Network, input_box: Box, target: Box | LinearProperty, domain: str = "deeppoly", *,
          split: str = "smear", max_leaves: int = 4096, timeout: float | None = None, batch_size: int | None = None,
          split_dims: Sequence[int] | None = None, attack_samples: int = 64, seed: int = 0,
          max_frontier: int | None = None, frontier_bytes: int = FRONTIER_BYTES, combine_rows: bool = True,
          inherit_bounds: bool = True, **domain_options) -> CheckResult:
    """Decide whether every output of `network` on `input_box` lies in `target` (a Box: the
    outputs must stay inside it; or a LinearProperty: no output may enter its unsafe set).

    "holds" is returned only when the sound domain (sound=True) proves every leaf; "violated"
    only with a counterexample that is inside the input box and unsafe when the network runs in
    float64 *and* in float32; otherwise "unknown" once `max_leaves` leaves or `timeout` seconds
    are spent, or the open frontier would pass `max_frontier` leaves (default: what fits in
    `frontier_bytes`, 256 MB unless given; what each open leaf or subdomain holds is counted,
    e.g. 88 kB per ReLU subdomain of a 9-row property on 784-256x6-10). Deterministic for a
    given `seed` (the timeout aside).

    `split`: an input-splitting heuristic (SPLITS; "input" is "smear"), "relu" (branch on ReLU
    phases, deeppoly only: reach.relu_bab; `leaves` is then the input box alone, with the
    verdict, and `stats` counts the subdomains), or "auto" (input splitting for up to
    AUTO_INPUT_DIMS splittable inputs or a domain other than deeppoly, else ReLU splitting).
    `batch_size`: leaves per domain call (default: up to 1024, fewer where DeepPoly's (B, 2R, n)
    buffers would pass 256 MB, e.g. 9 on 784-256-256-10). `combine_rows` (input splitting, a
    domain with linear bounds: `deeppoly`, `alpha-crown`): a leaf none of whose single rows
    excludes a polytope of several rows may still be proved by a convex combination of the
    rows' linear bounds (LinearProperty.excluded_by_combination). `inherit_bounds` (input
    splitting with deeppoly): each leaf's hidden-layer bounds start from its parent's (sound,
    the leaf being part of the parent), so the neurons its parent proved stable are not
    back-substituted again (DeepPoly's `known`); kept beside the open leaves in float32, rounded
    outward, which the default `max_frontier` counts. `dtype=torch.float32` (a domain option)
    bounds in float32 (sound, as every domain's float32 mode); float64 by default (on ACAS Xu
    4_2 / prop 2 float32 was 12% faster for 4% more leaves). `hidden_bounds` (ReLU splitting
    only): per hidden ReLU layer None or (lower, upper) pre-activation bounds that hold for every
    input of the box, e.g. from a sound search per neuron; every subdomain is bounded within them
    (relu_bab.supplied_bounds). They are trusted, not checked: bounds that miss a value some
    input reaches make the verdict unsound. `refine_hidden=m` (ReLU splitting only; 0, off, by
    default; with `refine_per_bound`, `refine_slack`, `refine_after`, `refine_leaves`:
    relu_bab.check_relu): once the search is still open after its hidden-layer pass, hidden ReLU
    layers 1..m get bounds by a search per neuron (reach.neuron_bounds), proved, not trusted;
    `refine_workers=n` tries a layer's neurons in n processes at once."""
    t0 = time.perf_counter()
    if not isinstance(network, Network):
        raise TypeError(f"check: network must be a reach.Network, got {type(network).__name__}")
    input_box = _single_box(input_box, "check: input_box", network.input_dim)
    if isinstance(target, Box):
        prop = LinearProperty.outside_box(_single_box(target, "check: target", network.output_dim))
    elif isinstance(target, LinearProperty):
        prop = target
        if prop.n_out != network.output_dim:
            raise ValueError(f"check: the property is over {prop.n_out} outputs but the network has {network.output_dim}")
    else:
        raise TypeError(f"check: target must be a reach.Box or a LinearProperty, got {type(target).__name__}")
    if split not in CHECK_SPLITS:
        raise ValueError(f"check: unknown split heuristic {split!r}; choose one of {', '.join(CHECK_SPLITS)}")
    if max_leaves < 1 or (batch_size is not None and batch_size < 1) or frontier_bytes < 1 or \
            (max_frontier is not None and max_frontier < 2):
        raise ValueError(f"check: max_leaves, batch_size and frontier_bytes must be >= 1 and max_frontier >= 2, got "
                         f"{max_leaves}, {batch_size}, {frontier_bytes} and {max_frontier}")
    dtype = domain_options.pop("dtype", torch.float64)
    if dtype not in (torch.float32, torch.float64):
        raise ValueError(f"check: dtype must be torch.float32 or torch.float64, got {dtype!r}")
    mask = _split_mask(input_box, split_dims)
    split = _effective(network, mask, domain, split)
    gen = torch.Generator().manual_seed(seed)
    falsifier = _Falsifier(network, prop, input_box, attack_samples, gen)
    if split == "relu":
        if domain not in RELU_DOMAINS:
            raise ValueError(f"check: split='relu' needs domain='deeppoly' or 'deeppoly-native' (its bounds carry "
                             f"the split constraints), got {domain!r}")
        if domain == "deeppoly-native":  # the kernel for its plain calls; the split-constrained ones run the torch code
            domain_options = {**domain_options, "native": True}
        verdict, cex, cex_out, stats = check_relu(network, input_box, prop, falsifier, max_leaves=max_leaves,
                                                  max_frontier=max_frontier, timeout=timeout, batch_size=batch_size,
                                                  t0=t0, frontier_bytes=frontier_bytes, dtype=dtype, **domain_options)
        stats["split"] = "relu"
        stats["seconds"] = time.perf_counter() - t0
        whole = Box(input_box.lower.unsqueeze(0), input_box.upper.unsqueeze(0), _check=False)
        return CheckResult(verdict, cex, cex_out, whole, [verdict], stats)
    relu_only = [name for name in ("hidden_bounds", "refine_hidden", "refine_per_bound", "refine_slack", "refine_after",
                                   "refine_leaves", "refine_workers")
                 if domain_options.pop(name, None) is not None]
    if relu_only:
        raise ValueError(f"check: {', '.join(relu_only)} applies to ReLU splitting only (split='relu', or 'auto' where "
                         f"it picks ReLU splitting); this search splits inputs (split={split!r})")
    batch_size = relu_batch_size(network.with_spec(prop.C)) if batch_size is None else batch_size
    dom = get_domain(domain, sound=True, dtype=dtype, **domain_options)
    H = sum(hidden_widths(network))
    inherit = inherit_bounds and isinstance(dom, DeepPoly) and H > 0
    if max_frontier is None:  # lower and upper in float64, with `inherit` the parents' hidden bounds in float32
        max_frontier = max(2, frontier_bytes // (16 * network.input_dim + (8 * H if inherit else 0)))
    spec = network.with_spec(prop.C)  # bound the property's rows directly (tighter than y, then C y)
    d = prop.d

    def objective(lower, upper):  # "sb": the worst polytope's best separating row, > 0 is proved
        r = lower - d
        J = len(prop.A)
        per = torch.full((r.shape[0], J), -math.inf, dtype=r.dtype)
        per = per.scatter_reduce(1, prop.groups.expand(r.shape), r, reduce="amax")
        return per.min(dim=1).values

    open_lo, open_hi = input_box.lower.unsqueeze(0), input_box.upper.unsqueeze(0)
    open_k = None  # with `inherit`, after the root: the open leaves' parents' hidden bounds ((N, H), (N, H))
    done_lo, done_hi, done_v = [], [], []
    stats = {"rounds": 0, "domain_calls": 0, "domain_boxes": 0, "attack_points": 0, "splits": 0, "split": split}
    verdict, cex, cex_out = None, None, None

    while open_lo.shape[0]:
        if timeout is not None and time.perf_counter() - t0 > timeout:
            stats["stopped"] = "timeout"
            break
        stats["rounds"] += 1
        lo, hi = open_lo[:batch_size], open_hi[:batch_size]
        rest_lo, rest_hi = open_lo[batch_size:], open_hi[batch_size:]
        known = None
        if open_k is not None:
            known = [None if l is None else (l, u) for l, u in zip(per_layer(open_k[0][:batch_size], spec),
                                                                  per_layer(open_k[1][:batch_size], spec))]
            open_k = (open_k[0][batch_size:], open_k[1][batch_size:])
        res = dom.run(spec, Box(lo, hi, _check=False), **({"known": known} if inherit else {}))
        stats["domain_calls"] += 1
        stats["domain_boxes"] += lo.shape[0]
        proved = prop.proved_by(res.output.lower)
        lin = res.extra.get("linear") if combine_rows and prop.multi_row else None
        if lin is not None and not bool(proved.all()):
            idx = torch.nonzero(~proved).squeeze(1)
            ex = prop.excluded(res.output.lower[idx]) | prop.excluded_by_combination(
                lin.lower_A[idx], lin.lower_b[idx], res.input.lower[idx], res.input.upper[idx])
            more = ex.all(dim=1)
            stats["proved_by_combination"] = stats.get("proved_by_combination", 0) + int(more.sum())
            proved = proved.clone()
            proved[idx] = more
        done_lo.append(lo[proved])
        done_hi.append(hi[proved])
        done_v += ["holds"] * int(proved.sum())
        todo = ~proved
        lo_t, hi_t = lo[todo], hi[todo]
        if lo_t.shape[0]:
            found = falsifier.search(lo_t, hi_t)
            if found is None and falsifier.targeted_due(stats["domain_boxes"]):
                hit = falsifier.targeted()  # over the whole input box: the open leaf holding it is found below
                found = None if hit is None else (hit[0], hit[1], None)
            stats["attack_points"] = falsifier.points
            if found is not None:
                cex, cex_out, leaf = found
                all_lo, all_hi = torch.cat([lo_t, rest_lo]), torch.cat([hi_t, rest_hi])
                if leaf is None:  # a counterexample lies in no proved leaf: in an open one, or one closed unknown
                    inside = torch.nonzero(Box(all_lo, all_hi, _check=False).contains(cex)).flatten()
                    leaf = int(inside[0]) if inside.numel() else None
                if leaf is None:
                    closed = Box(torch.cat(done_lo), torch.cat(done_hi), _check=False).contains(cex)
                    j = next(i for i in torch.nonzero(closed).flatten().tolist() if done_v[i] == "unknown")
                    done_v[j] = "violated"
                    done_lo.append(all_lo)
                    done_hi.append(all_hi)
                    done_v += ["unknown"] * all_lo.shape[0]
                else:
                    keep = torch.ones(all_lo.shape[0], dtype=torch.bool)
                    keep[leaf] = False
                    done_lo += [all_lo[leaf : leaf + 1], all_lo[keep]]
                    done_hi += [all_hi[leaf : leaf + 1], all_hi[keep]]
                    done_v += ["violated"] + ["unknown"] * int(keep.sum())
                open_lo, open_hi = rest_lo[:0], rest_hi[:0]
                verdict = "violated"
                break
            # split as many as the leaf budget allows (each split adds one leaf)
            total = sum(t.shape[0] for t in done_lo) + rest_lo.shape[0] + lo_t.shape[0]
            can = bool(mask.any())
            room = max(0, min(lo_t.shape[0], max_leaves - total)) if can else 0
            by_frontier = max(0, (max_frontier - rest_lo.shape[0]) // 2)  # each split leaf opens two
            if room < lo_t.shape[0]:
                stats["stopped"] = "max_leaves" if can else "nothing to split"
            if by_frontier < room:
                room = by_frontier
                stats["stopped"] = "max_frontier"
            if room < lo_t.shape[0]:
                done_lo.append(lo_t[room:])
                done_hi.append(hi_t[room:])
                done_v += ["unknown"] * (lo_t.shape[0] - room)
            if room:
                sub = torch.nonzero(todo).flatten()[:room]
                r_sub = _subresult(res, sub)
                dims = _choose_dims(split, spec, lo_t[:room], hi_t[:room], mask, r_sub, objective)
                kid_lo, kid_hi = _halve(lo_t[:room], hi_t[:room], dims)
                stats["splits"] += room
                rest_lo, rest_hi = torch.cat([rest_lo, kid_lo]), torch.cat([rest_hi, kid_hi])
                if inherit:  # both children (left halves first, as _halve) start from this leaf's bounds
                    flat = Box(*flat_hidden(r_sub.layer_bounds, spec), _check=False).to(torch.float32)  # outward, half the memory
                    k_lo, k_hi = flat.lower, flat.upper
                    if open_k is None:
                        open_k = (k_lo[:0], k_hi[:0])
                    open_k = (torch.cat([open_k[0], k_lo, k_lo]), torch.cat([open_k[1], k_hi, k_hi]))
        open_lo, open_hi = rest_lo, rest_hi
        stats["max_open"] = max(stats.get("max_open", 1), open_lo.shape[0])
    if open_lo.shape[0]:  # stopped by the timeout
        done_lo.append(open_lo)
        done_hi.append(open_hi)
        done_v += ["unknown"] * open_lo.shape[0]
    if verdict is None:
        verdict = "holds" if all(v == "holds" for v in done_v) else "unknown"
    leaves = Box(torch.cat(done_lo), torch.cat(done_hi), _check=False)
    stats["leaves"] = len(done_v)
    stats["seconds"] = time.perf_counter() - t0
    return CheckResult(verdict, cex, cex_out, leaves, done_v, stats)


class _Sub:
    def __init__(self, layer_bounds):
        self.layer_bounds = layer_bounds


def _subresult(res, idx):
    return _Sub([(l[idx], u[idx]) for l, u in res.layer_bounds])


# ---------------------------------------------------------------------------- the ratio test
def split_by_ratio(network: Network, input_box: Box, target: Box, domain: str = "zonotope", *,
                   tau1: float = 0.7, tau2: float = 0.01, min_volume_ratio: float = 0.05, max_depth: int = 10,
                   split: str = "smear", split_dims: Sequence[int] | None = None, denominator: str = "reached",
                   **domain_options) -> RatioResult:
    """STAR's refinement: partition `input_box` into leaves labelled by the ratio test on the
    sound output bound R of each leaf against the target T:
      "reach"     if V(R ∩ T) / V(R) >= tau1  (T.inclusion_ratio(R)); with denominator="goal",
                  V(R ∩ T) / V(T) >= tau1 instead (R.inclusion_ratio(T), as STAR's App. D writes it),
      "no_reach"  if V(R ∩ T) / V(T) <= tau2  (R.inclusion_ratio(T)), tested second,
      otherwise split at the midpoint, unless the leaf is at `max_depth` or halving it would
      take its volume below `min_volume_ratio` of the input box's: then "unknown".
    Volumes of input leaves are measured over `split_dims` only (default: the dimensions of
    positive width), so zero-width parts of the input do not make every volume 0. The ratios
    are heuristic labels, not proofs (a leaf labelled "no_reach" may still reach T a little)."""
    t0 = time.perf_counter()
    input_box = _single_box(input_box, "split_by_ratio: input_box", network.input_dim)
    target = _single_box(target, "split_by_ratio: target", network.output_dim)
    if not (math.isfinite(tau1) and math.isfinite(tau2)):  # tau1 > 1 or tau2 < 0 disables a label
        raise ValueError(f"split_by_ratio: tau1 and tau2 must be finite numbers, got {tau1} and {tau2}")
    if split not in SPLITS:
        raise ValueError(f"split_by_ratio: unknown split heuristic {split!r}; choose one of {', '.join(SPLITS)}")
    if denominator not in RATIO_DENOMINATORS:
        raise ValueError(f"split_by_ratio: unknown denominator {denominator!r}; choose one of "
                         f"{', '.join(RATIO_DENOMINATORS)}")
    dom = get_domain(domain, sound=True, dtype=torch.float64, **domain_options)
    mask = _split_mask(input_box, split_dims)
    vol_dims = mask if split_dims is not None else input_box.width > 0
    log_w0 = torch.log(input_box.width[vol_dims]).sum()
    log_min = math.log(min_volume_ratio) if min_volume_ratio > 0 else -math.inf
    t_w = target.width.clamp(min=1e-300)

    def objective(lower, upper):  # "sb": smaller output boxes (relative to the target) are better
        return -((upper - lower) / t_w).sum(dim=1)

    open_lo, open_hi = input_box.lower.unsqueeze(0), input_box.upper.unsqueeze(0)
    depth = torch.zeros(1, dtype=torch.long)
    out_lo, out_hi, out_v, leaf_lo, leaf_hi = [], [], [], [], []
    stats = {"rounds": 0, "domain_calls": 0, "domain_boxes": 0}
    while open_lo.shape[0]:
        stats["rounds"] += 1
        res = dom.run(network, Box(open_lo, open_hi, _check=False))
        stats["domain_calls"] += 1
        stats["domain_boxes"] += open_lo.shape[0]
        R = res.output
        T = Box(target.lower.expand_as(R.lower), target.upper.expand_as(R.upper), _check=False)
        in_target = R.inclusion_ratio(T)  # V(R ∩ T) / V(T)
        reach = (T.inclusion_ratio(R) if denominator == "reached" else in_target) >= tau1
        no_reach = ~reach & (in_target <= tau2)
        log_vol = torch.log(open_hi - open_lo)[:, vol_dims].sum(dim=1) - log_w0
        can = mask.any() & (depth < max_depth) & (log_vol - math.log(2) >= log_min - 1e-12)
        split_me = ~reach & ~no_reach & can
        final = ~split_me
        verdict = [("reach" if r else "no_reach" if n else "unknown") for r, n in zip(reach[final].tolist(), no_reach[final].tolist())]
        leaf_lo.append(open_lo[final])
        leaf_hi.append(open_hi[final])
        out_lo.append(R.lower[final])
        out_hi.append(R.upper[final])
        out_v += verdict
        if not split_me.any():
            break
        lo, hi = open_lo[split_me], open_hi[split_me]
        dims = _choose_dims(split, network, lo, hi, mask, _subresult(res, torch.nonzero(split_me).flatten()), objective)
        open_lo, open_hi = _halve(lo, hi, dims)
        depth = (depth[split_me] + 1).repeat(2)
    stats["leaves"] = len(out_v)
    stats["seconds"] = time.perf_counter() - t0
    return RatioResult(
        Box(torch.cat(leaf_lo), torch.cat(leaf_hi), _check=False), out_v,
        Box(torch.cat(out_lo), torch.cat(out_hi), _check=False), stats,
    )
