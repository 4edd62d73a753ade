"""How likely a policy is to break ``reload-on-forward`` in sampled play, on fixed closed-loop states.

    python tools/forward_mass.py RUN [RUN ...] --states-of RUN0 [--behavior FILE] [--episodes 20]
        [--seed 3100] [--argmax]

A sampled policy breaks the kill-box's habit when it samples ``forward`` right after an action
that is neither ``forward`` nor ``reload``. Fifty closed-loop episodes count a few dozen such
breaks, too few to tell two refits apart; the expected count on one fixed set of states is
exact. The tool plays ``RUN0`` (sampling its actions; ``--argmax``: its most probable ones) on
the episodes of ``opfor run --seed S``, the behavior (default the kill-box machine) as a shadow with
owed labels (``opfor clone --dagger-labels owed``), and keeps every step. Then, for each RUN, on
those same windows it sums the probability of ``forward`` at the steps after such an action and
prints one line ``forward_mass run=... expected_breaks=... off_label=...`` per RUN (both per
episode; ``off_label``: the probability off the owed label, summed over every step), then the
five kinds of step (the two actions before, and the label) that carry the most of it.
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict

import numpy as np


def collect(run_path: str, behavior: str, episodes: int, seed: int, sampled: bool) -> dict[str, np.ndarray]:
    """Play ``run_path`` beside ``behavior`` (owed labels): observations, actions taken, labels."""
    from opfor.arena import VOCABULARY, KillBoxEnv, episode_seed
    from opfor.behavior import load_behavior
    from opfor.policies import PolicyAgent, load_run

    run = load_run(run_path)
    shadow = load_behavior(behavior, VOCABULARY)
    agent = PolicyAgent(run, deterministic=not sampled, seed=seed)
    env = KillBoxEnv(config=run.arena)
    read = env.percept_reader.read
    obs_, taken, labels, first = [], [], [], []
    for k in range(episodes):
        obs, _ = env.reset(seed=episode_seed(seed, k))
        agent.reset()
        shadow.reset()
        start = len(taken)
        while True:
            percepts = read(obs)
            label = shadow.act(percepts)
            action = agent.act(obs, percepts)
            state = shadow.states[shadow.state]
            if state.on_enter is not None and action not in (state.on_enter, state.action):
                shadow.owe_entry_action()
            obs_.append(obs)
            taken.append(action)
            labels.append(label)
            first.append(start)
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
    return {
        "obs": np.asarray(obs_, np.float32),
        "taken": np.array(taken),
        "label": np.array(labels),
        "first": np.array(first),
    }


def score(run_path: str, states: dict[str, np.ndarray], episodes: int) -> tuple[dict[str, float], list[str]]:
    """``run_path``'s expected breaks and off-label mass per episode on ``states``, and the top kinds."""
    import torch

    from opfor.arena import ACTIONS
    from opfor.policies import load_run
    from opfor.policies.history import gather_windows

    run = load_run(run_path)
    taken, label, first = states["taken"], states["label"], states["first"]
    rows = np.arange(len(taken))
    probs = []
    with torch.inference_mode():
        for lo in range(0, len(rows), 4096):
            r = rows[lo : lo + 4096]
            logits, _ = run.policy.logits_and_values(
                torch.from_numpy(gather_windows(states["obs"], r, first[r], run.frames))
            )
            probs.append(torch.softmax(logits.double(), -1).numpy())
    p = np.concatenate(probs)
    forward, reload = ACTIONS.index("forward"), ACTIONS.index("reload")
    prev = np.where(rows > first, np.r_[-1, taken[:-1]], -1)
    prev2 = np.where(rows > first + 1, np.r_[-1, -1, taken[:-2]], -1)
    risky = np.flatnonzero((prev >= 0) & (prev != forward) & (prev != reload))
    kinds: dict[str, float] = defaultdict(float)
    for t in risky:
        before = ACTIONS[prev2[t]] if prev2[t] >= 0 else "start"
        kinds[f"{before}>{ACTIONS[prev[t]]} label {ACTIONS[label[t]]}"] += p[t, forward] / episodes
    top = [f"{k}: {v:.3f}" for k, v in sorted(kinds.items(), key=lambda kv: -kv[1])[:5]]
    metrics = {
        "expected_breaks": float(p[risky, forward].sum()) / episodes,
        "off_label": float((1 - p[rows, label]).sum()) / episodes,
    }
    return metrics, top


def main(argv: list[str]) -> int:
    """Collect the states once, then print one line per run."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", metavar="RUN")
    p.add_argument("--states-of", required=True, metavar="RUN0", help="whose closed loop gives the states")
    p.add_argument("--behavior", default="behaviors/killbox_fsm.yaml", metavar="FILE")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=3100)
    p.add_argument("--argmax", action="store_true", help="RUN0 plays its most probable actions")
    args = p.parse_args(argv)
    from opfor.threads import use_torch_threads

    use_torch_threads()  # the rollout asks for one action at a time: more threads only wait
    states = collect(args.states_of, args.behavior, args.episodes, args.seed, not args.argmax)
    for run in args.runs:
        m, top = score(run, states, args.episodes)
        print(f"forward_mass run={run} " + " ".join(f"{k}={v:.3f}" for k, v in m.items()))
        print("    " + "; ".join(top))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
