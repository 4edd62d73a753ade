"""The methods ``opfor col train --method NAME`` runs: Cycle-of-Learning, its ablations and its baselines.

Each is an algorithm class and the settings that make it that method; anything else is the
class's default (the paper's, for :class:`~opfor.col.algorithm.CoL`). A user's ``--set NAME=VALUE``
overrides come last. ``docs/col.md`` says where every setting comes from.
"""

from __future__ import annotations

import inspect
import re
from dataclasses import dataclass, field
from typing import Any

from opfor.errors import OpforError, did_you_mean


@dataclass(frozen=True)
class Method:
    """A named method: which algorithm class, with which settings, and whether it needs demonstrations."""

    name: str
    algorithm: str  # "col", "rlpd" or "dapg"
    settings: dict[str, Any] = field(default_factory=dict)
    uses_demos: bool = True
    doc: str = ""


# TD3+BC's own hyperparameters (Fujimoto & Gu 2021, Table 2 / its released code).
_TD3_BC = {
    "n_critics": 2,
    "policy_delay": 2,
    "target_policy_noise": 0.2,
    "target_noise_clip": 0.5,
    "q_normalized_alpha": 2.5,
    "bc_all_rows": True,
    "actor_lr": 3e-4,
    "critic_lr": 3e-4,
    "tau": 0.005,
    "batch_size": 256,
    "train_freq": 1,
    "gradient_steps": 1,
    "action_noise_sigma": 0.1,
    "lambda_l2": 0.0,
    "net_arch": [256, 256],
    "activation": "relu",
}

# Where opfor's Cycle-of-Learning departs from the paper's values, and why (docs/col.md has the
# measurements). ``--paper`` (``paper=True``) runs the paper's values instead.
DEVIATIONS: dict[str, Any] = {
    # The paper's unscaled -Q(s, pi(s)) outweighs the BC loss here: after 4000 pre-training updates
    # the actor had left the demonstrations (BC loss 0.55, return -342; BC alone: 0.15, +198).
    # Scaling it by alpha / mean|Q| (TD3+BC's normalisation) keeps the terms comparable. TD3+BC's
    # alpha 2.5 let the policy drift after the hand-over (tuning seed 100: pre-trained 240, then
    # 218, 271, 199 at 10k-30k steps; seed 1: 246, then 90-251); alpha 1: 275, then 265, 273.
    "q_normalized_alpha": 1.0,
    # Compute (2 cores shared by a team): half the paper's 512 rows per update and pre-training
    # updates, and 2x64 instead of 3x128 hidden units (about 7x fewer FLOPs per update).
    "batch_size": 256,
    "pretrain_steps": 10_000,
    "net_arch": [64, 64],
    # The paper's slow critic (lr 1e-4, tau 1e-3) could not follow the policy onto its own states
    # after the hand-over: pre-trained 209, then -60 at 10k steps. A faster one (tuning seed 100):
    # pre-trained 240, 218 at 10k, 271 at 20k.
    "critic_lr": 5e-4,
    "tau": 0.005,
    # With the settings above the policy still swung after the hand-over (tuning seed 101, 30
    # evaluation episodes: pre-trained 212, then 165, 161, 218, 143 at 5k-20k steps; reported
    # seed 4: 177, then 152 at 5k and 172 at 50k). TD3's clipped double Q (the minimum of two
    # critics in the target) against the overestimation a single critic feeds the actor, and a
    # slower actor once RL starts (1e-4 after pre-training at 1e-3): seed 101 pre-trained 203,
    # then 192, 220, 239, 230, 232, 247 at 5k-30k; seed 102 164, then 210, 245, 216, 228, 233, 251.
    "n_critics": 2,
    "online_actor_lr": 1e-4,
    # With all of the above the curves flattened at 215-240 (reported seeds 4-6, 200k steps): most
    # landings scored 280-310 but a few per evaluation crashed (-200 to -400), flying off the side or
    # diving in, as the demonstrator sometimes does; the BC loss kept pulling towards those actions.
    # Nair et al.'s Q-filter (imitate only where Q(s, a_expert) > Q(s, pi(s))), eased in over 20k
    # steps (at once, the critic fresh from pre-training filtered half the rows: seed 101 fell from
    # 217 to -15 at 10k): tuning seed 101 pre-trained 217, then 216, 244, 262, 270 ... 257 at 60k;
    # seed 102 155, then 213, 243, 264, 281, 268, 266, 255, 255, 254, 263, 257, 270 at 5k-60k (50
    # evaluation episodes per point).
    "q_filter": True,
    "q_filter_warmup": 20_000,
}

METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("col", "col", doc="Cycle-of-Learning: pre-training, then the combined loss on 25/75 batches"),
        Method(
            "bc",
            "col",
            {"pretrain_loss": "bc", "gradient_steps": 0},
            doc="behavior cloning: the pre-training's BC loss alone, no reinforcement learning",
        ),
        Method(
            "ddpg",
            "col",
            {"pretrain_steps": 0, "lambda_bc": 0.0, "expert_fraction": 0.0},
            uses_demos=False,
            doc="DDPG with the same networks and settings, no demonstrations",
        ),
        Method(
            "bc+ddpg",
            "col",
            {"pretrain_loss": "bc", "lambda_bc": 0.0, "expert_fraction": 0.0},
            doc="pre-train the actor by cloning, then plain DDPG",
        ),
        Method("col-pt", "col", {"pretrain_steps": 0}, doc="CoL without pre-training"),
        Method("col-bc", "col", {"lambda_bc": 0.0}, doc="CoL without the BC loss"),
        Method(
            "col+per",
            "col",
            {"prioritized": True},
            doc="CoL with prioritised replay over both memories instead of the fixed ratio",
        ),
        Method(
            "td3+bc",
            "col",
            _TD3_BC,
            doc="TD3+BC (Fujimoto & Gu 2021, alpha 2.5): offline on the demonstrations, then online",
        ),
        Method(
            "dapg",
            "dapg",
            doc="DAPG (Rajeswaran et al. 2018): BC pre-training, then natural policy gradient with "
            "the demonstration-augmented gradient weighted lambda0*lambda1^k",
        ),
        Method(
            "rlpd",
            "rlpd",
            doc="RLPD (Ball et al. 2023): SAC, 50/50 batches, LayerNorm critics, an ensemble of 10 "
            "with the target the min over 2 drawn, several updates per step, no pre-training",
        ),
    )
}


