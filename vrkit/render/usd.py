"""Reading a USD stage into a :class:`~vrkit.render.scene.Scene`, with its labels, ego and cameras.

This is the one path every USD source takes, stages vrkit wrote (the procedural world) and
stages it did not (Omniverse, Isaac Sim, DRIVE Sim exports).

Convention:
    Stage values are converted to vrkit's world: metres (``metersPerUnit``, fallback 0.01) and
    Z up (``upAxis``, fallback Y; a Y-up stage is turned +90 degrees about x). ``Gf.Matrix4d``
    is row-vector (translation in the last row) and is transposed on reading. USD cameras look
    down -Z with +Y up; lens and filmback values are in tenths of a scene unit, so focal length
    over aperture is unit-free. An object is the nearest prim carrying a semantic label (either
    the legacy ``semantic:<inst>:params:semanticType/semanticData`` attributes or OpenUSD's
    ``SemanticsLabelsAPI``) together with every mesh below it; unlabelled meshes are stuff. A
    prim with several class labels gets the category of the first pattern (in the mapping's
    order) that any of them matches.
"""

from __future__ import annotations

import fnmatch
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from vrkit.errors import DataError, RigError
from vrkit.render.scene import Mesh, Scene, SceneObject, Track

__all__ = ["DEFAULT_CATEGORIES", "StageContents", "boxes_at", "camera_model", "category_of", "read_stage", "semantic_label", "semantic_labels"]

#: Label string pattern -> box category. Labels already in nuScenes form pass through. For a prim
#: with several labels the first matching pattern decides, so the bare ``vehicle`` comes last:
#: ``["vehicle", "truck"]`` is a truck, ``["vehicle"]`` alone a car.
DEFAULT_CATEGORIES: Mapping[str, str] = {
    "vehicle.*": "*",
    "human.*": "*",
    "car": "vehicle.car",
    "sedan": "vehicle.car",
    "suv": "vehicle.car",
    "van": "vehicle.car",
    "taxi": "vehicle.car",
    "police": "vehicle.emergency.police",
    "ambulance": "vehicle.emergency.ambulance",
    "truck": "vehicle.truck",
    "pickup": "vehicle.truck",
    "bus": "vehicle.bus.rigid",
    "trailer": "vehicle.trailer",
    "construction*": "vehicle.construction",
    "motorcycle": "vehicle.motorcycle",
    "motorbike": "vehicle.motorcycle",
    "bicycle": "vehicle.bicycle",
    "person": "human.pedestrian.adult",
    "pedestrian": "human.pedestrian.adult",
    "rider": "human.pedestrian.adult",
    # nuScenes has no category for "some vehicle"; its commonest one keeps the box in every
    # vehicle class (LSS's vehicle.*, CVT's list).
    "vehicle": "vehicle.car",
}

_USD_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


def category_of(label: str | Sequence[str], categories: Mapping[str, str] = DEFAULT_CATEGORIES) -> str:
    """The box category for a semantic label or a prim's labels (``""``: stuff, no box).
    Case-insensitive patterns; a target of ``"*"`` keeps the label itself."""
    return _classify((label,) if isinstance(label, str) else tuple(label), categories)[1]


def _classify(labels: tuple[str, ...], categories: Mapping[str, str]) -> tuple[str, str]:
    """``(label, category)``: the label that decided the category (the first label when none does)."""
    for pattern, target in categories.items():
        for label in labels:
            if fnmatch.fnmatchcase(label.lower(), pattern.lower()):
                return label, (label if target == "*" else target)
    return (labels[0] if labels else ""), ""


def semantic_labels(prim) -> tuple[str, ...]:
    """Every class label authored on ``prim`` itself, in either form, in authored order; the
    labels of the first other taxonomy when there is no ``class`` one; ``()`` when none."""
    found: dict[str, dict[str, None]] = {}
    for attr in prim.GetAttributes():
        name = attr.GetName()
        if name.startswith("semantic:") and name.endswith(":params:semanticType"):
            inst = name[len("semantic:") : -len(":params:semanticType")]
            data = prim.GetAttribute(f"semantic:{inst}:params:semanticData")
            if data and data.Get() is not None:
                found.setdefault(str(attr.Get() or ""), {})[str(data.Get())] = None
        elif name.startswith("semantics:labels:"):
            for label in attr.Get() or ():
                found.setdefault(name[len("semantics:labels:") :], {})[str(label)] = None
    found = {k: v for k, v in found.items() if v}
    if not found:
        return ()
    return tuple(found.get("class") or next(iter(found.values())))


def semantic_label(prim, time=None) -> str:
    """The first class label authored on ``prim`` itself (``""`` when none), in either form."""
    labels = semantic_labels(prim)
    return labels[0] if labels else ""


@dataclass
class StageContents:
    """What :func:`read_stage` found: the scene, the frame times, the stage's own cameras.

    ``cameras`` are ``(name, prim, world_T_cam_track)`` tuples, the track in OpenCV camera axes;
    :func:`camera_model` reads a prim's lens.
    """

    scene: Scene
    path: str
    meters_per_unit: float
    up_axis: str
    fps: float
    cameras: list = field(default_factory=list)
    stage: object = None


