"""Every hyperparameter of STAR and its baselines, in one typed config, with its source.

    cfg = Config.for_env("AntMaze-v0")             # the paper's values for that environment
    cfg = cfg.override({"commander.lr": 0.02})     # dotted keys, as on the CLI (--set)
    cfg = Config.from_file("my.toml", env_id=...)  # JSON or TOML, nested or dotted keys

`SOURCES` says where each default comes from: "paper Table N" is the appendix table of
star-iclr2024.tex, "paper App. X" its text, "reference code" the authors' code (see
shared/reference/STAR-REFERENCE.md), "ours" a value the paper does not give. Where paper and
code disagree the paper's value is the default and the code's is one setting away; the choices
are listed in docs/star.md.
"""
from __future__ import annotations

import dataclasses
import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["TD3Config", "TutorConfig", "CommanderConfig", "ForwardModelConfig", "RefineConfig", "HRACConfig",
           "SACConfig", "LessonConfig", "RunConfig", "Config", "SOURCES", "ConfigError"]


class ConfigError(ValueError):
    """A bad key or value in a config file or an override."""


@dataclass
class TD3Config:
    hidden: tuple[int, ...] = (300, 300)
    actor_lr: float = 1e-4
    critic_lr: float = 1e-3
    buffer_size: int = 200_000
    batch_size: int = 128
    tau: float = 0.005
    gamma: float = 0.99
    policy_freq: int = 1
    expl_noise: float = 1.0       # Gaussian exploration sigma, in action units
    policy_noise: float = 0.2     # target policy smoothing
    noise_clip: float = 0.5
    reward_scale: float = 1.0
    critic_loss: str = "mse"      # "mse" (TD3 paper) | "huber" (reference code)
    critic_weight_decay: float = 0.0  # reference code 1e-4
    updates_per_step: float = 1.0  # gradient updates per call of the level (Tutor: per decision)
    bf16: bool = False            # bfloat16 autocast for the update's matrix products (ours; AMX CPUs)


@dataclass
class TutorConfig(TD3Config):
    correction: bool = True           # HIRO's off-policy correction of sampled subgoals
    correction_samples: int = 8       # candidates = original + achieved + this many around the latter
    correction_dtype: str = "bfloat16"  # the candidates' scoring pass only ("float32" for exact)


@dataclass
class CommanderConfig:
    k: int = 30
    lr: float = 0.01
    gamma: float = 0.99
    epsilon_start: float = 0.99
    epsilon_min: float = 0.01
    epsilon_decay: float = 0.99995    # per decision, multiplicative (reference code)
    epsilon_schedule: str = "multiplicative"  # | "linear" (paper App. C.1: minus 1e-6 per decision)
    reward: str = "paper"             # "paper": max_{x in N(s)} r_ext(x, g*) | "code": best r_ext in window
    goal_conditioned: bool = True     # Q[start, partition of g*, target] (code) | Q[start, target]
    transfer: str = "paper"           # Q-table transfer on a split: "paper" | "code"
    restrict_exploration: bool = True  # random choices among the boxes known reachable (paper App. C.1)
    restrict_greedy: bool = True      # greedy choices too: "the Q-values are computed only on goals G_j that
                                      # G_i is known to reach" (paper App. C.1)
    avoid_no_reach: bool = True       # with no box known reachable, skip those found unreachable (ours)
    self_target: str = "goal_box"     # "goal_box": target the box it is in only when that holds g* (code)
                                      # | "always": any box, its own included
    goal_box_target: str = "goal"     # the goal's box as target: "goal": the Tutor (GARA's Controller) is
                                      # sent to g* +- 1 inside it (code) | "centre": its centre (paper Sec. 3.1)
    buffer_size: int = 100_000        # the Commander's transitions, which train F_k


@dataclass
class ForwardModelConfig:
    hidden: tuple[int, ...] = (32, 32)
    lr: float = 1e-3
    batch_size: int = 64
    epochs: int = 5
    min_updates: int = 0              # Adam steps per training round at least (whole epochs; 0: epochs only)
    min_pair_steps: int = 5000        # Commander steps on a pair before it is modelled
    max_samples_per_pair: int = 2048  # the most recent transitions of a pair used per episode
    stability_window: int = 10
    stability_sigma: float = 1.0      # per-transition MSE threshold (psi units^2); not given in the paper
    stability: str = "paper"          # "paper": last `window` errors < sigma | "code": last decrease < 1e-3


