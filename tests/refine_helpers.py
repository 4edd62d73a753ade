"""What the refinement tests share: a tiny arena full of enemies, where a clone learns fast."""

from __future__ import annotations

from dataclasses import replace

from opfor.arena import ArenaConfig

BASE = ArenaConfig()


def enemies_arena(name: str, count: int) -> ArenaConfig:
    """A 30 m arena of ``count`` enemies and no allies, episodes of 200 decisions."""
    return replace(
        BASE,
        name=name,
        size=30.0,
        soldiers=replace(BASE.soldiers, count=count, enemy_fraction=1.0),
        episode_steps=200,
    )


TINY_ENEMIES = enemies_arena("tiny-enemies", 24)
