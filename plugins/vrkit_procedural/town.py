"""Seeded procedural towns and driving scenes, authored as USD stages.

A town is a grid of blocks separated by roads (one or two lanes per direction plus a parking
lane, curbs, sidewalks, markings, crosswalks, stop lines) with buildings, trees and street
lights. A scene adds an ego route and traffic: parked vehicles along the curbs, vehicles driving
lane loops, pedestrians on the sidewalks. Right-hand traffic; x east, y north, z up, metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vrkit_procedural import shapes

__all__ = ["CLASS_TABLE", "TownLayout", "Route", "make_layout", "author_scene", "SceneSpec"]

#: Semantic classes of the procedural world, in id order (pixel id = index + 1).
CLASS_TABLE = (
    "road",
    "lane_marking",
    "sidewalk",
    "curb",
    "terrain",
    "building",
    "vegetation",
    "pole",
    "vehicle.car",
    "vehicle.truck",
    "vehicle.bus.rigid",
    "vehicle.construction",
    "human.pedestrian.adult",
)

LANE = 3.5
PARKING = 2.5
SIDEWALK = 3.5
CURB_H = 0.15


@dataclass
class Road:
    """A straight road through the whole town: ``axis`` 'x' (runs along x at y = pos) or 'y'."""

    axis: str
    pos: float
    lanes: int  # per direction

    @property
    def half_width(self) -> float:
        return self.lanes * LANE + PARKING


@dataclass
class TownLayout:
    seed: int
    xs: list[Road]  # roads running along y, at x = pos
    ys: list[Road]  # roads running along x, at y = pos
    margin: float
    sun: np.ndarray

    @property
    def extent(self) -> tuple[float, float, float, float]:
        return (self.xs[0].pos - self.margin, self.xs[-1].pos + self.margin, self.ys[0].pos - self.margin, self.ys[-1].pos + self.margin)

    def blocks(self):
        """Block rectangles ``(x0, x1, y0, y1)`` on the raised level, between and beyond the roads."""
        ex = [self.extent[0]] + [r.pos for r in self.xs] + [self.extent[1]]
        ey = [self.extent[2]] + [r.pos for r in self.ys] + [self.extent[3]]
        hx = [0.0] + [r.half_width for r in self.xs] + [0.0]
        hy = [0.0] + [r.half_width for r in self.ys] + [0.0]
        out = []
        for i in range(len(ex) - 1):
            for j in range(len(ey) - 1):
                out.append((ex[i] + hx[i], ex[i + 1] - hx[i + 1], ey[j] + hy[j], ey[j + 1] - hy[j + 1], i, j))
        return out


def make_layout(seed: int, blocks: int = 3) -> TownLayout:
    """A town with ``blocks x blocks`` inner blocks: ``blocks + 1`` roads each way."""
    rng = np.random.default_rng(seed)
    def roads(axis):
        pos, out = 0.0, []
        for k in range(blocks + 1):
            lanes = 2 if rng.random() < 0.3 else 1
            out.append(Road(axis, pos, lanes))
            pos += rng.uniform(70.0, 110.0)
        centre = (out[0].pos + out[-1].pos) / 2
        for r in out:
            r.pos -= centre
        return out
    xs, ys = roads("y"), roads("x")
    elev = math.radians(rng.uniform(30, 62))
    azim = rng.uniform(0, 2 * math.pi)
    sun = np.array([math.cos(elev) * math.cos(azim), math.cos(elev) * math.sin(azim), math.sin(elev)])
    return TownLayout(seed, xs, ys, margin=60.0, sun=sun)


@dataclass
class Route:
    """A closed lane loop, sampled densely: positions ``[K, 2]`` and cumulative length ``[K]``."""

    points: np.ndarray
    s: np.ndarray

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def pose(self, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions ``[T, 2]`` and headings ``[T]`` at arc lengths ``dist`` (wrapping)."""
        d = np.mod(np.asarray(dist, float), self.length)
        x = np.interp(d, self.s, self.points[:, 0])
        y = np.interp(d, self.s, self.points[:, 1])
        ahead = np.mod(d + 1.0, self.length)
        xa = np.interp(ahead, self.s, self.points[:, 0])
        ya = np.interp(ahead, self.s, self.points[:, 1])
        behind = np.mod(d - 1.0, self.length)
        xb = np.interp(behind, self.s, self.points[:, 0])
        yb = np.interp(behind, self.s, self.points[:, 1])
        return np.c_[x, y], np.arctan2(ya - yb, xa - xb)


