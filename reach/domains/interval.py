"""Interval bound propagation (IBP): boxes through affine layers in centre-radius form, ReLU as
[l, u] -> [max(0, l), max(0, u)]. Sound; exact on the first layer; monotone under splitting.

`Interval(compile=True)` runs the same formulas (`_propagate`, one function for both paths)
through `torch.compile`: the input widening, each layer's centre, radius, magnitude, error term,
outward rounding and ReLU fused into a few loops around the matrix products, 1.2-2.4x the
eager speed on this project's benchmark networks (docs/reach.md, "Compiled interval"). Its
floating-point argument is the eager one: see `compile_ok`."""

from __future__ import annotations

import warnings

import torch

from ..box import Box
from ..network import LayerParams, Network
from .base import Domain, LayerBounds, Result, interval_relu

__all__ = ["Interval", "interval_affine", "compile_ok"]


def interval_affine(dom: Domain, p: LayerParams, lo: torch.Tensor, hi: torch.Tensor, mag=None) -> LayerBounds:
    """Sound bounds of `W x + b` (plus the network's evaluation error) for x in [lo, hi], (B, n).
    `mag`, if the caller has it, is `dom.magnitude(p, lo, hi)`."""
    c = (lo + hi) / 2
    r = (hi - lo) / 2
    zc = torch.addmm(p.b, c, p.WT)
    zr = r @ p.absWT
    if not dom.sound:
        return zc - zr, zc + zr
    # rounding of c, r (<= u |x| each) and of both products, and the network's own error: all
    # bounded by a relative term of |W| m + |b| (reach.rounding)
    if mag is None:
        mag = dom.magnitude(p, lo, hi)
    err = dom.layer_rel(p) * mag + dom.layer_abs(p)
    return dom.err.outward(zc - zr, zc + zr, err)


def _propagate(dom: Domain, layers: tuple[LayerParams, ...], lo: torch.Tensor, hi: torch.Tensor):
    """The input box widened for float32 rounding (`ErrorModel.input_bounds`), then IBP through
    `layers`: (widened lower, upper, [(z_lo, z_hi) of each affine layer], output lower, upper)."""
    lo, hi = dom.err.input_bounds(lo, hi)
    x_lo, x_hi = lo, hi
    layer_bounds: list[LayerBounds] = []
    for p in layers:
        z_lo, z_hi = interval_affine(dom, p, x_lo, x_hi)
        layer_bounds.append((z_lo, z_hi))
        x_lo, x_hi = interval_relu(z_lo, z_hi) if p.relu else (z_lo, z_hi)
    return lo, hi, layer_bounds, x_lo, x_hi


# A network of a new depth, ReLU pattern, layer widths, dtype or sound flag is a new graph (the
# error coefficients are Python floats of the widths); dynamo's default of 8 graphs per function
# would send the ninth architecture of a process back to eager code without a word.
_RECOMPILE_LIMIT = 64
_compiled = None
_compiled_keys: set = set()
_compile_failed: str | None = None


def compile_ok() -> str | None:
    """None if `Interval(compile=True)` may compile here, else why not (then it runs eagerly).

    The guarantee of docs/reach.md carries over to the compiled code because it computes the same
    formulas with IEEE operations: torch's inductor compiles CPU code with
    `-fno-unsafe-math-optimizations` (no reassociation, no reciprocals, signed zeros and traps as
    IEEE; `torch._inductor.config.cpp.enable_unsafe_math_opt_flag`, False by default) and keeps
    the matrix products as calls to torch's own kernels, under the IEEE float32 precision that
    every domain's `run` enforces. What it may change is covered by reach.rounding already: fused
    multiply-adds (`-ffp-contract`), flush-to-zero, the order of the additions, and an `addmm`
    split into a product and a bias addition (the bias is one of the n + 1 terms of gamma).
    Refused: the unsafe-math flag set, or a failed first compilation (no C++ compiler, ...)."""
    if _compile_failed is not None:
        return _compile_failed
    try:
        import torch._inductor.config as inductor_config
    except Exception as e:  # a torch without inductor
        return f"torch._inductor is unavailable ({type(e).__name__}: {e})"
    if getattr(inductor_config.cpp, "enable_unsafe_math_opt_flag", False):
        return ("torch._inductor.config.cpp.enable_unsafe_math_opt_flag is set: compiled code could "
                "reassociate additions, which the rounding model does not cover")
    return None


def _run_compiled(dom: Domain, layers, lo, hi):
    """`_propagate` compiled, or None when compilation is refused or has failed (warned once)."""
    global _compiled, _compile_failed
    if compile_ok() is not None:
        return None
    if _compiled is None:
        _compiled = torch.compile(_propagate, dynamic=True)
    # a graph per architecture (a batch of one box is specialised by torch: its own graph); the
    # limit is raised for the call that compiles it only (patching costs ~0.1 ms a call)
    key = (tuple((p.n_in, p.n_out, p.relu, p.evaluated) for p in layers), lo.dtype, lo.device.type, dom.sound,
           lo.shape[0] == 1)
    try:
        if key in _compiled_keys:
            return _compiled(dom, layers, lo, hi)
        with torch._dynamo.config.patch(recompile_limit=_RECOMPILE_LIMIT):
            out = _compiled(dom, layers, lo, hi)
        _compiled_keys.add(key)
        return out
    except Exception as e:  # no compiler, an unsupported device, ...: eager code computes the same
        _compile_failed = f"compilation failed ({type(e).__name__}: {str(e).strip().splitlines()[0][:300]})"
        warnings.warn(f"reach: Interval(compile=True): {_compile_failed}; running eagerly", RuntimeWarning, stacklevel=3)
        return None


class Interval(Domain):
    """IBP. `run` returns a Result whose `layer_bounds` are the pre-activation boxes.
    `compile=True`: the same computation through `torch.compile` (the first call for a network
    architecture and dtype compiles for a few seconds; where compilation is refused or fails,
    the eager code runs: `compile_ok()` says why)."""

    name = "interval"

    def __init__(self, sound: bool = True, dtype: torch.dtype = torch.float64, compile: bool = False):
        super().__init__(sound, dtype)
        if not isinstance(compile, bool):
            raise TypeError(f"interval: compile must be True or False, got {compile!r}")
        self.compile = compile

    def run(self, network: Network, box: Box) -> Result:
        lo, hi, batch_shape, empty = self.prepare(network, box, widen=False)
        layers = tuple(network.params(self.dtype, lo.device))
        done = _run_compiled(self, layers, lo, hi) if self.compile else None
        lo, hi, layer_bounds, x_lo, x_hi = done if done is not None else _propagate(self, layers, lo, hi)
        out = self.finish(x_lo, x_hi, batch_shape, empty)
        return Result(out, list(layer_bounds), Box(lo, hi, _check=False))
