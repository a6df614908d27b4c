"""Every hyperparameter of STAR and its baselines, in one typed config, with its source.

    cfg = Config.for_env("AntMaze-v0")             # the paper's values for that environment
    cfg = cfg.override({"commander.lr": 0.02})     # dotted keys, as on the CLI (--set)
    cfg = Config.from_file("my.toml", env_id=...)  # JSON or TOML, nested or dotted keys

`SOURCES` says where each default comes from: "paper Table N" is an appendix table of the
paper (Zadem, Mover and Nguyen, "Reconciling Spatial and Temporal Abstractions for Goal
Representation", ICLR 2024), "paper App. X" its text, "reference code" the authors' public code,
"LESSON code" that of Li et al. (ICLR 2021), "ours" a value the paper does not give. Where paper and
code disagree the paper's value is the default and the code's is one setting away; the choices
are listed in docs/star.md.

Every value is checked against its rule in `RULES` (allowed names, numeric ranges) and the rules
between fields in `CROSS_RULES` by `Config.validate`, which every builder above calls last: a
typo or an out-of-range value is a `ConfigError` naming the key, the value and what is allowed,
before step 1.
"""
from __future__ import annotations

import dataclasses
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

try:  # Python 3.11+; on 3.10 the same parser from PyPI (a dependency there, see pyproject.toml)
    import tomllib
except ModuleNotFoundError:
    import tomli as tomllib

from reach.bab import RATIO_DENOMINATORS, SPLITS
from reach.files import json_loads

__all__ = ["TD3Config", "TutorConfig", "CommanderConfig", "ForwardModelConfig", "RefineConfig", "HRACConfig",
           "SACConfig", "LessonConfig", "RunConfig", "Config", "SOURCES", "RULES", "CROSS_RULES", "read_value",
           "read_table", "parse_assignments", "ConfigError", "ConfigFileError"]


class ConfigError(ValueError):
    """A bad key or value in a config file or an override."""


class ConfigFileError(ConfigError):
    """A config file that cannot be read or parsed (its keys and values are not the problem)."""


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
    relabel: float = 0.0              # STAR: share of each batch given another target box (star.tutor)
    context: str = "absolute"         # STAR: the target box as (lower, upper) or as "relative" to psi(s)
    clip_subgoal: bool = False        # psi(s) + the Tutor's offset clipped to the psi box before the Controller
                                      # sees it (ours; False: the paper's subgoal, which may lie beyond a wall)


