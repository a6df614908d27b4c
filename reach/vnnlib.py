"""VNN-LIB reader for the subset the standard benchmarks use (ACAS Xu and most of VNN-COMP).

    spec = reach.vnnlib.read_vnnlib("prop_6.vnnlib")
    for box, unsafe in spec.cases:      # box: Box (n_in,), unsafe: [(A (k, n_out), b (k,)), ...]
        ...

A VNN-LIB file asserts the *unsafe* region: the property holds iff no input satisfying the
input constraints produces an output satisfying the output constraints. Accepted:

- `(declare-const X_i Real)` / `(declare-const Y_i Real)` (inputs X_0.., outputs Y_0..);
- `(assert F)` where F is `(<= s t)`, `(>= s t)`, `(< s t)`, `(> s t)`, `(and F ...)`,
  `(or F ...)`, and terms s, t are numbers, variables, `(+ t ...)`, `(- t ...)`, `(* c t)`;
- comments `; ...`.

The conjunction of all asserts is brought to disjunctive normal form. In each disjunct the
constraints on X must be bounds on single variables (an input box) and the constraints on Y
are linear (a polytope `A y <= b`); a disjunct mixing X and Y in one inequality is rejected.
Disjuncts with the same input box are grouped: `cases` is a list of (input box, unsafe
polytopes), and the property holds iff it holds for every case. Strict inequalities are read
as non-strict: the unsafe set read is the closure of the one written, so "holds" on it implies
"holds" as written, and a counterexample on the boundary must be re-checked (verify does).

Errors are `VnnlibError` with the file name and line number.
"""

from __future__ import annotations

import gc
import itertools
import math
import os
import re
from dataclasses import dataclass

import torch

from .box import Box
from .files import read_user_text

__all__ = ["VnnlibError", "VnnlibSpec", "read_vnnlib", "parse_vnnlib"]

_MAX_DISJUNCTS = 100_000
_VAR = re.compile(r"^([XY])_(\d+)$")
_TOKEN = re.compile(r"\(|\)|[^\s()]+")


class VnnlibError(ValueError):
    """A VNN-LIB file that cannot be read or lies outside the supported subset."""


@dataclass
class VnnlibSpec:
    n_inputs: int
    n_outputs: int
    cases: list[tuple[Box, list[tuple[torch.Tensor, torch.Tensor]]]]  # (input box, [(A, b), ...])


class _Tok:
    __slots__ = ("text", "line")

    def __init__(self, text: str, line: int):
        self.text, self.line = text, line


def _tokenize(text: str, where: str) -> list:
    """Nested lists of `_Tok` (atoms) from s-expressions; each list remembers its opening line.
    A list is appended to its parent when opened and filled in place: nothing is copied."""
    top: list = []
    stack: list[list] = [top]
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split(";", 1)[0]
        for t in _TOKEN.findall(line):
            if t == "(":
                new = _List(lineno)
                stack[-1].append(new)
                stack.append(new)
            elif t == ")":
                if len(stack) == 1:
                    raise VnnlibError(f"{where}:{lineno}: unbalanced ')'")
                stack.pop()
            else:
                stack[-1].append(_Tok(t, lineno))
    if len(stack) > 1:
        raise VnnlibError(f"{where}:{stack[-1].line}: '(' opened here is never closed")
    return top


class _List(list):
    """A parenthesised list; `line` is where its '(' is."""

    def __init__(self, line: int):
        super().__init__()
        self.line = line


def _line(x) -> int:
    return x.line


# A linear expression: ({var: coef}, const). A constraint: expr <= 0. A DNF: list of lists of constraints.


def _fold(root, children, combine):
    """combine(node, [values of its children]) for every node under `root`, children first, with
    an explicit stack: a file may nest 500 `(and` deep, and Python's recursion stops at ~1000."""
    done: list = []
    stack = [(root, False)]
    while stack:
        node, ready = stack.pop()
        kids = children(node)
        if ready or not kids:
            n = len(kids)
            args = done[len(done) - n:] if n else []
            del done[len(done) - n:]
            done.append(combine(node, args))
        else:
            stack.append((node, True))
            stack.extend((k, False) for k in reversed(kids))
    return done[0]


def _term(x, where, decl) -> tuple[dict, float]:
    if isinstance(x, _Tok):  # the common case, without the fold's bookkeeping
        return _term_node(x, [], where, decl)

    def children(x):
        return x[1:] if isinstance(x, _List) and x and isinstance(x[0], _Tok) else []

    return _fold(x, children, lambda x, args: _term_node(x, args, where, decl))