def _rigid(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split a 4x4 affine ``m`` into a rigid transform and the 3x3 stretch ``P`` (``m3 = Q P``)."""
    u, s, vt = np.linalg.svd(m[:3, :3])
    q = u @ vt
    if np.linalg.det(q) < 0:  # a mirroring scale: keep the rotation proper, push the sign into P
        u[:, -1] *= -1
        q = u @ vt
    p = q.T @ m[:3, :3]
    rigid = np.eye(4)
    rigid[:3, :3], rigid[:3, 3] = q, m[:3, 3]
    return rigid, p


def _stage_to_world(stage) -> tuple[np.ndarray, float, str]:
    from pxr import UsdGeom

    mpu = float(UsdGeom.GetStageMetersPerUnit(stage)) if UsdGeom.StageHasAuthoredMetersPerUnit(stage) else 0.01
    up = str(UsdGeom.GetStageUpAxis(stage)) or "Y"
    where = stage.GetRootLayer().identifier
    if not (math.isfinite(mpu) and mpu > 0):
        raise DataError(f"{where}: metersPerUnit must be a positive number, got {mpu}")
    if up.upper() not in ("Y", "Z"):
        raise DataError(f"{where}: upAxis must be Y or Z (USD allows no other), got {up!r}")
    c = np.diag([mpu, mpu, mpu, 1.0])
    if up.upper() == "Y":
        rx = np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]], dtype=np.float64)
        c = rx @ c
    return c, mpu, up.upper()


def _triangulate(prim, path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fan-triangulate a UsdGeom.Mesh: ``(points [V, 3], faces [F, 3], corner [F, 3])`` where
    ``corner`` indexes the flattened face-vertex list (for faceVarying primvars)."""
    from pxr import Usd, UsdGeom

    mesh = UsdGeom.Mesh(prim)
    t = Usd.TimeCode.EarliestTime()
    pts = mesh.GetPointsAttr().Get(t)
    counts = mesh.GetFaceVertexCountsAttr().Get(t)
    idx = mesh.GetFaceVertexIndicesAttr().Get(t)
    if pts is None or counts is None or idx is None:
        raise DataError(f"{path}: mesh needs points, faceVertexCounts and faceVertexIndices")
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    counts = np.asarray(counts, dtype=np.int64)
    idx = np.asarray(idx, dtype=np.int64)
    if counts.sum() != len(idx) or (counts < 3).any():
        raise DataError(f"{path}: faceVertexCounts (sum {counts.sum()}) do not match {len(idx)} faceVertexIndices")
    if len(idx) and (idx.min() < 0 or idx.max() >= len(pts)):
        raise DataError(f"{path}: faceVertexIndices out of range [0, {len(pts)}): found {idx.min()}..{idx.max()}")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    ntri = counts - 2
    face_of = np.repeat(np.arange(len(counts)), ntri)
    k = np.arange(ntri.sum()) - np.repeat(np.cumsum(ntri) - ntri, ntri)
    base = starts[face_of]
    corner = np.stack([base, base + k + 1, base + k + 2], 1)
    return pts, idx[corner], corner


def _primvar_corners(pv, n_points: int, counts_faces: np.ndarray, corner: np.ndarray, tri_face: np.ndarray, width: int):
    """A primvar's values at each triangle corner ``[F, 3, width]`` (None when unusable)."""
    values = pv.ComputeFlattened()
    if values is None or len(values) == 0:
        return None
    v = np.asarray(values, dtype=np.float64).reshape(-1, width)
    interp = pv.GetInterpolation()
    if interp == "constant" or len(v) == 1:
        return np.broadcast_to(v[0], corner.shape + (width,))
    if interp == "uniform" and len(v) == len(counts_faces):
        return np.broadcast_to(v[tri_face][:, None, :], corner.shape + (width,))
    if interp == "faceVarying" and len(v) > corner.max():
        return v[corner]
    if interp in ("vertex", "varying") and len(v) >= n_points:
        return None  # resolved by the caller, which knows the point indices
    return None


def _read_texture(file_attr, path: str, cache: dict, textures: list) -> int:
    import cv2

    asset = file_attr.Get()
    resolved = (asset.resolvedPath or asset.path) if asset is not None else ""
    if not resolved:
        raise DataError(f"{path}: UsdUVTexture has no file")
    if resolved in cache:
        return cache[resolved]
    img = cv2.imread(resolved, cv2.IMREAD_COLOR)
    if img is None:
        raise DataError(f"{path}: texture file {asset.path!r} is missing or unreadable")
    # 8-bit images are sRGB: shading happens in linear light.
    lin = np.power(img[..., ::-1].astype(np.float32) / 255.0, 2.2)
    textures.append(lin)
    cache[resolved] = len(textures) - 1
    return cache[resolved]


def _material(prim, path: str, tex_cache: dict, textures: list):
    """``(diffuse colour or None, texture index or -1, st primvar name)`` of a mesh's material."""
    from pxr import UsdShade

    mat, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
    if not mat:
        return None, -1, "st"
    shader = mat.ComputeSurfaceSource()[0]
    if not shader:
        return None, -1, "st"
    inp = shader.GetInput("diffuseColor")
    if not inp:
        return None, -1, "st"
    if inp.HasConnectedSource():
        src = inp.GetConnectedSources()[0][0].source
        tex = UsdShade.Shader(src.GetPrim())
        file_in = tex.GetInput("file")
        if file_in:
            index = _read_texture(file_in.GetAttr(), str(src.GetPath()), tex_cache, textures)
            st_name = "st"
            st_in = tex.GetInput("st")
            if st_in and st_in.HasConnectedSource():
                reader = UsdShade.Shader(st_in.GetConnectedSources()[0][0].source.GetPrim())
                var = reader.GetInput("varname")
                if var and var.Get():
                    st_name = str(var.Get())
            scale = tex.GetInput("scale")
            tint = np.asarray(scale.Get(), dtype=np.float64)[:3] if scale and scale.Get() is not None else None
            return tint, index, st_name
        return None, -1, "st"
    value = inp.Get()
    return (np.asarray(value, dtype=np.float64) if value is not None else None), -1, "st"


def _meshes_from_prim(prim, path: str, tex_cache: dict, textures: list) -> list[Mesh]:
    """A UsdGeom.Mesh as triangle meshes: one per material ``GeomSubset`` (plus the faces no
    subset claims, with the mesh's own material), or one for the whole mesh."""
    from pxr import UsdGeom, UsdShade

    pts, faces, corner = _triangulate(prim, path)
    counts = np.asarray(UsdGeom.Mesh(prim).GetFaceVertexCountsAttr().Get(), dtype=np.int64)
    tri_face = np.repeat(np.arange(len(counts)), counts - 2)
    groups = []
    claimed = np.zeros(len(faces), dtype=bool)
    for subset in UsdShade.MaterialBindingAPI(prim).GetMaterialBindSubsets():
        polys = np.asarray(subset.GetIndicesAttr().Get() or [], dtype=np.int64)
        if len(polys) and (polys.min() < 0 or polys.max() >= len(counts)):
            raise DataError(f"{subset.GetPath()}: GeomSubset face indices out of range [0, {len(counts)})")
        sel = np.isin(tri_face, polys) & ~claimed
        claimed |= sel
        groups.append((subset.GetPrim(), str(subset.GetPath()), sel))
    if not claimed.all():
        groups.append((prim, path, ~claimed))
    meshes = []
    for mat_prim, where, sel in groups:
        colors, uvs, tex_index = _surface(prim, mat_prim, where, pts, faces, corner, counts, tri_face, tex_cache, textures)
        keep = np.nonzero(sel)[0]
        if colors.ndim == 3:
            colors = colors[keep]
        meshes.append(Mesh(pts, faces[keep], np.clip(colors, 0, 1), None if uvs is None else uvs[keep], tex_index))
    return meshes


def _surface(prim, mat_prim, where: str, pts, faces, corner, counts, tri_face, tex_cache: dict, textures: list):
    """``(colours [3] or [F, 3, 3], uvs [F, 3, 2] or None, texture index)`` of all of a mesh's
    triangles under the material bound to ``mat_prim`` (the mesh or one of its subsets)."""
    from pxr import UsdGeom

    colour, tex_index, st_name = _material(mat_prim, where, tex_cache, textures)
    colors = None
    if colour is None and tex_index < 0:  # no material colour: the display colour stands in
        dc = UsdGeom.Gprim(prim).GetDisplayColorPrimvar()
        if dc and dc.HasValue():
            colors = _primvar_corners(dc, len(pts), counts, corner, tri_face, 3)
            if colors is None and dc.GetInterpolation() in ("vertex", "varying"):
                colors = np.asarray(dc.ComputeFlattened(), dtype=np.float64).reshape(-1, 3)[faces]
    if colors is None:
        colors = colour if colour is not None else np.full(3, 0.5 if tex_index < 0 else 1.0)
    uvs = None
    if tex_index >= 0:
        st = UsdGeom.PrimvarsAPI(prim).GetPrimvar(st_name)
        if st and st.HasValue():
            uvs = _primvar_corners(st, len(pts), counts, corner, tri_face, 2)
            if uvs is None and st.GetInterpolation() in ("vertex", "varying"):
                uvs = np.asarray(st.ComputeFlattened(), dtype=np.float64).reshape(-1, 2)[faces]
        if uvs is None:
            tex_index = -1
    return np.asarray(colors, dtype=np.float64), (None if uvs is None else np.asarray(uvs)), tex_index


def _times(stage) -> tuple[np.ndarray, float]:
    fps = float(stage.GetTimeCodesPerSecond() or 24.0)
    start, end = stage.GetStartTimeCode(), stage.GetEndTimeCode()
    if stage.HasAuthoredTimeCodeRange() and end >= start:
        codes = np.arange(math.ceil(start), math.floor(end) + 1, dtype=np.float64)
    else:
        codes = np.zeros(1)
    return codes, fps


def _track(prim, codes: np.ndarray, fps: float, c: np.ndarray, animated: bool, conjugate: bool = True) -> tuple[Track, np.ndarray]:
    """The rigid ``world_T_local`` track of ``prim`` (metres, Z up) and its constant stretch.

    With ``conjugate`` the local frame is the prim's own frame re-expressed in vrkit axes
    (``C M C^-1``): an unrotated prim of a Y-up stage keeps x forward and gets z up, so boxes and
    the ego frame have their height along z. Points of the prim map as ``C p`` into that frame.
    Cameras use ``conjugate=False``: their axes are defined in the stage's own axes.
    """
    from pxr import Usd, UsdGeom

    xf = UsdGeom.Xformable(prim) if prim.IsA(UsdGeom.Xformable) else None
    samples = codes if animated else codes[:1]
    mats = []
    stretch = None
    c_inv = np.linalg.inv(c)
    for code in samples:
        m = np.array(UsdGeom.XformCache(Usd.TimeCode(float(code))).GetLocalToWorldTransform(prim)).T if xf else np.eye(4)
        rigid, p = _rigid(c @ m @ c_inv if conjugate else c @ m)
        stretch = p if stretch is None else stretch
        mats.append(rigid)
    return Track(samples / fps, np.stack(mats)), stretch


def _is_animated(prim) -> bool:
    from pxr import UsdGeom

    p = prim
    while p and p.GetPath().pathString != "/":
        if p.IsA(UsdGeom.Xformable) and UsdGeom.Xformable(p).TransformMightBeTimeVarying():
            return True
        p = p.GetParent()
    return False


def _labelled_ancestor(prim, labels: dict):
    """The nearest prim at or above ``prim`` with class labels, and its labels (``None, ()``)."""
    p = prim
    while p and p.GetPath().pathString != "/":
        key = p.GetPath().pathString
        if key not in labels:
            labels[key] = semantic_labels(p)
        if labels[key]:
            return p, labels[key]
        p = p.GetParent()
    return None, ()


class _InstanceIds:
    """Positive instance ids: a prim's ``vrkit:instance`` when authored and free, else the next free one."""

    def __init__(self) -> None:
        self.used: set[int] = set()
        self._next = 1

    def next(self, prim=None) -> int:
        attr = prim.GetAttribute("vrkit:instance") if prim is not None else None
        value = int(attr.Get()) if attr and attr.Get() is not None else 0
        if value <= 0 or value in self.used:
            while self._next in self.used:
                self._next += 1
            value = self._next
        self.used.add(value)
        return value


def _owner_meshes(owner, meshes, c: np.ndarray, stretch: np.ndarray, tex_cache: dict, textures: list) -> list[Mesh]:
    """The meshes below ``owner`` in its rigid metric frame, one concatenated mesh per texture."""
    from pxr import Usd, UsdGeom

    cache = UsdGeom.XformCache(Usd.TimeCode.EarliestTime())
    inv_owner = np.linalg.inv(np.array(cache.GetLocalToWorldTransform(owner)).T) if owner.IsA(UsdGeom.Xformable) else np.eye(4)
    per_texture: dict[int, list] = {}
    for prim, ppath in meshes:
        m = inv_owner @ np.array(cache.GetLocalToWorldTransform(prim)).T
        for mesh in _meshes_from_prim(prim, ppath, tex_cache, textures):
            v = mesh.vertices @ m[:3, :3].T + m[:3, 3]
            mesh.vertices = (v @ c[:3, :3].T) @ stretch.T  # into the owner's rigid, metric frame
            per_texture.setdefault(mesh.texture, []).append(mesh)
    return [Mesh.concatenate(ms) for ms in per_texture.values()]


def _instanced_objects(prim, codes, fps, c, categories, labels, ids, tex_cache, textures, predicate) -> list[SceneObject]:
    """One object per point of a ``UsdGeom.PointInstancer`` (positions, orientations, scales,
    time samples honoured); the label comes from the prototype root or the instancer."""
    from pxr import Usd, UsdGeom

    inst = UsdGeom.PointInstancer(prim)
    where = prim.GetPath().pathString
    roots = [prim.GetStage().GetPrimAtPath(t) for t in inst.GetPrototypesRel().GetTargets()]
    index = np.asarray(inst.GetProtoIndicesAttr().Get(Usd.TimeCode.EarliestTime()) or [], dtype=np.int64)
    if len(index) and (index.min() < 0 or index.max() >= len(roots)):
        raise DataError(f"{where}: protoIndices out of range [0, {len(roots)})")
    animated = any(a.GetNumTimeSamples() > 1 for a in (inst.GetPositionsAttr(), inst.GetOrientationsAttr(), inst.GetScalesAttr())) or _is_animated(prim)
    samples = codes if animated else codes[:1]
    mats = []
    for code in samples:
        t = Usd.TimeCode(float(code))
        base = np.array(UsdGeom.XformCache(t).GetLocalToWorldTransform(prim)).T
        per = [np.array(m).T for m in inst.ComputeInstanceTransformsAtTime(t, t)]
        if len(per) != len(index):
            raise DataError(f"{where}: {len(per)} instance transforms for {len(index)} protoIndices at time {code}")
        mats.append([base @ m for m in per])
    c_inv = np.linalg.inv(c)
    protos = []
    for root in roots:
        label, category = _classify(semantic_labels(root) or _labelled_ancestor(prim, labels)[1], categories)
        meshes = [(p, p.GetPath().pathString) for p in Usd.PrimRange(root, predicate) if p.IsA(UsdGeom.Mesh)]
        protos.append((root, label, category, meshes))
    objects = []
    for i, j in enumerate(index):
        root, label, category, meshes = protos[j]
        rigid, stretch = zip(*(_rigid(c @ m[i] @ c_inv) for m in mats))
        track = Track(samples / fps, np.stack(rigid))
        instance = ids.next() if category else 0
        for k, part in enumerate(_owner_meshes(root, meshes, c, stretch[0], tex_cache, textures)):
            objects.append(SceneObject(f"{where}[{i}]" + (f"#{k}" if k else ""), part, track, label, category, instance))
    return objects


# One entry of a Tf error text: "Error in 'FUNCTION' at line N in file FILE.cpp : 'MESSAGE'".
_TF_ENTRY = re.compile(r"Error in '[^']*' at line \d+ in file \S+ : '(.*?)'\s*(?=Error in '|\Z)", re.S)
_PXR_NAMESPACE = re.compile(r"pxrInternal_v[\d_]+?__pxrReserved__(?:::|_)?")


def _pxr_reason(err: Exception, path: str, limit: int = 200) -> str:
    """The messages of a pxr error, for one line after ``PATH: cannot open USD stage:``.

    The C++ locations, pxr's versioned namespace and USD's closing "Failed to open layer" (the
    refusal says as much) are dropped; the file's own path, which the refusal starts with, is
    replaced by "line L, column C" or "the file".
    """
    text = str(err)
    messages = _TF_ENTRY.findall(text) or [text]
    names = sorted({path, os.path.abspath(path), os.path.realpath(path)}, key=len, reverse=True)
    out: list[str] = []
    for msg in messages:
        msg = _PXR_NAMESPACE.sub("", " ".join(msg.split()))
        if not msg or msg.startswith("Failed to open layer"):
            continue
        for name in names:
            msg = msg.replace(f"<{name}>", "the file").replace(f"@{name}@", "the file")
            if msg.startswith(name + ":"):
                msg = re.sub(r"^(\d+):(\d+):\s*", r"line \1, column \2: ", msg[len(name) + 1 :])
        if msg not in out:
            out.append(msg)
    reason = "; ".join(out) or " ".join(_PXR_NAMESPACE.sub("", text).split()) or type(err).__name__
    if len(reason) > limit:  # cut at a word, not in the middle of one
        reason = reason[:limit].rsplit(" ", 1)[0] + " ..."
    return reason


def read_stage(
    source,
    *,
    categories: Mapping[str, str] = DEFAULT_CATEGORIES,
    ego_prim: str | None = None,
    class_table: tuple[str, ...] = (),
    sun: np.ndarray | None = None,
) -> StageContents:
    """Read a USD file (or an open ``Usd.Stage``) into a scene.

    Args:
        source: path of a ``.usd/.usda/.usdc/.usdz`` file, or a ``Usd.Stage``.
        categories: label pattern -> box category (see :data:`DEFAULT_CATEGORIES`).
        ego_prim: path of the prim that carries the ego pose; by default a prim named ``ego``
            (any case) or, failing that, the parent of the first camera.
        class_table: semantic classes to number first (stable ids across stages).
        sun: unit vector towards the sun in the vrkit world (default: the scene default, or the
            stage's ``vrkit:sun`` custom layer data).

    Raises:
        DataError: the stage does not open, a mesh is malformed, a texture is missing, or the
            stage has neither ego nor camera information; the message names the file or prim.
    """
    from pxr import Usd, UsdGeom

    if isinstance(source, (str, os.PathLike)):
        path = str(source)
        if not Path(path).is_file():
            raise DataError(f"{path}: USD stage not found")
        try:
            stage = Usd.Stage.Open(path)
        except Exception as err:  # pxr raises Tf.ErrorException with a multi-line text
            raise DataError(f"{path}: cannot open USD stage: {_pxr_reason(err, path)}") from None
        if stage is None:
            raise DataError(f"{path}: cannot open USD stage")
    else:
        stage, path = source, source.GetRootLayer().identifier
    c, mpu, up = _stage_to_world(stage)
    codes, fps = _times(stage)
    labels: dict[str, tuple[str, ...]] = {}
    groups: dict[str, dict] = {}
    textures: list[np.ndarray] = []
    tex_cache: dict[str, int] = {}
    cameras = []
    ego = None
    predicate = Usd.TraverseInstanceProxies(Usd.PrimIsActive & Usd.PrimIsDefined & ~Usd.PrimIsAbstract)
    instancers = [p for p in stage.Traverse(predicate) if p.IsA(UsdGeom.PointInstancer)]
    # Point-instancer prototypes are drawn only through their instancer, never in place.
    proto_roots = [t for p in instancers for t in UsdGeom.PointInstancer(p).GetPrototypesRel().GetTargets()]
    for prim in stage.Traverse(predicate):
        ppath = prim.GetPath().pathString
        if proto_roots and any(prim.GetPath().HasPrefix(r) for r in proto_roots):
            continue
        if ego is None and ego_prim is None and prim.GetName().lower() in ("ego", "ego_vehicle", "egovehicle"):
            ego = prim
        if prim.IsA(UsdGeom.Camera):
            cameras.append(prim)
            continue
        if not prim.IsA(UsdGeom.Mesh):
            continue
        img = UsdGeom.Imageable(prim)
        if img.ComputeVisibility() == UsdGeom.Tokens.invisible or img.ComputePurpose() in (UsdGeom.Tokens.guide, UsdGeom.Tokens.proxy):
            continue
        owner, owner_labels = _labelled_ancestor(prim, labels)
        owner = owner or prim
        group = groups.setdefault(owner.GetPath().pathString, {"prim": owner, "labels": owner_labels, "meshes": []})
        group["meshes"].append((prim, ppath))
    if ego_prim is not None:
        ego = stage.GetPrimAtPath(ego_prim)
        if not ego:
            raise DataError(f"{path}: ego prim {ego_prim} does not exist")
    if ego is None and cameras:
        ego = cameras[0].GetParent()
    if ego is None:
        raise DataError(f"{path}: no ego information: expected a prim named 'ego' or a camera prim")
    if not groups and not instancers:
        raise DataError(f"{path}: the stage has no meshes to render")

    objects = []
    ids = _InstanceIds()
    for key, g in groups.items():
        owner = g["prim"]
        track, stretch = _track(owner, codes, fps, c, _is_animated(owner))
        parts = _owner_meshes(owner, g["meshes"], c, stretch, tex_cache, textures)
        # The label that decided the category names the object's semantic class, so a prim
        # labelled ["vehicle", "truck"] shares its class with one labelled "truck".
        label, category = _classify(g["labels"], categories)
        instance = ids.next(owner) if category else 0
        # One object, several textures: one mesh per texture, all under the same instance.
        for j, part in enumerate(parts):
            objects.append(SceneObject(key if j == 0 else f"{key}#{j}", part, track, label, category, instance))
    for prim in instancers:
        objects += _instanced_objects(prim, codes, fps, c, categories, labels, ids, tex_cache, textures, predicate)

    ego_track, _ = _track(ego, codes, fps, c, _is_animated(ego))
    cams = []
    for cam in cameras:
        track, _ = _track(cam, codes, fps, c, _is_animated(cam), conjugate=False)
        track = Track(track.times, track.matrices @ _USD_TO_OPENCV)
        cams.append((cam.GetName(), cam, track))  # prim kept for camera_model(); the stage lives in StageContents
    layer = stage.GetRootLayer().customLayerData or {}
    sun_vec = sun if sun is not None else layer.get("vrkit:sun")
    scene = Scene(
        objects=objects,
        textures=textures,
        ego=ego_track,
        times=codes / fps,
        name=Path(path).stem,
        class_table=tuple(class_table),
        **({"sun": np.asarray(sun_vec, dtype=np.float64)} if sun_vec is not None else {}),
    )
    return StageContents(scene, path, mpu, up, fps, cams, stage)


def boxes_at(scene: Scene, time: float, world_T_ego: np.ndarray):
    """The oriented boxes (ego frame) of every labelled object at ``time``: ``(center [M, 3],
    size [M, 3], rotation [M, 3, 3], categories, instances)``, one box per instance."""
    index = scene.__dict__.get("_box_index")
    if index is None:
        index = scene.__dict__["_box_index"] = _box_index(scene)
    tracks, centre_local, size, cats, insts, static_world = index
    if not len(insts):
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3)), (), np.zeros(0, dtype=np.int64)
    world = np.stack([m if m is not None else tr.at(time) for tr, m in zip(tracks, static_world)])
    ego_T_world = np.linalg.inv(world_T_ego)
    m = ego_T_world[None] @ world
    centers = np.einsum("mij,mj->mi", m[:, :3, :3], centre_local) + m[:, :3, 3]
    return centers, size.copy(), m[:, :3, :3].copy(), cats, insts.copy()


