"""Low-poly shapes for the procedural world: vehicles, pedestrians, trees, poles, boxes.

Every builder returns a list of :class:`Part` (a named, single-coloured triangle mesh) in the
object's local frame: x forward, y left, z up, origin on the ground below the object's centre.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

__all__ = ["Part", "VEHICLE_KINDS", "box", "cylinder", "prism", "vehicle", "pedestrian", "tree", "street_light", "ellipsoid"]


@dataclass
class Part:
    name: str
    vertices: np.ndarray
    faces: np.ndarray
    color: tuple
    face_colors: np.ndarray | None = None


def box(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned box from corner ``lo`` to ``hi``: 8 vertices, 12 triangles."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    v = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0], [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], float)
    f = np.array(
        [[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4], [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]]
    )
    return v, f


# Towns hold thousands of these shapes: the faces depend on the vertex count alone and are built
# once per count (callers get copies), and the vertices are filled in place, not through np.c_.


@functools.lru_cache(maxsize=None)
def _prism_faces(n: int) -> np.ndarray:
    faces = [[0, k + 1, k] for k in range(1, n - 1)] + [[n, n + k, n + k + 1] for k in range(1, n - 1)]
    for k in range(n):
        a, b = k, (k + 1) % n
        faces += [[a, b, n + b], [a, n + b, n + a]]
    return np.array(faces)


def prism(profile_xz, y0: float, y1: float) -> tuple[np.ndarray, np.ndarray]:
    """A convex x-z profile (counter-clockwise seen from +y) extruded from ``y0`` to ``y1``."""
    p = np.asarray(profile_xz, float)
    n = len(p)
    v = np.empty((2 * n, 3))
    v[:n, 0], v[:n, 1], v[:n, 2] = p[:, 0], y0, p[:, 1]
    v[n:, 0], v[n:, 1], v[n:, 2] = p[:, 0], y1, p[:, 1]
    return v, _prism_faces(n).copy()


@functools.lru_cache(maxsize=None)
def _cylinder_template(sides: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(cos, sin, faces)`` of a ``sides``-gon cylinder."""
    a = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    faces = []
    for k in range(sides):
        j = (k + 1) % sides
        faces += [[k, j, sides + j], [k, sides + j, sides + k], [2 * sides, j, k], [2 * sides + 1, sides + k, sides + j]]
    return np.cos(a), np.sin(a), np.array(faces)


_AXES = {"z": (0, 1, 2), "y": (0, 2, 1), "x": (2, 0, 1)}  # output column k is local column _AXES[axis][k]


def cylinder(radius: float, length: float, sides: int = 8, axis: str = "z") -> tuple[np.ndarray, np.ndarray]:
    """A closed cylinder centred on the origin along ``axis``."""
    cos, sin, faces = _cylinder_template(sides)
    local = np.empty((2 * sides + 2, 3))  # ring at -length/2, ring at +length/2, the two cap centres
    local[: 2 * sides, 0] = np.tile(radius * cos, 2)
    local[: 2 * sides, 1] = np.tile(radius * sin, 2)
    local[:sides, 2], local[sides : 2 * sides, 2] = -length / 2, length / 2
    local[2 * sides :] = [[0, 0, -length / 2], [0, 0, length / 2]]
    return local[:, list(_AXES[axis])], faces.copy()


@functools.lru_cache(maxsize=4)
def _icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.asarray(s.vertices), np.asarray(s.faces)


