"""Every config value is checked when the config is built, from any source, before step 1."""
import dataclasses
import json

import pytest

import envs
import reach
from reach.bab import RATIO_DENOMINATORS, SPLITS
from star.algos import ALGOS
from star.cli import main
from star.train import Trainer
from star.config import (CROSS_RULES, RULES, CommanderConfig, Config, ConfigError, ForwardModelConfig, Number,
                         OneOf, RunConfig)

TRAIN = ["train", "--env", "PointMaze-v0", "--steps", "1000", "--no-progress"]
TRAIN_NO_STEPS = ["train", "--env", "PointMaze-v0", "--no-progress"]  # --steps would override --set run.steps

# (key, a bad value as typed after --set, a fragment of what the message says is allowed)
BAD = [
    ("forward_model.stability", "papr", "paper, code"),
    ("refine.domain", "typo", "zonotope"),
    ("refine.split", "widest", "smear"),
    ("refine.split_mode", "three", "two, leaves"),
    ("refine.ratio_denominator", "box", "reached, goal"),
    ("controller.critic_loss", "l1", "mse, huber"),
    ("tutor.correction_dtype", "float16", "bfloat16, float32"),
    ("commander.epsilon_schedule", "cosine", "multiplicative, linear"),
    ("commander.reward", "dense", "paper, code"),
    ("commander.transfer", "none", "paper, code"),
    ("commander.self_target", "never", "goal_box, always"),
    ("commander.revisit", "never", "allow, avoid, back"),
    ("commander.goal_box_target", "center", "goal, centre"),
    ("commander.initial_cuts", "x=-4,30", "must start at -4 and end at 20"),
    ("commander.initial_cuts", "z=0,1", "not a psi dimension of PointMaze-v0; its dimensions: x, y"),
    ("commander.initial_cuts", "x=-4,8,8,20", "increasing"),
    ("lesson.phi_input", "partial", "full, no_time"),
    ("run.algo", "ppo", "lesson"),
    ("run.env_id", "CartPole-v1", "PointMaze-v0"),
    ("run.device", "gpu", "cuda:N"),
    ("commander.epsilon_start", "-1", "[0, 1]"),
    ("commander.epsilon_min", "1.5", "[0, 1]"),
    ("commander.epsilon_decay", "5", "(0, 1]"),
    ("commander.epsilon_decay", "0", "(0, 1]"),
    ("commander.lr", "-3", "(0, 1]"),
    ("controller.actor_lr", "0", "> 0"),
    ("forward_model.lr", "-0.001", "> 0"),
    ("tutor.gamma", "1", "[0, 1)"),
    ("controller.tau", "0", "(0, 1]"),
    ("refine.tau1", "7", "(0, 1]"),
    ("refine.tau2", "1", "[0, 1)"),
    ("refine.min_volume_ratio", "0", "(0, 1]"),
    ("run.steps", "nan", "[1, 10000000000]"),
    ("run.steps", "inf", "[1, 10000000000]"),
    ("run.steps", "1e30", "[1, 10000000000]"),
    ("run.steps", "12345678901", "[1, 10000000000]"),
    ("run.steps", "0", "[1, 10000000000]"),
    ("run.steps", "2.5", "whole number"),
    ("run.threads", "0", ">= 1"),
    ("run.start_steps", "-1", ">= 0"),
    ("run.seed", "-1", "[0, "),
    ("controller.batch_size", "0", ">= 1"),
    ("forward_model.min_updates", "-5", ">= 0"),
    ("controller.critic_weight_decay", "-0.0001", ">= 0"),
    ("forward_model.stability_sigma", "nan", "finite"),
    ("controller.expl_noise", "inf", "finite"),
    ("controller.hidden", "64,0", "layer widths >= 1"),
    ("tutor.hidden", "64,nan", "layer widths >= 1"),
    ("refine.reanalyse", "maybe", "true or false"),
]


def _message(key, value):
    with pytest.raises(ConfigError) as e:
        Config.for_env("PointMaze-v0").override({key: value})
    return str(e.value)