def _box_index(scene: Scene):
    """Per instance: its track, box centre and size in its local frame, category, id."""
    by_inst: dict[int, list] = {}
    for obj in scene.objects:
        if obj.instance > 0 and obj.mesh.num_faces:
            by_inst.setdefault(obj.instance, []).append(obj)
    tracks, centres, sizes, cats, insts, static_world = [], [], [], [], [], []
    for inst, objs in by_inst.items():
        lo = np.min([o.mesh.bounds()[0] for o in objs], axis=0)
        hi = np.max([o.mesh.bounds()[1] for o in objs], axis=0)
        track = objs[0].track
        tracks.append(track)
        static_world.append(track.matrices[0] if track.is_static else None)
        centres.append(0.5 * (lo + hi))
        sizes.append(np.maximum(hi - lo, 1e-3))
        cats.append(objs[0].category)
        insts.append(inst)
    return tracks, np.array(centres).reshape(-1, 3), np.array(sizes).reshape(-1, 3), tuple(cats), np.array(insts, dtype=np.int64), static_world


#: The lens-distortion schema vrkit reads (Omniverse ``omni.usd.schema.omni_lens_distortion``).
_FTHETA_API = "OmniLensDistortionFthetaAPI"
_LENS = "omni:lensdistortion:"
#: That schema's fallbacks: what Omniverse renders with when a stage leaves an attribute unauthored.
_FTHETA_FALLBACKS = {"nominalWidth": 1936.0, "nominalHeight": 1216.0, "opticalCenter": (970.9424, 600.3748), "maxFov": 200.0,
                     "k0": 0.0, "k1": 0.00245, "k2": 0.0, "k3": 0.0, "k4": 0.0}


