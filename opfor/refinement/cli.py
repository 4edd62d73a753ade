"""``opfor refine``: PPO refinement of a cloned run (or PPO from scratch), with a retention gate.

Every setting of :class:`~opfor.refinement.config.RefineConfig` can come from ``--config FILE``
and be overridden by its option; with ``--resume`` the unfinished run's own settings are the
base. Exit status: 0, or 3 when ``--retain`` requirements were given and no evaluation point met
them all (the run is still written, its metrics.json says why), 1 on bad input.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import typing
from typing import Any

from opfor.errors import OpforError

EXIT_GATE_FAILED = 3

# option -> dotted RefineConfig key; type, bounds and help come from the field itself
OPTIONS: tuple[tuple[str, str], ...] = (
    ("--steps", "steps"),
    ("--envs", "envs"),
    ("--seed", "seed"),
    ("--subproc", "subprocess"),
    ("--threads", "threads"),
    ("--checkpoint-every", "checkpoint_every"),
    ("--select", "select"),
    ("--lr", "ppo.learning_rate"),
    ("--anneal-lr", "ppo.anneal_lr"),
    ("--constant-lr", "ppo.anneal_lr"),
    ("--n-steps", "ppo.n_steps"),
    ("--batch-size", "ppo.batch_size"),
    ("--n-epochs", "ppo.n_epochs"),
    ("--clip-range", "ppo.clip_range"),
    ("--ent-coef", "ppo.ent_coef"),
    ("--vf-coef", "ppo.vf_coef"),
    ("--max-grad-norm", "ppo.max_grad_norm"),
    ("--gamma", "ppo.gamma"),
    ("--gae-lambda", "ppo.gae_lambda"),
    ("--target-kl", "ppo.target_kl"),
    ("--run-steps", "ppo.run_steps"),
    ("--critic-warmup-steps", "critic_warmup.steps"),
    ("--critic-warmup-lr", "critic_warmup.learning_rate"),
    ("--bc-strength", "bc.strength"),
    ("--bc-anneal-steps", "bc.anneal_steps"),
    ("--bc-batch-size", "bc.batch_size"),
    ("--bc-batches", "bc.batches"),
    ("--dataset", "bc.dataset"),
    ("--bc-action", "bc.actions"),
    ("--bc-context", "bc.context"),
    ("--eval-every", "eval.every"),
    ("--eval-episodes", "eval.episodes"),
    ("--eval-seed", "eval.seed"),
    ("--final-episodes", "eval.final_episodes"),
    ("--final-seed", "eval.final_seed"),
    ("--stochastic-eval", "eval.deterministic"),
    ("--gate-both-modes", "eval.both_modes"),
    ("--retain", "retain.rules"),
    ("--behavior", "retain.behavior"),
    ("--rules", "retain.rules_files"),
    ("--retain-boost", "retain.boost"),
    ("--retain-penalty", "retain.penalty"),
    ("--gate-only", "retain.constrain"),
    ("--shield", "shield"),
    ("--cost-gamma", "constraint.cost_gamma"),
    ("--charge-back", "constraint.charge_back"),
    ("--correction", "constraint.correction"),
    ("--expected-cost", "constraint.expected_cost"),
    ("--expected-cost-log", "constraint.expected_cost_log"),
    ("--constraint-margin", "constraint.margin"),
    ("--lambda-init", "constraint.lambda_init"),
    ("--lambda-max", "constraint.lambda_max"),
    ("--lagrange-ki", "constraint.ki"),
    ("--lagrange-kp", "constraint.kp"),
    ("--lagrange-kd", "constraint.kd"),
    ("--hold-lambda-in-warmup", "constraint.hold_in_warmup"),
    ("--standardize-reward", "constraint.standardize_reward"),
    ("--shape-pending-shot", "shaping.pending_shot"),
    ("--from-scratch", "from_scratch"),
    ("--policy", "policy.kind"),
    ("--frames", "policy.frames"),
    ("--arena", "arena"),
)
NEGATIVE = {"--stochastic-eval", "--constant-lr", "--gate-only"}  # boolean options that switch it off
NEGATIVE_HELP = {
    "--gate-only": "only gate on the --retain rules: do not make them constraints of PPO's objective",
    "--stochastic-eval": "sample the evaluations' actions (seeded) instead of taking the most probable",
    "--constant-lr": "keep the learning rate constant instead of decaying it to 0",
}
METAVARS = {
    "--select": "best|best-both|last",
    "--retain": "RULE>=X",
    "--shield": "RULE",
    "--dataset": "DIR",
    "--bc-action": "ACTION",
    "--behavior": "FILE",
    "--rules": "FILE",
    "--policy": "KIND",
    "--arena": "FILE",
}


def _field(key: str) -> tuple[Any, dataclasses.Field]:
    from opfor.refinement.config import RefineConfig

    cls: Any = RefineConfig
    *parents, last = key.split(".")
    for part in parents:
        cls = typing.get_type_hints(cls)[part]
    return typing.get_type_hints(cls)[last], next(f for f in dataclasses.fields(cls) if f.name == last)


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register ``opfor refine`` and ``opfor average``."""
    p = sub.add_parser(
        "refine",
        help="refine a cloned policy with PPO (or train one from scratch); write a run dir",
        description=(
            "PPO from RUN's cloned policy and value weights, in --envs kill-boxes seen through the "
            "clone's history window; evaluation points on fixed seeds (OUT/evaluations.csv), "
            "resumable checkpoints, TensorBoard logs in OUT/tb, and a final test on the seeds of "
            "'opfor run --seed 0'. Settings: a --config YAML (docs/refinement.md) and the options "
            "below, which override it. Exit 3 when --retain requirements are never met."
        ),
    )
    p.add_argument(
        "run", metavar="RUN", nargs="?", help="the cloned run dir to refine (leave out with --from-scratch)"
    )
    p.add_argument("--out", required=True, metavar="DIR", help="the refined run dir to write")
    p.add_argument("--config", metavar="FILE", help="refinement settings in YAML (options override them)")
    p.add_argument("--resume", action="store_true", help="continue the unfinished refinement in --out")
    p.add_argument(
        "--no-progress", action="store_true", help="no progress bar (evaluation lines still print)"
    )
    p.add_argument("--json", action="store_true", help="print the final metrics as JSON")
    for flag, key in OPTIONS:
        tp, f = _field(key)
        doc = f.metadata.get("doc", "")
        if tp is bool:
            const = flag not in NEGATIVE
            text = doc if const else NEGATIVE_HELP[flag]
            p.add_argument(flag, dest=key, action="store_const", const=const, default=None, help=text)
        elif typing.get_origin(tp) is list:
            p.add_argument(
                flag,
                dest=key,
                action="append",
                default=None,
                metavar=METAVARS.get(flag, "TEXT"),
                help=doc + " (repeatable)",
            )
        else:
            metavar = METAVARS.get(flag) or {int: "N", float: "X", str: "TEXT"}[tp]
            p.add_argument(flag, dest=key, type=tp, default=None, metavar=metavar, help=doc)
    p.set_defaults(func=cmd_refine)

    p = sub.add_parser(
        "average",
        help="average the weights of runs refined from one start into one run dir (a model soup)",
        description=(
            "The uniform average of the RUNs' weights, written as a run dir that every command "
            "reading a run accepts. Average runs refined from one start (the same clone or refined "
            "run, small PPO steps): their weights line up, and the average is often better than "
            "each. Runs of different networks, arenas or behavior checks are refused."
        ),
    )
    p.add_argument(
        "runs",
        metavar="RUN",
        nargs="+",
        help="two or more run dirs to average (one listed twice counts twice)",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="the averaged run dir to write")
    p.set_defaults(func=cmd_average)


