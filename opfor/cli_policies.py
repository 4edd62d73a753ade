"""Commands over neural policies: ``opfor clone``, ``opfor eval`` and ``opfor export``.

Option defaults and help come from the dataclass fields (:class:`~opfor.clone.CloneConfig`,
:class:`~opfor.policies.PolicyConfig`), the one place defaults live.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import typing
from pathlib import Path

from opfor.cli_authoring import (
    add_arena_option,
    arena_from_args,
    check_at_least,
    check_episodes,
    check_out_dir,
    check_seed,
    load_checked_behavior,
    print_results,
    rollout_behavior,
)
from opfor.errors import Diagnostic, Location, OpforError
from opfor.evaluate import Agent, EpisodeResult, rollout
from opfor.typedconfig import out_of_bounds

# PolicyConfig fields that are not size options of the command line (named otherwise there).
_POLICY_SPECIAL = ("kind", "frames")


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register clone, eval and export."""
    from opfor.clone import CloneConfig
    from opfor.policies import DEFAULT_FRAMES, KINDS, PolicyConfig

    p = sub.add_parser("clone", help="behavior-clone a recorded dataset into an mlp, mlp-fs or gpt2 policy")
    p.add_argument("dataset", metavar="DATASET", help="a dataset dir made by 'opfor record'")
    p.add_argument("--policy", choices=KINDS, default=None, help="policy kind (default mlp)")
    p.add_argument("--out", required=True, metavar="RUN", help="run directory to write")
    p.add_argument(
        "--config",
        metavar="FILE",
        help="settings file whose policy and clone sections are used (e.g. a sweep report's best.yaml); "
        "options override it",
    )
    defaults = ", ".join(f"{k} {v}" for k, v in DEFAULT_FRAMES.items())
    p.add_argument("--frames", type=int, default=None, help=f"window length / context (default: {defaults})")
    _add_fields(p, CloneConfig, "training")
    _add_fields(p, PolicyConfig, "policy size", skip=_POLICY_SPECIAL)
    add_arena_option(p)
    _add_dagger_options(p)
    p.add_argument("--resume", action="store_true", help="continue an interrupted clone into the same --out")
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch CPU threads (default 1, the fast choice when other jobs share the cores; 0: every core)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print metrics.json's summary as JSON at the end")
    p.set_defaults(func=cmd_clone)

    p = sub.add_parser(
        "eval", help="score a run's policy (or a behavior file) in the arena, episode by episode"
    )
    p.add_argument("source", metavar="RUN|BEHAVIOR", help="a run dir, or a behavior YAML file")
    add_arena_option(p)
    p.add_argument("--episodes", type=int, default=10, help="episodes to run (default 10)")
    p.add_argument("--seed", type=int, default=0, help="seed; episode k uses episode_seed(seed, k)")
    p.add_argument(
        "--stochastic", action="store_true", help="sample the policy's actions instead of the argmax"
    )
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("export", help="write a run's acting policy (history included) as ONNX")
    p.add_argument("run", metavar="RUN")
    p.add_argument("--onnx", required=True, metavar="FILE", help="the .onnx file to write")
    p.add_argument(
        "--check-steps",
        type=int,
        default=300,
        help="decisions of a rollout on which onnxruntime must choose torch's actions (0: skip; default 300)",
    )
    p.add_argument(
        "--shield",
        action="append",
        metavar="RULE",
        help="put a shield of this per-decision rule, and the behavior, into the graph (repeatable)",
    )
    p.add_argument(
        "--behavior",
        metavar="FILE",
        help="the shield's behavior (default: the one the run's data was recorded with)",
    )
    p.set_defaults(func=cmd_export)


def _add_fields(parser: argparse.ArgumentParser, cls: type, title: str, skip: tuple[str, ...] = ()) -> None:
    group = parser.add_argument_group(title)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        # None: not given, so a --config file's value (or the field's default) stands.
        group.add_argument(
            "--" + f.name.replace("_", "-"),
            dest=f.name,
            type=hints[f.name],
            default=None,
            metavar=f.name.upper(),
            help=f"{f.metadata['doc']} (default {f.default})",
        )


