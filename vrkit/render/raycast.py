"""First-hit and occlusion ray queries on triangle meshes: Embree when present, numpy otherwise.

The Embree backend calls ``embreex`` (the binding trimesh's ``RayMeshIntersector`` wraps)
directly, with the mesh re-centred on its bounding box so float32 keeps millimetres over a
town, and reads distances and barycentrics from Embree's own hit records. Without embreex the
numpy backend uses trimesh's numpy intersector (when rtree is installed, which it needs) or
brute force, and gives the same numbers in float64.
"""

from __future__ import annotations

import importlib.util
import os
import warnings

import numpy as np

__all__ = ["Intersector", "has_embree", "triangle_hit"]

try:  # embreex is an optional extra; the numpy fallback keeps vrkit working without it
    from embreex import rtcore as _rtcore
    from embreex import rtcore_scene as _rtcore_scene
    from embreex.mesh_construction import TriangleMesh as _TriangleMesh

    _HAS_EMBREE = True
except ImportError:  # pragma: no cover - depends on the environment
    _HAS_EMBREE = False


_DEVICE: tuple[int, object] | None = None


def _device():
    """The process's Embree device (a forked child gets its own: the parent's threads are gone)."""
    global _DEVICE
    if _DEVICE is None or _DEVICE[0] != os.getpid():
        _DEVICE = (os.getpid(), _rtcore.EmbreeDevice())
    return _DEVICE[1]


def has_embree() -> bool:
    """True when the compiled Embree intersector is available."""
    return _HAS_EMBREE


def triangle_hit(v0: np.ndarray, e1: np.ndarray, e2: np.ndarray, o: np.ndarray, d: np.ndarray):
    """Möller-Trumbore for ray ``k`` against triangle ``k``: ``(t, b1, b2)``, each ``[N]``.

    Args:
        v0, e1, e2: ``[N, 3]`` first vertex and the two edges ``v1 - v0``, ``v2 - v0``.
        o, d: ``[N, 3]`` ray origins and directions.

    Returns:
        distance ``t`` along ``d`` (in units of ``|d|``) and barycentrics of ``v1`` and ``v2``;
        ``t`` is ``inf`` where the ray misses the triangle or runs parallel to it.
    """
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = o - v0
    b1 = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    b2 = np.einsum("ij,ij->i", d, q) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    eps = 1e-6
    ok &= (b1 >= -eps) & (b2 >= -eps) & (b1 + b2 <= 1 + eps) & (t > 0)
    return np.where(ok, t, np.inf), b1, b2


