"""DAgger (Ross, Gordon & Bagnell, AISTATS 2011): clones that hold up on their own trajectories.

A clone is trained on the states the authored behavior visits; acting on its own, it drifts into
states the behavior never showed it, and its errors compound there (the one-observation ``mlp``
agrees with the machine on 97% of recorded decisions and 60% of its own). The arena has the cure
at hand: the authored behavior can label any state. ``opfor clone DATASET ... --dagger ROUNDS``
(:func:`dagger_clone`) does, after the first fit on the recording:

1. roll the policy out in the arena, the behavior running as a shadow on the same percepts
   (its state and timers follow the trajectory), executing the behavior's action with
   probability ``beta ** round`` and the policy's otherwise, the policy playing its most
   probable action in one episode and sampling in the next (:func:`collect_round`): a clone is
   deployed either way, and the states each way reaches differ;
2. label every visited step with the behavior's action and state (``dagger.labels``; with
   ``cost-to-go``, the steps where a policy of one observation cycles get the action whose
   branch, the arena restored to the step and the policy playing on, disagrees least with the
   behavior: :class:`CostToGo`);
3. add those steps to the dataset as new shards of the same format (``shards/dagger-RRR-NNNNN``),
   each marked with its round in ``meta.json`` (``opfor dataset info`` lists the rounds);
4. refit: continue from the previous fit's weights for ``dagger.epochs`` epochs on the aggregate
   (a round's steps ``dagger.weight`` times an epoch, the recording's ``dagger.recording_weight``
   times, 0 leaving it out; a round's owed steps, :func:`owed_rows`, ``dagger.focus - 1`` times
   more, its steps that revisit an observation, :func:`revisit_rows`, ``dagger.loop_weight - 1``
   times more; with ``dagger.rule_loss`` > 0, at every round decision where an action
   would break one of the behavior's per-decision retention rules, the loss adds
   ``rule_loss * -log pi(the actions that break none)``, :func:`rule_breaking`).

The run is the fit with the highest closed-loop agreement (``dagger.keep``; ``last``: the last
fit; ``rules``: the highest lowest retention rate in sampled play): a refit on a grown dataset
can be worse than the one before it (measured at the tutorial's scale: 96.4% after the second
round, 91.1% after the third), and the check runs on validation seeds, never the test seeds.

After every fit the policy's closed-loop agreement with the behavior (argmax actions, the
behavior as shadow) and its retention rates are measured on fixed validation seeds and printed.
Windows (``mlp-fs``, ``gpt2``) come for free: a round's shards are whole episodes, so the
windows the refit gathers reach back exactly as far as the policy saw.

Every fit lives in ``RUN/dagger/fit-K`` (each resumable like any clone); the kept one is copied
into the run itself. An interrupted DAgger clone continues with ``--resume``: finished fits and rounds
are kept, a round whose shards were not all written is collected again.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from opfor.arena import (
    RELOAD_MASK,
    VOCABULARY,
    ArenaConfig,
    KillBoxEnv,
    episode_seed,
    repeated_reloads,
    void_actions,
    without_void,
)
from opfor.behavior import BUILDERS, Behavior
from opfor.behavior.fsm import StateMachine
from opfor.data import Dataset, load_dataset
from opfor.data.store import (
    COLUMNS,
    META,
    SHARDS,
    Column,
    dataset_sha256,
    read_meta,
    return_stats,
    write_json_atomic,
    write_shard,
)
from opfor.errors import Diagnostics, OpforError, did_you_mean
from opfor.typedconfig import field
from opfor.yamlio import load_yaml_text

if TYPE_CHECKING:
    from opfor.refinement.online import DecisionChecker

ACTION_MODES = ("argmax", "sampled", "both")
LABELS = ("shadow", "owed", "resync", "cost-to-go")
BRANCH = ("repeats", "disagreements", "all")
KEEP = ("best", "last", "rules")
WORK = "dagger"
STATE = "state.json"
TMP = ".dagger-tmp"
# A round's shards carry two columns more than a recording's: what the policy played, and at each
# decision the actions that would have broken a rule there (the rule-mass loss reads them).
ROUND_COLUMNS = (
    *COLUMNS,
    Column(
        "taken", "int64", "step", "the action executed at the step (the policy's, or by beta the behavior's)"
    ),
    Column("breaking", "bool", "step", "per action: taking it at the step breaks a per-decision rule"),
)


@dataclass(frozen=True)
class DaggerConfig:
    """The DAgger loop of ``opfor clone --dagger ROUNDS``."""

    rounds: int = field(
        0, "rounds of roll out, label, aggregate and refit after the first fit; 0: none", min=0
    )
    beta: float = field(
        0.0,
        "round r executes the behavior's action with probability beta**r (0: the policy's alone)",
        min=0.0,
        max=1.0,
    )
    episodes: int = field(50, "episodes the policy plays (and the behavior labels) each round", min=1)
    epochs: int = field(2, "epochs of each refit on the aggregated dataset, from the previous weights", min=1)
    lr: float = field(0.0, "peak learning rate of the refits (0: the clone's --lr)", min=0.0)
    weight: int = field(
        1, "each step of a round is trained on this many times per refit epoch (the recording's once)", min=1
    )
    recording_weight: int = field(
        1,
        "each recorded step is trained on this many times per refit epoch; 0: the refits train on the "
        "rounds alone (from the previous fit's weights), as in Ross et al., whose first round is the "
        "only expert data",
        min=0,
    )
    focus: int = field(
        1,
        "each owed step of a round (labelled with its state's on_enter action after the policy left "
        "the state's activity: the reload after a stray step back; --dagger-labels owed or resync) "
        "is trained on this many times per refit epoch",
        min=1,
    )
    loop_weight: int = field(
        1,
        "each step of a round whose observation its episode already showed bit for bit (the policy "
        "came back to where it was: a loop at a wall, a reload that changed nothing it sees) is trained "
        "N - 1 more times per refit epoch than the round's other steps; such steps' labels are the "
        "ones that leave the loop",
        min=1,
    )
    actions: str = field(
        "both",
        "how the policy acts in the rounds: argmax (its most probable action), sampled, or both "
        "(alternate episodes), so the states of either way of acting are labelled",
    )
    labels: str = field(
        "shadow",
        "shadow: each step is labelled with the behavior's action as it runs beside the trajectory; "
        "owed: after a step that leaves a state machine's state (neither its action nor its on_enter "
        "action) the on_enter action is the label until the policy takes it; resync: owed, and a "
        "decision into a new state where the policy kept the old state's action is undone (the machine "
        "stays, one decision longer, and moves at the next), so its timers count the policy's steps; "
        "cost-to-go (AggreVaTe / LOLS; a one-observation policy and a state machine): at the steps of "
        "--dagger-branch, each action is tried from the episode's exact state and the policy plays on "
        "for --dagger-horizon decisions in all, the behavior shadowing; the label is the action whose "
        "branch disagrees with the behavior least (ties: the behavior's action, then the policy's)",
    )
    horizon: int = field(
        10,
        "decisions each branch of --dagger-labels cost-to-go plays (the tried action and the policy's "
        "argmax after it); its cost is the number of them where the behavior would act otherwise",
        min=1,
    )
    rule_cost: float = field(
        0.0,
        "cost-to-go labels: what a tried action costs more when taking it breaks one of the "
        "behavior's per-decision retention rules at the step (fire with no enemy ahead, forward "
        "without the reload); above --dagger-horizon, a label breaks a rule only where every action does",
        min=0.0,
    )
    rule_cost_ahead: float = field(
        0.0,
        "cost-to-go labels: what each decision of a branch after the tried action costs more when it "
        "breaks a rule that --dagger-rule-cost charges, so an action pays for the breaks it leads "
        "into (a turn after which the policy starts forward without the reload); keep it well below "
        "--dagger-horizon, or waiting, which breaks nothing, becomes the cheapest label (0: none)",
        min=0.0,
    )
    cost_rules: str = field(
        "",
        "comma-separated names of the rules --dagger-rule-cost charges for (empty: every per-decision "
        "rule of the behavior)",
    )
    branch: str = field(
        "repeats",
        "the steps --dagger-labels cost-to-go branches at (the others keep the behavior's label): "
        "repeats, the steps whose observation its episode shows more than once (every visit, the "
        "first included: where a policy of one observation cycles); disagreements, those and the "
        "steps where the policy acted otherwise than the behavior (once a refit leaves a cycle, "
        "its first visits are no longer repeats, and the behavior's label there would lead it "
        "back in); or all",
    )
    rule_loss: float = field(
        0.0,
        "weight of the rule-mass loss of the refits: at each round decision where an action would break "
        "one of the behavior's per-decision retention rules (reload-on-forward: forward after anything "
        "but forward or reload), -log of the probability the policy gives the actions that break none "
        "(0: off)",
        min=0.0,
    )
    as_shipped: bool = field(
        False,
        "the rounds play the policy as it ships: where its run voids a reload right after a reload "
        "(Run.void_repeated_reload), such a choice is drawn again from the other actions, in the "
        "rounds and in the cost-to-go branches, and the refits score the step after an executed "
        "reload on the other actions only (the distribution the policy plays there); off: the rounds "
        "play the policy's own second reloads, so the behavior labels them",
    )
    seed: int = field(2000, "round r's episodes are reset with episode_seed(seed + r, k)")
    eval_episodes: int = field(20, "episodes of the closed-loop check after each fit", min=1)
    eval_seed: int = field(1000, "seed of the closed-loop check's episodes (validation seeds)")
    keep: str = field(
        "best",
        "which fit becomes the run: best (the highest closed-loop agreement on the check's validation "
        "episodes), last, or rules (the check also samples the policy's actions in as many episodes: "
        "the fit whose lowest retention rate there is highest, ties by agreement)",
    )

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict."""
        return dataclasses.asdict(self)

    def cost_rule_names(self) -> tuple[str, ...]:
        """The rule names of ``cost_rules`` (empty: every per-decision rule)."""
        return tuple(n.strip() for n in self.cost_rules.split(",") if n.strip())


