"""`reach` is a standalone library: it imports nothing from star, envs or verify."""

import ast
import subprocess
import sys
from pathlib import Path

REACH = Path(__file__).resolve().parents[2] / "reach"
OTHERS = {"star", "envs", "verify"}


def test_reach_sources_import_no_other_package():
    offenders = []
    for path in REACH.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            offenders += [f"{path.name}: {n}" for n in names if n.split(".")[0] in OTHERS]
    assert not offenders, offenders


def test_importing_reach_loads_no_other_package():
    code = (
        "import sys, reach, reach.testing\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in {'star', 'envs', 'verify'})\n"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=REACH.parent, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
