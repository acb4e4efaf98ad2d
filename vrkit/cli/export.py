"""``vrkit export FORMAT SOURCE --out DIR``: write a data set's frames in another format.

    vrkit export nuscenes toy:num_frames=8 --out exports/toy_nusc
    vrkit export nuscenes "procedural:scenes={test: 1},frames_per_scene=4" --split test --out exports/town
    vrkit export nuscenes:image_format=png toy --rig nuscenes_front --size 352x198 --out exports/toy352
    vrkit export nuscenes:version=v1.0-mini usd:path=scene.usd --split test --out exports/usd_nusc

FORMAT is an exporter plugin (``vrkit plugins --kind exporters``) and SOURCE a dataset plugin,
each optionally followed by ``:KEY=VALUE,...`` constructor options (values are YAML:
``8``, ``true``, ``[352, 198]``, ``{train: 1}``). ``--rig`` and ``--size`` pick the rig the
frames are taken with (a renderable source renders any rig; a recorded one only its own,
optionally resized). The output folder appears atomically when the export is complete.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from vrkit.errors import ConfigError


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    parser = sub.add_parser("export", help="write a data set's frames in another format (e.g. nuScenes)", description=__doc__,
                            formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("format", metavar="FORMAT", help="exporter plugin, optionally NAME:KEY=VALUE,... (e.g. nuscenes)")
    parser.add_argument("source", metavar="SOURCE", help="dataset plugin, optionally NAME:KEY=VALUE,... (e.g. toy:num_frames=8)")
    parser.add_argument("--out", required=True, type=Path, help="output folder (must not exist unless --force)")
    parser.add_argument("--split", action="append", default=None, help="split to export (repeatable; default: every split)")
    parser.add_argument("--rig", default=None, help="rig preset or rig YAML to take the frames with (default: the source rig)")
    parser.add_argument("--size", metavar="WxH", default="", help="resize every camera, e.g. 352x198")
    parser.add_argument("--frames", metavar="A:B", default="", help="only these frames of each split (Python slice syntax)")
    parser.add_argument("--force", action="store_true", help="replace an existing output folder")
    return parser


def _split_top_level(text: str) -> list[str]:
    """Split on commas outside brackets and braces, so ``a=[1, 2],b={x: 1}`` gives two items."""
    items, depth, start = [], 0, 0
    for k, ch in enumerate(text):
        if ch in "[{(":
            depth += 1
        elif ch in "]})":
            depth -= 1
        elif ch == "," and depth == 0:
            items.append(text[start:k])
            start = k + 1
    items.append(text[start:])
    return [i.strip() for i in items if i.strip()]


def parse_plugin_spec(text: str, what: str) -> tuple[str, dict[str, Any]]:
    """``"name:key=value,..."`` -> ``(name, {key: yaml value})``.

    Example:
        >>> parse_plugin_spec("toy:num_frames=8,cars=[2, 4]", "SOURCE")
        ('toy', {'num_frames': 8, 'cars': [2, 4]})
    """
    import yaml

    name, _, rest = text.partition(":")
    if not name:
        raise ConfigError(f"expected NAME[:KEY=VALUE,...], got {text!r}", key=what)
    options: dict[str, Any] = {}
    for item in _split_top_level(rest):
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"expected KEY=VALUE after {name}:, got {item!r}", key=what)
        try:
            options[key.strip()] = yaml.safe_load(value) if value.strip() else ""
        except yaml.YAMLError as err:
            raise ConfigError(f"option {key.strip()}: cannot read {value!r}: {str(err).splitlines()[0]}", key=what) from None
    return name, options


def run(args: argparse.Namespace) -> int:
    from vrkit.cli import check_output_folder, parse_frames
    from vrkit.cli.rig import parse_size
    from vrkit.registry import default_registry
    from vrkit.rig import load_rig

    registry = default_registry()
    format_name, format_options = parse_plugin_spec(args.format, "FORMAT")
    source_name, source_options = parse_plugin_spec(args.source, "SOURCE")
    check_output_folder(args.out)
    if args.out.exists() and not args.force:
        raise ConfigError(f"output folder exists: {args.out} (use --force to replace it)", key="--out")
    exporter = registry.create("exporters", format_name, **format_options)
    data = registry.create("datasets", source_name, **source_options)
    rig = load_rig(args.rig, key="--rig") if args.rig else None
    if args.size:
        rig = (rig or data.source_rig()).resized(*parse_size(args.size))
    splits = args.split or list(data.splits())
    parse_frames(args.frames, 0)  # its syntax alone, before any split is read
    selected = {}
    for split in splits:
        data.check_split(split)
        frames = data.frames(split, rig)
        selected[split] = _Window(frames, parse_frames(args.frames, len(frames), f"split {split!r}"))
    out = exporter.export(selected, args.out, overwrite=args.force, progress=True)
    total = sum(len(f) for f in selected.values())
    print(f"wrote {total} frame(s) of split(s) {', '.join(splits)} from {source_name} as {format_name} to {out}")
    return 0


class _Window:
    """A lazy view of some frames of a sequence (``--frames``)."""

    def __init__(self, frames, indices: range) -> None:
        self._frames, self._indices = frames, indices

    def __len__(self) -> int:
        return len(self._indices)

    def __getitem__(self, k: int):
        return self._frames[self._indices[k]]