def recorded_behavior(dataset: Dataset) -> Behavior:
    """The behavior a dataset was recorded with, rebuilt from the text stored in its metadata."""
    b = dataset.meta["behavior"]
    diags = Diagnostics()
    behavior = BUILDERS[b["kind"]](
        load_yaml_text(b["text"], b["source"]), b["source"], b["text"], VOCABULARY, diags
    )
    diags.raise_if_errors()
    if tuple(behavior.labels) != dataset.label_names:
        raise OpforError(f"{dataset.path}: the recorded behavior's states do not match the dataset's labels")
    return behavior


@dataclass
class RoundData:
    """One round's visited steps, labelled: step columns, per-episode rows, and what it measured."""

    columns: dict[str, np.ndarray]
    episodes: list[list[Any]]  # [episode, start, stop, return, terminated], rows local to the round
    agreement: float  # share of steps where the policy's own choice was the behavior's
    returns: list[float]
    branching: dict[str, Any] | None = None  # cost-to-go labels: steps branched, relabelled, seconds


def collect_round(
    policy_run,
    behavior: Behavior,
    arena: ArenaConfig,
    dagger: DaggerConfig,
    seed: int,
    beta: float,
    first_episode: int,
) -> RoundData:
    """Play ``dagger.episodes`` episodes with the policy (the behavior's action with probability ``beta``).

    The round's settings are ``dagger``'s (:class:`DaggerConfig`), named below without it.
    ``actions``: the policy plays its most probable action (``argmax``), samples it
    (``sampled``), or alternates between the two from episode to episode (``both``).

    Every visited step is labelled with what the behavior, shadowing the trajectory on the same
    percepts, would do there (``actions``) and the state it is in (``label``); the observation,
    reward, events and ends are those of the step actually taken.

    ``labels="owed"`` (state machines): a step taken in a state with an on_enter action that is
    neither that action nor the state's own (turning or backing while the machine is in
    ``advance``) leaves the state's activity, so going back to it is an entry again: the next
    step is labelled with the on_enter action (the reload), until it is taken or the state
    changes. The plain shadow did its reload in its own mind when it entered and labels every
    later step ``forward``: a policy that fell out of step with the machine (late out of a turn,
    a stray step back) learns to start forward without the reload, the authored habit broken by
    its own labels.

    ``labels="resync"``: owed, and the machine's memory follows the policy when the policy is
    late. A decision that moved the machine into a new state while the policy kept doing the old
    state's action (one more step forward at the line where the machine backs off, one more step
    back or turn) is undone: the machine is still in the old state, one decision longer, and
    takes the transition (and labels its entry action) at the next decision if it still holds.
    The shadow's timers then count the steps the policy took: the three steps back start where
    the policy starts backing, as in the recording, instead of ending a step early.

    ``labels="cost-to-go"``: after each episode, the steps ``branch`` selects are labelled by
    :class:`CostToGo` (``horizon`` decisions a branch, ``rule_cost`` more for a tried action that
    breaks a per-decision rule there: one of ``cost_rules``, or any when it is empty), the others
    with the behavior's action;
    ``RoundData.branching`` counts what it did.

    ``as_shipped``: the policy plays as its run ships, a reload right after a reload drawn again
    where the run voids one (:attr:`~opfor.policies.Run.void_repeated_reload`), in the episodes and
    in the cost-to-go branches.
    """
    from opfor.policies import PolicyAgent
    from opfor.refinement.online import DecisionChecker
    from opfor.retention.check import shadow_of

    episodes, actions, labels, horizon = dagger.episodes, dagger.actions, dagger.labels, dagger.horizon
    branch, rule_cost, cost_rules = dagger.branch, dagger.rule_cost, dagger.cost_rule_names()
    as_shipped, rule_cost_ahead = dagger.as_shipped, dagger.rule_cost_ahead
    shadow = shadow_of(behavior)
    checker = DecisionChecker(decision_rules(behavior), behavior)
    names = [r.name for r in checker.rules]
    charged = [names.index(name) for name in cost_rules] if cost_rules else list(range(len(names)))
    charged_breaks = []
    owed, resync = labels in ("owed", "resync"), labels == "resync"
    # By default the round plays the policy's own second reloads: the behavior's label there is the
    # correction DAgger is for, where the play-time check (Run.void_repeated_reload) would hide it.
    played = policy_run if as_shipped else dataclasses.replace(policy_run, void_repeated_reload=False)
    agents = {
        mode: PolicyAgent(played, deterministic=mode == "argmax", seed=seed) for mode in ("argmax", "sampled")
    }
    modes = ["argmax", "sampled"] if actions == "both" else [actions]
    rng = np.random.default_rng([seed, 0xDA66E5])
    env = KillBoxEnv(config=arena)
    read = env.percept_reader.read
    cols: dict[str, list] = {k: [] for k in ("obs", "actions", "rewards", "terminated", "truncated")}
    cols |= {k: [] for k in ("episode", "step", "label", "events", "final_obs", "taken", "breaking")}
    n_actions = int(env.action_space.n)
    rows, returns, agree = [], [], 0
    branching = {"branched": 0, "relabelled": 0, "seconds": 0.0}
    cost_to_go = None
    if labels == "cost-to-go":
        ahead = DecisionChecker([checker.rules[i] for i in charged], behavior) if rule_cost_ahead else None
        cost_to_go = CostToGo(played, behavior, arena, horizon, ahead, rule_cost_ahead)
    for k in range(episodes):
        obs, _ = env.reset(seed=episode_seed(seed, k))
        branch_points = []
        agent = agents[modes[k % len(modes)]]
        shadow.reset()
        agent.reset()
        checker.reset()
        start, total, t = len(cols["actions"]), 0.0, 0
        while True:
            percepts = read(obs)
            before = shadow.memory() if resync or cost_to_go else None
            if cost_to_go:
                branch_points.append((env.snapshot(), before, list(checker.rows)))
            label_action = shadow.act(percepts)
            own = agent.act(obs, percepts)
            agree += own == label_action
            executed = label_action if beta > 0 and rng.random() < beta else own
            agent.previous = executed  # what the play-time check reads, where beta overrode the policy
            label_index = shadow.label_index
            per_rule = checker.breaking(n_actions, label_action, label_index, percepts)
            breaking = per_rule.any(axis=1)
            if cost_to_go:
                charged_breaks.append(per_rule[:, charged].any(axis=1))
            if (
                resync
                and shadow.state != before[0]
                and executed != label_action
                and executed == shadow.states[before[0]].action
            ):
                shadow.recall((before[0], before[1] + 1, before[2]))
            elif owed:
                state = shadow.states[shadow.state]
                if state.on_enter is not None and executed not in (state.on_enter, state.action):
                    shadow.owe_entry_action()
            next_obs, reward, terminated, truncated, _ = env.step(executed)
            checker.record(executed, label_action, label_index, percepts, env.last_events, reward)
            for name, value in (
                ("obs", obs),
                ("actions", label_action),
                ("rewards", reward),
                ("terminated", terminated),
                ("truncated", truncated),
                ("episode", first_episode + k),
                ("step", t),
                ("label", label_index),
                ("events", env.last_events),
                ("taken", executed),
                ("breaking", breaking),
            ):
                cols[name].append(value)
            total += reward
            t += 1
            obs = next_obs
            if terminated or truncated:
                break
        if cost_to_go:
            started = time.perf_counter()
            episode_obs = np.asarray(cols["obs"][start:])
            disagree = np.asarray(cols["taken"][start:]) != np.asarray(cols["actions"][start:])
            for t in branch_steps(episode_obs, branch, disagree):
                breaking = charged_breaks[start + t]
                # Above the horizon a rule-breaking action costs more than any other branch can:
                # it is not played out unless every action breaks a rule.
                skip = breaking if rule_cost > horizon and not breaking.all() else None
                snapshot, memory, decided = branch_points[t]
                costs = cost_to_go.costs(snapshot, memory, episode_obs[t], skip, decided)
                costs += rule_cost * breaking
                shadow_action = cols["actions"][start + t]
                best = cheapest(costs, shadow_action, cols["taken"][start + t])
                branching["branched"] += 1
                branching["relabelled"] += best != shadow_action
                cols["actions"][start + t] = best
            branching["seconds"] += time.perf_counter() - started
        cols["final_obs"].append(obs)
        rows.append([first_episode + k, start, len(cols["actions"]), total, bool(terminated)])
        returns.append(total)
    steps = len(cols["actions"])
    return RoundData(
        {k: np.asarray(v) for k, v in cols.items()},
        rows,
        agree / max(1, steps),
        returns,
        branching if cost_to_go else None,
    )


