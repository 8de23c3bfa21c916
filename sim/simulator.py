"""A LiDAR simulator with snow and exact ground truth, on Open3D's RaycastingScene.

    scene     one of SCENES:
              city     a Manhattan grid: roads, kerbs, building blocks, poles with retroreflective signs,
                       trees, parked and moving cars
              rural    a winding country road over rolling, sloped terrain: open fields (feature-poor),
                       tree clusters and hedges (vegetation-heavy), fence and utility poles, a long noise
                       wall, a few farm buildings, oncoming cars
              parking  a large flat lot: rows of parked cars between aisles, light poles, planted islands,
                       a building along one side
    drive     a vehicle trajectory along the scene's roads (10 Hz; ``frame_step`` keeps every k-th scan)
    sensor    the chosen beam pattern (hdl64 / vlp32 / vlp16 / os1-128), its mounting height and tilt,
              range noise and dropouts
    intensity reflectivity x |cos incidence| x range fall-off, on the sensor's scale (0..255, or
              0..1 as KITTI stores it: ``intensity_scale``)
    snow      as measured on real WADS scans (docs/accuracy.md, "Simulated snow vs real snow"): falling-
              snow returns dense 4-11 m from the sensor and sparser farther out (~5 % of returns at
              'heavy'), 99 % of them at intensity 0 and a few brighter (0.2 % above the paper's mask);
              accumulated snow on most of the ground at 'heavy', dimmer than the road

Writes the KITTI layout (velodyne/*.bin, poses.txt, times.txt, calib.txt) and per-point labels in
SemanticKITTI .label format. The same seed gives identical bytes.
"""

from __future__ import annotations

import json
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

from ..runtime.errors import UsageError
from ..runtime.files import atomic_directory
from ..runtime.poses import format_kitti
from ..runtime.solver import euler_zyx_to_matrix

# SemanticKITTI label ids (lower 16 bits of a .label entry)
LABELS = {
    "car": 10, "road": 40, "parking": 44, "sidewalk": 48, "building": 50, "fence": 51, "vegetation": 70, "trunk": 71,
    "terrain": 72, "pole": 80, "traffic-sign": 81, "moving-car": 252,
}  # fmt: skip
GROUND_LABELS = ("road", "parking", "sidewalk", "terrain")  # where accumulated snow lies
# retroreflective sheeting returns far more than any diffuse surface: signs saturate the 0..255 scale,
# as in real scans, which is what puts the paper's tau = 0.01 max(I) at ~2.55 (above almost all snow)
RETROREFLECTIVE = 5.0
FALLING_SNOW = 110
ACCUMULATED_SNOW = 111


@dataclass(frozen=True)
class Sensor:
    name: str
    elevations_deg: tuple[float, float]  # lowest, highest beam
    beams: int
    azimuth_steps: int
    max_range: float
    height: float  # m above the road
    range_noise: float  # m, 1 sigma
    dropout: float  # fraction of rays with no return


SENSORS = {
    "hdl64": Sensor("hdl64", (-24.8, 2.0), 64, 1800, 120.0, 1.73, 0.02, 0.02),
    "vlp32": Sensor("vlp32", (-25.0, 15.0), 32, 1800, 200.0, 1.80, 0.03, 0.02),
    "os1-128": Sensor("os1-128", (-22.5, 22.5), 128, 1024, 120.0, 1.80, 0.02, 0.03),
    "vlp16": Sensor("vlp16", (-15.0, 15.0), 16, 1800, 100.0, 1.80, 0.03, 0.02),
}
SCENES = ("city", "rural", "parking")
# m/s, the speed range of each scene's drive where SimConfig.speed_range is not given
SCENE_SPEEDS = {"city": (4.0, 11.0), "rural": (12.0, 25.0), "parking": (2.0, 5.0)}
# fraction of returns that are falling snow, and fraction of ground covered by accumulated snow
# (heavy: WADS sequence 36 has 5.5 % falling snow and 38 % accumulated snow among its returns)
SNOW_LEVELS = {"none": (0.0, 0.0), "light": (0.015, 0.2), "heavy": (0.05, 0.65)}
# falling-snow intensity on the 0..255 scale, as on WADS: (share of flakes, low, high); the rest return 0
FLAKE_INTENSITY = ((0.008, 1.0, 5.0), (0.002, 10.0, 25.0))


