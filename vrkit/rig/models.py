"""Camera projection models: pinhole and f-theta (polynomial fisheye), plus batched pinhole functions.

Convention:
    Points and rays are in the OpenCV camera frame (x right, y down, z forward). Pixel coordinates
    ``uv = (u, v)`` are (column, row) with the centre of pixel ``(col, row)`` at ``(col, row)``, the
    OpenCV / ``K`` convention, so an image of width W spans ``u`` in ``[-0.5, W - 0.5)``.
    Models hold python floats; every method is batched over leading dims, differentiable, and
    returns tensors on the input's device with the input's dtype.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar, Mapping, Sequence

import numpy as np
import torch

from vrkit.errors import RigError, ShapeError
from vrkit.rig import _parse

__all__ = ["PinholeModel", "FThetaModel", "CameraModel", "model_from_dict", "project_pinhole", "unproject_pinhole"]

# Below this |z| (metres) a point is on the camera plane: divide by this instead of by ~0.
_EPS_Z = 1e-9
# Below this off-axis distance a direction is taken as the optical axis itself.
_EPS_R = 1e-12


def _check_last(x: Any, n: int, name: str) -> None:
    if not isinstance(x, torch.Tensor):
        raise ShapeError(f"{name}: expected a torch.Tensor of shape [..., {n}], got {type(x).__name__}")
    if x.ndim < 1 or x.shape[-1] != n:
        raise ShapeError(f"{name}: expected shape [..., {n}], got {list(x.shape)}")
    if not x.is_floating_point():
        raise ShapeError(f"{name}: expected a floating-point tensor, got {x.dtype}")


def _safe_z(z: torch.Tensor) -> torch.Tensor:
    """``z`` with values in (-eps, eps) replaced by +eps, so a division stays finite and differentiable."""
    return torch.where(z.abs() < _EPS_Z, torch.full_like(z, _EPS_Z), z)


def _rescale_centre(c: float, s: float) -> float:
    # Resizing maps continuous image coordinates (pixel edges at integers) by s; with pixel centres
    # at integers that is u' = s (u + 0.5) - 0.5, as cv2.resize and interpolate(align_corners=False) do.
    return s * (c + 0.5) - 0.5


def _degrees(radians: float) -> float:
    """Degrees for files: rounded to 10 decimals so 120 is written 120.0, not 119.99999999999999."""
    return round(math.degrees(radians), 10) + 0.0


def _finite(name: str, value: Any, what: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise RigError(f"{what}: {name} must be a number, got {value!r:.60}") from None
    if not math.isfinite(out):
        raise RigError(f"{what}: {name} must be finite, got {out}")
    return out


@dataclass(frozen=True)
class PinholeModel:
    """An ideal pinhole camera: ``u = fx x / z + cx``, ``v = fy y / z + cy``.

    Args:
        fx, fy: focal lengths in pixels (> 0).
        cx, cy: principal point in pixels (OpenCV convention: pixel centres at integers).

    Example:
        >>> import torch
        >>> cam = PinholeModel(fx=100.0, fy=100.0, cx=50.0, cy=40.0)
        >>> uv, in_front = cam.project(torch.tensor([[1.0, 0.5, 10.0]]))
        >>> uv.tolist(), in_front.tolist()
        ([[60.0, 45.0]], [True])
    """

    fx: float
    fy: float
    cx: float
    cy: float

    kind: ClassVar[str] = "pinhole"

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            object.__setattr__(self, name, _finite(name, getattr(self, name), "pinhole model"))
        for name in ("fx", "fy"):
            if getattr(self, name) <= 0:
                raise RigError(f"pinhole model: focal length {name} must be positive, got {getattr(self, name)}")

    @property
    def matrix(self) -> np.ndarray:
        """The 3x3 intrinsic matrix ``K`` (float64)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, points_cam: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Project camera-frame points ``[..., 3]`` to pixels ``[..., 2]`` and an in-front mask ``[...]``.

        ``in_front`` is ``z > 0``; points on the camera plane are projected as if at ``z = 1e-9``
        so the output stays finite.
        """
        _check_last(points_cam, 3, "points_cam")
        x, y, z = points_cam.unbind(-1)
        zs = _safe_z(z)
        uv = torch.stack([self.fx * x / zs + self.cx, self.fy * y / zs + self.cy], -1)
        return uv, z > 0

    def unproject(self, uv: torch.Tensor) -> torch.Tensor:
        """Unit rays ``[..., 3]`` (camera frame, ``z > 0``) through pixels ``uv [..., 2]``."""
        _check_last(uv, 2, "uv")
        u, v = uv.unbind(-1)
        ray = torch.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, torch.ones_like(u)], -1)
        return ray / ray.norm(dim=-1, keepdim=True)

    def scaled(self, sx: float, sy: float) -> "PinholeModel":
        """The model of the image resized by factors ``sx``, ``sy`` (e.g. ``new_width / width``)."""
        return PinholeModel(self.fx * sx, self.fy * sy, _rescale_centre(self.cx, sx), _rescale_centre(self.cy, sy))

    def shifted(self, dx: float, dy: float) -> "PinholeModel":
        """The model of the image cropped at ``(dx, dy)``: the principal point moves by ``(-dx, -dy)``."""
        return PinholeModel(self.fx, self.fy, self.cx - dx, self.cy - dy)

    def to_dict(self) -> dict[str, float]:
        """The parameters as written under ``intrinsics:`` in rig files."""
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}

    @classmethod
    def from_dict(cls, d: Mapping, *, file: str | None = None, key: str | None = None) -> "PinholeModel":
        """From ``{fx, fy, cx, cy}``, or the 3x3 matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``
        (what ``vrkit rig show --json`` prints)."""
        if isinstance(d, (list, tuple)):
            d = _from_matrix(d, file=file, key=key)
        d = _parse.mapping(d, file=file, key=key, what="a mapping {fx, fy, cx, cy} or a 3x3 matrix")
        _parse.check_keys(d, allowed=("fx", "fy", "cx", "cy"), required=("fx", "fy", "cx", "cy"), file=file, key=key)
        values = {k: _parse.number(d[k], file=file, key=_parse.join(key, k)) for k in ("fx", "fy", "cx", "cy")}
        for k in ("fx", "fy"):
            if values[k] <= 0:
                raise RigError(f"focal length must be positive, got {values[k]}", file=file, key=_parse.join(key, k))
        return cls(**values)


def _from_matrix(rows: Sequence, *, file: str | None, key: str | None) -> dict[str, float]:
    """``{fx, fy, cx, cy}`` of a 3x3 pinhole matrix; a skewed or projective one is refused."""
    if len(rows) != 3:
        raise RigError(f"expected a 3x3 matrix (3 rows of 3 numbers), got {len(rows)} rows", file=file, key=key)
    k = [_parse.numbers(r, length=3, file=file, key=_parse.join(key, i)) for i, r in enumerate(rows)]
    if k[0][1] != 0 or k[1][0] != 0 or k[2] != [0.0, 0.0, 1.0]:
        raise RigError(f"expected a pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {k}", file=file, key=key)
    return {"fx": k[0][0], "fy": k[1][1], "cx": k[0][2], "cy": k[1][2]}


@dataclass(frozen=True)
class FThetaModel:
    """An f-theta (polynomial fisheye) camera, as in NVIDIA DriveWorks / DRIVE Sim rigs.

    The *backward* polynomial maps the pixel distance ``r`` from the principal point to the angle
    ``theta`` (radians) between the ray and the optical axis: ``theta = sum_k bw_poly[k] * r**k``.
    Projection inverts it numerically: a dense table gives a starting radius, a few Newton steps
    refine it (without tracking gradients), and one last Newton step is taken with autograd on, so
    the gradient is the exact implicit one, ``d r / d theta = 1 / bw'(r)``. Angles past
    ``max_fov / 2`` are extrapolated linearly from the edge of the field of view (finite, and
    flagged by ``in_front = False``).

    Args:
        cx, cy: principal point in pixels (OpenCV convention).
        bw_poly: backward polynomial coefficients, constant term first. The constant must be 0 and
            the polynomial must increase from ``r = 0`` until it reaches ``max_fov / 2``.
        max_fov: full field of view in radians, in ``(0, 2 pi]`` (files and the CLI use degrees).

    Convention:
        A camera-frame direction ``(x, y, z)`` has ``theta = atan2(sqrt(x^2 + y^2), z)`` and lands at
        ``uv = (cx, cy) + r(theta) * (x, y) / sqrt(x^2 + y^2)``: image v grows with camera y (down).

    Example:
        >>> import math, torch
        >>> cam = FThetaModel(cx=100.0, cy=50.0, bw_poly=(0.0, 0.01), max_fov=math.radians(120))
        >>> ray = torch.tensor([math.sin(0.5), 0.0, math.cos(0.5)], dtype=torch.float64)
        >>> cam.project(ray)[0].tolist()  # theta = 0.5 rad -> r = 50 px
        [150.0, 50.0]
    """

    cx: float
    cy: float
    bw_poly: tuple[float, ...]
    max_fov: float
    _table: tuple[np.ndarray, np.ndarray] = field(init=False, repr=False, compare=False, hash=False)

    kind: ClassVar[str] = "ftheta"
    _TABLE_SIZE: ClassVar[int] = 1025
    _NEWTON_STEPS: ClassVar[int] = 2

    def __post_init__(self) -> None:
        what = "f-theta model"
        for name in ("cx", "cy", "max_fov"):
            object.__setattr__(self, name, _finite(name, getattr(self, name), what))
        if isinstance(self.bw_poly, (str, bytes)) or not hasattr(self.bw_poly, "__iter__"):
            raise RigError(f"{what}: bw_poly must be a sequence of numbers, got {self.bw_poly!r:.60}")
        poly = tuple(_finite(f"bw_poly[{k}]", c, what) for k, c in enumerate(self.bw_poly))
        object.__setattr__(self, "bw_poly", poly)
        if not 0 < self.max_fov <= 2 * math.pi:
            raise RigError(f"{what}: max_fov must be in (0, 360] degrees, got {math.degrees(self.max_fov):g}")
        if len(poly) < 2:
            raise RigError(f"{what}: bw_poly needs at least 2 coefficients (constant, linear), got {len(poly)}")
        if abs(poly[0]) > 1e-6:
            raise RigError(f"{what}: bw_poly[0] must be 0 (the principal point is on the axis), got {poly[0]}")
        if poly[1] <= 0:
            raise RigError(f"{what}: bw_poly[1] must be positive (angle grows with radius), got {poly[1]}")
        object.__setattr__(self, "_table", self._build_table())

    # -- the polynomial and its inverse ---------------------------------------------------------

    def _build_table(self) -> tuple[np.ndarray, np.ndarray]:
        """Radii and angles from the axis to the edge of the field of view, strictly increasing."""
        half = self.max_fov / 2
        p = np.polynomial.Polynomial(self.bw_poly)
        roots = (p - half).roots()
        real = roots[(np.abs(roots.imag) < 1e-9 * np.maximum(1.0, np.abs(roots.real))) & (roots.real > 0)].real
        if real.size == 0:
            raise RigError(
                f"f-theta model: bw_poly never reaches max_fov/2 = {math.degrees(half):g} degrees; "
                "check the polynomial's units (pixels -> radians) and max_fov"
            )
        r_edge = float(real.min())
        radii = np.linspace(0.0, r_edge, self._TABLE_SIZE)
        if np.any(p.deriv()(radii) <= 0):
            raise RigError(
                f"f-theta model: bw_poly must increase with radius up to max_fov/2 = {math.degrees(half):g} degrees"
            )
        return radii, p(radii)

    @property
    def max_radius(self) -> float:
        """Pixel distance from the principal point at which ``theta = max_fov / 2``."""
        return float(self._table[0][-1])

    def angle(self, r: torch.Tensor) -> torch.Tensor:
        """``theta(r)``: the backward polynomial, by Horner's rule (any shape, differentiable)."""
        out = torch.full_like(r, self.bw_poly[-1])
        for c in reversed(self.bw_poly[:-1]):
            out = out * r + c
        return out

    def _angle_slope(self, r: torch.Tensor) -> torch.Tensor:
        coeffs = [k * c for k, c in enumerate(self.bw_poly)][1:]
        out = torch.full_like(r, coeffs[-1])
        for c in reversed(coeffs[:-1]):
            out = out * r + c
        return out

    def radius(self, theta: torch.Tensor) -> torch.Tensor:
        """``r(theta)``: the forward map (inverse of :meth:`angle`), ``[...] -> [...]``, differentiable."""
        radii_np, angles_np = self._table
        half = self.max_fov / 2
        inside = theta.clamp(0.0, half)
        with torch.no_grad():
            angles = torch.as_tensor(angles_np, dtype=theta.dtype, device=theta.device)
            radii = torch.as_tensor(radii_np, dtype=theta.dtype, device=theta.device)
            t = inside.detach().contiguous()
            i = torch.searchsorted(angles, t).clamp(1, len(angles_np) - 1)
            a0, a1, r0, r1 = angles[i - 1], angles[i], radii[i - 1], radii[i]
            r = r0 + (t - a0) * (r1 - r0) / (a1 - a0)
            for _ in range(self._NEWTON_STEPS):
                r = (r - (self.angle(r) - t) / self._angle_slope(r)).clamp(0.0, self.max_radius)
        # One step with autograd on: same value, gradient 1 / bw'(r) with respect to theta.
        r = r - (self.angle(r) - inside) / self._angle_slope(r)
        edge_slope = float(np.polynomial.Polynomial(self.bw_poly).deriv()(self.max_radius))
        return r + (theta - inside) / edge_slope

    # -- camera-model interface -----------------------------------------------------------------

    def project(self, points_cam: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Project camera-frame points ``[..., 3]`` to pixels ``[..., 2]`` and an in-view mask ``[...]``.

        ``in_front`` is True where the direction is within ``max_fov / 2`` of the optical axis
        (which for a lens wider than 180 degrees includes points with ``z <= 0``).
        """
        _check_last(points_cam, 3, "points_cam")
        x, y, z = points_cam.unbind(-1)
        rho2 = x * x + y * y
        # clamp before sqrt: sqrt'(0) is infinite and would poison gradients on the axis.
        rho = rho2.clamp_min(_EPS_R * _EPS_R).sqrt()
        theta = torch.atan2(rho, z)
        r = self.radius(theta)
        on_axis = rho2 <= _EPS_R * _EPS_R
        # Near the axis r / rho -> 1 / (bw1 * z); the limit keeps the value and gradients finite.
        scale = torch.where(on_axis, 1.0 / (self.bw_poly[1] * z.abs().clamp_min(_EPS_Z)), r / rho)
        uv = torch.stack([self.cx + scale * x, self.cy + scale * y], -1)
        in_front = (theta < self.max_fov / 2) & (rho2 + z * z > 0)
        return uv, in_front

    def unproject(self, uv: torch.Tensor) -> torch.Tensor:
        """Unit rays ``[..., 3]`` (camera frame) through pixels ``uv [..., 2]``.

        Pixels farther than :attr:`max_radius` from the principal point lie outside the lens' field
        of view; their rays follow the polynomial and are not meaningful.
        """
        _check_last(uv, 2, "uv")
        du, dv = uv[..., 0] - self.cx, uv[..., 1] - self.cy
        r2 = du * du + dv * dv
        r = r2.clamp_min(_EPS_R * _EPS_R).sqrt()
        theta = self.angle(r)
        # sin(theta) / r -> bw1 on the principal point.
        s = torch.where(r2 <= _EPS_R * _EPS_R, torch.full_like(r, self.bw_poly[1]), torch.sin(theta) / r)
        return torch.stack([s * du, s * dv, torch.cos(theta)], -1)

    def scaled(self, sx: float, sy: float) -> "FThetaModel":
        """The model of the image resized by ``sx = sy`` (``r' = s r``, so ``bw'_k = bw_k / s^k``).

        Raises:
            RigError: for non-uniform scaling, which an f-theta model (one radius) cannot express.
        """
        if not math.isclose(sx, sy, rel_tol=1e-9):
            raise RigError(
                f"f-theta model: cannot scale non-uniformly (sx={sx:g}, sy={sy:g}); "
                "resize by one factor, or rectify to a pinhole first"
            )
        s = float(sx)
        if not s > 0:
            raise RigError(f"f-theta model: scale factor must be positive, got {s:g}")
        poly = tuple(c / s**k for k, c in enumerate(self.bw_poly))
        return FThetaModel(_rescale_centre(self.cx, s), _rescale_centre(self.cy, s), poly, self.max_fov)

    def shifted(self, dx: float, dy: float) -> "FThetaModel":
        """The model of the image cropped at ``(dx, dy)``: the principal point moves by ``(-dx, -dy)``."""
        return FThetaModel(self.cx - dx, self.cy - dy, self.bw_poly, self.max_fov)

    def to_dict(self) -> dict[str, Any]:
        """The parameters as written under ``intrinsics:`` in rig files (``max_fov_deg`` in degrees)."""
        return {"cx": self.cx, "cy": self.cy, "bw_poly": list(self.bw_poly), "max_fov_deg": _degrees(self.max_fov)}

    @classmethod
    def from_dict(cls, d: Mapping, *, file: str | None = None, key: str | None = None) -> "FThetaModel":
        d = _parse.mapping(d, file=file, key=key)
        keys = ("cx", "cy", "bw_poly", "max_fov_deg")
        _parse.check_keys(d, allowed=keys, required=keys, file=file, key=key)
        cx = _parse.number(d["cx"], file=file, key=_parse.join(key, "cx"))
        cy = _parse.number(d["cy"], file=file, key=_parse.join(key, "cy"))
        poly = _parse.numbers(d["bw_poly"], file=file, key=_parse.join(key, "bw_poly"))
        fov = _parse.number(d["max_fov_deg"], file=file, key=_parse.join(key, "max_fov_deg"))
        try:
            return cls(cx, cy, tuple(poly), math.radians(fov))
        except RigError as err:
            # Re-raise with the file and key; the model's own message says what is wrong.
            raise RigError(err.message, file=file, key=key) from None


CameraModel = PinholeModel | FThetaModel
_MODELS = {m.kind: m for m in (PinholeModel, FThetaModel)}


def model_from_dict(kind: Any, d: Mapping, *, file: str | None = None, key: str | None = None) -> CameraModel:
    """Build the model named ``kind`` (``"pinhole"`` or ``"ftheta"``) from its intrinsics mapping."""
    if kind not in _MODELS:
        raise RigError(
            f"unknown camera model {kind!r}{_parse.closest(str(kind), _MODELS)}; expected one of {', '.join(_MODELS)}",
            file=file,
            key=key,
        )
    return _MODELS[kind].from_dict(d, file=file, key=key)


def _models_close(a: CameraModel, b: CameraModel, rel: float = 1e-12) -> bool:
    """Equality up to float round-off (files store ``max_fov`` in degrees, to 10 decimals)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, FThetaModel) and not math.isclose(a.max_fov, b.max_fov, rel_tol=rel, abs_tol=1e-12):
        return False
    va, vb = _flat_params(a), _flat_params(b)
    return len(va) == len(vb) and all(math.isclose(x, y, rel_tol=rel) for x, y in zip(va, vb))


