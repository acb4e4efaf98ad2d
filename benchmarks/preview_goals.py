"""A preview run's accuracy over chosen groups of targets: the figures of docs/preview.md.

The report summarises each preview over all of its measured targets. A question like "how close
is the homography on rotations?" needs a group of them: this reads a finished run's
``results.json`` and, per preview experiment and group, gives the mean absolute error, Kendall's
tau and how many seeds order the group's targets exactly as the truth (per seed, then mean and
95% Student-t interval over seeds, as the report computes them).

Run (the groups of docs/preview.md):

    .venv/bin/python benchmarks/preview_goals.py runs/preview_study/results.json \\
        --group "pitch_sweep=pitch-8,pitch-4,pitch-2,pitch-1,pitch+1,pitch+2,pitch+4,pitch+8" \\
        --group "table1 pitch=pitch-10,pitch-5,pitch+5" \\
        --group "translations=height+0.20,height+0.80,depth+1.50" \\
        --group "held out=yaw+6,roll+4,lateral+0.50,pitch-4_height+0.40"
"""

from __future__ import annotations

import argparse
import json

from vrkit.report.preview import summarize_previews
from vrkit.report.tables import plus_minus


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", help="a run's results.json")
    parser.add_argument("--group", action="append", required=True, metavar="NAME=T1,T2,...",
                        help="a group of targets (repeatable)")
    args = parser.parse_args()
    rows = json.loads(open(args.results).read())["preview"]["rows"]
    groups = []
    for g in args.group:
        name, _, targets = g.partition("=")
        groups.append((name.strip(), [t.strip() for t in targets.split(",") if t.strip()]))
    print("| preview | group | targets | seeds | MAE (all cells) | MAE (covered cells) | MAE per seed | Kendall's tau "
          "| tau per seed | exact order |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, targets in groups:
        mine = [r for r in rows if r["rig"] in targets]
        missing = sorted(set(targets) - {r["rig"] for r in mine})
        if missing:
            raise SystemExit(f"{args.results}: no preview row for target(s) {', '.join(missing)} of group {name!r}")
        for o in summarize_previews(mine, targets)["overall"]:
            if len(o["targets"]) < len(targets):
                continue  # a preview of only some of the group's targets says nothing about the group
            n = len(o["seeds"])
            print(f"| {o['experiment']} | {name} | {len(o['targets'])} | {n} | {plus_minus(o['mae'], o['mae_half'])} "
                  f"| {plus_minus(o['mae_covered'], o['mae_covered_half'])} "
                  f"| {' '.join(f'{v:.4f}' for v in o['mae_per_seed'])} "
                  f"| {'' if o['tau'] is None else plus_minus(o['tau'], o['tau_half'])} "
                  f"| {' '.join(f'{v:.3f}' for v in o['tau_per_seed'])} | {o['exact_order']}/{n} |")


if __name__ == "__main__":
    main()