@dataclass(frozen=True)
class SimConfig:
    frames: int = 100
    snow: str = "heavy"
    seed: int = 0
    sensor: str = "hdl64"
    scene: str = "city"  # one of SCENES
    block: float = 60.0  # m between street centre lines (city)
    street_width: float = 14.0
    speed_range: tuple[float, float] | None = None  # m/s; None: the scene's (SCENE_SPEEDS)
    moving_cars: int = 4
    sensor_height: float | None = None  # m above the ground; None: the sensor's usual mounting
    sensor_tilt_deg: float = 0.0  # mounting pitch, positive nose down (the scans are in the tilted sensor frame)
    intensity_scale: float = 255.0  # full scale of the intensity field: 255 (Velodyne, WADS) or 1 (KITTI .bin)
    frame_step: int = 1  # keep every k-th scan of the 10 Hz drive: k x the motion between scans, at 10 / k Hz

    def __post_init__(self):
        if self.snow not in SNOW_LEVELS:
            raise UsageError(f"snow must be one of {', '.join(SNOW_LEVELS)}, got {self.snow!r}")
        if self.sensor not in SENSORS:
            raise UsageError(f"sensor must be one of {', '.join(SENSORS)}, got {self.sensor!r}")
        if self.scene not in SCENES:
            raise UsageError(f"scene must be one of {', '.join(SCENES)}, got {self.scene!r}")
        if self.frames < 1 or self.frame_step < 1:
            raise UsageError("frames and frame_step must be >= 1")
        if self.intensity_scale <= 0 or (self.sensor_height is not None and not 0.3 <= self.sensor_height <= 5.0):
            raise UsageError("intensity_scale must be > 0 and sensor_height within 0.3..5 m")

    @property
    def speeds(self) -> tuple[float, float]:
        return self.speed_range or SCENE_SPEEDS[self.scene]

    @property
    def height(self) -> float:
        return self.sensor_height if self.sensor_height is not None else SENSORS[self.sensor].height

    @property
    def scan_interval(self) -> float:
        return 0.1 * self.frame_step  # s between kept scans


# ---------------------------------------------------------------- city
class _MeshBuilder:
    """Accumulates boxes/cylinders of one label into a triangle mesh with per-triangle reflectivity."""

    def __init__(self):
        self.vertices, self.triangles, self.reflect, self.count = [], [], [], 0

    def add(self, mesh: o3d.geometry.TriangleMesh, reflectivity: float) -> None:
        v = np.asarray(mesh.vertices)
        t = np.asarray(mesh.triangles) + self.count
        self.vertices.append(v)
        self.triangles.append(t)
        self.reflect.append(np.full(len(t), reflectivity, np.float32))
        self.count += len(v)

    def box(self, lo, hi, reflectivity: float) -> None:
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        mesh = o3d.geometry.TriangleMesh.create_box(*(hi - lo))
        mesh.translate(lo)
        self.add(mesh, reflectivity)

    def cylinder(self, x, y, z0, radius, height, reflectivity: float) -> None:
        mesh = o3d.geometry.TriangleMesh.create_cylinder(radius, height, resolution=12, split=1)
        mesh.translate((x, y, z0 + height / 2))
        self.add(mesh, reflectivity)

    def sphere(self, centre, radius, reflectivity: float) -> None:
        mesh = o3d.geometry.TriangleMesh.create_sphere(radius, resolution=8)
        mesh.translate(centre)
        self.add(mesh, reflectivity)

    def tensor_mesh(self) -> o3d.t.geometry.TriangleMesh:
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(np.concatenate(self.vertices).astype(np.float32))
        mesh.triangle.indices = o3d.core.Tensor(np.concatenate(self.triangles).astype(np.int32))
        return mesh


