"""The ray-cast renderer: RGB with sun, sky and cast shadows, depth, semantics and instances.

Static geometry is baked into one world-space BVH once per scene. Objects that move carry their
own BVH in their local frame; per frame the rays that can reach such an object (a cone or
cylinder test on its bounding sphere) are moved into its frame instead of rebuilding anything,
which keeps a frame's cost close to that of the primary rays on the static world.

Per camera the rays go to Embree in float32 once (one shared origin, directions converted once)
and shading runs only on hit pixels, gathering per-face tables with ``np.take`` and working
channel by channel (``[3, M]``): numpy is several times slower on a trailing axis of 3 and on
fancy-indexed rows. These choices keep every output bit-for-bit what the straightforward
formulation gives (``tests/test_render.py`` holds a reference render).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vrkit.render.raycast import Intersector
from vrkit.render.scene import Scene, SceneObject

__all__ = ["Renderer", "RenderResult", "Hits"]

# Lighting in linear RGB: sun irradiance and sky ambient (times 0.75 + 0.25 n_z).
_SUN = np.array([2.3, 2.2, 2.0], dtype=np.float32)
_SKY_AMBIENT = np.array([0.34, 0.38, 0.46], dtype=np.float32)
# Display-space sky: horizon and zenith colours, and the haze surfaces fade into with distance.
_SKY_HORIZON = np.array([0.78, 0.84, 0.92], dtype=np.float32)
_SKY_ZENITH = np.array([0.36, 0.55, 0.86], dtype=np.float32)
_HAZE = np.array([0.80, 0.85, 0.90], dtype=np.float32)


def _t(m: np.ndarray) -> np.ndarray:
    """``m.T`` as a contiguous array: numpy's matmul with a transposed view is ~50x slower."""
    return np.ascontiguousarray(m.T)