@dataclass
class CommanderConfig:
    k: int = 30
    lr: float = 0.01
    step_size: str = "constant"       # Q-learning step: "constant": lr (paper) | "visits": max(lr, 1/n) at
                                      # an entry's n-th update (a sample mean until 1/n falls to lr; ours)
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
    unoccupied_targets: str = "skip_eval"  # "skip": never target a box no decision began or ended in (ours) |
                                      # "skip_eval" (default): so in evaluation only | "allow": any box (paper)
    revisit: str = "avoid_eval"       # "avoid": never target a box this episode's trajectory already left
                                      # (the goal's box excepted; Definition 3's condition 2; ours) | "back":
                                      # never the box it left last | "avoid_eval" (default), "back_eval": so
                                      # in evaluation only | "allow": any box (paper)
    retry: str = "avoid_eval"         # "avoid": never target again from a box a target whose window, begun
                                      # there this episode, ended there (the goal's box excepted; ours) |
                                      # "avoid_eval" (default): so in evaluation only | "allow": any (paper)
    self_target: str = "goal_box"     # "goal_box": target the box it is in only when that holds g* (code)
                                      # | "always": any box, its own included
    in_goal_box: str = "choose"       # from the goal's box: "choose" any target (paper) | "stay": the goal's
                                      # box only (ours) | "stay_eval": so in evaluation only
    untried: str = "value"            # greedy choice: "value": an entry never updated counts with its initial 0
                                      # (paper) | "skip": only updated entries, where any | "skip_eval": so
                                      # in evaluation only (ours)
    reach_check: str = "none"         # "forward": only targets F_k predicts the decision's own psi reaches in k
                                      # steps (F_k(psi, G_j) in G_j: Definition 3's condition 3 at that state),
                                      # where any is, once F_k is trained (ours) | "forward_eval": so in
                                      # evaluation only | "none": no such check (paper)
    goal_box_target: str = "goal"     # the goal's box as target: "goal": the Tutor (GARA's Controller) is
                                      # sent to g* +- 1 inside it (code) | "centre": its centre (paper Sec. 3.1)
    last_leg: str = "direct_eval"     # the goal's box as target: "tutor": the Tutor picks the Controller's
                                      # subgoal (paper) | "direct": g* itself (its offset the Tutor's action),
                                      # where g* is within the Tutor's subgoal range of psi(s) (ours) |
                                      # "direct_eval" (default): so in evaluation only
    bonus: float = 10.0               # training's greedy choice maximises Q + bonus / sqrt(1 + n), n the entry's
                                      # updates (count-based optimism, ours; per-decision rewards are -1..-15
                                      # on the twins); 0: plain Q (paper); evaluation and the bootstrap read Q
                                      # alone
    sibling_init: str = "bellman"     # a split's children's values toward each other (the paper leaves them
                                      # unset): "bellman": r(child') + gamma max_j Q(G_i, j) over G_i's updated
                                      # entries (ours) | "self": G_i's own entry toward G_i (never updated, so 0,
                                      # which beats every real value; the default before this option)
    buffer_size: int = 100_000        # the Commander's transitions, which train F_k
    replay: int = 0                   # Q-learning updates on past decisions after each decision (0: online
                                      # only, paper; ours)
    replay_size: int = 20_000         # the past decisions kept for `replay`
    initial_cuts: str = ""            # the initial partition's grid per psi dim, e.g. "x=-4,4,12; y=-4,8,20"
                                      # (ends = the psi box's); "": the env's own (envs/spec.py)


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
    eval_variants: str = ""           # more evaluations beside each one, with other Commander decision rules:
                                      # "NAME: KEY=VALUE, ...; NAME: ..." (keys: EVAL_VARIANT_KEYS; ours)
    l: int = 10                       # the Tutor's (HIRO high level's) action period
    device: str = "cpu"
    threads: int = 1                  # torch threads: 1 is fastest for these small nets on a shared CPU
    flush_denormal: bool = True       # subnormal floats flushed to zero in training (docs/star.md)


# ----------------------------------------------------------------------------- the rules
# What each field allows, checked by `Config.validate`. Ranges follow what a field means (a
# probability in [0, 1], a discount in [0, 1), a rate > 0, a count >= 1 where 0 would silently
# do nothing, >= 0 where 0 means "none"); where its meaning gives no bound the rule asks only
# for a finite number. Names that a registry owns (domains, algorithms, env ids) are read from
# it when the check runs, so that a domain registered with `reach.register_domain` is accepted.

@dataclass(frozen=True)
class OneOf:
    """A name from `names`: a tuple, or a function that reads a registry when the check runs.
    `why(value)`, if given, says in words why a value is not allowed (a registry's own reason)."""
    names: tuple[str, ...] | Callable[[], Iterable[str]]
    why: Callable[[Any], str] | None = None

    def choices(self) -> tuple[str, ...]:
        return tuple(self.names()) if callable(self.names) else self.names

    def ok(self, value: Any) -> bool:
        return isinstance(value, str) and value in self.choices()

    def allowed(self) -> str:
        return "one of " + ", ".join(self.choices())


