"""Hidden-layer bounds by a search per neuron: what `check(..., split="relu", refine_hidden=m)` runs.

DeepPoly and `tighten_hidden` bound a neuron of a deep layer through one relaxation of every
unstable ReLU before it; on mnist_fc's 784-input networks those bounds are several times wider
than the values inputs are seen to reach, and the ReLU search splits on neurons whose sign never
changes. Here each neuron of hidden layers 1..m (the second ReLU layer on) that the bounds call
unstable gets each of its two bounds tried at a value close to what inputs reach: its *attacked
range* (`attacked_ranges`: sampled inputs and signed-gradient steps from the box centre and random
starts, so values some input reaches, inside the true range) widened by `slack` times its width,
or 0 where the attacks never see the neuron take that sign (a proof then makes it stable). A try is
a ReLU search (`prove`: check_relu on the network cut after the neuron, the other side of the
threshold unsafe, the earlier layers' refined bounds given, `per_bound` seconds); a proved bound
replaces the old one, an unproved one leaves it. The side the attacks see the neuron on is tried
first, and a proof that makes the neuron stable ends its tries: an inactive ReLU is 0 and an active
one the identity whatever the other bound, which no later relaxation reads (mnist_fc at 2eae55a:
17% fewer tries, 10% less time). The attacks only choose the thresholds, so the bounds are sound
whatever they find. Then the later layers' bounds are tightened again over the
refined ones (`tighten_hidden`).

This is the per-neuron, MILP-grade intermediate bound that alpha-beta-CROWN's mnist_fc
configuration computes with a MILP per neuron, done with this package's own sound search.
Measured (docs/verify.md, "On 256x4 the same refinement of hidden layer 1 decides undecided
instances"): hidden layer 1 of mnist_fc 256x4 gets 60-90% of its unstable neurons' bounds proved
at 0.2-0.5 s each.
"""

from __future__ import annotations

import multiprocessing
import pickle
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Callable

import torch

from .box import Box
from .domains.deeppoly import DeepPoly
from .network import Affine, Network
from .property import LinearProperty
from .relu_bab import tighten_hidden

__all__ = ["attacked_ranges", "bound_property", "cut_after", "refine_hidden_bounds", "worker_pool"]

# prove(network cut after one neuron, unsafe property, hidden_bounds of the cut, seconds) -> proved
Prover = Callable[[Network, LinearProperty, list, float], bool]


def cut_after(net: Network, k: int, rows=slice(None)) -> Network:
    """The network whose outputs are layer k's pre-activations (those of `rows`)."""
    layer = net.layers[k]
    return Network(net.layers[:k] + [Affine(layer.W[rows], layer.b[rows], False)])


