"""What every abstract domain shares: the result object, the input preparation, the per-layer
error terms and the registry of domains by name."""

from __future__ import annotations

import inspect
from dataclasses import dataclass, field
from typing import Callable

import torch

from ..box import Box
from ..network import LayerParams, Network
from ..rounding import ErrorModel

__all__ = ["Result", "Domain", "DOMAINS", "register_domain", "get_domain", "bounds", "LayerBounds"]

LayerBounds = tuple[torch.Tensor, torch.Tensor]  # (lower, upper), each (B, n)


@dataclass
class Result:
    """What a domain computed for a batch of B input boxes.

    `output`: the output bounds, a Box of the input's batch shape. `layer_bounds[k]`: sound
    bounds `(lower, upper)`, each `(B, n_k)`, of affine layer k's output before its ReLU (the
    last entry bounds the network's output). `input`: the flattened `(B, n)` input box the
    bounds hold for (widened for float32 rounding when sound). Domains add richer state.
    """

    output: Box
    layer_bounds: list[LayerBounds]
    input: Box
    extra: dict = field(default_factory=dict)


class Domain:
    """Base class: `Domain(sound=True, dtype=torch.float64).run(network, box) -> Result`."""

    name = "abstract"

    def __init__(self, sound: bool = True, dtype: torch.dtype = torch.float64):
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"{self.name}: dtype must be torch.float32 or torch.float64, got {dtype}")
        self.sound = sound
        self.dtype = dtype
        self.err = ErrorModel(dtype, sound)

    def run(self, network: Network, box: Box) -> Result:
        raise NotImplementedError

    def bounds(self, network: Network, box: Box) -> Box:
        return self.run(network, box).output

    # ---------------------------------------------------------------- shared helpers
    def prepare(self, network: Network, box: Box) -> tuple[torch.Tensor, torch.Tensor, torch.Size, torch.Tensor]:
        """Flatten the batch, convert to the working dtype (outward), widen for float32 inputs.
        Returns (lower, upper) of shape (B, n), the batch shape, and the empty mask (B,)."""
        if not isinstance(box, Box):
            raise TypeError(f"{self.name}: expected a reach.Box, got {type(box).__name__}")
        if box.dim != network.input_dim:
            raise ValueError(
                f"{self.name}: the box has dimension {box.dim} but the network expects {network.input_dim} inputs"
            )
        # A plain cast suffices: in sound mode the input widening below (u32 |x| + tiny, then one
        # ulp) also covers the rounding of this cast, which is at most u |x| in float32 or float64.
        lo = box.lower.reshape(-1, box.dim).to(self.dtype)
        hi = box.upper.reshape(-1, box.dim).to(self.dtype)
        lo, hi = self.err.input_bounds(lo, hi)
        return lo, hi, box.batch_shape, box.empty.reshape(-1)

    def finish(self, lo: torch.Tensor, hi: torch.Tensor, batch_shape, empty) -> Box:
        n = lo.shape[-1]
        return Box(lo.reshape(*batch_shape, n), hi.reshape(*batch_shape, n), empty=empty.reshape(batch_shape), _check=False)

    def magnitude(self, p: LayerParams, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
        """|W| max(|lo|, |hi|) + |b|: bounds |W x + b| (up to rounding) for x in [lo, hi]. (B, n_out)"""
        return torch.addmm(p.absb, torch.maximum(lo.abs(), hi.abs()), p.absWT)

    def layer_rel(self, p: LayerParams) -> float:
        """Relative error coefficient of one affine layer: our rounding plus, for layers torch
        evaluates, the network's own float32 evaluation error."""
        rel = self.err.compute_rel(p.n_in)
        if p.evaluated:
            rel += self.err.network_rel(p.n_in)
        return rel

    def layer_abs(self, p: LayerParams) -> float:
        a = self.err.compute_abs(p.n_in)
        if p.evaluated:
            a += self.err.network_abs(p.n_in)
        return a

    def network_error(self, p: LayerParams, mag: torch.Tensor) -> torch.Tensor | float:
        """Per-neuron bound on the network's own evaluation error (0 for unevaluated layers)."""
        if not (self.sound and p.evaluated):
            return 0.0
        return self.err.network_rel(p.n_in) * mag + self.err.network_abs(p.n_in)


def interval_relu(lo: torch.Tensor, hi: torch.Tensor) -> LayerBounds:
    return lo.clamp(min=0), hi.clamp(min=0)


# ---------------------------------------------------------------------------- registry
DOMAINS: dict[str, Callable[..., Domain]] = {}


class FunctionDomain(Domain):
    """Wraps a user's bound function `fn(network, box, sound=..., dtype=...) -> Box` as a domain."""

    def __init__(self, fn: Callable, name: str, sound: bool = True, dtype: torch.dtype = torch.float64, **options):
        self.name = name
        super().__init__(sound, dtype)
        self.fn = fn
        self.options = options

    def run(self, network: Network, box: Box) -> Result:
        out = self.fn(network, box, sound=self.sound, dtype=self.dtype, **self.options)
        if not isinstance(out, Box):
            raise TypeError(f"domain {self.name!r}: its bound function returned {type(out).__name__}, not a reach.Box")
        if out.batch_shape != box.batch_shape or out.dim != network.output_dim:
            raise ValueError(
                f"domain {self.name!r}: returned bounds of shape {tuple(out.shape)}, expected "
                f"{(*box.batch_shape, network.output_dim)}"
            )
        flat = out.lower.reshape(-1, out.dim), out.upper.reshape(-1, out.dim)
        return Result(out, [flat], Box(box.lower.reshape(-1, box.dim), box.upper.reshape(-1, box.dim)))


def register_domain(name: str, domain, *, overwrite: bool = False) -> None:
    """Make `domain` available under `name` everywhere a domain name is accepted.

    `domain` is a `Domain` subclass, or a function `fn(network, box, *, sound, dtype, **options)
    -> Box` (the output bounds of a batch of boxes)."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"register_domain: the name must be a non-empty string, got {name!r}")
    if name in DOMAINS and not overwrite:
        raise ValueError(f"register_domain: {name!r} is already registered; pass overwrite=True to replace it")
    if inspect.isclass(domain) and issubclass(domain, Domain):
        DOMAINS[name] = domain
    elif callable(domain):
        DOMAINS[name] = lambda sound=True, dtype=torch.float64, **opts: FunctionDomain(domain, name, sound, dtype, **opts)
    else:
        raise TypeError(f"register_domain: {name!r} must be a Domain subclass or a bound function, got {type(domain).__name__}")


def get_domain(name: str, sound: bool = True, dtype: torch.dtype = torch.float64, **options) -> Domain:
    """The domain object registered as `name`."""
    try:
        factory = DOMAINS[name]
    except KeyError:
        raise ValueError(f"unknown domain {name!r}; available: {', '.join(sorted(DOMAINS))}") from None
    return factory(sound=sound, dtype=dtype, **options)


def bounds(
    network: Network,
    box: Box,
    domain: str = "deeppoly",
    sound: bool = True,
    dtype: torch.dtype = torch.float64,
    **options,
) -> Box:
    """Output bounds of `network` over each box of the batch `box`, with the domain named
    `domain` (one of `reach.DOMAINS`).

    With `sound=True` the result contains the network's output, as torch evaluates it in float32
    and in float64, for every input in the box (see `reach.rounding`). `dtype` is the precision of
    the bound computation (float64 by default)."""
    return get_domain(domain, sound=sound, dtype=dtype, **options).run(network, box).output
