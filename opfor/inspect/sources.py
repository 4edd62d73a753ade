"""What ``opfor inspect`` can watch: an authored behavior, a policy run, or a recorded dataset replayed.

Every source hands the inspection loop an :class:`opfor.evaluate.Agent` per episode, plus what
the logger shows beside the action: the behavior's label (state name or tree path) and a neural
policy's action distribution. A dataset is replayed, not trusted: its episode is re-simulated from
its seed with the recorded actions, and every observation, reward and event must equal the stored
one (the env is deterministic, bit for bit), so what the viewer shows is what was recorded.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path

import numpy as np

from opfor.arena import ACTIONS, EVENT_NAMES, VOCABULARY, ArenaConfig, episode_seed
from opfor.behavior import Behavior, load_behavior
from opfor.behavior.explain import Explainer
from opfor.errors import Diagnostic, Location, OpforError
from opfor.evaluate import Agent, BehaviorAgent


class Source(ABC):
    """One thing to watch. ``arena`` is the arena it is bound to (a run's, a dataset's) or None."""

    kind: str
    name: str
    path: Path
    arena: ArenaConfig | None = None
    labels: tuple[str, ...] = ()
    has_action_probs = False
    explains = False  # an authored behavior says why it decided, and what it saw

    @abstractmethod
    def agent_for(self, episode: int) -> Agent:
        """The agent that plays episode ``episode`` (the same one for every episode, except replays)."""

    def label(self) -> str | None:
        """The label after the last decision (state name or tree path), or None."""
        return None

    def action_probs(self) -> np.ndarray | None:
        """The action distribution of the last decision, or None."""
        return None

    def why(self) -> tuple[str, bool] | None:
        """Why the last decision was made, in one line, and whether it changed state; or None."""
        return None

    def percepts(self) -> list[float] | None:
        """The percept values the last decision was made from (``VOCABULARY.percepts`` order), or None."""
        return None

    def recorded_seed(self) -> int | None:
        """The seed a recording was made with (episode k was reset with ``episode_seed(seed, k)``)."""
        return None

    def check_step(self, reward: float, events: int) -> None:
        """Called after each decision with its reward and ``last_events`` (replays check them)."""
        return None

    def end_episode(self, steps: int, final_obs: np.ndarray) -> None:
        """Called after each episode with its length and last observation (replays check them)."""
        return None


class BehaviorSource(Source):
    """An authored behavior file (state machine or behavior tree), explaining each decision."""

    kind = "behavior"
    explains = True

    def __init__(self, behavior: Behavior, path: Path):
        self.explainer = Explainer(behavior)
        self.behavior = self.explainer.behavior
        self.path = path
        self.name = behavior.name
        self.labels = tuple(behavior.labels)
        self._agent = BehaviorAgent(self.explainer)  # an Explainer acts as its behavior does

    def agent_for(self, episode: int) -> Agent:
        """The behavior, reset by the loop at every episode."""
        return self._agent

    def label(self) -> str | None:
        """The behavior's current state or tree path."""
        return self.behavior.label

    def why(self) -> tuple[str, bool] | None:
        """The last decision's fired transition or tree path, the conditions and what they read."""
        d = self.explainer.last
        if d is None:
            return None
        return d.why(ACTIONS), d.fired is not None or d.label != d.before

    def percepts(self) -> list[float] | None:
        """What the last decision saw."""
        d = self.explainer.last
        return None if d is None else [d.values[name] for name in VOCABULARY.percepts]


class PolicySource(Source):
    """A policy run dir (cloned or refined), acting through :class:`opfor.policies.PolicyAgent`."""

    kind = "policy"
    has_action_probs = True

    def __init__(self, path: Path, deterministic: bool = True, seed: int = 0):
        from opfor.policies import PolicyAgent, load_run
        from opfor.threads import use_torch_threads

        # Inspection asks for one action at a time; more intra-op threads only contend for it
        # (docs/performance.md, Retention: 9 ms per decision with 2 threads, 0.55 ms with 1).
        use_torch_threads()

        run = load_run(path)
        self.path = path
        self.arena = run.arena
        self.obs_dim = int(run.policy.observation_space.shape[1])
        kind = run.policy_config.kind
        self.name = f"{path.name} ({kind})"
        self._agent = PolicyAgent(run, deterministic=deterministic, seed=seed)

    def agent_for(self, episode: int) -> Agent:
        """The policy agent; its reset clears the observation history."""
        return self._agent

    def action_probs(self) -> np.ndarray | None:
        """The distribution the policy chose from."""
        return self._agent.last_action_probs