@dataclass(frozen=True)
class Number:
    """A finite number (a whole one if `whole`) in [lo, hi], each end open if asked."""
    lo: float = -math.inf
    hi: float = math.inf
    lo_open: bool = False
    hi_open: bool = False
    whole: bool = False

    def ok(self, value: Any) -> bool:
        if isinstance(value, bool) or not isinstance(value, int if self.whole else (int, float)):
            return False
        if isinstance(value, float) and not math.isfinite(value):
            return False
        return ((value > self.lo if self.lo_open else value >= self.lo)
                and (value < self.hi if self.hi_open else value <= self.hi))

    def allowed(self) -> str:
        kind = "a whole number" if self.whole else "a finite number"
        lo, hi = _num(self.lo), _num(self.hi)
        if self.lo > -math.inf and self.hi < math.inf:
            return f"{kind} in {'(' if self.lo_open else '['}{lo}, {hi}{')' if self.hi_open else ']'}"
        if self.lo > -math.inf:
            return f"{kind} {'>' if self.lo_open else '>='} {lo}"
        if self.hi < math.inf:
            return f"{kind} {'<' if self.hi_open else '<='} {hi}"
        return kind


@dataclass(frozen=True)
class Layers:
    """Hidden layer widths: a non-empty tuple of whole numbers >= 1."""

    def ok(self, value: Any) -> bool:
        return (isinstance(value, tuple) and len(value) > 0
                and all(isinstance(h, int) and not isinstance(h, bool) and h >= 1 for h in value))

    def allowed(self) -> str:
        return "one or more layer widths >= 1, e.g. 64,64"


@dataclass(frozen=True)
class Flag:
    def ok(self, value: Any) -> bool:
        return isinstance(value, bool)

    def allowed(self) -> str:
        return "true or false"


@dataclass(frozen=True)
class Matches:
    """A string matching `pattern` in full."""
    pattern: str
    description: str

    def ok(self, value: Any) -> bool:
        return isinstance(value, str) and re.fullmatch(self.pattern, value) is not None

    def allowed(self) -> str:
        return self.description


Rule = OneOf | Number | Layers | Flag | Matches


def _num(x: float) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


def _domains() -> list[str]:
    import reach
    return sorted(reach.DOMAINS)


def _why_not_a_domain(value: Any) -> str:
    import reach
    return reach.DOMAINS.unknown(value) if isinstance(value, str) else f"{value!r} is not a domain name"


def _algos() -> list[str]:
    from .algos import ALGOS  # here, not at the top: star.algos imports this module
    return list(ALGOS)


def _env_ids() -> list[str]:
    from envs.spec import ORACLES
    return list(ORACLES)


FINITE = Number()
NONNEG = Number(0)
POSITIVE = Number(0, lo_open=True)            # learning rates, thresholds, scales that must act
PROB = Number(0, 1)                           # probabilities
DISCOUNT = Number(0, 1, hi_open=True)         # gamma in [0, 1)
SOFT = Number(0, 1, lo_open=True)             # (0, 1]: Polyak rates tau, decay factors, ratios
COUNT = Number(1, whole=True)                 # sizes and periods, where 0 makes no sense
COUNT0 = Number(0, whole=True)                # counts where 0 means "none"
LAYERS, FLAG = Layers(), Flag()