def _numeric_keys(whole):
    cfg = Config()
    for part in dataclasses.fields(cfg):
        obj = getattr(cfg, part.name)
        for f in dataclasses.fields(obj):
            if f.type == ("int" if whole else "float"):
                yield f"{part.name}.{f.name}"


# ----------------------------------------------------------------------------- the table
def test_every_field_of_every_section_has_exactly_one_rule():
    for part in dataclasses.fields(Config):
        obj = getattr(Config(), part.name)
        assert set(RULES[type(obj)]) == {f.name for f in dataclasses.fields(obj)}, part.name


def test_every_default_config_of_every_env_and_algo_validates():
    assert set(envs.ENV_IDS) == set(envs.ORACLES)
    for env_id in envs.ENV_IDS:
        for algo in ALGOS:
            cfg = Config.for_env(env_id, algo)
            assert Config.from_dict(cfg.to_dict()).to_dict() == cfg.to_dict()
            assert Config.from_dict(json.loads(json.dumps(cfg.to_dict()))).to_dict() == cfg.to_dict()
            cfg.sources()
    assert Config().validate().to_dict() == Config().to_dict()


def test_validation_changes_no_value():
    cfg = Config.for_env("PointFall-v0", "lesson")
    assert cfg.validate().to_dict() == Config.for_env("PointFall-v0", "lesson").to_dict()


# ----------------------------------------------------------------------------- bad values
@pytest.mark.parametrize("key,value,allowed", BAD)
def test_a_bad_value_is_rejected_naming_key_value_and_what_is_allowed(key, value, allowed):
    msg = _message(key, value)
    assert key in msg and value.split(",")[-1] in msg and allowed in msg, msg
    assert "\n" not in msg


@pytest.mark.parametrize("key", list(_numeric_keys(whole=True)))
def test_an_int_field_given_nan_or_inf_is_a_config_error(key):
    for value in ("nan", "inf", "-inf", float("nan"), float("inf")):
        msg = _message(key, value)
        assert key in msg and "whole number" in msg, msg


@pytest.mark.parametrize("key", list(_numeric_keys(whole=False)))
def test_a_float_field_given_nan_or_inf_is_a_config_error(key):
    for value in ("nan", "inf", "-inf"):
        msg = _message(key, value)
        assert key in msg and "finite" in msg, msg


def test_epsilon_min_above_epsilon_start_is_rejected_naming_both():
    msg = _message("commander.epsilon_start", "0.005")  # the default epsilon_min is 0.01
    assert "commander.epsilon_min" in msg and "commander.epsilon_start" in msg and "0.005" in msg, msg
    assert CROSS_RULES


def test_cross_field_rules_are_checked_after_all_overrides_are_applied():
    cfg = Config.for_env("PointMaze-v0").override({"commander.epsilon_start": 0.005, "commander.epsilon_min": 0.001})
    assert (cfg.commander.epsilon_start, cfg.commander.epsilon_min) == (0.005, 0.001)


def test_a_rejected_override_leaves_the_original_unchanged():
    cfg = Config.for_env("PointMaze-v0")
    before = cfg.to_dict()
    with pytest.raises(ConfigError):
        cfg.override({"commander.lr": 0.5, "refine.tau1": 7})
    assert cfg.to_dict() == before


def test_a_config_built_directly_is_checked_by_validate():
    with pytest.raises(ConfigError, match="commander.epsilon_decay"):
        Config(commander=CommanderConfig(epsilon_decay=5)).validate()
    with pytest.raises(ConfigError, match="forward_model.hidden"):
        Config(forward_model=ForwardModelConfig(hidden=())).validate()
    with pytest.raises(ConfigError, match="run.steps"):
        Config(run=RunConfig(steps=1.5)).validate()


def test_from_dict_rejects_bad_values_as_resume_reads_them():
    d = Config.for_env("PointMaze-v0").to_dict()
    for section, name, value in [("refine", "domain", "typo"), ("commander", "epsilon_decay", 5),
                                 ("run", "steps", float("inf")), ("run", "steps", 1e30),
                                 ("forward_model", "hidden", [32, 0])]:
        bad = json.loads(json.dumps(d))
        bad[section][name] = value
        with pytest.raises(ConfigError, match=f"{section}.{name}"):
            Config.from_dict(bad)


