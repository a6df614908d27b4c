"""The documentation's examples run as written.

- Every ```python block of README.md and docs/*.md runs, imports included, in a fresh
  interpreter from the repository root. A fragment that cannot run is not a python block (it is
  ```text).
- Every `star` and `verify` command line of a ```sh block is accepted by that CLI's own parser,
  and every flag of a `python3 benchmarks/X.py` line is one the script's --help lists. Commands
  that take long are marked in the docs with their time; the cheap ones are run here.
- The plug-in package of docs/reach.md, its two files as written there, installs with pip and
  its domain is then found by name.
"""
from __future__ import annotations

import fnmatch
import os
import re
import shlex
import subprocess
import sys
from functools import lru_cache
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
FENCE = re.compile(r"^```(?P<lang>[\w+-]*)[^\n]*\n(?P<body>.*?)^```[ \t]*$", re.M | re.S)
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}


def blocks(text: str, lang: str) -> list[tuple[int, str]]:
    """(line number of the opening fence, body) of each fenced block of `lang`."""
    return [(text.count("\n", 0, m.start()) + 1, m["body"]) for m in FENCE.finditer(text) if m["lang"] == lang]


def run_python(code: str, cwd: Path = REPO, timeout: float = 300) -> subprocess.CompletedProcess:
    """`code` run by a fresh interpreter in `cwd`, as a user pasting it would run it."""
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, env=ENV, capture_output=True, text=True,
                          timeout=timeout)


def _split_unquoted(line: str) -> list[str]:
    """`line` cut at each `;` and `&&` outside quotes, as the shell separates commands."""
    parts, cur, quote, i = [], [], None, 0
    while i < len(line):
        c = line[i]
        if quote:
            quote = None if c == quote else quote
        elif c in "'\"":
            quote = c
        elif c == ";" or line.startswith("&&", i):
            parts.append("".join(cur))
            cur, i = [], i + (2 if c == "&" else 1)
            continue
        cur.append(c)
        i += 1
    return parts + ["".join(cur)]


def commands(body: str) -> list[list[str]]:
    """The command lines of a shell block as argument lists: continuation lines joined, comments
    dropped, `a; b` and `a && b` split (not inside quotes), `V="..."` read into later `$V`, and
    `for VAR in A B ...; do ...; done` unrolled to its first value (`$VAR` -> A), which is enough to
    check what the commands accept."""
    text = body.replace("\\\n", " ")
    out, loop, assigned = [], {}, {}
    for line in text.splitlines():
        line = line.split(" #")[0].strip()
        if not line or line.startswith("#"):
            continue
        for part in _split_unquoted(line):
            part = re.sub(r"^(do|then)\s+", "", part.strip())
            if m := re.match(r"^for\s+(\w+)\s+in\s+(\S+)", part):
                loop[m[1]] = m[2]
                continue
            if not part or re.match(r"^(done|fi)\b", part):
                continue
            for var, value in {**loop, **assigned}.items():
                part = re.sub(rf"\${var}\b", lambda _: value, part)
            argv = shlex.split(part)
            if len(argv) == 1 and (m := re.match(r"^([A-Za-z_]\w*)=(.*)$", argv[0], re.S)):
                assigned[m[1]] = m[2]   # V="a b; c": later $V reads it
                continue
            out.append(argv)
    return out


def _doc_blocks(lang: str):
    for doc in DOCS:
        for line, body in blocks(doc.read_text(), lang):
            yield pytest.param(body, id=f"{doc.relative_to(REPO)}:{line}")


# ------------------------------------------------------------------ the extractor and runner
PLANTED = '''Some prose.

```python
import reach
print(reach.Box([0.0], [1.0]).volume())
```

```text
not code: reach.bounds(net, box)
```

```python
import reach
reach.bounds(net, box)
```
'''


def test_a_broken_python_example_is_caught_and_a_working_one_passes():
    found = blocks(PLANTED, "python")
    assert [line for line, _ in found] == [3, 12]  # the text block is not taken for code
    good, broken = (run_python(body) for _, body in found)
    assert good.returncode == 0, good.stderr
    assert broken.returncode != 0 and "NameError: name 'net' is not defined" in broken.stderr