def branch_steps(obs: np.ndarray, branch: str, disagree: np.ndarray | None = None) -> np.ndarray:
    """The steps of one episode that cost-to-go labels branch at (``DaggerConfig.branch``).

    ``obs``: the episode's observations; ``disagree``: per step, whether the policy acted otherwise
    than the behavior (``branch="disagreements"``).
    """
    if branch == "all":
        return np.arange(len(obs))
    obs = np.ascontiguousarray(obs)
    keys = obs.view(np.dtype((np.void, obs.dtype.itemsize * obs.shape[1])))[:, 0]
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    selected = counts[inverse.ravel()] > 1
    if branch == "disagreements":
        selected |= disagree
    return np.flatnonzero(selected)


def cheapest(costs: np.ndarray, shadow: int, own: int) -> int:
    """The action of least cost; ties go to the behavior's action, then the policy's, then the first."""
    least = costs.min()
    for action in (shadow, own):
        if costs[action] == least:
            return int(action)
    return int(np.argmin(costs))


class CostToGo:
    """Cost-to-go labels (AggreVaTe, Ross & Bagnell 2014; LOLS, Chang et al. 2015) for one round.

    At a visited state, every action the policy may take there is tried: the arena is restored to
    the state (:meth:`~opfor.arena.KillBoxEnv.restore`), the behavior's memory to what it was
    (``StateMachine.recall``), the action taken, and then the policy's most probable action for
    ``horizon - 1`` more decisions, the behavior shadowing each branch on its percepts. A branch's
    cost is the number of its decisions where the behavior would act otherwise. The machine's
    immediate label asks for memory at an aliased observation (its first step back at a block
    looks like the approach before it); a policy of one observation that obeys it cycles, and the
    cycle's disagreements are in that action's cost, not in the turn's.

    The label changes what the policy does at this observation wherever it sees it, so a branch
    that comes back to the observation it started from takes the tried action there again, not
    the policy's: an action that changes nothing the policy sees (a wait, a reload with nothing
    fired) is then tried for the whole horizon, as a refit that learned it would play it.

    Where the run voids a reload right after a reload (:attr:`~opfor.policies.Run.void_repeated_reload`),
    so do the branches: such a choice, the tried action's repeat included, is drawn again as the
    policy's most probable other action.

    The branches run side by side, one arena and one shadow each, the policy asked once per
    decision for all of them. The policy must read one observation (``mlp``): a window would
    need the branch's history.
    """

    def __init__(
        self,
        policy_run,
        behavior: Behavior,
        arena: ArenaConfig,
        horizon: int,
        checker: DecisionChecker | None = None,
        rule_cost: float = 0.0,
    ):
        from opfor.retention.check import shadow_of

        self.checker, self.rule_cost = checker, rule_cost
        self.policy = policy_run.policy
        self.skip_repeated_reload = policy_run.void_repeated_reload
        self.horizon = horizon
        self.envs = [KillBoxEnv(config=arena) for _ in range(int(self.policy.action_space.n))]
        self.shadows = [shadow_of(behavior) for _ in self.envs]
        self.read = self.envs[0].percept_reader.read
        for env in self.envs:
            env.reset()

    def costs(
        self, snapshot, memory, obs: np.ndarray, skip: np.ndarray | None = None, decided: list | None = None
    ) -> np.ndarray:
        """Per action, the disagreements of its branch from ``snapshot`` (inf: a void action).

        ``snapshot`` is the arena's before the decision (:meth:`~opfor.arena.KillBoxEnv.snapshot`),
        ``memory`` the behavior's (``StateMachine.memory``), ``obs`` what the policy sees there,
        ``decided`` the episode's decisions before it (:class:`DecisionChecker` rows, oldest first:
        the previous action and what the rules read of the past); ``skip``, per action, not
        to play out (inf as well). With a checker, ``rule_cost`` more for each decision after the
        tried action that breaks one of its rules (the tried action's own break is the caller's).
        """
        import torch

        decided = decided or []
        tried = np.arange(len(self.envs))
        void = void_actions(obs) | (False if skip is None else skip)
        if self.skip_repeated_reload:
            void |= repeated_reloads(tried, decided[-1][0] if decided else -1)
        cost = np.where(void, np.inf, 0.0)
        live = [a for a in range(len(cost)) if cost[a] == 0]
        root = obs.tobytes()
        current = {a: obs for a in live}
        chosen = {a: a for a in live}
        branches = {a: [] for a in live}
        for a in live:
            self.envs[a].restore(snapshot)
            self.shadows[a].recall(memory)
        for h in range(self.horizon):
            if not live:
                break
            if h:
                batch = np.stack([current[a] for a in live])
                with torch.inference_mode():
                    logits, _ = self.policy.logits_and_values(torch.from_numpy(batch)[:, None])
                probs = without_void(torch.softmax(logits, -1).numpy(), void_actions(batch))
                own, other = probs.argmax(-1), without_void(probs, RELOAD_MASK).argmax(-1)
                for i, a in enumerate(live):
                    action = a if current[a].tobytes() == root else int(own[i])
                    if self.skip_repeated_reload and repeated_reloads(action, chosen[a]):
                        action = int(other[i])
                    chosen[a] = action
            for a in list(live):
                percepts, shadow = self.read(current[a]), self.shadows[a]
                label = shadow.act(percepts)
                cost[a] += chosen[a] != label
                current[a], reward, terminated, truncated, _ = self.envs[a].step(chosen[a])
                branches[a].append(
                    (chosen[a], label, shadow.label_index, percepts, self.envs[a].last_events, reward)
                )
                if terminated or truncated:
                    live.remove(a)
        if self.checker is not None and self.checker.rules:
            self.checker.rows.clear()
            self.checker.rows.extend(decided)
            for a, broken in zip(
                branches, self.checker.continuation_breaks(list(branches.values())), strict=True
            ):
                cost[a] += self.rule_cost * np.count_nonzero(broken[1:].any(axis=1))
        return cost


