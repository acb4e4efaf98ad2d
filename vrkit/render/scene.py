"""The scene model the ray caster renders: triangle meshes with colours, textures, labels and motion.

Every renderable source (a USD stage, the procedural world) is read into a :class:`Scene` first,
so one renderer serves them all.

Convention:
    The world frame is Z-up and in metres (readers convert other stages). ``Track`` matrices are
    ``world_T_local`` 4x4 (column vectors). Colours are linear RGB in [0, 1]; textures are
    ``[H, W, 3]`` arrays sampled at ``uv`` with ``v`` running up (USD's ``st`` convention), wrapping
    outside [0, 1]. Semantic class ids index ``Scene.classes`` plus one (0 is "nothing": sky).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vrkit.errors import DataError

__all__ = ["Mesh", "Track", "SceneObject", "Scene"]


@dataclass
class Mesh:
    """A triangle mesh in its object's local frame.

    Args:
        vertices: ``[V, 3]`` positions.
        faces: ``[F, 3]`` vertex indices.
        colors: ``[3]`` one colour, ``[F, 3]`` per face or ``[F, 3, 3]`` per face corner.
        uvs: ``[F, 3, 2]`` texture coordinates per face corner, or ``None``.
        texture: index into ``Scene.textures`` (``-1``: none), used with ``uvs``.
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray = field(default_factory=lambda: np.full(3, 0.5))
    uvs: np.ndarray | None = None
    texture: int = -1

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        self.faces = np.asarray(self.faces, dtype=np.int64).reshape(-1, 3)
        f = len(self.faces)
        if f and (self.faces.min() < 0 or self.faces.max() >= len(self.vertices)):
            raise DataError(
                f"mesh face indices must lie in [0, {len(self.vertices)}), got [{self.faces.min()}, {self.faces.max()}]"
            )
        c = np.asarray(self.colors, dtype=np.float32)
        if c.shape == (3,):
            c = np.broadcast_to(c, (f, 3, 3))
        elif c.shape == (f, 3):
            c = np.broadcast_to(c[:, None, :], (f, 3, 3))
        elif c.shape != (f, 3, 3):
            raise DataError(f"mesh colours: expected [3], [F, 3] or [F, 3, 3] with F={f}, got {list(c.shape)}")
        self.colors = np.ascontiguousarray(c)
        if self.uvs is not None:
            self.uvs = np.asarray(self.uvs, dtype=np.float32)
            if self.uvs.shape != (f, 3, 2):
                raise DataError(f"mesh uvs: expected [{f}, 3, 2], got {list(self.uvs.shape)}")

    @property
    def num_faces(self) -> int:
        return len(self.faces)

    def bounds(self) -> np.ndarray:
        """``[2, 3]`` axis-aligned min and max corner in the local frame."""
        if len(self.vertices) == 0:
            return np.zeros((2, 3))
        return np.stack([self.vertices.min(0), self.vertices.max(0)])

    @staticmethod
    def concatenate(meshes: "list[Mesh]") -> "Mesh":
        """One mesh from several that share a texture (or have none)."""
        if not meshes:
            return Mesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
        offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
        uvs = None
        if any(m.uvs is not None for m in meshes):
            uvs = np.concatenate([m.uvs if m.uvs is not None else np.zeros((m.num_faces, 3, 2), np.float32) for m in meshes])
        return Mesh(
            np.concatenate([m.vertices for m in meshes]),
            np.concatenate([m.faces + o for m, o in zip(meshes, offsets)]),
            np.concatenate([m.colors for m in meshes]),
            uvs,
            meshes[0].texture,
        )


@dataclass
class Track:
    """A rigid transform over time: ``world_T_local`` at sorted ``times`` (seconds).

    Values between samples interpolate linearly (rotation re-orthonormalised) and hold at the
    ends, as USD time samples do.
    """

    times: np.ndarray
    matrices: np.ndarray

    def __post_init__(self) -> None:
        self.times = np.asarray(self.times, dtype=np.float64).reshape(-1)
        self.matrices = np.asarray(self.matrices, dtype=np.float64).reshape(-1, 4, 4)
        if len(self.times) != len(self.matrices) or len(self.times) == 0:
            raise DataError(f"track: expected as many times as matrices (>= 1), got {len(self.times)} and {len(self.matrices)}")
        order = np.argsort(self.times, kind="stable")
        self.times, self.matrices = self.times[order], self.matrices[order]

    @classmethod
    def static(cls, matrix: np.ndarray | None = None) -> "Track":
        return cls(np.zeros(1), np.eye(4) if matrix is None else matrix)

    @property
    def is_static(self) -> bool:
        return len(self.times) == 1 or bool(np.allclose(self.matrices, self.matrices[:1], atol=1e-9))

    def at(self, t: float) -> np.ndarray:
        """``world_T_local`` at time ``t`` (4x4)."""
        if len(self.times) == 1 or t <= self.times[0]:
            return self.matrices[0].copy()
        if t >= self.times[-1]:
            return self.matrices[-1].copy()
        k = int(np.searchsorted(self.times, t, side="right")) - 1
        t0, t1 = self.times[k], self.times[k + 1]
        if t - t0 <= 1e-9 * max(1.0, abs(t0)):  # on a sample (frame times are): no blending
            return self.matrices[k].copy()
        w = (t - t0) / (t1 - t0)
        m = (1 - w) * self.matrices[k] + w * self.matrices[k + 1]
        u, _, vt = np.linalg.svd(m[:3, :3])
        m[:3, :3] = u @ vt
        m[3] = (0, 0, 0, 1)
        return m


@dataclass
class SceneObject:
    """A mesh placed in the world, with its semantic class and instance id.

    ``semantic`` is the label string (``""``: unlabelled); ``category`` is the box category it
    maps to (``vehicle.car``) or ``""`` for stuff that gets no box; ``instance`` is a positive id
    for objects that get boxes (0 otherwise).
    """

    name: str
    mesh: Mesh
    track: Track = field(default_factory=Track.static)
    semantic: str = ""
    category: str = ""
    instance: int = 0


@dataclass
class Scene:
    """Everything a frame render needs, in a Z-up metric world.

    ``ego`` is the ``world_T_ego`` track; ``times`` the frame times the source offers;
    ``textures`` the images meshes refer to; ``sun`` the unit direction towards the sun.
    """

    objects: list[SceneObject] = field(default_factory=list)
    textures: list[np.ndarray] = field(default_factory=list)
    ego: Track | None = None
    times: np.ndarray = field(default_factory=lambda: np.zeros(1))
    sun: np.ndarray = field(default_factory=lambda: np.array([0.45, 0.3, 0.84]))
    name: str = ""
    class_table: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        self.sun = np.asarray(self.sun, dtype=np.float64) / np.linalg.norm(self.sun)
        self.times = np.asarray(self.times, dtype=np.float64).reshape(-1)

    @property
    def classes(self) -> tuple[str, ...]:
        """Semantic class names: ``class_table`` first, then others in order of appearance.

        Pixel id ``k`` means ``classes[k - 1]``; 0 is nothing (sky).
        """
        seen: dict[str, None] = dict.fromkeys(self.class_table)
        for obj in self.objects:
            if obj.semantic:
                seen.setdefault(obj.semantic, None)
        return tuple(seen)

    def class_id(self, name: str) -> int:
        return self.classes.index(name) + 1 if name else 0
