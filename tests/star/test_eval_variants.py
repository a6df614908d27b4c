"""Evaluation variants (`run.eval_variants`): more evaluations beside each one, under other Commander
decision rules, on the same agent and episodes, leaving training exactly as it is."""
import json

import numpy as np
import pytest
import torch

from star.config import Config, ConfigError, parse_eval_variants
from star.report import group_table, late_collapse, summarize, variant_groups
from star.run import RunDir
from star.train import Trainer
from verify.run import load_goal_sequences, load_partition

from test_train import _cfg

VARIANTS = "stay: commander.in_goal_box=stay; avoid: commander.revisit=avoid, commander.untried=skip_eval"


def test_variants_are_read_with_each_keys_rule():
    got = parse_eval_variants(VARIANTS)
    assert got == {"stay": {"commander.in_goal_box": "stay"},
                   "avoid": {"commander.revisit": "avoid", "commander.untried": "skip_eval"}}
    assert parse_eval_variants(" ; ") == {}
    assert parse_eval_variants("strict: commander.restrict_greedy=false") == {
        "strict": {"commander.restrict_greedy": False}}


@pytest.mark.parametrize("text, says", [
    ("stay commander.in_goal_box=stay", "is not NAME: KEY=VALUE"),
    ("1st: commander.in_goal_box=stay", "is not NAME: KEY=VALUE"),
    ("a: commander.in_goal_box=stay; a: commander.revisit=back", "named twice"),
    ("a: commander.lr=0.5", "'commander.lr' is not a decision rule"),
    ("a: run.seed=3", "'run.seed' is not a decision rule"),
    ("a: commander.in_goal_box=maybe", "'maybe' is not allowed"),
    ("a: commander.in_goal_box", "is not KEY=VALUE"),
    ("a: ", "sets nothing"),
])
def test_bad_variants_are_refused_when_the_config_is_built(text, says):
    with pytest.raises(ConfigError, match="run.eval_variants") as e:
        Config.for_env("PointMaze-v0").override({"run.eval_variants": text})
    assert says in str(e.value)


def test_an_algorithm_without_a_commander_refuses_variants(tmp_path):
    with pytest.raises(ConfigError, match="hiro has no Commander"):
        Trainer(_cfg("hiro", **{"run.eval_variants": VARIANTS}), tmp_path / "run", progress=False, tensorboard=False)
    assert not (tmp_path / "run").exists()


def test_decision_rules_switch_the_greedy_choice_and_come_back(tmp_path):
    tr = Trainer(_cfg(), tmp_path / "run", progress=False, tensorboard=False)
    agent, stay = tr.agent, tr.cfg.override({"commander.in_goal_box": "stay"})
    c, g = agent.commander, 1
    other = next(b for b in range(c.n) if b != g)
    c.known[:] = 0
    c.q[g, c._g(g), :] = -5.0
    c.q[g, c._g(g), other] = -1.0   # with the paper's rule the goal's box is left for `other`
    assert c.greedy(g, g) == other
    with agent.decision_rules(stay):
        assert c.greedy(g, g) == g and agent.cfg.commander.in_goal_box == "stay"
    assert c.greedy(g, g) == other and agent.cfg is tr.cfg and c.cfg is tr.cfg.commander
    with pytest.raises(RuntimeError), agent.decision_rules(stay):
        raise RuntimeError("inside")
    assert c.cfg.in_goal_box == "choose"