def _lens_distortion(prim, path: str) -> str | None:
    """``"ftheta"`` when the camera carries an f-theta lens distortion, ``None`` when it has none.

    Any other lens-distortion schema or model would otherwise be read as a pinhole: refused.
    """
    # usd-core does not register Omniverse's schemas, and GetAppliedSchemas() leaves those out.
    schemas = [n for n in prim.GetPrimTypeInfo().GetAppliedAPISchemas() if "lensdistortion" in n.lower()]
    unknown = [n for n in schemas if n != _FTHETA_API]
    if unknown:
        raise DataError(f"{path}: lens distortion schema {unknown[0]} is not supported; vrkit reads {_FTHETA_API} only")
    from pxr import Usd

    attr = prim.GetAttribute(_LENS + "model")
    model = str(attr.Get(Usd.TimeCode.EarliestTime())) if attr and attr.HasAuthoredValue() else None
    if model is None and not schemas:
        # Attributes without the schema or the model token: their namespace names the model.
        spaces = sorted({a.GetName().split(":")[2] for a in prim.GetAttributes()
                         if a.GetName().startswith(_LENS) and a.GetName().count(":") >= 3})
        other = [n for n in spaces if n != "ftheta"]
        if other:
            raise DataError(f"{path}: lens distortion attributes {_LENS}{other[0]}:* (model {other[0]!r}) are not supported; "
                            f"vrkit reads {_FTHETA_API} (model 'ftheta') only")
        model = "ftheta" if spaces else None
    if schemas and model is None:
        model = "ftheta"
    if model is not None and model != "ftheta":
        raise DataError(f"{path}: lens distortion model {model!r} ({_LENS}model) is not supported; "
                        f"vrkit reads {_FTHETA_API} (model 'ftheta') only")
    return model