def _rows(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """``a[idx]`` for an index array: ``np.take`` gathers rows several times faster."""
    if a.ndim and a.strides[0] == 0 and len(a):  # one row broadcast (a camera's origins): no copy
        return np.broadcast_to(a[0], (len(idx),) + a.shape[1:])
    return np.take(a, idx, axis=0)


def _put_rows(out: np.ndarray, idx: np.ndarray, x: np.ndarray) -> None:
    """``out[idx] = x`` for rows of a C-contiguous ``out``, scattered as whole rows at once."""
    row = np.dtype((np.void, out.dtype.itemsize * out.shape[1]))
    out.view(row).reshape(-1)[idx] = np.ascontiguousarray(x, dtype=out.dtype).view(row).reshape(-1)


@dataclass
class Hits:
    """First hits of N rays. ``t`` is the distance (``inf`` on a miss); ``face`` indexes the
    renderer's face table (-1 on a miss); ``obj`` is the object slot (-1 static world, -2 miss)."""

    t: np.ndarray
    face: np.ndarray
    b1: np.ndarray
    b2: np.ndarray
    obj: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return self.face >= 0


@dataclass
class RenderResult:
    """What one rig saw at one time.

    Shapes: ``rgb [N, 3, H, W]`` float32 in [0, 1]; ``depth [N, H, W]`` float32 metres along each
    camera's optical axis (0 for sky); ``semantic``, ``instance`` ``[N, H, W]`` int64 (0 for none).
    ``visible_pixels`` / ``unoccluded_pixels`` count, per instance id over all cameras, the pixels
    where the object is the first hit / where a ray would hit it if nothing stood in front.
    """

    rgb: np.ndarray
    depth: np.ndarray
    semantic: np.ndarray
    instance: np.ndarray
    visible_pixels: dict[int, int] = field(default_factory=dict)
    unoccluded_pixels: dict[int, int] = field(default_factory=dict)

    def visibility(self, instance: int) -> float:
        """Visible fraction of ``instance`` in [0, 1] (0 when no camera sees it)."""
        total = self.unoccluded_pixels.get(instance, 0)
        return min(1.0, self.visible_pixels.get(instance, 0) / total) if total else 0.0


class _Proto:
    """A mesh with its own BVH, shared by every object that uses the same mesh."""

    def __init__(self, obj: SceneObject, offset: int, backend: str) -> None:
        self.mesh = obj.mesh
        self.offset = offset
        self.bvh = Intersector(obj.mesh.vertices, obj.mesh.faces, backend)
        lo, hi = obj.mesh.bounds()
        self.centre = 0.5 * (lo + hi)
        self.radius = float(np.linalg.norm(hi - lo) / 2) + 1e-3


class Renderer:
    """Renders a :class:`~vrkit.render.scene.Scene` from any rig at any time.

    Args:
        scene: the scene.
        backend: ray-casting backend, ``"auto"`` (Embree when installed), ``"embree"``, ``"numpy"``.
        shadows: cast shadow rays towards the sun.
        texture_size: textures are resampled to this square size (with mip levels).
        max_distance: objects whose bounding sphere starts farther than this are not traced.

    Example:
        >>> from vrkit.render.scene import Mesh, Scene, SceneObject
        >>> ground = Mesh([[-50, -50, 0], [50, -50, 0], [50, 50, 0], [-50, 50, 0]], [[0, 1, 2], [0, 2, 3]])
        >>> r = Renderer(Scene([SceneObject("ground", ground, semantic="road")]))
        >>> hits = r.cast(np.array([[0.0, 0.0, 2.0]]), np.array([[0.0, 0.0, -1.0]]))
        >>> float(hits.t[0])
        2.0
    """

    def __init__(
        self,
        scene: Scene,
        *,
        backend: str = "auto",
        shadows: bool = True,
        texture_size: int = 256,
        max_distance: float = 250.0,
    ) -> None:
        self.scene = scene
        self.shadows = shadows
        self.max_distance = float(max_distance)
        classes = scene.classes
        cls_id = {name: k + 1 for k, name in enumerate(classes)}

        static = [o for o in scene.objects if o.track.is_static and o.instance == 0]
        self._things = [o for o in scene.objects if o.track.is_static and o.instance > 0]
        self._movers = [o for o in scene.objects if not o.track.is_static]

        # Face table: the static world first, then one block per prototype mesh.
        parts = []
        verts, faces, vcount = [], [], 0
        for o in static + self._things:
            m = o.track.matrices[0]
            verts.append(o.mesh.vertices @ m[:3, :3].T + m[:3, 3])
            faces.append(o.mesh.faces + vcount)
            vcount += len(o.mesh.vertices)
            parts.append((o, m, cls_id.get(o.semantic, 0), o.instance))
        self._static_faces = int(sum(len(f) for f in faces))
        v = np.concatenate(verts) if verts else np.zeros((0, 3))
        f = np.concatenate(faces) if faces else np.zeros((0, 3), dtype=np.int64)
        self._static = Intersector(v, f, backend)
        self._protos: dict[int, _Proto] = {}
        offset = self._static_faces
        for o in self._movers:
            if id(o.mesh) not in self._protos:
                self._protos[id(o.mesh)] = _Proto(o, offset, backend)
                offset += o.mesh.num_faces
                parts.append((o, np.eye(4), 0, 0))
        # Static labelled objects are traced in the static world; their own BVH (in the world
        # frame) only counts the pixels they would cover unoccluded, for visibility. Built when
        # first seen: a town holds hundreds of them, and a scene's frames see a few dozen.
        self._backend = backend
        self._thing_bvh: dict[int, Intersector] = {}
        self._thing_sphere = np.zeros((len(self._things), 4))
        for k, o in enumerate(self._things):
            wv = self._thing_vertices(k)
            lo, hi = (wv.min(0), wv.max(0)) if len(wv) else (np.zeros(3), np.zeros(3))
            self._thing_sphere[k] = (*(0.5 * (lo + hi)), np.linalg.norm(hi - lo) / 2 + 1e-3)
        self._thing_index = {o.instance: k for k, o in enumerate(self._things)}
        self._build_face_table(parts, cls_id)
        self._slots = self._movers  # object slot k -> moving object
        self._slot_cls = np.array([cls_id.get(o.semantic, 0) for o in self._slots] + [0], dtype=np.int64)
        self._slot_inst = np.array([o.instance for o in self._slots] + [0], dtype=np.int64)
        self._build_textures(texture_size)
        self._ray_cache: dict = {}

    # -- set-up ---------------------------------------------------------------------------------

    def _thing_vertices(self, k: int) -> np.ndarray:
        o = self._things[k]
        m = o.track.matrices[0]
        return o.mesh.vertices @ m[:3, :3].T + m[:3, 3]

    def _thing(self, k: int) -> Intersector:
        """The world-frame BVH of static labelled object ``k``, built on first use."""
        bvh = self._thing_bvh.get(k)
        if bvh is None:
            bvh = self._thing_bvh[k] = Intersector(self._thing_vertices(k), self._things[k].mesh.faces, self._backend)
        return bvh

    def _build_face_table(self, parts, cls_id) -> None:
        normals, colors, uvs, tex, cls, inst, density = [], [], [], [], [], [], []
        for o, m, c, i in parts:
            mesh = o.mesh
            tri = mesh.vertices[mesh.faces] @ m[:3, :3].T
            n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            area = np.linalg.norm(n, axis=1)
            normals.append(n / np.maximum(area, 1e-12)[:, None])
            colors.append(mesh.colors)
            has_tex = mesh.uvs is not None and 0 <= mesh.texture < len(self.scene.textures)
            if has_tex:
                uv = mesh.uvs.astype(np.float64)
                a, b = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
                uv_area = np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
                density.append(np.sqrt(uv_area / np.maximum(area, 1e-12)))
                uvs.append(mesh.uvs)
            else:
                density.append(np.zeros(mesh.num_faces))
                uvs.append(np.zeros((mesh.num_faces, 3, 2), np.float32))
            tex.append(np.full(mesh.num_faces, mesh.texture + 1 if has_tex else 0, dtype=np.int64))
            cls.append(np.full(mesh.num_faces, c, dtype=np.int64))
            inst.append(np.full(mesh.num_faces, i, dtype=np.int64))
        cat = lambda xs, shape, dt: np.concatenate(xs).astype(dt) if xs else np.zeros(shape, dt)
        self._f_normal = cat(normals, (0, 3), np.float32)
        self._f_color = cat(colors, (0, 3, 3), np.float32)
        # Most faces have one colour: shade those from a per-face table, interpolate the rest.
        self._f_albedo = self._f_color.mean(1)
        self._f_albedo_rows = np.ascontiguousarray(self._f_albedo.T)
        self._f_vary = np.abs(self._f_color - self._f_albedo[:, None]).max(axis=(1, 2)) > 1e-6 if len(self._f_color) else np.zeros(0, bool)
        self._f_uv = cat(uvs, (0, 3, 2), np.float32)
        self._f_uv_rows = np.ascontiguousarray(self._f_uv.reshape(-1, 6).T)
        self._f_tex = cat(tex, (0,), np.int64)
        # One small gather per hit says which extra shading a face needs: 1 corner colours, 2 texture.
        self._f_flags = (self._f_vary.astype(np.uint8) | (self._f_tex > 0).astype(np.uint8) << 1) if len(self._f_tex) else np.zeros(0, np.uint8)
        self._f_cls = cat(cls, (0,), np.int64)
        self._f_inst = cat(inst, (0,), np.int64)
        self._f_cls_ext = np.append(self._f_cls, 0)
        self._f_inst_ext = np.append(self._f_inst, 0)
        self._f_density = cat(density, (0,), np.float32)

    def _build_textures(self, size: int) -> None:
        import cv2

        images = [np.ones((size, size, 3), np.float32)]
        for img in self.scene.textures:
            img = np.asarray(img, dtype=np.float32)
            if img.ndim == 2:
                img = np.repeat(img[..., None], 3, -1)
            img = cv2.resize(img[..., :3], (size, size), interpolation=cv2.INTER_AREA)
            images.append(np.clip(img, 0, 1))
        levels = [np.stack(images)]
        while levels[-1].shape[1] > 1:
            a = levels[-1]
            levels.append(0.25 * (a[:, 0::2, 0::2] + a[:, 1::2, 0::2] + a[:, 0::2, 1::2] + a[:, 1::2, 1::2]))
        self._mips = levels
        self._tex_size = size
        self._mip_sizes = np.array([lv.shape[1] for lv in levels], dtype=np.int64)
        self._mip_offsets = np.cumsum([0] + [lv.shape[0] * lv.shape[1] * lv.shape[2] for lv in levels[:-1]]).astype(np.int64)
        self._mip_flat = np.ascontiguousarray(np.concatenate([lv.reshape(-1, 3) for lv in levels]), dtype=np.float32)
        self._mip_rows = np.ascontiguousarray(self._mip_flat.T)  # [3, texels]: channel rows for the shader

    # -- ray queries ----------------------------------------------------------------------------

    def _object_poses(self, time: float):
        poses = [o.track.at(time) for o in self._slots]
        inv = []
        for p in poses:  # rigid: the inverse is the transpose, no general inversion needed
            q = np.eye(4)
            q[:3, :3] = p[:3, :3].T
            q[:3, 3] = -p[:3, :3].T @ p[:3, 3]
            inv.append(q)
        protos = [self._protos[id(o.mesh)] for o in self._slots]
        centres = np.array([p[:3, :3] @ pr.centre + p[:3, 3] for p, pr in zip(poses, protos)]).reshape(-1, 3)
        radii = np.array([pr.radius for pr in protos])
        return poses, inv, protos, centres, radii

    def cast(self, o: np.ndarray, d: np.ndarray, time: float = 0.0, *, grid: tuple[int, int] | None = None, _poses=None, _counts=None, _tiles=None) -> Hits:
        """First hits of rays ``o, d [N, 3]`` (world frame, ``d`` unit) at ``time``.

        Rays are assumed to share (roughly) one origin, as a camera's or a lidar's do; the
        origin ``o[0]`` is used to decide which objects they can reach. ``grid = (H, W)`` says
        the rays form an image-like grid (row-major), which makes that decision cheaper.
        """
        o = np.ascontiguousarray(o, dtype=np.float64)
        d = np.ascontiguousarray(d, dtype=np.float64)
        return self._trace(o, d, None, None, time, grid, _poses, _counts, _tiles)

    def _trace(self, o, d, d32, eye, time, grid, poses, counts, tiles) -> Hits:
        """:meth:`cast` with the float32 directions ``d32`` already made (or None) and, when all
        rays start at one point ``eye [3]``, that point: then ``o`` is only read through it."""
        n = len(d)
        if d32 is None:
            d32 = d.astype(np.float32)
        if self._static.compiled:
            o32 = self._static.origin_f32(eye, n) if eye is not None else (o - self._static._centre).astype(np.float32)
            tri, t, b1, b2 = self._static.first_f32(o32, d32)
        else:
            tri, t, b1, b2 = self._static.first(o if eye is None else np.broadcast_to(eye, d.shape), d)
        face = tri
        obj = np.where(tri >= 0, -1, -2)
        if not self._slots or n == 0:
            return Hits(t, face, b1, b2, obj)
        poses, inv, protos, centres, radii = poses or self._object_poses(time)
        for k, sel in self._reach(o[0] if eye is None else eye, d, centres, radii, grid, tiles):
            iv = inv[k]
            rot = _t(iv[:3, :3])
            bvh = protos[k].bvh
            ld = _rows(d, sel) @ rot
            if bvh.compiled and eye is not None:
                ktri, kt, kb1, kb2 = bvh.first_f32(bvh.origin_f32(eye[None] @ rot + iv[:3, 3], len(sel)), ld.astype(np.float32))
            else:
                lo = (_rows(o, sel) if eye is None else np.broadcast_to(eye, ld.shape)) @ rot + iv[:3, 3]
                ktri, kt, kb1, kb2 = bvh.first(lo, ld)
            got = ktri >= 0
            if counts is not None:
                counts[k] = counts.get(k, 0) + int(np.count_nonzero(got))
            win = got & (kt < t[sel])
            idx = sel[win]
            t[idx], b1[idx], b2[idx] = kt[win], kb1[win], kb2[win]
            face[idx] = ktri[win] + protos[k].offset
            obj[idx] = k
        return Hits(t, face, b1, b2, obj)

    def _tiles(self, d: np.ndarray, grid: tuple[int, int]):
        """Tiles of a ray grid: ``(ray indices [T, P], unit mean direction [T, 3], half-angle [T])``."""
        tiles = self._tile_index(grid)
        dpad = np.concatenate([d, np.zeros((1, 3))])
        members = _rows(dpad, tiles)  # [T, P, 3]; padding rows are zero
        mean = members.sum(1)
        mean /= np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-12)
        dots = np.einsum("tpi,ti->tp", members, mean)
        dots = np.where(np.abs(members).sum(-1) > 0, dots, 1.0)
        return tiles, mean, np.arccos(np.clip(dots.min(1), -1, 1))

    def _reach(self, eye: np.ndarray, d: np.ndarray, centres: np.ndarray, radii: np.ndarray, grid, tiles=None):
        """``[(sphere index, indices of the rays that can reach it)]`` for rays from ``eye``.

        ``tiles`` (from :meth:`_tiles`, possibly rotated) saves recomputing them per query."""
        if tiles is None and (grid is None or grid[0] * grid[1] != len(d) or len(d) < 256):
            near, reach = self._cone(eye, d, centres, radii)
            return [(k, sel) for k, row in zip(near, reach) if len((sel := np.nonzero(row)[0]))]
        tiles, mean, tile_half = tiles if tiles is not None else self._tiles(d, grid)
        rel = centres - eye
        dist = np.linalg.norm(rel, axis=1)
        near = np.nonzero(dist - radii < self.max_distance)[0]
        out = []
        if len(near) == 0:
            return out
        axis = rel[near] / np.maximum(dist[near], 1e-9)[:, None]
        inside = dist[near] <= radii[near]
        half = np.where(inside, np.pi, np.arcsin(np.clip(radii[near] / np.maximum(dist[near], 1e-9), 0, 1)))
        ang = np.arccos(np.clip(axis @ _t(mean), -1, 1))  # [S, T]
        hit_tiles = ang <= half[:, None] + tile_half[None] + 1e-4
        for row, k in enumerate(near):
            ts = np.nonzero(hit_tiles[row])[0]
            if len(ts) == 0:
                continue
            sel = tiles[ts].reshape(-1)
            sel = sel[sel < len(d)]
            if not inside[row]:
                sel = sel[_rows(d, sel) @ axis[row] >= np.cos(half[row]) - 1e-4]
            if len(sel):
                out.append((k, sel))
        return out

    def _tile_index(self, grid: tuple[int, int], size: int = 8) -> np.ndarray:
        """``[T, size * size]`` ray indices of each tile of a row-major grid (``H * W`` pads)."""
        key = ("tiles", grid, size)
        if key not in self._ray_cache:
            h, w = grid
            hp, wp = -(-h // size) * size, -(-w // size) * size
            idx = np.full((hp, wp), h * w, dtype=np.int64)
            idx[:h, :w] = np.arange(h * w).reshape(h, w)
            self._ray_cache[key] = idx.reshape(hp // size, size, wp // size, size).transpose(0, 2, 1, 3).reshape(-1, size * size)
        return self._ray_cache[key]

    def _cone(self, eye: np.ndarray, d: np.ndarray, centres: np.ndarray, radii: np.ndarray):
        """Which rays from ``eye`` can reach which spheres: ``(near [S'], reach [S', N] bool)``."""
        rel = centres - eye
        dist = np.linalg.norm(rel, axis=1)
        near = np.nonzero(dist - radii < self.max_distance)[0]
        if len(near) == 0:
            return near, np.zeros((0, len(d)), dtype=bool)
        # Ray k can reach sphere s when angle(d_k, c_s - eye) <= asin(r_s / |c_s - eye|).
        axis = rel[near] / np.maximum(dist[near], 1e-9)[:, None]
        cos_half = np.sqrt(np.clip(1 - (radii[near] / np.maximum(dist[near], 1e-9)) ** 2, 0, 1))
        cos_half = np.where(dist[near] <= radii[near], -2.0, cos_half) - 1e-4
        # Spheres no ray can reach (behind the camera, outside its view) are dropped before the
        # full test: the camera's rays all lie within a cone around their mean direction.
        if len(d) > 64:
            mean = d.mean(0)
            mean /= max(np.linalg.norm(mean), 1e-9)
            spread = float(np.arccos(np.clip((d @ mean).min(), -1, 1)))
            ang = np.arccos(np.clip(axis @ mean, -1, 1))
            half = np.arccos(np.clip(cos_half, -1, 1))
            ok = ang <= spread + half + 1e-3
            near, axis, cos_half = near[ok], axis[ok], cos_half[ok]
            if len(near) == 0:
                return near, np.zeros((0, len(d)), dtype=bool)
        reach = (axis.astype(np.float32) @ _t(d.astype(np.float32))) >= cos_half.astype(np.float32)[:, None]
        return near, reach

    def _count_things(self, o: np.ndarray, d: np.ndarray, inst: np.ndarray, counts: dict[int, int], grid=None, tiles=None, seen_ids=None) -> None:
        """Add, for each static labelled object seen by these rays, the pixels it would cover alone.

        ``seen_ids``: the sorted positive ids in ``inst``, when the caller has them."""
        if seen_ids is None:
            seen_ids = self._instance_counts(inst)[0]
        seen = [self._thing_index[i] for i in seen_ids.tolist() if i in self._thing_index]
        if not seen:
            return
        sph = self._thing_sphere[seen]
        for j, sel in self._reach(o[0], d, sph[:, :3], sph[:, 3], grid, tiles):
            i = int(self._things[seen[j]].instance)
            # Rays that see the object need no test; the others are tested against it alone
            # (a sample of many: a visible fraction needs no full-resolution count).
            own = inst[sel] == i
            rest = sel[~own]
            stride = max(1, len(rest) // 1024)
            some = rest[::stride]
            hit = self._thing(seen[j]).occluded(_rows(o, some), _rows(d, some))
            counts[i] = counts.get(i, 0) + int(own.sum()) + stride * int(hit.sum())

    def _sun_basis(self, s: np.ndarray) -> np.ndarray:
        """``[3, 3]`` float32 columns: two axes of the plane perpendicular to ``s``, then ``s``."""
        key = ("sun_basis", tuple(np.asarray(s, dtype=np.float64).tolist()))
        if key not in self._ray_cache:
            # Parallel rays: compare positions in the plane perpendicular to the sun.
            e1 = np.cross(s, [0.0, 0.0, 1.0] if abs(s[2]) < 0.9 else [1.0, 0.0, 0.0])
            e1 /= np.linalg.norm(e1)
            e2 = np.cross(s, e1)
            self._ray_cache[key] = np.stack([e1, e2, s], 1).astype(np.float32)
        return self._ray_cache[key]

    def _occluded(self, p: np.ndarray, s: np.ndarray, poses) -> np.ndarray:
        """Shadow test: does the ray from each point ``p [M, 3]`` towards the sun ``s`` hit anything?"""
        if self._static.compiled:
            sd = np.empty(p.shape, np.float32)
            sd[:] = s.astype(np.float32)
            o32 = np.empty(p.shape, np.float32)
            for c in range(3):  # column by column: numpy is slow on a trailing axis of 3
                o32[:, c] = p[:, c] - self._static._centre[c]
            occ = self._static.occluded_f32(o32, sd)
        else:
            occ = self._static.occluded(p, np.broadcast_to(s, p.shape))
        if not self._slots or len(p) == 0:
            return occ
        _, inv, protos, centres, radii = poses
        basis = self._sun_basis(s)
        pp = p.astype(np.float32) @ basis
        cc = centres.astype(np.float32) @ basis
        # Points bucketed along one plane axis (a radix sort of small ints, far cheaper than a
        # float sort): each object then looks at the slice of buckets its disk covers.
        x0 = float(pp[:, 0].min())
        width = max((float(pp[:, 0].max()) - x0) / 30000.0, 0.5)
        buckets = ((pp[:, 0] - x0) / width).astype(np.int16)
        order = np.argsort(buckets, kind="stable")
        xs = buckets[order]
        # Which buckets each object's disk covers, for all objects at once; most see no point.
        r32 = radii.astype(np.float32)
        lo_b = np.floor((cc[:, 0] - r32 - x0) / width)
        hi_b = np.floor((cc[:, 0] + r32 - x0) / width)
        first = np.searchsorted(xs, np.maximum(lo_b, 0))
        last = np.searchsorted(xs, np.minimum(hi_b, 32767), side="right")
        for k in np.flatnonzero((hi_b >= 0) & (lo_b <= 32767) & (first < last)).tolist():
            r, c = r32[k], cc[k]
            sel = order[first[k]:last[k]]
            q = _rows(pp, sel)
            sel = sel[((q[:, 0] - c[0]) ** 2 + (q[:, 1] - c[1]) ** 2 <= r * r) & (q[:, 2] <= c[2] + r) & ~occ[sel]]
            if len(sel) == 0:
                continue
            iv = inv[k]
            lo_ = _rows(p, sel) @ _t(iv[:3, :3]) + iv[:3, 3]
            ld = np.broadcast_to(iv[:3, :3] @ s, lo_.shape)
            occ[sel] |= protos[k].bvh.occluded(lo_, np.ascontiguousarray(ld))
        return occ

    # -- cameras --------------------------------------------------------------------------------

    def camera_rays(self, camera) -> tuple[np.ndarray, float, np.ndarray]:
        """Unit rays of every pixel in the camera frame (OpenCV), ``[H * W, 3]``, the mean angle
        between neighbouring pixels (rad) and which pixels see through the lens ``[H * W]``.
        Cached per camera model and size."""
        key = (camera.model, camera.width, camera.height)
        try:
            return self._ray_cache[key]
        except (KeyError, TypeError):
            pass
        import torch

        uv = camera.pixel_grid(torch.float64)
        rays = camera.model.unproject(uv).reshape(camera.height, camera.width, 3).numpy()
        rays = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
        # Pixels outside a fisheye's field of view get no ray: a zero direction never hits.
        rays[~camera.fov_mask().numpy()] = 0.0
        if camera.width > 1:
            dots = (rays[:, 1:] * rays[:, :-1]).sum(-1)
            step = float(np.arccos(np.clip(dots[dots > 0], -1, 1)).mean()) if (dots > 0).any() else 1e-3
        else:
            step = 1e-3
        flat = np.ascontiguousarray(rays.reshape(-1, 3))
        value = (flat, max(step, 1e-6), np.any(flat != 0, axis=1))
        try:
            self._ray_cache[key] = value
        except TypeError:
            pass
        return value

    def render(self, rig, time: float = 0.0, world_T_ego: np.ndarray | None = None) -> RenderResult:
        """Render every camera of ``rig`` at ``time``.

        Args:
            rig: a :class:`vrkit.rig.RigSpec` (or any object with ``cameras``).
            time: scene time in seconds (moves objects that have tracks).
            world_T_ego: the ego pose; defaults to the scene's ego track at ``time`` (identity
                when the scene has none).
        """
        if world_T_ego is None:
            world_T_ego = self.scene.ego.at(time) if self.scene.ego is not None else np.eye(4)
        poses = self._object_poses(time) if self._slots else None
        counts: dict[int, int] = {}
        things: dict[int, int] = {}
        visible: dict[int, int] = {}
        outs = []
        for cam in rig.cameras:
            rays_cam, step, valid = self.camera_rays(cam)
            w_T_c = world_T_ego @ np.asarray(cam.sensor_to_ego, dtype=np.float64)
            d = rays_cam @ _t(w_T_c[:3, :3])
            # float32 directions once per camera: Embree, shading and the movers all read them.
            d32 = d.astype(np.float32)
            eye = np.ascontiguousarray(w_T_c[:3, 3])
            o = np.broadcast_to(eye, d.shape)
            grid = (cam.height, cam.width)
            tiles = None
            if valid.all():
                # Tiles of the camera's rays, in the camera frame once, rotated per frame.
                key = ("cam_tiles", cam.model, cam.width, cam.height)
                if key not in self._ray_cache:
                    self._ray_cache[key] = self._tiles(rays_cam, grid)
                index, mean_cam, half = self._ray_cache[key]
                tiles = (index, mean_cam @ _t(w_T_c[:3, :3]), half)
                hits = self._trace(o, d, d32, eye, time, grid, poses, counts, tiles)
            else:
                dv = d[valid]
                sub = self._trace(np.broadcast_to(eye, dv.shape), dv, d32[valid], eye, time, None, poses, counts, None)
                hits = Hits(np.full(len(d), np.inf), np.full(len(d), -1), np.zeros(len(d)), np.zeros(len(d)), np.full(len(d), -2))
                for name in ("t", "face", "b1", "b2", "obj"):
                    getattr(hits, name)[valid] = getattr(sub, name)
            hit_idx = np.flatnonzero(hits.face >= 0)
            rgb = self._shade(hits, hit_idx, eye, d, d32, step, poses)
            if not valid.all():
                rgb[:, ~valid] = 0.0
            depth = np.zeros(len(d), np.float32)
            # z along the optical axis; a fisheye ray at or past 90 degrees has none (0).
            depth[hit_idx] = np.maximum(hits.t[hit_idx] * np.take(rays_cam[:, 2], hit_idx), 0.0)
            sem, inst = self.labels(hits)
            h, w = cam.height, cam.width
            ids, n_px = self._instance_counts(inst)
            for i, c in zip(ids.tolist(), n_px.tolist()):
                visible[i] = visible.get(i, 0) + c
            self._count_things(o, d, inst, things, grid, tiles, seen_ids=ids)
            outs.append((rgb.reshape(3, h, w), depth.reshape(h, w), sem.reshape(h, w), inst.reshape(h, w)))
        unoccluded: dict[int, int] = dict(things)
        for k, c in counts.items():
            i = int(self._slots[k].instance)
            if i > 0:
                unoccluded[i] = unoccluded.get(i, 0) + c
        return RenderResult(
            rgb=np.stack([x[0] for x in outs]),
            depth=np.stack([x[1] for x in outs]),
            semantic=np.stack([x[2] for x in outs]),
            instance=np.stack([x[3] for x in outs]),
            visible_pixels=visible,
            unoccluded_pixels=unoccluded,
        )

    # -- shading --------------------------------------------------------------------------------

    def labels(self, hits: Hits) -> tuple[np.ndarray, np.ndarray]:
        """Semantic class id and instance id per ray, ``[N]`` int64 each (0 for a miss)."""
        # The tables end in a 0 entry, which a miss's face -1 reads; moving objects' faces hold
        # 0 too and take their object's labels instead.
        cls = self._f_cls_ext[hits.face]
        inst = self._f_inst_ext[hits.face]
        moving = np.flatnonzero(hits.obj >= 0)
        if len(moving):
            slot = hits.obj[moving]
            cls[moving] = self._slot_cls[slot]
            inst[moving] = self._slot_inst[slot]
        return cls, inst

    @staticmethod
    def _instance_counts(inst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Sorted positive instance ids in ``inst`` and their pixel counts."""
        if len(inst) == 0 or (top := int(inst.max())) <= 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        if top > 1 << 20 or int(inst.min()) < 0:  # ids too sparse (or odd) for a bincount
            return np.unique(inst[inst > 0], return_counts=True)
        n = np.bincount(inst)
        ids = np.flatnonzero(n[1:]) + 1
        return ids, n[ids]

    def shade(self, hits: Hits, o: np.ndarray, d: np.ndarray, pixel_angle: float, poses=None) -> np.ndarray:
        """Display RGB ``[N, 3]`` float32 in [0, 1] for rays ``o, d`` and their hits."""
        d = np.asarray(d, dtype=np.float64)
        rgb = self._shade(hits, np.flatnonzero(hits.face >= 0), np.asarray(o, dtype=np.float64), d, d.astype(np.float32), pixel_angle, poses)
        return np.ascontiguousarray(rgb.T)

    def _shade(self, hits: Hits, idx: np.ndarray, o: np.ndarray, d: np.ndarray, d32: np.ndarray, pixel_angle: float, poses) -> np.ndarray:
        """:meth:`shade` given the hit rays ``idx``, float32 directions ``d32`` and origins ``o``
        (``[N, 3]``, or ``[3]`` when all rays share one). Returns RGB channels first, ``[3, N]``:
        the per-channel passes then run over long rows (numpy is slow on a trailing axis of 3),
        and images want that layout anyway."""
        n = len(d)
        out = np.empty((3, n), np.float32)
        if len(idx) < n:
            miss = np.ones(n, bool)
            miss[idx] = False
            miss = np.flatnonzero(miss)
            sky = np.sqrt(np.clip(d[:, 2][miss], 0, 1)).astype(np.float32)
            for c in range(3):
                out[c, miss] = _SKY_HORIZON[c] + (_SKY_ZENITH[c] - _SKY_HORIZON[c]) * sky
        if len(idx) == 0:
            return out
        f = hits.face[idx]
        t = hits.t[idx].astype(np.float32, copy=False)
        b1 = hits.b1[idx].astype(np.float32, copy=False)
        b2 = hits.b2[idx].astype(np.float32, copy=False)
        albedo = np.take(self._f_albedo_rows, f, axis=1)  # [3, M]
        flags = self._f_flags[f]
        vary = np.flatnonzero(flags & 1)
        if len(vary):
            col = _rows(self._f_color, f[vary])
            w1, w2 = b1[vary, None], b2[vary, None]
            albedo[:, vary] = ((1 - w1 - w2) * col[:, 0] + w1 * col[:, 1] + w2 * col[:, 2]).T
        textured = np.flatnonzero(flags & 2)
        if len(textured):
            ft = f[textured]
            albedo[:, textured] *= self._sample(ft, self._f_tex[ft], b1[textured], b2[textured], t[textured], pixel_angle)
        normal = _rows(self._f_normal, f)
        slot = hits.obj[idx]
        moving = np.flatnonzero(slot >= 0)
        if len(moving) and poses is not None:
            # Local normals of moving objects into the world, one rotation per object.
            order = moving[np.argsort(slot[moving], kind="stable")]
            ks, starts = np.unique(slot[order], return_index=True)
            for k, a, b in zip(ks, starts, list(starts[1:]) + [len(order)]):
                rows = order[a:b]
                _put_rows(normal, rows, _rows(normal, rows) @ _t(poses[0][k][:3, :3]).astype(np.float32))
        dd = _rows(d32, idx)
        # Face the normal towards the camera: an exact sign flip, column by column.
        sign = np.where(np.einsum("ij,ij->i", normal, dd) > 0, np.float32(-1), np.float32(1))
        for c in range(3):
            normal[:, c] *= sign
        s = self.scene.sun.astype(np.float32)
        cos_sun = np.maximum(normal @ s, 0)
        direct = cos_sun > 0
        if self.shadows:
            lit_idx = np.flatnonzero(direct)
            if len(lit_idx):
                # Start just off the surface, column by column (numpy is slow on a trailing 3).
                tl = t[lit_idx].astype(np.float64)
                rows = idx[lit_idx]
                lift = 2e-3 + 2e-4 * tl
                p = np.empty((len(rows), 3))
                for c in range(3):
                    start = np.take(o[:, c], rows) if o.ndim == 2 else o[c]
                    p[:, c] = start + np.take(d[:, c], rows) * tl + np.take(normal[:, c], lit_idx) * lift
                occ = self._occluded(p, self.scene.sun, poses)
                direct[lit_idx[occ]] = False
        ambient = 0.75 + 0.25 * normal[:, 2]
        sun = np.where(direct, cos_sun, 0)
        fog = np.exp(t / np.float32(-450.0))
        haze = 1 - fog
        for c in range(3):
            light = _SKY_AMBIENT[c] * ambient + sun * _SUN[c]
            # Display transform: gamma 2 (a square root) is close to sRGB and far cheaper than a power.
            out[c, idx] = np.sqrt(np.clip(albedo[c] * light, 0, 1)) * fog + _HAZE[c] * haze
        return out

    def _sample(self, f, tex, b1, b2, t, pixel_angle) -> np.ndarray:
        """Nearest-texel lookup at the mip level matching each pixel's footprint, ``[3, M]`` (channel rows)."""
        # Corner uvs as six rows (u0 v0 u1 v1 u2 v2): per-channel passes over long rows.
        uvc = np.take(self._f_uv_rows, f, axis=1)
        w0 = 1 - b1 - b2
        u = w0 * uvc[0] + b1 * uvc[2] + b2 * uvc[4]
        v = -(w0 * uvc[1] + b1 * uvc[3] + b2 * uvc[5])  # rows run down, v runs up
        texels = t * pixel_angle * self._f_density[f] * self._tex_size
        level = np.clip(np.log2(np.maximum(texels, 1e-9)), 0, len(self._mip_sizes) - 1).astype(np.int64)
        size = self._mip_sizes[level]
        fsize = size.astype(np.float32)
        x = np.minimum(((u - np.floor(u)) * fsize).astype(np.int64), size - 1)
        y = np.minimum(((v - np.floor(v)) * fsize).astype(np.int64), size - 1)
        # One gather from all levels of all textures stored flat: offset + (tex * size + y) * size + x.
        return np.take(self._mip_rows, self._mip_offsets[level] + (tex * size + y) * size + x, axis=1)

    @property
    def num_static_faces(self) -> int:
        """Triangles in the static world BVH (labelled static objects included)."""
        return self._static_faces

    @property
    def num_moving_objects(self) -> int:
        """Objects with a time-varying transform, traced in their own frames."""
        return len(self._slots)

    def primary_rays(self, rig, time: float = 0.0, world_T_ego: np.ndarray | None = None):
        """The world-frame primary rays ``(o, d)`` of every camera, concatenated ``[sum H W, 3]``."""
        if world_T_ego is None:
            world_T_ego = self.scene.ego.at(time) if self.scene.ego is not None else np.eye(4)
        os_, ds = [], []
        for cam in rig.cameras:
            rays_cam, _, _ = self.camera_rays(cam)
            w_T_c = world_T_ego @ np.asarray(cam.sensor_to_ego, dtype=np.float64)
            ds.append(rays_cam @ _t(w_T_c[:3, :3]))
            os_.append(np.broadcast_to(w_T_c[:3, 3], ds[-1].shape))
        return np.concatenate(os_), np.concatenate(ds)
