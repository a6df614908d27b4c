"""reach.vnnlib: the benchmark subset is read exactly; malformed files are errors with line numbers."""

import os
from pathlib import Path

import pytest
import torch

from reach.vnnlib import VnnlibError, parse_vnnlib, read_vnnlib

# CI keeps the data at ../shared/data/acasxu relative to the repository; a git worktree may sit one
# level deeper. ACASXU_DIR overrides.
_ROOT = Path(__file__).resolve().parents[2]
ACASXU = Path(os.environ.get("ACASXU_DIR") or next(
    (p / "shared/data/acasxu" for p in _ROOT.parents if (p / "shared/data/acasxu").is_dir()),
    _ROOT.parent / "shared/data/acasxu"))
acas = pytest.mark.skipif(not ACASXU.is_dir(), reason=f"ACAS Xu data not found at {ACASXU} (set ACASXU_DIR)")

DECL = "".join(f"(declare-const X_{i} Real)\n" for i in range(2)) + "".join(f"(declare-const Y_{i} Real)\n" for i in range(2))


def test_bounds_and_output_conjunction():
    s = parse_vnnlib(DECL + "(assert (<= X_0 1))\n(assert (>= X_0 -1))\n(assert (<= X_1 0.5))\n(assert (>= X_1 0))\n"
                     "(assert (<= Y_1 Y_0))\n(assert (>= (+ Y_0 (* 2 Y_1)) 3))\n")
    assert (s.n_inputs, s.n_outputs) == (2, 2)
    [(box, polys)] = s.cases
    assert box.lower.tolist() == [-1.0, 0.0] and box.upper.tolist() == [1.0, 0.5]
    [(A, b)] = polys
    assert A.tolist() == [[-1.0, 1.0], [-1.0, -2.0]] and b.tolist() == [0.0, -3.0]


def test_input_disjunction_gives_one_case_per_box_and_output_disjunction_several_polytopes():
    s = parse_vnnlib(DECL + "(assert (or (and (<= X_0 1) (>= X_0 0) (<= X_1 1) (>= X_1 0))\n"
                            "            (and (<= X_0 3) (>= X_0 2) (<= X_1 1) (>= X_1 0))))\n"
                            "(assert (or (<= Y_0 0) (and (>= Y_1 1) (<= Y_1 2))))\n")
    assert len(s.cases) == 2
    assert [c[0].lower.tolist() for c in s.cases] == [[0.0, 0.0], [2.0, 0.0]]
    for _, polys in s.cases:
        assert [A.shape[0] for A, _ in polys] == [1, 2]


@acas
def test_all_acasxu_properties_parse():
    counts = {}
    for i in range(1, 11):
        s = read_vnnlib(ACASXU / f"prop_{i}.vnnlib")
        assert (s.n_inputs, s.n_outputs) == (5, 5)
        counts[i] = (len(s.cases), len(s.cases[0][1]))
    assert counts[1] == (1, 1) and counts[2] == (1, 1) and counts[6] == (2, 4) and counts[7] == (1, 2)
    box = read_vnnlib(ACASXU / "prop_1.vnnlib").cases[0][0]
    assert box.upper[0].item() == 0.679857769 and box.lower[3].item() == 0.45


@pytest.mark.parametrize("text, line, what", [
    (DECL + "(assert (<= X_0 1)\n", 5, "never closed"),
    (DECL + "(assert (<= X_0 1)))\n", 5, "unbalanced"),
    (DECL + "\n(assert (<= X_9 1))\n", 6, "never declared"),
    (DECL + "(assert (<= X_0 1))\n(assert (exp Y_0))\n", 6, "unsupported formula operator"),
    (DECL + "(assert (<= X_0 Y_0))\n", 5, "mixes inputs and outputs"),
    (DECL + "(assert (<= (* X_0 X_1) 1))\n", 5, "not linear"),
    (DECL + "(assert (<= X_0 abc))\n", 5, "expected a number"),
    (DECL + "(declare-const Z Real)\n", 5, "not named X_i"),
    (DECL + "(assert (<= X_0 nan))\n", 5, "not finite"),
])
def test_malformed_files_are_errors_with_the_line_number(text, line, what):
    with pytest.raises(VnnlibError, match=f"^f.vnnlib:{line}: .*{what}"):
        parse_vnnlib(text, "f.vnnlib")


def test_unbounded_input_is_an_error():
    with pytest.raises(VnnlibError, match="X_1 has no lower bound"):
        parse_vnnlib(DECL + "(assert (<= X_0 1))(assert (>= X_0 0))(assert (<= X_1 1))(assert (<= Y_0 0))", "f")