class Intersector:
    """Ray queries on one triangle mesh.

    Args:
        vertices: ``[V, 3]`` positions.
        faces: ``[F, 3]`` vertex indices.
        backend: ``"embree"``, ``"numpy"`` or ``"auto"`` (Embree when installed).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, backend: str = "auto") -> None:
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        tri = self.vertices[self.faces]
        self.v0 = np.ascontiguousarray(tri[:, 0])
        self.e1 = np.ascontiguousarray(tri[:, 1] - tri[:, 0])
        self.e2 = np.ascontiguousarray(tri[:, 2] - tri[:, 0])
        if backend == "auto":
            backend = "embree" if _HAS_EMBREE else "numpy"
        if backend == "embree" and not _HAS_EMBREE:
            raise ImportError("the embree backend needs embreex: pip install 'vrkit[embree]'")
        if backend not in ("embree", "numpy"):
            raise ValueError(f"unknown ray-casting backend {backend!r}; expected 'auto', 'embree' or 'numpy'")
        self.backend = backend
        self._embree = None
        self._centre = np.zeros(3)
        if backend == "embree" and len(self.faces):
            lo, hi = self.vertices.min(0), self.vertices.max(0)
            self._centre = 0.5 * (lo + hi)
            # One Embree device per process: a device per scene starts its own threads, and
            # hundreds of them (one per labelled object) exhaust the process.
            self._embree = _rtcore_scene.EmbreeScene(_device())
            # Keep the buffers alive as long as the scene, whatever the binding does with them.
            self._buffers = ((self.vertices - self._centre).astype(np.float32), self.faces.astype(np.int32))
            _TriangleMesh(self._embree, *self._buffers)
        self._trimesh = None
        if backend == "numpy" and len(self.faces) > 64 and importlib.util.find_spec("rtree") is not None:
            # trimesh's numpy intersector (it needs rtree for its triangle tree) beats brute force
            # on anything but tiny meshes.
            import trimesh
            from trimesh.ray.ray_triangle import RayMeshIntersector

            self._trimesh = RayMeshIntersector(trimesh.Trimesh(self.vertices, self.faces, process=False, validate=False))
        elif backend == "numpy" and len(self.faces) > 20000:
            warnings.warn(f"brute-force numpy ray casting on {len(self.faces)} triangles is slow; install embreex (or rtree)", stacklevel=2)

    @property
    def num_faces(self) -> int:
        return len(self.faces)

    def _rays32(self, o: np.ndarray, d: np.ndarray):
        return (np.asarray(o, dtype=np.float64) - self._centre).astype(np.float32), np.ascontiguousarray(d, dtype=np.float32)

    @property
    def compiled(self) -> bool:
        """True when queries go to Embree (and the ``*_f32`` fast paths apply)."""
        return self._embree is not None

    def origin_f32(self, point: np.ndarray, n: int) -> np.ndarray:
        """``[n, 3]`` float32 copies of one ray origin in Embree's re-centred frame.

        Rays that share an origin (a camera's) are converted once instead of per ray; the
        values are those :meth:`first` computes row by row."""
        out = np.empty((n, 3), np.float32)
        out[:] = (np.asarray(point, dtype=np.float64) - self._centre).astype(np.float32)
        return out

    def first_f32(self, o32: np.ndarray, d32: np.ndarray):
        """:meth:`first` on rays already in float32, origins from :meth:`origin_f32` (Embree only)."""
        n = len(o32)
        if n == 0:
            return np.full(n, -1, dtype=np.int64), np.full(n, np.inf, np.float32), np.zeros(n, np.float32), np.zeros(n, np.float32)
        res = self._embree.run(o32, d32, output=1)
        # Embree reports a miss as primID -1 (its invalid id read as int32).
        tri = res["primID"].astype(np.int64)
        t = res["tfar"]
        t[tri < 0] = np.inf
        return tri, t, res["u"], res["v"]

    def occluded_f32(self, o32: np.ndarray, d32: np.ndarray) -> np.ndarray:
        """:meth:`occluded` on rays already in float32 and re-centred (Embree only)."""
        if len(o32) == 0:
            return np.zeros(0, dtype=bool)
        return np.asarray(self._embree.run(o32, d32, query="OCCLUDED")) >= 0

    def first_index(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Index of the first triangle each ray hits, ``[N]`` int (-1 for a miss); ``d`` unit."""
        if len(o) == 0 or self.num_faces == 0:
            return np.full(len(o), -1, dtype=np.int64)
        if self._embree is not None:
            return np.asarray(self._embree.run(*self._rays32(o, d)), dtype=np.int64)
        return self._numpy_first(o, d)[0]

    def first(self, o: np.ndarray, d: np.ndarray):
        """First hits: ``(tri [N] int, t [N], b1 [N], b2 [N])``; ``tri = -1`` and ``t = inf`` on a miss.

        ``b1``, ``b2`` are the barycentric weights of the triangle's second and third vertex.
        """
        n = len(o)
        if n == 0 or self.num_faces == 0:
            return np.full(n, -1, dtype=np.int64), np.full(n, np.inf), np.zeros(n), np.zeros(n)
        if self._embree is None:
            return self._numpy_first(o, d)
        res = self._embree.run(*self._rays32(o, d), output=1)
        tri = np.asarray(res["primID"], dtype=np.int64)
        miss = tri < 0
        tri[miss] = -1
        t = np.where(miss, np.inf, res["tfar"])
        return tri, t, res["u"], res["v"]

    def occluded(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """True where the ray hits anything, ``[N]`` bool."""
        if len(o) == 0 or self.num_faces == 0:
            return np.zeros(len(o), dtype=bool)
        if self._embree is not None:
            return np.asarray(self._embree.run(*self._rays32(o, d), query="OCCLUDED")) >= 0
        return self._numpy_first(o, d)[0] >= 0

    def _numpy_first(self, o: np.ndarray, d: np.ndarray, block: int = 2_000_000):
        """trimesh's intersector when usable, else brute force over all triangles in blocks
        that keep memory bounded; distances and barycentrics exact in float64 either way."""
        n, f = len(o), self.num_faces
        if self._trimesh is not None:
            tri = np.asarray(self._trimesh.intersects_first(o, d), dtype=np.int64)
            t, b1, b2 = np.full(n, np.inf), np.zeros(n), np.zeros(n)
            hit = np.nonzero(tri >= 0)[0]
            if len(hit):
                k = tri[hit]
                t[hit], b1[hit], b2[hit] = triangle_hit(self.v0[k], self.e1[k], self.e2[k], o[hit], d[hit])
            tri[~np.isfinite(t)] = -1
            return tri, t, b1, b2
        best_t = np.full(n, np.inf)
        best_k = np.full(n, -1, dtype=np.int64)
        best_b1 = np.zeros(n)
        best_b2 = np.zeros(n)
        rays_per_block = max(1, block // max(f, 1))
        for a in range(0, n, rays_per_block):
            r = slice(a, min(n, a + rays_per_block))
            m = r.stop - r.start
            oo = np.repeat(o[r], f, axis=0)
            dd = np.repeat(d[r], f, axis=0)
            t, b1, b2 = triangle_hit(np.tile(self.v0, (m, 1)), np.tile(self.e1, (m, 1)), np.tile(self.e2, (m, 1)), oo, dd)
            t = t.reshape(m, f)
            k = np.argmin(t, axis=1)
            rows = np.arange(m)
            tk = t[rows, k]
            hit = np.isfinite(tk)
            best_t[r] = tk
            best_k[r] = np.where(hit, k, -1)
            best_b1[r] = b1.reshape(m, f)[rows, k]
            best_b2[r] = b2.reshape(m, f)[rows, k]
        return best_k, best_t, best_b1, best_b2

