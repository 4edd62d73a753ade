"""The two experiment files, a sweep (``kind: sweep``), a comparison (``kind: compare``): located errors.

A sweep tunes one method::

    kind: sweep
    behavior: behaviors/killbox_fsm.yaml   # the authored behavior (recorded, cloned, checked)
    arena: arenas/killbox.yaml             # optional; the built-in kill-box otherwise
    method: {name: Transformer+BC, kind: bc+ppo}
    settings: {record: ..., policy: ..., clone: ..., refine: ...}   # fixed settings
    space: {policy.frames: {low: 1, high: 20}, ...}                # what TPE searches
    validation: {episodes: 20, seed: 2000}  # the objective: mean return on these episodes
    objective: [reload-on-forward>=0.95]    # optional retention constraints (constrained TPE)
    trials: 50

A comparison runs several methods N times each (training seeds), and tests every run::

    kind: compare
    behavior: behaviors/killbox_fsm.yaml
    runs: 5                                 # seeds 0..4 unless 'seeds' lists them
    settings: {...}                         # shared by every method, under each method's own
    test: {episodes: 50, seed: 0, modes: [argmax, sampled]}
    methods:
      - {name: FSM, kind: behavior}
      - {name: MLP, kind: ppo, settings: {policy: {kind: mlp}}}
      - {name: Transformer+BC, kind: bc+ppo, settings_file: sweeps/gpt2/report/best.yaml}

Method kinds: ``behavior`` (the authored behavior itself), ``ppo`` (PPO from scratch, the paper's
MLP row), ``bc`` (the clone alone), ``bc+ppo`` (clone, then refine: MLP+BC, MLP+BC+FS,
Transformer+BC and every gated/retained variant ``opfor refine`` offers). Paths are relative
to the directory the command runs in.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from opfor.arena import ArenaConfig
from opfor.errors import Diagnostic, Diagnostics, Location, OpforError, did_you_mean
from opfor.experiments.settings import (
    Settings,
    build_settings,
    load_arena_node,
    load_settings_file,
    merge_trees,
)
from opfor.experiments.space import Param, parse_space
from opfor.yamlio import YMap, YSeq, load_yaml_file

# method kind -> the settings sections it uses
METHOD_KINDS: dict[str, tuple[str, ...]] = {
    "behavior": ("arena",),
    "ppo": ("arena", "policy", "refine"),
    "bc": ("arena", "record", "policy", "clone"),
    "bc+ppo": ("arena", "record", "policy", "clone", "refine"),
}
MODES = ("argmax", "sampled")
_METHOD_KEYS = ("name", "kind", "settings", "settings_file")


@dataclass(frozen=True)
class EvalSpec:
    """Which episodes score a policy: ``episodes`` episodes of ``seed``, in each of ``modes``."""

    episodes: int
    seed: int
    modes: tuple[str, ...] = ("argmax",)


@dataclass
class Method:
    """One method: a name for the tables, its kind and its settings tree (shared ones merged in)."""

    name: str
    kind: str
    tree: YMap
    location: Location | None = None

    @property
    def stages(self) -> tuple[str, ...]:
        """The settings sections this method uses."""
        return METHOD_KINDS[self.kind]

    @property
    def slug(self) -> str:
        """A directory name for the method."""
        keep = "".join(c.lower() if c.isalnum() else "-" for c in self.name)
        return "-".join(p for p in keep.replace("+", "-").split("-") if p) or "method"


@dataclass
class Experiment:
    """What both kinds of experiment file share: the behavior, the arena, the file itself."""

    path: Path
    behavior: Path
    arena_path: Path | None
    arena_node: YMap | None
    base_arena: ArenaConfig

    def settings(
        self, method: Method, params: dict[str, Any] | None = None, seed: int | None = None
    ) -> Settings:
        """The method's settings with a trial's ``params`` (dotted keys) and a run ``seed`` applied."""
        from opfor.experiments.settings import set_dotted

        tree: Any = method.tree
        for key, value in (params or {}).items():
            tree = set_dotted(tree, key, value)
        if seed is not None:
            for key in ("clone.seed", "refine.seed"):
                if key.split(".")[0] in method.stages:
                    tree = set_dotted(tree, key, seed)
        source = f"{self.path} (method {method.name})"
        return build_settings(tree, self.arena_node, source)


@dataclass
class SweepConfig(Experiment):
    """A ``kind: sweep`` file."""

    method: Method = None  # type: ignore[assignment]
    space: list[Param] = field(default_factory=list)
    validation: EvalSpec = EvalSpec(20, 2000)
    constraints: list[tuple[str, float]] = field(default_factory=list)
    trials: int = 50
    sampler_seed: int = 0
    startup_trials: int = 10
    start_from: list[dict[str, Any]] = field(default_factory=list)

    @property
    def name(self) -> str:
        """The default study name: the file's stem."""
        return self.path.stem