def test_variants_leave_training_exactly_as_without_them(tmp_path):
    """Same seed with and without two variants: every column of the log the plain run writes and
    the final agent are the same (evaluation uses no RNG of the agent and learns nothing); the
    variants' columns and goal sequences are there, and `verify` still reads the run's files."""
    plain = Trainer(_cfg(steps=1500), tmp_path / "plain", progress=False, tensorboard=False).learn()
    var = Trainer(_cfg(steps=1500, **{"run.eval_variants": VARIANTS}), tmp_path / "var", progress=False,
                  tensorboard=False).learn()
    assert len(plain.rows) == len(var.rows) == 3
    for a, b in zip(plain.rows, var.rows):
        for k, v in a.items():
            if k.endswith("_s"):  # seconds
                continue
            assert b[k] == v or (v != v and b[k] != b[k]), (k, v, b[k])
        for name in ("stay", "avoid"):
            assert 0.0 <= b[f"success_{name}"] <= 1.0 and np.isfinite(b[f"eval_distance_{name}"])
    np.testing.assert_array_equal(plain.agent.commander.q, var.agent.commander.q)
    for p, q in zip(plain.agent.controller.td3.state_dict()["actor"].values(),
                    var.agent.controller.td3.state_dict()["actor"].values()):
        assert torch.equal(torch.as_tensor(p), torch.as_tensor(q))
    seqs = json.loads((tmp_path / "var" / "goal_sequences.json").read_text())
    assert set(seqs["variants"]) == {"stay", "avoid"} and len(seqs["variants"]["stay"]) == 1
    assert "variants" not in json.loads((tmp_path / "plain" / "goal_sequences.json").read_text())
    part = load_partition(tmp_path / "var" / "partition.json")
    assert len(load_goal_sequences(tmp_path / "var" / "goal_sequences.json", part)) == 1
    header = (tmp_path / "var" / "log.csv").read_text().splitlines()[0].split(",")
    assert {"success_stay", "eval_distance_stay", "success_avoid", "eval_distance_avoid"} <= set(header)
    summary = summarize(RunDir(tmp_path / "var"))
    assert set(summary["variants"]) == {"stay", "avoid"}
    assert summary["variants"]["stay"]["success"] == [r["success_stay"] for r in var.rows]
    assert "variants" not in summarize(RunDir(tmp_path / "plain"))
    groups = variant_groups([summary, summarize(RunDir(tmp_path / "plain"))])
    assert [g["evaluation"] for g in groups] == ["own", "avoid", "stay"]
    assert groups[0]["late"] == [summary["late"]] and groups[2]["late"] == [summary["variants"]["stay"]["late"]]
    assert "| PointMaze-v0 | STAR | stay | 0 |" in group_table(groups)


def test_a_late_collapse_is_the_last_fifth_below_the_middle_fifth():
    assert late_collapse([0, 0, 1, 1, 1, 1, 0, 0, 0, 0])
    assert not late_collapse([0, 0, 1, 1, 1, 1, 0, 0, 1, 1])
    assert not late_collapse([])


def test_star_eval_traces_an_episode_and_evaluates_under_another_rule(tmp_path, capsys):
    """`star eval RUN --trace --rule KEY=VALUE`: one line per Tutor window of the first episode,
    whose Commander targets are the episode's goal sequence; the success printed is the
    evaluation under the rule, equal to `evaluate` under `decision_rules` of that config."""
    from star.cli import main
    from star.train import evaluate, trace_episode

    tr = Trainer(_cfg(steps=600), tmp_path / "run", progress=False, tensorboard=False).learn()
    agent, env = tr.agent, tr.eval_env
    rows, last = trace_episode(agent, env, seed=123)
    assert len(rows) == last["steps"] // agent.l and [r["step"] for r in rows[:3]] == [0, agent.l, 2 * agent.l]
    assert [r["target"] for r in rows[:: agent.k // agent.l]] == agent.goal_sequence
    assert all(len(r["psi"]) == len(r["subgoal"]) == agent.d for r in rows)
    assert main(["eval", str(tmp_path / "run"), "--episodes", "2", "--trace", "--rule", "commander.retry=avoid"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == len(rows) + 2 and out[0].startswith("    0  psi (") and " -> G_" in out[0]
    assert out[-2].startswith("end of the traced episode: step 500")
    got = json.loads(out[-1])
    with agent.decision_rules(tr.cfg.override({"commander.retry": "avoid"})):
        want, dist, _ = evaluate(agent, env, 2, seed=20_000 + tr.cfg.run.seed)
    assert got["success"] == want and got["mean_final_distance"] == round(dist, 3)
    assert got["rules"] == {"commander.retry": "avoid"}
    for bad in ("tutor.lr=3", "commander.retry=sometimes", "retry"):
        assert main(["eval", str(tmp_path / "run"), "--rule", bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("star eval: error: --rule:")
