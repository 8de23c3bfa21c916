"""The scene families of the simulator, each a set of static meshes per label (and a road to follow):

city     a Manhattan grid: roads, kerbs, building blocks, poles with retroreflective signs, trees, parked cars
rural    a winding road over rolling, sloped terrain: open fields, hedges, tree clusters, fences, poles, a noise
         wall, farm buildings
parking  a large flat lot: rows of parked cars between aisles, light poles, planted islands, a building
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from .config import SimConfig
from .meshes import RETROREFLECTIVE, MeshBuilder, car


@dataclass
class Scene:
    """A scene's static meshes (per label), and for scenes with a road to follow (rural), its centre line."""

    static: dict[str, MeshBuilder]
    extent: int  # blocks per side (city)
    road: np.ndarray | None = None  # (P, 2) centre line of the road the vehicle drives, every ROAD_STEP m
    terrain: Terrain | None = None  # ground height; None: flat at z = 0


def build_city(cfg: SimConfig, rng: np.random.Generator, extent: int = 8) -> Scene:
    """A grid of blocks: a road plane, and on each block a kerb-high sidewalk, buildings along its
    edges, poles, signs, trees and bushes along its kerbs, and cars parked beside them."""
    b = {name: MeshBuilder() for name in ("road", "sidewalk", "building", "pole", "traffic-sign", "trunk", "vegetation", "car")}
    size = cfg.block * extent
    half_w = cfg.street_width / 2
    b["road"].box((-size, -size, -0.2), (2 * size, 2 * size, 0.0), 0.12)
    for i in range(-1, 2 * extent):
        for j in range(-1, 2 * extent):
            x0, y0 = i * cfg.block + half_w, j * cfg.block + half_w  # block corner (streets on grid lines)
            x1, y1 = (i + 1) * cfg.block - half_w, (j + 1) * cfg.block - half_w
            if min(x0, y0) > size or max(x1, y1) < -size * 0.5:
                continue
            block = (x0, y0, x1, y1)
            b["sidewalk"].box((x0, y0, 0.0), (x1, y1, 0.15), 0.3)  # kerb-high sidewalk slab
            _buildings(b["building"], block, rng)
            _kerb_objects(b, block, rng)
            _parked_cars(b["car"], block, rng)
    return Scene(b, extent)


def _buildings(mesh: MeshBuilder, block: tuple[float, float, float, float], rng: np.random.Generator) -> None:
    """A row of buildings along each edge of the block, with gaps and facade relief."""
    x0, y0, x1, y1 = block
    for side in range(4):
        u = 0.0
        length = x1 - x0 - 6
        while u < length - 6:
            w = rng.uniform(8, 22)
            if rng.random() < 0.2:  # a gap
                u += w
                continue
            w = min(w, length - u)
            depth, height = rng.uniform(8, 14), rng.uniform(5, 20)
            refl = rng.uniform(0.25, 0.65)
            if side == 0:
                lo, hi = (x0 + 3 + u, y0 + 3, 0), (x0 + 3 + u + w, y0 + 3 + depth, height)
            elif side == 1:
                lo, hi = (x0 + 3 + u, y1 - 3 - depth, 0), (x0 + 3 + u + w, y1 - 3, height)
            elif side == 2:
                lo, hi = (x0 + 3, y0 + 3 + u, 0), (x0 + 3 + depth, y0 + 3 + u + w, height)
            else:
                lo, hi = (x1 - 3 - depth, y0 + 3 + u, 0), (x1 - 3, y0 + 3 + u + w, height)
            mesh.box(lo, hi, refl)
            for _ in range(rng.integers(0, 4)):  # balconies, porches, signs: facade relief
                c = rng.uniform(lo, hi)
                ext = rng.uniform((0.6, 0.6, 0.3), (2.5, 2.5, 1.2))
                mesh.box(c - ext, c + ext, refl * rng.uniform(0.7, 1.3))
            u += w + rng.uniform(0, 3)