@dataclass
class CompareConfig(Experiment):
    """A ``kind: compare`` file."""

    methods: list[Method] = field(default_factory=list)
    seeds: list[int] = field(default_factory=list)
    test: EvalSpec = EvalSpec(50, 0, MODES)


_COMMON = ("kind", "behavior", "arena")
_SWEEP = (
    *_COMMON,
    "method",
    "settings",
    "space",
    "validation",
    "objective",
    "trials",
    "sampler",
    "start_from",
)
_COMPARE = (*_COMMON, "settings", "methods", "runs", "seeds", "test")


def load_experiment(path: str | Path, expect: str | None = None) -> SweepConfig | CompareConfig:
    """Read a sweep or compare file; every problem is reported at its line and column, all at once."""
    path = Path(path)
    node = load_yaml_file(path, "experiment file")
    diags = Diagnostics()
    kind = node.get("kind")
    if kind not in ("sweep", "compare"):
        diags.error(
            node.value_loc("kind") if "kind" in node else node.location,
            f"an experiment file says 'kind: sweep' or 'kind: compare', got {kind!r}",
        )
        diags.raise_if_errors()
    if expect is not None and kind != expect:
        raise OpforError(
            Diagnostic(
                node.value_loc("kind"), f"this is a '{kind}' file; 'opfor {expect}' needs a '{expect}' file"
            )
        )
    allowed = _SWEEP if kind == "sweep" else _COMPARE
    for key in node:
        if key not in allowed:
            diags.error(
                node.key_loc(key),
                f"unknown key '{key}'{did_you_mean(str(key), allowed)}; "
                f"a {kind} file has {', '.join(allowed)}",
            )
    behavior = _path(node, "behavior", diags, required=True)
    arena_path = _path(node, "arena", diags, required=False)
    from opfor.arena import VOCABULARY
    from opfor.behavior import load_behavior

    arena_node, base = None, ArenaConfig()
    try:
        if behavior is not None:
            load_behavior(behavior, VOCABULARY)  # its own located errors
        arena_node = load_arena_node(arena_path)
        base = build_settings({}, arena_node, str(arena_path or path)).arena
    except OpforError as exc:
        diags.extend(exc.diagnostics)
    common = {
        "path": path,
        "behavior": behavior,
        "arena_path": arena_path,
        "arena_node": arena_node,
        "base_arena": base,
    }
    shared = _mapping(node, "settings", diags)
    config = (_sweep if kind == "sweep" else _compare)(node, shared, diags, common)
    diags.raise_if_errors()
    _check_settings(config)
    return config


def _path(node: YMap, key: str, diags: Diagnostics, required: bool) -> Path | None:
    if key not in node:
        if required:
            diags.error(node.location, f"'{key}' is missing: name the {key} file")
        return None
    value = node[key]
    if not isinstance(value, str):
        diags.error(node.value_loc(key), f"'{key}' must be a file path, got {value!r}")
        return None
    p = Path(value)
    if not p.is_file():
        diags.error(
            node.value_loc(key), f"{key} file '{value}' not found (paths are relative to where you run)"
        )
        return None
    return p


def _mapping(node: YMap, key: str, diags: Diagnostics) -> YMap:
    value = node.get(key)
    if value is None:
        return _as_ymap({}, node.location)
    if not isinstance(value, YMap):
        diags.error(node.value_loc(key), f"'{key}' must be a mapping")
        return _as_ymap({}, node.location)
    return value


def _int(node: YMap, key: str, default: int, diags: Diagnostics, low: int = 0) -> int:
    value = node.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int):
        diags.error(node.value_loc(key), f"'{key}' must be an integer, got {value!r}")
        return default
    if value < low:
        diags.error(node.value_loc(key), f"'{key}' must be at least {low}, got {value}")
        return default
    return value


