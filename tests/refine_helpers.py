"""What the refinement tests share: a tiny arena full of enemies, where a clone learns fast."""

from __future__ import annotations

from dataclasses import replace

from opfor.arena import ArenaConfig

BASE = ArenaConfig()
TINY_ENEMIES = replace(
    BASE,
    name="tiny-enemies",
    size=30.0,
    soldiers=replace(BASE.soldiers, count=24, enemy_fraction=1.0),
    episode_steps=200,
)