def lane_loop(layout: TownLayout, i0: int, i1: int, j0: int, j1: int, clockwise: bool, lane: int) -> Route:
    """The loop around roads x[i0], x[i1], y[j0], y[j1] in lane ``lane`` (0 = next to the centre line).

    Driving clockwise (right turns) the lane lies inside the road rectangle, anticlockwise outside.
    """
    x0, x1 = layout.xs[i0].pos, layout.xs[i1].pos
    y0, y1 = layout.ys[j0].pos, layout.ys[j1].pos
    off = (lane + 0.5) * LANE
    inset = off if clockwise else -off
    x0, x1, y0, y1 = x0 + inset, x1 - inset, y0 + inset, y1 - inset
    r = 7.0 if clockwise else 7.0 + 2 * off
    corners = [(x1 - r, y1 - r, 0.0), (x1 - r, y0 + r, -0.5 * math.pi), (x0 + r, y0 + r, math.pi), (x0 + r, y1 - r, 0.5 * math.pi)]
    pts = []
    for cx, cy, a0 in corners:  # clockwise order: NE, SE, SW, NW, each arc sweeping -90 degrees
        a = a0 + 0.5 * math.pi - np.linspace(0, 0.5 * math.pi, 12)
        pts.append(np.c_[cx + r * np.cos(a), cy + r * np.sin(a)])
    p = np.concatenate(pts)
    if not clockwise:
        p = p[::-1]
    p = np.concatenate([p, p[:1]])
    dense = [p[:1]]
    for a, b in zip(p[:-1], p[1:]):
        n = max(int(np.linalg.norm(b - a) / 0.5), 1)
        dense.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    dense = np.concatenate(dense)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    return Route(dense, s)


@dataclass
class SceneSpec:
    """One driving scene: the town seed, the traffic seed, frames and rate."""

    town_seed: int
    scene_seed: int
    frames: int = 40
    fps: float = 10.0
    blocks: int = 3
    parked_density: float = 0.55
    moving_vehicles: int = 14
    pedestrians: int = 12
    name: str = ""

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("town_seed", "scene_seed", "frames", "fps", "blocks", "parked_density", "moving_vehicles", "pedestrians", "name")}


# -- textures -----------------------------------------------------------------------------------


def _noise(rng, size, scales=(4, 16, 64), weights=(0.5, 0.3, 0.2)):
    import cv2

    out = np.zeros((size, size), np.float32)
    for s, w in zip(scales, weights):
        small = rng.random((s, s)).astype(np.float32)
        # Tileable: wrap before upsampling.
        big = cv2.resize(np.tile(small, (3, 3)), (3 * size, 3 * size), interpolation=cv2.INTER_CUBIC)[size : 2 * size, size : 2 * size]
        out += w * big
    return out


