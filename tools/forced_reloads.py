"""What keeping ``reload-on-forward`` costs, measured on a policy's own trajectories.

    python tools/forced_reloads.py SOURCE [SOURCE ...] [--episodes 50] [--seed 0] [--sampled]
        [--shield RULE ...]

SOURCE is a run dir or a behavior file. Each is rolled out on the episodes of ``opfor run
--seed S`` and, per episode, the tool counts the decisions that start moving forward, those that
keep the rule (the previous action was a reload) and those that break it, and prices what the
rule would have forced at each broken one: a reload before that step, which the arena pays +1
for when a shot was fired since the last reload and charges 2 for when none was
(docs/results.md, "What the rule costs"). The priced figure leaves out the decision the reload
takes, so the return a rule-keeping version of the trajectory could reach is at most
``return - forced cost``. ``kept_unseen`` counts the kept starts whose reload left the
observation unchanged: there a one-observation policy saw the same input at the reload and at
the forward step. ``kills``, ``paid_reloads``, ``misses``, ``friendly_kills`` and ``wall_hits`` count what the
return is made of. ``rule_rate_lo`` and ``rule_rate_hi`` bound the rule's rate with a 95% bootstrap
over the episodes (a policy's breaks come in bursts, one episode dithering at an obstacle, so the
episodes, not the forward starts, are the independent draws); ``return_lo`` and ``return_hi``
bound the mean return, from the same draws. With ``--shield RULE`` a run plays behind the shield
of its recorded behavior, as ``opfor retention RUN --shield RULE`` and a shielded export do, and
``overrides`` counts the decisions the shield changed an episode. One line per source,
``name metric=value ...``.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from opfor.arena import ACTIONS, ArenaConfig
from opfor.arena.killbox import (
    EVENT_DRY_FIRE,
    EVENT_FRIENDLY_KILL,
    EVENT_KILL,
    EVENT_MISS,
    EVENT_RELOAD,
    EVENT_WALL_HIT,
)
from opfor.errors import OpforError
from opfor.evaluate import rollout
from opfor.retention.check import load_source

FORWARD, RELOAD = ACTIONS.index("forward"), ACTIONS.index("reload")
# What the return is made of, counted per episode from the arena's events: kills (+1), reloads after
# a shot (+1), shots that hit nothing or an empty magazine (-2), allies shot (-4), walls walked into (-10).
EVENT_COUNTS = {
    "kills": EVENT_KILL,
    "paid_reloads": EVENT_RELOAD,
    "misses": EVENT_MISS | EVENT_DRY_FIRE,
    "friendly_kills": EVENT_FRIENDLY_KILL,
    "wall_hits": EVENT_WALL_HIT,
}


def measure(
    spec: str, episodes: int, seed: int, sampled: bool, shield: list[str] | None = None
) -> dict[str, float]:
    """Per-episode means of the forward starts, the rule's verdicts and the forced reloads' price."""
    source = load_source(spec, stochastic=sampled, seed=seed)
    arena = source.arena or ArenaConfig()
    agent = source.agent
    if shield:
        from opfor.policies import load_run
        from opfor.refinement.shield import ShieldedAgent, run_behavior, shield_rules

        behavior = source.behavior or run_behavior(load_run(spec))
        agent = ShieldedAgent(agent, behavior, shield_rules(behavior, shield))
    per_episode: list[dict[str, float]] = []
    counts: dict[str, float] = {}
    prev = [-1]
    prev_obs = [np.zeros(0)]
    overridden = [0]

    def on_step(env, obs: np.ndarray, action: int, reward: float) -> None:
        shot_since_reload = obs[-1] > 0.5  # the observation's last value (KillBoxEnv's docstring)
        if action == FORWARD and prev[0] != FORWARD and prev[0] != -1:
            counts["starts"] += 1
            if prev[0] == RELOAD:
                counts["kept"] += 1
                # The reload changed nothing a one-observation policy sees: the same input asked
                # for a reload one decision earlier.
                counts["kept_unseen"] += bool(np.array_equal(obs, prev_obs[0]))
            else:
                counts["broken"] += 1
                counts["forced_cost"] += -1.0 if shot_since_reload else 2.0
        if action == RELOAD and not shot_since_reload:
            counts["wasted_reloads"] += 1
        events = int(env.unwrapped.last_events)
        for name, bits in EVENT_COUNTS.items():
            counts[name] += bool(events & bits)
        counts["return"] += reward
        prev[0] = action
        prev_obs[0] = obs.copy()

    class Counting:
        def reset(self) -> None:
            if counts:
                per_episode.append(dict(counts))
            counts.update(starts=0, kept=0, kept_unseen=0, broken=0, forced_cost=0.0, wasted_reloads=0)
            counts.update(dict.fromkeys(EVENT_COUNTS, 0))
            counts["return"] = 0.0
            prev[0] = -1
            overridden[0] = agent.stats.overrides if shield else 0
            agent.reset()

        def act(self, obs, percepts):
            action = agent.act(obs, percepts)
            if shield:
                counts["overrides"] = agent.stats.overrides - overridden[0]
            return action

    rollout(Counting(), arena, episodes, seed, on_step=on_step)
    per_episode.append(dict(counts))
    mean = {k: float(np.mean([e[k] for e in per_episode])) for k in per_episode[0]}
    starts = sum(e["starts"] for e in per_episode)
    mean["rule_rate"] = sum(e["kept"] for e in per_episode) / starts if starts else float("nan")
    kept, started = (np.array([e[k] for e in per_episode]) for k in ("kept", "starts"))
    draws = np.random.default_rng(0).integers(len(per_episode), size=(2000, len(per_episode)))
    rates = kept[draws].sum(1) / np.maximum(1, started[draws].sum(1))
    mean["rule_rate_lo"], mean["rule_rate_hi"] = (float(q) for q in np.quantile(rates, [0.025, 0.975]))
    returns = np.array([e["return"] for e in per_episode])[draws].mean(1)
    mean["return_lo"], mean["return_hi"] = (float(q) for q in np.quantile(returns, [0.025, 0.975]))
    mean["return_if_kept_at_most"] = mean["return"] - mean["forced_cost"]
    return mean


def main(argv: list[str]) -> int:
    """Print one line per source."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("sources", nargs="+", metavar="SOURCE")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sampled", action="store_true", help="sample the policies' actions")
    p.add_argument("--shield", action="append", metavar="RULE", help="play runs behind this rule's shield")
    args = p.parse_args(argv)
    from opfor.threads import use_torch_threads

    use_torch_threads()  # the rollout asks for one action at a time: more threads only wait
    for spec in args.sources:
        try:
            m = measure(spec, args.episodes, args.seed, args.sampled, args.shield)
        except OpforError as exc:  # a run without its behavior, an unknown rule: the CLI's message
            from opfor.cli import print_error

            print_error(exc)
            return 1
        mode = "sampled" if args.sampled else "argmax"
        figures = " ".join(f"{k}={v:.4f}" if "rate" in k else f"{k}={v:.2f}" for k, v in m.items())
        print(f"forced_reloads source={spec} mode={mode} {figures}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
