"""Writing USD stages: meshes with UsdPreviewSurface materials, labels, animated transforms, cameras.

Used by the procedural world to author its towns, and by tests and users to build small stages.

Convention:
    Matrices given here are column-vector 4x4 (``p' = M p``) in the stage's own units and axes;
    they are written transposed, as ``Gf.Matrix4d`` wants. Cameras are given in OpenCV axes
    (x right, y down, z forward) and written in USD's (-Z forward, +Y up).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from vrkit.cache import atomic_path

__all__ = ["StageAuthor"]

_OPENCV_TO_USD = np.diag([1.0, -1.0, -1.0, 1.0])


class StageAuthor:
    """Builds a stage in memory; :meth:`save` writes it atomically.

    Args:
        meters_per_unit: the stage's ``metersPerUnit``.
        up_axis: ``"Z"`` or ``"Y"``.
        fps: ``timeCodesPerSecond``; time samples are given in seconds and stored as codes.
        frames: number of frames, so the time code range is ``[0, frames - 1]``.

    Example:
        >>> a = StageAuthor(frames=2)
        >>> a.mesh("/World/ground", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], color=(0.2, 0.2, 0.2))
        >>> a.stage.GetPrimAtPath("/World/ground").GetTypeName()
        'Mesh'
    """

    def __init__(self, *, meters_per_unit: float = 1.0, up_axis: str = "Z", fps: float = 10.0, frames: int = 1) -> None:
        from pxr import Usd, UsdGeom

        self.stage = Usd.Stage.CreateInMemory()
        UsdGeom.SetStageMetersPerUnit(self.stage, meters_per_unit)
        UsdGeom.SetStageUpAxis(self.stage, UsdGeom.Tokens.z if up_axis.upper() == "Z" else UsdGeom.Tokens.y)
        self.stage.SetTimeCodesPerSecond(fps)
        self.stage.SetStartTimeCode(0)
        self.stage.SetEndTimeCode(max(frames - 1, 0))
        self.fps = float(fps)
        world = UsdGeom.Xform.Define(self.stage, "/World")
        self.stage.SetDefaultPrim(world.GetPrim())
        self._materials: dict = {}
        self._textures_dir: Path | None = None

    # -- transforms -----------------------------------------------------------------------------

    def xform(self, path: str, matrix: np.ndarray | None = None, *, times: Sequence[float] | None = None):
        """Define an Xform; ``matrix`` is one 4x4 or, with ``times`` (seconds), ``[T, 4, 4]`` samples."""
        from pxr import UsdGeom

        x = UsdGeom.Xform.Define(self.stage, path)
        if matrix is not None:
            self._set_matrix(x, matrix, times)
        return x.GetPrim()

    def _set_matrix(self, xformable, matrix, times) -> None:
        from pxr import Gf, Usd

        op = xformable.AddTransformOp()
        m = np.asarray(matrix, dtype=np.float64)
        if times is None:
            op.Set(Gf.Matrix4d(m.reshape(4, 4).T.tolist()))
            return
        for t, mk in zip(times, m.reshape(-1, 4, 4)):
            op.Set(Gf.Matrix4d(mk.T.tolist()), Usd.TimeCode(float(t) * self.fps))

    # -- geometry and materials -----------------------------------------------------------------

    def mesh(
        self,
        path: str,
        vertices,
        faces,
        *,
        color: Sequence[float] | None = None,
        face_colors: np.ndarray | None = None,
        texture: str | os.PathLike | None = None,
        uvs: np.ndarray | None = None,
        matrix: np.ndarray | None = None,
    ) -> None:
        """Define a mesh of triangles (``faces [F, 3]``) or polygons (a list of index lists).

        ``color`` binds a UsdPreviewSurface of that diffuse colour; ``face_colors [F, 3]`` writes a
        uniform ``displayColor``; ``texture`` (an image file) with ``uvs [F, 3, 2]`` (or
        ``[sum of polygon sizes, 2]``) binds a textured material, multiplied by ``color``.
        """
        from pxr import Sdf, UsdGeom, UsdShade, Vt

        m = UsdGeom.Mesh.Define(self.stage, path)
        v = np.asarray(vertices, dtype=np.float32).reshape(-1, 3)
        if isinstance(faces, np.ndarray) and faces.ndim == 2:
            counts = np.full(len(faces), faces.shape[1], dtype=np.int32)
            flat = faces.reshape(-1).astype(np.int32)
        else:
            counts = np.array([len(f) for f in faces], dtype=np.int32)
            flat = np.array([i for f in faces for i in f], dtype=np.int32)
        m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(v))
        m.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(counts))
        m.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(flat))
        m.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        m.CreateDoubleSidedAttr(True)
        if len(v):
            m.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([v.min(0), v.max(0)])))
        if matrix is not None:
            self._set_matrix(m, matrix, None)
        if face_colors is not None:
            pv = m.CreateDisplayColorPrimvar(UsdGeom.Tokens.uniform)
            pv.Set(Vt.Vec3fArray.FromNumpy(np.asarray(face_colors, dtype=np.float32).reshape(-1, 3)))
        elif color is not None:
            m.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(Vt.Vec3fArray.FromNumpy(np.asarray([color], dtype=np.float32)))
        if texture is not None:
            st = UsdGeom.PrimvarsAPI(m).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying)
            st.Set(Vt.Vec2fArray.FromNumpy(np.asarray(uvs, dtype=np.float32).reshape(-1, 2)))
            mat = self._material(tuple(np.round(color, 4)) if color is not None else (1.0, 1.0, 1.0), str(texture))
        elif color is not None and face_colors is None:
            mat = self._material(tuple(np.round(color, 4)), None)
        else:
            return
        UsdShade.MaterialBindingAPI.Apply(m.GetPrim()).Bind(mat)

    def _material(self, color: tuple, texture: str | None):
        from pxr import Sdf, UsdShade

        key = (color, texture)
        if key in self._materials:
            return self._materials[key]
        name = f"/World/Looks/M{len(self._materials):04d}"
        mat = UsdShade.Material.Define(self.stage, name)
        shader = UsdShade.Shader.Define(self.stage, f"{name}/Surface")
        shader.CreateIdAttr("UsdPreviewSurface")
        shader.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(0.8)
        diffuse = shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f)
        if texture is None:
            diffuse.Set(tuple(float(c) for c in color))
        else:
            reader = UsdShade.Shader.Define(self.stage, f"{name}/StReader")
            reader.CreateIdAttr("UsdPrimvarReader_float2")
            reader.CreateInput("varname", Sdf.ValueTypeNames.Token).Set("st")
            tex = UsdShade.Shader.Define(self.stage, f"{name}/Texture")
            tex.CreateIdAttr("UsdUVTexture")
            tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(texture)
            tex.CreateInput("wrapS", Sdf.ValueTypeNames.Token).Set("repeat")
            tex.CreateInput("wrapT", Sdf.ValueTypeNames.Token).Set("repeat")
            tex.CreateInput("scale", Sdf.ValueTypeNames.Float4).Set((*[float(c) for c in color], 1.0))
            tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(reader.ConnectableAPI(), "result")
            diffuse.ConnectToSource(tex.ConnectableAPI(), "rgb")
        mat.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
        self._materials[key] = mat
        return mat

    # -- labels ---------------------------------------------------------------------------------

    def label(self, path: str, label: str | Sequence[str], *, form: str = "labels", instance: int | None = None) -> None:
        """Give the prim at ``path`` a class label, or several: ``form="labels"`` (OpenUSD
        SemanticsLabelsAPI, one token array) or ``"legacy"`` (Omniverse ``semantic:<inst>:params:*``,
        one instance per label: ``Semantics``, ``Semantics_01``, ...). ``instance`` is stored as
        ``vrkit:instance`` so ids stay stable."""
        from pxr import Sdf, UsdSemantics

        prim = self.stage.GetPrimAtPath(path)
        labels = [label] if isinstance(label, str) else list(label)
        if form == "labels":
            UsdSemantics.LabelsAPI.Apply(prim, "class").CreateLabelsAttr(labels)
        elif form == "legacy":
            for k, text in enumerate(labels):
                inst = "Semantics" if k == 0 else f"Semantics_{k:02d}"
                prim.CreateAttribute(f"semantic:{inst}:params:semanticType", Sdf.ValueTypeNames.String).Set("class")
                prim.CreateAttribute(f"semantic:{inst}:params:semanticData", Sdf.ValueTypeNames.String).Set(text)
        else:
            raise ValueError(f"label form must be 'labels' or 'legacy', got {form!r}")
        if instance is not None:
            prim.CreateAttribute("vrkit:instance", Sdf.ValueTypeNames.Int).Set(int(instance))

    # -- cameras --------------------------------------------------------------------------------

    def camera(self, path: str, camera, *, times: Sequence[float] | None = None, pose: np.ndarray | None = None) -> None:
        """A camera prim for a :class:`vrkit.rig.CameraSpec` placed at ``pose`` (parent_T_camera in
        OpenCV axes; default the camera's ``sensor_to_ego``, for a camera under the ego prim).

        Pinhole cameras get focal length and apertures (tenths of a unit, 36 mm-style filmback,
        square pixels); f-theta cameras get Omniverse ``fthetaPoly*`` attributes.
        """
        from pxr import Sdf, UsdGeom

        from vrkit.rig.models import FThetaModel

        cam = UsdGeom.Camera.Define(self.stage, path)
        m = np.asarray(camera.sensor_to_ego if pose is None else pose, dtype=np.float64)
        mpu = UsdGeom.GetStageMetersPerUnit(self.stage)
        m = m.copy()
        m[:3, 3] /= mpu
        self._set_matrix(cam, m @ _OPENCV_TO_USD, times)
        model = camera.model
        w, h = camera.width, camera.height
        hap = 20.955
        cam.CreateHorizontalApertureAttr(hap)
        cam.CreateVerticalApertureAttr(hap * h / w)
        cam.CreateClippingRangeAttr((0.1 / mpu, 1000.0 / mpu))
        if isinstance(model, FThetaModel):
            prim = cam.GetPrim()
            attrs = {"cameraProjectionType": ("fisheyePolynomial", Sdf.ValueTypeNames.Token)}
            for key, value in (("fthetaWidth", w), ("fthetaHeight", h), ("fthetaCx", model.cx + 0.5), ("fthetaCy", model.cy + 0.5),
                               ("fthetaMaxFov", math.degrees(model.max_fov))):
                attrs[key] = (float(value), Sdf.ValueTypeNames.Float)
            poly = list(model.bw_poly) + [0.0] * 5
            for k, letter in enumerate("ABCDE"):
                attrs[f"fthetaPoly{letter}"] = (float(poly[k]), Sdf.ValueTypeNames.Float)
            for key, (value, kind) in attrs.items():
                prim.CreateAttribute(key, kind).Set(value)
            cam.CreateFocalLengthAttr(hap / 2)
            return
        fx, cx, cy = model.fx, model.cx, model.cy
        cam.CreateFocalLengthAttr(fx / w * hap)
        cam.CreateHorizontalApertureOffsetAttr(-(cx + 0.5 - w / 2) / w * hap)
        cam.CreateVerticalApertureOffsetAttr((cy + 0.5 - h / 2) / h * (hap * h / w))

    # -- output ---------------------------------------------------------------------------------

    def set_custom(self, data: Mapping) -> None:
        """Custom layer data (e.g. ``{"vrkit:sun": [x, y, z]}``)."""
        from pxr import Gf, Vt

        layer = self.stage.GetRootLayer()
        merged = dict(layer.customLayerData or {})
        for key, value in data.items():
            # Crate files store typed values only: a list of numbers becomes a vector or an array.
            if isinstance(value, (list, tuple, np.ndarray)):
                value = Gf.Vec3d(*map(float, value)) if len(value) == 3 else Vt.DoubleArray([float(v) for v in value])
            merged[key] = value
        layer.customLayerData = merged

    def save(self, path: str | os.PathLike) -> Path:
        """Write the stage to ``path`` (format from the extension), atomically."""
        path = Path(path)
        suffix = path.suffix or ".usdc"
        with atomic_path(path) as tmp:
            target = tmp.with_suffix(suffix)
            self.stage.Export(str(target))
            os.replace(target, tmp)
        return path
