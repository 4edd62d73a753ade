"""Where a policy's closed-loop agreement with its behavior is lost, per episode and per decision.

    python tools/agreement_losses.py RUN --behavior BEHAVIOR [--episodes 20] [--seed 1000] [--stochastic]

Plays RUN on the episodes of ``--seed`` beside BEHAVIOR as shadow (the trace of ``opfor
retention``) and prints:

- per episode: decisions, agreement, return, and the longest run of decisions the shadow spent in
  one state (a shadow in ``turn_away`` for hundreds of decisions is a policy looping at a wall
  while the machine waits for a turn);
- the return's mean and lowest episode, and the behavior's retention rates;
- the pooled agreement, the median and range of the episodes' agreement, and the pooled agreement
  without the episodes whose return is below 0;
- the lost decisions by the shadow's state and by (the shadow's action, the policy's action);
- the lost decisions at which the policy's observation is one it already acted on earlier in the
  episode, bit for bit (it came back to where it was: a loop), and those made while the shadow had
  been in its state longer than ``--stuck`` decisions;
- the policy's own forward starts (``forward`` after anything else), the share ``s`` made from an
  observation a reload leaves unchanged (no shot fired since the last reload: the magazine is
  full, so a reload changes nothing it sees), and how many of each kind keep ``reload-on-forward``
  (the step before was a reload). A deterministic one-observation policy keeps none of the
  first kind unless it reloads where it reloaded (docs/results.md, DAgger ``mlp``).
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from typing import Any

import numpy as np

from opfor.retention import evaluate_retention
from opfor.retention.check import load_source
from opfor.retention.trace import Trace


def decisions_in_state(trace: Trace) -> np.ndarray:
    """Per decision, how many decisions in a row the shadow has been in its current state (1 on entry)."""
    out = np.ones(len(trace), np.int64)
    first = trace.first_mask()
    for t in range(1, len(trace)):
        if not first[t] and trace.labels[t] == trace.labels[t - 1]:
            out[t] = out[t - 1] + 1
    return out


def loss_counts(trace: Trace, observations: np.ndarray, stuck: int) -> dict[str, Any]:
    """The counts of the module docstring for a trace and the observations it was decided on."""
    same = trace.actions == trace.shadow
    lost = ~same
    returns = trace.episode_total("episode_return")
    in_state = decisions_in_state(trace)
    keys = np.ascontiguousarray(observations)
    keys = keys.view(np.dtype((np.void, keys.dtype.itemsize * keys.shape[1])))[:, 0]
    revisit = np.zeros(len(trace), bool)
    for lo, hi in zip(trace.starts[:-1], trace.starts[1:], strict=True):
        _, first = np.unique(keys[lo:hi], return_index=True)
        revisit[lo:hi] = True
        revisit[lo + first] = False
    per_episode = np.add.reduceat(same.astype(np.int64), trace.starts[:-1]) / trace.lengths
    kept = np.repeat(returns >= 0, trace.lengths)
    names = trace.action_names
    pairs = Counter(zip(trace.shadow[lost].tolist(), trace.actions[lost].tolist(), strict=True))
    forward, reload = trace.action_names.index("forward"), trace.action_names.index("reload")
    prev = np.concatenate([[-1], trace.actions[:-1]])
    prev[trace.starts[:-1]] = -1
    starts = (trace.actions == forward) & (prev != forward) & (prev != -1)
    # Whether a reload at the start's decision changes nothing the policy sees: no shot fired since
    # the last reload (KillBoxEnv's last value), read where the reload was (a kept start: the
    # decision before) or would be (a broken one: the start's own).
    kept = starts & (prev == reload)
    no_shot = observations[:, -1] < 0.5
    unchanged = np.where(kept, np.concatenate([[False], no_shot[:-1]]), no_shot)
    return {
        "episodes": [
            {
                "decisions": int(trace.lengths[k]),
                "agreement": float(per_episode[k]),
                "return": float(returns[k]),
                "longest_state": int(in_state[lo:hi].max()),
                "longest_state_name": trace.label_names[
                    int(trace.labels[lo + int(np.argmax(in_state[lo:hi]))])
                ],
            }
            for k, (lo, hi) in enumerate(zip(trace.starts[:-1], trace.starts[1:], strict=True))
        ],
        "decisions": len(trace),
        "agreement": float(same.mean()),
        "episode_median": float(np.median(per_episode)),
        "below_zero": int((returns < 0).sum()),
        "agreement_without_below_zero": float(same[kept].mean()) if kept.any() else None,
        "lost": int(lost.sum()),
        "lost_by_state": {
            name: (int((trace.labels == i).sum()), int((lost & (trace.labels == i)).sum()))
            for i, name in enumerate(trace.label_names)
        },
        "lost_by_pair": {(names[s], names[a]): n for (s, a), n in pairs.most_common()},
        "lost_at_revisits": int((lost & revisit).sum()),
        "revisits": int(revisit.sum()),
        "lost_when_stuck": int((lost & (in_state > stuck)).sum()),
        "starts": int(starts.sum()),
        "starts_unchanged": int((starts & unchanged).sum()),
        "kept_unchanged": int((kept & unchanged).sum()),
        "kept_changed": int((kept & ~unchanged).sum()),
    }


class _Observing:
    """Wraps an agent and keeps every observation it decides on (a trace keeps percepts only)."""

    def __init__(self, agent):
        self.agent, self.observations = agent, []

    def reset(self) -> None:
        """Reset the wrapped agent."""
        self.agent.reset()

    def act(self, obs: np.ndarray, percepts: list[float]) -> int:
        """The wrapped agent's action; the observation is kept."""
        self.observations.append(obs.copy())
        return self.agent.act(obs, percepts)


