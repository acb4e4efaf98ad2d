"""Render throughput of a procedural town frame, against Embree's raw primary-ray time.

    .venv/bin/python benchmarks/bench_render.py [--frames 30] [--town 1]

For 352x128 and 480x224 (one nuScenes front camera) it prints frames/s of the whole render with
all outputs (RGB with shadows, depth, semantics, instances, visibility), the same with the lidar
and its per-camera sparse depth, and, measured in the same run on the same rays, the raw time of
trimesh's Embree ``intersects_first`` for the primary rays alone on the frame's full geometry.
Targets on a 2-core machine: >= 30 frames/s at 352x128, render <= 2.5x the raw primary-ray time.
The raw baseline and the render take turns call by call, so a busy machine slows both alike.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np


def _interleaved(fns: dict, repeats: int) -> dict:
    """Median CPU-seconds per call of each function (process time: other processes on the
    machine do not count), the functions taking turns so that each sees the same load."""
    times = {name: [] for name in fns}
    for fn in fns.values():
        fn()
    for _ in range(repeats):
        for name, fn in fns.items():
            t = time.process_time()
            fn()
            times[name].append(time.process_time() - t)
    return {name: float(np.median(ts)) for name, ts in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=30, help="timed renders per size")
    parser.add_argument("--town", type=int, default=1)
    args = parser.parse_args()
    os.environ.setdefault("VRKIT_CACHE", os.path.join(tempfile.gettempdir(), "vrkit-bench-cache"))

    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    from vrkit.render.frames import FrameSettings, render_arrays
    from vrkit_procedural import ProceduralWorld

    world = ProceduralWorld(frames_per_scene=20)
    frames = world.scene_frames({"town_seed": args.town, "scene_seed": 0})
    entry = frames.entries[10]
    contents, renderer = frames.loader(entry.scene)
    scene = contents.scene
    ego = scene.ego.at(entry.time)
    print(f"town {args.town}: {renderer.num_static_faces} static triangles, {renderer.num_moving_objects} moving objects, "
          f"{sum(o.instance > 0 for o in scene.objects)} labelled objects")
    # The frame's full geometry as one mesh, for the raw Embree baseline.
    verts, faces, n = [], [], 0
    for o in scene.objects:
        m = o.track.at(entry.time)
        verts.append(o.mesh.vertices @ m[:3, :3].T + m[:3, 3])
        faces.append(o.mesh.faces + n)
        n += len(o.mesh.vertices)
    full = RayMeshIntersector(trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=False))
    for w, h in ((352, 128), (480, 224)):
        rig = world.source_rig().resized(w, h)
        o, d = renderer.primary_rays(rig, entry.time, ego)
        no_lidar = FrameSettings(lidar=False)
        with_lidar = FrameSettings(lidar=True)
        t = _interleaved({"raw": lambda: full.intersects_first(o, d),
                          "render": lambda: render_arrays(renderer, rig, entry.time, ego, no_lidar)}, args.frames)
        raw, render = t["raw"], t["render"]
        lidar = _interleaved({"lidar": lambda: render_arrays(renderer, rig, entry.time, ego, with_lidar)}, max(args.frames // 3, 3))["lidar"]
        print(f"{w}x{h}: render {1 / render:6.1f} frames/s ({render * 1e3:.1f} ms), with lidar {1 / lidar:6.1f} frames/s "
              f"({lidar * 1e3:.1f} ms); raw Embree primary rays {raw * 1e3:.1f} ms; render / raw = {render / raw:.2f}")


if __name__ == "__main__":
    main()
