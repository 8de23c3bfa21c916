"""The simulated spinning LiDAR: beam patterns, the raycaster over a scene and its moving cars, range noise,
dropouts, intensities, and snow as measured on real WADS scans (docs/accuracy.md, "Simulated snow vs real
snow"): falling-snow returns dense 4-11 m from the sensor and sparser farther out (~5 % of returns at 'heavy'),
99 % of them at intensity 0 and a few brighter; accumulated snow on most of the ground at 'heavy', dimmer than
the road. Intensity is reflectivity x |cos incidence| x range fall-off, on the sensor's scale."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from .meshes import GROUND_LABELS, LABELS, MeshBuilder, car

FALLING_SNOW = 110  # SemanticKITTI-style label ids of snow returns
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
# fraction of returns that are falling snow, and fraction of ground covered by accumulated snow
# (heavy: WADS sequence 36 has 5.5 % falling snow and 38 % accumulated snow among its returns)
SNOW_LEVELS = {"none": (0.0, 0.0), "light": (0.015, 0.2), "heavy": (0.05, 0.65)}
# falling-snow intensity on the 0..255 scale, as on WADS: (share of flakes, low, high); the rest return 0
FLAKE_INTENSITY = ((0.008, 1.0, 5.0), (0.002, 10.0, 25.0))


SPIN_S = 0.1  # one turn of the sensor: 10 Hz


def sweep(start: np.ndarray, end: np.ndarray, azimuth_steps: int, beams: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per ray (beams x azimuth steps, beam_directions' order): its time since the scan's start (s), and the sensor's
    rotation (N, 3, 3) and position (N, 3) then, interpolated from ``start`` to ``end`` (one turn later)."""
    fraction = np.arange(azimuth_steps) / azimuth_steps  # column c is taken at c / steps of the turn
    relative = Rotation.from_matrix(start[:3, :3].T @ end[:3, :3]).as_rotvec()
    rotations = start[:3, :3] @ Rotation.from_rotvec(fraction[:, None] * relative).as_matrix()  # (A, 3, 3)
    positions = start[:3, 3] + fraction[:, None] * (end[:3, 3] - start[:3, 3])
    column = np.tile(np.arange(azimuth_steps), beams)
    return (fraction * SPIN_S)[column].astype(np.float32), rotations[column], positions[column]


def beam_directions(sensor: Sensor) -> np.ndarray:
    """(beams * azimuth_steps, 3) unit ray directions in the sensor frame."""
    elev = np.deg2rad(np.linspace(*sensor.elevations_deg, sensor.beams))
    az = np.linspace(-np.pi, np.pi, sensor.azimuth_steps, endpoint=False)
    e, a = np.meshgrid(elev, az, indexing="ij")
    return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)