def _kerb_objects(b: dict[str, MeshBuilder], block: tuple[float, float, float, float], rng: np.random.Generator) -> None:
    """Poles with traffic signs, bushes and trees along the block's kerbs."""
    x0, y0, x1, y1 = block
    for _ in range(rng.integers(10, 20)):
        edge = rng.integers(4)
        t = rng.uniform(0.05, 0.95)
        px = x0 + t * (x1 - x0) if edge < 2 else (x0 + 1.0 if edge == 2 else x1 - 1.0)
        py = (y0 + 1.0 if edge == 0 else y1 - 1.0) if edge < 2 else y0 + t * (y1 - y0)
        kind = rng.random()
        if kind < 0.35:
            b["pole"].cylinder(px, py, 0.15, 0.12, rng.uniform(4, 8), 0.55)
            # a 0.6 m sign at 2.3 m, facing along the street (so approaching traffic sees it)
            half = (0.02, 0.3, 0.3) if edge < 2 else (0.3, 0.02, 0.3)
            centre = np.array([px, py, 2.3])
            b["traffic-sign"].box(centre - half, centre + half, RETROREFLECTIVE)
        elif kind < 0.6:  # a bush
            b["vegetation"].sphere((px, py, 0.6), rng.uniform(0.5, 1.0), 0.2)
        else:
            b["trunk"].cylinder(px, py, 0.15, 0.2, 2.5, 0.3)
            b["vegetation"].sphere((px, py, 3.6), rng.uniform(1.4, 2.4), 0.22)


def _parked_cars(mesh: MeshBuilder, block: tuple[float, float, float, float], rng: np.random.Generator) -> None:
    x0, y0, x1, y1 = block
    for _ in range(rng.integers(3, 9)):
        edge = rng.integers(4)
        t = rng.uniform(0.1, 0.9)
        if edge < 2:
            cx, cy, yaw = x0 + t * (x1 - x0), (y0 - 2.3 if edge == 0 else y1 + 2.3), 0.0
        else:
            cx, cy, yaw = (x0 - 2.3 if edge == 2 else x1 + 2.3), y0 + t * (y1 - y0), math.pi / 2
        car(mesh, cx, cy, yaw, rng.uniform(0.3, 0.9))


@dataclass(frozen=True)
class Terrain:
    """Rolling ground: a constant grade plus two long undulations (m), smooth enough to drive."""

    grade: tuple[float, float]  # dz/dx, dz/dy
    waves: tuple[tuple[float, float, float, float], ...]  # (amplitude m, wavelength m, direction rad, phase)

    @classmethod
    def random(cls, rng: np.random.Generator) -> Terrain:
        angle = rng.uniform(0, 2 * math.pi)
        slope = rng.uniform(0.01, 0.05)  # 1-5 % grade
        waves = tuple((rng.uniform(0.8, 2.5), rng.uniform(90, 220), rng.uniform(0, 2 * math.pi), rng.uniform(0, 2 * math.pi)) for _ in range(2))
        return cls((slope * math.cos(angle), slope * math.sin(angle)), waves)

    def height(self, x, y):
        z = self.grade[0] * np.asarray(x) + self.grade[1] * np.asarray(y)
        for amplitude, wavelength, direction, phase in self.waves:
            z = z + amplitude * np.sin(2 * math.pi * (np.cos(direction) * x + np.sin(direction) * y) / wavelength + phase)
        return z


ROAD_STEP = 2.0  # m between centre-line points of a rural road


