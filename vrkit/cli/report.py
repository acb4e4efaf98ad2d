"""``vrkit report RECIPE [--set k=v ...] [--out DIR] [--results FILE ...]``: write a recipe's report
from what is finished, running nothing.

    vrkit report recipes/pitch_sweep.yaml --set 'seeds=[0,1,2]'
    vrkit report recipes/paper_table1_cvt.yaml --results docs/results/paper_table1_cvt.json

The report reads the finished evaluations of the recipe's full plan from its stage store (the
run folder's ``stages/``, or ``outputs.stages``), as the report stage of ``vrkit run`` does, and
lists the rest as not run yet. ``--results`` adds the evaluations recorded in the
``results.json`` of runs made elsewhere (another machine, an earlier session whose run folder is
gone): each row is matched to the plan by its stage key, so only results of exactly this recipe,
seed and vrkit version count, and the store's own results win over a file's.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vrkit.cli import check_output_folder
from vrkit.recipes import build_plan, load_recipe
from vrkit.runner import check_run_folder


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    parser = sub.add_parser("report", help="write a recipe's report from finished evaluations (runs nothing)",
                            description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("recipe", metavar="RECIPE", help="recipe YAML file, e.g. recipes/pitch_sweep.yaml")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a recipe value (YAML), as for vrkit run, e.g. --set 'seeds=[0,1,2]'")
    parser.add_argument("--out", metavar="DIR", help="run folder to report on and write into (overrides outputs.dir)")
    parser.add_argument("--results", action="append", default=[], type=Path, metavar="FILE",
                        help="results.json of a run made elsewhere, whose evaluations of this recipe count too (repeatable)")
    return parser


def run(args: argparse.Namespace) -> int:
    from vrkit.report import write_report

    overrides = list(args.overrides)
    if args.out:
        overrides.append(f"outputs.dir={json.dumps(args.out)}")
    recipe = load_recipe(args.recipe, overrides)
    out = Path(recipe.outputs.dir)
    check_output_folder(out, "--out" if args.out else "outputs.dir")
    check_run_folder(out)  # the report's files go beside a run's, never into someone's folder
    plan = build_plan(recipe)
    print(f"vrkit report: {write_report(plan, recipe, out, results=args.results)}")
    return 0