class Lidar:
    """One sensor in a scene's ``static`` meshes (per label): ray directions in the sensor frame, the static scene's raycaster (built once),
    and per-geometry label and reflectivity tables."""

    def __init__(self, sensor: Sensor, static: dict[str, MeshBuilder], snow: str, seed: int, intensity_scale: float):
        self.sensor, self.snow, self.seed, self.intensity_scale = sensor, snow, seed, intensity_scale
        self.directions = beam_directions(self.sensor).astype(np.float32)
        static = {name: mesh for name, mesh in static.items() if mesh.count}  # a stretch kind may not occur
        # per geometry id, plus a last entry for misses (Open3D's invalid id): label 0, reflectivity 0
        self.labels = np.array([LABELS[k] for k in static] + [0], np.uint32)
        per_mesh = [np.concatenate(b.reflect) for b in static.values()]
        # one flat reflectivity table: triangle p of mesh g is entry offset[g] + p
        self.reflectivity = np.concatenate([*per_mesh, [0.0]]).astype(np.float32)
        self.reflect_offset = np.cumsum([0] + [len(r) for r in per_mesh]).astype(np.int64)  # last: the miss entry
        self.static_scene = o3d.t.geometry.RaycastingScene()  # built once; movers get their own scene
        for b in static.values():
            self.static_scene.add_triangles(b.tensor_mesh())

    def cast(self, rays: np.ndarray, pose: np.ndarray, cars: list[tuple[float, float, float, float, float]]):
        """Nearest hit over the static scene and ``cars`` (x, y, heading, z, reflectivity: this scan's moving
        cars): t, label, reflectivity, normal (float32), for ``rays`` (origin, world direction) of ``pose``."""
        directions = self.directions
        hit = self.static_scene.cast_rays(o3d.core.Tensor(rays))
        t = hit["t_hit"].numpy()
        gid = hit["geometry_ids"].numpy()
        prim = hit["primitive_ids"].numpy()
        normal = hit["primitive_normals"].numpy()
        geometry = np.minimum(gid, len(self.labels) - 1)  # a miss's id is the largest uint32
        label = self.labels[geometry]
        triangle = np.where(np.isfinite(t), self.reflect_offset[geometry] + prim, self.reflect_offset[-1])
        refl = self.reflectivity[triangle]
        if cars:
            meshes = MeshBuilder()
            origin = rays[0, :3].astype(np.float64)
            to_sensor = pose[:3, :3]  # world -> sensor rotation is its transpose
            candidates = np.zeros(len(rays), bool)
            for x, y, heading, z, r in cars:
                car(meshes, x, y, heading, r, z)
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
                scene.add_triangles(meshes.tensor_mesh())
                moving = scene.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays[sel])))
                tm = moving["t_hit"].numpy()
                nearer = np.isfinite(tm) & (tm < t[sel])
                hit_rays = sel[nearer]
                t[hit_rays] = tm[nearer]
                label[hit_rays] = LABELS["moving-car"]
                refl[hit_rays] = np.concatenate(meshes.reflect)[moving["primitive_ids"].numpy()[nearer]]
                normal[hit_rays] = moving["primitive_normals"].numpy()[nearer]
        return t, label, refl, normal

    def scan(
        self, frame: int, pose: np.ndarray, cars: list[tuple[float, float, float, float, float]], sweep_end: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray] | tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, 4) float32 x, y, z, intensity in the sensor frame and (N,) uint32 labels.

        float32 throughout; every step runs over all ~115k rays, and the returns are gathered once at
        the end (a row gather of 3-vectors costs more than the arithmetic it would save)."""
        rng = np.random.default_rng([self.seed, frame])
        n = len(self.directions)
        rays = np.empty((n, 6), np.float32)
        if sweep_end is None:  # every ray from the scan's pose
            dirs = self.directions @ pose[:3, :3].T.astype(np.float32)  # world-frame ray directions
            rays[:, :3], rays[:, 3:] = pose[:3, 3], dirs
        else:  # each azimuth column from the pose at its own time, the sensor moving from pose to sweep_end
            times, rotations, origins = sweep(pose, sweep_end, self.sensor.azimuth_steps, self.sensor.beams)
            dirs = np.einsum("nij,nj->ni", rotations, self.directions).astype(np.float32)
            rays[:, :3], rays[:, 3:] = origins, dirs
        t, label, refl, normal = self.cast(rays, pose, cars)
        alive = rng.random(n, dtype=np.float32) >= self.sensor.dropout
        surface = np.where((t > 0.5) & (t < self.sensor.max_range), t, np.float32(np.inf))  # misses are inf
        # falling snow: a flake in front of the surface returns first (any ray, sky rays included);
        # 75 % of flakes 4-11 m out, 2 % closer (2-4 m), the rest thinning out with range
        r = surface.copy()
        snow = np.zeros(n, bool)
        fraction = SNOW_LEVELS[self.snow][0]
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
        coverage = SNOW_LEVELS[self.snow][1]
        if coverage > 0:
            g = np.flatnonzero(np.isin(label, [LABELS[name] for name in GROUND_LABELS]) & ~snow & returns)
            x, y = pose[0, 3] + dirs[g, 0] * r[g], pose[1, 3] + dirs[g, 1] * r[g]  # world x, y
            snowed = g[_value_noise(x / 4.0, y / 4.0, self.seed) < coverage]
            intensity[snowed] = rng.uniform(4.0, 14.0, len(snowed))  # WADS: median 9 of 255
            label[snowed] = ACCUMULATED_SNOW
        intensity[snow] = _flake_intensity(rng, np.count_nonzero(snow))
        label[snow] = FALLING_SNOW
        points = np.empty((n, 4), np.float32)
        points[:, :3] = self.directions * r[:, None]  # the sensor frame directly
        points[:, 3] = np.clip(intensity, 0, 255)
        if self.intensity_scale != 255.0:  # e.g. KITTI's .bin files: 0..1
            points[:, 3] *= np.float32(self.intensity_scale / 255.0)
        keep = np.flatnonzero(returns)
        rows = points.view(np.complex128).reshape(n)[keep]  # one 16-byte gather per return
        if sweep_end is None:
            return rows.view(np.float32).reshape(-1, 4), label[keep]
        return rows.view(np.float32).reshape(-1, 4), label[keep], times[keep]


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
