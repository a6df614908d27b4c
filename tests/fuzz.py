"""Hypothesis strategies that corrupt input files, and the check every reader must pass on them.

A corruption is what a disk, a network copy or a hand edit does to a file: truncation, byte
flips, and for JSON (or a torch file of plain data) a type swapped at some node (number <->
string <-> list <-> null <-> bool), nesting far past Python's recursion limit, literals a
parser may choke on (1e400, 1e308, -0, NaN, Infinity, a 40-digit integer), a missing key, an
extra key, a list item dropped. `reader_survives` runs one CLI in-process and states the
guarantee: an exit code in 0..3, no traceback, the input file's bytes unchanged.

CI runs few, derandomized examples (the same ones on every run); HYPOTHESIS_PROFILE=long runs
ten times as many, freshly drawn each time.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
from pathlib import Path

from hypothesis import HealthCheck, event, settings
from hypothesis import strategies as st

from tests.profiles import examples

LONG = os.environ.get("HYPOTHESIS_PROFILE") == "long"


def fuzz_settings(n: int):
    """n examples in CI (derandomized: CI is deterministic), 10n freshly drawn under the long profile."""
    return settings(max_examples=examples(n), deadline=None, derandomize=not LONG, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.function_scoped_fixture])


# ------------------------------------------------------------------------------------ bytes
class Blob(bytes):
    """Bytes that a failure report shows by length and head (a checkpoint is megabytes)."""

    def __repr__(self) -> str:
        return f"Blob({len(self)} bytes: {bytes(self[:48])!r}...)" if len(self) > 4096 else bytes.__repr__(self)


def byte_corruptions(data: bytes) -> st.SearchStrategy[bytes]:
    """`data` truncated, or with 1 to 8 bytes flipped (xor with a non-zero byte)."""
    n = len(data)
    truncated = st.integers(0, n - 1).map(lambda k: Blob(data[:k]))

    def flip(edits):
        b = bytearray(data)
        for i, x in edits:
            b[i] ^= x
        return Blob(b)

    flipped = st.lists(st.tuples(st.integers(0, n - 1), st.integers(1, 255)), min_size=1, max_size=8).map(flip)
    return st.one_of(truncated, flipped)


# ------------------------------------------------------------------------------------ JSON trees
class Raw:
    """A JSON literal written as is (json.dumps cannot write 1e400 or -0 or a 100k-deep list)."""

    def __init__(self, text: str):
        self.text = text


SWAPS = [0, 1, -1, 2.5, "x", "", [], [1.0], {}, {"a": 1}, None, True, False]
LITERALS = ["1e400", "-1e400", "1e308", "-1e308", "-0", "-0.0", "NaN", "Infinity", "-Infinity", "1e-400",
            "1234567890123456789012345678901234567890"]
DEEP = [1100, 100_000]  # past Python's recursion limit, and far past it


def _nodes(tree, path=()):
    """(path, node) of every node, the root included: paths are tuples of keys / indices."""
    yield path, tree
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield from _nodes(v, path + (k,))
    elif isinstance(tree, (list, tuple)):
        for i, v in enumerate(tree):
            yield from _nodes(v, path + (i,))


def _replace(tree, path, fn):
    """A copy of tree with the node at `path` replaced by fn(node) (fn returning _DROP removes it)."""
    if not path:
        return fn(tree)
    head, rest = path[0], path[1:]
    out = dict(tree) if isinstance(tree, dict) else list(tree)
    new = _replace(tree[head], rest, fn)
    if new is _DROP:
        del out[head]
    else:
        out[head] = new
    return tuple(out) if isinstance(tree, tuple) else out


_DROP = object()


def _type_of(v) -> str:
    return "bool" if isinstance(v, bool) else "number" if isinstance(v, (int, float)) else type(v).__name__


@st.composite
def _one_edit(draw, tree):
    nodes = list(_nodes(tree))
    path, node = draw(st.sampled_from(nodes))
    kind = draw(st.sampled_from(["swap", "literal", "deep", "drop", "extra"]))
    if kind == "swap":
        new = draw(st.sampled_from([v for v in SWAPS if _type_of(v) != _type_of(node)] or SWAPS))
        return _replace(tree, path, lambda _: new)
    if kind == "literal":
        return _replace(tree, path, lambda _: Raw(draw(st.sampled_from(LITERALS))))
    if kind == "deep":
        depth = draw(st.sampled_from(DEEP))
        return _replace(tree, path, lambda _: Raw("[" * depth + "]" * depth))
    if kind == "drop" and path:  # a missing key, or a list one item shorter
        return _replace(tree, path, lambda _: _DROP)
    # an extra key in the nearest object (or item in the nearest list)
    key = draw(st.sampled_from(["extra", "zz", ""]))
    value = draw(st.sampled_from(SWAPS))
    while path and not isinstance(node, (dict, list)):
        path = path[:-1]
        node = _get(tree, path)
    if isinstance(node, dict):
        return _replace(tree, path, lambda d: {**d, key: value})
    if isinstance(node, list):
        return _replace(tree, path, lambda l: l + [value])
    return tree


def _get(tree, path):
    for p in path:
        tree = tree[p]
    return tree


def tree_corruptions(tree, max_edits: int = 3) -> st.SearchStrategy:
    """`tree` (dicts, lists, tuples, numbers, strings: parsed JSON or a checkpoint's plain data)
    after 1 to max_edits edits; it may hold `Raw` literals (write it with `dumps`)."""
    s = _one_edit(tree)
    for _ in range(max_edits - 1):
        s = s.flatmap(lambda t: st.one_of(st.just(t), _one_edit(t)))
    return s


def dumps(tree) -> str:
    """JSON text of a corrupted tree, `Raw` literals written verbatim."""
    raws: list[str] = []

    def default(o):
        if isinstance(o, Raw):
            raws.append(o.text)
            return f"@@RAW{len(raws) - 1}@@"
        raise TypeError(type(o).__name__)

    text = json.dumps(tree, default=default)
    for i, r in enumerate(raws):
        text = text.replace(f'"@@RAW{i}@@"', r, 1)
    return text


def json_corruptions(text: str) -> st.SearchStrategy[bytes]:
    """Bytes of a corrupted version of the JSON document `text`: structural edits or byte damage."""
    return st.one_of(tree_corruptions(json.loads(text)).map(lambda t: dumps(t).encode()),
                     byte_corruptions(text.encode()))


# ------------------------------------------------------------------------------------ the guarantee
def run_main(main, argv: list[str]) -> tuple[int, str]:
    """(exit code, stderr) of a CLI's main(argv) run in this process; SystemExit is an exit code.
    Any other exception escaping main is what a user would see as a traceback: re-raised."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = main(argv)
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    return code, err.getvalue()


def snapshot(paths) -> dict[Path, bytes]:
    return {Path(p): Path(p).read_bytes() for p in paths}


def reader_survives(main, argv: list[str], inputs: dict[Path, bytes], allowed=(0, 1, 2, 3)) -> tuple[int, str]:
    """Run main(argv); assert the exit code is in `allowed`, stderr holds no traceback and every
    file in `inputs` still has its bytes. Returns (code, stderr)."""
    code, err = run_main(main, argv)
    event(f"exit {code}")  # pytest --hypothesis-show-statistics: how often each outcome came up
    assert "Traceback" not in err, err
    assert code in allowed, (code, err[-2000:])
    for p, data in inputs.items():
        assert p.read_bytes() == data, f"{p} was changed by {argv}"
    return code, err


def plain(tree):
    """A corrupted tree as plain Python data (for a torch file): Raw literals read as Python reads
    them (1e400 -> inf, -0 -> -0.0), a deep literal as nested lists 500 deep (torch.save's
    pickler recurses: deeper nesting cannot be written this way)."""
    if isinstance(tree, Raw):
        if tree.text.startswith("["):
            out: list = []
            for _ in range(500):
                out = [out]
            return out
        return float(tree.text) if not tree.text.isdigit() else int(tree.text)
    if isinstance(tree, dict):
        return {k: plain(v) for k, v in tree.items()}
    if isinstance(tree, list):
        return [plain(v) for v in tree]
    if isinstance(tree, tuple):
        return tuple(plain(v) for v in tree)
    return tree


def torch_tree_corruptions(obj) -> st.SearchStrategy[bytes]:
    """Bytes of a torch file holding `obj` (plain data and tensors) after tree edits."""
    import torch

    def save(tree):
        buf = io.BytesIO()
        torch.save(plain(tree), buf)
        return Blob(buf.getvalue())

    return tree_corruptions(obj).map(save)
