"""What every abstract domain shares: the result object, the input preparation, the per-layer
error terms and the registry of domains by name."""

from __future__ import annotations

import functools
import inspect
import warnings
from collections.abc import Iterator, MutableMapping
from dataclasses import dataclass, field
from typing import Callable

import torch

from ..box import Box
from ..network import LayerParams, Network
from ..rounding import ErrorModel, ieee_matmuls, ieee_now

__all__ = ["Result", "Domain", "DOMAINS", "DomainRegistry", "ENTRY_POINT_GROUP", "register_domain", "get_domain", "bounds", "LayerBounds"]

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
    """Base class: `Domain(sound=True, dtype=torch.float64).run(network, box) -> Result`.

    Bounds are computed on the device of the box (a Box on a GPU gives bounds on that GPU), and
    every subclass's `run` executes with IEEE float32 matrix products (reach.rounding's
    `ieee_matmuls`: TF32 and bf16 modes off for the call, restored after), which the error model
    assumes."""

    name = "abstract"

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        run = cls.__dict__.get("run")
        if run is not None and not getattr(run, "_ieee_matmuls", False):
            cls.run = _with_ieee_matmuls(run)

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
    def prepare(self, network: Network, box: Box, widen: bool = True) -> tuple[torch.Tensor, torch.Tensor, torch.Size, torch.Tensor]:
        """Flatten the batch, convert to the working dtype (outward), widen for float32 inputs
        (unless `widen=False`: the caller then applies `self.err.input_bounds` itself).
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
        if widen:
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


def _with_ieee_matmuls(run):
    @functools.wraps(run)
    def guarded(self, *args, **kwargs):
        if ieee_now():  # torch's default: nothing to switch
            return run(self, *args, **kwargs)
        with ieee_matmuls():
            return run(self, *args, **kwargs)

    guarded._ieee_matmuls = True
    return guarded


def interval_relu(lo: torch.Tensor, hi: torch.Tensor) -> LayerBounds:
    return lo.clamp(min=0), hi.clamp(min=0)


# ---------------------------------------------------------------------------- registry
class FunctionDomain(Domain):
    """Wraps a user's bound function `fn(network, box, **kw) -> Box` as a domain. The function
    gets `sound=` and `dtype=` only if its signature accepts them (a `fn(network, box)` that
    ignores both is fine: its bounds are as sound as it makes them)."""

    def __init__(self, fn: Callable, name: str, sound: bool = True, dtype: torch.dtype = torch.float64, **options):
        self.name = name
        super().__init__(sound, dtype)
        self.fn = fn
        self.options = options
        try:
            params = inspect.signature(fn).parameters.values()
        except (TypeError, ValueError):  # a builtin without a signature: give it everything
            params = None
        takes = lambda k: params is None or any(  # noqa: E731
            p.kind is p.VAR_KEYWORD or (p.name == k and p.kind is not p.POSITIONAL_ONLY) for p in params)
        self.kw = {k: v for k, v in (("sound", sound), ("dtype", dtype)) if takes(k)}

    def run(self, network: Network, box: Box) -> Result:
        out = self.fn(network, box, **self.kw, **self.options)
        if not isinstance(out, Box):
            raise TypeError(f"domain {self.name!r}: its bound function returned {type(out).__name__}, not a reach.Box")
        if out.batch_shape != box.batch_shape or out.dim != network.output_dim:
            raise ValueError(
                f"domain {self.name!r}: returned bounds of shape {tuple(out.shape)}, expected "
                f"{(*box.batch_shape, network.output_dim)}"
            )
        flat = out.lower.reshape(-1, out.dim), out.upper.reshape(-1, out.dim)
        return Result(out, [flat], Box(box.lower.reshape(-1, box.dim), box.upper.reshape(-1, box.dim)))


def _factory(name: str, domain) -> Callable[..., Domain]:
    """What the registry stores for `domain`: a `Domain` subclass as it is, a function wrapped."""
    if inspect.isclass(domain) and issubclass(domain, Domain):
        return domain
    if callable(domain):
        return lambda sound=True, dtype=torch.float64, **opts: FunctionDomain(domain, name, sound, dtype, **opts)
    raise TypeError(f"domain {name!r} must be a Domain subclass or a bound function, got {type(domain).__name__}")


ENTRY_POINT_GROUP = "reach.domains"


class DomainRegistry(MutableMapping):
    """Domain name -> factory `(sound=, dtype=, **options) -> Domain`.

    Holds the domains given to `register_domain` and the plug-ins that installed packages
    declare under the entry-point group `reach.domains` (name = domain name, value =
    `module:attr`, a `Domain` subclass or a bound function). The entry points are read on the
    first lookup, listing or membership test, not at `import reach`. A plug-in that fails to load
    is not listed; it is kept in `failed` (name -> why), warned about once, and using its name
    raises an error that says why. A plug-in whose name is already registered is ignored, with a
    warning: the domains that ship with `reach`, and the user's own registrations, win."""

    def __init__(self):
        self._domains: dict[str, Callable[..., Domain]] = {}
        self.failed: dict[str, str] = {}
        self._plugins_read = False

    def _read_plugins(self) -> None:
        if self._plugins_read:
            return
        self._plugins_read = True  # first: a plug-in module that looks up a domain must not recurse
        from importlib.metadata import entry_points
        for ep in entry_points(group=ENTRY_POINT_GROUP):
            dist = getattr(ep, "dist", None)
            where = f"{ep.value!r}" + (f" of package {dist.name!r}" if dist is not None else "")
            if ep.name in self._domains:
                warnings.warn(f"reach: plug-in domain {ep.name!r} ({where}) ignored: that name is already "
                              "registered", RuntimeWarning, stacklevel=3)
                continue
            try:
                self._domains[ep.name] = _factory(ep.name, ep.load())
            except Exception as e:  # any failure of a user's package: reported, never fatal to reach
                self.failed[ep.name] = f"{where} failed to load: {type(e).__name__}: {e}"
                warnings.warn(f"reach: plug-in domain {ep.name!r} {self.failed[ep.name]}", RuntimeWarning, stacklevel=3)

    def unknown(self, name: str) -> str:
        """Why `name` is not a domain, in words: a plug-in's load error, or the names there are."""
        self._read_plugins()
        if name in self.failed:
            return f"domain {name!r} is a plug-in (entry point group {ENTRY_POINT_GROUP!r}) that {self.failed[name]}"
        broken = f"; plug-ins that failed to load: {', '.join(sorted(self.failed))}" if self.failed else ""
        return f"unknown domain {name!r}; available: {', '.join(sorted(self))}{broken}"

    def __getitem__(self, name: str) -> Callable[..., Domain]:
        self._read_plugins()
        return self._domains[name]

    def __setitem__(self, name: str, factory: Callable[..., Domain]) -> None:
        self._domains[name] = factory

    def __delitem__(self, name: str) -> None:
        del self._domains[name]

    def __iter__(self) -> Iterator[str]:
        self._read_plugins()
        return iter(list(self._domains))

    def __len__(self) -> int:
        self._read_plugins()
        return len(self._domains)

    def __contains__(self, name) -> bool:
        self._read_plugins()
        return name in self._domains

    def __repr__(self) -> str:
        return f"DomainRegistry({sorted(self)})"