def make_textures(folder: Path, seed: int) -> dict[str, str]:
    """Write the town's texture images (sRGB PNG) to ``folder``; returns name -> file name."""
    import cv2

    rng = np.random.default_rng(seed + 7)
    folder.mkdir(parents=True, exist_ok=True)
    S = 256
    tex = {}

    def save(name, rgb):
        path = folder / f"{name}.png"
        cv2.imwrite(str(path), (np.clip(rgb, 0, 1)[..., ::-1] * 255).astype(np.uint8))
        tex[name] = path.name

    n = _noise(rng, S)
    speck = (rng.random((S, S)) < 0.04) * rng.uniform(-0.12, 0.12, (S, S))
    asphalt = 0.30 + 0.12 * (n - 0.5) + speck
    save("asphalt", np.repeat(asphalt[..., None], 3, -1) * [1.0, 1.0, 1.03])
    n = _noise(rng, S)
    pav = 0.62 + 0.10 * (n - 0.5)
    yy, xx = np.mgrid[0:S, 0:S]
    joints = ((xx % 64) < 3) | ((yy % 64) < 3)
    pav = np.where(joints, pav * 0.7, pav)
    save("paving", np.repeat(pav[..., None], 3, -1) * [1.0, 0.98, 0.94])
    n = _noise(rng, S, (8, 32, 128))
    grass = np.stack([0.20 + 0.10 * n, 0.36 + 0.14 * n, 0.12 + 0.06 * n], -1)
    save("grass", grass)
    n = _noise(rng, S, (16, 64, 128))
    save("roof", np.repeat((0.32 + 0.12 * (n - 0.5))[..., None], 3, -1))
    walls = [(0.78, 0.72, 0.62), (0.62, 0.32, 0.24), (0.70, 0.70, 0.70), (0.88, 0.86, 0.80), (0.52, 0.50, 0.48), (0.80, 0.65, 0.45)]
    for k, wall in enumerate(walls):
        n = _noise(rng, S, (8, 32, 128))
        img = np.asarray(wall, np.float32) * (0.9 + 0.2 * n[..., None])
        if k == 1:  # brick courses
            img = np.where(((yy % 16) < 2)[..., None], img * 0.75, img)
        # One tile = one 3.2 m floor and one 3.2 m bay: a window with a frame and a sill.
        wx0, wx1 = int(S * rng.uniform(0.18, 0.3)), int(S * rng.uniform(0.7, 0.82))
        wy0, wy1 = int(S * rng.uniform(0.15, 0.25)), int(S * rng.uniform(0.62, 0.72))
        glass = np.array([0.16, 0.20, 0.26]) * (0.8 + 0.4 * (yy[wy0:wy1, wx0:wx1, None] - wy0) / max(wy1 - wy0, 1))
        img[wy0 - 6 : wy1 + 6, wx0 - 6 : wx1 + 6] = np.asarray(wall) * 0.55
        img[wy0:wy1, wx0:wx1] = glass
        img[wy1 + 6 : wy1 + 12, wx0 - 10 : wx1 + 10] = 0.8
        save(f"facade{k}", img)
    return tex


# -- authoring ----------------------------------------------------------------------------------


class _Batch:
    """Triangles collected per material, written as one mesh each."""

    def __init__(self) -> None:
        self.v, self.f, self.uv, self.fc, self.n = [], [], [], [], 0

    def add(self, v, f, uv=None, fc=None) -> None:
        v = np.asarray(v, float)
        f = np.asarray(f, np.int64)
        self.v.append(v)
        self.f.append(f + self.n)
        self.n += len(v)
        if uv is not None:
            self.uv.append(np.asarray(uv, float).reshape(len(f), 3, 2))
        if fc is not None:
            self.fc.append(np.asarray(fc, float).reshape(len(f), 3))

    def quad(self, corners, uv_scale: float | None = None, uv=None) -> None:
        c = np.asarray(corners, float)
        f = np.array([[0, 1, 2], [0, 2, 3]])
        if uv is None and uv_scale is not None:
            uv = c[:, :2] / uv_scale
        self.add(c, f, None if uv is None else np.asarray(uv)[f])

    def empty(self) -> bool:
        return self.n == 0

    def write(self, author, path, **kw) -> None:
        if self.empty():
            return
        v, f = np.concatenate(self.v), np.concatenate(self.f)
        uvs = np.concatenate(self.uv) if self.uv else None
        fc = np.concatenate(self.fc) if self.fc else None
        author.mesh(path, v, f, uvs=uvs, face_colors=fc, **kw)