class ReplayAgent:
    """Plays a recorded episode's actions, checking that each observation is the recorded one."""

    def __init__(self, columns: dict[str, np.ndarray], where: Location, episode: int):
        self.obs = columns["obs"]
        self.actions = columns["actions"]
        self.labels = columns["label"]
        self.where = where
        self.episode = episode
        self.t = 0

    def reset(self) -> None:
        """Back to the episode's first step."""
        self.t = 0

    def act(self, obs: np.ndarray, percepts: list[float]) -> int:
        """The recorded action of this step, once the observation is checked against the record."""
        t = self.t
        if t >= len(self.actions):
            self.fail(f"the re-simulation continues past the recorded {len(self.actions)} steps")
        stored = self.obs[t]
        if not np.array_equal(obs, stored):
            i = int(np.flatnonzero(obs != stored)[0])
            self.fail(
                f"step {t}: the re-simulated observation differs from the recorded one "
                f"(first at index {i}: {obs[i]!r} vs {stored[i]!r})"
            )
        self.t = t + 1
        return int(self.actions[t])

    def fail(self, message: str) -> None:
        """Stop the replay: the recording does not match its arena and seed."""
        raise OpforError(
            Diagnostic(self.where, f"episode {self.episode}: {message}"),
            hint="the dataset was recorded by another arena or opfor version, or changed after recording",
        )


class DatasetSource(Source):
    """A recorded dataset dir; each episode is re-simulated from its seed with the recorded actions."""

    kind = "dataset"

    def __init__(self, path: Path):
        from opfor.data import load_dataset

        self.dataset = load_dataset(path)
        self.path = path
        self.arena = self.dataset.arena
        self.labels = tuple(self.dataset.label_names)
        behavior = (self.dataset.meta.get("behavior") or {}).get("name") or path.name
        self.name = f"{path.name} (recorded {behavior})"
        if tuple(self.dataset.action_names) != ACTIONS:
            raise OpforError(
                Diagnostic(
                    Location(str(path)),
                    f"the dataset's actions {self.dataset.action_names} are not {ACTIONS}",
                )
            )
        self._replay: ReplayAgent | None = None
        self._columns: dict[str, np.ndarray] = {}

    @property
    def num_episodes(self) -> int:
        """Episodes in the recording."""
        return self.dataset.num_episodes

    def recorded_seed(self) -> int | None:
        """The recording's seed."""
        return int(self.dataset.meta["recording"]["seed"])

    def agent_for(self, episode: int) -> Agent:
        """A replay of recorded episode ``episode``."""
        self._columns = self.dataset.episode(episode)
        self._replay = ReplayAgent(self._columns, Location(str(self.path)), episode)
        return self._replay

    def label(self) -> str | None:
        """The recorded label of the step just replayed."""
        r = self._replay
        if r is None or r.t == 0 or not self.labels:
            return None
        return self.labels[int(r.labels[r.t - 1])]

    def check_step(self, reward: float, events: int) -> None:
        """The step just replayed must give the recorded reward and events."""
        r, t = self._replay, self._replay.t - 1
        stored_reward = float(self._columns["rewards"][t])
        if np.float32(reward) != np.float32(stored_reward):
            r.fail(f"step {t}: re-simulated reward {reward} differs from the recorded {stored_reward}")
        stored = int(self._columns["events"][t])
        if events != stored:
            names = [n for bit, n in EVENT_NAMES.items() if (events ^ stored) & bit]
            r.fail(f"step {t}: re-simulated events differ from the recorded ones ({', '.join(names)})")

    def end_episode(self, steps: int, final_obs: np.ndarray) -> None:
        """The re-simulated episode must end where the recorded one did, on the recorded observation."""
        r = self._replay
        if steps != len(r.actions):
            r.fail(f"the re-simulation ended after {steps} steps, the recording after {len(r.actions)}")
        if not np.array_equal(final_obs, self._columns["final_obs"]):
            r.fail("the re-simulated final observation differs from the recorded one")