def add_round(path: Path, data: RoundData, round_info: dict[str, Any], shard_episodes: int) -> dict[str, Any]:
    """Append a round's steps to the dataset at ``path`` as new shards marked with the round."""
    meta = read_meta(path)
    shards_dir = path / SHARDS
    # write_shard names a shard by its index, as the recorder does; a round's shards are written
    # aside and renamed into place with their round in the name, so the recorder never takes one
    # for its own and a killed round leaves nothing half-written among the shards.
    aside = shards_dir / TMP
    aside.mkdir(exist_ok=True)
    r = round_info["round"]
    entries = []
    for i in range(0, len(data.episodes), shard_episodes):
        eps = data.episodes[i : i + shard_episodes]
        lo, hi = eps[0][1], eps[-1][2]
        cols = {k: v[lo:hi] for k, v in data.columns.items() if k != "final_obs"}
        cols["final_obs"] = data.columns["final_obs"][i : i + len(eps)]
        local = [[e[0], e[1] - lo, e[2] - lo, e[3], e[4]] for e in eps]
        index = len(meta["shards"]) + len(entries)
        entry = write_shard(aside, index, eps[0][0], cols, local, schema=ROUND_COLUMNS)
        name = f"dagger-{r:03d}-{i // shard_episodes:05d}"
        (aside / entry["name"]).rename(shards_dir / name)
        entries.append({**entry, "name": name, "dagger_round": r})
    meta["shards"] = [*meta["shards"], *entries]
    steps = sum(e["steps"] for e in entries)
    info = {
        **round_info,
        "shards": [e["name"] for e in entries],
        "steps": steps,
        "episodes": len(data.episodes),
    }
    meta["dagger"] = {"rounds": [*meta.get("dagger", {}).get("rounds", []), info]}
    counts = meta["counts"]
    counts["steps"] += steps
    counts["episodes"] += len(data.episodes)
    counts["shards"] += len(entries)
    counts["terminated"] += sum(bool(e[4]) for e in data.episodes)
    counts["truncated"] += sum(not e[4] for e in data.episodes)
    counts["mean_episode_length"] = counts["steps"] / counts["episodes"]
    meta["sha256"] = dataset_sha256(meta)
    write_json_atomic(path / META, meta)
    return info