def _term_node(x, args, where, decl) -> tuple[dict, float]:
    """One term from its arguments' values (already read)."""
    if isinstance(x, _Tok):
        m = _VAR.match(x.text)
        if m:
            if x.text not in decl:
                raise VnnlibError(f"{where}:{x.line}: variable {x.text} is used but never declared")
            return {x.text: 1.0}, 0.0
        try:
            v = float(x.text)
        except ValueError:
            raise VnnlibError(f"{where}:{x.line}: expected a number or a variable X_i / Y_i, got {x.text!r}") from None
        if not math.isfinite(v):
            raise VnnlibError(f"{where}:{x.line}: the number {x.text!r} is not finite")
        return {}, v
    if not x or not isinstance(x[0], _Tok):
        raise VnnlibError(f"{where}:{_line(x)}: expected a term, got an empty or nested list")
    op = x[0].text
    if op == "+" and args:
        return _add(args)
    if op == "-" and len(args) == 1:
        return _scale(args[0], -1.0)
    if op == "-" and len(args) >= 2:
        return _add([args[0]] + [_scale(a, -1.0) for a in args[1:]])
    if op == "*" and len(args) == 2:
        (ca, ka), (cb, kb) = args
        if ca and cb:
            raise VnnlibError(f"{where}:{x.line}: product of two variables is not linear")
        return _scale(args[1], ka) if not ca else _scale(args[0], kb)
    raise VnnlibError(f"{where}:{x.line}: unsupported term operator {op!r} with {len(args)} arguments")


def _add(terms):
    c: dict = {}
    k = 0.0
    for ci, ki in terms:
        for v, a in ci.items():
            c[v] = c.get(v, 0.0) + a
        k += ki
    return c, k


def _scale(t, s):
    return {v: a * s for v, a in t[0].items()}, t[1] * s


def _and(parts: list[list[list]], where: str, line: int) -> list[list]:
    """DNF of a conjunction from its parts' DNFs: one disjunct per choice of one from each part.
    Linear in the output's size (no list copied per part: 100k one-constraint parts are fine)."""
    size = math.prod(len(p) for p in parts)
    if size > _MAX_DISJUNCTS:
        raise VnnlibError(f"{where}:{line}: the formula expands to {size} disjuncts (more than {_MAX_DISJUNCTS})")
    return [list(itertools.chain.from_iterable(combo)) for combo in itertools.product(*parts)]


def _formula(x, where, decl) -> list[list]:
    """DNF of a formula: a list of conjunctions, each a list of (expr <= 0, line)."""
    def children(x):
        ok = isinstance(x, _List) and x and isinstance(x[0], _Tok) and x[0].text in ("and", "or")
        return x[1:] if ok else []

    return _fold(x, children, lambda x, args: _formula_node(x, args, where, decl))


def _formula_node(x, parts, where, decl) -> list[list]:
    """One formula's DNF from its sub-formulas' DNFs (already read)."""
    if not isinstance(x, _List) or not x or not isinstance(x[0], _Tok):
        raise VnnlibError(f"{where}:{_line(x)}: expected a formula like (<= X_0 1.0), (and ...) or (or ...)")
    op = x[0].text
    if op in ("<=", ">=", "<", ">"):
        if len(x) != 3:
            raise VnnlibError(f"{where}:{x.line}: ({op} ...) takes two terms, got {len(x) - 1}")
        s, t = _term(x[1], where, decl), _term(x[2], where, decl)
        e = _add([s, _scale(t, -1.0)]) if op in ("<=", "<") else _add([t, _scale(s, -1.0)])
        return [[(e, x.line)]]
    if op == "and":
        return _and(parts, where, x.line)
    if op == "or":
        return [conj for p in parts for conj in p]
    raise VnnlibError(f"{where}:{x.line}: unsupported formula operator {op!r}")


def parse_vnnlib(text: str, where: str = "<vnnlib>") -> VnnlibSpec:
    """Parse VNN-LIB text (see the module docstring); `where` names the source in errors.
    Time linear in the text's size (a 100k-assert file: about a second)."""
    # The parse allocates millions of small acyclic objects; the cyclic garbage collector
    # would rescan all of them on every collection (2.5x the parse time at 100k asserts).
    enabled = gc.isenabled()
    gc.disable()
    try:
        return _parse(text, where)
    finally:
        if enabled:
            gc.enable()