def _method(
    node: Any, loc: Location, shared: YMap, diags: Diagnostics, default_name: str | None = None
) -> Method | None:
    if isinstance(node, str):
        node = _as_ymap({"kind": node}, loc)
    if not isinstance(node, YMap):
        diags.error(loc, "a method is a mapping: {name: ..., kind: behavior|ppo|bc|bc+ppo, settings: {...}}")
        return None
    for key in node:
        if key not in _METHOD_KEYS:
            diags.error(
                node.key_loc(key),
                f"unknown method key '{key}'{did_you_mean(str(key), _METHOD_KEYS)}",
            )
    kind = node.get("kind")
    if kind not in METHOD_KINDS:
        diags.error(
            node.value_loc("kind") if "kind" in node else node.location,
            f"method kind {kind!r}{did_you_mean(str(kind), METHOD_KINDS)}; "
            f"kinds are {', '.join(METHOD_KINDS)}",
        )
        return None
    name = node.get("name", default_name or kind)
    if not isinstance(name, str) or not name.strip():
        diags.error(node.value_loc("name"), f"a method's 'name' must be text, got {name!r}")
        return None
    tree = shared
    if "settings_file" in node:
        value = node["settings_file"]
        if not isinstance(value, str) or not Path(value).is_file():
            diags.error(node.value_loc("settings_file"), f"settings file {value!r} not found")
        else:
            tree = merge_trees(tree, load_settings_file(value))
    own = node.get("settings")
    if own is not None:
        if not isinstance(own, YMap):
            diags.error(node.value_loc("settings"), "a method's 'settings' must be a mapping")
        else:
            tree = merge_trees(tree, own)
    stages = METHOD_KINDS[kind]
    if kind != "behavior":
        for section in tree:
            if section not in stages and section in ("record", "clone", "refine") and section in (own or {}):
                diags.error(
                    own.key_loc(section),
                    f"method '{name}' ({kind}) has no {section} stage; its stages are {', '.join(stages)}",
                )
    return Method(name, kind, tree, node.location)


def _as_ymap(d: dict, loc: Location) -> YMap:
    """A YAML tree for a value written in shorthand, every location at ``loc``."""
    m = YMap(d)
    m.location = loc
    m.key_locations = {k: loc for k in d}
    m.value_locations = {k: loc for k in d}
    m.value_quoted = {}
    return m


def _eval_spec(node: YMap, key: str, default: EvalSpec, diags: Diagnostics) -> EvalSpec:
    spec = node.get(key)
    if spec is None:
        return default
    if not isinstance(spec, YMap):
        diags.error(node.value_loc(key), f"'{key}' must be a mapping {{episodes: N, seed: S, modes: [...]}}")
        return default
    for k in spec:
        if k not in ("episodes", "seed", "modes"):
            diags.error(spec.key_loc(k), f"unknown key '{key}.{k}'; '{key}' has episodes, seed, modes")
    episodes = _int(spec, "episodes", default.episodes, diags, low=1)
    seed = _int(spec, "seed", default.seed, diags, low=0)
    modes = spec.get("modes", list(default.modes))
    if not isinstance(modes, list) or not modes or any(m not in MODES for m in modes):
        diags.error(
            spec.value_loc("modes"), f"'{key}.modes' must list some of {', '.join(MODES)}, got {modes!r}"
        )
        modes = list(default.modes)
    return EvalSpec(episodes, seed, tuple(dict.fromkeys(modes)))