def round_repeats(dataset: Dataset, weight: int, recording_weight: int = 1) -> np.ndarray:
    """Per train episode, its copies in a refit epoch: ``weight`` in a round, else ``recording_weight``."""
    in_round = np.array([bool(e.get("dagger_round")) for e in dataset.meta["shards"]])
    shard_of = np.array([dataset.episodes[k].shard for k in dataset.train_episodes], dtype=np.int64)
    return np.where(in_round[shard_of], weight, recording_weight)


def owed_rows(dataset: Dataset, behavior: Behavior) -> np.ndarray:
    """Global rows of the rounds' owed steps: the on_enter action, the state the same as the step before.

    At an entry the state changes with the step; a label that repeats the entry action inside the
    state is one the policy owes after leaving the state's activity (``labels="owed"``).
    """
    if not isinstance(behavior, StateMachine):
        return np.zeros(0, np.int64)
    on_enter = np.array([-1 if s.on_enter is None else s.on_enter for s in behavior.states], np.int64)
    rows = []
    for k, entry in enumerate(dataset.meta["shards"]):
        if not entry.get("dagger_round"):
            continue
        shard = dataset.shards[k]
        actions, labels = np.asarray(shard.actions, np.int64), np.asarray(shard.label, np.int64)
        steps = np.asarray(shard.step, np.int64)
        owed = (actions == on_enter[labels]) & (steps > 0)
        owed[1:] &= labels[1:] == labels[:-1]
        owed[0] = False
        rows.append(dataset.offsets[k] + np.flatnonzero(owed))
    return np.concatenate(rows) if rows else np.zeros(0, np.int64)