def losses(run: str, behavior: str, episodes: int, seed: int, stochastic: bool, stuck: int) -> str:
    """The report of the module docstring, as text."""
    import dataclasses

    source = load_source(run, stochastic=stochastic, seed=seed)
    observing = _Observing(source.agent)
    result = evaluate_retention(dataclasses.replace(source, agent=observing), behavior, None, episodes, seed)
    trace = result.trace
    c = loss_counts(trace, np.array(observing.observations), stuck)
    mode = "sampled" if stochastic else "argmax"
    lines = [
        f"{run} seed {seed} {mode}, {episodes} episodes",
        "episode decisions agreement return longest_state",
    ]
    for k, e in enumerate(c["episodes"]):
        lines.append(
            f"{k} {e['decisions']} {100 * e['agreement']:.1f}% {e['return']:.1f} "
            f"{e['longest_state']} ({e['longest_state_name']})"
        )
    without = c["agreement_without_below_zero"]
    lines.append(
        f"pooled agreement {100 * c['agreement']:.2f}% over {c['decisions']} decisions; episodes' median "
        f"{100 * c['episode_median']:.1f}%, lowest {100 * min(e['agreement'] for e in c['episodes']):.1f}%, "
        f"highest {100 * max(e['agreement'] for e in c['episodes']):.1f}%; without the {c['below_zero']} "
        f"episodes below 0: {'n/a' if without is None else f'{100 * without:.2f}%'}"
    )
    returns = [e["return"] for e in c["episodes"]]
    lines.append(
        f"return mean {np.mean(returns):.2f} lowest {min(returns):.1f}; "
        + "  ".join(f"{r.name} {'n/a' if r.rate is None else f'{100 * r.rate:.1f}%'}" for r in result.rules)
    )
    n = max(1, c["lost"])
    lines.append(f"lost decisions {c['lost']} ({100 * c['lost'] / c['decisions']:.2f}% of all)")
    for name, (total, lost) in c["lost_by_state"].items():
        if total:
            lines.append(
                f"  shadow in {name}: {total} decisions, {lost} lost ({100 * lost / n:.1f}% of the lost)"
            )
    for (s, a), k in list(c["lost_by_pair"].items())[:8]:
        lines.append(f"  shadow {s} / policy {a}: {k} ({100 * k / n:.1f}%)")
    lines.append(
        f"lost at an observation the episode already showed: {c['lost_at_revisits']} "
        f"({100 * c['lost_at_revisits'] / n:.1f}% "
        f"of the lost; {c['revisits']} such decisions); lost while the shadow had been in its state over "
        f"{stuck} decisions: {c['lost_when_stuck']} ({100 * c['lost_when_stuck'] / n:.1f}%)"
    )
    starts, unchanged = c["starts"], c["starts_unchanged"]
    lines.append(
        f"forward starts {starts}: {unchanged} ({100 * unchanged / max(1, starts):.1f}%, s) from an "
        f"observation a reload leaves unchanged, {c['kept_unchanged']} of them after a reload; "
        f"{starts - unchanged} from others, {c['kept_changed']} of them after a reload"
    )
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    """Print the report."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", metavar="RUN")
    p.add_argument("--behavior", required=True, help="the authored behavior, as shadow")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--stochastic", action="store_true", help="sample the policy's actions")
    p.add_argument("--stuck", type=int, default=40, help="decisions in one shadow state counted as stuck")
    args = p.parse_args(argv)
    from opfor.threads import use_torch_threads

    use_torch_threads()  # the rollout asks for one action at a time: more threads only wait
    print(losses(args.run, args.behavior, args.episodes, args.seed, args.stochastic, args.stuck))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
