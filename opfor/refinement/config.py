"""The settings of ``opfor refine``: one frozen dataclass tree, read from YAML or set by command-line options.

Defaults live here and only here. They are chosen so that a cloned policy is *refined*, not
re-learned: a small learning rate, few epochs per update, a tight clip range and a KL stop keep
each update close to the clone, and the value head is trained alone for the first
``critic_warmup.steps`` decisions so that noisy advantages never reach the shared base. The
measurement behind them is in ``docs/refinement.md`` (SB3's stock PPO settings take a cloned
policy from +28 to -150 mean return within 33k decisions; these keep improving it).
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from opfor.arena import ACTIONS
from opfor.errors import Diagnostics, Location, OpforError, did_you_mean
from opfor.policies import PolicyConfig
from opfor.typedconfig import field, parse_dataclass, to_plain
from opfor.yamlio import load_yaml_file, load_yaml_text

SELECT = ("best", "best-both", "last")


@dataclass(frozen=True)
class PPOConfig:
    """stable-baselines3 PPO hyperparameters (names as in ``stable_baselines3.PPO``)."""

    learning_rate: float = field(
        0.0,
        "Adam learning rate of the PPO updates; 0: the policy kind's (mlp, mlp-fs 1e-4; gpt2 3e-4)",
        min=0.0,
    )
    anneal_lr: bool = field(True, "decay the learning rate linearly to 0 over the run's steps")
    n_steps: int = field(256, "decisions per arena per rollout (a rollout is n_steps * envs)", min=2)
    batch_size: int = field(256, "minibatch size of the PPO updates", min=2)
    n_epochs: int = field(4, "passes over each rollout", min=1)
    clip_range: float = field(0.1, "PPO's probability-ratio clip (eq. 19's epsilon)", min=0.0)
    ent_coef: float = field(
        0.0, "entropy bonus weight; below 0 an entropy penalty, which sharpens the policy", min=-0.1
    )
    vf_coef: float = field(0.5, "value-loss weight (eq. 22 uses 1)", min=0.0)
    max_grad_norm: float = field(0.5, "gradient-norm clip", min=0.0)
    gamma: float = field(0.99, "discount factor", min=0.0, max=1.0)
    gae_lambda: float = field(0.95, "GAE lambda", min=0.0, max=1.0)
    target_kl: float = field(
        0.02, "stop an update's epochs once the approximate KL passes 1.5x this; 0: never", min=0.0
    )
    normalize_advantage: bool = field(True, "normalise advantages per minibatch")
    run_steps: int = field(
        32,
        "gpt2: minibatches are runs of this many consecutive decisions of an arena, one causal pass "
        "each; 0: SB3's decisions at random, a window each",
        min=0,
    )


# gpt2 takes a larger step: at 1e-4 its updates barely moved it (approximate KL 0.0002 an update) and
# 100k decisions ended ~6 points below 3e-4 over three seeds; 1e-3 collapsed it (docs/results.md;
# chosen on validation seeds).
LEARNING_RATES = {"mlp": 1e-4, "mlp-fs": 1e-4, "gpt2": 3e-4}


def ppo_learning_rate(ppo: PPOConfig, kind: str) -> float:
    """The learning rate PPO uses for a policy of ``kind``: ``ppo.learning_rate``, or the kind's."""
    return ppo.learning_rate or LEARNING_RATES[kind]


@dataclass(frozen=True)
class CriticWarmupConfig:
    """Value-head-only training at the start, while the policy acts unchanged."""

    steps: int = field(16_384, "decisions during which only the value head learns; 0: no warm-up", min=0)
    learning_rate: float = field(1e-3, "Adam learning rate of the value head during the warm-up", min=0.0)


@dataclass(frozen=True)
class BCConfig:
    """The auxiliary behavior-cloning loss on the recorded dataset, interleaved with PPO updates."""

    strength: float = field(
        0.0, "BC learning rate as a multiple of PPO's (ML-Agents' 'strength'); 0: no BC", min=0.0
    )
    anneal_steps: int = field(
        0, "decisions over which strength falls linearly to 0; 0: constant strength", min=0
    )
    batch_size: int = field(
        256, "labelled steps per BC minibatch (gpt2: batch_size // 64 runs of consecutive steps)", min=1
    )
    batches: int = field(0, "BC minibatches after each PPO update; 0: as many as PPO takes per epoch", min=0)
    dataset: str = field("", "dataset dir for the BC loss; empty: the clone's own (its run.json)")
    actions: list[str] = field(
        [], "BC only on the dataset's steps where the behavior took these actions; empty: every step"
    )
    context: int = field(
        0, "with bc.actions, also the steps up to this many decisions either side (same episode)", min=0
    )