def _add_dagger_options(parser: argparse.ArgumentParser) -> None:
    """``--dagger ROUNDS`` and ``--dagger-*`` for the other DaggerConfig fields (opfor.dagger)."""
    from opfor.dagger import ACTION_MODES, KEEP, LABELS, DaggerConfig

    group = parser.add_argument_group("DAgger (label the policy's own trajectories with the behavior)")
    hints = typing.get_type_hints(DaggerConfig)
    for f in dataclasses.fields(DaggerConfig):
        flag = "--dagger" if f.name == "rounds" else "--dagger-" + f.name.replace("_", "-")
        doc = f"{f.metadata['doc']} (default {f.default})"
        choices = {"actions": ACTION_MODES, "keep": KEEP, "labels": LABELS}.get(f.name)
        if choices:
            group.add_argument(flag, dest=f"dagger_{f.name}", default=f.default, choices=choices, help=doc)
        elif hints[f.name] is bool:
            group.add_argument(flag, dest=f"dagger_{f.name}", action="store_true", help=f.metadata["doc"])
        else:
            group.add_argument(
                flag, dest=f"dagger_{f.name}", type=hints[f.name], default=f.default, metavar="N", help=doc
            )


def _dagger_config(args: argparse.Namespace):
    from opfor.dagger import DaggerConfig

    cfg = DaggerConfig(
        **{f.name: getattr(args, f"dagger_{f.name}") for f in dataclasses.fields(DaggerConfig)}
    )
    for f in dataclasses.fields(cfg):
        lo, hi, value = f.metadata.get("min"), f.metadata.get("max"), getattr(cfg, f.name)
        flag = "--dagger" if f.name == "rounds" else "--dagger-" + f.name.replace("_", "-")
        if lo is not None and value < lo:
            raise OpforError(f"{flag} must be at least {lo}, got {value}")
        if hi is not None and value > hi:
            raise OpforError(f"{flag} must be at most {hi}, got {value}")
    return cfg


def _fields(args: argparse.Namespace, cls: type, base: dict, **extra):
    """``cls`` from its defaults, then ``base`` (a --config section), then the options given."""
    values = dict(base)
    for f in dataclasses.fields(cls):
        given = extra.get(f.name, getattr(args, f.name, None))
        if given is not None:
            values[f.name] = given
    return cls(**values)


def cmd_clone(args: argparse.Namespace) -> int:
    """Clone a dataset into a run dir and print its accuracies."""
    from opfor.clone import CloneConfig, clone
    from opfor.policies import PolicyConfig

    check_out_dir(args.out)
    check_at_least(args.frames, "--frames", 0)
    policy_base, clone_base = {}, {}
    if args.config:
        from opfor.experiments.settings import load_clone_settings

        policy_base, clone_base = load_clone_settings(args.config)
    policy = _fields(args, PolicyConfig, policy_base, kind=args.policy, frames=args.frames)
    config = _fields(args, CloneConfig, clone_base)
    check_seed(config.seed)
    for name, problem in out_of_bounds(config) + out_of_bounds(policy):
        raise OpforError(f"--{name.replace('_', '-')} {problem}")
    arena = arena_from_args(args) if args.arena else None
    if args.threads is not None and args.threads < 0:
        raise OpforError(f"--threads must be at least 0, got {args.threads}")
    dagger = _dagger_config(args)
    fit = clone
    if dagger.rounds:
        from functools import partial

        from opfor.dagger import dagger_clone

        fit = partial(dagger_clone, dagger=dagger)
    run = fit(
        args.dataset,
        args.out,
        policy,
        config,
        arena=arena,
        resume=args.resume,
        progress=not args.no_progress,
        threads=args.threads,
    )
    m = run.metrics
    if args.json:
        from opfor.cli import print_json

        print_json({k: v for k, v in m.items() if k != "history"})
    else:
        print(
            f"{run.path}: {m['policy']} (frames {m['frames']}, {m['parameters']:,} parameters)  "
            f"test accuracy {m['test_accuracy']:.2%} on {m['test_steps']:,} steps of {m['test_episodes']} "
            f"unseen episodes, train {m['train_accuracy']:.2%}, {m['seconds']:.0f} s"
        )
    return 0