def test_missing_and_binary_files(tmp_path):
    with pytest.raises(VnnlibError, match="none.vnnlib: no such VNN-LIB file"):
        read_vnnlib(tmp_path / "none.vnnlib")
    p = tmp_path / "bin.vnnlib"
    p.write_bytes(b"\xff\xfe\x00\x81")
    with pytest.raises(VnnlibError, match="bin.vnnlib: not a text file"):
        read_vnnlib(p)


def test_zero_bounds_are_positive_zero():
    s = parse_vnnlib(DECL + "(assert (<= X_0 0))\n(assert (>= X_0 0))\n(assert (<= X_1 1))\n(assert (>= X_1 0))\n"
                     "(assert (<= Y_0 0))\n")
    import math
    box = s.cases[0][0]
    assert [math.copysign(1, v) for v in box.upper.tolist()] == [1.0, 1.0]


def test_deeply_nested_formulas_and_terms_parse_without_recursion():
    """500 nested `(and` and a 2000-deep `(+` are valid VNN-LIB: read exactly, no RecursionError."""
    nested_and = DECL + "(assert " + "(and " * 500 + "(>= X_0 0) (<= X_0 1) (>= X_1 0) (<= X_1 1) (<= Y_0 Y_1)" \
        + ")" * 500 + ")"
    (box, polys), = parse_vnnlib(nested_and).cases
    assert box.lower.tolist() == [0.0, 0.0] and box.upper.tolist() == [1.0, 1.0]
    assert polys[0][0].tolist() == [[1.0, -1.0]] and polys[0][1].tolist() == [0.0]
    deep_term = DECL + "(assert (and (>= X_0 0) (<= X_0 1) (>= X_1 0) (<= X_1 1)))\n(assert (<= " + "(+ 1 " * 2000 \
        + "Y_0" + ")" * 2000 + " 0))"
    (_, polys), = parse_vnnlib(deep_term).cases
    assert polys[0][0].tolist() == [[1.0, 0.0]] and polys[0][1].tolist() == [-2000.0]


def _many_asserts(n: int) -> str:
    return DECL + "(assert (and (>= X_0 0) (<= X_0 1) (>= X_1 0) (<= X_1 1)))\n" + "".join(
        f"(assert (<= Y_0 {i}))\n" for i in range(n))


def test_parsing_time_is_linear_in_the_number_of_asserts():
    """24 times the asserts take about 24 times as long (the DNF was copied per assert: over 120x
    here, and 100k asserts took 46 s). Best of three each, and a bound of 60x (2.5 times the
    linear ratio): a loaded machine slows both sizes alike, quadratic parsing exceeds it."""
    import time

    def best(n):
        text = _many_asserts(n)
        ts = []
        for _ in range(3):
            t0 = time.perf_counter()
            spec = parse_vnnlib(text)
            ts.append(time.perf_counter() - t0)
        assert spec.cases[0][1][0][0].shape == (n, 2)
        return min(ts)

    small, large = best(1_000), best(24_000)
    assert large / small < 60, (small, large)


def test_a_gzipped_property_is_read_as_the_same_property(tmp_path):
    import gzip

    text = DECL + "(assert (<= X_0 1))\r\n(assert (>= X_0 -1))\n(assert (<= X_1 0.5))\n(assert (>= X_1 0))\n(assert (<= Y_1 Y_0))\n"
    plain, gz = tmp_path / "p.vnnlib", tmp_path / "p.vnnlib.gz"
    plain.write_bytes(text.encode())
    gz.write_bytes(gzip.compress(text.encode()))
    a, b = read_vnnlib(plain), read_vnnlib(gz)
    assert [(c[0].lower.tolist(), c[0].upper.tolist()) for c in a.cases] == \
        [(c[0].lower.tolist(), c[0].upper.tolist()) for c in b.cases]
    assert [[(A.tolist(), v.tolist()) for A, v in polys] for _, polys in a.cases] == \
        [[(A.tolist(), v.tolist()) for A, v in polys] for _, polys in b.cases]
    gz.write_bytes(gzip.compress(text.encode())[:30])
    with pytest.raises(VnnlibError, match=r"p.vnnlib.gz: cannot read \(not a readable gzip file"):
        read_vnnlib(gz)
    gz.write_bytes(gzip.compress(b"\xff\xfe(assert"))
    with pytest.raises(VnnlibError, match="not UTF-8"):
        read_vnnlib(gz)
