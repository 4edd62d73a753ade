"""``opfor col``: Cycle-of-Learning from the command line (demos, train, compare, methods).

``opfor col demos`` records demonstrations (its body is :func:`opfor.col.demos.demos_command`);
``opfor col train`` runs one method on one task into a run directory; ``opfor col compare``
draws the learning curves of many runs and tables them; ``opfor col methods`` lists the methods
and every setting ``--set`` accepts, with its default.
"""

from __future__ import annotations

import argparse
import json
import sys


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register ``opfor col`` and its subcommands."""
    from opfor.col.methods import METHODS
    from opfor.col.tasks import TASKS

    col = sub.add_parser(
        "col",
        help="Cycle-of-Learning: continuous control from demonstrations (demos, train, compare, methods)",
        description="Cycle-of-Learning (Goecks et al., AAMAS 2020) and its baselines on continuous control.",
    )
    colsub = col.add_subparsers(dest="col_command", metavar="SUBCOMMAND", required=True)

    from opfor.col.demos import add_demos_arguments, demos_command

    p = colsub.add_parser(
        "demos",
        help="record demonstrations: the scripted human-like pilot, you at the keyboard, or a behavior",
        description="Play whole episodes of TASK by a demonstrator into a dataset directory "
        "(docs/demonstrations.md), the expert memory of 'opfor col train --demos DIR'.",
    )
    add_demos_arguments(p)
    p.set_defaults(func=demos_command)

    p = colsub.add_parser(
        "train",
        help="train one method on one task into a run directory (resumable)",
        description="Train METHOD on TASK for --steps environment steps. Writes run.json, evaluations.csv "
        "(the row at step 0 is the pre-trained policy), pretrained.zip, policy.zip (SB3 saves), tb/ "
        "(TensorBoard) and a checkpoint at every evaluation point, from which --resume continues.",
    )
    p.add_argument(
        "--env",
        required=True,
        metavar="TASK",
        help=f"{', '.join(TASKS)}, or a gymnasium id with a Box action",
    )
    p.add_argument(
        "--method", default="col", metavar="NAME", help=f"one of {', '.join(METHODS)} (default col)"
    )
    p.add_argument(
        "--demos", metavar="DIR", help="demonstrations: a dir made by 'opfor col demos' or a Minari dataset"
    )
    p.add_argument(
        "--arena", metavar="PATH", help="arena YAML of killbox-continuous (default: the built-in kill-box)"
    )
    p.add_argument("--steps", type=int, default=200_000, help="environment steps (default 200000)")
    p.add_argument(
        "--seed", type=int, default=0, help="seed of the run and of its evaluation episodes (default 0)"
    )
    p.add_argument("--out", required=True, metavar="RUN", help="run directory to write")
    p.add_argument(
        "--eval-every", type=int, default=10_000, help="environment steps between evaluations (default 10000)"
    )
    p.add_argument("--eval-episodes", type=int, default=20, help="episodes per evaluation point (default 20)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="set a setting of the method (repeatable; 'opfor col methods NAME' lists them), e.g. tau=0.005",
    )
    p.add_argument(
        "--intervene",
        metavar="WHO",
        help="someone watching may take over, their steps going to the expert memory: keyboard "
        "(hold Shift in a pygame window) or lander-tilt[:RADIANS] (the heuristic, when the lander tilts)",
    )
    p.add_argument(
        "--paper",
        action="store_true",
        help="the paper's values where opfor's defaults depart ('opfor col methods col' shows both)",
    )
    p.add_argument("--resume", action="store_true", help="continue an interrupted run in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the final evaluation as JSON")
    p.set_defaults(func=cmd_train)

    p = colsub.add_parser(
        "compare",
        help="learning curves (PNG) and a results table over runs",
        description="Group runs by task and method (their seeds), draw the mean curve with a min-max band "
        "per method, and table the final return (mean ± std, 95%% CI), the steps to reach 200 and 250, "
        "the hand-over check, the wall time, and each method's return minus CoL's paired by seed.",
    )
    p.add_argument("runs", nargs="+", metavar="RUN", help="run directories of 'opfor col train'")
    p.add_argument(
        "--at",
        type=int,
        metavar="STEPS",
        help="compare at this budget: each run up to its last point at or before it",
    )
    p.add_argument(
        "--at-seconds",
        type=float,
        metavar="S",
        help="compare at equal wall time: each run up to its last point at or before S seconds",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="writes curves.png, results.md, results.json")
    p.add_argument("--json", action="store_true", help="print results.json")
    p.set_defaults(func=cmd_compare)

    p = colsub.add_parser("methods", help="list the methods and the settings --set accepts")
    p.add_argument("method", nargs="?", metavar="NAME", help="one method's settings with their values")
    p.add_argument(
        "--env", metavar="TASK", help="the settings on this task (its own defaults on top: lunar-sparse, ...)"
    )
    p.set_defaults(func=cmd_methods)


def _overrides(method: str, texts: list[str]) -> dict:
    from opfor.col.methods import convert_setting, method_settings, parse_setting, resolve_method

    spec = resolve_method(method)
    out = {}
    for text in texts:
        name, value = parse_setting(text)
        out[name] = convert_setting(spec, name, value)
    method_settings(spec, out)
    return out


def cmd_train(args: argparse.Namespace) -> int:
    """Train and print the final evaluation."""
    from opfor.col.train import train_run

    overrides = _overrides(args.method, args.set)
    run = train_run(
        args.env,
        args.method,
        args.out,
        demos=args.demos,
        steps=args.steps,
        seed=args.seed,
        eval_every=args.eval_every,
        eval_episodes=args.eval_episodes,
        overrides=overrides,
        intervene=args.intervene,
        paper=args.paper,
        arena=args.arena,
        resume=args.resume,
        progress=not args.no_progress and sys.stderr.isatty(),
    )
    meta = json.loads((run / "run.json").read_text())
    final = meta["final"]
    if args.json:
        print(json.dumps(final, indent=2))
    else:
        print(
            f"{run}: {args.method} on {args.env}, "
            f"return {final['mean_return']:.2f} ± {final['std_return']:.2f} "
            f"over {final['episodes']} episodes after {final['steps']:,} steps ({final['seconds']:.0f} s); "
            f"policy in {run / 'policy.zip'}"
        )
        if meta["intervened_steps"]:
            print(f"{meta['intervened_steps']:,} steps taken over (--intervene) went to the expert memory")
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    """Write the figure and the tables, print the Markdown table."""
    from opfor.col.compare import compare_runs, markdown_table

    summary = compare_runs(args.runs, args.out, at_steps=args.at, at_seconds=args.at_seconds)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(markdown_table(summary["groups"]), end="")
        print(f"wrote {args.out}/curves.png, results.md, results.json")
    return 0


def cmd_methods(args: argparse.Namespace) -> int:
    """Print the methods, or one method's settings."""
    from opfor.col.methods import METHODS, algorithm_class, hyperparameters, method_settings, resolve_method

    if args.method is None:
        width = max(len(n) for n in METHODS)
        for m in METHODS.values():
            print(f"{m.name:<{width}}  {m.doc}")
        return 0
    spec = resolve_method(args.method)
    params = hyperparameters(algorithm_class(spec.algorithm))
    ours, paper = method_settings(spec, task=args.env), method_settings(spec, paper=True)
    anywhere = method_settings(spec)
    task_own = {k for k in ours if ours[k] != anywhere.get(k)}  # what the task's own defaults changed
    print(f"{spec.name}: {spec.doc}" + (f" (on {args.env})" if args.env else ""))
    for name, (tp, default) in params.items():
        value = ours.get(name, default)
        mark = "" if value == paper.get(name, default) else f"   (--paper: {paper.get(name, default)})"
        if name in task_own:
            mark += f"   ({args.env}'s own default)"
        print(f"  {name} = {value}  [{tp.__name__}]{mark}")
    for name in ("net_arch", "activation"):
        if name in ours:
            print(f"  {name} = {ours[name]}")
    return 0
