"""Scripted kill-box policies that keep ``reload-on-forward``: how much return the rule leaves room for.

    python tools/rule_keeping_hunters.py search [--seeds 1000 3000] [--episodes 50] [--grid KEY=V1,V2 ...]
    python tools/rule_keeping_hunters.py measure aim=smallest-bearing search=45 [--seed 0] [--episodes 50]

A hunter reads the raw ray observation (no percepts, no learning) and keeps the authored habit
by construction: it never starts moving forward without reloading at the decision before. What
it varies is what the machine (behaviors/killbox_fsm.yaml) fixes:

- ``aim``: which enemy in sight it turns towards: ``left-first`` (the machine: any enemy on the
  left before any on the right), ``smallest-bearing`` (the fewest decisions of turning, one ray a
  decision) or ``nearest``;
- ``reload``: ``deferred`` reloads only before the next shot or the next forward start, so a shot
  fired since the last reload pays for the reload a forward start needs (+1 instead of the -2 of
  a reload with nothing fired); ``after-kill`` reloads at once after every shot, as the machine
  does on entering ``advance``;
- ``search``: stopped with nothing in sight and no shot to pay the reload, it turns in place for
  up to this many decisions looking for an enemy before it pays an idle reload and walks on;
- ``backoff``: decisions of stepping back when something blocks the way (the machine: 3);
- ``clear``: metres the five rays on the heading must see free before it starts forward.

``search`` plays every combination of a small grid on the validation seeds (never the test seed
0) and prints one line per setting, best mean return last; ``measure`` plays one setting and
prints ``tools/forced_reloads.py``'s figures (return, kills, reloads with nothing fired, the
rule's rate with its 95% interval over the episodes), the mean return's 95% interval, and the
rates of the machine's three retention rules (``opfor retention``'s checker).
"""

from __future__ import annotations

import argparse
import importlib.util
import itertools
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from opfor.arena import ACTIONS, ArenaConfig

FORWARD, BACKWARD, TURN_LEFT, TURN_RIGHT, FIRE, RELOAD = (
    ACTIONS.index(a) for a in ("forward", "backward", "turn_left", "turn_right", "fire", "reload")
)
AIMS = ("left-first", "smallest-bearing", "nearest")
RELOADS = ("deferred", "after-kill")
MACHINE = Path(__file__).resolve().parent.parent / "behaviors" / "killbox_fsm.yaml"
GRID = {
    "aim": AIMS,
    "reload": RELOADS[:1],
    "search": (0, 15, 30, 45, 60, 90),
    "backoff": (0, 3),
    "clear": (5.0, 10.0, 15.0),
}


@dataclass(frozen=True)
class HunterConfig:
    """One member of the family (the module docstring says what each field does)."""

    aim: str = "smallest-bearing"
    reload: str = "deferred"
    search: int = 45
    backoff: int = 0
    clear: float = 5.0

    def __post_init__(self) -> None:
        if self.aim not in AIMS or self.reload not in RELOADS:
            raise ValueError(f"aim must be one of {AIMS} and reload one of {RELOADS}")

    @property
    def label(self) -> str:
        """The setting as ``key=value`` words (what ``measure`` reads back)."""
        return " ".join(f"{k}={v}" for k, v in asdict(self).items())


class Hunter:
    """A scripted policy of the family; an :class:`opfor.evaluate.Agent` of the kill-box's rays."""

    def __init__(self, config: HunterConfig, arena: ArenaConfig | None = None):
        arena = arena or ArenaConfig()
        self.config = config
        self.rays = arena.sensor.rays
        self.centre = self.rays // 2
        self.range = arena.sensor.range
        self.block = arena.sensor.block_distance
        self.block_rays = arena.sensor.block_rays
        self.magazine = arena.weapon.magazine
        self.reset()

    def reset(self) -> None:
        """Start an episode."""
        self.prev = -1
        self.backing = 0  # decisions of stepping back still to take
        self.searched = 0  # decisions turned looking for an enemy since the last forward start
        self.side = TURN_RIGHT  # the way it turned last: a search keeps turning towards the last enemy

    def act(self, obs: np.ndarray, percepts: list[float]) -> int:
        """The action for this observation; the hunter remembers only its last action and counters."""
        self.prev = self._choose(obs)
        return self.prev

    def _choose(self, obs: np.ndarray) -> int:
        c, n = self.config, self.rays
        dist = obs[0 : 5 * n : 5] * self.range
        free = obs[1 : 5 * n : 5] > 0.5
        enemy = obs[2 : 5 * n : 5] > 0.5
        empty = round(float(obs[5 * n]) * self.magazine) == 0
        shot_pending = obs[5 * n + 1] > 0.5
        if enemy[self.centre]:  # the line of fire's first hit is an enemy: the shot kills it
            self.backing = 0
            return RELOAD if empty or shot_pending else FIRE  # each kill's reload is paid, +1
        if shot_pending and c.reload == "after-kill":
            return RELOAD
        cone = range(self.centre - self.block_rays, self.centre + self.block_rays + 1)
        blocked = any(not free[i] and dist[i] < self.block for i in cone)
        if self.backing:
            self.backing -= 1
            return BACKWARD
        if blocked and self.prev in (FORWARD, RELOAD, -1) and c.backoff:
            self.backing = c.backoff - 1
            return BACKWARD
        seen = np.flatnonzero(enemy)
        if len(seen):
            if c.aim == "left-first":
                target = seen[0]
            elif c.aim == "smallest-bearing":
                target = seen[np.argmin(np.abs(seen - self.centre))]
            else:
                target = seen[np.argmin(dist[seen])]
            self.side = TURN_LEFT if target < self.centre else TURN_RIGHT
            return self.side
        if self.prev == FORWARD and not blocked:
            return FORWARD  # already walking: no forward start, nothing to pay
        clear_ahead = all(free[i] or dist[i] >= c.clear for i in cone)
        if self.prev == RELOAD and clear_ahead:
            self.searched = 0
            return FORWARD  # the rule: the decision before this forward start reloaded
        if clear_ahead and (shot_pending or self.searched >= c.search):
            return RELOAD  # paid when a shot is pending; otherwise the idle reload the search could not avoid
        self.searched += 1
        return self.side