def resolve_method(name: str) -> Method:
    """The method called ``name``, or a one-line error listing them."""
    if name not in METHODS:
        raise OpforError(
            f"unknown method '{name}'{did_you_mean(name, METHODS)}; use one of {', '.join(METHODS)}"
        )
    return METHODS[name]


def algorithm_class(name: str) -> type:
    """The SB3 algorithm class of an algorithm name."""
    if name == "col":
        from opfor.col.algorithm import CoL

        return CoL
    if name == "rlpd":
        from opfor.col.rlpd import RLPD

        return RLPD
    if name == "dapg":
        from opfor.col.dapg import DAPG

        return DAPG
    raise ValueError(name)


# Settings that are not constructor arguments of the algorithm class: they build its policy_kwargs.
POLICY_SETTINGS = {
    "net_arch": (list, "hidden layer sizes of actor and critic"),
    "activation": (str, "hidden activation: elu, relu or tanh"),
}
ACTIVATIONS = ("elu", "relu", "tanh")
_SIMPLE = (int, float, bool, str)
_NOT_SETTINGS = ("verbose", "device", "seed", "tensorboard_log", "policy_kwargs", "stats_window_size")


def hyperparameters(cls: type) -> dict[str, tuple[type, Any]]:
    """The algorithm's settable hyperparameters: name -> (type, default), from its constructor."""
    out: dict[str, tuple[type, Any]] = {}
    for p in inspect.signature(cls.__init__).parameters.values():
        if p.kind is not p.KEYWORD_ONLY or p.name.startswith("_") or p.name in _NOT_SETTINGS:
            continue
        # Annotations are strings here (postponed evaluation): the first simple type named wins.
        found = [(m.start(), t) for t in _SIMPLE if (m := re.search(rf"\b{t.__name__}\b", str(p.annotation)))]
        if found:
            out[p.name] = (min(found, key=lambda f: f[0])[1], p.default)
        elif isinstance(p.default, str):
            out[p.name] = (str, p.default)
    return out


def method_settings(
    method: Method, overrides: dict[str, Any] | None = None, paper: bool = False, task: str | None = None
) -> dict[str, Any]:
    """The method's settings with the user's overrides on top, checked against its algorithm.

    Cycle-of-Learning's family starts from :data:`DEVIATIONS`, then the ``task``'s own defaults
    (:attr:`~opfor.col.tasks.Task.col_settings`), unless ``paper`` asks for the paper's values everywhere.
    """
    params = hyperparameters(algorithm_class(method.algorithm))
    base: dict[str, Any] = {}
    if method.algorithm == "col" and method.name != "td3+bc" and not paper:
        from opfor.col.tasks import resolve_task

        base = {**DEVIATIONS, **(resolve_task(task).col_settings if task is not None else {})}
    settings = {**base, **method.settings, **(overrides or {})}
    for name in settings:
        if name not in params and name not in POLICY_SETTINGS:
            known = [*params, *POLICY_SETTINGS]
            raise OpforError(
                f"method '{method.name}' has no setting '{name}'{did_you_mean(name, known)}; "
                f"its settings: {', '.join(sorted(known))}"
            )
    return settings


def parse_setting(text: str) -> tuple[str, str]:
    """``NAME=VALUE`` of ``--set``."""
    name, eq, value = text.partition("=")
    if not eq or not name:
        raise OpforError(f"--set {text}: expected NAME=VALUE, e.g. --set lambda_bc=0.5")
    return name.strip().replace("-", "_"), value.strip()


def convert_setting(method: Method, name: str, value: str) -> Any:
    """A ``--set`` value as the type of the method's setting ``name``."""
    params = hyperparameters(algorithm_class(method.algorithm))
    if name == "net_arch":
        try:
            sizes = [int(v) for v in value.replace(",", " ").split()]
        except ValueError:
            sizes = []
        if not sizes or min(sizes) < 1:
            raise OpforError(f"--set net_arch={value}: expected layer sizes, e.g. net_arch=128,128,128")
        return sizes
    if name == "activation":
        if value not in ACTIVATIONS:
            raise OpforError(f"--set activation={value}: use one of {', '.join(ACTIVATIONS)}")
        return value
    if name not in params:
        method_settings(method, {name: None})  # raises the located error
    tp, default = params[name]
    if value.lower() == "none" and default is None:
        return None
    try:
        if tp is bool:
            if value.lower() not in ("true", "false", "1", "0"):
                raise ValueError(value)
            return value.lower() in ("true", "1")
        if tp is int:
            return int(float(value)) if float(value).is_integer() else int(value)
        return tp(value)
    except ValueError:
        raise OpforError(f"--set {name}={value}: expected {tp.__name__}") from None