def _box_uv(lo, hi, tile_w, tile_h):
    """A box's 4 walls as quads with world-scaled uvs (u along the wall, v up), and its top."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    walls = []
    for a, b in (((x0, y0), (x1, y0)), ((x1, y0), (x1, y1)), ((x1, y1), (x0, y1)), ((x0, y1), (x0, y0))):
        length = math.hypot(b[0] - a[0], b[1] - a[1])
        c = [(a[0], a[1], z0), (b[0], b[1], z0), (b[0], b[1], z1), (a[0], a[1], z1)]
        uv = [(0, 0), (length / tile_w, 0), (length / tile_w, (z1 - z0) / tile_h), (0, (z1 - z0) / tile_h)]
        walls.append((c, uv))
    top = [(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)]
    return walls, top


def _segments(layout: TownLayout, road: Road):
    """Stretches of ``road`` between intersections: ``(start, end)`` along its running axis."""
    cross = layout.ys if road.axis == "y" else layout.xs
    lo, hi = (layout.extent[2], layout.extent[3]) if road.axis == "y" else (layout.extent[0], layout.extent[1])
    stops = [lo] + [v for c in cross for v in (c.pos - c.half_width, c.pos + c.half_width)] + [hi]
    return [(stops[k], stops[k + 1]) for k in range(0, len(stops), 2)]


def _to_world(road: Road, along, across, z=0.0):
    """Road coordinates (along its axis, across to its left when running +axis) to world xyz."""
    along, across = np.asarray(along, float), np.asarray(across, float)
    if road.axis == "x":  # runs along +x at y = pos; left is +y
        return np.stack([along, road.pos + across, np.full_like(along, z)], -1)
    return np.stack([road.pos - across, along, np.full_like(along, z)], -1)  # runs along +y; left is -x


def author_scene(spec: SceneSpec, folder: Path, rig) -> tuple[Path, dict]:
    """Author the scene's USD stage (and its textures) in ``folder``; returns the stage path and
    facts about the scene (counts, routes) for reports."""
    from vrkit.render.usd_author import StageAuthor

    layout = make_layout(spec.town_seed, spec.blocks)
    rng = np.random.default_rng([spec.town_seed, 17])
    tex_names = make_textures(folder / "textures", spec.town_seed)
    tex = {k: f"./textures/{v}" for k, v in tex_names.items()}
    a = StageAuthor(meters_per_unit=1.0, up_axis="Z", fps=spec.fps, frames=spec.frames)
    a.set_custom({"vrkit:sun": [float(v) for v in layout.sun], "vrkit:town_seed": int(spec.town_seed)})
    x0, x1, y0, y1 = layout.extent

    # Ground: asphalt over the town, terrain to the horizon.
    road = _Batch()
    road.quad([(x0, y0, 0), (x1, y0, 0), (x1, y1, 0), (x0, y1, 0)], uv_scale=6.0)
    a.xform("/World/Town")
    a.xform("/World/Town/Road"); a.label("/World/Town/Road", "road")
    road.write(a, "/World/Town/Road/asphalt", color=(1, 1, 1), texture=tex["asphalt"])
    terrain = _Batch()
    big = 1500.0
    for q in ([(-big, -big), (x0, -big), (x0, big), (-big, big)], [(x1, -big), (big, -big), (big, big), (x1, big)],
              [(x0, -big), (x1, -big), (x1, y0), (x0, y0)], [(x0, y1), (x1, y1), (x1, big), (x0, big)]):
        terrain.quad([(p[0], p[1], -0.02) for p in q], uv_scale=8.0)
    a.xform("/World/Town/Terrain"); a.label("/World/Town/Terrain", "terrain")
    terrain.write(a, "/World/Town/Terrain/grass", color=(1, 1, 1), texture=tex["grass"])

    # Blocks: a curb all round, a sidewalk ring, grass inside, buildings on the grass.
    curb, walk, grass = _Batch(), _Batch(), _Batch()
    facades = {k: _Batch() for k in range(6)}
    roofs = _Batch()
    zc = CURB_H
    n_buildings = 0
    for bx0, bx1, by0, by1, bi, bj in layout.blocks():
        if bx1 - bx0 < 8 or by1 - by0 < 8:
            continue
        walls, _ = _box_uv((bx0, by0, 0.0), (bx1, by1, zc), 1.0, 1.0)
        for c, uv in walls:
            curb.quad(c, uv=uv)
        ix0, ix1, iy0, iy1 = bx0 + SIDEWALK, bx1 - SIDEWALK, by0 + SIDEWALK, by1 - SIDEWALK
        for q in ([(bx0, by0), (bx1, by0), (bx1, iy0), (bx0, iy0)], [(bx0, iy1), (bx1, iy1), (bx1, by1), (bx0, by1)],
                  [(bx0, iy0), (ix0, iy0), (ix0, iy1), (bx0, iy1)], [(ix1, iy0), (bx1, iy0), (bx1, iy1), (ix1, iy1)]):
            walk.quad([(p[0], p[1], zc) for p in q], uv_scale=4.0)
        grass.quad([(ix0, iy0, zc), (ix1, iy0, zc), (ix1, iy1, zc), (ix0, iy1, zc)], uv_scale=8.0)
        outer = bi in (0, len(layout.xs)) or bj in (0, len(layout.ys))
        n_buildings += _buildings(rng, (ix0 + 1.0, ix1 - 1.0, iy0 + 1.0, iy1 - 1.0), facades, roofs, zc, layout, outer)
    for name, batch, label, kw in (("Curb", curb, "curb", {"color": (0.62, 0.62, 0.60)}),
                                   ("Sidewalk", walk, "sidewalk", {"color": (1, 1, 1), "texture": tex["paving"]}),
                                   ("Lawn", grass, "terrain", {"color": (1, 1, 1), "texture": tex["grass"]})):
        a.xform(f"/World/Town/{name}"); a.label(f"/World/Town/{name}", label)
        batch.write(a, f"/World/Town/{name}/mesh", **kw)
    a.xform("/World/Town/Buildings"); a.label("/World/Town/Buildings", "building")
    for k, batch in facades.items():
        batch.write(a, f"/World/Town/Buildings/facade{k}", color=(1, 1, 1), texture=tex[f"facade{k}"])
    roofs.write(a, "/World/Town/Buildings/roofs", color=(1, 1, 1), texture=tex["roof"])

    # Markings: centre lines, lane dividers, parking edge lines, stop lines, crosswalks.
    white, yellow = _Batch(), _Batch()
    for r in layout.xs + layout.ys:
        for s0, s1 in _segments(layout, r):
            if s1 - s0 < 6:
                continue
            _stripe(yellow, r, s0 + 4.0, s1 - 4.0, 0.18, 0.12)
            _stripe(yellow, r, s0 + 4.0, s1 - 4.0, -0.18, 0.12)
            for side in (-1, 1):
                for lane in range(1, r.lanes):
                    for d0 in np.arange(s0 + 5.0, s1 - 5.0, 9.0):
                        _stripe(white, r, d0, min(d0 + 3.0, s1 - 5.0), side * lane * LANE, 0.12)
                _stripe(white, r, s0 + 4.0, s1 - 4.0, side * r.lanes * LANE, 0.1)
            # Crosswalk and stop line at each end that meets an intersection.
            lo_end, hi_end = (layout.extent[2], layout.extent[3]) if r.axis == "y" else (layout.extent[0], layout.extent[1])
            for end, sgn in ((s0, 1), (s1, -1)):
                if end in (lo_end, hi_end):  # the town's edge, not an intersection
                    continue
                for k in np.arange(-r.half_width + 0.6, r.half_width - 0.4, 1.0):
                    c = _to_world(r, [end + sgn * 0.8, end + sgn * 3.8, end + sgn * 3.8, end + sgn * 0.8], [k, k, k + 0.5, k + 0.5], 0.012)
                    white.quad(c if sgn > 0 else c[::-1])
                # Stop line across the lanes arriving at this end (right-hand traffic).
                lanes = (0.0, -r.lanes * LANE) if sgn < 0 else (0.0, r.lanes * LANE)
                lo, hi = min(lanes), max(lanes)
                c = _to_world(r, [end + sgn * 4.6, end + sgn * 5.0, end + sgn * 5.0, end + sgn * 4.6], [lo, lo, hi, hi], 0.012)
                white.quad(c if sgn > 0 else c[::-1])
    a.xform("/World/Town/Markings"); a.label("/World/Town/Markings", "lane_marking")
    white.write(a, "/World/Town/Markings/white", color=(0.85, 0.85, 0.82))
    yellow.write(a, "/World/Town/Markings/yellow", color=(0.85, 0.65, 0.12))

    # Vegetation and poles along the sidewalks.
    veg_trunk, veg_crown, poles = _Batch(), _Batch(), _Batch()
    for r in layout.xs + layout.ys:
        for s0, s1 in _segments(layout, r):
            for side in (-1, 1):
                across = side * (r.half_width + 1.3)
                for d in np.arange(s0 + 8.0 + rng.uniform(0, 6), s1 - 8.0, rng.uniform(11, 17)):
                    if rng.random() < 0.75:
                        p = _to_world(r, [d], [across], CURB_H)[0]
                        for cls, v, f, fc in shapes.tree(rng, p):
                            (veg_crown if len(f) > 40 else veg_trunk).add(v, f, fc=fc)
                for d in np.arange(s0 + 12.0, s1 - 6.0, 32.0):
                    p = _to_world(r, [d + (side > 0) * 16], [side * (r.half_width + 0.5)], CURB_H)[0]
                    facing = _to_world(r, [0.0], [-side], 0.0)[0][:2] - _to_world(r, [0.0], [0.0], 0.0)[0][:2]
                    v, f = shapes.street_light(p, facing / np.linalg.norm(facing))
                    poles.add(v, f)
    a.xform("/World/Town/Vegetation"); a.label("/World/Town/Vegetation", "vegetation")
    veg_trunk.write(a, "/World/Town/Vegetation/trunks")
    veg_crown.write(a, "/World/Town/Vegetation/crowns")
    a.xform("/World/Town/Poles"); a.label("/World/Town/Poles", "pole")
    poles.write(a, "/World/Town/Poles/mesh", color=(0.35, 0.36, 0.38))

    facts = _traffic(a, spec, layout, rig)
    facts["buildings"] = n_buildings
    path = folder / "scene.usdc"
    a.save(path)
    return path, facts


def _stripe(batch: _Batch, road: Road, s0: float, s1: float, across: float, width: float) -> None:
    if s1 <= s0:
        return
    c = _to_world(road, [s0, s1, s1, s0], [across - width / 2, across - width / 2, across + width / 2, across + width / 2], 0.01)
    batch.quad(c)


def _buildings(rng, rect, facades, roofs, z0, layout, outer: bool) -> int:
    """Rows of buildings along the four sides of a block's inner rectangle."""
    x0, x1, y0, y1 = rect
    count = 0
    if x1 - x0 < 6 or y1 - y0 < 6:
        return 0
    # Along each side: (start corner, unit direction along, inward normal, side length).
    sides = [((x0, y0), (1, 0), (0, 1), x1 - x0), ((x1, y0), (0, 1), (-1, 0), y1 - y0),
             ((x1, y1), (-1, 0), (0, -1), x1 - x0), ((x0, y1), (0, -1), (1, 0), y1 - y0)]
    span = min(x1 - x0, y1 - y0)
    for (sx, sy), (ux, uy), (nx, ny), length in sides:
        t = rng.uniform(0, 4)
        while t < length - 6:
            w = min(rng.uniform(9, 26), length - t)
            depth = min(rng.uniform(9, 20), span / 2 - 0.5)
            if rng.random() < 0.15 or depth < 4:
                t += w + rng.uniform(2, 6)
                continue
            height = rng.uniform(5, 14) if outer else rng.choice([rng.uniform(6, 14), rng.uniform(12, 34)], p=[0.6, 0.4])
            ax, ay = sx + ux * t, sy + uy * t
            bx, by = ax + ux * w + nx * depth, ay + uy * w + ny * depth
            lo = (min(ax, bx), min(ay, by), z0)
            hi = (max(ax, bx), max(ay, by), z0 + height)
            walls, top = _box_uv(lo, hi, 3.2, 3.2)
            style = int(rng.integers(len(facades)))
            for c, uv in walls:
                facades[style].quad(c, uv=uv)
            roofs.quad(top, uv_scale=10.0)
            count += 1
            t += w + (rng.uniform(1.5, 5) if rng.random() < 0.3 else 0.0)
    return count


