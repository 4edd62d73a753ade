"""Decisions per second of the kill-box env on one core, against the bare pymunk loop.

    python tools/bench/arena.py [--steps 200000]

Runs ``../shared/bench/bare_pymunk.py`` with the arena's ray and soldier counts in the same
command, then ``env.step`` with random actions and with the reference state machine deciding
(percepts read from each observation), and prints one line:
``arena bare_steps_per_s=... random_steps_per_s=... fsm_steps_per_s=... fsm_ratio=...``.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from opfor.arena import VOCABULARY, ArenaConfig, KillBoxEnv, episode_seed
from opfor.behavior import load_behavior

ROOT = Path(__file__).resolve().parents[2]
# ../shared/bench beside the checkout (a worktree one level deeper finds it one level up).
BARE = next(
    (p for p in (d / "shared" / "bench" / "bare_pymunk.py" for d in ROOT.parents[:2]) if p.exists()),
    ROOT.parent / "shared" / "bench" / "bare_pymunk.py",
)


def bare_rate(steps: int, config: ArenaConfig) -> float:
    """Steps/s of the reference loop, one process."""
    if not BARE.exists():
        sys.exit(f"error: {BARE} not found; the bare reference loop lives in ../shared/bench/")
    out = subprocess.run(
        [
            sys.executable,
            str(BARE),
            "--steps",
            str(steps),
            "--rays",
            str(config.sensor.rays),
            "--soldiers",
            str(config.soldiers.count),
        ],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    return float(out.split("steps_per_s=")[1].split()[0])


def env_rate(steps: int, config: ArenaConfig, decide) -> float:
    """Decisions/s of the env with ``decide(obs) -> action`` in the loop, resets included."""
    env = KillBoxEnv(config)
    obs, _ = env.reset(seed=episode_seed(0, 0))
    episode = 0
    start = time.perf_counter()
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(decide(obs))
        if terminated or truncated:
            episode += 1
            obs, _ = env.reset(seed=episode_seed(0, episode))
            if hasattr(decide, "reset"):
                decide.reset()
    return steps / (time.perf_counter() - start)


class FsmDecider:
    """The reference state machine deciding from the percepts of each observation."""

    def __init__(self, config: ArenaConfig):
        self.behavior = load_behavior(ROOT / "behaviors" / "killbox_fsm.yaml", VOCABULARY)
        self.read = KillBoxEnv(config).percept_reader.read

    def reset(self) -> None:
        self.behavior.reset()

    def __call__(self, obs: np.ndarray) -> int:
        return self.behavior.act(self.read(obs))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=200_000)
    args = ap.parse_args()
    config = ArenaConfig()
    env_rate(2000, config, lambda obs: 0)  # compile the kernels before timing
    actions = np.random.default_rng(0).integers(0, 7, size=args.steps).tolist()
    it = iter(actions)
    bare = bare_rate(args.steps, config)
    random_rate = env_rate(args.steps, config, lambda obs: next(it))
    fsm_rate = env_rate(args.steps, config, FsmDecider(config))
    print(
        f"arena bare_steps_per_s={bare:.0f} random_steps_per_s={random_rate:.0f} "
        f"fsm_steps_per_s={fsm_rate:.0f} random_ratio={random_rate / bare:.2f} "
        f"fsm_ratio={fsm_rate / bare:.2f}"
    )


if __name__ == "__main__":
    main()