def _parse(text: str, where: str) -> VnnlibSpec:
    decl: dict[str, int] = {}
    asserts = []
    for item in _tokenize(text, where):
        if not isinstance(item, _List) or not item or not isinstance(item[0], _Tok):
            raise VnnlibError(f"{where}:{_line(item)}: expected (declare-const ...) or (assert ...) at top level")
        head = item[0].text
        if head == "declare-const":
            if len(item) != 3 or not all(isinstance(a, _Tok) for a in item[1:]):
                raise VnnlibError(f"{where}:{item.line}: expected (declare-const NAME Real)")
            name, sort = item[1].text, item[2].text
            if not _VAR.match(name):
                raise VnnlibError(f"{where}:{item.line}: variable {name!r} is not named X_i (input) or Y_i (output)")
            if sort != "Real":
                raise VnnlibError(f"{where}:{item.line}: variable {name} has sort {sort!r}; only Real is supported")
            if name in decl:
                raise VnnlibError(f"{where}:{item.line}: variable {name} is declared twice")
            decl[name] = item.line
        elif head == "assert":
            if len(item) != 2:
                raise VnnlibError(f"{where}:{item.line}: (assert F) takes one formula, got {len(item) - 1}")
            asserts.append(item[1])
        else:
            raise VnnlibError(f"{where}:{item.line}: unsupported command {head!r}; expected declare-const or assert")

    xs = sorted(int(_VAR.match(v).group(2)) for v in decl if v[0] == "X")
    ys = sorted(int(_VAR.match(v).group(2)) for v in decl if v[0] == "Y")
    if not xs or not ys:
        raise VnnlibError(f"{where}: no {'X_i' if not xs else 'Y_i'} variables declared")
    if xs != list(range(len(xs))) or ys != list(range(len(ys))):
        raise VnnlibError(f"{where}: variables must be numbered X_0..X_{{n-1}} and Y_0..Y_{{m-1}} without gaps")
    n_in, n_out = len(xs), len(ys)
    if not asserts:
        raise VnnlibError(f"{where}: no assert: the input region is unbounded")

    # The asserts are one conjunction (read as one `and`: each disjunct built once, not copied per assert)
    parts, size = [], 1
    for a in asserts:
        parts.append(_formula(a, where, decl))
        size *= len(parts[-1])
        if size > _MAX_DISJUNCTS:
            raise VnnlibError(f"{where}:{a.line}: the asserts expand to more than {_MAX_DISJUNCTS} disjuncts")
    dnf = _and(parts, where, asserts[0].line)

    grouped: dict[tuple, list] = {}
    for conj in dnf:
        lo = [-math.inf] * n_in
        hi = [math.inf] * n_in
        rows, rhs = [], []
        for (coef, const), line in conj:
            coef = {v: a for v, a in coef.items() if a != 0.0}
            kinds = {v[0] for v in coef}
            if not coef:
                if const > 0:  # 0 <= -const is false: this disjunct is empty
                    lo = None
                    break
                continue
            if kinds == {"X"}:
                if len(coef) != 1:
                    raise VnnlibError(f"{where}:{line}: input constraints must bound one variable each "
                                      f"(got {' + '.join(f'{a:g}*{v}' for v, a in coef.items())})")
                (v, a), = coef.items()
                i = int(v[2:])
                bound = -const / a + 0.0  # + 0.0: no -0.0 bounds (numpy treats [0, -0] as inverted)
                if abs(a) != 1.0:  # the division rounds: widen outward so the box read contains the one written
                    bound = math.nextafter(bound, math.inf if a > 0 else -math.inf)
                if a > 0:
                    hi[i] = min(hi[i], bound)
                else:
                    lo[i] = max(lo[i], bound)
            elif kinds == {"Y"}:
                row = [0.0] * n_out
                for v, a in coef.items():
                    row[int(v[2:])] = a
                rows.append(row)
                rhs.append(-const)
            else:
                raise VnnlibError(f"{where}:{line}: a constraint mixes inputs and outputs; not supported")
        if lo is None:
            continue
        for i in range(n_in):
            if not (math.isfinite(lo[i]) and math.isfinite(hi[i])):
                side = "lower" if not math.isfinite(lo[i]) else "upper"
                raise VnnlibError(f"{where}: input X_{i} has no {side} bound; every input must be bounded")
        if any(l > h for l, h in zip(lo, hi)):
            continue  # an empty input box: nothing to check in this disjunct
        if not rows:
            raise VnnlibError(f"{where}: a disjunct has no output constraint: every input would be unsafe")
        grouped.setdefault((tuple(lo), tuple(hi)), []).append(
            (torch.tensor(rows, dtype=torch.float64), torch.tensor(rhs, dtype=torch.float64))
        )
    cases = [(Box(list(lo), list(hi)), polys) for (lo, hi), polys in grouped.items()]
    return VnnlibSpec(n_in, n_out, cases)


def read_vnnlib(path: str | os.PathLike) -> VnnlibSpec:
    """Read a VNN-LIB file (gzipped if its name ends in `.gz`); errors name the file and line."""
    text = read_user_text(path, "VNN-LIB file", VnnlibError, gzipped=True)
    return parse_vnnlib(text, str(path))