def _car(builder: _MeshBuilder, x: float, y: float, yaw: float, reflectivity: float, z: float = 0.0) -> None:
    body = o3d.geometry.TriangleMesh.create_box(4.4, 1.8, 0.9)
    body.translate((-2.2, -0.9, 0.25))
    cabin = o3d.geometry.TriangleMesh.create_box(2.4, 1.6, 0.6)
    cabin.translate((-1.4, -0.8, 1.15))
    rot = o3d.geometry.get_rotation_matrix_from_xyz((0, 0, yaw))
    for part in (body, cabin):
        part.rotate(rot, center=(0, 0, 0))
        part.translate((x, y, z))
        builder.add(part, reflectivity)


@dataclass
class City:
    """A scene's static meshes (per label), and for scenes with a road to follow (rural), its centre line."""

    static: dict[str, _MeshBuilder]
    extent: int  # blocks per side (city)
    road: np.ndarray | None = None  # (P, 2) centre line of the road the vehicle drives, every ROAD_STEP m
    terrain: Terrain | None = None  # ground height; None: flat at z = 0


def build_city(cfg: SimConfig, rng: np.random.Generator, extent: int = 8) -> City:
    """A grid of blocks: a road plane, and on each block a kerb-high sidewalk, buildings along its
    edges, poles, signs, trees and bushes along its kerbs, and cars parked beside them."""
    b = {name: _MeshBuilder() for name in ("road", "sidewalk", "building", "pole", "traffic-sign", "trunk", "vegetation", "car")}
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
    return City(b, extent)


def _buildings(mesh: _MeshBuilder, block: tuple[float, float, float, float], rng: np.random.Generator) -> None:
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


def _kerb_objects(b: dict[str, _MeshBuilder], block: tuple[float, float, float, float], rng: np.random.Generator) -> None:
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


def _parked_cars(mesh: _MeshBuilder, block: tuple[float, float, float, float], rng: np.random.Generator) -> None:
    x0, y0, x1, y1 = block
    for _ in range(rng.integers(3, 9)):
        edge = rng.integers(4)
        t = rng.uniform(0.1, 0.9)
        if edge < 2:
            cx, cy, yaw = x0 + t * (x1 - x0), (y0 - 2.3 if edge == 0 else y1 + 2.3), 0.0
        else:
            cx, cy, yaw = (x0 - 2.3 if edge == 2 else x1 + 2.3), y0 + t * (y1 - y0), math.pi / 2
        _car(mesh, cx, cy, yaw, rng.uniform(0.3, 0.9))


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


def build_rural(cfg: SimConfig, rng: np.random.Generator) -> City:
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
    b = {name: _MeshBuilder() for name in ("road", "terrain", "building", "fence", "pole", "traffic-sign", "trunk", "vegetation")}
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
    return City(b, 0, road=road, terrain=terrain)


def _terrain_mesh(mesh: _MeshBuilder, terrain: Terrain, road: np.ndarray, reach: float, cell: float) -> None:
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


def _road_ribbon(mesh: _MeshBuilder, terrain: Terrain, road: np.ndarray, half_width: float) -> None:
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


def build_parking(cfg: SimConfig, rng: np.random.Generator, aisles: int = 9, crossings: int = 4) -> City:
    """A flat lot: rows of parked cars between the aisles (x = i * 18 m), cross aisles every 54 m, light
    poles on the planted islands between the rows, a long building along its far side."""
    b = {name: _MeshBuilder() for name in ("parking", "sidewalk", "building", "pole", "traffic-sign", "vegetation", "car")}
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
                        _car(b["car"], xc + rng.normal(0, 0.1), yc + rng.normal(0, 0.1), rng.normal(0, 0.03), rng.uniform(0.3, 0.9))
    b["building"].box((-20, depth + 25, 0.0), (width + 20, depth + 45, rng.uniform(6, 12)), rng.uniform(0.3, 0.6))
    for k in range(4):  # signs at the lot's entries
        centre = np.array([k * width / 3, -8.0, 2.3])
        b["pole"].cylinder(centre[0], centre[1] - 0.1, 0.0, 0.05, 2.0, 0.55)
        b["traffic-sign"].box(centre - (0.3, 0.02, 0.3), centre + (0.3, 0.02, 0.3), RETROREFLECTIVE)
    return City(b, aisles)


