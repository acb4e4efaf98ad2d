"""Render time of a procedural town frame, against raw Embree on the same rays (wall clock).

    .venv/bin/python benchmarks/bench_render.py [--frames 30] [--town 1]

For 352x128 and 480x224 (one nuScenes front camera) it times, in wall-clock seconds
(``time.perf_counter``: Embree and numpy may use both cores, so process time misstates a frame):
- the whole render with all outputs (RGB with sun and cast shadows, depth, semantics, instances,
  visibility), ``render_arrays`` without the lidar;
- the same with the lidar and its per-camera sparse depth;
- raw Embree on the rays that render casts: the primary rays (first hit with distance and
  barycentrics, as the renderer asks) and the shadow rays of the same frame (an occlusion query),
  both on the frame's full static + moving geometry as one Embree scene, calling ``embreex``
  directly on float32 arrays made once, re-centred on the mesh's bounding box as
  ``vrkit.render.raycast.Intersector`` does: no vrkit Python in the baseline.

The shadow rays are the renderer's own: from the primary first hits on the full mesh, the points
whose face normal (turned towards the camera) faces the sun, lifted by ``2e-3 + 2e-4 t`` along it,
cast towards ``scene.sun``. Their count is checked against the rays the renderer hands to its
shadow test in one untimed render. Not counted as baseline rays (so they weigh on the render's
side): the renderer's per-object visibility samples against single-object BVHs.

Where the render's time goes: a further round of renders with vrkit's ``Intersector`` queries
timed one by one splits each frame into time inside Embree (every query the renderer makes:
primary, moving objects, shadows, visibility samples) and time outside it (ray set-up, cone
tests, shading, texture, labels, visibility counts, boxes), so the ratio shows how much of the
overhead is vrkit's own numpy work.

The render and the raw calls take turns call by call, so a busy machine slows them alike; it prints
the median and min-max over those rounds, the ratio render / raw (per round: median and range),
and verdicts against the targets on a 2-core machine: >= 30 frames/s at 352x128, and
render <= 1.5x raw Embree on the same rays (issue 17), judged on the median ratio.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

TARGET_RATIO = 1.5
TARGET_FPS = 30.0


def _interleaved(fns: dict, repeats: int) -> dict[str, np.ndarray]:
    """Wall seconds of each call over ``repeats`` rounds after a warm-up, the functions taking
    turns so that each sees the same load."""
    times = {name: [] for name in fns}
    for fn in fns.values():
        fn()
    for _ in range(repeats):
        for name, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    return {name: np.array(ts) for name, ts in times.items()}


def _ms(ts: np.ndarray) -> str:
    return f"{np.median(ts) * 1e3:6.1f} ms [{ts.min() * 1e3:.1f}-{ts.max() * 1e3:.1f}]"


class RawEmbree:
    """The frame's full geometry as one Embree scene, queried straight through ``embreex``."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        from embreex import rtcore, rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        lo, hi = vertices.min(0), vertices.max(0)
        # Re-centred as vrkit's Intersector does, so float32 keeps the same precision over a town.
        self.centre = 0.5 * (lo + hi)
        self.scene = rtcore_scene.EmbreeScene(rtcore.EmbreeDevice())
        self._buffers = ((vertices - self.centre).astype(np.float32), faces.astype(np.int32))
        TriangleMesh(self.scene, *self._buffers)
        tri = vertices[faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self.normals = (n / np.maximum(np.linalg.norm(n, axis=1), 1e-12)[:, None]).astype(np.float32)

    def rays32(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (np.ascontiguousarray((o - self.centre).astype(np.float32)),
                np.ascontiguousarray(d, dtype=np.float32))

    def first(self, o32: np.ndarray, d32: np.ndarray) -> dict:
        return self.scene.run(o32, d32, output=1)

    def occluded(self, o32: np.ndarray, d32: np.ndarray) -> np.ndarray:
        return self.scene.run(o32, d32, query="OCCLUDED")

    def shadow_rays(self, o: np.ndarray, d: np.ndarray, sun: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The renderer's shadow rays for primary rays ``o, d``, from first hits on this mesh."""
        res = self.first(*self.rays32(o, d))
        face = np.asarray(res["primID"]).astype(np.int64)
        idx = np.flatnonzero(face >= 0)
        t = np.asarray(res["tfar"])[idx].astype(np.float64)
        normal = self.normals[face[idx]]
        d32 = d[idx].astype(np.float32)
        normal *= np.where(np.einsum("ij,ij->i", normal, d32) > 0, np.float32(-1), np.float32(1))[:, None]
        lit = normal @ sun.astype(np.float32) > 0
        idx, t, normal = idx[lit], t[lit], normal[lit]
        p = o[idx] + d[idx] * t[:, None] + normal * (2e-3 + 2e-4 * t)[:, None]
        return self.rays32(p, np.broadcast_to(sun, p.shape))


class EmbreeClock:
    """Wall time spent inside vrkit's ray queries while active (the Intersector methods wrapped)."""

    METHODS = ("first_f32", "occluded_f32", "first", "occluded", "first_index")

    def __init__(self) -> None:
        from vrkit.render.raycast import Intersector

        self.cls, self.seconds, self.calls = Intersector, 0.0, 0
        self.saved = {name: getattr(Intersector, name) for name in self.METHODS}

    def __enter__(self) -> "EmbreeClock":
        for name, fn in self.saved.items():
            setattr(self.cls, name, self._timed(fn))
        return self

    def __exit__(self, *exc) -> None:
        for name, fn in self.saved.items():
            setattr(self.cls, name, fn)

    def _timed(self, fn):
        def wrapper(*args, **kw):
            t = time.perf_counter()
            try:
                return fn(*args, **kw)
            finally:
                self.seconds += time.perf_counter() - t
                self.calls += 1
        return wrapper


def split_render(render, frames: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Per frame: wall seconds inside vrkit's ray queries and outside them, and queries per frame."""
    inside, outside, calls = [], [], 0
    with EmbreeClock() as clock:
        for _ in range(frames):
            before, n = clock.seconds, clock.calls
            t = time.perf_counter()
            render()
            total = time.perf_counter() - t
            inside.append(clock.seconds - before)
            outside.append(total - inside[-1])
            calls += clock.calls - n
    return np.array(inside), np.array(outside), calls / max(frames, 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=30, help="timed rounds per size")
    parser.add_argument("--town", type=int, default=1)
    args = parser.parse_args()
    os.environ.setdefault("VRKIT_CACHE", os.path.join(tempfile.gettempdir(), "vrkit-bench-cache"))

    from vrkit.render.frames import FrameSettings, render_arrays
    from vrkit_procedural import ProceduralWorld

    world = ProceduralWorld(frames_per_scene=20)
    frames = world.scene_frames({"town_seed": args.town, "scene_seed": 0})
    entry = frames.entries[10]
    contents, renderer = frames.loader(entry.scene)
    scene = contents.scene
    ego = scene.ego.at(entry.time)
    if not renderer.shadows:
        raise SystemExit("the renderer has shadows off; this benchmark counts shadow rays")
    print(f"town {args.town}: {renderer.num_static_faces} static triangles, {renderer.num_moving_objects} moving objects, "
          f"{sum(o.instance > 0 for o in scene.objects)} labelled objects")
    verts, faces, n = [], [], 0
    for o in scene.objects:
        m = o.track.at(entry.time)
        verts.append(o.mesh.vertices @ m[:3, :3].T + m[:3, 3])
        faces.append(o.mesh.faces + n)
        n += len(o.mesh.vertices)
    raw = RawEmbree(np.concatenate(verts), np.concatenate(faces))
    sun = np.asarray(scene.sun, dtype=np.float64)
    no_lidar = FrameSettings(lidar=False)
    with_lidar = FrameSettings(lidar=True)
    for w, h in ((352, 128), (480, 224)):
        rig = world.source_rig().resized(w, h)
        o, d = renderer.primary_rays(rig, entry.time, ego)
        po32, pd32 = raw.rays32(o, d)
        so32, sd32 = raw.shadow_rays(o, d, sun)

        # The rays the renderer itself hands to its shadow test, counted in one untimed render.
        handed = []
        occluded = renderer._occluded
        renderer._occluded = lambda p, s, poses: (handed.append(len(p)), occluded(p, s, poses))[1]
        try:
            render_arrays(renderer, rig, entry.time, ego, no_lidar)
        finally:
            del renderer._occluded

        t = _interleaved({
            "render": lambda: render_arrays(renderer, rig, entry.time, ego, no_lidar),
            "primary": lambda: raw.first(po32, pd32),
            "shadow": lambda: raw.occluded(so32, sd32),
            "lidar": lambda: render_arrays(renderer, rig, entry.time, ego, with_lidar),
        }, args.frames)
        render, lidar = t["render"], t["lidar"]
        rays = t["primary"] + t["shadow"]  # the same round's two queries: one frame's rays
        ratio = render / rays
        fps = 1 / np.median(render)
        print(f"{w}x{h}: {len(po32)} primary + {len(so32)} shadow rays (the renderer's own shadow test: "
              f"{sum(handed)}); wall clock, median [min-max] of {args.frames} interleaved rounds")
        print(f"  render                  {_ms(render)}  {fps:6.1f} frames/s")
        print(f"  render with lidar       {_ms(lidar)}  {1 / np.median(lidar):6.1f} frames/s")
        print(f"  raw Embree, same rays   {_ms(rays)}  (primary {_ms(t['primary'])}, shadow {_ms(t['shadow'])})")
        inside, outside, queries = split_render(lambda: render_arrays(renderer, rig, entry.time, ego, no_lidar), args.frames)
        print(f"  render, inside Embree   {_ms(inside)}  ({queries:.0f} queries a frame; "
              f"{np.median(inside) / np.median(rays):.2f}x the raw rays)")
        print(f"  render, outside Embree  {_ms(outside)}  ({np.median(outside) / np.median(rays):.2f}x the raw rays: "
              f"ray set-up, shading, labels, visibility, boxes)")
        verdict = f"target <= {TARGET_RATIO}x: {'met' if np.median(ratio) <= TARGET_RATIO else 'NOT met'}"
        if (w, h) == (352, 128):
            verdict += f"; target >= {TARGET_FPS:.0f} frames/s: {'met' if fps >= TARGET_FPS else 'NOT met'}"
        print(f"  render / raw            {np.median(ratio):6.2f}x [{ratio.min():.2f}-{ratio.max():.2f}]; {verdict}")


if __name__ == "__main__":
    main()