def _pose_matrix(xy, heading, z=0.0) -> np.ndarray:
    m = np.eye(4)
    c, s = math.cos(heading), math.sin(heading)
    m[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    m[:3, 3] = (xy[0], xy[1], z)
    return m


def _object_prim(a, path: str, label: str, instance: int, parts, matrices, times=None, form: str | None = None) -> None:
    """A labelled object: an xform (animated when ``times`` is given) over one mesh of all its
    parts, coloured per face. One prim per part made writing and reading the stage most of the
    cost of a scene (hundreds of parked cars, six parts each); the renderer merges an object's
    meshes anyway."""
    a.xform(path, matrices, times=times)
    # Alternate the two forms of semantic label (UsdSemantics, the legacy attribute): real exports
    # mix them, so every scene exercises both reader paths.
    a.label(path, label, form=form or ("labels" if instance % 2 else "legacy"), instance=instance)
    batch = _Batch()
    for part in parts:
        colours = part.face_colors if part.face_colors is not None else np.broadcast_to(part.color, (len(part.faces), 3))
        batch.add(part.vertices, part.faces, fc=colours)
    batch.write(a, f"{path}/mesh")


def _vehicle_prim(a, path, kind, rng, instance, matrices, times) -> tuple[str, np.ndarray]:
    cat, size, parts = shapes.vehicle(kind, rng)
    _object_prim(a, path, cat, instance, parts, matrices, times)
    return cat, size


def _pick_kind(rng) -> str:
    kinds = list(shapes.VEHICLE_KINDS)
    p = np.array([shapes.VEHICLE_KINDS[k][6] for k in kinds])
    return kinds[rng.choice(len(kinds), p=p / p.sum())]


def _traffic(a, spec: SceneSpec, layout: TownLayout, rig) -> dict:
    """Ego route with cameras, moving vehicles, parked vehicles and pedestrians."""
    rng = np.random.default_rng([spec.town_seed, spec.scene_seed, 99])
    times = np.arange(spec.frames) / spec.fps
    n_blocks = len(layout.xs) - 1

    def random_loop():
        i0 = int(rng.integers(0, n_blocks)); i1 = int(rng.integers(i0 + 1, n_blocks + 1))
        j0 = int(rng.integers(0, n_blocks)); j1 = int(rng.integers(j0 + 1, n_blocks + 1))
        cw = bool(rng.random() < 0.5)
        road_lanes = min(r.lanes for r in (layout.xs[i0], layout.xs[i1], layout.ys[j0], layout.ys[j1]))
        return (i0, i1, j0, j1, cw, int(rng.integers(0, road_lanes)))

    ego_loop = random_loop()
    ego_route = lane_loop(layout, *ego_loop)
    ego_speed = rng.uniform(6.0, 10.0)
    ego_start = rng.uniform(0, ego_route.length)
    ego_xy, ego_yaw = ego_route.pose(ego_start + ego_speed * times)
    ego_m = np.stack([_pose_matrix(p, h) for p, h in zip(ego_xy, ego_yaw)])
    a.xform("/World/Ego", ego_m, times=times)
    for cam in rig.cameras:
        a.camera(f"/World/Ego/{cam.name}", cam)

    inst = 1
    a.xform("/World/Vehicles")
    moving = 0
    # Traffic ahead of and behind the ego on its own lane, at its speed, so nothing overlaps it.
    paths = [ego_xy]  # every moving vehicle's positions, to keep them from driving through each other
    for gap in rng.choice([-1, 1], size=2) * rng.uniform(12, 30, size=2):
        xy, yaw = ego_route.pose(ego_start + gap + ego_speed * times)
        if any(np.min(np.linalg.norm(xy - other, axis=1)) < 9.0 for other in paths[1:]):
            continue
        paths.append(xy)
        m = np.stack([_pose_matrix(p, h) for p, h in zip(xy, yaw)])
        _vehicle_prim(a, f"/World/Vehicles/M{inst:04d}", _pick_kind(rng), rng, inst, m, times)
        inst += 1
        moving += 1
    placed = 0
    for _ in range(4 * spec.moving_vehicles):  # tries: some routes are refused below
        if placed == spec.moving_vehicles:
            break
        loop = random_loop()
        route = lane_loop(layout, *loop)
        speed = rng.uniform(4.0, 11.0)
        start = rng.uniform(0, route.length)
        xy, yaw = route.pose(start + speed * times)
        # Keep vehicles out of each other's way (and the ego's): skip one that ever comes within
        # 6 m of another at the same instant.
        if any(np.min(np.linalg.norm(xy - other, axis=1)) < 6.0 for other in paths):
            continue
        paths.append(xy)
        m = np.stack([_pose_matrix(p, h) for p, h in zip(xy, yaw)])
        _vehicle_prim(a, f"/World/Vehicles/M{inst:04d}", _pick_kind(rng), rng, inst, m, times)
        inst += 1
        moving += 1
        placed += 1
    parked = 0
    for r in layout.xs + layout.ys:
        for s0, s1 in _segments(layout, r):
            for side in (-1, 1):
                d = s0 + 7.0 + rng.uniform(0, 3)
                while d < s1 - 7.0:
                    kind = _pick_kind(rng)
                    if kind in ("bus", "construction") and rng.random() < 0.7:
                        kind = "sedan"
                    cat, size, parts = shapes.vehicle(kind, rng)
                    if d + size[0] > s1 - 7.0:
                        break
                    if rng.random() < spec.parked_density:
                        centre = _to_world(r, [d + size[0] / 2], [side * (r.half_width - PARKING / 2 - 0.05)], 0.0)[0]
                        heading = (0.0 if r.axis == "x" else math.pi / 2) + (math.pi if side < 0 else 0.0)
                        if np.min(np.linalg.norm(ego_xy - centre[:2], axis=1)) > 2.0:
                            _object_prim(a, f"/World/Vehicles/P{inst:04d}", cat, inst, parts,
                                         _pose_matrix(centre[:2], heading + rng.normal(0, 0.02)))
                            inst += 1
                            parked += 1
                    d += size[0] + rng.uniform(1.0, 4.0)
    a.xform("/World/People")
    walkers = 0
    for _ in range(spec.pedestrians):
        r = (layout.xs + layout.ys)[int(rng.integers(len(layout.xs) + len(layout.ys)))]
        s0, s1 = _segments(layout, r)[int(rng.integers(1, len(_segments(layout, r)) - 1))]
        side = rng.choice([-1, 1])
        d0 = rng.uniform(s0 + 2, s1 - 2)
        direction = rng.choice([-1, 1])
        along = d0 + direction * 1.3 * times
        across = side * (r.half_width + SIDEWALK * rng.uniform(0.3, 0.8))
        pts = _to_world(r, along, np.full_like(along, across), CURB_H)
        heading = math.atan2(*(_to_world(r, [direction], [0.0])[0][:2] - _to_world(r, [0.0], [0.0])[0][:2])[::-1])
        m = np.stack([_pose_matrix(p[:2], heading, CURB_H) for p in pts])
        cat, size, parts = shapes.pedestrian(rng)
        _object_prim(a, f"/World/People/H{inst:04d}", cat, inst, parts, m, times, form="labels")
        inst += 1
        walkers += 1
    return {"moving_vehicles": moving, "parked_vehicles": parked, "pedestrians": walkers, "ego_loop": list(ego_loop)}
