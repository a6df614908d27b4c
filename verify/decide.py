"""Deciding a VNN-LIB property of an ONNX network (one VNN-COMP instance).

    model = load_model("cartpole.onnx.gz")                 # reach.Network + onnxruntime session
    d = decide(model, read_vnnlib("case_0.vnnlib"), timeout=30)
    d = decide_vnnlib("m.onnx", "p.vnnlib", timeout=30)    # loading included, the limit hard
    d.verdict, d.result_text()                             # sat / unsat / timeout / unknown

What the verdicts guarantee:
- "unsat": every input box of the property is proved, for every unsafe polytope, by
  `reach.check` with a sound domain.
- "sat": with a counterexample that onnxruntime, running the original ONNX file with the input
  rounded to float32 inside the box, maps into an unsafe polytope. A counterexample that does
  not re-check is counted (`info["unconfirmed"]`) and never reported.
- "timeout": the instance's time ran out; "unknown": the search ended undecided before that.
Bad input (files that do not exist, do not parse or do not fit together) raises one of
`BAD_INPUT`, never a verdict; anything else that is raised is a bug.

Time limits are hard where this runs in the main thread: `within(seconds, fn)` raises an alarm
(SIGALRM) into whatever is running, loading included. `decide_vnnlib(..., timeout=T)` and
`verify batch` arm it HARD_GRACE_S after T, so that the search's own clock, which stops it at T
with its statistics (how many subdomains, bounds refined, ...), normally ends it first; the alarm
then only catches a call that overruns. They return within about T + 0.6 s, and an answer given
after T is a timeout. Elsewhere only `decide`'s own clock checks (between searches) and
`reach.check`'s (between rounds and inside long ones) apply.
"""

from __future__ import annotations

import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

import reach
from reach import Box, Network, NetworkFormatError
from reach.bab import CHECK_SPLITS, RELU_DOMAINS, effective_split
from reach.files import read_maybe_gzipped
from reach.onnx import load_onnx
from reach.vnnlib import VnnlibError, VnnlibSpec, read_vnnlib

__all__ = ["InstanceError", "BAD_INPUT", "Options", "Model", "Decision", "Deadline", "within", "torch_threads",
           "load_model", "decide", "decide_vnnlib", "late_is_timeout", "recheck_counterexample", "VERDICTS",
           "HARD_GRACE_S"]

VERDICTS = ("sat", "unsat", "timeout", "unknown")


class InstanceError(Exception):
    """A model and property that cannot be decided as given (they do not fit together, or
    onnxruntime cannot load the model): bad input, with the file named."""


BAD_INPUT = (InstanceError, NetworkFormatError, VnnlibError, OSError)


HARD_GRACE_S = 0.5  # the hard alarm's delay after the limit: the search's own deadline comes first
REFINE_LEAVES_CAP_S = 10.0  # with Options.refine_leaves: each bound's search's time cap, a guard only


@dataclass(frozen=True)
class Options:
    """How `decide` searches (docs/verify.md, "ONNX and VNN-LIB")."""

    domain: str = "deeppoly-native"  # DeepPoly in reach's C++ kernel (the torch code where it cannot be built)
    split: str = "auto"  # reach.bab.CHECK_SPLITS: an input heuristic, "relu" or "auto"
    max_leaves: int = 1_000_000  # leaves (input splitting) or subdomains (relu) per input box
    attack_share: float = 0.2  # share of each box's time for the falsification-minded second run (input splitting)
    # ReLU splitting: hidden layer 1 (the second ReLU layer) gets bounds by a search per neuron
    # (reach.neuron_bounds); mnist_fc 67 -> 72 of 90 (docs/verify.md, "Hidden layer 1 refined per neuron")
    refine_hidden: int = 1
    refine_after: float = 0.0  # ... once the search is still open this many seconds after it started
    # ... each bound's search stops at this many subdomains, a budget the load does not move (0: at 1 s
    # of wall time instead; 256x4 at 7497f25: 26 of 30 against 25, "A budget per bound in subdomains")
    refine_leaves: int = 1000
    frontier_mb: int = 256  # memory for the open leaves or subdomains of one search (reach.check's frontier_bytes)
    workers: int = 1  # processes for refine_hidden's per-neuron bounds (2: both cores of a 2-core machine)

    def __post_init__(self):
        if self.domain not in reach.DOMAINS:
            raise ValueError(reach.DOMAINS.unknown(self.domain))
        if self.split not in CHECK_SPLITS:
            raise ValueError(f"unknown split {self.split!r}; choose one of {', '.join(CHECK_SPLITS)}")
        if self.split == "relu" and self.domain not in RELU_DOMAINS:
            raise ValueError(f"--split relu needs --domain deeppoly or deeppoly-native (their bounds carry the split "
                             f"constraints), got {self.domain}")
        if not 0.0 <= self.attack_share <= 1.0 or self.max_leaves < 1:
            raise ValueError(f"attack_share must be in [0, 1] and max_leaves >= 1, got {self.attack_share} and "
                             f"{self.max_leaves}")
        if self.frontier_mb < 1 or self.workers < 1:
            raise ValueError(f"frontier_mb (megabytes) and workers must be >= 1, got {self.frontier_mb} and "
                             f"{self.workers}")
        if self.refine_hidden < 0 or self.refine_after < 0 or self.refine_leaves < 0:
            raise ValueError(f"refine_hidden, refine_after and refine_leaves must be >= 0, got "
                             f"{self.refine_hidden}, {self.refine_after} and {self.refine_leaves}")


