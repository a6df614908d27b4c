"""Interval bound propagation (IBP): boxes through affine layers in centre-radius form, ReLU as
[l, u] -> [max(0, l), max(0, u)]. Sound; exact on the first layer; monotone under splitting.

`Interval(compile=True)` runs the same formulas (`_propagate`, one function for both paths)
through `torch.compile`: the input widening, each layer's centre, radius, magnitude, error term,
outward rounding and ReLU fused into a few loops around the matrix products, 1.2-2.4x the
eager speed on this project's benchmark networks (docs/reach.md, "Compiled interval"). Its
floating-point argument is the eager one: see `compile_ok`.

`Interval(native=True)` runs them in reach's C++ kernel (reach/native/interval.cpp, compiled
for this CPU at first use): the whole network per tile of one vector of boxes (8 float32 or 4
float64), every layer's quantities kept in cache, one lane per box, 4 outputs per pass. Same formulas and outward roundings; only the order of
the additions inside each product differs, which the error model covers (docs/reach.md,
"Native code"). CPU tensors only; elsewhere, or where it cannot be built, the torch code runs."""

from __future__ import annotations

import ctypes
import warnings

import torch

from ..box import Box
from ..native import PerNetwork
from ..network import LayerParams, Network
from .base import Domain, LayerBounds, Result, interval_relu

__all__ = ["Interval", "NativeInterval", "interval_affine", "compile_ok"]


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


_native_cache = PerNetwork()  # _native_arrays per parameter list


def _native_arrays(dom: Domain, layers: list[LayerParams]):
    """The per-network arguments of the native kernel (widths, ReLU flags, weight and bias
    pointers, error coefficients)."""
    L = len(layers)
    Ws = [p.W.contiguous() for p in layers]
    bs = [p.b.contiguous() for p in layers]
    return ((ctypes.c_int32 * (L + 1))(layers[0].n_in, *(p.n_out for p in layers)),
              (ctypes.c_int32 * L)(*(int(p.relu) for p in layers)),
              (ctypes.c_void_p * L)(*(w.data_ptr() for w in Ws)),
              (ctypes.c_void_p * L)(*(b.data_ptr() for b in bs)),
              (ctypes.c_double * L)(*(dom.layer_rel(p) if dom.sound else 0.0 for p in layers)),
              (ctypes.c_double * L)(*(dom.layer_abs(p) if dom.sound else 0.0 for p in layers)),
              Ws, bs)


def _run_native(dom: Domain, layers: list[LayerParams], lo: torch.Tensor, hi: torch.Tensor):
    """`_propagate` in the native kernel, or None where it cannot run (a tensor off the CPU, no
    library: reach.native.unavailable() says why)."""
    if lo.device.type != "cpu":
        return None
    from .. import native

    lib = native.library_for("Interval(native=True)")
    if lib is None:
        return None
    fn = lib.reach_interval_f32 if lo.dtype == torch.float32 else lib.reach_interval_f64
    dims, relu, W, b, rel, abs_, _, _ = _native_cache.get(layers, dom.sound, lambda: _native_arrays(dom, layers))
    lo, hi = lo.contiguous(), hi.contiguous()
    B, L = lo.shape[0], len(layers)
    in_lo, in_hi = torch.empty_like(lo), torch.empty_like(hi)
    zs = [(torch.empty(B, p.n_out, dtype=lo.dtype), torch.empty(B, p.n_out, dtype=lo.dtype)) for p in layers]
    z_lo = (ctypes.c_void_p * L)(*(z[0].data_ptr() for z in zs))
    z_hi = (ctypes.c_void_p * L)(*(z[1].data_ptr() for z in zs))
    fn(B, L, dims, relu, W, b, rel, abs_, lo.data_ptr(), hi.data_ptr(), in_lo.data_ptr(), in_hi.data_ptr(),
       z_lo, z_hi, int(dom.sound), torch.get_num_threads())
    x_lo, x_hi = interval_relu(*zs[-1]) if layers[-1].relu else zs[-1]
    return in_lo, in_hi, zs, x_lo, x_hi


class Interval(Domain):
    """IBP. `run` returns a Result whose `layer_bounds` are the pre-activation boxes.
    `compile=True`: the same computation through `torch.compile` (the first call for a network
    architecture and dtype compiles for a few seconds; where compilation is refused or fails,
    the eager code runs: `compile_ok()` says why).
    `native=True`: the same computation in reach's C++ kernel (reach.native; built for this CPU
    on first use, a few seconds, cached), for boxes on the CPU; where it cannot run, the
    compiled or eager code does (`reach.native.unavailable()` says why)."""

    name = "interval"

    def __init__(self, sound: bool = True, dtype: torch.dtype = torch.float64, compile: bool = False,
                 native: bool = False):
        super().__init__(sound, dtype)
        for what, v in (("compile", compile), ("native", native)):
            if not isinstance(v, bool):
                raise TypeError(f"interval: {what} must be True or False, got {v!r}")
        self.compile = compile
        self.native = native

    def run(self, network: Network, box: Box) -> Result:
        lo, hi, batch_shape, empty = self.prepare(network, box, widen=False)
        params = network.params(self.dtype, lo.device)
        done = _run_native(self, params, lo, hi) if self.native else None
        layers = tuple(params)
        if done is None and self.compile:
            done = _run_compiled(self, layers, lo, hi)
        lo, hi, layer_bounds, x_lo, x_hi = done if done is not None else _propagate(self, layers, lo, hi)
        out = self.finish(x_lo, x_hi, batch_shape, empty)
        return Result(out, list(layer_bounds), Box(lo, hi, _check=False))


class NativeInterval(Interval):
    """`interval-native`: `Interval(native=True)` under a name of its own, so that everything that
    takes a domain name (STAR's `refine.domain`, `verify --domain`) can ask for the kernel."""

    name = "interval-native"

    def __init__(self, sound: bool = True, dtype: torch.dtype = torch.float64, compile: bool = False):
        super().__init__(sound, dtype, compile=compile, native=True)
