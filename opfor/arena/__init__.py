"""The kill-box arena: a pymunk gymnasium env configured by ``arenas/*.yaml``, and its percepts."""

from opfor.arena.config import ArenaConfig, load_arena
from opfor.arena.killbox import (
    ACTIONS,
    EVENT_NAMES,
    RELOAD_MASK,
    EpisodeStats,
    KillBoxEnv,
    episode_seed,
    repeated_reloads,
    void_actions,
    without_void,
)
from opfor.arena.percepts import PERCEPT_NAMES, PERCEPTS, PerceptReader
from opfor.behavior.base import Vocabulary

ENV_ID = "opfor/KillBox-v0"
CONTINUOUS_ENV_ID = "opfor/KillBoxContinuous-v0"
VOCABULARY = Vocabulary(percepts=PERCEPT_NAMES, actions=ACTIONS)
"""What a behavior written for the kill-box may read and do."""


def register_envs() -> None:
    """Register ``opfor/KillBox-v0`` and ``opfor/KillBoxContinuous-v0`` with gymnasium (idempotent;
    also the gymnasium plugin hook)."""
    import gymnasium

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(ENV_ID, entry_point="opfor.arena.killbox:KillBoxEnv")
    if CONTINUOUS_ENV_ID not in gymnasium.registry:
        gymnasium.register(CONTINUOUS_ENV_ID, entry_point="opfor.arena.continuous:KillBoxContinuousEnv")


__all__ = [
    "ACTIONS",
    "CONTINUOUS_ENV_ID",
    "ENV_ID",
    "EVENT_NAMES",
    "PERCEPTS",
    "PERCEPT_NAMES",
    "RELOAD_MASK",
    "VOCABULARY",
    "ArenaConfig",
    "EpisodeStats",
    "KillBoxEnv",
    "PerceptReader",
    "episode_seed",
    "load_arena",
    "register_envs",
    "repeated_reloads",
    "void_actions",
    "without_void",
]