@dataclass
class Model:
    """One ONNX file read twice: as a `reach.Network` for the bounds and as an onnxruntime
    session, the independent judge of every counterexample."""

    path: Path
    net: Network
    session: object  # onnxruntime.InferenceSession
    input_shape: list[int]  # the ONNX input's shape, symbolic dimensions as 1


@dataclass
class Decision:
    verdict: str  # one of VERDICTS
    x: np.ndarray | None = None  # (n_in,) float32: the counterexample of a "sat"
    y: np.ndarray | None = None  # (n_out,) onnxruntime's output at x
    info: dict = field(default_factory=dict)  # search statistics, for --verbose and the benchmarks

    def result_text(self) -> str:
        """The VNN-COMP result file: the verdict on the first line; for "sat" then the
        counterexample, `((X_0 v)\\n (X_1 v) ... (Y_0 v) ...)`, the format the VNN-COMP 2022
        scripts read back and re-run with onnxruntime."""
        if self.verdict != "sat":
            return self.verdict + "\n"
        lines = [f"(X_{i} {float(v)!r})" for i, v in enumerate(self.x)]
        lines += [f"(Y_{i} {float(v)!r})" for i, v in enumerate(self.y)]
        return "sat\n(" + "\n ".join(lines) + ")\n"


# ---------------------------------------------------------------------------------------- time
class Deadline(BaseException):
    """The time limit of `within` was reached. A BaseException, so that no `except Exception`
    on the way swallows it."""


class _Alarm:
    def __init__(self, seconds: float | None):
        self.seconds, self.armed, self.before = seconds, False, None

    def _fire(self, signum, frame):
        if self.armed:
            raise Deadline()

    def arm(self) -> None:
        if self.seconds is None or threading.current_thread() is not threading.main_thread():
            return
        self.before = signal.signal(signal.SIGALRM, self._fire)
        self.armed = True
        # and again every 0.1 s: an exception raised where Python ignores it (a gc callback, a
        # __del__) is lost, the next one is not
        signal.setitimer(signal.ITIMER_REAL, self.seconds, 0.1)

    def disarm(self) -> None:
        if self.before is None:
            return
        self.armed = False  # first: from here on a pending signal raises nothing
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, self.before)
        self.before = None


def within(seconds: float | None, fn, *args, **kwargs):
    """fn(*args, **kwargs), stopped by `Deadline` after `seconds` of wall time (main thread;
    elsewhere, or with None, fn runs unlimited). Leaves no alarm behind, whichever way it ends."""
    alarm = _Alarm(seconds)
    try:
        alarm.arm()
        try:
            return fn(*args, **kwargs)
        finally:
            alarm.disarm()
    except Deadline:
        while True:  # a repeat may fire before disarm's first line; once that line ran, none does
            try:
                alarm.disarm()
                break
            except Deadline:
                continue
        raise


class torch_threads:
    """`with torch_threads(n):` torch's intra-op threads set to n (None: left as they are), and
    set back after. The searches run many small batched products, where a second thread mostly
    waits for the first: on 2 shared cores one thread was 6-33 times faster on rl_benchmarks'
    slowest instances (docs/verify.md, "Threads")."""

    def __init__(self, n: int | None):
        self.n, self.before = n, None

    def __enter__(self):
        if self.n is not None:
            self.before = torch.get_num_threads()
            torch.set_num_threads(self.n)
        return self

    def __exit__(self, *exc):
        if self.before is not None:
            torch.set_num_threads(self.before)
        return False


# ---------------------------------------------------------------------------------------- loading
def _ort_session(data: bytes):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    return ort.InferenceSession(data, sess_options=opts, providers=["CPUExecutionProvider"])