def config_from_args(args: argparse.Namespace):
    """The RefineConfig the options ask for: defaults, or the resumed run's, or --config, then the options."""
    from opfor.refinement.checkpoints import resume_config
    from opfor.refinement.config import RefineConfig, check_config, load_refine_config, with_overrides

    if args.config:
        base = load_refine_config(args.config)
    else:
        base = (resume_config(args.out) if args.resume else None) or RefineConfig()
    overrides = {}
    for flag, key in OPTIONS:
        value = getattr(args, key)
        if value is None:
            continue
        _check_option(flag, key, value)
        overrides[key] = value
    return check_config(with_overrides(base, overrides))


def _check_option(flag: str, key: str, value: Any) -> None:
    _, f = _field(key)
    lo, hi = f.metadata.get("min"), f.metadata.get("max")
    if isinstance(value, bool) or not isinstance(value, int | float):
        return
    if lo is not None and value < lo:
        raise OpforError(f"{flag} must be at least {lo}, got {value}")
    if hi is not None and value > hi:
        raise OpforError(f"{flag} must be at most {hi}, got {value}")


def cmd_refine(args: argparse.Namespace) -> int:
    """Run the refinement, print the chosen policy's test beside the authored behavior's."""
    from opfor.refinement.loop import refine

    config = config_from_args(args)
    run = refine(
        args.run,
        args.out,
        config,
        resume=args.resume,
        progress=not args.no_progress and sys.stderr.isatty(),
        lines=True,
    )
    m = run.metrics
    if args.json:
        from opfor.cli import print_json

        keys = ("selection", "test", "test_other_mode", "reference", "start", "steps", "seconds")
        print_json({k: m[k] for k in keys})
    else:
        print_summary(m, str(run.path))
    gated = bool(m["selection"]["requirements"])
    return EXIT_GATE_FAILED if gated and not m["selection"]["gate_passed"] else 0


