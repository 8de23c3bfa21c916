"""Where the sensor goes: a path through the scene (its roads, aisles or corridors), followed by a vehicle or
carried by a walking person (poses at 10 Hz; the simulator keeps every ``frame_step``-th scan), and the oncoming
traffic that passes it."""

from __future__ import annotations

import math

import numpy as np
import open3d as o3d

from ..runtime.solver import euler_zyx_to_matrix
from .config import SimConfig
from .scenes import PARKING_AISLE, PARKING_CROSS, ROAD_STEP, Scene, Terrain


def parking_path(cfg: SimConfig, rng: np.random.Generator, aisles: int = 9, crossings: int = 4) -> np.ndarray:
    """(P, 2) a random walk over the lot's aisle crossings (x = i * 18 m, y = j * 54 m), never reversing."""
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
    return _fillet(np.asarray(waypoints, float), 6.0)


def city_path(cfg: SimConfig, rng: np.random.Generator, extent: int = 8) -> np.ndarray:
    """(P, 2) a random walk over the street grid's intersections, never reversing, with rounded corners."""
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
    return _fillet(np.asarray(waypoints, float), radius)


def follow_path(cfg: SimConfig, rng: np.random.Generator, pts: np.ndarray, terrain: Terrain | None = None) -> np.ndarray:
    """(frames x frame_step, 4, 4) sensor poses at 10 Hz along the polyline ``pts`` (P, 2) at a smoothly varying
    speed, on the terrain (z, pitch and roll from its slopes) or flat ground, with the sensor's mounting height and tilt."""
    dt, steps = 0.1, cfg.frames * cfg.frame_step
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s_path = np.concatenate([[0], np.cumsum(seg)])
    # smooth speed profile: a few random speed targets
    t = np.arange(steps) * dt
    knots = rng.uniform(*cfg.speeds, size=max(2, steps // 40 + 2))
    speed = np.interp(t, np.linspace(0, t[-1] if steps > 1 else 1, len(knots)), knots)
    if cfg.max_lateral_accel is None:
        s = np.concatenate([[0], np.cumsum(speed[:-1] * dt)]) + 5.0
    else:
        s = _slowed_for_corners(speed, dt, s_path, pts, cfg.max_lateral_accel)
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
    return poses


def handheld_walk(cfg: SimConfig, rng: np.random.Generator, pts: np.ndarray) -> np.ndarray:
    """(frames x frame_step, 4, 4) poses at 10 Hz of a sensor carried along ``pts`` at walking speed: the hand sweeps
    it in yaw (up to ~180 deg/s with the walker's look-arounds), sways it in roll and pitch at the step and arm
    frequencies, and bobs it up and down; the mounting tilt as for a vehicle."""
    dt, steps = 0.1, cfg.frames * cfg.frame_step
    path = _fillet(pts, 0.8, step=0.1)  # the walker cuts corners
    s_path = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    t = np.arange(steps) * dt
    knots = rng.uniform(*cfg.speeds, size=max(2, steps // 30 + 2))
    speed = np.interp(t, np.linspace(0, t[-1] if steps > 1 else 1, len(knots)), knots)
    s = np.minimum(np.concatenate([[0], np.cumsum(speed[:-1] * dt)]) + 0.3, s_path[-1] - 0.7)
    x, y = np.interp(s, s_path, path[:, 0]), np.interp(s, s_path, path[:, 1])
    ahead = s + 0.6
    heading = np.arctan2(np.interp(ahead, s_path, path[:, 1]) - y, np.interp(ahead, s_path, path[:, 0]) - x)
    yaw = np.empty(steps)  # the walker turns towards the path's heading at most 120 deg/s (a U-turn in 1.5 s)
    yaw[0] = heading[0]
    for i in range(1, steps):
        yaw[i] = yaw[i - 1] + np.clip((heading[i] - yaw[i - 1] + math.pi) % (2 * math.pi) - math.pi, -np.radians(12.0), np.radians(12.0))
    amplitude, rate = np.radians(rng.uniform(10.0, 30.0)), rng.uniform(0.3, 0.8)  # the hand's sweep
    yaw = yaw + amplitude * np.sin(2 * math.pi * rate * t + rng.uniform(0, 2 * math.pi))
    for start in rng.uniform(0, t[-1] + dt, size=max(1, steps // 60)):  # look-arounds: out and back within 1.6 s
        angle, span = np.radians(rng.uniform(60, 110)) * rng.choice([-1.0, 1.0]), rng.uniform(0.7, 0.9)
        u = np.clip((t - start) / span, 0.0, 2.0)
        yaw = yaw + angle * np.where(u <= 1.0, (1 - np.cos(math.pi * u)) / 2, (1 + np.cos(math.pi * (u - 1.0))) / 2)
    step_hz = rng.uniform(1.7, 2.1)  # two steps a second
    roll = np.radians(rng.uniform(2.0, 5.0)) * np.sin(math.pi * step_hz * t) + np.radians(1.5) * np.sin(2 * math.pi * rate * 0.7 * t)
    pitch = np.radians(rng.uniform(2.0, 6.0)) * np.sin(2 * math.pi * step_hz * t + 1.0) + rng.normal(0, 0.004, steps)
    z = cfg.height + rng.uniform(0.02, 0.04) * np.sin(2 * math.pi * step_hz * t)
    tilt = euler_zyx_to_matrix(0.0, math.radians(cfg.sensor_tilt_deg), 0.0)
    poses = np.tile(np.eye(4), (steps, 1, 1))
    for i in range(steps):
        poses[i, :3, :3] = euler_zyx_to_matrix(roll[i], pitch[i], yaw[i]) @ tilt
        poses[i, :3, 3] = (x[i], y[i], z[i])
    return poses


def _slowed_for_corners(speed: np.ndarray, dt: float, s_path: np.ndarray, pts: np.ndarray, lateral: float, longitudinal: float = 3.0) -> np.ndarray:
    """Arc length at each 10 Hz step of a drive at ``speed`` (m/s) that keeps v^2 * curvature <= ``lateral`` m/s^2,
    braking and speeding up at ``longitudinal`` m/s^2 at most (v^2 <= v_next^2 + 2 a ds, both ways along the path)."""
    heading = np.unwrap(np.arctan2(np.diff(pts[:, 1]), np.diff(pts[:, 0])))
    ds = np.maximum(np.diff(s_path), 1e-6)
    curvature = np.abs(np.gradient(heading, np.cumsum(ds)))
    curvature = np.convolve(curvature, np.ones(9) / 9, mode="same")  # over ~2 m of path
    cap = np.sqrt(lateral / np.maximum(curvature, 1e-9))
    for i in range(len(cap) - 2, -1, -1):  # brake early enough for the next corner
        cap[i] = min(cap[i], np.sqrt(cap[i + 1] ** 2 + 2 * longitudinal * ds[i]))
    for i in range(1, len(cap)):  # and leave it no faster than the car speeds up
        cap[i] = min(cap[i], np.sqrt(cap[i - 1] ** 2 + 2 * longitudinal * ds[i - 1]))
    s = np.empty(len(speed))
    s[0] = 5.0
    for i in range(1, len(speed)):
        s[i] = s[i - 1] + min(speed[i - 1], np.interp(s[i - 1], s_path[:-1], cap)) * dt
    return s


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


def oncoming_traffic(cfg: SimConfig, scene: Scene, poses: np.ndarray, rng: np.random.Generator) -> list:
    """Moving cars, each (place, reflectivity) with place(scan index) -> (x, y, heading, z): oncoming, in
    the other lane of the road the vehicle is on at some scan k, passing it there at scan k."""
    movers = []
    dt = cfg.scan_interval
    for _ in range(cfg.moving_cars):
        k = int(rng.integers(0, len(poses)))
        if scene.road is not None:  # along the winding road, on the terrain
            at = int(np.argmin(np.linalg.norm(scene.road - poses[k, :2, 3], axis=1)))
            speed = rng.uniform(12, 22)
            movers.append((_road_mover(scene, at * ROAD_STEP, k, speed, dt), rng.uniform(0.4, 0.9)))
            continue
        yaw = math.atan2(poses[k, 1, 0], poses[k, 0, 0])
        yaw = round(yaw / (math.pi / 2)) * (math.pi / 2)
        left = np.array([-math.sin(yaw), math.cos(yaw)])
        lot = cfg.scene == "parking"  # a narrower lane between the parked rows, at walking pace
        start = poses[k, :2, 3] + (2.2 if lot else 3.5) * left
        heading = yaw + math.pi  # oncoming traffic: it passes the vehicle at scan k
        speed = rng.uniform(1.5, 4.0) if lot else rng.uniform(4, 10)
        # place it so that it passes scan k's position at scan k
        start = start - speed * dt * k * np.array([math.cos(heading), math.sin(heading)])
        movers.append((_straight_mover(start, heading, speed, dt), rng.uniform(0.4, 0.9)))
    return movers


def _straight_mover(start: np.ndarray, heading: float, speed: float, dt: float):
    direction = np.array([math.cos(heading), math.sin(heading)])
    return lambda frame: (*(start + speed * dt * frame * direction), heading, 0.0)


def _road_mover(scene: Scene, s_pass: float, k: int, speed: float, dt: float):
    """Oncoming along the road's centre line, 3.5 m to its left, at arc length s_pass at scan k."""
    road, terrain = scene.road, scene.terrain
    arc = np.arange(len(road)) * ROAD_STEP

    def place(frame: int):
        s = s_pass - speed * dt * (frame - k)
        x, y = np.interp(s, arc, road[:, 0]), np.interp(s, arc, road[:, 1])
        dx, dy = np.interp(s + 1.0, arc, road[:, 0]) - x, np.interp(s + 1.0, arc, road[:, 1]) - y
        norm = math.hypot(dx, dy) or 1.0
        x, y = x - 3.5 * dy / norm, y + 3.5 * dx / norm
        return x, y, math.atan2(-dy, -dx), float(terrain.height(x, y))

    return place