def load_model(path) -> Model:
    """Read an ONNX file (`.onnx` or `.onnx.gz`) as a Model. Bad input raises `BAD_INPUT`."""
    path = Path(path)
    net = load_onnx(path)
    try:
        session = _ort_session(read_maybe_gzipped(path))
    except ImportError:
        raise
    except Exception as e:  # onnxruntime's own error types (InvalidGraph, Fail, ...): the file, not a bug here
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise InstanceError(f"{path}: onnxruntime cannot load the model, so no counterexample could be "
                            f"checked ({first[:200]})") from None
    return Model(path, net, session, list(net.meta.get("input_shape") or [1, net.input_dim]))


# ---------------------------------------------------------------------------------------- re-check
def _float32_inside(x: np.ndarray, box: Box) -> np.ndarray:
    """x rounded to float32 and nudged to stay within the box's float32-representable interior."""
    lo, hi = box.lower.numpy(), box.upper.numpy()
    x32 = np.clip(x, lo, hi).astype(np.float32)
    up = np.nextafter(x32, np.float32(np.inf))
    down = np.nextafter(x32, np.float32(-np.inf))
    x32 = np.where(x32.astype(np.float64) < lo, up, x32)
    x32 = np.where(x32.astype(np.float64) > hi, down, x32)
    return x32


def _unsafe(y: np.ndarray, polys) -> bool:
    y = y.astype(np.float64)
    return any(bool(np.all(A.numpy() @ y <= b.numpy())) for A, b in polys)


def recheck_counterexample(session, shape, x, box: Box, polys):
    """(x32, y) when onnxruntime confirms that x (moved into the box in float32) is unsafe, else None."""
    x32 = _float32_inside(np.asarray(x, dtype=np.float64).reshape(-1), box)
    if not bool(box.contains(torch.from_numpy(x32.astype(np.float64)))):
        return None
    name = session.get_inputs()[0].name
    y = np.asarray(session.run(None, {name: x32.reshape(shape)})[0], dtype=np.float64).reshape(-1)
    return (x32, y) if _unsafe(y, polys) else None


