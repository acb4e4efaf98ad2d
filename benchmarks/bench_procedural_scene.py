"""Cost of one scene of the built-in world, the bulk of a recipe's data preparation.

A recipe's prepare stages author each scene's USD stage once (cached), then read it back and
build its ray-casting structures for every rig and split that renders it (the main job does that
228 times for 52 scenes), and render the frames. This prints each part per scene, for the current
stage layout (one mesh per object, coloured per face) and for the previous one (one mesh prim per
part: six for a car), the baseline of the ratio.

Run: ``.venv/bin/python benchmarks/bench_procedural_scene.py [--scenes 3]``
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def per_part_prim(a, path, label, instance, parts, matrices, times=None, form=None) -> None:
    """The previous layout: a mesh prim per part, each with its own material."""
    a.xform(path, matrices, times=times)
    a.label(path, label, form=form or ("labels" if instance % 2 else "legacy"), instance=instance)
    for part in parts:
        a.mesh(f"{path}/{part.name}", part.vertices, part.faces, color=part.color)


def measure(specs, rig, folder: Path, frames: int) -> dict[str, float]:
    import torch

    from vrkit.render import Renderer
    from vrkit.render.usd import read_stage
    from vrkit_procedural.town import CLASS_TABLE, author_scene

    t = {"author": 0.0, "read": 0.0, "build": 0.0, "render": 0.0}
    for k, spec in enumerate(specs):
        start = time.perf_counter()
        path, _ = author_scene(spec, folder / f"s{k}", rig)
        t["author"] += time.perf_counter() - start
        start = time.perf_counter()
        contents = read_stage(path, class_table=CLASS_TABLE)
        t["read"] += time.perf_counter() - start
        start = time.perf_counter()
        renderer = Renderer(contents.scene)
        t["build"] += time.perf_counter() - start
        start = time.perf_counter()
        with torch.no_grad():
            for i in range(frames):
                time_s = float(contents.scene.times[i])
                renderer.render(rig, time_s, contents.scene.ego.at(time_s))
        t["render"] += time.perf_counter() - start
    return {k: v / len(specs) for k, v in t.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=3)
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    from vrkit_procedural import ProceduralWorld, town

    world = ProceduralWorld(scenes={"train": args.scenes}, towns={"train": 1}, frames_per_scene=8, image_size=(176, 96))
    specs, rig = world.scene_specs("train"), world.source_rig()
    with tempfile.TemporaryDirectory() as tmp:
        measure(specs[:1], rig, Path(tmp) / "warm-up", 1)
        now = measure(specs, rig, Path(tmp) / "now", 8)
        current = town._object_prim
        town._object_prim = per_part_prim
        try:
            before = measure(specs, rig, Path(tmp) / "before", 8)
        finally:
            town._object_prim = current
    print(f"{args.scenes} scenes of the built-in world (3x3 blocks, 8 frames at 176x96), 1 thread; seconds per scene")
    print(f"{'':24s}{'author':>8s}{'read':>8s}{'build':>8s}{'render 8':>10s}")
    for name, t in (("one mesh per object", now), ("one prim per part", before)):
        print(f"{name:24s}{t['author']:8.3f}{t['read']:8.3f}{t['build']:8.3f}{t['render']:10.3f}")
    once = lambda t: t["author"] + t["read"] + t["build"] + t["render"]
    again = lambda t: t["read"] + t["build"] + t["render"]
    print(f"ratio first render of a scene (author, read, build, render): {once(now) / once(before):.2f}x")
    print(f"ratio scene already authored (another rig or split): {again(now) / again(before):.2f}x")


if __name__ == "__main__":
    main()
