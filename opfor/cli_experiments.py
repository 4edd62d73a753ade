"""Commands over many runs: ``opfor sweep``, ``opfor sweep report`` and ``opfor compare``.

Thin: each parses its options and calls :mod:`opfor.experiments`. Torch runs on one thread in
every worker (:mod:`opfor.threads`; ``OMP_NUM_THREADS`` is kept where it is set).
"""

from __future__ import annotations

import argparse

from opfor.errors import OpforError


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register sweep (and its report) and compare."""
    p = sub.add_parser(
        "sweep",
        help="tune a method's settings with Optuna (TPE) over a YAML search space; 'sweep report' sums it up",
        usage=(
            "opfor sweep CONFIG.yaml [--trials N] [--storage URL] [--study NAME] [--workers N] "
            "[--objective RULE>=X] [--out DIR]\n"
            "       opfor sweep report STUDY --out DIR [--storage URL] [--study NAME]"
        ),
        description=(
            "Run (or continue) the Optuna study of a 'kind: sweep' file: each trial clones, refines "
            "and scores the method on validation episodes (docs/experiments.md). 'opfor sweep report "
            "STUDY' writes the correlation table, the importances plot and the best trial's settings "
            "file; STUDY is a sweep's output dir, or a study name with --storage."
        ),
    )
    p.add_argument("target", metavar="CONFIG|report", help="a sweep file, or 'report' followed by STUDY")
    p.add_argument(
        "study_dir", metavar="STUDY", nargs="?", help="(report) the sweep's output dir or study name"
    )
    p.add_argument("--out", metavar="DIR", help="output dir (sweep: default sweeps/STUDY; report: required)")
    p.add_argument(
        "--trials", type=int, metavar="N", help="trials to count in the study (default: the file's)"
    )
    p.add_argument("--storage", metavar="URL", help="Optuna storage URL (default: sqlite OUT/study.db)")
    p.add_argument("--study", metavar="NAME", help="study name (default: the config file's stem)")
    p.add_argument("--workers", type=int, default=1, metavar="N", help="worker processes on this machine")
    p.add_argument(
        "--objective",
        action="append",
        metavar="RULE>=X",
        help="a retention constraint on the objective (repeatable; replaces the file's 'objective')",
    )
    p.add_argument("--worker-index", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser(
        "compare",
        help="run the paper's methods N times each: Table 2, Table 4, retention, IQM, the box plot",
        description=(
            "Run every method of a 'kind: compare' file at every seed, test each run on held-out "
            "episodes, and write DIR/results.md, DIR/results.json and DIR/boxplot.png. Finished runs "
            "are kept: rerun the same command to continue after an interruption."
        ),
    )
    p.add_argument("config", metavar="CONFIG.yaml", help="a 'kind: compare' file")
    p.add_argument("--out", required=True, metavar="DIR", help="output dir (runs, datasets, tables)")
    p.add_argument("--workers", type=int, default=1, metavar="N", help="runs at once (default 1)")
    p.add_argument(
        "--reps", type=int, default=10_000, metavar="N", help="bootstrap resamples (default 10000)"
    )
    p.add_argument("--json", action="store_true", help="print results.json")
    p.set_defaults(func=cmd_compare)


def cmd_sweep(args: argparse.Namespace) -> int:
    """``opfor sweep CONFIG`` or ``opfor sweep report STUDY``."""
    if args.target == "report":
        return _report(args)
    if args.study_dir is not None:
        raise OpforError(f"unexpected argument '{args.study_dir}'", hint="opfor sweep CONFIG.yaml [options]")
    from opfor.experiments import sweep

    result = sweep(
        args.target,
        args.out,
        trials=args.trials,
        storage=args.storage,
        study_name=args.study,
        workers=args.workers,
        objective=args.objective,
        worker_index=args.worker_index,
    )
    if args.json:
        from opfor.cli import print_json

        print_json(result)
    elif args.worker_index == 0:
        best = result["best"]
        print(
            f"study {result['study']} ({result['storage']}): {result['counted']} trials counted "
            f"({result['states']['complete']} complete, {len(result['failed'])} failed); this run ran "
            f"{len(result['ran'])}"
        )
        if best:
            print(f"best: trial {best['number']}, {best['value']:.2f}: {best['params']}")
        print(f"report: opfor sweep report {result['out']} --out {result['out']}/report")
    return 0


def _report(args: argparse.Namespace) -> int:
    from opfor.experiments import sweep_report

    if args.study_dir is None:
        raise OpforError(
            "opfor sweep report needs the STUDY: a sweep's output dir, or a study name with --storage"
        )
    if not args.out:
        raise OpforError("opfor sweep report needs --out DIR")
    report = sweep_report(args.study_dir, args.out, storage=args.storage, study=args.study)
    if args.json:
        from opfor.cli import print_json

        print_json(report)
        return 0
    print(
        f"{args.out}/correlations.md: {len(report['correlations'])} parameters, "
        f"{report['states']['complete']} complete trials"
    )
    print(f"{args.out}/importances.png, {args.out}/trials.md, {args.out}/report.json")
    if report["best_files"]:
        print(f"{report['best_files']['settings']}: the best trial's settings (opfor clone/refine --config)")
        if "commands" in report["best_files"]:
            print(report["best_files"]["commands"], end="")
    else:
        print("no complete trial meets the constraints: no best.yaml")
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    """``opfor compare CONFIG --out DIR``."""
    from opfor.experiments import compare

    results = compare(args.config, args.out, workers=args.workers, reps=args.reps)
    if args.json:
        from opfor.cli import print_json

        print_json(results)
        return 0
    for mode, table in results["table2"].items():
        print(f"test return over runs, {mode} actions (mean [95% CI], IQM [95% CI]):")
        for name, s in table.items():
            print(
                f"  {name:<28} {s['runs']} runs  mean {s['mean']:8.2f} "
                f"[{s['mean_ci'][0]:.2f}, {s['mean_ci'][1]:.2f}]"
                f"  IQM {s['iqm']:8.2f} [{s['iqm_ci'][0]:.2f}, {s['iqm_ci'][1]:.2f}]"
            )
    print(f"{args.out}/results.md, {args.out}/results.json, {args.out}/boxplot.png")
    return 0