_TD3 = {
    "hidden": LAYERS, "actor_lr": POSITIVE, "critic_lr": POSITIVE, "buffer_size": COUNT, "batch_size": COUNT,
    "tau": SOFT, "gamma": DISCOUNT, "policy_freq": COUNT, "expl_noise": NONNEG, "policy_noise": NONNEG,
    "noise_clip": NONNEG, "reward_scale": NONNEG, "critic_loss": OneOf(("mse", "huber")),
    "critic_weight_decay": NONNEG, "updates_per_step": POSITIVE, "bf16": FLAG,
}
_SAC = {
    "hidden": LAYERS, "actor_lr": POSITIVE, "critic_lr": POSITIVE, "alpha": NONNEG, "learn_alpha": FLAG,
    "alpha_lr": POSITIVE, "target_entropy_scale": FINITE, "buffer_size": COUNT, "batch_size": COUNT,
    "tau": SOFT, "gamma": DISCOUNT, "reward_scale": NONNEG, "updates_per_step": POSITIVE,
}
RULES: dict[type, dict[str, Rule]] = {
    TD3Config: _TD3,
    TutorConfig: {**_TD3, "correction": FLAG, "correction_samples": COUNT0,
                  "correction_dtype": OneOf(("bfloat16", "float32")), "relabel": PROB,
                  "context": OneOf(("absolute", "relative")), "clip_subgoal": FLAG},
    CommanderConfig: {  # lr is a tabular step (q += lr * td): past 1 it overshoots the target
        "k": COUNT, "lr": SOFT, "gamma": DISCOUNT, "epsilon_start": PROB, "epsilon_min": PROB,
        "epsilon_decay": SOFT, "epsilon_schedule": OneOf(("multiplicative", "linear")),
        "reward": OneOf(("paper", "code")), "goal_conditioned": FLAG, "transfer": OneOf(("paper", "code")),
        "step_size": OneOf(("constant", "visits")), "unoccupied_targets": OneOf(("allow", "skip", "skip_eval")),
        "revisit": OneOf(("allow", "avoid", "back", "avoid_eval", "back_eval")),
        "retry": OneOf(("allow", "avoid", "avoid_eval")),
        "in_goal_box": OneOf(("choose", "stay", "stay_eval")),
        "untried": OneOf(("value", "skip", "skip_eval")),
        "reach_check": OneOf(("none", "forward", "forward_eval")), "sibling_init": OneOf(("self", "bellman")), "bonus": NONNEG,
        "replay": COUNT0, "replay_size": COUNT,
        "restrict_exploration": FLAG, "restrict_greedy": FLAG, "avoid_no_reach": FLAG,
        "self_target": OneOf(("goal_box", "always")), "goal_box_target": OneOf(("goal", "centre")),
        "last_leg": OneOf(("tutor", "direct", "direct_eval")), "buffer_size": COUNT,
        "initial_cuts": Matches(r"[^\n]*", "NAME=c0,c1,...; NAME=... (checked against the env's psi box)"),
    },
    ForwardModelConfig: {
        "hidden": LAYERS, "lr": POSITIVE, "batch_size": COUNT, "epochs": COUNT, "min_updates": COUNT0,
        "min_pair_steps": COUNT, "max_samples_per_pair": COUNT, "stability_window": COUNT,
        "stability_sigma": POSITIVE, "stability": OneOf(("paper", "code")),
    },
    RefineConfig: {
        "domain": OneOf(_domains, _why_not_a_domain), "tau1": SOFT, "tau2": DISCOUNT, "min_volume_ratio": SOFT,
        "max_depth": COUNT0, "split": OneOf(SPLITS), "ratio_denominator": OneOf(RATIO_DENOMINATORS),
        "max_boxes": COUNT, "split_mode": OneOf(("two", "leaves")), "min_support": COUNT0, "reanalyse": FLAG,
    },
    HRACConfig: {
        "hidden": LAYERS, "embedding_dim": COUNT, "lr": POSITIVE, "margin_pos": NONNEG, "margin_neg": NONNEG,
        "goal_loss_coeff": NONNEG, "adjacency_steps": COUNT, "train_every": COUNT, "train_batches": COUNT,
    },
    SACConfig: _SAC,
    LessonConfig: {
        "c": COUNT, "latent_dim": COUNT, "subgoal_bound": POSITIVE, "low_reward_scale": NONNEG,
        "phi_hidden": LAYERS, "phi_lr": POSITIVE, "phi_batch_size": COUNT, "phi_warmup": COUNT0,
        "phi_margin": POSITIVE, "phi_buffer_size": COUNT, "phi_input": OneOf(("full", "no_time")),
    },
    RunConfig: {
        "env_id": OneOf(_env_ids), "algo": OneOf(_algos), "steps": Number(1, 10**10, whole=True),
        "seed": Number(0, 2**32 - 1, whole=True),  # numpy and gymnasium take seeds >= 0
        "start_steps": COUNT0, "eval_every": COUNT, "eval_episodes": COUNT, "checkpoint_every": COUNT,
        "goal_sequence_episodes": COUNT0, "l": COUNT,
        "eval_variants": Matches(r"[^\n]*", "NAME: KEY=VALUE, ...; NAME: ... (Commander decision rules)"),
        "device": Matches(r"cpu|cuda(:\d+)?", "cpu, cuda or cuda:N"), "threads": COUNT, "flush_denormal": FLAG,
    },
}