def cmd_average(args: argparse.Namespace) -> int:
    """Average the runs' weights into --out and say how to test the result."""
    from opfor.refinement.average import average_runs

    run = average_runs(args.runs, args.out)
    print(f"{run.path}: the average of {len(args.runs)} {run.policy_config.kind} runs")
    print(f"test it: opfor retention {run.path} --behavior BEHAVIOR --episodes 50 --seed 0")
    return 0


def print_summary(m: dict[str, Any], path: str) -> None:
    """The final test as a small table: start, chosen refined policy, authored behavior."""
    from rich.console import Console
    from rich.table import Table

    test = m["test"]
    table = Table(title=f"{path}: {test['episodes']} test episodes, seed {test['seed']}")
    for col in ("policy", "mean", "median", "max", "std", "kills", "friendly", "walls"):
        table.add_column(col, justify="right" if col != "policy" else "left")

    def row(name: str, s: dict[str, Any]) -> None:
        table.add_row(
            name,
            *(f"{s[k]:.2f}" for k in ("mean", "median", "max", "std")),
            *(f"{s[k]:.1f}" for k in ("kills", "friendly_kills", "wall_hits")),
        )

    where = f"{m['policy']}, step {m['selection']['steps']:,}"
    for t in (test, m["test_other_mode"]):
        row(f"refined ({where}, {'argmax' if t['deterministic'] else 'sampled'})", t)
    if m.get("reference"):
        row(f"behavior {m['reference']['behavior']}", m["reference"])
    console = Console(width=None if sys.stdout.isatty() else 120)
    console.print(table)
    for name, r in (m.get("test_retention") or {}).items():
        rate = "n/a" if r["rate"] is None else f"{100 * r['rate']:.1f}%"
        verdict = "meets" if r["passed"] else "FAILS"
        console.print(
            f"test retention {name}: {rate}, {verdict} the threshold {100 * r['threshold']:.1f}%",
            highlight=False,
        )
    console.print(f"chosen: {m['selection']['reason']}", highlight=False)
    console.print(
        f"{m['steps']:,} decisions in {m['seconds']:.0f} s ({m['steps_per_s']:.0f}/s)", highlight=False
    )