def _sweep(node: YMap, shared: YMap, diags: Diagnostics, common: dict[str, Any]) -> SweepConfig:
    from opfor.retention import parse_retain

    method = None
    if "method" not in node:
        diags.error(node.location, "'method' is missing: {name: ..., kind: ppo|bc|bc+ppo}")
    else:
        method = _method(node["method"], node.value_loc("method"), shared, diags)
        if method is not None and method.kind == "behavior":
            diags.error(
                node.value_loc("method"), "a behavior has nothing to tune: sweep a ppo, bc or bc+ppo method"
            )
            method = None
    space = parse_space(
        node.get("space"), diags, method.stages if method else (), method.name if method else ""
    )
    if "space" in node and not space and not diags.errors:
        diags.error(node.value_loc("space"), "'space' names no parameter")
    validation = _eval_spec(node, "validation", EvalSpec(20, 2000), diags)
    if len(validation.modes) != 1:
        diags.error(
            node.value_loc("validation"), "'validation.modes' names the one mode the objective is scored in"
        )
    constraints = []
    objective = node.get("objective", [])
    if not isinstance(objective, list):
        diags.error(
            node.value_loc("objective"),
            "'objective' lists retention constraints, e.g. [reload-on-forward>=0.95]",
        )
        objective = []
    for i, text in enumerate(objective):
        where = objective.item_loc(i) if isinstance(objective, YSeq) else node.value_loc("objective")
        try:
            constraints.append(parse_retain(str(text)))
        except OpforError as exc:
            diags.error(where, exc.diagnostics[0].message)
    sampler = node.get("sampler") or {}
    if not isinstance(sampler, YMap):
        diags.error(node.value_loc("sampler"), "'sampler' must be a mapping {seed: S, startup_trials: N}")
        sampler = _as_ymap({}, node.location)
    for k in sampler:
        if k not in ("seed", "startup_trials"):
            diags.error(sampler.key_loc(k), f"unknown key 'sampler.{k}'; 'sampler' has seed, startup_trials")
    start_from = node.get("start_from", [])
    points: list[dict[str, Any]] = []
    keys = {p.key for p in space}
    if not isinstance(start_from, list):
        diags.error(node.value_loc("start_from"), "'start_from' lists points of the space to try first")
        start_from = []
    for i, point in enumerate(start_from):
        if not isinstance(point, dict):
            diags.error(start_from.item_loc(i), "a 'start_from' point maps parameters to values")
            continue
        for k in point:
            if k not in keys:
                diags.error(
                    point.key_loc(k),
                    f"'start_from': '{k}' is not a parameter of the space{did_you_mean(str(k), keys)}",
                )
        points.append(dict(point))
    return SweepConfig(
        **common,
        method=method,  # type: ignore[arg-type]
        space=space,
        validation=validation,
        constraints=constraints,
        trials=_int(node, "trials", 50, diags, low=1),
        sampler_seed=_int(sampler, "seed", 0, diags),
        startup_trials=_int(sampler, "startup_trials", 10, diags, low=0),
        start_from=points,
    )


def _compare(node: YMap, shared: YMap, diags: Diagnostics, common: dict[str, Any]) -> CompareConfig:
    methods: list[Method] = []
    raw = node.get("methods")
    if not isinstance(raw, YSeq) or not raw:
        diags.error(
            node.value_loc("methods") if "methods" in node else node.location,
            "'methods' must list the methods to compare",
        )
        raw = YSeq()
        raw.item_locations, raw.item_quoted, raw.location = [], [], node.location
    for i, item in enumerate(raw):
        m = _method(item, raw.item_loc(i), shared, diags)
        if m is None:
            continue
        if any(o.name == m.name for o in methods):
            diags.error(raw.item_loc(i), f"two methods are named '{m.name}'; give each a name")
        methods.append(m)
    runs = _int(node, "runs", 5, diags, low=1)
    seeds = node.get("seeds")
    if seeds is None:
        seeds = list(range(runs))
    elif (
        not isinstance(seeds, list)
        or not seeds
        or any(isinstance(s, bool) or not isinstance(s, int) for s in seeds)
    ):
        diags.error(node.value_loc("seeds"), f"'seeds' must list integer training seeds, got {seeds!r}")
        seeds = list(range(runs))
    elif "runs" in node and len(seeds) != runs:
        diags.error(node.value_loc("seeds"), f"'seeds' lists {len(seeds)} seeds but 'runs' is {runs}")
    elif len(set(seeds)) != len(seeds):
        diags.error(node.value_loc("seeds"), "'seeds' lists a seed twice")
    test = _eval_spec(node, "test", EvalSpec(50, 0, MODES), diags)
    return CompareConfig(**common, methods=methods, seeds=list(seeds), test=test)


def _check_settings(config: SweepConfig | CompareConfig) -> None:
    """Build every method's settings once, so that a bad value is reported before anything runs."""
    methods = [config.method] if isinstance(config, SweepConfig) else config.methods
    for m in methods:
        s = config.settings(m)  # the user's own tree: errors point into their file
        if isinstance(config, SweepConfig) and "refine" in m.stages:
            _check_seeds(config, s, m)


def _check_seeds(config: SweepConfig, s: Settings, m: Method) -> None:
    # The objective must never be scored on the seeds a refinement reports as its test.
    if config.validation.seed == s.refine.eval.final_seed:
        raise OpforError(
            f"{config.path}: validation.seed {config.validation.seed} is the seed of refine's final test "
            "(refine.eval.final_seed); a sweep must never be tuned on test episodes",
            hint="keep the default validation seed 2000, or move refine.eval.final_seed",
        )
