"""A domain that an installed package declares under the entry-point group `reach.domains` works
from `star train --domain`, `verify ... --domain` and the Python API with nothing else to do; one
that fails to load is reported by name.

The plug-in is "installed" the way pip leaves a package: a module and a `*.dist-info` folder
with `METADATA` and `entry_points.txt`, on a tmp folder put on the subprocesses' PYTHONPATH. So
importlib.metadata discovers it as it would a pip-installed one, and nothing outlives the test.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

PLUGIN = '''
import os
import torch
import reach


def _mark(name):
    with open(os.environ["PLUGIN_MARK"], "a") as f:
        f.write(name + "\\n")


def interval_twice(network, box):
    """Interval bounds, widened by their own width: sound, and visibly ours."""
    _mark("plugin-fn")
    b = reach.bounds(network, box, "interval")
    w = b.upper - b.lower
    return reach.Box(b.lower - w, b.upper + w)


class PlainInterval(reach.Interval):
    name = "plugin-class"

    def run(self, network, box):
        _mark("plugin-class")
        return super().run(network, box)
'''

ENTRY_POINTS = """\
[reach.domains]
plugin-fn = reach_plugin_demo:interval_twice
plugin-class = reach_plugin_demo:PlainInterval
plugin-broken = reach_plugin_broken:anything
interval = reach_plugin_demo:interval_twice
"""


@pytest.fixture
def plugin_env(tmp_path):
    """Environment for subprocesses in which the plug-in package is installed."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "reach_plugin_demo.py").write_text(PLUGIN)
    (site / "reach_plugin_broken.py").write_text('raise ImportError("needs libfrobnicate, which is not installed")\n')
    info = site / "reach_plugin_demo-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: reach-plugin-demo\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(ENTRY_POINTS)
    mark = tmp_path / "calls.txt"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")]),
           "PLUGIN_MARK": str(mark), "OMP_NUM_THREADS": "1"}
    return env, mark


def _run(env, *args, timeout=300):
    return subprocess.run([sys.executable, *map(str, args)], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=timeout)


def test_plugins_are_read_on_first_use_not_at_import(plugin_env):
    env, mark = plugin_env
    r = _run(env, "-c", """if True:
        import sys, warnings, torch
        import reach
        assert not reach.DOMAINS._plugins_read and "reach_plugin_demo" not in sys.modules
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            names = sorted(reach.DOMAINS)
        assert "reach_plugin_demo" in sys.modules
        print(names)
        print([str(x.message) for x in w])
        box = reach.Box(torch.zeros(3, 2), torch.ones(3, 2))
        net = reach.Network.from_layers([(torch.eye(2), torch.zeros(2))])
        print(reach.bounds(net, box, "plugin-fn").upper.tolist())
        print(type(reach.get_domain("plugin-class")).__name__, type(reach.get_domain("interval")).__name__)
        """)
    assert r.returncode == 0, r.stderr
    names, warned, upper, classes = r.stdout.splitlines()
    assert "plugin-fn" in names and "plugin-class" in names and "interval" in names
    assert "plugin-broken" not in names  # not listed as usable ...
    assert "plugin-broken" in warned and "libfrobnicate" in warned  # ... but reported, by name and error
    assert json.loads(upper) == [[pytest.approx(2.0, abs=1e-5)] * 2] * 3  # [0, 1] widened by its width each side
    # a plug-in may not take a name that is already registered: the built-in interval stays
    assert classes.split() == ["PlainInterval", "Interval"]
    assert "plug-in domain 'interval'" in warned and "ignored: that name is already registered" in warned
    assert mark.read_text().split() == ["plugin-fn"]


def test_a_broken_plugin_is_a_clear_error_when_its_name_is_used(plugin_env, tmp_path):
    env, _ = plugin_env
    r = _run(env, "-c", "import reach; reach.get_domain('plugin-broken')")
    assert r.returncode != 0
    last = r.stderr.strip().splitlines()[-1]
    assert "ValueError" in last and "'plugin-broken'" in last and "reach_plugin_broken:anything" in last
    assert "reach-plugin-demo" in last and "ImportError: needs libfrobnicate" in last, last
    r = _run(env, "-m", "star", "train", "--env", "PointMaze-v0", "--steps", "100", "--domain", "plugin-broken",
             "--out", tmp_path / "never", "--no-progress")
    assert r.returncode == 2 and "plugin-broken" in r.stderr and "libfrobnicate" in r.stderr, r.stderr
    assert not (tmp_path / "never").exists()
    r = _run(env, "-m", "verify", "bounds", tmp_path / "none.pt", "--box", "[[0, 1]]", "--domain", "plugin-broken")
    assert r.returncode == 3 and "plugin-broken" in r.stderr and "libfrobnicate" in r.stderr, r.stderr
    # an unknown name lists the broken plug-in beside the usable domains
    r = _run(env, "-c", "import reach; reach.get_domain('nope')")
    assert "unknown domain 'nope'" in r.stderr and "plugin-fn" in r.stderr and "failed to load: plugin-broken" in r.stderr


def test_star_train_and_verify_use_a_plugin_domain_by_name(plugin_env, tmp_path):
    env, mark = plugin_env
    out = tmp_path / "run"
    small = ["controller.hidden=32,32", "tutor.hidden=32,32", "controller.batch_size=64", "tutor.batch_size=32",
             "run.eval_every=500", "run.eval_episodes=1", "run.start_steps=300", "run.checkpoint_every=500",
             "forward_model.min_pair_steps=2", "forward_model.stability_window=2",
             "forward_model.stability_sigma=1e9"]
    r = _run(env, "-m", "star", "train", "--env", "PointMaze-v0", "--steps", "1000", "--domain", "plugin-class",
             "--out", out, "--no-progress", *[a for kv in small for a in ("--set", kv)])
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "config.json").read_text())["config"]["refine"]["domain"] == "plugin-class"
    assert "plugin-class" in mark.read_text().split(), "training never called the plug-in's refinement domain"
    mark.unlink()
    d = json.loads((out / "partition.json").read_text())["dim"]
    box = json.dumps([[0, 1]] * (3 * d))
    r = _run(env, "-m", "verify", "bounds", out / "forward_model.pt", "--box", box, "--domain", "plugin-fn",
             "--domain", "interval", "--json")
    assert r.returncode == 0, r.stderr
    rows = {b["domain"]: b for b in json.loads(r.stdout)["bounds"]}
    lo, hi = rows["interval"]["lower"], rows["interval"]["upper"]
    assert rows["plugin-fn"]["upper"] == pytest.approx([u + (u - l) for l, u in zip(lo, hi)])
    r = _run(env, "-m", "verify", "pair", out, "--from", 0, "--to", 1, "--domain", "plugin-class", "--max-leaves", 16)
    assert r.returncode in (0, 1, 2), r.stderr  # holds, violated or unknown: each is a decision made with it
    assert "plugin-class" in r.stdout
    assert set(mark.read_text().split()) == {"plugin-fn", "plugin-class"}