def load_source(
    path: str | Path,
    *,
    deterministic: bool = True,
    seed: int = 0,
    warnings: list[Diagnostic] | None = None,
) -> Source:
    """A behavior file, a policy run dir (``run.json``) or a dataset dir (``meta.json``).

    A behavior's warnings are appended to ``warnings``; ``deterministic`` and ``seed`` are a
    policy's (most probable action, or sampled with that seed).
    """
    p = Path(path)
    if not p.exists():
        raise OpforError(Diagnostic(Location(str(p)), "no such file or directory"))
    if p.is_file():
        return BehaviorSource(load_behavior(p, VOCABULARY, warnings), p)
    if (p / "run.json").is_file():
        return PolicySource(p, deterministic=deterministic, seed=seed)
    if (p / "meta.json").is_file():
        return DatasetSource(p)
    raise OpforError(
        Diagnostic(
            Location(str(p)),
            "not a behavior file, a policy run (no run.json) or a recorded dataset (no meta.json)",
        )
    )


def episode_plan(
    sources: list[Source], episodes: int, seed: int | None, first: int | None
) -> list[tuple[int, int]]:
    """The (episode index, reset seed) pairs every source plays, the same for all of them.

    A recorded dataset fixes the seed (its recording's); ``first`` picks its first episode.
    Without one, episode ``k`` of ``seed`` is reset with ``episode_seed(seed, k)`` as everywhere.
    """
    if episodes < 1:
        raise OpforError(f"--episodes must be at least 1, got {episodes}")
    recorded = [(s, s.recorded_seed()) for s in sources if s.recorded_seed() is not None]
    if not recorded:
        if first is not None:
            raise OpforError("--episode picks an episode of a recorded dataset; no source is a dataset")
        s = 0 if seed is None else seed
        return [(k, episode_seed(s, k)) for k in range(episodes)]
    (ds, ds_seed), *others = recorded
    for other, other_seed in others:
        if other_seed != ds_seed:
            raise OpforError(
                f"{ds.path} was recorded with seed {ds_seed} and {other.path} with seed {other_seed}: "
                "their episodes do not start alike"
            )
    if seed is not None and seed != ds_seed:
        raise OpforError(
            f"--seed {seed}: {ds.path} was recorded with seed {ds_seed}, and its episodes replay only on it"
        )
    start = 0 if first is None else first
    for s in sources:
        if isinstance(s, DatasetSource) and not 0 <= start <= start + episodes <= s.num_episodes:
            raise OpforError(
                Diagnostic(
                    Location(str(s.path)),
                    f"--episode {start} --episodes {episodes}: "
                    f"the dataset holds episodes 0 to {s.num_episodes - 1}",
                )
            )
    return [(k, episode_seed(ds_seed, k)) for k in range(start, start + episodes)]


def common_arena(sources: list[Source], arena: ArenaConfig | None, arena_path: str | None) -> ArenaConfig:
    """The one arena every source plays in: ``--arena``, else the one the sources are bound to."""
    for s in sources:
        if s.kind == "dataset" and arena is not None and arena != s.arena:
            raise OpforError(
                f"--arena {arena_path}: {s.path} is replayed in the arena it was recorded in; drop --arena"
            )
    bound = [s for s in sources if s.arena is not None]
    chosen = arena or (bound[0].arena if bound else ArenaConfig())
    for s in bound:
        if s.arena != chosen and (arena is None or s.kind == "dataset"):
            from opfor.policies import arena_differences

            diff = "; ".join(arena_differences(bound[0].arena, s.arena)[:4])
            raise OpforError(
                f"{bound[0].path} and {s.path} were made for different arenas ({diff})",
                hint="pass --arena to play both in one arena (a dataset replays only in its own)",
            )
        if isinstance(s, PolicySource):
            from opfor.policies import check_spaces

            check_spaces(chosen, s.obs_dim, len(ACTIONS), "the policy", str(s.path))
    return chosen