def _forced_reloads():
    """tools/forced_reloads.py as a module (tools/ is not a package)."""
    spec = importlib.util.spec_from_file_location(
        "forced_reloads", Path(__file__).with_name("forced_reloads.py")
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def play(config: HunterConfig, episodes: int, seed: int) -> dict[str, float]:
    """``tools/forced_reloads.py``'s per-episode figures for one hunter on the episodes of ``seed``."""
    return _forced_reloads().measure(Hunter(config), episodes, seed, sampled=False)


def authored_rules(config: HunterConfig, episodes: int, seed: int) -> dict[str, float | None]:
    """The rates of the machine's retention rules on the hunter's own rollouts (``opfor retention``)."""
    from opfor.retention.check import evaluate_retention

    return evaluate_retention(Hunter(config), MACHINE, episodes=episodes, seed=seed).rates


def parse_setting(words: list[str]) -> HunterConfig:
    """A :class:`HunterConfig` from ``key=value`` words; unknown keys or bad values exit with a message."""
    fields = HunterConfig.__dataclass_fields__
    values: dict[str, object] = {}
    for word in words:
        key, _, value = word.partition("=")
        if key not in fields or not value:
            raise SystemExit(
                f"rule_keeping_hunters: {word!r} is not key=value with a key of {sorted(fields)}"
            )
        kind = type(getattr(HunterConfig(), key))
        try:
            values[key] = kind(value)
        except ValueError:
            raise SystemExit(
                f"rule_keeping_hunters: {key} must be a {kind.__name__}, got {value!r}"
            ) from None
    try:
        return HunterConfig(**values)
    except ValueError as e:
        raise SystemExit(f"rule_keeping_hunters: {e}") from None


# What a line shows: one seed's figures (with the return's interval over its episodes), or the
# seeds' means of a searched setting (``measure`` gives the intervals, seed by seed).
FIGURES = (
    "return",
    "return_lo",
    "return_hi",
    "kills",
    "wasted_reloads",
    "paid_reloads",
    "wall_hits",
    "starts",
)
SEARCHED = ("return", "kills", "wasted_reloads", "paid_reloads", "wall_hits", "starts")


def _line(figures: dict[str, float], names: tuple[str, ...] = FIGURES) -> str:
    return " ".join(f"{k}={figures[k]:.2f}" for k in names) + f" rule_rate={figures['rule_rate']:.4f}"


def main(argv: list[str]) -> int:
    """``search`` the grid on validation seeds, or ``measure`` one setting."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    search = sub.add_parser("search", help="every setting of the grid, on the validation seeds")
    search.add_argument("--seeds", type=int, nargs="+", default=[1000, 3000])
    search.add_argument("--episodes", type=int, default=50, help="episodes a seed")
    search.add_argument(
        "--grid",
        nargs="*",
        default=[],
        metavar="KEY=V1,V2",
        help="replace one dimension of the grid (e.g. clear=15,20,25 aim=nearest)",
    )
    one = sub.add_parser("measure", help="one setting on one seed, with the authored rules' rates")
    one.add_argument("setting", nargs="*", help="key=value words; the rest default (HunterConfig)")
    one.add_argument("--seed", type=int, default=0)
    one.add_argument("--episodes", type=int, default=50)
    args = p.parse_args(argv)
    if args.command == "measure":
        config = parse_setting(args.setting)
        rates = authored_rules(config, args.episodes, args.seed)
        rules = " ".join(f"{name}={rate:.4f}" for name, rate in rates.items() if rate is not None)
        print(
            f"hunter {config.label} seed={args.seed} {_line(play(config, args.episodes, args.seed))} {rules}"
        )
        return 0
    if 0 in args.seeds:
        raise SystemExit("rule_keeping_hunters: seed 0 holds the test episodes; search on validation seeds")
    grid = dict(GRID)
    for word in args.grid:
        key, _, values = word.partition("=")
        grid[key] = [getattr(parse_setting([f"{key}={v}"]), key) for v in values.split(",")]
    scored = []
    for values in itertools.product(*grid.values()):
        config = HunterConfig(**dict(zip(grid, values, strict=True)))
        per_seed = [play(config, args.episodes, seed) for seed in args.seeds]
        mean = {k: float(np.mean([f[k] for f in per_seed])) for k in per_seed[0]}
        scored.append((mean["return"], config))
        returns = " ".join(
            f"return_{seed}={f['return']:.2f}" for seed, f in zip(args.seeds, per_seed, strict=True)
        )
        print(f"hunter {config.label} {returns} {_line(mean, SEARCHED)}", flush=True)
    best_return, best = max(scored, key=lambda s: s[0])
    print(f"best {best.label} return={best_return:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