# Rules between fields: (keys, what must hold of their values, the rule in words).
CROSS_RULES: list[tuple[tuple[str, ...], Callable[..., bool], str]] = [
    (("commander.epsilon_min", "commander.epsilon_start"), lambda lo, hi: lo <= hi,
     "epsilon_min must be at most epsilon_start"),
]


def _not_allowed(key: str, value: Any, rule: Rule) -> ConfigError:
    if isinstance(rule, OneOf) and rule.why is not None:
        return ConfigError(f"config key {key!r}: {rule.why(value)}")
    return ConfigError(f"config key {key!r}: {value!r} is not allowed; expected {rule.allowed()}")


def read_table(path: str | Path, what: str = "file") -> dict:
    """The top-level table of a JSON or TOML file (by suffix: .toml is TOML, anything else JSON),
    for the files a user hands in (`--config`, a sweep's spec). ConfigFileError, one line naming
    the file, if it cannot be read or parsed or its top level is not a table."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigFileError(f"cannot read {what} {path}: {e.strerror}") from None
    except UnicodeDecodeError:
        raise ConfigFileError(f"{path}: not a text file (not UTF-8)") from None
    try:
        data = tomllib.loads(text) if path.suffix == ".toml" else json_loads(text)
    except RecursionError:  # tomllib nests by recursion too
        raise ConfigFileError(f"{path}: nested too deeply to read") from None
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as e:
        raise ConfigFileError(f"{path}: not valid {'TOML' if path.suffix == '.toml' else 'JSON'}: {e}") from None
    if not isinstance(data, dict):
        raise ConfigFileError(f"{path}: the top level must be a table/object, got {type(data).__name__}")
    return data


def parse_assignments(pairs: Iterable[str]) -> dict[str, str]:
    """`--set KEY=VALUE` arguments as {key: value} (values still strings: `Config.override` reads
    them by the key's type); ConfigError naming the first one without "="."""
    over = {}
    for kv in pairs:
        if "=" not in kv:
            raise ConfigError(f"{kv!r} is not KEY=VALUE")
        k, v = kv.split("=", 1)
        over[k.strip()] = v.strip()
    return over


def read_value(key: str, value: Any) -> Any:
    """`value` read for the dotted `key` as `--set` reads it, and checked against the key's rule
    (not against other fields); ConfigError if the key is unknown or the value not allowed. For a
    command-line flag that sets one key."""
    cfg = Config()
    cfg._set(key, value)
    section, _, name = key.partition(".")
    value, rule = _get(cfg, key), RULES[type(getattr(cfg, section))][name]
    if not rule.ok(value):
        raise _not_allowed(key, value, rule)
    return value


# What an evaluation variant (`run.eval_variants`) may set: the Commander's decision rules, which
# change which target its greedy choice picks from what it has learned (and, `last_leg`, where the
# Controller is sent toward the goal's box), and nothing it learns.
EVAL_VARIANT_KEYS = ("commander.in_goal_box", "commander.revisit", "commander.retry", "commander.untried",
                     "commander.reach_check",
                     "commander.restrict_greedy",
                     "commander.self_target", "commander.goal_box_target", "commander.unoccupied_targets",
                     "commander.avoid_no_reach", "commander.last_leg")
_VARIANT_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]*")