def revisit_rows(dataset: Dataset) -> np.ndarray:
    """Global rows of the rounds' steps whose observation appeared bit for bit earlier in the episode."""
    in_round = [bool(entry.get("dagger_round")) for entry in dataset.meta["shards"]]
    rows = []
    for ref in dataset.episodes:
        if not in_round[ref.shard]:
            continue
        obs = np.ascontiguousarray(dataset.shards[ref.shard].obs[ref.start : ref.stop])
        keys = obs.view(np.dtype((np.void, obs.dtype.itemsize * obs.shape[1])))[:, 0]
        again = np.ones(len(keys), bool)
        again[np.unique(keys, return_index=True)[1]] = False
        rows.append(dataset.offsets[ref.shard] + ref.start + np.flatnonzero(again))
    return np.concatenate(rows) if rows else np.zeros(0, np.int64)


def decision_rules(behavior: Behavior) -> list:
    """The behavior's per-decision retention rules whose verdict is known when the decision is taken."""
    from opfor.refinement.online import decision_time_problem
    from opfor.retention.rules import load_rules

    return [r for r in load_rules(behavior) if r.kind == "step" and decision_time_problem(r) is None]


def rule_breaking(dataset: Dataset) -> np.ndarray:
    """Per global row, the actions that break a per-decision rule there: the rounds' ``breaking``
    column (:data:`ROUND_COLUMNS`), all False on the recording's rows, where the behavior acted."""
    out = np.zeros((dataset.num_steps, len(dataset.action_names)), bool)
    for k, entry in enumerate(dataset.meta["shards"]):
        if not entry.get("dagger_round"):
            continue
        file = dataset.shards[k].path / "breaking.npy"
        if not file.is_file():
            raise OpforError(
                f"{file.parent}: a DAgger round written before rounds stored the rules' breaking actions",
                hint="--dagger-rule-loss needs rounds collected by this version: start from a copy of "
                "the recording without rounds",
            )
        lo, hi = dataset.offsets[k], dataset.offsets[k + 1]
        out[lo:hi] = np.load(file, allow_pickle=False)
    return out


def reload_voided(dataset: Dataset, previous_fit) -> tuple[np.ndarray, int] | None:
    """``clone``'s ``void`` for a refit of ``--dagger-as-shipped``: per global row, whether the step
    before it in its episode executed a reload, where ``previous_fit`` plays a reload there as void
    (None where its run does not)."""
    if not previous_fit.void_repeated_reload:
        return None
    reload = dataset.action_names.index("reload")
    parts = []
    for shard, entry in zip(dataset.shards, dataset.meta["shards"], strict=True):
        # A round's steps executed the policy's (or by beta the behavior's) action, not the label.
        taken = np.load(shard.path / "taken.npy") if entry.get("dagger_round") else np.asarray(shard.actions)
        step = np.asarray(shard.step)
        parts.append(np.r_[False, (taken[:-1] == reload) & (step[1:] > 0)])
    return np.concatenate(parts), reload


def refit_extra_rows(dataset: Dataset, behavior: Behavior, dagger: DaggerConfig) -> np.ndarray:
    """The rows a refit epoch trains on more than once: owed steps ``focus - 1`` times more, and
    steps that revisit an observation ``loop_weight - 1`` times more."""
    owed = owed_rows(dataset, behavior) if dagger.focus > 1 else np.zeros(0, np.int64)
    loops = revisit_rows(dataset) if dagger.loop_weight > 1 else np.zeros(0, np.int64)
    return np.concatenate([np.repeat(owed, dagger.focus - 1), np.repeat(loops, dagger.loop_weight - 1)])


def remove_unlisted_rounds(path: Path) -> None:
    """Delete round shards a killed run wrote but never listed in ``meta.json``."""
    listed = {s["name"] for s in read_meta(path)["shards"]}
    for d in (path / SHARDS).iterdir():
        if (d.name.startswith("dagger-") or d.name == TMP) and d.name not in listed:
            shutil.rmtree(d)