@dataclass(frozen=True)
class EvalConfig:
    """Deterministic evaluation: during training on validation seeds, at the end on test seeds."""

    every: int = field(20_000, "decisions between evaluation points (and checkpoints)", min=1)
    episodes: int = field(10, "episodes per evaluation point", min=1)
    seed: int = field(
        1000, "seed of the evaluation points' episodes (the selection seeds)", min=0, max=2**32 - 1
    )
    final_episodes: int = field(50, "episodes of the final test of the chosen policy", min=1)
    final_seed: int = field(
        0, "seed of the final test (0: the seeds of 'opfor run --seed 0')", min=0, max=2**32 - 1
    )
    deterministic: bool = field(True, "act with the most probable action; false: sample (seeded)")
    both_modes: bool = field(
        False,
        "evaluation points also play their episodes in the other mode (argmax and sampled), and the "
        "gate requires every --retain rule in both; the return chosen on stays the selection mode's "
        "unless select is 'best-both'",
    )


@dataclass(frozen=True)
class RetainConfig:
    """The retention gate: rules the chosen policy must meet at its evaluation point."""

    rules: list[str] = field(
        [], "requirements RULE>=X on the behavior's retention: rules (gated; per-decision ones constrained)"
    )
    behavior: str = field("", "behavior file whose rules are checked; empty: the dataset's behavior")
    rules_files: list[str] = field([], "rules files (kind: retention) whose rules --retain may name too")
    boost: float = field(
        0.0, "BC strength used while the last evaluation failed a requirement; 0: no boost", min=0.0
    )
    penalty: float = field(
        0.0,
        "training reward taken off each decision that breaks a per-decision requirement; 0: none",
        min=0.0,
    )
    constrain: bool = field(
        True, "make the per-decision requirements constraints of PPO's objective; false: the gate only"
    )


@dataclass(frozen=True)
class ConstraintConfig:
    """Constrained PPO: a PID-Lagrangian multiplier per per-decision --retain rule (Stooke et al. 2020).

    Once per rollout each rule's error e = violation rate - (1 - threshold) updates its multiplier
    lambda = max(0, I + kp * P + kd * D): I <- max(0, I + ki * e), P the moving average of e, D the
    positive part of that average's rise over ``d_delay`` rollouts, clipped to ``lambda_max``.
    kp = kd = 0 is the plain Lagrangian step lambda <- max(0, lambda + ki * e).
    """

    ki: float = field(10.0, "integral gain: the plain Lagrangian step size per rollout", min=0.0)
    kp: float = field(0.0, "proportional gain, on the moving average of the error", min=0.0)
    kd: float = field(0.0, "derivative gain, on the rise of the error's moving average", min=0.0)
    d_delay: int = field(10, "rollouts over which the derivative term measures the rise", min=1)
    ema: float = field(0.9, "weight of the past in the error's moving averages (P and D)", min=0.0, max=0.999)
    lambda_init: float = field(0.0, "each multiplier's value before the first rollout", min=0.0)
    lambda_max: float = field(
        5.0,
        "cap on each multiplier (0: none): above a violation's worth in reward, below where the cost "
        "alone decides what PPO learns",
        min=0.0,
    )
    cost_gamma: float = field(
        0.0,
        "discount of the rules' costs (0: a cost steers only the decision that breaks the rule)",
        min=0.0,
        max=1.0,
    )
    cost_gae_lambda: float = field(0.95, "GAE lambda of the cost advantages", min=0.0, max=1.0)
    margin: float = field(
        0.0,
        "the constraint holds each rule this much above its --retain threshold (the gate keeps the "
        "threshold): training at 0.99 leaves room for what unseen episodes lose",
        min=0.0,
        max=1.0,
    )
    correction: float = field(
        0.0,
        "learning rate of the correction step, a multiple of PPO's (0: none): after each update, the "
        "decisions that broke a rule move probability to the actions that would have kept it, "
        "weighted by the rules' multipliers",
        min=0.0,
    )
    expected_cost: float = field(
        0.0,
        "weight of the expected cost in PPO's loss (0: none): at every decision of the rollout, the "
        "probability the policy gives the actions that would break a rule there, weighted by the rules' "
        "multipliers as a sampled break is in PPO's normalised advantage, under PPO's clip",
        min=0.0,
    )
    expected_cost_log: bool = field(
        False,
        "the expected cost as -log(1 - P), P the probability of breaking a rule at the decision (the "
        "log-probability of keeping it): full slope where the policy is sure of a breaking action",
    )
    charge_back: int = field(
        0,
        "earlier decisions of the same episode charged too with a broken rule's cost (1: the decision "
        "before the trigger, the one 'prev(action) == reload' reads); 0: the triggering decision alone",
        min=0,
        max=16,
    )
    learning_rate: float = field(1e-3, "Adam learning rate of the cost value heads", min=0.0)
    hold_in_warmup: bool = field(
        False,
        "no multiplier steps during the critic warm-up, whose updates leave the policy as cloned "
        "(the violation rate is still measured and the cost heads fitted)",
    )
    standardize_reward: bool = field(
        False,
        "standardise the reward advantages over the rollout before the costs' are subtracted "
        "(OmniSafe's standardized_rew_adv): a multiplier then weighs a broken rule in standard "
        "deviations of the reward advantage, whatever the arena's reward scale",
    )