def drive_parking(cfg: SimConfig, rng: np.random.Generator, aisles: int = 9, crossings: int = 4) -> np.ndarray:
    """A random walk over the lot's aisle crossings (x = i * 18 m, y = j * 54 m), never reversing."""
    node, heading = np.array([aisles // 2, 0]), np.array([0, 1])
    spacing = np.array([PARKING_AISLE, PARKING_CROSS])
    waypoints, length = [node * spacing], 0.0
    while length < cfg.frames * cfg.frame_step * cfg.speeds[1] * 0.1 + 150:
        options = [heading, np.array([-heading[1], heading[0]]), np.array([heading[1], -heading[0]])]
        for choice in (options[k] for k in rng.permutation(3)):
            if (0 <= node + choice).all() and (node + choice < (aisles, crossings)).all():
                break
        else:
            choice = -heading
        heading, node = choice, node + choice
        waypoints.append(node * spacing)
        length += float(np.abs(choice * spacing).sum())
    return follow_path(cfg, rng, _fillet(np.asarray(waypoints, float), 6.0))


# ---------------------------------------------------------------- trajectory
def drive(cfg: SimConfig, rng: np.random.Generator, extent: int = 8) -> np.ndarray:
    """(frames, 4, 4) world poses of the sensor at 10 Hz: streets, 90-degree turns, speed changes."""
    dt, radius = 0.1, 8.0
    steps = cfg.frames * cfg.frame_step  # 10 Hz poses; every frame_step-th is scanned
    # a random walk over street intersections, never reversing
    node = np.array([extent // 2, extent // 2])
    heading = np.array([1, 0])
    waypoints = [node * cfg.block]
    needed = steps * cfg.speeds[1] * dt + 200
    length = 0.0
    while length < needed:
        options = [heading, np.array([-heading[1], heading[0]]), np.array([heading[1], -heading[0]])]
        weights = np.array([0.5, 0.25, 0.25])
        nxt = None
        for _ in range(10):
            choice = options[rng.choice(3, p=weights)]
            cand = node + choice
            if (0 <= cand).all() and (cand < extent).all():
                nxt = cand
                break
        if nxt is None:
            choice = -heading
            nxt = node + choice
        heading, node = choice, nxt
        waypoints.append(node * cfg.block)
        length += cfg.block
    # densify the polyline with circular fillets at the corners
    return follow_path(cfg, rng, _fillet(np.asarray(waypoints, float), radius))


def follow_path(cfg: SimConfig, rng: np.random.Generator, pts: np.ndarray, terrain: Terrain | None = None) -> np.ndarray:
    """(frames, 4, 4) sensor poses along the polyline ``pts`` (P, 2) at a smoothly varying speed, on the
    terrain (z, pitch and roll from its slopes) or flat ground, with the sensor's mounting height and tilt."""
    dt, steps = 0.1, cfg.frames * cfg.frame_step
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s_path = np.concatenate([[0], np.cumsum(seg)])
    # smooth speed profile: a few random speed targets
    t = np.arange(steps) * dt
    knots = rng.uniform(*cfg.speeds, size=max(2, steps // 40 + 2))
    speed = np.interp(t, np.linspace(0, t[-1] if steps > 1 else 1, len(knots)), knots)
    s = np.concatenate([[0], np.cumsum(speed[:-1] * dt)]) + 5.0
    x, y = np.interp(s, s_path, pts[:, 0]), np.interp(s, s_path, pts[:, 1])
    ahead = s + 1.0
    yaw = np.arctan2(np.interp(ahead, s_path, pts[:, 1]) - y, np.interp(ahead, s_path, pts[:, 0]) - x)
    poses = np.tile(np.eye(4), (steps, 1, 1))
    roll, pitch = rng.normal(0, 0.003, steps), rng.normal(0, 0.003, steps)  # body vibration
    z = np.zeros(steps)
    if terrain is not None:  # the body follows the ground: pitch along the heading, roll across it
        forward, left = np.c_[np.cos(yaw), np.sin(yaw)], np.c_[-np.sin(yaw), np.cos(yaw)]
        grade = lambda d: (terrain.height(x + 1.0 * d[:, 0], y + 1.0 * d[:, 1]) - terrain.height(x - d[:, 0], y - d[:, 1])) / 2.0  # noqa: E731
        pitch, roll = pitch - np.arctan(grade(forward)), roll + np.arctan(grade(left))
        z = terrain.height(x, y)
    tilt = euler_zyx_to_matrix(0.0, math.radians(cfg.sensor_tilt_deg), 0.0) if cfg.sensor_tilt_deg else None
    for i in range(steps):
        if terrain is None:
            poses[i, :3, :3] = o3d.geometry.get_rotation_matrix_from_xyz((roll[i], pitch[i], yaw[i]))
        else:
            poses[i, :3, :3] = euler_zyx_to_matrix(roll[i], pitch[i], yaw[i])  # Rz Ry Rx; positive pitch: nose down
        if tilt is not None:  # the mount pitched on the body
            poses[i, :3, :3] = poses[i, :3, :3] @ tilt
        poses[i, :3, 3] = (x[i], y[i], z[i] + cfg.height)
    return poses[:: cfg.frame_step]


def _fillet(pts: np.ndarray, radius: float, step: float = 0.25) -> np.ndarray:
    out = [pts[0]]
    for a, b, c in zip(pts, pts[1:], pts[2:]):
        d1, d2 = (b - a) / np.linalg.norm(b - a), (c - b) / np.linalg.norm(c - b)
        if np.allclose(d1, d2):
            out.append(b)
            continue
        p0, p1 = b - d1 * radius, b + d2 * radius
        for u in np.linspace(0, 1, 16):  # quadratic Bezier through the corner
            out.append((1 - u) ** 2 * p0 + 2 * u * (1 - u) * b + u**2 * p1)
    out.append(pts[-1])
    pts = np.asarray(out)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])
    pts = pts[keep]
    s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    fine = np.arange(0, s[-1], step)
    return np.c_[np.interp(fine, s, pts[:, 0]), np.interp(fine, s, pts[:, 1])]


# ---------------------------------------------------------------- sensor
def beam_directions(sensor: Sensor) -> np.ndarray:
    """(beams * azimuth_steps, 3) unit ray directions in the sensor frame."""
    elev = np.deg2rad(np.linspace(*sensor.elevations_deg, sensor.beams))
    az = np.linspace(-np.pi, np.pi, sensor.azimuth_steps, endpoint=False)
    e, a = np.meshgrid(elev, az, indexing="ij")
    return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)


class Simulator:
    def __init__(self, cfg: SimConfig):
        self.cfg = cfg
        self.sensor = SENSORS[cfg.sensor]
        rng = np.random.default_rng(cfg.seed)
        if cfg.scene == "rural":
            self.city = build_rural(cfg, rng)
            self.poses = follow_path(cfg, rng, self.city.road, self.city.terrain)
        elif cfg.scene == "parking":
            self.city = build_parking(cfg, rng)
            self.poses = drive_parking(cfg, rng)
        else:
            self.city = build_city(cfg, rng)
            self.poses = drive(cfg, rng)
        self.directions = beam_directions(self.sensor).astype(np.float32)
        self.city.static = {name: mesh for name, mesh in self.city.static.items() if mesh.count}  # a stretch kind may not occur
        # per geometry id, plus a last entry for misses (Open3D's invalid id): label 0, reflectivity 0
        self.labels = np.array([LABELS[k] for k in self.city.static] + [0], np.uint32)
        per_mesh = [np.concatenate(b.reflect) for b in self.city.static.values()]
        # one flat reflectivity table: triangle p of mesh g is entry offset[g] + p
        self.reflectivity = np.concatenate([*per_mesh, [0.0]]).astype(np.float32)
        self.reflect_offset = np.cumsum([0] + [len(r) for r in per_mesh]).astype(np.int64)  # last: the miss entry
        self.static_scene = o3d.t.geometry.RaycastingScene()  # built once; movers get their own scene
        for b in self.city.static.values():
            self.static_scene.add_triangles(b.tensor_mesh())
        # moving cars: oncoming, in the other lane of the road the vehicle is on at some scan k, passing
        # it there at scan k; each is a function of the scan index: (x, y, yaw, z) of the car
        self.movers = []
        dt = cfg.scan_interval
        for _ in range(cfg.moving_cars):
            k = int(rng.integers(0, len(self.poses)))
            if self.city.road is not None:  # along the winding road, on the terrain
                road = self.city.road
                at = int(np.argmin(np.linalg.norm(road - self.poses[k, :2, 3], axis=1)))
                speed = rng.uniform(12, 22)
                self.movers.append((self._road_mover(at * ROAD_STEP, k, speed), rng.uniform(0.4, 0.9)))
                continue
            yaw = math.atan2(self.poses[k, 1, 0], self.poses[k, 0, 0])
            yaw = round(yaw / (math.pi / 2)) * (math.pi / 2)
            left = np.array([-math.sin(yaw), math.cos(yaw)])
            lot = cfg.scene == "parking"  # a narrower lane between the parked rows, at walking pace
            start = self.poses[k, :2, 3] + (2.2 if lot else 3.5) * left
            heading = yaw + math.pi  # oncoming traffic: it passes the vehicle at scan k
            speed = rng.uniform(1.5, 4.0) if lot else rng.uniform(4, 10)
            # place it so that it passes scan k's position at scan k
            start = start - speed * dt * k * np.array([math.cos(heading), math.sin(heading)])
            self.movers.append((self._straight_mover(start, heading, speed), rng.uniform(0.4, 0.9)))

    def _straight_mover(self, start: np.ndarray, heading: float, speed: float):
        direction = np.array([math.cos(heading), math.sin(heading)])
        dt = self.cfg.scan_interval
        return lambda frame: (*(start + speed * dt * frame * direction), heading, 0.0)

    def _road_mover(self, s_pass: float, k: int, speed: float):
        """Oncoming along the road's centre line, 3.5 m to its left, at arc length s_pass at scan k."""
        road, terrain, dt = self.city.road, self.city.terrain, self.cfg.scan_interval
        arc = np.arange(len(road)) * ROAD_STEP

        def place(frame: int):
            s = s_pass - speed * dt * (frame - k)
            x, y = np.interp(s, arc, road[:, 0]), np.interp(s, arc, road[:, 1])
            dx, dy = np.interp(s + 1.0, arc, road[:, 0]) - x, np.interp(s + 1.0, arc, road[:, 1]) - y
            norm = math.hypot(dx, dy) or 1.0
            x, y = x - 3.5 * dy / norm, y + 3.5 * dx / norm
            return x, y, math.atan2(-dy, -dx), float(terrain.height(x, y))

        return place

    def _cast(self, frame: int, rays: np.ndarray, directions: np.ndarray):
        """Nearest hit over the static city and this frame's moving cars: t, label, reflectivity, normal
        (float32). ``directions`` are the rays' directions in the sensor frame (contiguous)."""
        hit = self.static_scene.cast_rays(o3d.core.Tensor(rays))
        t = hit["t_hit"].numpy()
        gid = hit["geometry_ids"].numpy()
        prim = hit["primitive_ids"].numpy()
        normal = hit["primitive_normals"].numpy()
        geometry = np.minimum(gid, len(self.labels) - 1)  # a miss's id is the largest uint32
        label = self.labels[geometry]
        triangle = np.where(np.isfinite(t), self.reflect_offset[geometry] + prim, self.reflect_offset[-1])
        refl = self.reflectivity[triangle]
        if self.movers:
            cars = _MeshBuilder()
            origin = rays[0, :3].astype(np.float64)
            to_sensor = self.poses[frame][:3, :3]  # world -> sensor rotation is its transpose
            candidates = np.zeros(len(rays), bool)
            for place, r in self.movers:
                x, y, heading, z = place(frame)
                _car(cars, x, y, heading, r, z)
                # only rays that point into the car's bounding sphere (radius 3 m) can hit it
                centre = np.array([x, y, z + 0.9]) - origin
                dist = np.linalg.norm(centre)
                if dist > self.sensor.max_range + 3.0:
                    continue
                cos_half = math.cos(math.asin(min(1.0, 3.0 / max(dist, 1e-6)))) if dist > 3.0 else -1.0
                candidates |= directions @ (to_sensor.T @ centre / max(dist, 1e-6)).astype(np.float32) >= cos_half
            sel = np.flatnonzero(candidates)
            if len(sel):
                scene = o3d.t.geometry.RaycastingScene()
                scene.add_triangles(cars.tensor_mesh())
                moving = scene.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays[sel])))
                tm = moving["t_hit"].numpy()
                nearer = np.isfinite(tm) & (tm < t[sel])
                hit_rays = sel[nearer]
                t[hit_rays] = tm[nearer]
                label[hit_rays] = LABELS["moving-car"]
                refl[hit_rays] = np.concatenate(cars.reflect)[moving["primitive_ids"].numpy()[nearer]]
                normal[hit_rays] = moving["primitive_normals"].numpy()[nearer]
        return t, label, refl, normal

    def scan(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """(N, 4) float32 x, y, z, intensity in the sensor frame and (N,) uint32 labels.

        float32 throughout; every step runs over all ~115k rays, and the returns are gathered once at
        the end (a row gather of 3-vectors costs more than the arithmetic it would save)."""
        rng = np.random.default_rng([self.cfg.seed, frame])
        pose = self.poses[frame]
        n = len(self.directions)
        dirs = self.directions @ pose[:3, :3].T.astype(np.float32)  # world-frame ray directions
        rays = np.empty((n, 6), np.float32)
        rays[:, :3], rays[:, 3:] = pose[:3, 3], dirs
        t, label, refl, normal = self._cast(frame, rays, self.directions)
        alive = rng.random(n, dtype=np.float32) >= self.sensor.dropout
        surface = np.where((t > 0.5) & (t < self.sensor.max_range), t, np.float32(np.inf))  # misses are inf
        # falling snow: a flake in front of the surface returns first (any ray, sky rays included);
        # 75 % of flakes 4-11 m out, 2 % closer (2-4 m), the rest thinning out with range
        r = surface.copy()
        snow = np.zeros(n, bool)
        fraction = SNOW_LEVELS[self.cfg.snow][0]
        if fraction > 0:
            target = rng.binomial(np.count_nonzero(np.isfinite(surface) & alive), fraction / (1 - fraction))
            # 3x candidates: flakes behind a surface (near the ground) are hidden
            which = np.flatnonzero(rng.random(n, dtype=np.float32) < min(1.0, 3.0 * target / n))
            k = len(which)
            band = rng.random(k, dtype=np.float32)
            r_snow = np.where(band < 0.75, rng.uniform(4.0, 11.0, k), 11.0 + rng.exponential(8.0, k))
            r_snow = np.where(band > 0.98, rng.uniform(2.0, 4.0, k), r_snow).astype(np.float32)
            visible = np.flatnonzero(r_snow < surface[which])[:target]
            snow[which[visible]] = True
            r[which[visible]] = r_snow[visible]
        returns = alive & np.isfinite(r)
        r = np.where(returns, r + self.sensor.range_noise * rng.standard_normal(n, dtype=np.float32), 0.0).astype(np.float32)
        # intensity: reflectivity x incidence x range fall-off, 0..255, with 10 % speckle
        cos_inc = np.abs(np.einsum("ij,ij->i", normal, dirs))
        intensity = 255.0 * np.clip(refl * (0.15 + 0.85 * cos_inc) / (1.0 + r / 60.0), 0, 1)
        intensity *= rng.uniform(0.9, 1.1, n).astype(np.float32)
        # accumulated snow: patches of the ground (a fixed noise field over the city) are low-intensity snow
        coverage = SNOW_LEVELS[self.cfg.snow][1]
        if coverage > 0:
            g = np.flatnonzero(np.isin(label, [LABELS[name] for name in GROUND_LABELS]) & ~snow & returns)
            x, y = pose[0, 3] + dirs[g, 0] * r[g], pose[1, 3] + dirs[g, 1] * r[g]  # world x, y
            snowed = g[_value_noise(x / 4.0, y / 4.0, self.cfg.seed) < coverage]
            intensity[snowed] = rng.uniform(4.0, 14.0, len(snowed))  # WADS: median 9 of 255
            label[snowed] = ACCUMULATED_SNOW
        intensity[snow] = _flake_intensity(rng, np.count_nonzero(snow))
        label[snow] = FALLING_SNOW
        points = np.empty((n, 4), np.float32)
        points[:, :3] = self.directions * r[:, None]  # the sensor frame directly
        points[:, 3] = np.clip(intensity, 0, 255)
        if self.cfg.intensity_scale != 255.0:  # e.g. KITTI's .bin files: 0..1
            points[:, 3] *= np.float32(self.cfg.intensity_scale / 255.0)
        keep = np.flatnonzero(returns)
        rows = points.view(np.complex128).reshape(n)[keep]  # one 16-byte gather per return
        return rows.view(np.float32).reshape(-1, 4), label[keep]


def _flake_intensity(rng: np.random.Generator, count: int) -> np.ndarray:
    """Falling-snow intensities: 0 for most flakes, ``FLAKE_INTENSITY``'s shares uniform in their ranges."""
    out = np.zeros(count, np.float32)
    draw = rng.random(count)
    start = 0.0
    for share, low, high in FLAKE_INTENSITY:
        chosen = (draw >= start) & (draw < start + share)
        out[chosen] = rng.uniform(low, high, int(chosen.sum()))
        start += share
    return out


def _value_noise(x: np.ndarray, y: np.ndarray, seed: int) -> np.ndarray:
    """Smooth deterministic noise in [0, 1): bilinear interpolation of hashed lattice values."""
    xi, yi = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = x - xi, y - yi
    fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)

    def h(a, b):
        v = (a * 73856093) ^ (b * 19349663) ^ (seed * 83492791 + 1)
        v = (v ^ (v >> 13)) * 1274126177
        return ((v ^ (v >> 16)) & 0xFFFF) / 65536.0

    top = h(xi, yi) * (1 - fx) + h(xi + 1, yi) * fx
    bottom = h(xi, yi + 1) * (1 - fx) + h(xi + 1, yi + 1) * fx
    return top * (1 - fy) + bottom * fy


