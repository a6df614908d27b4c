"""`requires-python = ">=3.10"` holds: nothing needs 3.11 that 3.10 lacks (the suite itself
runs on 3.11, so these check the code and the metadata, not a 3.10 interpreter)."""
import ast
import importlib.util
import re
import sys
import types
from pathlib import Path

import pytest

from star.config import tomllib  # the parser star uses: tomllib, or tomli on 3.10

REPO = Path(__file__).resolve().parents[1]
SOURCES = [p for d in ("reach", "envs", "star", "verify", "benchmarks") for p in sorted((REPO / d).rglob("*.py"))]
# Standard-library names new in 3.11 (module -> names; None: the whole module).
NEW_IN_311 = {"tomllib": None, "typing": {"Self", "LiteralString", "Never", "assert_never", "assert_type",
                                          "reveal_type", "TypeVarTuple", "Unpack", "Required", "NotRequired",
                                          "dataclass_transform"},
              "enum": {"StrEnum", "ReprEnum", "verify", "EnumCheck"}, "datetime": {"UTC"},
              "asyncio": {"TaskGroup", "timeout", "Runner"}, "contextlib": {"chdir"},
              "hashlib": {"file_digest"}, "operator": {"call"}}
BUILTINS_311 = {"ExceptionGroup", "BaseExceptionGroup"}


def _guarded(tree: ast.AST) -> set[int]:
    """Line numbers of imports inside `try: ... except ModuleNotFoundError/ImportError:`."""
    lines = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Try) and any(isinstance(h.type, ast.Name) and h.type.id in
                                             ("ModuleNotFoundError", "ImportError") for h in node.handlers):
            lines |= {n.lineno for stmt in node.body for n in ast.walk(stmt) if isinstance(n, (ast.Import, ast.ImportFrom))}
    return lines


def uses_of_311(path: Path) -> list[str]:
    text = path.read_text()
    tree = ast.parse(text, str(path), feature_version=(3, 10))  # 3.11 syntax (except*) fails here
    guarded, found = _guarded(tree), []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [a.name for a in node.names if NEW_IN_311.get(a.name, 0) is None and node.lineno not in guarded]
        elif isinstance(node, ast.ImportFrom) and node.module in NEW_IN_311 and node.lineno not in guarded:
            new = NEW_IN_311[node.module]
            found += [f"{node.module}.{a.name}" for a in node.names if new is None or a.name in new]
        elif isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and \
                node.value.id in NEW_IN_311 and node.attr in (NEW_IN_311[node.value.id] or ()):
            found.append(f"{node.value.id}.{node.attr}")
        elif isinstance(node, ast.Name) and node.id in BUILTINS_311:
            found.append(node.id)
    return [f"{path.relative_to(REPO)}:{name}" for name in found]


def test_no_source_needs_python_311():
    assert SOURCES and not [u for p in SOURCES for u in uses_of_311(p)]


def test_a_311_only_use_is_caught(tmp_path, monkeypatch):
    f = tmp_path / "m.py"
    f.write_text("import tomllib\nfrom typing import Self, Any\nimport datetime\nt = datetime.UTC\n"
                 "e = ExceptionGroup\ntry:\n    import tomllib\nexcept ModuleNotFoundError:\n    import tomli\n")
    monkeypatch.setattr(sys.modules[__name__], "REPO", tmp_path)
    assert [u.split(":")[1] for u in uses_of_311(f)] == ["tomllib", "typing.Self", "datetime.UTC", "ExceptionGroup"]
    f.write_text("try:\n    pass\nexcept* ValueError:\n    pass\n")
    with pytest.raises(SyntaxError):
        uses_of_311(f)


def test_star_config_reads_toml_with_tomli_where_tomllib_is_missing(tmp_path, monkeypatch):
    """On 3.10 `import tomllib` fails: star.config then takes tomli (here a stand-in that
    records its calls) and a TOML config still reads."""
    calls = []
    tomli = types.ModuleType("tomli")
    tomli.loads = lambda s: calls.append(s) or tomllib.loads(s)
    tomli.TOMLDecodeError = tomllib.TOMLDecodeError
    monkeypatch.setitem(sys.modules, "tomllib", None)  # import tomllib -> ModuleNotFoundError
    monkeypatch.setitem(sys.modules, "tomli", tomli)
    spec = importlib.util.spec_from_file_location("star._config_on_310", REPO / "star" / "config.py")
    mod = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, mod)
    spec.loader.exec_module(mod)
    assert mod.tomllib is tomli
    f = tmp_path / "c.toml"
    f.write_text('[commander]\nlr = 0.5\n')
    assert mod.Config.from_file(f, env_id="PointMaze-v0").commander.lr == 0.5 and calls
    f.write_text("not = = toml")
    with pytest.raises(mod.ConfigFileError, match="not valid TOML"):
        mod.Config.from_file(f, env_id="PointMaze-v0")


def test_pyproject_and_readme_promise_the_same_python_and_pull_tomli_below_311():
    meta = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    assert meta["requires-python"] == ">=3.10"
    assert "Python >= 3.10." in (REPO / "README.md").read_text()
    tomli = [d for d in meta["dependencies"] if re.match(r"tomli\b", d)]
    assert len(tomli) == 1 and re.search(r"""python_version\s*<\s*['"]3\.11['"]""", tomli[0]), tomli
