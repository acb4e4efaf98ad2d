"""``vrkit plugins [--check [[KIND:]NAME]] [--json] [--kind KIND]``: list the installed plugins, optionally check them.

Listing reads metadata only (no torch: it takes a fraction of a second). ``--check`` imports every
plugin, builds a small instance from its ``example_options()`` and runs its kind's conformance
checks (:func:`vrkit.testing.check_plugin`); ``--check NAME`` (or ``KIND:NAME``) checks that one
plugin only. The exit status is 1 when a checked plugin fails to load or fails a check. A name
conflict or a broken plugin is shown in the table, never a crash.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from vrkit.registry import KINDS, PluginInfo, Registry, default_registry

COLUMNS = ("kind", "name", "target", "distribution", "status")


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    parser = sub.add_parser(
        "plugins",
        help="list installed plugins (datasets, synthesizers, BEV models)",
        description="List the plugins registered through entry points; --check imports each and runs its conformance checks.",
    )
    parser.add_argument("--check", nargs="?", const=True, default=False, metavar="[KIND:]NAME",
                        help="import each plugin (or only NAME, or KIND:NAME) and run its conformance checks; exit 1 on any failure")
    parser.add_argument("--json", action="store_true", help="print one JSON array of objects instead of a table")
    parser.add_argument("--kind", choices=list(KINDS), help="only plugins of this kind")
    return parser


def run(args: argparse.Namespace, registry: Registry | None = None) -> int:
    registry = registry if registry is not None else default_registry()
    infos = _selected(registry.entries(args.kind), args.check, registry)
    results: dict[tuple[str, str, str], tuple[str, str]] = {}
    if args.check:
        from vrkit.training.quiet import quiet_lightning

        with quiet_lightning(all_warnings=True):  # banners and warnings are noise in a check listing
            for info in infos:
                results[(info.kind, info.name, info.distribution)] = _check(registry, info)
        keep = {(i.kind, i.name, i.distribution) for i in infos}
        # statuses now reflect the load attempts
        infos = [i for i in registry.entries(args.kind) if (i.kind, i.name, i.distribution) in keep]
    rows = []
    for info in infos:
        row = _row(info)
        if args.check:
            row["check"], row["message"] = results[(info.kind, info.name, info.distribution)]
        rows.append(row)
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        print(_table(rows, check=args.check))
    return 1 if any(r.get("check") == "fail" for r in rows) else 0


def _selected(infos: list[PluginInfo], check: Any, registry: Registry) -> list[PluginInfo]:
    """All entries, or those ``--check NAME`` / ``KIND:NAME`` names."""
    if not isinstance(check, str):
        return infos
    from vrkit.errors import ConfigError

    kind, _, name = check.rpartition(":") if check.count(":") == 1 and check.split(":", 1)[0] in KINDS else ("", "", check)
    chosen = [i for i in infos if name in (i.name, f"{i.distribution}:{i.name}") and (not kind or i.kind == kind)]
    if not chosen:
        from vrkit.recipes.schema import closest

        known = sorted({f"{i.kind}:{i.name}" for i in infos})
        best = closest(name, sorted({i.name for i in infos if not kind or i.kind == kind}))
        hint = f"did you mean {best!r}? " if best else ""
        raise ConfigError(f"no installed plugin {check!r}; {hint}expected NAME or KIND:NAME, one of {', '.join(known)}",
                          key="--check")
    return chosen


def _row(info: PluginInfo) -> dict[str, Any]:
    return {
        "kind": info.kind,
        "name": info.name,
        "target": info.target,
        "distribution": info.distribution,
        "version": info.version,
        "status": info.status,
    }


def _check(registry: Registry, info: PluginInfo) -> tuple[str, str]:
    if info.status == "disabled":
        return "skip", "disabled"
    if info.status.startswith("error: name conflict"):
        return "fail", info.status[len("error: "):]
    # Imported here: the conformance kit pulls in torch, which plain listing must not pay for.
    from vrkit.testing import check_plugin

    name = info.name if info.distribution.startswith("<") else f"{info.distribution}:{info.name}"
    try:
        check_plugin(info.kind, name, registry=registry)
    except Exception as err:  # report every plugin, whatever one of them raises
        text = str(err).strip().splitlines()
        return "fail", (text[0] if text else type(err).__name__)
    return "pass", ""


def _provider(row: dict[str, Any]) -> str:
    return f"{row['distribution']}=={row['version']}" if row["version"] else row["distribution"]


def _table(rows: list[dict[str, Any]], *, check: bool) -> str:
    if not rows:
        return "no vrkit plugins installed (entry-point groups: " + ", ".join(KINDS.values()) + ")"
    header = ["KIND", "NAME", "TARGET", "DISTRIBUTION", "STATUS"] + (["CHECK"] if check else [])
    lines = []
    for r in rows:
        cells = [r["kind"], r["name"], r["target"], _provider(r), r["status"]]
        if check:
            # A load failure is already spelled out in STATUS; do not repeat it.
            detail = r["message"] and r["check"] == "fail" and not r["status"].startswith("error")
            cells.append(r["check"] + (f": {r['message']}" if detail else ""))
        lines.append(cells)
    # The last column is free text (errors); only the others are padded.
    widths = [max(len(str(c[i])) for c in [header] + lines) for i in range(len(header) - 1)]
    out = []
    for cells in [header] + lines:
        padded = [str(c).ljust(w) for c, w in zip(cells, widths)] + [str(cells[-1])]
        out.append("  ".join(padded).rstrip())
    if check:
        n_fail = sum(r["check"] == "fail" for r in rows)
        out.append(f"{len(rows)} plugin(s), {n_fail} failed")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    """Run this sub-command alone (``python -m vrkit.cli.plugins``), without the other commands."""
    from vrkit.errors import VrkitError

    parser = argparse.ArgumentParser(prog="vrkit")
    sub = parser.add_subparsers(dest="command", required=True)
    add_parser(sub)
    args = parser.parse_args(["plugins", *(sys.argv[1:] if argv is None else argv)])
    try:
        return run(args)
    except VrkitError as err:
        print(f"vrkit: error: {err}", file=sys.stderr)
        return err.exit_code


if __name__ == "__main__":
    sys.exit(main())
