"""Feed-forward ReLU networks as `reach` sees them: a list of affine layers, each optionally
followed by a ReLU.

Parameters are stored in float64 (a float32 model's weights are exactly representable), and
cast per dtype on demand, cached. Loading never executes code: torch files are read with
`weights_only=True`, numpy files with `allow_pickle=False`.
"""

from __future__ import annotations

import io
import os
import pickle
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import torch
from torch import nn

from .files import atomic_write_bytes

__all__ = ["Affine", "Network", "NetworkFormatError"]

FORMAT = "reach.Network"
_CPU = torch.device("cpu")
VERSION = 1


class NetworkFormatError(ValueError):
    """A model file that is missing, corrupt, unsafe or not a reach network."""


@dataclass(frozen=True)
class Affine:
    """`y = W x + b`, then ReLU if `relu`. W: (out, in), b: (out,), float64.

    `evaluated=False` marks a layer that is not part of the network as torch runs it (a property
    matrix appended by `with_spec`): no float32 evaluation error is charged to it."""

    W: torch.Tensor
    b: torch.Tensor
    relu: bool
    evaluated: bool = True

    @property
    def n_in(self) -> int:
        return self.W.shape[1]

    @property
    def n_out(self) -> int:
        return self.W.shape[0]


@dataclass
class LayerParams:
    """One affine layer's parameters in one dtype, in the layouts the domains use."""

    W: torch.Tensor  # (out, in)
    WT: torch.Tensor  # (in, out), contiguous, for x @ WT
    absWT: torch.Tensor  # (in, out)
    b: torch.Tensor  # (out,)
    absb: torch.Tensor  # (out,)
    relu: bool
    evaluated: bool
    W_pm: torch.Tensor  # (2 out, in): [W; -W], the rows DeepPoly's chains start from (upper and lower)
    b_pm: torch.Tensor  # (2 out,): [b; -b]

    @property
    def n_in(self) -> int:
        return self.W.shape[1]

    @property
    def n_out(self) -> int:
        return self.W.shape[0]


def _tensor(x, what: str) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        t = x.detach().to("cpu", torch.float64)
    else:
        try:
            t = torch.as_tensor(np.asarray(x, dtype=np.float64))
        except (TypeError, ValueError) as e:
            raise ValueError(f"{what}: not a numeric array ({e})") from None
    return t.clone()