def test_an_unknown_env_is_rejected_by_for_env():
    with pytest.raises(ConfigError, match="run.env_id.*'Nope-v0'"):
        Config.for_env("Nope-v0")
    with pytest.raises(ConfigError, match="run.algo.*'ppo'"):
        Config.for_env("PointMaze-v0", "ppo")


# ----------------------------------------------------------------------------- good values
GOOD = {
    "commander.epsilon_start": "1", "commander.epsilon_min": "0", "commander.epsilon_decay": "1",
    "commander.lr": "1", "commander.gamma": "0", "controller.tau": "1", "tutor.gamma": "0.999",
    "refine.tau1": "1", "refine.tau2": "0", "refine.min_volume_ratio": "1", "refine.max_depth": "0",
    "run.steps": "1e10", "run.start_steps": "0", "run.device": "cuda:1", "run.seed": "0",
    "forward_model.min_updates": "0", "controller.critic_weight_decay": "1e-4", "controller.hidden": "8",
    "tutor.correction_samples": "0", "refine.reanalyse": "true", "lesson.phi_input": "no_time",
    "run.eval_every": str(10**9), "controller.expl_noise": "0",
}


def test_good_values_including_the_ends_of_each_range_pass():
    cfg = Config.for_env("PointMaze-v0").override(GOOD)
    assert cfg.run.steps == 10**10 and cfg.controller.hidden == (8,) and cfg.refine.tau2 == 0.0
    assert Config.for_env("PointMaze-v0").override({"run.steps": "5e6"}).run.steps == 5_000_000


def test_every_listed_name_is_accepted():
    cfg = Config()
    for part in dataclasses.fields(cfg):
        obj = getattr(cfg, part.name)
        for name, rule in RULES[type(obj)].items():
            if isinstance(rule, OneOf):
                for choice in rule.choices():
                    Config.for_env("PointMaze-v0").override({f"{part.name}.{name}": choice})
    assert set(RULES[type(cfg.refine)]["split"].choices()) == set(SPLITS)
    assert set(RULES[type(cfg.refine)]["ratio_denominator"].choices()) == set(RATIO_DENOMINATORS)
    assert set(RULES[type(cfg.refine)]["domain"].choices()) == set(reach.DOMAINS)


def test_a_domain_registered_later_is_accepted_by_name():
    name = "test-config-validation-domain"
    with pytest.raises(ConfigError):
        Config().override({"refine.domain": name})
    reach.register_domain(name, lambda network, box, **kw: None)
    try:
        assert Config().override({"refine.domain": name}).refine.domain == name
    finally:
        del reach.DOMAINS[name]


def test_number_rules_describe_their_range():
    assert Number(0, 1, lo_open=True).allowed() == "a finite number in (0, 1]"
    assert Number(1, whole=True).allowed() == "a whole number >= 1"


# ----------------------------------------------------------------------------- the CLI
@pytest.fixture
def no_training(monkeypatch):
    """A CLI test fails fast, instead of training, if a bad value gets through."""
    def refuse(*args, **kwargs):
        raise AssertionError("training started: the bad value was not rejected")
    monkeypatch.setattr(Trainer, "__init__", refuse)