@dataclass
class RefineConfig:
    domain: str = "zonotope"          # Ai2 with zonotopes in the paper
    tau1: float = 0.7
    tau2: float = 0.01
    min_volume_ratio: float = 0.125   # paper Table 3; reference code 0.05
    max_depth: int = 10
    split: str = "smear"
    ratio_denominator: str = "reached"  # tau1 over V(R) (code) | "goal": over V(G_j) (paper text)
    max_boxes: int = 256              # stop refining past this many boxes (ours: bounds the Q-table)
    split_mode: str = "two"           # "two": G_i -> the part reaching G_j and the rest, each merged to few
                                      # boxes (paper Sec. 3.2; code merges) | "leaves": every leaf a box
    min_support: int = 1              # real transitions of the pair that start in the reaching part and end
                                      # in G_j, needed to split (code)
    reanalyse: bool = False           # analyse a decided pair again (False: each pair once, as the code)


@dataclass
class HRACConfig:
    hidden: tuple[int, ...] = (128, 128, 128, 128)
    embedding_dim: int = 32
    lr: float = 2e-4
    margin_pos: float = 1.0
    margin_neg: float = 1.2
    goal_loss_coeff: float = 20.0
    adjacency_steps: int = 10         # states within this many steps are adjacent
    train_every: int = 10_000         # env steps between adjacency-network training rounds
    train_batches: int = 25


@dataclass
class SACConfig:
    """One SAC level of LESSON (star.sac)."""
    hidden: tuple[int, ...] = (256, 256)
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    alpha: float = 0.2                # temperature; fixed unless learn_alpha
    learn_alpha: bool = False         # True: tune alpha toward entropy -target_entropy_scale * n_act
    alpha_lr: float = 3e-4
    target_entropy_scale: float = 1.0
    buffer_size: int = 200_000
    batch_size: int = 128
    tau: float = 0.005
    gamma: float = 0.99
    reward_scale: float = 1.0
    updates_per_step: float = 1.0     # gradient updates per call of the level (high: per decision)


@dataclass
class LessonConfig:
    """LESSON's representation phi and the latent subgoals (star.algos.lesson)."""
    c: int = 50                       # high-level period, and the hinge's step gap
    latent_dim: int = 2
    subgoal_bound: float = 20.0       # latent subgoals in [-bound, bound]^latent_dim (absolute)
    low_reward_scale: float = 0.1     # low-level reward -scale * ||g - phi(s')||
    phi_hidden: tuple[int, ...] = (100, 100)  # 3 linear layers: 100, 100, latent_dim
    phi_lr: float = 1e-4
    phi_batch_size: int = 100
    phi_warmup: int = 10_000          # env steps before phi is trained (then every step)
    phi_margin: float = 1.0           # hinge: max(0, margin - ||phi(s_t) - phi(s_t+c)||^2)
    phi_buffer_size: int = 200_000    # stored states (per step, with each episode's last state)
    phi_input: str = "full"           # "full" observation (reference) | "no_time": without its last dim, t * 0.001


@dataclass
class RunConfig:
    env_id: str = "AntMaze-v0"
    algo: str = "star"
    steps: int = 5_000_000
    seed: int = 0
    start_steps: int = 0              # random-action warm-up steps (ours; the paper uses none)
    eval_every: int = 5000
    eval_episodes: int = 5
    checkpoint_every: int = 50_000
    goal_sequence_episodes: int = 5   # evaluation episodes whose Commander goals are saved
    l: int = 10                       # the Tutor's (HIRO high level's) action period
    device: str = "cpu"
    threads: int = 1                  # torch threads: 1 is fastest for these small nets on a shared CPU
    flush_denormal: bool = True       # subnormal floats flushed to zero in training (docs/star.md)