def _ftheta(path: str, size: tuple[float, float], centre: tuple[float, float], poly: list[float], max_fov_deg: float,
            width: int | None, names: tuple[str, str, str, str]):
    """An f-theta camera from a nominal-size calibration, rescaled to ``width`` pixels.

    ``centre`` is measured from the image's corner (pixel edges at integers), as Omniverse's
    optical centre is; ``names`` are the attributes of the size, the constant and linear terms and
    the whole lens, for the refusals.
    """
    from vrkit.rig.models import FThetaModel

    nominal_w, nominal_h = size
    if not (nominal_w > 0 and nominal_h > 0):  # also refuses NaN
        raise DataError(f"{path}: f-theta camera needs a positive {names[0]}, got {nominal_w:g} x {nominal_h:g}")
    if abs(poly[0]) > 1e-6:
        raise DataError(f"{path}: {names[1]} must be 0 (vrkit's f-theta model puts the optical axis through the optical centre), "
                        f"got {poly[0]:g}")
    if not poly[1] > 0:
        raise DataError(f"{path}: {names[2]} must be positive (angle grows with radius), got {poly[1]:g}")
    w = int(width or round(nominal_w))
    s = w / nominal_w
    h = max(1, int(round(nominal_h * s)))
    coeffs = [c / s**k for k, c in enumerate(poly)]
    try:
        model = FThetaModel(centre[0] * s - 0.5, centre[1] * s - 0.5, tuple(coeffs), min(math.radians(max_fov_deg), 2 * math.pi))
    except RigError as err:
        raise DataError(f"{path}: {names[3]}: {err}") from None
    return model, w, h