def closed_loop(
    policy_run, behavior: Behavior, arena: ArenaConfig, episodes: int, seed: int, sampled: bool = False
) -> dict[str, Any]:
    """The policy on its own (argmax) beside the behavior: agreement, retention rates, returns.

    ``sampled``: the same of the policy sampling its actions on the same episodes, as ``"sampled"``.
    """
    from opfor.retention import evaluate_retention
    from opfor.retention.check import load_source

    checks = {}
    for mode in ("argmax", "sampled") if sampled else ("argmax",):
        source = load_source(policy_run.path, stochastic=mode == "sampled", seed=seed)
        result = evaluate_retention(source, behavior, arena, episodes, seed)
        checks[mode] = {
            "agreement": result.agreement.overall,
            "rules": {r.name: r.rate for r in result.rules},
            "passed": {r.name: r.passed for r in result.rules},
            "returns": result.summary,
        }
    return {**checks["argmax"], **({"sampled": checks["sampled"]} if sampled else {})}


def kept_fit(fits: list[dict[str, Any]], keep: str) -> int:
    """The fit that becomes the run (``DaggerConfig.keep``) from the fits' closed-loop checks."""
    if keep == "last":
        return len(fits) - 1
    if keep == "best":
        return int(np.argmax([f["agreement"] for f in fits]))
    return max(range(len(fits)), key=lambda k: (lowest_sampled_rate(fits[k]), fits[k]["agreement"]))


def lowest_sampled_rate(check: dict[str, Any]) -> float:
    """The lowest retention rate of a fit's sampled check (rules that never triggered left out)."""
    rates = [r for r in check["sampled"]["rules"].values() if r is not None]
    return min(rates, default=1.0)


def round_line(fit: int, check: dict[str, Any], data: RoundData | None = None) -> str:
    """One printed line per fit: closed-loop agreement, retention and return."""
    rules = "  ".join(
        f"{name} {'n/a' if rate is None else f'{100 * rate:.1f}%'}" for name, rate in check["rules"].items()
    )
    line = (
        f"dagger fit {fit}: closed-loop agreement {100 * check['agreement']:.1f}%  {rules}  "
        f"return mean {check['returns']['mean']:.2f} min {check['returns']['min']:.1f}"
    )
    if "sampled" in check:
        line += f"  | sampled: {round_line(fit, check['sampled']).split(': ', 1)[1]}"
    if data is not None:
        line += f"  | round {fit + 1}: {len(data.columns['actions']):,} steps labelled"
        if data.branching:
            b = data.branching
            line += f" ({b['branched']:,} branched, {b['relabelled']:,} relabelled, {b['seconds']:.0f} s)"
    return line


def _state(out: Path) -> dict[str, Any]:
    path = out / WORK / STATE
    return json.loads(path.read_text()) if path.is_file() else {"fits": [], "rounds": []}


