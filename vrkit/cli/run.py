"""``vrkit run RECIPE [--set k=v ...] [--plan] [--only PATTERN] [--results FILE] [--out DIR] [--jobs N] [--parallel N] [--executor local|ray]``.

The recipe is validated completely before anything runs (exit 2 and one line on a bad recipe).
``--plan`` prints the stages and exits 0. Without it the stages go to the executor,
``vrkit.runner.execute(plan, recipe, out_dir)``; until that module exists the plan is printed and
the command says so and exits 2 rather than pretending to have run anything.

``--results`` takes the evaluations a ``results.json`` of another run already holds (matched by
stage key, as ``vrkit report --results``): they are not computed again, nor is anything only
they needed, and the report joins them to this run's.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path

from vrkit.recipes import build_plan, load_recipe, schema_reference

EXECUTOR = "vrkit.runner"


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    parser = sub.add_parser(
        "run",
        help="validate a recipe, show its plan of stages, run them",
        description="Validate RECIPE, build its plan of stages (prepare, fit, transform, train, evaluate, report) "
        "and run it. Degrees and metres in recipes and overrides.",
    )
    parser.add_argument("recipe", nargs="?", metavar="RECIPE", help="recipe YAML file, e.g. recipes/pitch_sweep.yaml")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a recipe value (YAML), e.g. --set train.max_steps=50 --set 'experiments[3].fractions=[0.5]'",
    )
    parser.add_argument("--plan", action="store_true", help="print the plan and exit without running anything")
    parser.add_argument(
        "--only",
        action="append",
        default=[],
        metavar="PATTERN",
        help="only stages whose id matches this shell pattern (repeatable), e.g. 'train/*' or 'evaluate/source/*'",
    )
    parser.add_argument("--with-deps", action="store_true", help="with --only: also the stages they depend on")
    parser.add_argument("--results", action="append", default=[], type=Path, metavar="FILE",
                        help="results.json of a run made elsewhere: its evaluations of this recipe are not run again, "
                        "and the report includes them (repeatable)")
    parser.add_argument("--out", metavar="DIR", help="output folder (overrides outputs.dir)")
    parser.add_argument("--json", action="store_true", help="with --plan: print the plan as one JSON object")
    parser.add_argument("--schema", action="store_true", help="print the recipe reference (every field) and exit")
    parser.add_argument("--jobs", type=int, metavar="N", help="processes that render frames (default: $VRKIT_JOBS, else one per CPU, up to 8)")
    parser.add_argument("--executor", choices=("local", "ray"), default="local",
                        help="where stages are computed: local (this process, or --parallel workers; the default) or "
                        "ray (Ray tasks on the cluster at $RAY_ADDRESS, else on a local Ray started for the run)")
    parser.add_argument("--parallel", type=int, metavar="N",
                        help="compute up to N stages at once, each in a worker process with 1/N of the CPU threads, "
                        "as their inputs finish (default 1)")
    return parser


def run(args: argparse.Namespace) -> int:
    if args.schema:
        print(schema_reference())
        return 0
    if not args.recipe:
        print("vrkit run: error: a RECIPE file is required (or --schema for the reference)", file=sys.stderr)
        return 2
    for flag, value in (("--jobs", args.jobs), ("--parallel", args.parallel)):
        if value is not None and value < 1:
            print(f"vrkit run: error: {flag} must be at least 1, got {value}", file=sys.stderr)
            return 2
    overrides = list(args.overrides)
    if args.out:
        overrides.append(f"outputs.dir={json.dumps(args.out)}")  # a JSON string is a YAML scalar: no surprises
    recipe = load_recipe(args.recipe, overrides)
    from vrkit.runner import ddp

    launch = ddp.current_launch(recipe.trainer)
    if launch.external and launch.rank != 0 and not args.plan:
        # torchrun / srun started this command once per rank: rank 0 runs the recipe, the others
        # only train, each training rank 0 hands them.
        return ddp.follow(launch)
    if launch.external and (args.executor != "local" or (args.parallel or 1) > 1):
        print(f"vrkit run: error: started by a launcher of {launch.size} processes (torchrun, srun), the run computes "
              "its stages one at a time in rank 0; drop --executor ray and --parallel, or run without the launcher",
              file=sys.stderr)
        return 2
    if recipe.skipped:
        print(f"vrkit: evaluation only (train.max_steps: 0 with model.checkpoint): skipping {', '.join(recipe.skipped)}, "
              "which must train", file=sys.stderr)
    plan = build_plan(recipe)
    if args.only:
        plan = plan.select(args.only, with_deps=args.with_deps)
    if args.results:
        plan = _without_imported(plan, recipe, args.results)
    if args.plan:
        print(json.dumps(plan.to_dict(), indent=2) if args.json else plan.format())
        return 0
    try:
        runner = importlib.import_module(EXECUTOR)
    except ModuleNotFoundError as err:
        if err.name != EXECUTOR:  # the runner exists but something it imports is missing: a real error
            raise
        runner = None
    if runner is None or not hasattr(runner, "execute"):
        print(plan.format())
        print(
            f"vrkit: error: the stage executor ({EXECUTOR}.execute) is not implemented yet; nothing was run "
            "(use --plan to only print the plan)",
            file=sys.stderr,
        )
        return 2
    # An executor hook need not know --jobs or --parallel unless they are used.
    extra = {name: value for name, value in (("jobs", args.jobs), ("parallel", args.parallel)) if value is not None}
    if args.results:
        extra["results"] = args.results
    if args.executor != "local":
        extra["executor"] = args.executor
    if not launch.external:
        return int(runner.execute(plan, recipe, Path(recipe.outputs.dir), **extra) or 0)
    ddp.LEADER = ddp.Leader(launch)
    try:
        return int(runner.execute(plan, recipe, Path(recipe.outputs.dir), **extra) or 0)
    finally:
        ddp.LEADER.stop()  # the other ranks exit with this run, whatever its end


def _without_imported(plan, recipe, results: list[Path]):
    """``plan`` less the evaluations that the ``results`` files hold and what only they needed."""
    from vrkit.report.imported import read_results

    def warn(line: str) -> None:
        print(line, file=sys.stderr)

    full = build_plan(recipe)  # the files are checked against every evaluation, as the report will
    imported = read_results(results, {s.key: s.info for s in full if s.kind == "evaluate"}, warn)
    taken = [s.id for s in plan if s.kind == "evaluate" and s.key in imported]
    smaller = plan.without(taken)
    print(f"vrkit run: {len(taken)} evaluation(s) taken from {', '.join(map(str, results))}; "
          f"{len(plan) - len(smaller)} stage(s) not run for them", file=sys.stderr)
    return smaller