@dataclass(frozen=True)
class ShapingConfig:
    """Potential-based shaping of the training rewards (Ng, Harada & Russell 1999; docs/refinement.md)."""

    pending_shot: float = field(
        0.0,
        "potential of a shot fired since the last reload (0: no shaping): each training reward gains "
        "gamma * Phi(s') - Phi(s), which leaves the optimal policies unchanged and prices reloading "
        "at once after a shot at this much, where keeping the shot for the next forward start's "
        "reload pays it",
        min=0.0,
    )


@dataclass(frozen=True)
class RefineConfig:
    """Everything ``opfor refine`` does besides which run it starts from and where it writes."""

    steps: int = field(200_000, "decisions of PPO training (summed over arenas)", min=1)
    envs: int = field(8, "arenas stepped side by side (SB3 VecEnv)", min=1)
    seed: int = field(0, "seeds the arenas, the sampling of actions and of BC batches", min=0, max=2**32 - 1)
    subprocess: bool = field(False, "step the arenas in worker processes (SubprocVecEnv)")
    threads: int = field(
        1, "torch CPU threads (PPO's batches are small: more threads mostly wait); 0: torch's default", min=0
    )
    checkpoint_every: int = field(
        0, "decisions between resumable checkpoints besides the evaluation points; 0: only those", min=0
    )
    select: str = field(
        "best",
        "final policy: 'best' (highest mean return), 'best-both' (highest mean of the argmax and "
        "sampled returns; needs --gate-both-modes) or 'last' evaluation point",
    )
    from_scratch: bool = field(False, "train a fresh 'policy' network with PPO alone (the paper's MLP row)")
    policy: PolicyConfig = field(PolicyConfig(), "the network trained from scratch (from_scratch only)")
    arena: str = field("", "arena file for from-scratch training; empty: the built-in kill-box")
    ppo: PPOConfig = field(PPOConfig(), "PPO hyperparameters")
    critic_warmup: CriticWarmupConfig = field(CriticWarmupConfig(), "value-head warm-up")
    bc: BCConfig = field(BCConfig(), "auxiliary behavior cloning")
    eval: EvalConfig = field(EvalConfig(), "evaluation points and the final test")
    retain: RetainConfig = field(RetainConfig(), "retention gate")
    shield: list[str] = field(
        [], "per-decision rules a shield enforces in training, evaluation and test (the behavior's)"
    )
    constraint: ConstraintConfig = field(
        ConstraintConfig(), "the retention constraint's multipliers and costs"
    )
    shaping: ShapingConfig = field(ShapingConfig(), "potential-based shaping of the training rewards")

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict (the inverse of :func:`config_from_dict`)."""
        return to_plain(self)

    @property
    def rollout_size(self) -> int:
        """Decisions per PPO rollout."""
        return self.ppo.n_steps * self.envs

    @property
    def checkpoint_interval(self) -> int:
        """Decisions between resumable checkpoints."""
        return self.checkpoint_every or self.eval.every


def check_config(cfg: RefineConfig, where: Location | None = None) -> RefineConfig:
    """Bounds of every field and the relations between fields; OpforError listing every problem."""
    diags = Diagnostics()
    _check_bounds(cfg, "", diags, where)
    if cfg.select not in SELECT:
        diags.error(where, f"'select' must be one of {', '.join(SELECT)}, got '{cfg.select}'")
    if cfg.select == "best-both" and not cfg.eval.both_modes:
        diags.error(
            where,
            "'select: best-both' scores the points in both modes: set 'eval.both_modes' (--gate-both-modes)",
        )
    if cfg.ppo.batch_size > cfg.rollout_size:
        diags.error(
            where,
            f"'ppo.batch_size' ({cfg.ppo.batch_size}) is larger than a rollout "
            f"(ppo.n_steps {cfg.ppo.n_steps} x envs {cfg.envs} = {cfg.rollout_size})",
        )
    if cfg.retain.penalty > 0 and not cfg.retain.rules:
        diags.error(where, "'retain.penalty' charges for breaking --retain rules, but no rule is given")
    if cfg.retain.boost > 0 and not cfg.retain.rules:
        diags.error(
            where, "'retain.boost' raises BC strength when a --retain rule fails, but no rule is given"
        )
    if cfg.constraint.expected_cost > 0 and not (cfg.retain.rules and cfg.retain.constrain):
        diags.error(
            where,
            "'constraint.expected_cost' prices the actions that break constrained --retain rules, "
            "but no rule is constrained (give --retain, without --gate-only)",
        )
    for name in cfg.bc.actions:
        if name not in ACTIONS:
            diags.error(
                where,
                f"'bc.actions': unknown action '{name}'{did_you_mean(name, ACTIONS)}; "
                f"the kill-box's actions are {', '.join(ACTIONS)}",
            )
    if cfg.bc.context and not cfg.bc.actions:
        diags.error(where, "'bc.context' widens the steps 'bc.actions' selects, but no action is given")
    if cfg.bc.actions and cfg.bc.strength <= 0 and cfg.retain.boost <= 0:
        diags.error(
            where, "'bc.actions' restricts the BC loss, but BC is off (bc.strength and retain.boost are 0)"
        )
    if cfg.from_scratch and cfg.bc.strength > 0 and not cfg.bc.dataset:
        diags.error(where, "BC from scratch needs a dataset ('bc.dataset' / --dataset): there is no clone's")
    if cfg.from_scratch and cfg.retain.boost > 0 and not cfg.bc.dataset:
        diags.error(where, "'retain.boost' from scratch needs a dataset ('bc.dataset' / --dataset)")
    if cfg.from_scratch:
        try:
            cfg.policy.resolved()
        except OpforError as exc:
            diags.extend(exc.diagnostics)
    diags.raise_if_errors()
    return cfg


def _check_bounds(obj: Any, prefix: str, diags: Diagnostics, where: Location | None) -> None:
    # parse_dataclass checks bounds of what a YAML file says; values set from the command line
    # or from Python go through here so that every path meets the same bounds.
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            if not isinstance(value, PolicyConfig):  # PolicyConfig.resolved checks its own fields
                _check_bounds(value, f"{prefix}{f.name}.", diags, where)
            continue
        lo, hi = f.metadata.get("min"), f.metadata.get("max")
        if isinstance(value, bool) or not isinstance(value, int | float):
            continue
        if lo is not None and value < lo:
            diags.error(where, f"'{prefix}{f.name}' must be at least {lo}, got {value}")
        elif hi is not None and value > hi:
            diags.error(where, f"'{prefix}{f.name}' must be at most {hi}, got {value}")


def load_refine_config(path: str | Path) -> RefineConfig:
    """Read a refinement config YAML; unknown keys, wrong types and bad values are located errors."""
    node = load_yaml_file(path, "refinement config")
    if isinstance(node.get("refine"), dict):
        # A pipeline settings file (e.g. 'opfor sweep report''s best.yaml): its refine section.
        from opfor.experiments.settings import load_settings_file

        node = load_settings_file(path)["refine"]
    diags = Diagnostics()
    cfg = parse_dataclass(RefineConfig, node, diags)
    diags.raise_if_errors()
    return check_config(cfg, Location(str(path)))


def config_from_dict(data: dict[str, Any], source: str) -> RefineConfig:
    """A RefineConfig from :meth:`RefineConfig.to_dict` output (as stored in checkpoints and run.json)."""
    import yaml

    diags = Diagnostics()
    cfg = parse_dataclass(RefineConfig, load_yaml_text(yaml.safe_dump(data), source), diags)
    diags.raise_if_errors()
    return check_config(cfg, Location(source))


def with_overrides(cfg: RefineConfig, overrides: dict[str, Any]) -> RefineConfig:
    """``cfg`` with dotted keys replaced (``{"ppo.learning_rate": 3e-4}``); unknown keys are errors."""
    for key, value in overrides.items():
        cfg = _replace_path(cfg, key.split("."), value, key)
    return cfg


def _replace_path(obj: Any, parts: list[str], value: Any, key: str) -> Any:
    names = {f.name for f in dataclasses.fields(obj)}
    if parts[0] not in names:
        raise OpforError(f"unknown refinement setting '{key}'")
    if len(parts) == 1:
        tp = typing.get_type_hints(type(obj))[parts[0]]
        if tp is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        return dataclasses.replace(obj, **{parts[0]: value})
    inner = _replace_path(getattr(obj, parts[0]), parts[1:], value, key)
    return dataclasses.replace(obj, **{parts[0]: inner})


def differences(a: RefineConfig, b: RefineConfig) -> list[str]:
    """``key: A -> B`` for every setting where two configs differ (nested keys dotted)."""

    def flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in d.items():
            out |= flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k: v}
        return out

    fa, fb = flat(a.to_dict()), flat(b.to_dict())
    return [f"{k}: {fa[k]!r} -> {fb[k]!r}" for k in fa if fa[k] != fb[k]]