# ---------------------------------------------------------------------------------------- deciding
def decide(model: Model, spec: VnnlibSpec, timeout: float | None = None, options: Options | None = None, *,
           t0: float | None = None, prop_path=None) -> Decision:
    """Decide `spec` (read from `prop_path`, which errors name) on `model` within `timeout`
    seconds counted from `t0` (default: now).

    Per input box, up to two `reach.check` runs: `options.domain` with `options.split` (input
    splitting, "relu" for ReLU splitting, "auto": input splitting up to
    reach.bab.AUTO_INPUT_DIMS inputs, ReLU splitting above) for (1 - attack_share) of the box's
    share of the time, then, if undecided, a falsification-minded run (interval bounds,
    longest-edge splits, 1024 attack samples per leaf: cheap boxes, so many small leaves for
    the falsifier) for the rest. Either may prove or refute; a refutation counts only after
    onnxruntime confirms it. (Measured on ACAS Xu 1_9 / property 7: the first run alone times
    out, the second finds the counterexample in 10-20 s.) A box the first run searches by ReLU
    splitting gets that run alone, for all of its share: the ReLU search attacks in every round
    itself (samples, gradient steps, its bounds' minimisers, a targeted attack), and in 2026's
    mnist_fc runs (318 decisions stored in benchmarks/results) the second run never decided an
    instance, while it took a fifth of the time from proofs that stopped short. The time is
    checked between runs, and by `reach.check` between its rounds; `within` makes it hard."""
    t0 = time.perf_counter() if t0 is None else t0
    options = Options() if options is None else options
    deadline = t0 + timeout if timeout else None
    net = model.net
    if spec.n_inputs != net.input_dim or spec.n_outputs != net.output_dim:
        raise InstanceError(f"{prop_path or 'the property'}: declares {spec.n_inputs} inputs and {spec.n_outputs} outputs but "
                            f"{model.path} has {net.input_dim} inputs and {net.output_dim} outputs")
    info = {"cases": len(spec.cases), "holds": 0, "leaves": 0, "domain_boxes": 0, "unconfirmed": 0,
            "load_s": round(time.perf_counter() - t0, 3), "decided_by": []}
    undecided = False
    for k, (box, polys) in enumerate(spec.cases):
        target = reach.LinearProperty(polys)
        runs = [(options.domain, options.split, 1.0 - options.attack_share, 64), ("interval", "longest", 1.0, 1024)]
        if options.attack_share <= 0 or effective_split(net, box, options.domain, options.split) == "relu":
            runs = [(options.domain, options.split, 1.0, 64)]
        decided = False
        for run_i, (dom, spl, share, attack) in enumerate(runs):
            left = None if deadline is None else deadline - time.perf_counter()
            if left is not None and left <= 0:
                return Decision("timeout", info=info)
            # this box's fair share of what is left, then this run's share of that
            budget = None if left is None else left / (len(spec.cases) - k) * (share if run_i == 0 else 1.0)
            if budget is None and run_i == 1:
                break  # without a timeout the first run goes to max_leaves; no second run
            relu = {}
            if options.refine_hidden and effective_split(net, box, dom, spl) == "relu":
                relu = {"refine_hidden": options.refine_hidden, "refine_after": options.refine_after,
                        "refine_workers": options.workers}
                if options.refine_leaves:  # a budget in subdomains; the time cap then only guards
                    relu.update(refine_leaves=options.refine_leaves, refine_per_bound=REFINE_LEAVES_CAP_S)
            r = reach.check(net, box, target, dom, timeout=budget, max_leaves=options.max_leaves, split=spl,
                            attack_samples=attack, frontier_bytes=options.frontier_mb << 20, **relu)
            st = r.stats if isinstance(getattr(r, "stats", None), dict) else {}
            info["leaves"] += int(st.get("leaves", 0))
            info["domain_boxes"] += int(st.get("domain_boxes", 0))
            if "refine_s" in st:  # the per-neuron bounds (Options.refine_hidden): their seconds, proved / tried
                info["refine_s"] = round(info.get("refine_s", 0.0) + st["refine_s"], 3)
                info["refine_proved"] = info.get("refine_proved", 0) + sum(row["proved"] for row in st["refined"])
                info["refine_tried"] = info.get("refine_tried", 0) + sum(row["tried"] for row in st["refined"])
                keys = ("hidden_layer", "proved", "tried", "stabilised", "candidates", "seconds", "stopped")
                info.setdefault("refine_layers", []).extend(  # per hidden layer: how far the tries got
                    {k: row.get(k) for k in keys} for row in st["refined"])
            if r.verdict == "unknown":  # why this run ended open, and (ReLU splitting) how much of its tree it closed
                info.setdefault("stopped", []).append(st.get("stopped", "unknown"))
                if "closed" in st:
                    info.setdefault("closed", []).append(round(float(st["closed"]), 4))
            if r.verdict == "holds":
                info["holds"] += 1
                info["decided_by"].append(f"{dom}/{st.get('split', spl)}")
                decided = True
                break
            if r.verdict == "violated" and r.counterexample is not None:
                cex = torch.as_tensor(r.counterexample).double().numpy()
                ok = recheck_counterexample(model.session, model.input_shape, cex, box, polys)
                if ok is not None:
                    info["decided_by"].append(f"{dom}/{st.get('split', spl)}")
                    info["seconds"] = round(time.perf_counter() - t0, 3)
                    return Decision("sat", ok[0], ok[1], info)
                info["unconfirmed"] += 1
        undecided |= not decided
    info["seconds"] = round(time.perf_counter() - t0, 3)
    if not undecided:
        return Decision("unsat", info=info)
    if deadline is not None and time.perf_counter() >= deadline:
        return Decision("timeout", info=info)
    return Decision("unknown", info=info)


def _load_and_decide(model_path, prop_path, timeout, options, t0) -> Decision:
    model = load_model(model_path)
    spec = read_vnnlib(prop_path)
    if timeout and time.perf_counter() - t0 >= timeout:  # the timeout covers loading too
        return Decision("timeout", info={"load_s": round(time.perf_counter() - t0, 3)})
    return decide(model, spec, timeout, options, t0=t0, prop_path=prop_path)


def decide_vnnlib(model_path, prop_path, timeout: float | None = None, options: Options | None = None) -> Decision:
    """Load and decide one instance, the whole within `timeout` seconds (hard in the main thread:
    `within`). Bad input raises `BAD_INPUT`."""
    t0 = time.perf_counter()
    try:
        d = within(timeout and timeout + HARD_GRACE_S, _load_and_decide, model_path, prop_path, timeout, options, t0)
    except Deadline:
        return Decision("timeout", info={"note": f"time limit {timeout} s reached"})
    return late_is_timeout(d, time.perf_counter() - t0, timeout)


def late_is_timeout(d: Decision, seconds: float, timeout: float | None) -> Decision:
    """`d`, or a timeout (its statistics kept, `info["late"]` naming the verdict) when it was
    reached after `timeout` seconds: an answer after the limit does not count."""
    if timeout and d.verdict in ("sat", "unsat") and seconds > timeout:
        return Decision("timeout", info={**d.info, "late": d.verdict})
    return d