@dataclass
class Config:
    run: RunConfig = field(default_factory=RunConfig)
    controller: TD3Config = field(default_factory=lambda: TD3Config(gamma=0.95))
    tutor: TutorConfig = field(default_factory=lambda: TutorConfig(reward_scale=0.1))
    commander: CommanderConfig = field(default_factory=CommanderConfig)
    forward_model: ForwardModelConfig = field(default_factory=ForwardModelConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    hrac: HRACConfig = field(default_factory=HRACConfig)
    lesson: LessonConfig = field(default_factory=LessonConfig)
    lesson_low: SACConfig = field(default_factory=SACConfig)
    lesson_high: SACConfig = field(default_factory=lambda: SACConfig(reward_scale=0.1))

    # ----------------------------------------------------------------------------- building
    @classmethod
    def for_env(cls, env_id: str, algo: str = "star") -> "Config":
        cfg = cls()
        cfg.run.env_id, cfg.run.algo = env_id, algo
        for key, (value, _src) in ENV_OVERRIDES.get(env_id, {}).items():
            cfg._set(key, value)
        return cfg

    def override(self, values: dict[str, Any]) -> "Config":
        """A copy with dotted (or nested-dict) keys replaced; values are coerced to the field's type."""
        new = Config.from_dict(self.to_dict())
        for key, value in _flatten(values).items():
            new._set(key, value)
        return new

    @classmethod
    def from_file(cls, path: str | Path, env_id: str | None = None, algo: str | None = None) -> "Config":
        """JSON or TOML (by suffix; else tried as JSON then TOML). Keys override the paper's
        per-env defaults of `env_id` (the file's run.env_id if not given)."""
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as e:
            raise ConfigError(f"cannot read config file {path}: {e.strerror}") from None
        try:
            data = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
        except (json.JSONDecodeError, tomllib.TOMLDecodeError) as e:
            raise ConfigError(f"{path}: not valid {'TOML' if path.suffix == '.toml' else 'JSON'}: {e}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: the top level must be a table/object, got {type(data).__name__}")
        flat = _flatten(data)
        env = env_id or flat.get("run.env_id", "AntMaze-v0")
        base = cls.for_env(env, algo or flat.get("run.algo", "star"))
        flat.pop("run.env_id", None)
        if algo:
            flat.pop("run.algo", None)
        return base.override(flat)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Config":
        cfg = cls()
        for key, value in _flatten(d).items():
            cfg._set(key, value)
        return cfg

    def sources(self) -> dict[str, str]:
        """Dotted key -> where its current value comes from."""
        env = ENV_OVERRIDES.get(self.run.env_id, {})
        defaults = Config.for_env(self.run.env_id, self.run.algo)
        out = {}
        for key, value in _flatten(self.to_dict()).items():
            if value != _get(defaults, key):
                out[key] = "user override"
            elif key in env:
                out[key] = env[key][1]
            else:
                out[key] = SOURCES.get(key, "ours")
        return out

    # ----------------------------------------------------------------------------- internals
    def _set(self, key: str, value: Any) -> None:
        section, _, name = key.partition(".")
        obj = getattr(self, section, None)
        if obj is None or not name or not dataclasses.is_dataclass(obj):
            raise ConfigError(f"unknown config key {key!r}; sections: {', '.join(f.name for f in dataclasses.fields(self))}")
        fields = {f.name: f for f in dataclasses.fields(obj)}
        if name not in fields:
            raise ConfigError(f"unknown config key {key!r}; {section} has: {', '.join(fields)}")
        setattr(obj, name, _coerce(key, fields[name].type, value))


def _coerce(key: str, typ: Any, value: Any) -> Any:
    typ = typ if isinstance(typ, str) else getattr(typ, "__name__", str(typ))
    try:
        if typ == "bool":
            if isinstance(value, str):
                if value.lower() not in ("true", "false", "1", "0"):
                    raise ValueError
                return value.lower() in ("true", "1")
            return bool(value)
        if typ == "int":
            f = float(value)
            if f != int(f):
                raise ValueError
            return int(f)  # "5e6" is an int on the command line
        if typ == "float":
            return float(value)
        if typ == "str":
            return str(value)
        if typ.startswith("tuple"):
            if isinstance(value, str):
                value = [v for v in value.replace("(", "").replace(")", "").split(",") if v.strip()]
            return tuple(int(v) for v in value)
    except (TypeError, ValueError):
        raise ConfigError(f"config key {key!r}: cannot read {value!r} as {typ}") from None
    return value


def _flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _get(cfg: Config, key: str) -> Any:
    section, _, name = key.partition(".")
    return getattr(getattr(cfg, section), name)


T1, T2, T3 = "paper Table 1", "paper Table 2", "paper Table 3"
SOURCES: dict[str, str] = {
    **{f"{lvl}.{k}": T1 for lvl in ("controller", "tutor")
       for k in ("actor_lr", "critic_lr", "buffer_size", "batch_size", "tau", "policy_freq",
                 "gamma", "expl_noise", "reward_scale")},
    **{f"{lvl}.{k}": "reference code (HRAC TD3)" for lvl in ("controller", "tutor")
       for k in ("hidden", "policy_noise", "noise_clip")},
    **{f"{lvl}.critic_loss": "TD3 paper (code: huber)" for lvl in ("controller", "tutor")},
    **{f"{lvl}.critic_weight_decay": "TD3 paper (code: 1e-4)" for lvl in ("controller", "tutor")},
    "run.l": T1, "commander.k": "paper App. C.1", "commander.lr": "paper App. C.1",
    "commander.gamma": "reference code", "commander.epsilon_start": "paper App. C.1",
    "commander.epsilon_min": "paper App. C.1", "commander.epsilon_decay": "reference code",
    "commander.epsilon_schedule": "reference code (paper: linear)",
    "commander.reward": "paper Sec. 3.1", "commander.goal_conditioned": "reference code",
    "commander.transfer": "paper App. C.2", "commander.restrict_exploration": "paper App. C.1",
    "commander.restrict_greedy": "paper App. C.1", "commander.avoid_no_reach": "ours",
    "commander.self_target": "reference code", "commander.goal_box_target": "reference code (paper: centre)",
    "refine.split_mode": "paper Sec. 3.2 (reaching part and rest; merged as the code does)",
    "refine.min_support": "reference code", "refine.reanalyse": "reference code (each pair once)",
    "commander.buffer_size": "paper App. C.1",
    "forward_model.hidden": "paper App. C.3", "forward_model.lr": T2,
    "forward_model.batch_size": T2, "forward_model.epochs": T2, "forward_model.min_pair_steps": T2,
    "forward_model.min_updates": "ours (0: the paper's epochs alone)",
    "forward_model.stability_window": "paper App. B", "forward_model.stability": "paper App. B",
    "refine.domain": "paper Sec. 3.2 (Ai2, zonotopes)", "refine.tau1": T3, "refine.tau2": T3,
    "refine.min_volume_ratio": T3, "refine.split": "reference code (ReluVal smear)",
    "refine.ratio_denominator": "reference code (paper App. D writes V(G_j))",
    **{f"hrac.{k}": "reference code (HRAC)" for k in ("hidden", "embedding_dim", "lr", "margin_pos",
                                                     "margin_neg", "goal_loss_coeff", "adjacency_steps")},
    **{f"{lvl}.{k}": "LESSON code (STAR-REFERENCE.md)" for lvl in ("lesson_low", "lesson_high")
       for k in ("hidden", "actor_lr", "critic_lr", "alpha", "tau", "gamma", "batch_size")},
    **{f"{lvl}.learn_alpha": "LESSON code (fixed alpha 0.2)" for lvl in ("lesson_low", "lesson_high")},
    **{f"lesson.{k}": "LESSON code (STAR-REFERENCE.md)" for k in (
        "c", "latent_dim", "subgoal_bound", "low_reward_scale", "phi_hidden", "phi_lr", "phi_batch_size",
        "phi_margin")},
    "lesson_high.reward_scale": "ours (as tutor.reward_scale, paper Table 1's 0.1 for HIRO's high level)",
    "lesson.phi_warmup": "ours (LESSON code: 'after a warm-up', length not in STAR-REFERENCE.md)",
    "lesson.phi_input": "LESSON code (full observation)",
    "tutor.correction": "paper App. B (HIRO)", "tutor.correction_samples": "reference code (HIRO)",
    "run.steps": "paper Fig. 2 (5M)", "run.eval_every": "reference code",
    "run.eval_episodes": "reference code",
}

_POINT_SRC = "ours: point twin (short budgets, action range 1)"
_POINT = {
    "controller.expl_noise": (0.2, _POINT_SRC),
    "controller.hidden": ((64, 64), _POINT_SRC),
    "tutor.hidden": ((64, 64), _POINT_SRC),
    "run.steps": (200_000, _POINT_SRC),
    "run.eval_every": (5000, _POINT_SRC),
    "run.start_steps": (2000, _POINT_SRC),
    "forward_model.min_pair_steps": (50, _POINT_SRC),
    "forward_model.stability_sigma": (25.0, _POINT_SRC + "; a transition's squared error per coordinate "
                                      "under 25, i.e. RMS 5 per coordinate (the success radius), 5 sqrt(d) in norm"),
    "forward_model.epochs": (3, _POINT_SRC),
    "forward_model.min_updates": (240, "ours: point twin; the paper's 3-5 epochs at batch 64 over its >= 5000 "
                                  "transitions per pair are >= 235 Adam steps a round, the twin's 50 give 3"),
    "commander.epsilon_decay": (0.995, _POINT_SRC),
    "commander.lr": (0.1, _POINT_SRC),
    "hrac.train_every": (5000, _POINT_SRC),
    "lesson_low.hidden": ((64, 64), _POINT_SRC),
    "lesson_high.hidden": ((64, 64), _POINT_SRC),
    "lesson.phi_warmup": (2000, _POINT_SRC),
}
ENV_OVERRIDES: dict[str, dict[str, tuple[Any, str]]] = {
    "AntMaze-v0": {},
    "AntMazeCam-v0": {},
    "AntFall-v0": {
        "commander.lr": (0.005, "paper App. C.1"),
        "tutor.reward_scale": (1.0, T1),
        "forward_model.min_pair_steps": (10_000, T2),
    },
    "PointMaze-v0": dict(_POINT),
    "PointMazeCam-v0": dict(_POINT),
    "PointFall-v0": {**_POINT, "commander.lr": (0.05, _POINT_SRC), "tutor.reward_scale": (1.0, T1)},
}