def eval_source(
    source: str | Path,
    episodes: int,
    seed: int = 0,
    arena_path: str | None = None,
    deterministic: bool = True,
) -> tuple[list[EpisodeResult], str]:
    """Roll out a run's policy or a behavior file; the per-episode results and a title."""
    from opfor.arena import ArenaConfig, load_arena

    check_episodes(episodes)
    path = Path(source)
    agent: Agent
    if path.is_dir():
        from opfor.policies import PolicyAgent, arena_differences, check_spaces, load_run
        from opfor.threads import use_torch_threads

        use_torch_threads()  # one decision at a time: more threads only wait for each other
        run = load_run(path)
        arena = run.arena
        if arena_path:
            arena = load_arena(arena_path)
            check_spaces(
                arena,
                run.policy.observation_space.shape[1],
                int(run.policy.action_space.n),
                f"policy {path}",
                arena_path,
            )
            if diff := arena_differences(run.arena, arena):
                print(
                    f"warning: {path} was made for arena '{run.arena.name}'; evaluating in {arena_path}, "
                    f"which differs in " + "; ".join(diff[:6]),
                    file=sys.stderr,
                )
        agent = PolicyAgent(run, deterministic=deterministic, seed=seed)
        title = f"{run.policy_config.kind} policy ({path})"
    else:
        behavior = load_checked_behavior(path)
        arena = load_arena(arena_path) if arena_path else ArenaConfig()
        return rollout_behavior(behavior, arena, episodes, seed), f"{behavior.name} ({path})"
    return rollout(agent, arena, episodes, seed), title


def cmd_eval(args: argparse.Namespace) -> int:
    """Score a run or a behavior and print the per-episode table and the Table-2 summary."""
    check_seed(args.seed)
    from opfor.col.run import eval_command, is_col_run  # a Cycle-of-Learning run scores in its own task

    if is_col_run(args.source):
        return eval_command(args.source, args.episodes, args.seed, not args.stochastic, args.json)
    results, title = eval_source(args.source, args.episodes, args.seed, args.arena, not args.stochastic)
    print_results(results, title, as_json=args.json)
    return 0


def _export_shielded(run, args: argparse.Namespace) -> int:
    from opfor.export import check_shielded_export, export_onnx
    from opfor.refinement.shield import run_behavior, shield_rules

    behavior = run_behavior(run, args.behavior)
    rules = shield_rules(behavior, args.shield)
    path = export_onnx(run, args.onnx, shield=(behavior, rules))
    frames, obs_dim = run.policy.observation_space.shape
    print(
        f"{path}: inputs 'window' float32 (batch, {frames}, {obs_dim}) and the shield's carried state "
        f"('behavior_state', 'time_in_state', 'pending', 'history'); outputs 'action' (shielded), "
        f"'policy_action', 'overridden', 'probs', 'value' and the next carried state; shield of "
        f"{', '.join(r.name for r in rules)} with behavior '{behavior.name}'"
    )
    if args.check_steps:
        c = check_shielded_export(run, path, behavior, rules, args.check_steps)
        print(
            f"onnxruntime chose the Python ShieldedAgent's action at {c['agree']} of {c['total']} decisions "
            f"of a rollout; the shield overrode the policy at {c['overrides']} of them "
            f"({c['onnx_overrides']} in the graph)"
        )
        if c["agree"] != c["total"] or c["overrides"] != c["onnx_overrides"]:
            raise OpforError(
                f"{path}: the exported shield disagrees with the Python one at "
                f"{c['total'] - c['agree']} of {c['total']} decisions"
            )
    return 0


def _step_graph(path: Path) -> Path | None:
    import onnx

    meta = {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}
    return path.with_name(meta["opfor.step"]) if "opfor.step" in meta else None


def cmd_export(args: argparse.Namespace) -> int:
    """Export a run to ONNX and check onnxruntime against torch on a rollout."""
    from opfor.export import check_export, export_onnx
    from opfor.policies import load_run
    from opfor.threads import use_torch_threads

    check_at_least(args.check_steps, "--check-steps", 0)
    if Path(args.onnx).suffix != ".onnx":
        raise OpforError(
            Diagnostic(Location(args.onnx), "--onnx writes an ONNX model: give a file name ending in .onnx")
        )
    if Path(args.onnx).is_dir():
        raise OpforError(Diagnostic(Location(args.onnx), "--onnx names a directory; give a .onnx file"))
    use_torch_threads()
    run = load_run(args.run)
    if args.shield:
        return _export_shielded(run, args)
    if args.behavior:
        raise OpforError("--behavior is the shield's behavior; it needs --shield RULE")
    path = export_onnx(run, args.onnx)
    frames, obs_dim = run.policy.observation_space.shape
    print(f"{path}: input 'window' float32 (batch, {frames}, {obs_dim}); outputs 'action', 'probs', 'value'")
    step = _step_graph(path)
    if step is not None:
        print(f"{step}: the per-decision graph opfor.runtime uses (a new observation and the kept context)")
    if args.check_steps:
        agree, total = check_export(run, path, args.check_steps)
        print(f"onnxruntime chose torch's action at {agree} of {total} decisions of a rollout")
        if agree != total:
            raise OpforError(
                f"{path}: onnxruntime disagrees with torch at {total - agree} of {total} decisions"
            )
    return 0
