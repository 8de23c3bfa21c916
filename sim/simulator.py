"""A LiDAR simulator with snow and exact ground truth, on Open3D's RaycastingScene.

    city      a Manhattan grid: roads, kerbs, building blocks, poles with retroreflective signs, trees,
              parked and moving cars
    drive     a 10 Hz vehicle trajectory along the streets with 90-degree turns and speed changes
    sensor    the chosen beam pattern (hdl64 / vlp32 / os1-128), range noise and dropouts
    intensity reflectivity x |cos incidence| x range fall-off, on the sensor's 0..255 scale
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

# SemanticKITTI label ids (lower 16 bits of a .label entry)
LABELS = {"car": 10, "road": 40, "sidewalk": 48, "building": 50, "vegetation": 70, "trunk": 71, "pole": 80, "traffic-sign": 81, "moving-car": 252}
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
}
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
    block: float = 60.0  # m between street centre lines
    street_width: float = 14.0
    speed_range: tuple[float, float] = (4.0, 11.0)  # m/s
    moving_cars: int = 4

    def __post_init__(self):
        if self.snow not in SNOW_LEVELS:
            raise UsageError(f"snow must be one of {', '.join(SNOW_LEVELS)}, got {self.snow!r}")
        if self.sensor not in SENSORS:
            raise UsageError(f"sensor must be one of {', '.join(SENSORS)}, got {self.sensor!r}")
        if self.frames < 1:
            raise UsageError("frames must be >= 1")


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


def _car(builder: _MeshBuilder, x: float, y: float, yaw: float, reflectivity: float) -> None:
    body = o3d.geometry.TriangleMesh.create_box(4.4, 1.8, 0.9)
    body.translate((-2.2, -0.9, 0.25))
    cabin = o3d.geometry.TriangleMesh.create_box(2.4, 1.6, 0.6)
    cabin.translate((-1.4, -0.8, 1.15))
    rot = o3d.geometry.get_rotation_matrix_from_xyz((0, 0, yaw))
    for part in (body, cabin):
        part.rotate(rot, center=(0, 0, 0))
        part.translate((x, y, 0))
        builder.add(part, reflectivity)


@dataclass
class City:
    static: dict[str, _MeshBuilder]
    extent: int  # blocks per side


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


# ---------------------------------------------------------------- trajectory
def drive(cfg: SimConfig, rng: np.random.Generator, extent: int = 8) -> np.ndarray:
    """(frames, 4, 4) world poses of the sensor at 10 Hz: streets, 90-degree turns, speed changes."""
    dt, radius = 0.1, 8.0
    # a random walk over street intersections, never reversing
    node = np.array([extent // 2, extent // 2])
    heading = np.array([1, 0])
    waypoints = [node * cfg.block]
    needed = cfg.frames * cfg.speed_range[1] * dt + 200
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
    pts = _fillet(np.asarray(waypoints, float), radius)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s_path = np.concatenate([[0], np.cumsum(seg)])
    # smooth speed profile: a few random speed targets, slower in turns
    t = np.arange(cfg.frames) * dt
    knots = rng.uniform(*cfg.speed_range, size=max(2, cfg.frames // 40 + 2))
    speed = np.interp(t, np.linspace(0, t[-1] if cfg.frames > 1 else 1, len(knots)), knots)
    s = np.concatenate([[0], np.cumsum(speed[:-1] * dt)]) + 5.0
    x, y = np.interp(s, s_path, pts[:, 0]), np.interp(s, s_path, pts[:, 1])
    ahead = s + 1.0
    yaw = np.arctan2(np.interp(ahead, s_path, pts[:, 1]) - y, np.interp(ahead, s_path, pts[:, 0]) - x)
    poses = np.tile(np.eye(4), (cfg.frames, 1, 1))
    roll, pitch = rng.normal(0, 0.003, cfg.frames), rng.normal(0, 0.003, cfg.frames)  # body vibration
    for i in range(cfg.frames):
        poses[i, :3, :3] = o3d.geometry.get_rotation_matrix_from_xyz((roll[i], pitch[i], yaw[i]))
        poses[i, :3, 3] = (x[i], y[i], SENSORS[cfg.sensor].height)
    return poses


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
        self.city = build_city(cfg, rng)
        self.poses = drive(cfg, rng)
        self.directions = beam_directions(self.sensor).astype(np.float32)
        # per geometry id, plus a last entry for misses (Open3D's invalid id): label 0, reflectivity 0
        self.labels = np.array([LABELS[k] for k in self.city.static] + [0], np.uint32)
        per_mesh = [np.concatenate(b.reflect) for b in self.city.static.values()]
        # one flat reflectivity table: triangle p of mesh g is entry offset[g] + p
        self.reflectivity = np.concatenate([*per_mesh, [0.0]]).astype(np.float32)
        self.reflect_offset = np.cumsum([0] + [len(r) for r in per_mesh]).astype(np.int64)  # last: the miss entry
        self.static_scene = o3d.t.geometry.RaycastingScene()  # built once; movers get their own scene
        for b in self.city.static.values():
            self.static_scene.add_triangles(b.tensor_mesh())
        # moving cars: oncoming, in the other lane of the street the vehicle is on at some frame
        self.movers = []
        for _ in range(cfg.moving_cars):
            k = int(rng.integers(0, len(self.poses)))
            yaw = math.atan2(self.poses[k, 1, 0], self.poses[k, 0, 0])
            yaw = round(yaw / (math.pi / 2)) * (math.pi / 2)
            left = np.array([-math.sin(yaw), math.cos(yaw)])
            start = self.poses[k, :2, 3] + 3.5 * left
            heading = yaw + math.pi  # oncoming traffic: it passes the vehicle at frame k
            speed = rng.uniform(4, 10)
            # place it so that it passes frame k's position at frame k
            start = start - speed * 0.1 * k * np.array([math.cos(heading), math.sin(heading)])
            self.movers.append((start, heading, speed, rng.uniform(0.4, 0.9)))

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
            for start, heading, speed, r in self.movers:
                pos = start + speed * 0.1 * frame * np.array([math.cos(heading), math.sin(heading)])
                _car(cars, pos[0], pos[1], heading, r)
                # only rays that point into the car's bounding sphere (radius 3 m) can hit it
                centre = np.array([pos[0], pos[1], 0.9]) - origin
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
            g = np.flatnonzero(((label == LABELS["road"]) | (label == LABELS["sidewalk"])) & ~snow & returns)
            x, y = pose[0, 3] + dirs[g, 0] * r[g], pose[1, 3] + dirs[g, 1] * r[g]  # world x, y
            snowed = g[_value_noise(x / 4.0, y / 4.0, self.cfg.seed) < coverage]
            intensity[snowed] = rng.uniform(4.0, 14.0, len(snowed))  # WADS: median 9 of 255
            label[snowed] = ACCUMULATED_SNOW
        intensity[snow] = _flake_intensity(rng, np.count_nonzero(snow))
        label[snow] = FALLING_SNOW
        points = np.empty((n, 4), np.float32)
        points[:, :3] = self.directions * r[:, None]  # the sensor frame directly
        points[:, 3] = np.clip(intensity, 0, 255)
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
        (staging / "times.txt").write_text("".join(f"{0.1 * i:.6e}\n" for i in range(cfg.frames)))
        (staging / "calib.txt").write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n")  # poses are in the LiDAR frame
        (staging / "simulation.json").write_text(json.dumps(asdict(cfg), indent=2) + "\n")
    return out