def _one_line_error(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


@pytest.mark.parametrize("key,value,allowed", BAD)
def test_cli_set_of_a_bad_value_exits_2_before_training(no_training, tmp_path, capsys, key, value, allowed):
    out = tmp_path / "run"
    assert main([*(TRAIN_NO_STEPS if key == "run.steps" else TRAIN), "--out", str(out), "--set", f"{key}={value}"]) == 2
    line = _one_line_error(capsys)
    assert key in line and value.split(",")[-1] in line and allowed in line, line
    assert not out.exists()


@pytest.mark.parametrize("steps", ["nan", "inf", "1e30", "0", "-5", "2.5", "many"])
def test_cli_steps_flag_rejects_non_positive_or_non_finite_counts(no_training, tmp_path, capsys, steps):
    out = tmp_path / "run"
    assert main(["train", "--env", "PointMaze-v0", "--steps", steps, "--out", str(out)]) == 2
    line = _one_line_error(capsys)
    assert "--steps" in line and "run.steps" in line and steps in line, line
    assert not out.exists()


def test_cli_domain_flag_is_checked_by_the_same_rule(no_training, tmp_path, capsys):
    assert main([*TRAIN, "--out", str(tmp_path / "run"), "--domain", "typo"]) == 2
    line = _one_line_error(capsys)
    assert "--domain" in line and "'typo'" in line and "zonotope" in line, line


def test_cli_negative_seed_is_rejected(no_training, tmp_path, capsys):
    assert main([*TRAIN, "--out", str(tmp_path / "run"), "--seed", "-1"]) == 2
    assert "run.seed" in _one_line_error(capsys)


@pytest.mark.parametrize("text,key,shown", [
    ('[refine]\ndomain = "typo"\n', "refine.domain", "'typo'"),
    ("[commander]\nepsilon_decay = 5\n", "commander.epsilon_decay", "5"),
    ("[commander]\nepsilon_start = 0.001\n", "commander.epsilon_start", "0.001"),
    ("[run]\nsteps = inf\n", "run.steps", "inf"),
    ("[run]\nsteps = 1e30\n", "run.steps", "1e+30"),
    ("[run]\nsteps = 0\n", "run.steps", "0"),
    ("[forward_model]\nhidden = [32, 0]\n", "forward_model.hidden", "(32, 0)"),
    ("[forward_model]\nstability = \"papr\"\n", "forward_model.stability", "'papr'"),
])
def test_a_bad_value_in_a_toml_file_exits_2_naming_file_key_and_value(no_training, tmp_path, capsys, text, key, shown):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=key):
        Config.from_file(f, env_id="PointMaze-v0")
    out = tmp_path / "run"
    assert main([*TRAIN, "--out", str(out), "--config", str(f)]) == 2
    line = _one_line_error(capsys)
    assert str(f) in line and key in line and shown in line, line
    assert not out.exists()


def test_an_unreadable_config_file_still_exits_3(no_training, tmp_path, capsys):
    assert main([*TRAIN, "--out", str(tmp_path / "run"), "--config", str(tmp_path / "missing.toml")]) == 3
    assert "cannot read config file" in _one_line_error(capsys)


def test_a_good_toml_file_builds_a_valid_config(tmp_path):
    f = tmp_path / "good.toml"
    f.write_text('[commander]\nepsilon_schedule = "linear"\nepsilon_min = 0.0\n[refine]\nsplit = "sb"\n')
    cfg = Config.from_file(f, env_id="PointMaze-v0")
    assert (cfg.commander.epsilon_schedule, cfg.refine.split) == ("linear", "sb")


def test_resume_of_a_run_whose_config_json_holds_a_bad_value_fails_in_one_line(no_training, tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    d = Config.for_env("PointMaze-v0").to_dict()
    d["refine"]["domain"] = "typo"
    (run / "config.json").write_text(json.dumps({"config": d, "sources": {}}))
    assert main(["train", "--resume", str(run), "--no-progress"]) == 3
    line = _one_line_error(capsys)
    assert "refine.domain" in line and "'typo'" in line, line


def test_resume_with_bad_steps_exits_2_before_reading_the_run(no_training, tmp_path, capsys):
    assert main(["train", "--resume", str(tmp_path / "nowhere"), "--steps", "inf"]) == 2
    assert "run.steps" in _one_line_error(capsys)


@pytest.mark.parametrize("name, text", [("deep.json", "[" * 100_000), ("deep.toml", "a = " + "[" * 100_000)])
def test_a_deeply_nested_config_file_is_a_bad_file_not_a_recursion_error(tmp_path, capsys, name, text):
    from star.cli import main
    p = tmp_path / name
    p.write_text(text)
    assert main(["train", "--env", "PointMaze-v0", "--config", str(p), "--out", str(tmp_path / "run")]) == 3
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1 and "nested too deeply" in err
    assert not (tmp_path / "run").exists()
