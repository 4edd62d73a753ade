"""Per-decision cost of the reference behavior tree against the reference state machine.

    python tools/bench/behaviors.py [--episodes 10] [--repeats 15] [--seed 0]

Records the percepts of full kill-box episodes once (the state machine deciding, seeds
``episode_seed(seed, k)``), then replays that one stream through both behaviors with no env in
the timed loop: reset at the episode start, ``act`` on every percept list. Each episode is
replayed ``--repeats`` times by each behavior in turn and each keeps its fastest replay of
each episode, so that load on a shared machine (a replay is about a millisecond) hits both
alike; the per-decision figures are the sums of those over all decisions.
The tree is timed twice: as it runs (resuming the running leaf when nothing above it changes)
and ticking every decision from the root (``set_fast_path(False)``). Prints one line:
``behaviors fsm_us=... bt_us=... ratio=... bt_full_tick_us=... decisions=... same_actions=...``;
the target is ``ratio <= 2``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from opfor.arena import VOCABULARY, ArenaConfig, KillBoxEnv, episode_seed
from opfor.behavior import Behavior, load_behavior

ROOT = Path(__file__).resolve().parents[2]


def record_percepts(behavior: Behavior, episodes: int, seed: int) -> list[list[list[float]]]:
    """The percept lists of ``episodes`` full episodes with ``behavior`` deciding."""
    env = KillBoxEnv(ArenaConfig())
    read = env.percept_reader.read
    stream = []
    for k in range(episodes):
        obs, _ = env.reset(seed=episode_seed(seed, k))
        behavior.reset()
        episode = []
        while True:
            percepts = read(obs)
            episode.append(percepts)
            obs, _, terminated, truncated, _ = env.step(behavior.act(percepts))
            if terminated or truncated:
                break
        stream.append(episode)
    return stream


def actions_on(behavior: Behavior, stream: list[list[list[float]]]) -> list[int]:
    """Every action the behavior takes on the stream."""
    out = []
    for episode in stream:
        behavior.reset()
        out.extend(behavior.act(p) for p in episode)
    return out


def seconds_per_episode(behavior: Behavior, episode: list[list[float]]) -> float:
    """Wall time of one replay of an episode, its reset included."""
    act = behavior.act
    start = time.perf_counter()
    behavior.reset()
    for percepts in episode:
        act(percepts)
    return time.perf_counter() - start


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fsm", default=str(ROOT / "behaviors" / "killbox_fsm.yaml"))
    ap.add_argument("--bt", default=str(ROOT / "behaviors" / "killbox_bt.yaml"))
    args = ap.parse_args()
    fsm = load_behavior(args.fsm, VOCABULARY)
    bt = load_behavior(args.bt, VOCABULARY)
    full = load_behavior(args.bt, VOCABULARY)
    full.set_fast_path(False)
    stream = record_percepts(fsm, args.episodes, args.seed)
    decisions = sum(len(e) for e in stream)
    reference = actions_on(fsm, stream)
    same = int(actions_on(bt, stream) == reference == actions_on(full, stream))
    behaviors = {"fsm": fsm, "bt": bt, "full": full}
    best = {key: [float("inf")] * len(stream) for key in behaviors}
    for _ in range(args.repeats):
        for e, episode in enumerate(stream):
            for key, behavior in behaviors.items():
                best[key][e] = min(best[key][e], seconds_per_episode(behavior, episode))
    us = {key: sum(times) / decisions * 1e6 for key, times in best.items()}
    print(
        f"behaviors fsm_us={us['fsm']:.3f} bt_us={us['bt']:.3f} ratio={us['bt'] / us['fsm']:.2f} "
        f"bt_full_tick_us={us['full']:.3f} decisions={decisions} same_actions={same}"
    )


if __name__ == "__main__":
    main()