def _write_frame(folder: Path, index: int, points: np.ndarray, labels: np.ndarray) -> None:
    points.tofile(folder / "velodyne" / f"{index:06d}.bin")
    labels.tofile(folder / "labels" / f"{index:06d}.label")


def write_sequence(out: str | Path, cfg: SimConfig, overwrite: bool = False, on_frame=None) -> Path:
    """Simulate and write a KITTI-layout sequence atomically (temporary folder, then rename)."""
    out = Path(out)
    with atomic_directory(out, overwrite) as staging:
        sim = Simulator(cfg)
        (staging / "velodyne").mkdir()
        (staging / "labels").mkdir()
        # two frames in flight: numpy and Open3D release the GIL for most of a scan's work, and
        # every frame draws from its own generator seeded by (seed, frame), so the bytes do not change
        with ThreadPoolExecutor(max_workers=2) as pool:
            scans = pool.map(sim.scan, range(cfg.frames))
            for i, (points, labels) in enumerate(scans):
                _write_frame(staging, i, points, labels)
                if on_frame:
                    on_frame(i + 1, cfg.frames)
        rel = np.linalg.inv(sim.poses[0]) @ sim.poses  # the first scan's sensor frame is the world
        (staging / "poses.txt").write_text(format_kitti(rel))
        (staging / "times.txt").write_text("".join(f"{cfg.scan_interval * i:.6e}\n" for i in range(cfg.frames)))
        (staging / "calib.txt").write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n")  # poses are in the LiDAR frame
        (staging / "simulation.json").write_text(json.dumps(asdict(cfg), indent=2) + "\n")
    return out