def camera_model(prim, width: int | None = None):
    """``(model, width, height)`` of a USD camera prim at ``width`` pixels (default: its nominal
    f-theta width, else 352), with square pixels as Omniverse assumes.

    Pinhole: ``fx = fy = focalLength / horizontalAperture * W`` (both in tenths of a scene unit, so
    the ratio is unit-free); the aperture offsets move the principal point. f-theta: the
    ``OmniLensDistortionFthetaAPI`` schema (``omni:lensdistortion:ftheta:k0..k5``, the backward
    polynomial pixel distance -> radians over the nominal ``nominalWidth x nominalHeight`` image,
    ``opticalCenter`` in those pixels, ``maxFov`` in degrees; unauthored values take the schema's
    fallbacks), or the older ``cameraProjectionType = fisheyePolynomial`` attributes
    (``fthetaPolyA..E``, ``fthetaWidth``, ...); either is rescaled to ``width``. Other lens
    distortion schemas and projections are refused.
    """
    from pxr import Usd, UsdGeom

    from vrkit.rig.models import PinholeModel

    layer = prim.GetStage().GetRootLayer()
    path = prim.GetPath().pathString if layer.anonymous else f"{layer.identifier}: {prim.GetPath()}"
    cam = UsdGeom.Camera(prim)

    def get(name, default=None):
        attr = prim.GetAttribute(name)
        # A lens authored only as time samples has no default-time value: read the first sample.
        value = attr.Get(Usd.TimeCode.EarliestTime()) if attr else None
        return default if value is None else value

    projection = str(get("cameraProjectionType", "pinhole"))
    if _lens_distortion(prim, path) == "ftheta":
        # The schema superseded cameraProjectionType; a camera that still names another lens
        # there says two different things.
        if projection not in ("pinhole", "", "fisheyePolynomial"):
            raise DataError(f"{path}: cameraProjectionType {projection!r} contradicts the {_FTHETA_API} lens; author one of them")

        def ftheta(key):
            return get(f"{_LENS}ftheta:{key}", _FTHETA_FALLBACKS.get(key, 0.0))

        try:
            centre = tuple(float(v) for v in ftheta("opticalCenter"))
        except (TypeError, ValueError):
            centre = ()
        if len(centre) != 2:
            raise DataError(f"{path}: {_LENS}ftheta:opticalCenter must be 2 numbers (float2), got {ftheta('opticalCenter')!r:.60}")
        # k5 is optional (exporters write it only when it is not 0).
        poly = [float(ftheta(f"k{k}")) for k in range(6 if prim.HasAttribute(f"{_LENS}ftheta:k5") else 5)]
        names = tuple(f"{_LENS}ftheta:{n}" for n in ("nominalWidth and nominalHeight", "k0", "k1", "k0..k5 and maxFov"))
        return _ftheta(path, (float(ftheta("nominalWidth")), float(ftheta("nominalHeight"))), centre, poly,
                       float(ftheta("maxFov")), width, names)
    if projection == "fisheyePolynomial":
        size = (float(get("fthetaWidth", 0) or 0), float(get("fthetaHeight", 0) or 0))
        poly = [float(get(f"fthetaPoly{k}", 0.0)) for k in "ABCDE" + ("F" if prim.HasAttribute("fthetaPolyF") else "")]
        centre = (float(get("fthetaCx", size[0] / 2)), float(get("fthetaCy", size[1] / 2)))
        return _ftheta(path, size, centre, poly, float(get("fthetaMaxFov", 200.0)), width,
                       ("fthetaWidth and fthetaHeight", "fthetaPolyA", "fthetaPolyB", "fthetaPoly* and fthetaMaxFov"))
    if projection not in ("pinhole", ""):
        raise DataError(f"{path}: camera projection {projection!r} is not supported (pinhole or fisheyePolynomial)")
    if str(cam.GetProjectionAttr().Get() or "perspective") != "perspective":
        raise DataError(f"{path}: only perspective cameras are supported")
    def authored(attr, default: float) -> float:  # an authored 0 stays 0 (and is refused), unlike `or default`
        value = attr.Get()
        return default if value is None else float(value)

    f = authored(cam.GetFocalLengthAttr(), 50.0)
    hap = authored(cam.GetHorizontalApertureAttr(), 20.955)
    vap = authored(cam.GetVerticalApertureAttr(), 15.2908)
    hoff = authored(cam.GetHorizontalApertureOffsetAttr(), 0.0)
    voff = authored(cam.GetVerticalApertureOffsetAttr(), 0.0)
    if not (f > 0 and hap > 0 and vap > 0):  # also refuses NaN
        raise DataError(f"{path}: focalLength and apertures must be positive, got {f}, {hap}, {vap}")
    w = int(width or 352)
    h = max(1, int(round(w * vap / hap)))
    fx = f / hap * w
    cx = w / 2 - hoff / hap * w - 0.5
    cy = h / 2 + voff / vap * h - 0.5
    return PinholeModel(fx, fx, cx, cy), w, h