def dagger_clone(
    dataset: str | Path,
    out: str | Path,
    policy,
    config=None,
    dagger: DaggerConfig | None = None,
    *,
    arena: ArenaConfig | None = None,
    resume: bool = False,
    progress: bool = True,
    threads: int | None = None,
    log=print,
):
    """``opfor clone --dagger``: the first fit, then ``dagger.rounds`` rounds (module doc); the run."""
    from opfor.clone import CloneConfig, clone
    from opfor.policies import PolicyConfig, load_run
    from opfor.threads import use_torch_threads

    # The checks and rounds ask for one action at a time; a fit 0 copied in (or resumed) runs them
    # before any refit sets the threads, and with every core's threads they waited for each other
    # (320 decisions/s against 3,000 on one thread, at load 11).
    use_torch_threads(threads)
    dagger = dagger or DaggerConfig()
    checked = (
        ("actions", dagger.actions, ACTION_MODES),
        ("keep", dagger.keep, KEEP),
        ("labels", dagger.labels, LABELS),
        ("branch", dagger.branch, BRANCH),
    )
    for flag, value, allowed in checked:
        if value not in allowed:
            raise OpforError(
                f"--dagger-{flag} must be one of {', '.join(allowed)}, got '{value}'"
                f"{did_you_mean(value, allowed)}"
            )
    config = config or CloneConfig()
    out = Path(out)
    if (out / "run.json").exists():
        raise OpforError(f"{out}: already holds a finished run", hint="choose another --out, or delete it")
    if out.exists() and not resume and any(out.iterdir()):
        raise OpforError(f"{out}: is not empty", hint="add --resume to continue it, or choose another --out")
    ds = load_dataset(dataset)
    path = ds.path
    behavior = recorded_behavior(ds)
    if dagger.labels != "shadow" and not isinstance(behavior, StateMachine):
        raise OpforError(
            f"--dagger-labels {dagger.labels} needs a state machine (its states' memory); {path} was "
            f"recorded with a {behavior.kind}",
            hint="use --dagger-labels shadow",
        )
    cost_rules = dagger.cost_rule_names()
    known = [r.name for r in decision_rules(behavior)]
    for name in cost_rules:
        if name not in known:
            raise OpforError(
                f"--dagger-cost-rules: {path} has no per-decision rule '{name}'{did_you_mean(name, known)}",
                hint=f"its per-decision rules: {', '.join(known) or 'none'}",
            )
    if dagger.focus > 1 and dagger.labels == "shadow":
        raise OpforError(
            "--dagger-focus weights the steps owed labels ask for; shadow labels owe nothing",
            hint="add --dagger-labels owed (or resync)",
        )
    for flag, value in (
        ("--dagger-rule-cost", dagger.rule_cost),
        ("--dagger-rule-cost-ahead", dagger.rule_cost_ahead),
    ):
        if value and dagger.labels != "cost-to-go":
            raise OpforError(
                f"{flag} prices the branches of cost-to-go labels; --dagger-labels {dagger.labels} has none",
                hint="add --dagger-labels cost-to-go",
            )
    arena = arena or ds.arena
    policy_cfg = (PolicyConfig(kind=policy) if isinstance(policy, str) else policy).resolved()
    if dagger.labels == "cost-to-go" and policy_cfg.frames != 1:
        raise OpforError(
            f"--dagger-labels cost-to-go branches a policy of one observation; {policy_cfg.kind} "
            f"reads a window of {policy_cfg.frames}",
            hint="use --policy mlp, or --dagger-labels shadow",
        )
    work = out / WORK
    work.mkdir(parents=True, exist_ok=True)
    state = _state(out)
    if state.get("dataset") and Path(state["dataset"]).resolve() != path.resolve():
        raise OpforError(
            f"{out}: the unfinished DAgger clone used the dataset {state['dataset']}, not {path}"
        )
    state["dataset"] = str(path)
    remove_unlisted_rounds(path)
    started = time.perf_counter()
    prev = None
    for fit in range(dagger.rounds + 1):
        target = work / f"fit-{fit}"
        ds = load_dataset(path, verify=False)
        if (target / "run.json").exists():
            run = load_run(target)
        else:
            cfg = config
            if fit > 0:
                cfg = dataclasses.replace(config, epochs=dagger.epochs, lr=dagger.lr or config.lr)
            run = clone(
                path,
                target,
                policy_cfg,
                cfg,
                arena=arena,
                resume=(target / "checkpoint.pt").exists(),
                progress=progress,
                init=prev.policy if prev is not None else None,
                repeats=round_repeats(ds, dagger.weight, dagger.recording_weight) if fit > 0 else None,
                extra_rows=refit_extra_rows(ds, behavior, dagger) if fit > 0 else None,
                rule_mass=(rule_breaking(ds), dagger.rule_loss) if fit > 0 and dagger.rule_loss else None,
                void=reload_voided(ds, prev) if fit > 0 and dagger.as_shipped else None,
                threads=threads,
            )
        if len(state["fits"]) <= fit:
            check = closed_loop(
                run, behavior, arena, dagger.eval_episodes, dagger.eval_seed, sampled=dagger.keep == "rules"
            )
            state["fits"].append({"fit": fit, "run": str(target), "dataset_sha256": ds.sha256, **check})
            write_json_atomic(work / STATE, state)
        check = state["fits"][fit]
        data = None
        if fit < dagger.rounds and len(state["rounds"]) <= fit:
            r = len(read_meta(path).get("dagger", {}).get("rounds", [])) + 1
            beta = dagger.beta ** (fit + 1)
            data = collect_round(run, behavior, arena, dagger, dagger.seed + r, beta, ds.num_episodes)
            info = add_round(
                path,
                data,
                {
                    "round": r,
                    "run": str(out),
                    "fit": fit,
                    "policy": policy_cfg.kind,
                    "beta": beta,
                    "seed": dagger.seed + r,
                    "actions": dagger.actions,
                    "labels": dagger.labels,
                    "as_shipped": dagger.as_shipped,
                    "agreement_in_round": data.agreement,
                    **(
                        {
                            "branching": {
                                **data.branching,
                                "horizon": dagger.horizon,
                                "branch": dagger.branch,
                                "rule_cost": dagger.rule_cost,
                                "rule_cost_ahead": dagger.rule_cost_ahead,
                                "cost_rules": list(cost_rules),
                            }
                        }
                        if data.branching
                        else {}
                    ),
                    "returns": return_stats(data.returns),
                    "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                },
                max(1, ds.meta["recording"]["shard_episodes"]),
            )
            state["rounds"].append(info)
            write_json_atomic(work / STATE, state)
        log(round_line(fit, check, data))
        prev = run
    if dagger.keep == "rules" and any("sampled" not in f for f in state["fits"]):
        raise OpforError(
            f"{out}: fits checked before --dagger-keep rules have no sampled check",
            hint="resume with the --dagger-keep the run was started with",
        )
    kept = kept_fit(state["fits"], dagger.keep)
    run = load_run(work / f"fit-{kept}")
    if kept != dagger.rounds:
        chosen = state["fits"][kept]
        if dagger.keep == "rules":
            why = f"the highest lowest sampled retention rate ({100 * lowest_sampled_rate(chosen):.1f}%)"
        else:
            why = f"the highest closed-loop agreement ({100 * chosen['agreement']:.1f}%)"
        log(f"dagger: kept fit {kept}, {why}")
    metrics = {**run.metrics, "dagger": {"config": dagger.to_dict(), "kept_fit": kept, **state}}
    metrics["dagger"]["seconds"] = time.perf_counter() - started
    # run.json last: a run dir with run.json is a finished run.
    for name in sorted(p.name for p in run.path.iterdir() if p.is_file()):
        if name not in ("run.json", "metrics.json", "checkpoint.pt"):
            shutil.copy2(run.path / name, out / name)
    write_json_atomic(out / "metrics.json", metrics)
    record = json.loads((run.path / "run.json").read_text())
    # The run's dataset is the aggregate, every round included (what refinement's BC reads); an
    # earlier fit was trained on fewer rounds of it, and says which.
    record["dataset"] |= {
        "sha256": load_dataset(path, verify=False).sha256,
        "trained_on_sha256": record["dataset"]["sha256"],
        "dagger_fit": kept,
    }
    write_json_atomic(out / "run.json", record)
    return load_run(out)