def parse_eval_variants(text: str) -> dict[str, dict[str, Any]]:
    """`run.eval_variants` read: "stay: commander.in_goal_box=stay; avoid: commander.revisit=avoid"
    -> {"stay": {"commander.in_goal_box": "stay"}, "avoid": {...}}, each value read and checked as
    `--set` would. ConfigError naming the variant and what is wrong: a name that is no identifier or
    repeats, a key outside EVAL_VARIANT_KEYS, a value its rule refuses."""
    where = "config key 'run.eval_variants'"
    out: dict[str, dict[str, Any]] = {}
    for part in filter(None, (p.strip() for p in text.split(";"))):
        name, colon, body = part.partition(":")
        name = name.strip()
        if not colon or not _VARIANT_NAME.fullmatch(name):
            raise ConfigError(f"{where}: {part!r} is not NAME: KEY=VALUE, ... (NAME a letter, then letters, "
                              "digits or _)")
        if name in out:
            raise ConfigError(f"{where}: the variant {name!r} is named twice")
        over = {}
        for kv in filter(None, (x.strip() for x in body.split(","))):
            key, eq, value = (x.strip() for x in kv.partition("="))
            if not eq:
                raise ConfigError(f"{where}: variant {name!r}: {kv!r} is not KEY=VALUE")
            if key not in EVAL_VARIANT_KEYS:
                raise ConfigError(f"{where}: variant {name!r}: {key!r} is not a decision rule an evaluation may "
                                  f"change; allowed: {', '.join(EVAL_VARIANT_KEYS)}")
            try:
                over[key] = read_value(key, value)
            except ConfigError as e:
                raise ConfigError(f"{where}: variant {name!r}: {e}") from None
        if not over:
            raise ConfigError(f"{where}: variant {name!r} sets nothing")
        out[name] = over
    return out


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
        return cfg.validate()

    def override(self, values: dict[str, Any]) -> "Config":
        """A copy with dotted (or nested-dict) keys replaced; values are coerced to the field's type."""
        new = Config._unchecked(self.to_dict())
        for key, value in _flatten(values).items():
            new._set(key, value)
        return new.validate()

    @classmethod
    def from_file(cls, path: str | Path, env_id: str | None = None, algo: str | None = None) -> "Config":
        """JSON or TOML (by suffix; else tried as JSON then TOML). Keys override the paper's
        per-env defaults of `env_id` (the file's run.env_id if not given)."""
        flat = _flatten(read_table(path, "config file"))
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
        return cls._unchecked(d).validate()

    def validate(self) -> "Config":
        """Check every value against its rule in `RULES`, then `CROSS_RULES`; raises ConfigError
        naming the first bad key, its value and what is allowed. Returns self."""
        for part in dataclasses.fields(self):
            obj = getattr(self, part.name)
            rules = RULES[type(obj)]
            for f in dataclasses.fields(obj):
                key, value = f"{part.name}.{f.name}", getattr(obj, f.name)
                if f.name not in rules:  # a field added without its rule: the programmer's error
                    raise TypeError(f"star.config: {key} has no rule in RULES[{type(obj).__name__}]")
                if not rules[f.name].ok(value):
                    raise _not_allowed(key, value, rules[f.name])
        for keys, holds, rule in CROSS_RULES:
            values = [_get(self, k) for k in keys]
            if not holds(*values):
                given = " and ".join(f"{k!r} = {v!r}" for k, v in zip(keys, values))
                raise ConfigError(f"config keys {given}: {rule}")
        if self.commander.initial_cuts.strip():  # read against the env's psi box (names, ends)
            import envs
            from .partition import PartitionError, parse_cuts
            try:
                parse_cuts(self.commander.initial_cuts, envs.oracle(self.run.env_id))
            except PartitionError as e:
                raise ConfigError(f"config key 'commander.initial_cuts': {str(e).removeprefix('initial cuts: ')}") from None
        if self.run.eval_variants.strip():
            parse_eval_variants(self.run.eval_variants)
        return self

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
    @classmethod
    def _unchecked(cls, d: dict) -> "Config":
        """`d`'s values set and coerced, not yet validated: only for a builder that validates last."""
        cfg = cls()
        for key, value in _flatten(d).items():
            cfg._set(key, value)
        return cfg

    def _set(self, key: str, value: Any) -> None:
        section, _, name = key.partition(".")
        obj = getattr(self, section, None)
        if obj is None or not name or not dataclasses.is_dataclass(obj):
            raise ConfigError(f"unknown config key {key!r}; sections: {', '.join(f.name for f in dataclasses.fields(self))}")
        fields = {f.name: f for f in dataclasses.fields(obj)}
        if name not in fields:
            raise ConfigError(f"unknown config key {key!r}; {section} has: {', '.join(fields)}")
        typ = fields[name].type
        typ = typ if isinstance(typ, str) else getattr(typ, "__name__", str(typ))
        try:
            setattr(obj, name, _coerce(typ, value))
        except (TypeError, ValueError, OverflowError):
            rule = RULES.get(type(obj), {}).get(name)
            expected = f"; expected {rule.allowed()}" if rule is not None else ""
            raise ConfigError(f"config key {key!r}: cannot read {value!r} as {typ}{expected}") from None