def ellipsoid(radii, subdivisions: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """A low-poly ellipsoid (an icosphere scaled by ``radii``)."""
    v, f = _icosphere(subdivisions)
    return v * np.asarray(radii, float), f.copy()


def _moved(vf, offset):
    v, f = vf
    return v + np.asarray(offset, float), f


def _merge(items):
    vs, fs, n = [], [], 0
    for v, f in items:
        vs.append(v)
        fs.append(f + n)
        n += len(v)
    return np.concatenate(vs), np.concatenate(fs)


# kind: (category, length, width, height ranges, wheel radius, palette)
_CAR_COLOURS = [(0.85, 0.85, 0.83), (0.05, 0.05, 0.06), (0.55, 0.56, 0.58), (0.30, 0.31, 0.33), (0.55, 0.05, 0.05),
                (0.08, 0.16, 0.45), (0.10, 0.25, 0.15), (0.62, 0.55, 0.42), (0.75, 0.60, 0.10), (0.35, 0.10, 0.30)]
VEHICLE_KINDS = {
    "sedan": ("vehicle.car", (4.3, 4.9), (1.75, 1.9), (1.40, 1.50), 0.32, _CAR_COLOURS, 0.40),
    "hatchback": ("vehicle.car", (3.8, 4.2), (1.68, 1.80), (1.45, 1.55), 0.31, _CAR_COLOURS, 0.20),
    "suv": ("vehicle.car", (4.5, 4.9), (1.85, 2.0), (1.65, 1.80), 0.36, _CAR_COLOURS, 0.18),
    "van": ("vehicle.car", (4.9, 5.4), (1.90, 2.05), (1.90, 2.20), 0.34, [(0.9, 0.9, 0.9), (0.6, 0.6, 0.62), (0.1, 0.2, 0.5)], 0.08),
    "pickup": ("vehicle.truck", (5.2, 5.6), (1.90, 2.00), (1.80, 1.90), 0.38, _CAR_COLOURS, 0.05),
    "box_truck": ("vehicle.truck", (7.0, 9.0), (2.30, 2.50), (3.0, 3.5), 0.50, [(0.92, 0.92, 0.9), (0.7, 0.1, 0.1), (0.1, 0.3, 0.6)], 0.045),
    "bus": ("vehicle.bus.rigid", (11.0, 12.5), (2.50, 2.55), (3.0, 3.2), 0.50, [(0.85, 0.15, 0.10), (0.95, 0.75, 0.1), (0.2, 0.45, 0.75)], 0.025),
    "construction": ("vehicle.construction", (7.0, 8.0), (2.40, 2.55), (2.9, 3.2), 0.60, [(0.95, 0.65, 0.05)], 0.01),
}

_GLASS = (0.07, 0.09, 0.12)
_TYRE = (0.03, 0.03, 0.03)


def vehicle(kind: str, rng: np.random.Generator) -> tuple[str, np.ndarray, list[Part]]:
    """A vehicle of ``kind``: its category, its size ``(L, W, H)`` and its parts.

    Shapes are built from a bevelled body, a cabin (greenhouse) of glass with a roof, wheels and
    lights, proportioned per kind, so silhouettes differ as real ones do.
    """
    cat, lr, wr, hr, wheel_r, palette, _ = VEHICLE_KINDS[kind]
    L, W, H = rng.uniform(*lr), rng.uniform(*wr), rng.uniform(*hr)
    colour = tuple(np.clip(np.asarray(palette[rng.integers(len(palette))]) * rng.uniform(0.9, 1.1), 0, 1))
    x0, x1 = -L / 2, L / 2
    clear = 0.18 if kind not in ("box_truck", "bus", "construction") else 0.35
    parts: list[Part] = []
    if kind in ("sedan", "hatchback", "suv", "van", "pickup"):
        belt = clear + (0.55 if kind != "van" else 0.7) + (0.1 if kind in ("suv", "pickup") else 0.0)
        body = [(x0, clear), (x1, clear), (x1, belt - 0.15), (x1 - 0.35, belt), (x0 + 0.15, belt), (x0, belt - 0.1)]
        parts.append(Part("body", *prism(body, -W / 2, W / 2), colour))
        if kind == "van":
            ca, cb, cc, cd = x0 + 0.05, x1 - 0.9, x0 + 0.1, x1 - 1.4
        elif kind == "pickup":
            ca, cb, cc, cd = x0 + 0.45 * L - 0.5, x1 - 1.3, x0 + 0.45 * L - 0.4, x1 - 2.0
        elif kind == "hatchback":
            ca, cb, cc, cd = x0 + 0.1, x1 - 1.1, x0 + 0.25, x1 - 1.9
        else:
            back = 0.55 if kind == "sedan" else 0.15
            ca, cb, cc, cd = x0 + back, x1 - 1.25, x0 + back + 0.45, x1 - 2.05
        cabin = [(ca, belt), (cb, belt), (cd, H), (cc, H)]
        wc = W * 0.92
        parts.append(Part("glass", *prism(cabin, -wc / 2, wc / 2), _GLASS))
        parts.append(Part("roof", *box((cc + 0.05, -wc / 2 + 0.04, H), (cd - 0.05, wc / 2 - 0.04, H + 0.03)), colour))
        if kind == "pickup":
            parts.append(Part("bed", *box((x0 + 0.05, -W / 2, belt), (ca - 0.05, W / 2, belt + 0.06)), colour))
        axle = [x0 + 0.22 * L, x1 - 0.2 * L]
    elif kind in ("box_truck", "construction"):
        cab_len = 2.0
        cab_h = min(H - 0.3, 2.7)
        cab = [(x1 - cab_len, clear), (x1, clear), (x1, clear + 1.0), (x1 - 0.5, cab_h), (x1 - cab_len, cab_h)]
        cab_colour = colour if kind == "construction" else (0.9, 0.9, 0.9)
        parts.append(Part("body", *prism(cab, -W / 2, W / 2), cab_colour))
        parts.append(Part("glass", *box((x1 - 0.6, -W / 2 + 0.1, clear + 1.1), (x1 - 0.35, W / 2 - 0.1, cab_h - 0.15)), _GLASS))
        if kind == "box_truck":
            parts.append(Part("cargo", *box((x0, -W / 2, clear + 0.25), (x1 - cab_len - 0.1, W / 2, H)), colour))
        else:
            bed = [(x0, clear + 0.5), (x1 - cab_len - 0.2, clear + 0.5), (x1 - cab_len - 0.2, H - 0.2), (x0, H - 0.6)]
            parts.append(Part("cargo", *prism(bed, -W / 2, W / 2), colour))
            parts.append(Part("chassis", *box((x0, -W / 2 + 0.3, clear), (x1 - cab_len, W / 2 - 0.3, clear + 0.5)), (0.15, 0.15, 0.15)))
        axle = [x0 + 0.2 * L, x0 + 0.2 * L + 1.4, x1 - 1.2] if L > 7.5 else [x0 + 0.22 * L, x1 - 1.2]
    else:  # bus
        parts.append(Part("body", *box((x0, -W / 2, clear), (x1, W / 2, H)), colour))
        parts.append(Part("glass", *box((x0 + 0.3, -W / 2 - 0.02, clear + 1.0), (x1 - 0.1, W / 2 + 0.02, H - 0.45)), _GLASS))
        parts.append(Part("windshield", *box((x1 - 0.05, -W / 2 + 0.1, clear + 0.8), (x1 + 0.02, W / 2 - 0.1, H - 0.3)), _GLASS))
        axle = [x0 + 2.8, x1 - 2.6]
    wheels = []
    tw = 0.22 if wheel_r < 0.45 else 0.3
    for ax in axle:
        for side in (-1, 1):
            wheels.append(_moved(cylinder(wheel_r, tw, 8, "y"), (ax, side * (W / 2 - tw / 2 - 0.02), wheel_r)))
    parts.append(Part("wheels", *_merge(wheels), _TYRE))
    lh = clear + 0.35
    lights_f = _merge([box((x1, s * W / 2 - (0.3 if s > 0 else 0), lh), (x1 + 0.02, s * W / 2 + (0 if s > 0 else 0.3), lh + 0.15)) for s in (-1, 1)])
    lights_r = _merge([box((x0 - 0.02, s * W / 2 - (0.3 if s > 0 else 0), lh), (x0, s * W / 2 + (0 if s > 0 else 0.3), lh + 0.15)) for s in (-1, 1)])
    parts.append(Part("headlights", *lights_f, (0.95, 0.95, 0.85)))
    parts.append(Part("taillights", *lights_r, (0.6, 0.02, 0.02)))
    return cat, np.array([L, W, H]), parts


def pedestrian(rng: np.random.Generator) -> tuple[str, np.ndarray, list[Part]]:
    """A walking person, about 1.6-1.9 m tall: legs, torso, arms, head."""
    h = rng.uniform(1.6, 1.9)
    s = h / 1.75
    shirt = tuple(rng.uniform(0.05, 0.8, 3))
    trousers = tuple(rng.uniform(0.03, 0.35, 3))
    skin = tuple(np.array([0.75, 0.55, 0.42]) * rng.uniform(0.45, 1.1))
    legs = _merge([box((-0.08 * s, y - 0.07 * s, 0), (0.08 * s, y + 0.07 * s, 0.85 * s)) for y in (-0.1 * s, 0.1 * s)])
    torso = box((-0.12 * s, -0.2 * s, 0.85 * s), (0.12 * s, 0.2 * s, 1.45 * s))
    arms = _merge([box((-0.06 * s, y - 0.05 * s, 0.8 * s), (0.06 * s, y + 0.05 * s, 1.42 * s)) for y in (-0.26 * s, 0.26 * s)])
    head = _moved(ellipsoid((0.1 * s, 0.09 * s, 0.12 * s), 1), (0, 0, 1.6 * s))
    parts = [Part("legs", *legs, trousers), Part("torso", *torso, shirt), Part("arms", *arms, shirt), Part("head", *head, skin)]
    return "human.pedestrian.adult", np.array([0.3 * s, 0.6 * s, h]), parts


def tree(rng: np.random.Generator, at) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """A tree at ``at`` (world): ``[(class, vertices, faces, face_colours)]`` for trunk and crown."""
    h = rng.uniform(4.0, 9.0)
    trunk_h = h * rng.uniform(0.35, 0.5)
    r = rng.uniform(0.12, 0.25)
    tv, tf = cylinder(r, trunk_h, 6)
    tv = tv + [at[0], at[1], at[2] + trunk_h / 2]
    crown_r = rng.uniform(1.5, 3.0)
    cv, cf = ellipsoid((crown_r, crown_r, (h - trunk_h) / 2 + 0.3), 1)
    cv = cv + [at[0], at[1], at[2] + trunk_h + (h - trunk_h) / 2]
    cv[:, :2] += rng.normal(0, 0.12, (len(cv), 2))
    base = np.array([0.10, 0.26, 0.07]) * rng.uniform(0.7, 1.3)
    crown_colours = np.clip(base[None] * rng.uniform(0.6, 1.4, (len(cf), 1)) + rng.normal(0, 0.02, (len(cf), 3)), 0, 1)
    trunk_colours = np.tile([0.22, 0.15, 0.09], (len(tf), 1))
    return [("vegetation", tv, tf, trunk_colours), ("vegetation", cv, cf, crown_colours)]


def street_light(at, facing) -> tuple[np.ndarray, np.ndarray]:
    """A street light: a pole and an arm reaching over the road towards ``facing`` (unit xy)."""
    h = 7.0
    pv, pf = cylinder(0.09, h, 6)
    pv = pv + [0, 0, h / 2]
    arm_len = 1.8
    av, af = box((0, -0.05, h - 0.15), (arm_len, 0.05, h - 0.05))
    lv, lf = box((arm_len - 0.5, -0.15, h - 0.25), (arm_len, 0.15, h - 0.12))
    v, f = _merge([(pv, pf), (av, af), (lv, lf)])
    c, s = facing
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return v @ rot.T + np.asarray(at, float), f
