"""verify soundness: clean campaigns exit 0; a violation is counted, saved, replayable, exit 1."""

import json

import pytest

import reach
from reach import Box
from verify.cli import main

from tests.verify.conftest import verify_cli


def test_campaign_on_the_registered_domains_is_clean():
    r = verify_cli("soundness", "--examples", 10, "--seed", 3, "--domain", "interval", "--domain", "deeppoly", "--json")
    assert r.returncode == 0, r.stdout + r.stderr
    stats = json.loads(r.stdout)["stats"]
    assert set(stats) == {"interval", "deeppoly"}
    assert all(s["examples"] == 10 and s["points"] > 0 and s["violations"] == 0 for s in stats.values())


def test_campaign_for_a_given_model_draws_boxes_only(run_dir, capsys):
    assert main(["soundness", "--model", str(run_dir / "forward_model.pt"), "--examples", "5", "--domain", "zonotope"]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[1].split()[:4] == ["zonotope", "5", out.splitlines()[1].split()[2], "0"]


@pytest.fixture
def unsound_domain():
    def shrunk(network, box, *, sound=True, dtype=None):
        b = reach.bounds(network, box, "interval")
        c, r = b.center, b.width / 2
        return Box(c - 0.5 * r, c + 0.5 * r)

    reach.register_domain("test-shrunk", shrunk)
    yield "test-shrunk"
    reach.DOMAINS.pop("test-shrunk")


def test_violations_are_counted_saved_and_replayed(unsound_domain, tmp_path, capsys):
    cases = tmp_path / "cases.json"
    assert main(["soundness", "--domain", unsound_domain, "--examples", "10", "--save", str(cases)]) == 1
    out = capsys.readouterr().out
    assert "violating cases saved to" in out
    saved = json.loads(cases.read_text())["cases"]
    assert saved and all(c["domain"] == unsound_domain and c["violation"] > 0 for c in saved)
    assert main(["soundness", "--replay", str(cases)]) == 1
    assert "violated" in capsys.readouterr().out


def test_replay_of_a_bad_file_is_bad_input(tmp_path, capsys):
    f = tmp_path / "x.json"
    f.write_text("[]")
    assert main(["soundness", "--replay", str(f)]) == 3
    assert "x.json: not a soundness case file" in capsys.readouterr().err