def test_shell_commands_are_split_as_a_user_types_them():
    body = ("for s in 0 1; do star train --seed $s \\\n    --out runs/x-s$s; done\n"
            "verify audit runs/demo; verify history runs/demo   # the audit\n# a comment\n")
    assert commands(body) == [["star", "train", "--seed", "0", "--out", "runs/x-s0"],
                              ["verify", "audit", "runs/demo"], ["verify", "history", "runs/demo"]]
    body = 'V="a: k=1; b: k=2"\nstar train --set "run.eval_variants=$V" && star report runs\n'
    assert commands(body) == [["star", "train", "--set", "run.eval_variants=a: k=1; b: k=2"], ["star", "report", "runs"]]


# ------------------------------------------------------------------ python blocks
@pytest.mark.parametrize("body", list(_doc_blocks("python")))
def test_every_python_block_runs_as_written(body):
    r = run_python(body)
    assert r.returncode == 0, f"the example fails:\n{body}\n{r.stderr[-3000:]}"


# ------------------------------------------------------------------ shell blocks
def _star_parser():
    from star.cli import _parser
    return _parser()


def _verify_parser():
    from verify.cli import build_parser
    return build_parser()


@lru_cache(maxsize=None)
def _benchmark_help(script: str, sub: str | None = None) -> str:
    argv = [sys.executable, script, *([sub] if sub else []), "--help"]
    r = subprocess.run(argv, cwd=REPO, env=ENV, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, f"{shlex.join(argv[1:])} fails: {r.stderr[-2000:]}"
    return r.stdout


def check_command(argv: list[str]) -> None:
    """Fails the test if a documented `star`, `verify` or benchmark command would be refused for
    its arguments. Other commands (pip, shell built-ins) are not checked."""
    if argv[0] == "python3" and argv[1:2] == ["-m"] and argv[2:3] in (["star"], ["verify"]):
        argv = argv[2:]
    if argv[0] == "star":
        try:
            _star_parser().parse_args(argv[1:])
        except SystemExit:
            pytest.fail(f"star refuses the documented command: {shlex.join(argv)}")
    elif argv[0] == "verify":
        try:
            _verify_parser().parse_args(argv[1:])
        except SystemExit:  # its message is on stderr
            pytest.fail(f"verify refuses the documented command: {shlex.join(argv)}")
    elif argv[0] == "python3" and len(argv) > 1 and argv[1].startswith("benchmarks/"):
        script = argv[1]
        assert (REPO / script).is_file(), f"no such script: {script}"
        text = _benchmark_help(script)
        if len(argv) > 2 and not argv[2].startswith("-") and "{" in text:  # a subcommand
            text += _benchmark_help(script, argv[2])
        own = argv[2:argv.index("--")] if "--" in argv else argv[2:]  # after "--": passed on, not its own
        for flag in (a.split("=")[0] for a in own if a.startswith("--")):
            assert flag in text, f"{script} has no option {flag} (documented: {shlex.join(argv)})"


PLUGIN_INSTALL = "python3 -m pip install ."  # the plug-in's block: run in full by the last test


@pytest.mark.parametrize("body", [b for b in _doc_blocks("sh") if PLUGIN_INSTALL not in b.values[0]])
def test_every_documented_command_is_accepted_by_its_parser(body):
    for argv in commands(body):
        check_command(argv)


def test_a_stale_documented_flag_is_caught():
    with pytest.raises(pytest.fail.Exception, match="--episodez"):
        check_command(["star", "eval", "runs/x", "--episodez", "3"])
    with pytest.raises(pytest.fail.Exception, match="verify refuses"):
        check_command(["verify", "pair", "runs/x", "--form", "0", "--to", "1"])


def runs_read_before_written(argvs: list[list[str]]) -> list[str]:
    """Run directories that a documented `star eval | plot`, `star train --resume` or `verify
    audit | history | pair` reads and that no earlier `--out` of the same page creates (a glob
    counts as created if an earlier `--out` matches it). Upper-case names (RUN, DIR) are
    placeholders."""
    made, missing = [], []
    for argv in argvs:
        if argv[:3] == ["python3", "-m", "star"] or argv[:3] == ["python3", "-m", "verify"]:
            argv = argv[2:]
        reads = []
        if argv[:2] in (["star", "eval"], ["star", "plot"]):
            reads = [a for a in argv[2:] if not a.startswith("-")][: None if argv[1] == "plot" else 1]
        elif argv[:2] == ["star", "train"] and "--resume" in argv:
            reads = [argv[argv.index("--resume") + 1]]
        elif argv[:1] == ["verify"] and argv[1:2] in (["audit"], ["history"], ["pair"]):
            reads = argv[2:3]
        for run in reads:
            if not run.isupper() and not any(fnmatch.fnmatch(m, run) or m == run for m in made):
                missing.append(run)
        if argv[:1] == ["star"] and "--out" in argv:
            made.append(argv[argv.index("--out") + 1])
    return missing


@pytest.mark.parametrize("doc", DOCS, ids=lambda d: str(d.relative_to(REPO)))
def test_every_run_a_page_reads_is_made_by_a_command_before_it(doc):
    argvs = [argv for _, body in blocks(doc.read_text(), "sh") for argv in commands(body)]
    assert runs_read_before_written(argvs) == []


def test_a_run_no_command_makes_is_caught():
    argvs = commands("star train --algo lesson --out runs/lesson-s0\nstar plot runs/lesson-s0 runs/hiro-s0\n"
                     "for s in 0 1; do star train --out runs/p/x-s$s; done\nstar plot runs/p/x-*\n")
    assert runs_read_before_written(argvs) == ["runs/hiro-s0"]


def test_the_cheap_commands_of_the_readme_run():
    for argv in (["-m", "reach"], ["-m", "star", "train", "--help"], ["-m", "verify", "--help"],
                 ["-m", "star", "demo", "--help"]):
        r = subprocess.run([sys.executable, *argv], cwd=REPO, env=ENV, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, f"python3 {shlex.join(argv)}: {r.stderr[-2000:]}"
        assert "UNSOUND" not in r.stdout


# ------------------------------------------------------------------ the plug-in of docs/reach.md
def _file_block(doc: str, filename: str, lang: str) -> str:
    """The `lang` block that follows the line naming `filename` in `doc`."""
    text = (REPO / doc).read_text()
    m = re.search(rf"^`{re.escape(filename)}`\n```{lang}\n(.*?)^```", text, re.M | re.S)
    assert m, f"{doc} no longer shows {filename} as a ```{lang} block after a line `{filename}`"
    return m[1]


def test_the_plugin_package_in_the_docs_installs_and_its_commands_run(tmp_path):
    """docs/reach.md's two files, as written there, installed with pip; then the block of shell
    commands that follows them, as written, in a fresh folder."""
    pkg, site, work = tmp_path / "pkg", tmp_path / "site", tmp_path / "work"
    pkg.mkdir()
    work.mkdir()
    (pkg / "pyproject.toml").write_text(_file_block("docs/reach.md", "pyproject.toml", "toml"))
    (pkg / "reach_midpoint.py").write_text(_file_block("docs/reach.md", "reach_midpoint.py", "python"))
    [shell] = [body for _, body in blocks((REPO / "docs/reach.md").read_text(), "sh") if PLUGIN_INSTALL in body]
    install, *rest = commands(shell)
    assert shlex.join(install) == PLUGIN_INSTALL
    # into a folder of its own (--target), so nothing is left installed in this environment
    r = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--no-index",
                        "--quiet", "--target", str(site), str(pkg)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    env = {**ENV, "PYTHONPATH": os.pathsep.join([str(site), str(REPO)])}
    assert [argv[0] for argv in rest] == ["star", "verify"]
    for argv in rest:
        r = subprocess.run([sys.executable, "-m", *argv], cwd=work, env=env, capture_output=True, text=True,
                           timeout=600)
        assert r.returncode == 0, f"{shlex.join(argv)}: {r.stderr[-3000:]}"
    assert "interval-split" in r.stdout  # verify bounds printed a row for the plug-in's domain
    config = (work / "runs/split/config.json").read_text()
    assert '"domain": "interval-split"' in config