DOMAINS = DomainRegistry()


def register_domain(name: str, domain, *, overwrite: bool = False) -> None:
    """Make `domain` available under `name` everywhere a domain name is accepted.

    `domain` is a `Domain` subclass, or a function `fn(network, box) -> Box` (the output bounds
    of a batch of boxes), which also gets `sound=`, `dtype=` and the caller's options if its
    signature takes them. An installed package can do the same without any call: see
    `DomainRegistry` (entry-point group `reach.domains`)."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"register_domain: the name must be a non-empty string, got {name!r}")
    # the registry's own dict: registering must not read the plug-ins (reach registers its own
    # domains at import, and plug-ins are read on first use, after them)
    if name in DOMAINS._domains and not overwrite:
        raise ValueError(f"register_domain: {name!r} is already registered; pass overwrite=True to replace it")
    try:
        DOMAINS[name] = _factory(name, domain)
    except TypeError as e:
        raise TypeError(f"register_domain: {e}") from None


def get_domain(name: str, sound: bool = True, dtype: torch.dtype = torch.float64, **options) -> Domain:
    """The domain object registered as `name`."""
    if name not in DOMAINS:
        raise ValueError(DOMAINS.unknown(name))
    return DOMAINS[name](sound=sound, dtype=dtype, **options)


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
