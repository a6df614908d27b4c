"""Condition (3) of Definition 3 read as the paper means it: the pairs are the high-level
trajectory's consecutive abstract states, (box holding psi(s) at decision t, box targeted for
the next k steps), from goal_sequences.json's "starts"; runs saved without them keep the older
reading (consecutive collapsed goals), and the audit says which it used.

The conftest run: unit boxes G_0..G_3 along x; G_i -> G_{i+1} and G_{i+1} -> G_i hold, G_0 -> G_3
is violated."""

import json

import pytest

from verify.cli import main

from tests.verify.conftest import write_run

# starts [1, 1, 2, 3], goals [0, 0, 3, 3]: from G_1 towards G_0 twice (one check), then from
# G_2 towards G_3, then staying in G_3 (the task goal's box: no transition). The older reading
# pairs the collapsed goals instead: 0 -> 3, which the state never made in one decision.
EPISODE = {"goals": [0, 0, 3, 3], "starts": [1, 1, 2, 3], "final_state_psi": [3.6, 0.5], "task_goal": [3.5, 0.5]}


def _audit(capsys, run, *extra):
    code = main(["audit", str(run), "--json", *extra])
    return code, json.loads(capsys.readouterr().out)


def _pairs(out):
    return [(c["pair"]["from"], c["pair"]["to"]) for c in out["checks"] if c["condition"] == 3]


def test_condition_3_checks_each_start_target_pair_of_the_decisions_once(tmp_path, forward_model, capsys):
    run = write_run(tmp_path / "run", forward_model, episodes=[EPISODE])
    code, out = _audit(capsys, run)
    assert _pairs(out) == [(1, 0), (2, 3)]
    assert out["condition_3_reading"] == "start_target"
    assert {c["reading"] for c in out["checks"] if c["condition"] == 3} == {"start_target"}
    assert [c["trajectory"] for c in out["checks"] if c["condition"] == 2] == [[0, 3]]  # condition 2: the goals
    assert code == 0 and all(c["verdict"] == "holds" for c in out["checks"])


def test_without_starts_the_older_reading_is_used_and_named(tmp_path, forward_model, capsys):
    old = {k: v for k, v in EPISODE.items() if k != "starts"}
    run = write_run(tmp_path / "old", forward_model, episodes=[old])
    code, out = _audit(capsys, run)
    assert _pairs(out) == [(0, 3)]
    assert out["condition_3_reading"] == "consecutive_goals"
    assert code == 1 and [c["verdict"] for c in out["checks"] if c["condition"] == 3] == ["violated"]
    assert main(["audit", str(run)]) == code
    summary = capsys.readouterr().out.strip().splitlines()[-1]
    assert summary.startswith("summary:") and "condition (3) on consecutive goals (no 'starts' saved" in summary


def test_human_summary_names_the_start_target_reading(tmp_path, forward_model, capsys):
    run = write_run(tmp_path / "run", forward_model, episodes=[EPISODE])
    main(["audit", str(run)])
    lines = capsys.readouterr().out.strip().splitlines()
    assert [l[:3] for l in lines[:-1]] == ["(1)", "(2)", "(3)", "(3)", "(4)"]
    assert "condition (3) on (start, target) of each Commander decision" in lines[-1]


@pytest.mark.parametrize("starts, fragment", [
    ([1, 1, 2], "3 starts for 4 goals"),
    ([1, 1, 2, 7], "start 7 is not a partition index"),
    ([1, 1.0, 2, 3], "start 1.0 is not a partition index"),
    ({"0": 1}, "'starts' must be a list"),
])
def test_malformed_starts_are_bad_input_naming_the_file(tmp_path, forward_model, capsys, starts, fragment):
    run = write_run(tmp_path / "run", forward_model, episodes=[{**EPISODE, "starts": starts}])
    assert main(["audit", str(run)]) == 3
    err = capsys.readouterr().err.strip()
    assert err.startswith("verify: error: ") and len(err.splitlines()) == 1
    assert "goal_sequences.json" in err and "episode 0" in err and fragment in err


def test_variant_audits_the_episodes_of_that_evaluation_variant(tmp_path, forward_model, capsys):
    # The run's own evaluation holds; its variant "far" went G_0 -> G_3 (violated): --variant reads
    # the variant's episodes, the default the run's own, and a variant the run lacks is bad input
    # naming the variants it has.
    far = {"goals": [3, 3], "starts": [0, 3], "final_state_psi": [3.6, 0.5], "task_goal": [3.5, 0.5]}
    run = write_run(tmp_path / "run", forward_model, episodes=[EPISODE])
    seqs = json.loads((run / "goal_sequences.json").read_text())
    (run / "goal_sequences.json").write_text(json.dumps({**seqs, "variants": {"far": [far]}}))
    code, out = _audit(capsys, run)
    assert code == 0 and _pairs(out) == [(1, 0), (2, 3)] and out["variant"] is None
    code, out = _audit(capsys, run, "--variant", "far")
    assert code == 1 and _pairs(out) == [(0, 3)] and out["variant"] == "far"
    assert [c["verdict"] for c in out["checks"] if c["condition"] == 3] == ["violated"]
    assert main(["audit", str(run), "--variant", "near"]) == 3
    err = capsys.readouterr().err.strip()
    assert "no evaluation variant 'near' (the run has: far)" in err and len(err.splitlines()) == 1
