"""An indoor scene: one floor of a building, two long corridors joined at both ends into a loop, rooms off them
(doors, furniture, pillars), a floor and a ceiling; and the walking path through it (the corridor loop, into
rooms and out again). No weather: a scene with snow is refused (SimConfig)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import SimConfig
from .meshes import RETROREFLECTIVE, MeshBuilder
from .scenes import Scene

ROOM_WIDTH, ROOM_DEPTH, CORRIDOR, WALL, STOREY = 6.0, 5.0, 2.4, 0.15, 3.0


@dataclass(frozen=True)
class Floor:
    rooms: int  # along each corridor
    gap: float  # between the two corridors' centre lines (two rows of rooms back to back)

    @property
    def length(self) -> float:
        return self.rooms * ROOM_WIDTH


def build_indoor(cfg: SimConfig, rng: np.random.Generator) -> tuple[Scene, list[np.ndarray]]:
    """(the scene, each room's door as (corridor point, door point, room centre)) of a floor whose corridor loop is
    long enough for the walk."""
    floor = Floor(rooms=max(6, int(cfg.frames * cfg.frame_step * 0.1 * cfg.speeds[1] / (2 * ROOM_WIDTH)) // 2 + 4), gap=2 * ROOM_DEPTH + CORRIDOR)
    b = {name: MeshBuilder() for name in ("floor", "building", "other-object", "pole", "traffic-sign")}
    half = CORRIDOR / 2
    x0, x1, y0, y1 = -CORRIDOR - ROOM_DEPTH, floor.length + CORRIDOR + ROOM_DEPTH, -half - ROOM_DEPTH, floor.gap + half + ROOM_DEPTH
    b["floor"].box((x0, y0, -0.1), (x1, y1, 0.0), 0.25)
    b["building"].box((x0, y0, STOREY), (x1, y1, STOREY + 0.1), 0.35)  # the ceiling
    for x, y, w, h in ((x0, y0, x1 - x0, WALL), (x0, y1 - WALL, x1 - x0, WALL), (x0, y0, WALL, y1 - y0), (x1 - WALL, y0, WALL, y1 - y0)):
        b["building"].box((x, y, 0.0), (x + w, y + h, STOREY), rng.uniform(0.35, 0.6))  # the outer walls
    doors = []
    for corridor_y, side in ((0.0, -1.0), (0.0, 1.0), (floor.gap, -1.0), (floor.gap, 1.0)):  # four rows of rooms
        wall_y = corridor_y + side * half
        far_y = wall_y + side * ROOM_DEPTH
        for i in range(floor.rooms):
            left, right = i * ROOM_WIDTH, (i + 1) * ROOM_WIDTH
            door = rng.uniform(left + 0.8, right - 1.8)
            refl = rng.uniform(0.35, 0.7)
            lo_y, hi_y = min(wall_y, wall_y + side * WALL), max(wall_y, wall_y + side * WALL)
            b["building"].box((left, lo_y, 0.0), (door, hi_y, STOREY), refl)  # the corridor wall, a 1 m door in it
            b["building"].box((door + 1.0, lo_y, 0.0), (right, hi_y, STOREY), refl)
            b["building"].box((door, lo_y, 2.1), (door + 1.0, hi_y, STOREY), refl)  # above the door
            ylo, yhi = sorted((wall_y, far_y))
            b["building"].box((right - WALL / 2, ylo, 0.0), (right + WALL / 2, yhi, STOREY), rng.uniform(0.35, 0.7))  # between rooms
            _furnish(b["other-object"], (left + 0.4, ylo + 0.4, right - 0.4, yhi - 0.4), rng)
            centre = np.array([(left + right) / 2, (wall_y + far_y) / 2])
            doors.append(np.array([[door + 0.5, corridor_y], [door + 0.5, wall_y + side * 0.6], centre]))
        for x in np.arange(ROOM_WIDTH, floor.length, 2 * ROOM_WIDTH):  # pillars against the corridor wall
            py = wall_y - side * 0.2
            b["pole"].box((x - 0.2, py - 0.2, 0.0), (x + 0.2, py + 0.2, STOREY), 0.45)
    for x in (0.0, floor.length):  # exit signs at the corridor ends: retroreflective, the brightest returns
        b["traffic-sign"].box((x - 0.3, -0.05, 2.3), (x + 0.3, 0.05, 2.6), RETROREFLECTIVE)
    return Scene(b, floor.rooms), doors


def _furnish(mesh: MeshBuilder, room: tuple[float, float, float, float], rng: np.random.Generator) -> None:
    """Tables, shelves and boxes in a room."""
    x0, y0, x1, y1 = room
    for _ in range(int(rng.integers(2, 6))):
        w, d = rng.uniform(0.5, 1.8), rng.uniform(0.4, 1.0)
        h = rng.choice([0.45, 0.75, 0.9, 1.8, 2.0])
        x, y = rng.uniform(x0, max(x0, x1 - w)), rng.uniform(y0, max(y0, y1 - d))
        mesh.box((x, y, 0.0), (x + w, y + d, h), rng.uniform(0.2, 0.8))


def indoor_path(scene: Scene, doors: list[np.ndarray], rng: np.random.Generator, length: float) -> np.ndarray:
    """(P, 2) waypoints: the corridor loop, clockwise from one end, stepping into about one room in three."""
    rooms = scene.extent
    end_x, gap = rooms * ROOM_WIDTH + CORRIDOR / 2, 2 * ROOM_DEPTH + CORRIDOR
    loop = [(-CORRIDOR / 2, 0.0), (end_x, 0.0), (end_x, gap), (-CORRIDOR / 2, gap)]
    points, walked = [np.array(loop[0])], 0.0
    along = {0.0: 1.0, gap: -1.0}  # walked towards +x along the first corridor, back along the second
    by_corridor = {y: sorted((d for d in doors if d[0, 1] == y), key=lambda d: sign * d[0, 0]) for y, sign in along.items()}
    corner = 0
    while walked < length:
        a, b = np.array(loop[corner % 4]), np.array(loop[(corner + 1) % 4])
        stops = by_corridor.get(float(a[1]), []) if a[1] == b[1] else []
        for door in stops:
            if rng.random() < 0.35:
                points += [door[0], door[1], door[2], door[1], door[0]]  # into the room and back
        points.append(b)
        walked = float(np.sum(np.linalg.norm(np.diff(np.asarray(points), axis=0), axis=1)))
        corner += 1
    return np.asarray(points)


__all__ = ["build_indoor", "indoor_path"]