def _coerce(typ: str, value: Any) -> Any:
    """`value` (a string from the command line, or a JSON/TOML value) as the field type `typ`
    names; TypeError or ValueError if it is not one. Ranges are `Config.validate`'s business."""
    if typ == "bool":
        if isinstance(value, str):
            if value.lower() not in ("true", "false", "1", "0"):
                raise ValueError
            return value.lower() in ("true", "1")
        if isinstance(value, bool) or value in (0, 1):
            return bool(value)
        raise ValueError
    if typ == "int":
        return _whole(value)
    if typ == "float":
        if isinstance(value, bool):
            raise ValueError
        return float(value)
    if typ == "str":
        return str(value)
    if typ.startswith("tuple"):
        if isinstance(value, str):
            value = [v for v in value.replace("(", "").replace(")", "").split(",") if v.strip()]
        return tuple(_whole(v) for v in value)
    return value


def _whole(value: Any) -> int:
    """An int from an int, a whole float, or a string of either ("5e6" is an int on the command
    line); ValueError for 2.5, nan, inf, or a float past 2**53 (not read exactly: "1e30")."""
    if isinstance(value, bool):
        raise ValueError
    if isinstance(value, int):
        return value
    if isinstance(value, str):
        try:
            return int(value)  # exact, however long
        except ValueError:
            pass
    f = float(value)
    if not f.is_integer() or abs(f) > 2**53:
        raise ValueError
    return int(f)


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
    "commander.step_size": "paper App. C.1 (constant lr; \"visits\" is ours)",
    "commander.unoccupied_targets": "ours (skip_eval: in evaluation no box no training decision began or ended in; training as the paper's \"allow\")",
    "commander.revisit": "ours (avoid_eval: in evaluation never a box the episode has left; training as the paper's \"allow\")",
    "commander.retry": "ours (avoid_eval: in evaluation no target again from a box whose window toward it ended there; training as the paper's \"allow\")",
    "commander.in_goal_box": "paper (any target; \"stay\" is ours)",
    "commander.untried": "paper (Q-learning's argmax; \"skip\" and \"skip_eval\" are ours)",
    "commander.reach_check": "paper (no check; \"forward\" and \"forward_eval\" are ours)",
    "commander.bonus": "ours (a count bonus on training's greedy choice; 0: the paper's plain Q)",
    "commander.sibling_init": "ours (the paper's transfer leaves the children's entries toward each other unset)",
    "commander.gamma": "reference code", "commander.epsilon_start": "paper App. C.1",
    "commander.epsilon_min": "paper App. C.1", "commander.epsilon_decay": "reference code",
    "commander.epsilon_schedule": "reference code (paper: linear)",
    "commander.reward": "paper Sec. 3.1", "commander.goal_conditioned": "reference code",
    "commander.transfer": "paper App. C.2", "commander.restrict_exploration": "paper App. C.1",
    "commander.restrict_greedy": "paper App. C.1", "commander.avoid_no_reach": "ours",
    "commander.self_target": "reference code", "commander.goal_box_target": "reference code (paper: centre)",
    "commander.last_leg": "ours (direct_eval: in evaluation the Controller is sent to g* itself toward the goal's box where g* is within the Tutor's range; training as the paper's \"tutor\")",
    "refine.split_mode": "paper Sec. 3.2 (reaching part and rest; merged as the code does)",
    "refine.min_support": "reference code", "refine.reanalyse": "reference code (each pair once)",
    "commander.buffer_size": "paper App. C.1",
    "commander.replay": "paper (online updates; replay is ours)", "commander.replay_size": "ours",
    "commander.initial_cuts": "ours (the env's grid, envs/spec.py; paper, Initialisation of the abstraction: visited vs unvisited)",
    "forward_model.hidden": "paper App. C.3", "forward_model.lr": T2,
    "forward_model.batch_size": T2, "forward_model.epochs": T2, "forward_model.min_pair_steps": T2,
    "forward_model.min_updates": "ours (0: the paper's epochs alone)",
    "forward_model.stability_window": "paper App. B", "forward_model.stability": "paper App. B",
    "refine.domain": "paper Sec. 3.2 (Ai2, zonotopes)", "refine.tau1": T3, "refine.tau2": T3,
    "refine.min_volume_ratio": T3, "refine.split": "reference code (ReluVal smear)",
    "refine.ratio_denominator": "reference code (paper App. D writes V(G_j))",
    **{f"hrac.{k}": "reference code (HRAC)" for k in ("hidden", "embedding_dim", "lr", "margin_pos",
                                                     "margin_neg", "goal_loss_coeff", "adjacency_steps")},
    **{f"{lvl}.{k}": "LESSON code (Li et al., ICLR 2021)" for lvl in ("lesson_low", "lesson_high")
       for k in ("hidden", "actor_lr", "critic_lr", "alpha", "tau", "gamma", "batch_size")},
    **{f"{lvl}.learn_alpha": "LESSON code (fixed alpha 0.2)" for lvl in ("lesson_low", "lesson_high")},
    **{f"lesson.{k}": "LESSON code (Li et al., ICLR 2021)" for k in (
        "c", "latent_dim", "subgoal_bound", "low_reward_scale", "phi_hidden", "phi_lr", "phi_batch_size",
        "phi_margin")},
    "lesson_high.reward_scale": "ours (as tutor.reward_scale, paper Table 1's 0.1 for HIRO's high level)",
    "lesson.phi_warmup": "ours (LESSON code: 'after a warm-up', length not given)",
    "lesson.phi_input": "LESSON code (full observation)",
    "tutor.correction": "paper App. B (HIRO)", "tutor.correction_samples": "reference code (HIRO)",
    "tutor.relabel": "ours (hindsight target boxes; 0: the paper's Tutor learns from its own targets only)",
    "tutor.context": "reference code (the box's bounds as input; relative to psi(s) is ours)",
    "tutor.clip_subgoal": "paper (no clip: HIRO's subgoal psi(s) + offset; clipped to the psi box is ours)",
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
    "forward_model.min_pair_steps": (30, _POINT_SRC + "; the first cross pairs ready by 10-15k steps"),
    "forward_model.stability_sigma": (25.0, _POINT_SRC + "; a transition's squared error per coordinate "
                                      "under 25, i.e. RMS 5 per coordinate (the success radius), 5 sqrt(d) in norm"),
    "forward_model.epochs": (3, _POINT_SRC),
    "forward_model.min_updates": (240, "ours: point twin; the paper's 3-5 epochs at batch 64 over its >= 5000 "
                                  "transitions per pair are >= 235 Adam steps a round, the twin's 50 give 3"),
    "commander.epsilon_decay": (0.998, _POINT_SRC + "; epsilon 0.19 at 25k steps, 0.01 from 69k: new boxes "
                                "are still explored when the first pairs are refined (0.995 hit 0.01 at 27k)"),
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