def build_rural(cfg: SimConfig, rng: np.random.Generator) -> Scene:
    """A winding two-lane road over rolling terrain: fields, hedges, tree clusters, fence and utility
    poles, a long noise wall, farm buildings, signs. Everything stands on the terrain."""
    terrain = Terrain.random(rng)
    length = cfg.frames * cfg.frame_step * cfg.speeds[1] * 0.1 + 400
    heading, curvature, pts = 0.0, 0.0, [np.zeros(2)]
    for _ in range(int(length / ROAD_STEP)):  # curvature as a bounded random walk: bends of 150+ m radius
        curvature = float(np.clip(0.97 * curvature + rng.normal(0, 0.0006), -1 / 150, 1 / 150))
        heading += curvature * ROAD_STEP
        pts.append(pts[-1] + ROAD_STEP * np.array([math.cos(heading), math.sin(heading)]))
    road = np.asarray(pts)
    b = {name: MeshBuilder() for name in ("road", "terrain", "building", "fence", "pole", "traffic-sign", "trunk", "vegetation")}
    _terrain_mesh(b["terrain"], terrain, road, reach=110.0, cell=4.0)
    _road_ribbon(b["road"], terrain, road, half_width=3.5)
    tangent = np.gradient(road, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    left = np.c_[-tangent[:, 1], tangent[:, 0]]
    at = lambda i, offset: road[i] + offset * left[i]  # noqa: E731  (a point beside the road)
    ground = lambda xy: float(terrain.height(xy[0], xy[1]))  # noqa: E731
    for i in range(0, len(road), 20):  # utility poles every 40 m, 6 m to the right
        x, y = at(i, -6.0)
        b["pole"].cylinder(x, y, ground((x, y)), 0.15, 9.0, 0.5)
    for i in range(30, len(road), int(rng.integers(60, 100))):  # a retroreflective sign every 120-200 m
        x, y = at(i, 4.5)
        b["pole"].cylinder(x, y, ground((x, y)), 0.05, 2.0, 0.55)
        centre = np.array([x, y, ground((x, y)) + 2.3])
        half = np.array([0.02, 0.3, 0.3]) if abs(tangent[i, 0]) > abs(tangent[i, 1]) else np.array([0.3, 0.02, 0.3])
        b["traffic-sign"].box(centre - half, centre + half, RETROREFLECTIVE)
    i = 0
    while i < len(road) - 30:  # stretches: open field, hedge, fence, trees, farm, or the noise wall
        stretch = int(rng.integers(15, 60))  # 30-120 m
        kind = rng.choice(["field", "hedge", "fence", "trees", "farm", "wall"], p=[0.32, 0.18, 0.16, 0.2, 0.09, 0.05])
        side = rng.choice([-1.0, 1.0])
        if kind == "hedge":
            for j in range(i, min(i + stretch, len(road)), 2):
                x, y = at(j, side * rng.uniform(6.0, 7.0))
                b["vegetation"].box((x - 1.6, y - 1.6, ground((x, y))), (x + 1.6, y + 1.6, ground((x, y)) + rng.uniform(1.2, 2.2)), 0.2)
        elif kind == "fence":
            for j in range(i, min(i + stretch, len(road)), 2):  # posts every 4 m with two rails
                x, y = at(j, side * 9.0)
                b["fence"].cylinder(x, y, ground((x, y)), 0.06, 1.3, 0.35)
        elif kind == "trees":
            for _ in range(int(rng.integers(6, 25))):
                j = int(rng.integers(i, min(i + stretch, len(road))))
                x, y = at(j, side * rng.uniform(9.0, 45.0))
                z0, trunk = ground((x, y)), rng.uniform(2.0, 5.0)
                b["trunk"].cylinder(x, y, z0, rng.uniform(0.15, 0.35), trunk, 0.3)
                b["vegetation"].sphere((x, y, z0 + trunk + 1.0), rng.uniform(1.5, 3.5), 0.22)
        elif kind == "farm":
            x, y = at(i + stretch // 2, side * rng.uniform(20.0, 45.0))
            w, d, h = rng.uniform(10, 25), rng.uniform(8, 16), rng.uniform(4, 9)
            b["building"].box((x - w / 2, y - d / 2, ground((x, y)) - 0.5), (x + w / 2, y + d / 2, ground((x, y)) + h), rng.uniform(0.3, 0.6))
        elif kind == "wall":  # a noise barrier: a long, featureless surface right beside the road
            for j in range(i, min(i + stretch, len(road)), 2):
                x, y = at(j, side * 6.0)
                b["building"].box((x - 1.6, y - 1.6, ground((x, y)) - 0.3), (x + 1.6, y + 1.6, ground((x, y)) + 3.0), 0.4)
        i += stretch
    return Scene(b, 0, road=road, terrain=terrain)


def _terrain_mesh(mesh: MeshBuilder, terrain: Terrain, road: np.ndarray, reach: float, cell: float) -> None:
    """The terrain as a triangle grid over every cell within ``reach`` of the road (what a sensor on it sees)."""
    from scipy.spatial import cKDTree

    lo, hi = road.min(axis=0) - reach, road.max(axis=0) + reach
    gx, gy = np.arange(lo[0], hi[0] + cell, cell), np.arange(lo[1], hi[1] + cell, cell)
    cx, cy = np.meshgrid(gx[:-1] + cell / 2, gy[:-1] + cell / 2, indexing="ij")
    near = cKDTree(road).query(np.c_[cx.ravel(), cy.ravel()], distance_upper_bound=reach)[0] < reach
    ii, jj = np.unravel_index(np.flatnonzero(near), cx.shape)
    vx, vy = np.meshgrid(gx, gy, indexing="ij")
    vertices = np.c_[vx.ravel(), vy.ravel(), terrain.height(vx.ravel(), vy.ravel())]
    v = lambda i, j: i * len(gy) + j  # noqa: E731
    a, b_, c, d = v(ii, jj), v(ii + 1, jj), v(ii + 1, jj + 1), v(ii, jj + 1)
    used, triangles = np.unique(np.r_[a, b_, c, d], return_inverse=True)
    a, b_, c, d = np.split(triangles, 4)
    grid = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices[used]), o3d.utility.Vector3iVector(np.r_[np.c_[a, b_, c], np.c_[a, c, d]]))
    mesh.add(grid, 0.18)  # grass and soil