class Network:
    """A feed-forward ReLU network: `layers` is a list of `Affine`.

    Build one with `Network.from_torch(module)`, `Network.from_layers([(W, b), ...])`,
    `Network.load(path)` or `reach.onnx`'s reader. `network(x)` evaluates it with torch in the
    dtype of `x` (float32 or float64), exactly as `torch.nn.Linear` layers would.
    """

    def __init__(self, layers: Sequence[Affine], meta: dict | None = None):
        layers = list(layers)
        if not layers:
            raise ValueError("Network: at least one affine layer is needed")
        for i, layer in enumerate(layers):
            W, b = layer.W, layer.b
            if W.dim() != 2:
                raise ValueError(f"Network: layer {i} weight must be 2-D (out, in), got shape {tuple(W.shape)}")
            if b.shape != (W.shape[0],):
                raise ValueError(
                    f"Network: layer {i} bias has shape {tuple(b.shape)} but its weight has shape "
                    f"{tuple(W.shape)}; the bias must have shape ({W.shape[0]},)"
                )
            if not (torch.isfinite(W).all() and torch.isfinite(b).all()):
                raise ValueError(f"Network: layer {i} has non-finite weights or biases")
            if i > 0 and layers[i - 1].n_out != layer.n_in:
                raise ValueError(
                    f"Network: layer {i - 1} has {layers[i - 1].n_out} outputs but layer {i} expects "
                    f"{layer.n_in} inputs (weight shape {tuple(W.shape)})"
                )
        self.layers: list[Affine] = layers
        self.meta: dict = dict(meta or {})
        self._cache: dict[tuple[torch.dtype, torch.device], list[LayerParams]] = {}

    # ----------------------------------------------------------------- constructors
    @classmethod
    def from_layers(cls, layers: Iterable, relu_last: bool = False, meta: dict | None = None) -> "Network":
        """From `[(W, b), ...]` (arrays or tensors; W of shape (out, in)), with a ReLU after every
        layer but the last (and after the last too if `relu_last`)."""
        pairs = list(layers)
        out = []
        for i, pair in enumerate(pairs):
            try:
                W, b = pair
            except (TypeError, ValueError):
                raise ValueError(f"Network.from_layers: layer {i} must be a (W, b) pair") from None
            W = _tensor(W, f"Network.from_layers: layer {i} weight")
            b = _tensor(b, f"Network.from_layers: layer {i} bias")
            relu = relu_last or i < len(pairs) - 1
            out.append(Affine(W, b.reshape(-1) if b.dim() == 2 and 1 in b.shape else b, relu))
        return cls(out, meta)

    @classmethod
    def from_torch(cls, module: nn.Module, meta: dict | None = None) -> "Network":
        """From `nn.Sequential` (possibly nested) of Linear / ReLU / Identity / Flatten / Dropout
        (Dropout is the identity at evaluation, which is what is analysed), or a single Linear."""
        flat: list[tuple[str, nn.Module]] = []

        def walk(m: nn.Module, prefix: str) -> None:
            if isinstance(m, nn.Sequential):
                for name, child in m.named_children():
                    walk(child, f"{prefix}.{name}" if prefix else name)
            else:
                flat.append((prefix or type(m).__name__, m))

        walk(module, "")
        layers: list[Affine] = []
        pending_relu_at_start = False
        for name, m in flat:
            if isinstance(m, nn.Linear):
                W = m.weight.detach().to("cpu", torch.float64).clone()
                b = (
                    m.bias.detach().to("cpu", torch.float64).clone()
                    if m.bias is not None
                    else torch.zeros(W.shape[0], dtype=torch.float64)
                )
                if layers and layers[-1].n_out != W.shape[1]:
                    raise ValueError(
                        f"Network.from_torch: layer '{name}' (Linear {W.shape[1]} -> {W.shape[0]}) "
                        f"does not fit the previous layer's {layers[-1].n_out} outputs"
                    )
                if pending_relu_at_start:  # ReLU applied to the raw input: an identity layer before it
                    n = W.shape[1]
                    layers.append(Affine(torch.eye(n, dtype=torch.float64), torch.zeros(n, dtype=torch.float64), True))
                    pending_relu_at_start = False
                layers.append(Affine(W, b, False))
            elif isinstance(m, nn.ReLU):
                if layers:
                    last = layers[-1]
                    layers[-1] = Affine(last.W, last.b, True)  # relu(relu(x)) = relu(x)
                else:
                    pending_relu_at_start = True
            elif isinstance(m, (nn.Identity, nn.Flatten, nn.Dropout)):
                continue
            else:
                raise ValueError(
                    f"Network.from_torch: unsupported layer '{name}' of type {type(m).__name__}; "
                    "supported: Linear, ReLU, Identity, Flatten, Dropout, nested Sequential"
                )
        if not layers:
            raise ValueError("Network.from_torch: the module has no Linear layer")
        return cls(layers, meta)

    # ----------------------------------------------------------------- properties
    @property
    def input_dim(self) -> int:
        return self.layers[0].n_in

    @property
    def output_dim(self) -> int:
        return self.layers[-1].n_out

    @property
    def widths(self) -> list[int]:
        return [self.input_dim] + [l.n_out for l in self.layers]

    def __repr__(self) -> str:
        arch = "-".join(str(w) for w in self.widths)
        return f"Network({arch}, {len(self.layers)} affine layers)"

    def params(self, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None) -> list[LayerParams]:
        """Per-layer parameters cast to `dtype` on `device` (default: the CPU), cached per pair."""
        if device is None:
            device = _CPU
        elif not isinstance(device, torch.device):
            device = torch.device(device)
        if device.type == "cuda" and device.index is None:  # one cache entry per GPU, however named
            device = torch.device("cuda", torch.cuda.current_device())
        cached = self._cache.get((dtype, device))
        if cached is None:
            cached = []
            for layer in self.layers:
                W = layer.W.to(device=device, dtype=dtype)
                b = layer.b.to(device=device, dtype=dtype)
                WT = W.t().contiguous()
                cached.append(LayerParams(W, WT, WT.abs(), b, b.abs(), layer.relu, layer.evaluated,
                                          torch.cat([W, -W]), torch.cat([b, -b])))
            self._cache[(dtype, device)] = cached
        return cached

    # ----------------------------------------------------------------- evaluation
    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """Evaluate on inputs `(..., input_dim)` in their own dtype (float32 or float64), on their
        device."""
        x = torch.as_tensor(x)
        if not x.is_floating_point():
            x = x.to(torch.float64)
        if x.shape[-1] != self.input_dim:
            raise ValueError(f"Network: input has dimension {x.shape[-1]} but the network expects {self.input_dim}")
        for p in self.params(x.dtype, x.device):
            x = torch.nn.functional.linear(x, p.W, p.b)
            if p.relu:
                x = torch.relu(x)
        return x

    def to_torch(self, dtype: torch.dtype = torch.float32) -> nn.Sequential:
        """An equivalent `nn.Sequential` of Linear and ReLU modules."""
        mods: list[nn.Module] = []
        for layer in self.layers:
            lin = nn.Linear(layer.n_in, layer.n_out, dtype=dtype)
            with torch.no_grad():
                lin.weight.copy_(layer.W.to(dtype))
                lin.bias.copy_(layer.b.to(dtype))
            mods.append(lin)
            if layer.relu:
                mods.append(nn.ReLU())
        return nn.Sequential(*mods)

    def with_spec(self, C, d=None) -> "Network":
        """The network followed by the property map `y -> C y + d` (C: (k, output_dim)). Bounding
        it bounds the property directly, which is tighter than bounding each output. The appended
        layer is exact arithmetic, not part of the evaluated network."""
        C = _tensor(C, "Network.with_spec: C")
        if C.dim() != 2 or C.shape[1] != self.output_dim:
            raise ValueError(f"Network.with_spec: C must have shape (k, {self.output_dim}), got {tuple(C.shape)}")
        d = torch.zeros(C.shape[0], dtype=torch.float64) if d is None else _tensor(d, "Network.with_spec: d")
        return Network(self.layers + [Affine(C, d, False, evaluated=False)], self.meta)

    # ----------------------------------------------------------------- files
    def save(self, path: str | os.PathLike) -> None:
        """Write the network atomically as a torch file of plain tensors, lists and strings
        (readable with `weights_only=True`). A `.npz` suffix writes a numpy archive instead."""
        payload = {
            "format": FORMAT,
            "version": VERSION,
            "weights": [l.W.clone() for l in self.layers],
            "biases": [l.b.clone() for l in self.layers],
            "relu": [bool(l.relu) for l in self.layers],
            "evaluated": [bool(l.evaluated) for l in self.layers],
            "meta": _plain_meta(self.meta),
        }
        buf = io.BytesIO()
        if Path(path).suffix == ".npz":
            arrays = {"relu": np.array(payload["relu"]), "evaluated": np.array(payload["evaluated"])}
            for i, l in enumerate(self.layers):
                arrays[f"W{i}"] = l.W.numpy()
                arrays[f"b{i}"] = l.b.numpy()
            np.savez(buf, **arrays)
        else:
            torch.save(payload, buf)
        atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Network":
        """Read a file written by `save` (torch or .npz). Never executes code from the file: a
        pickle carrying code, a corrupt file or a foreign format raises `NetworkFormatError`
        naming the file."""
        path = Path(path)
        if not path.exists():
            raise NetworkFormatError(f"{path}: no such file")
        if path.is_dir():
            raise NetworkFormatError(f"{path}: is a directory, not a model file")
        if path.suffix == ".npz" or _is_npz(path):
            return cls._load_npz(path)
        try:
            obj = torch.load(path, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as e:
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise NetworkFormatError(
                f"{path}: refused to load: the file holds objects other than plain tensors "
                f"(a pickle that would run code on load?): {first[:200]}"
            ) from None
        except Exception as e:  # a truncated or flipped file fails anywhere in torch's reader (IndexError,
            # AssertionError, ...); weights_only: nothing in it was run
            raise NetworkFormatError(f"{path}: not a readable torch file ({type(e).__name__}: {str(e)[:200]})") from None
        if not isinstance(obj, dict) or obj.get("format") != FORMAT:
            raise NetworkFormatError(
                f"{path}: not a reach network file (expected a dict with format {FORMAT!r}; "
                "build one with Network.from_torch(module).save(path))"
            )
        try:
            Ws, bs, relu = obj["weights"], obj["biases"], obj["relu"]
            evaluated = obj.get("evaluated", [True] * len(Ws))
            if not (len(Ws) == len(bs) == len(relu) == len(evaluated)):
                raise ValueError("weights, biases and relu lists differ in length")
            layers = [
                Affine(_tensor(W, "weight"), _tensor(b, "bias"), bool(r), bool(e))
                for W, b, r, e in zip(Ws, bs, relu, evaluated)
            ]
            return cls(layers, obj.get("meta") or {})
        except (KeyError, TypeError, ValueError) as e:
            raise NetworkFormatError(f"{path}: malformed reach network file: {e}") from None

    @classmethod
    def _load_npz(cls, path: Path) -> "Network":
        try:
            with np.load(path, allow_pickle=False) as z:
                n = sum(1 for k in z.files if k.startswith("W"))
                relu = z["relu"].tolist() if "relu" in z.files else [i < n - 1 for i in range(n)]
                evaluated = z["evaluated"].tolist() if "evaluated" in z.files else [True] * n
                layers = [
                    Affine(_tensor(z[f"W{i}"], "weight"), _tensor(z[f"b{i}"], "bias"), bool(relu[i]), bool(evaluated[i]))
                    for i in range(n)
                ]
        except ValueError as e:
            raise NetworkFormatError(f"{path}: refused or malformed numpy archive: {e}") from None
        except (KeyError, OSError, zipfile.BadZipFile, IndexError) as e:
            raise NetworkFormatError(f"{path}: malformed numpy network archive ({type(e).__name__}: {e})") from None
        try:
            return cls(layers)
        except ValueError as e:
            raise NetworkFormatError(f"{path}: {e}") from None


def _is_npz(path: Path) -> bool:
    try:
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
        return bool(names) and all(n.endswith(".npy") for n in names)
    except (zipfile.BadZipFile, OSError):
        return False


def _plain_meta(meta: dict) -> dict:
    """Only JSON-like values go into files (they must load under weights_only=True)."""

    def ok(v) -> bool:
        if isinstance(v, (str, int, float, bool)) or v is None:
            return True
        if isinstance(v, (list, tuple)):
            return all(ok(x) for x in v)
        if isinstance(v, dict):
            return all(isinstance(k, str) and ok(x) for k, x in v.items())
        return False

    bad = [k for k, v in meta.items() if not isinstance(k, str) or not ok(v)]
    if bad:
        raise ValueError(f"Network.save: meta values must be plain JSON-like data; bad keys: {bad}")
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in meta.items()}