def _flat_params(m: CameraModel) -> list[float]:
    if isinstance(m, PinholeModel):
        return [m.fx, m.fy, m.cx, m.cy]
    return [m.cx, m.cy, *m.bw_poly]


def project_pinhole(points: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Project camera-frame points with per-camera intrinsics.

    Args:
        points: ``[..., 3]`` in the OpenCV camera frame.
        K: ``[..., 3, 3]`` intrinsics, broadcastable against ``points``' leading dims.

    Returns:
        ``uv [..., 2]`` pixels and ``depth [...]`` (= z). Points with ``|z| < 1e-9`` are projected as
        if at ``z = 1e-9``; mask them with ``depth > 0``.

    Example:
        >>> K = torch.tensor([[100.0, 0.0, 50.0], [0.0, 100.0, 40.0], [0.0, 0.0, 1.0]])
        >>> uv, depth = project_pinhole(torch.tensor([[1.0, 0.5, 10.0]]), K)
        >>> uv.tolist(), depth.tolist()
        ([[60.0, 45.0]], [10.0])
    """
    _check_last(points, 3, "points")
    if K.shape[-2:] != (3, 3):
        raise ShapeError(f"K: expected shape [..., 3, 3], got {list(K.shape)}")
    pix = (K @ points.unsqueeze(-1)).squeeze(-1)
    depth = points[..., 2]
    return pix[..., :2] / _safe_z(pix[..., 2:3]), depth


def unproject_pinhole(uv: torch.Tensor, K: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """Lift pixels to camera-frame points at a given depth (z along the optical axis).

    Args:
        uv: ``[..., 2]`` pixels.
        K: ``[..., 3, 3]`` upper-triangular intrinsics (skew allowed), broadcastable.
        depth: ``[...]`` z of each point, broadcastable.

    Returns:
        ``[..., 3]`` points with ``points[..., 2] == depth``.
    """
    _check_last(uv, 2, "uv")
    if K.shape[-2:] != (3, 3):
        raise ShapeError(f"K: expected shape [..., 3, 3], got {list(K.shape)}")
    fx, s, cx = K[..., 0, 0], K[..., 0, 1], K[..., 0, 2]
    fy, cy = K[..., 1, 1], K[..., 1, 2]
    y = (uv[..., 1] - cy) / fy
    x = (uv[..., 0] - cx - s * y) / fx
    ones = torch.ones_like(x)
    ray = torch.stack(torch.broadcast_tensors(x, y, ones), -1)
    return ray * depth.unsqueeze(-1)