def _road_ribbon(mesh: MeshBuilder, terrain: Terrain, road: np.ndarray, half_width: float) -> None:
    """Asphalt along the centre line, 3 cm above the terrain (its own label and reflectivity)."""
    tangent = np.gradient(road, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    left = np.c_[-tangent[:, 1], tangent[:, 0]]
    edges = [road + half_width * left, road - half_width * left]
    vertices = np.concatenate([np.c_[e, terrain.height(e[:, 0], e[:, 1]) + 0.03] for e in edges])
    n = len(road)
    k = np.arange(n - 1)
    triangles = np.r_[np.c_[k, k + n, k + 1], np.c_[k + 1, k + n, k + n + 1]]
    mesh.add(o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles)), 0.12)


PARKING_AISLE = 18.0  # m between drive aisles (two rows of cars between neighbours)
PARKING_CROSS = 54.0  # m between cross aisles


def build_parking(cfg: SimConfig, rng: np.random.Generator, aisles: int = 9, crossings: int = 4) -> Scene:
    """A flat lot: rows of parked cars between the aisles (x = i * 18 m), cross aisles every 54 m, light
    poles on the planted islands between the rows, a long building along its far side."""
    b = {name: MeshBuilder() for name in ("parking", "sidewalk", "building", "pole", "traffic-sign", "vegetation", "car")}
    width, depth = (aisles - 1) * PARKING_AISLE, (crossings - 1) * PARKING_CROSS
    b["parking"].box((-60, -60, -0.2), (width + 60, depth + 60, 0.0), 0.14)
    for i in range(aisles - 1):
        x0 = i * PARKING_AISLE + 3.5  # the lane along aisle i is 7 m wide
        x1 = (i + 1) * PARKING_AISLE - 3.5
        for j in range(crossings - 1):
            y0, y1 = j * PARKING_CROSS + 4.0, (j + 1) * PARKING_CROSS - 4.0
            xm = (x0 + x1) / 2
            b["sidewalk"].box((xm - 0.6, y0, 0.0), (xm + 0.6, y1, 0.15), 0.3)  # the island between two rows
            for end in (y0 + 1.5, y1 - 1.5):
                b["vegetation"].sphere((xm, end, 0.7), rng.uniform(0.6, 1.2), 0.2)
            b["pole"].cylinder(xm, (y0 + y1) / 2, 0.15, 0.15, 8.0, 0.5)
            for yc in np.arange(y0 + 1.3, y1 - 1.3, 2.6):  # the stalls, head to head, ~80 % taken
                for xc in (x0 + 2.2, x1 - 2.2):
                    if rng.random() < 0.8:
                        car(b["car"], xc + rng.normal(0, 0.1), yc + rng.normal(0, 0.1), rng.normal(0, 0.03), rng.uniform(0.3, 0.9))
    b["building"].box((-20, depth + 25, 0.0), (width + 20, depth + 45, rng.uniform(6, 12)), rng.uniform(0.3, 0.6))
    for k in range(4):  # signs at the lot's entries
        centre = np.array([k * width / 3, -8.0, 2.3])
        b["pole"].cylinder(centre[0], centre[1] - 0.1, 0.0, 0.05, 2.0, 0.55)
        b["traffic-sign"].box(centre - (0.3, 0.02, 0.3), centre + (0.3, 0.02, 0.3), RETROREFLECTIVE)
    return Scene(b, aisles)
