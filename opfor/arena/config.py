"""The kill-box arena's configuration: every number of the arena is a field here and in ``arenas/*.yaml``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from opfor.errors import Diagnostics, Location
from opfor.typedconfig import field, parse_dataclass
from opfor.yamlio import load_yaml_file


@dataclass(frozen=True)
class SoldierConfig:
    """The stationary soldiers: how many, which side, how they are placed."""

    count: int = field(100, "soldiers in the arena", min=0, max=5000)
    enemy_fraction: float = field(0.5, "fraction of soldiers that are enemies", min=0.0, max=1.0)
    radius: float = field(0.75, "body radius in m (what rays and shots hit)", min=0.05, max=10.0)
    min_spacing: float = field(
        3.0, "minimum centre-to-centre distance between soldiers in m", min=0.0, max=1000.0
    )
    spawn_clearance: float = field(
        8.0, "no soldier within this distance of the agent's spawn, m", min=0.0, max=5000.0
    )
    wall_margin: float = field(2.0, "no soldier closer than this to a wall, m", min=0.0, max=5000.0)


@dataclass(frozen=True)
class AgentConfig:
    """The controlled soldier: body and motion."""

    radius: float = field(0.5, "body radius in m", min=0.05, max=10.0)
    forward_speed: float = field(3.0, "speed while the action is forward, m/s", min=0.0, max=100.0)
    backward_speed: float = field(1.5, "speed while the action is backward, m/s", min=0.0, max=100.0)
    turn_rate: float = field(30.0, "turning speed while turning, degrees/s", min=0.0, max=3600.0)


@dataclass(frozen=True)
class WeaponConfig:
    """The agent's rifle: hitscan along the heading."""

    magazine: int = field(10, "rounds per magazine", min=1, max=1000)
    range: float = field(
        150.0, "hitscan range in m (the first soldier on the line within it is hit)", min=0.1, max=20000.0
    )


@dataclass(frozen=True)
class SensorConfig:
    """The ray-cast sensor that makes the observation."""

    rays: int = field(41, "number of rays, odd so that one ray lies on the heading", min=1, max=1001)
    fov: float = field(120.0, "field of view in degrees, spread evenly over the rays", min=0.0, max=360.0)
    range: float = field(30.0, "ray length in m; distances are divided by it", min=0.1, max=20000.0)
    block_distance: float = field(
        3.0, "blocked_ahead: a central ray hits something closer than this, m", min=0.0, max=20000.0
    )
    block_angle: float = field(
        6.0, "blocked_ahead looks at the rays within this many degrees of the heading", min=0.0, max=180.0
    )

    @property
    def block_rays(self) -> int:
        """How many rays on each side of the heading ray blocked_ahead looks at."""
        if self.rays < 2:
            return 0
        spacing = self.fov / (self.rays - 1)
        # The epsilon keeps a ray that lies exactly on block_angle inside the cone.
        return min(int(self.block_angle / spacing + 1e-9), self.rays // 2) if spacing > 0 else self.rays // 2


@dataclass(frozen=True)
class RewardConfig:
    """The paper's Table 1 (each reward within +-1e6, so that returns stay exact floats)."""

    enemy_kill: float = field(1.0, "shooting an enemy", min=-1e6, max=1e6)
    friendly_kill: float = field(-4.0, "shooting an ally", min=-1e6, max=1e6)
    miss: float = field(-2.0, "firing and hitting nothing (dry fire included)", min=-1e6, max=1e6)
    reload_with_shots: float = field(
        1.0, "reloading with shots fired since the last reload", min=-1e6, max=1e6
    )
    reload_without_shots: float = field(-2.0, "reloading with no shots fired", min=-1e6, max=1e6)
    wall_hit: float = field(-10.0, "walking into a boundary wall, once per contact", min=-1e6, max=1e6)


@dataclass(frozen=True)
class ArenaConfig:
    """A whole arena: geometry, soldiers, agent, weapon, sensor, rewards, timing."""

    name: str = field("killbox", "a name for reports")
    size: float = field(100.0, "side of the square arena in m", min=5.0, max=10000.0)
    soldiers: SoldierConfig = field(SoldierConfig(), "the stationary soldiers")
    agent: AgentConfig = field(AgentConfig(), "the controlled soldier")
    weapon: WeaponConfig = field(WeaponConfig(), "the rifle")
    sensor: SensorConfig = field(SensorConfig(), "the ray-cast sensor")
    rewards: RewardConfig = field(RewardConfig(), "reward per event")
    dt: float = field(0.05, "physics substep in s", min=1e-4, max=1.0)
    process_interval: int = field(
        2, "physics substeps per decision (the paper's process interval)", min=1, max=100
    )
    episode_steps: int = field(1000, "decisions per episode before truncation", min=1, max=1_000_000)

    @property
    def decision_seconds(self) -> float:
        """Simulated seconds between two decisions."""
        return self.dt * self.process_interval


def load_arena(path: str | Path) -> ArenaConfig:
    """Read and validate an arena YAML file."""
    node = load_yaml_file(path, "arena file")
    diags = Diagnostics()
    if "kind" in node:
        if node["kind"] != "arena":
            diags.error(node.value_loc("kind"), f"an arena file has 'kind: arena', got '{node['kind']}'")
        del node["kind"]
    config = parse_dataclass(ArenaConfig, node, diags)
    check_arena(config, diags, node.location)
    diags.raise_if_errors()
    return config


def check_arena(config: ArenaConfig, diags: Diagnostics, where: Location | None = None) -> None:
    """Relations between fields that no single field's bounds express."""
    if config.sensor.rays % 2 == 0:
        diags.error(
            where, f"sensor.rays must be odd so that one ray lies on the heading, got {config.sensor.rays}"
        )
    s = config.soldiers
    usable = config.size - 2 * s.wall_margin
    if usable <= 0:
        diags.error(where, "soldiers.wall_margin leaves no room for soldiers")
    if s.spawn_clearance + config.agent.radius >= config.size / 2:
        diags.error(where, "soldiers.spawn_clearance is larger than half the arena")
    # Disc packing bound: more soldiers than fit at this spacing can never be placed.
    if s.count and s.min_spacing > 0 and s.count * (s.min_spacing**2) * 0.9 > usable**2:
        diags.error(where, f"{s.count} soldiers at min_spacing {s.min_spacing} m do not fit in the arena")