def attacked_ranges(net: Network, box: Box, k: int, points: int = 20_000, starts: int = 4, steps: int = 60,
                    gen: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(lower, upper), each (n_k,): the least and greatest pre-activation of each of layer k's
    neurons found at `points` sampled inputs of the box (a one-dimensional Box; half uniform,
    half vertices) and by `steps` projected signed-gradient steps per neuron and direction from
    the box centre and `starts` - 1 random starts, all neurons at once. Values that inputs of the
    box reach (in float64), so inside every sound bound."""
    gen = torch.Generator().manual_seed(0) if gen is None else gen
    lo_b, hi_b = box.lower.double().reshape(-1), box.upper.double().reshape(-1)
    half = points // 2
    x = torch.cat([lo_b + torch.rand(half, lo_b.numel(), generator=gen, dtype=torch.float64) * (hi_b - lo_b),
                   torch.where(torch.rand(points - half, lo_b.numel(), generator=gen) < 0.5, lo_b, hi_b)])
    pre = cut_after(net, k).to_torch(torch.float64).requires_grad_(False)
    with torch.no_grad():
        z = pre(x)
    low, high = z.min(0).values, z.max(0).values
    n = z.shape[1]
    for sign in (1.0, -1.0):
        for s in range(starts):
            x0 = ((lo_b + hi_b) / 2).expand(n, -1).clone() if s == 0 else \
                lo_b + torch.rand(n, lo_b.numel(), generator=gen, dtype=torch.float64) * (hi_b - lo_b)
            step = (hi_b - lo_b) / 4
            for _ in range(steps):
                x0.requires_grad_(True)
                zz = pre(x0).diagonal()  # neuron j at its own point j
                (grad,) = torch.autograd.grad((sign * zz).sum(), x0)
                with torch.no_grad():
                    x0 = torch.minimum(torch.maximum(x0 + step * grad.sign(), lo_b), hi_b)
                    step = step * 0.93
                    zz = pre(x0).diagonal()
                    low, high = torch.minimum(low, zz), torch.maximum(high, zz)
    return low, high


def bound_property(side: str, threshold: float) -> LinearProperty:
    """The unsafe side of "z <= threshold" (side "upper") or "z >= threshold" (side "lower"),
    for a network of one output z: proving it proves that bound."""
    sign = -1.0 if side == "upper" else 1.0
    return LinearProperty([(torch.tensor([[sign]], dtype=torch.float64),
                            torch.tensor([sign * threshold], dtype=torch.float64))])


def _threshold(side: str, a_lo: float, a_hi: float, slack: float) -> float:
    """The bound to try: the attacked end widened by `slack` of the attacked width, clipped at 0
    where the attacks never see the neuron on the other side of 0."""
    width = a_hi - a_lo
    if side == "upper":
        thr = a_hi + slack * width
        return min(thr, 0.0) if a_hi <= 0 else thr
    thr = a_lo - slack * width
    return max(thr, 0.0) if a_lo >= 0 else thr


def _stabilises(side: str, thr: float) -> bool:
    return (side == "upper" and thr <= 0) or (side == "lower" and thr >= 0)


def _neuron_tries(prove: Prover, cut: Network, sides, earlier, per_bound: float, wall_deadline: float | None):
    """One neuron's tries, `sides` ((side, threshold) pairs) in order, each within `per_bound`
    seconds and before `wall_deadline` (time.time() seconds, which every process reads alike):
    ([(side, threshold, proved)], "deadline" or None). A proof that makes the neuron stable ends
    them. Module level, so that a worker process can run it (`workers`)."""
    out = []
    for side, thr in sides:
        left = per_bound if wall_deadline is None else min(per_bound, wall_deadline - time.time())
        if left <= 0:
            return out, "deadline"
        proved = bool(prove(cut, bound_property(side, thr), earlier, left))
        out.append((side, thr, proved))
        if proved and _stabilises(side, thr):
            break  # stable now: its ReLU is 0 or the identity, its other bound is never used
    return out, None


def _start_worker(threads: int) -> None:
    torch.set_num_threads(threads)


_POOL: dict = {"workers": 0, "pool": None}


def worker_pool(workers: int) -> ProcessPoolExecutor:
    """The processes `refine_hidden_bounds(workers=)` sends its neurons to: `workers` of them,
    started once ("spawn": nothing of this process's state is forked) and kept for the next
    call, one torch thread each. Calling it early starts them while other work goes on."""
    if _POOL["pool"] is None or _POOL["workers"] != workers:
        if _POOL["pool"] is not None:
            _POOL["pool"].shutdown(wait=False, cancel_futures=True)
        _POOL["pool"] = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                            initializer=_start_worker, initargs=(1,))
        _POOL["workers"] = workers
        for _ in range(workers):  # each worker imports torch and this package now, not at the first neuron
            _POOL["pool"].submit(time.sleep, 0)
    return _POOL["pool"]


def _tries_everywhere(prove: Prover, tasks, earlier, per_bound: float, wall_deadline, workers: int):
    """`_neuron_tries` for each (cut, sides) of `tasks`, in this process or spread over `workers`
    processes; the results in the order of `tasks`."""
    if workers <= 1:
        results = []
        for cut, sides in tasks:
            results.append(_neuron_tries(prove, cut, sides, earlier, per_bound, wall_deadline))
            if results[-1][1]:
                break  # past the deadline: the later neurons would stop at once too
        return results
    pool = worker_pool(workers)
    futures = [pool.submit(_neuron_tries, prove, cut, sides, earlier, per_bound, wall_deadline)
               for cut, sides in tasks]
    try:
        return [f.result() for f in futures]
    except BaseException as e:  # verify's hard alarm, a broken worker: nothing queued is left to run
        for f in futures:
            f.cancel()
        if isinstance(e, BrokenProcessPool):
            _POOL["pool"] = None
        raise


def refine_hidden_bounds(net: Network, spec: Network, input_box: Box, known: list, layers, prove: Prover, *,
                         per_bound: float = 1.0, slack: float = 0.1, deadline: float | None = None,
                         dom: DeepPoly | None = None, iters: int = 20, gen: torch.Generator | None = None,
                         attack: dict | None = None, workers: int = 1) -> tuple[list, list[dict]]:
    """Per hidden ReLU layer i in `layers` (indices into the ReLU layers, each >= 1, in order):
    every neuron the current bounds call unstable gets each bound tried (module docstring) by
    `prove` within `per_bound` seconds, earlier layers' refined bounds given; then the later
    layers are tightened again over the refined ones. `net`: the network; `spec`: it with the
    property's rows (`Network.with_spec`), whose layers' bounds `known` holds (DeepPoly's
    `given`: per layer (1, n_k) or None, bounds that hold on the whole one-dimensional
    `input_box`, as `tighten_hidden` returns). Stops trying at `deadline` (perf_counter seconds):
    the bounds stay sound, only fewer are refined. `workers` > 1: a layer's neurons are tried
    in that many processes at once (worker_pool; `prove` must pickle, as
    reach.relu_bab.NeuronProver does); with a budget in subdomains the bounds are the same as
    with one. Returns the refined `known` (new tensors; never looser) and one dict per layer:
    candidates, tried, proved, seconds, unstable before and after."""
    if workers < 1:
        raise ValueError(f"refine_hidden_bounds: workers must be >= 1, got {workers}")
    if workers > 1:
        try:
            pickle.dumps(prove)
        except Exception as e:
            raise ValueError(f"refine_hidden_bounds: workers={workers} sends the prover to other processes, and "
                             f"{prove!r} does not pickle ({e}); use a module-level class such as "
                             f"reach.relu_bab.NeuronProver") from None
    relu = [k for k, layer in enumerate(spec.layers) if layer.relu]
    dom = DeepPoly(sound=True) if dom is None else dom
    gen = torch.Generator().manual_seed(0) if gen is None else gen
    one = Box(input_box.lower.reshape(1, -1), input_box.upper.reshape(1, -1), _check=False)
    given = [None if b is None else (b[0].clone(), b[1].clone()) for b in known]
    wall_deadline = None if deadline is None else time.time() + (deadline - time.perf_counter())
    out = []
    for i in layers:
        k = relu[i]
        t = time.perf_counter()
        row = {"hidden_layer": i, "candidates": 0, "tried": 0, "proved": 0, "stabilised": 0, "stopped": None}
        lo, hi = given[k][0][0], given[k][1][0]
        row["unstable_before"] = int(((lo < 0) & (hi > 0)).sum())
        a_lo, a_hi = attacked_ranges(net, input_box, k, gen=gen, **(attack or {}))
        row["attack_s"] = round(time.perf_counter() - t, 3)
        earlier = [given[m] for m in relu if m < k]
        neurons, tasks = [], []
        for j in torch.nonzero((lo < 0) & (hi > 0)).squeeze(1).tolist():
            row["candidates"] += 1
            sides = []
            # the side the attacks see the neuron on first: a proof there may make it stable
            for side in ("lower", "upper") if float(a_lo[j]) >= 0 else ("upper", "lower"):
                thr = _threshold(side, float(a_lo[j]), float(a_hi[j]), slack)
                if (side == "upper" and thr >= float(hi[j])) or (side == "lower" and thr <= float(lo[j])):
                    continue  # no tighter than what is known
                sides.append((side, thr))
            if sides:
                neurons.append(j)
                tasks.append((cut_after(net, k, slice(j, j + 1)), sides))
        for j, (tries, stopped) in zip(neurons, _tries_everywhere(prove, tasks, earlier, per_bound, wall_deadline,
                                                                  workers)):
            for side, thr, proved in tries:
                row["tried"] += 1
                if proved:
                    row["proved"] += 1
                    if side == "upper":
                        hi[j] = thr
                    else:
                        lo[j] = thr
                    row["stabilised"] += _stabilises(side, thr)
            if stopped:
                row["stopped"] = stopped
        # the later layers over the refined bounds (sound for any of them: tighten_hidden intersects);
        # with nothing proved the bounds are the ones `known` was tightened from: nothing to redo
        if row["proved"]:
            later = tighten_hidden(dom, spec, input_box, dom.run(spec, one, given=given).layer_bounds, iters,
                                   deadline=deadline)
            for m in relu:
                if m > k:
                    given[m] = (torch.maximum(given[m][0], later[m][0]), torch.minimum(given[m][1], later[m][1]))
        row["unstable_after"] = [int(((given[m][0] < 0) & (given[m][1] > 0)).sum()) for m in relu]
        row["seconds"] = round(time.perf_counter() - t, 3)
        out.append(row)
        if row["stopped"]:
            break
    return given, out
