"""Triangle meshes of a simulated scene: labels, reflectivities, and the builder that collects them."""

from __future__ import annotations

import numpy as np
import open3d as o3d

# SemanticKITTI label ids (lower 16 bits of a .label entry)
LABELS = {
    "car": 10, "road": 40, "parking": 44, "sidewalk": 48, "building": 50, "fence": 51, "vegetation": 70, "trunk": 71,
    "terrain": 72, "pole": 80, "traffic-sign": 81, "moving-car": 252, "floor": 49, "other-object": 99,
}  # fmt: skip
GROUND_LABELS = ("road", "parking", "sidewalk", "terrain")  # where accumulated snow lies
# retroreflective sheeting returns far more than any diffuse surface: signs saturate the 0..255 scale,
# as in real scans, which is what puts the paper's tau = 0.01 max(I) at ~2.55 (above almost all snow)
RETROREFLECTIVE = 5.0


class MeshBuilder:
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


def car(builder: MeshBuilder, x: float, y: float, yaw: float, reflectivity: float, z: float = 0.0) -> None:
    body = o3d.geometry.TriangleMesh.create_box(4.4, 1.8, 0.9)
    body.translate((-2.2, -0.9, 0.25))
    cabin = o3d.geometry.TriangleMesh.create_box(2.4, 1.6, 0.6)
    cabin.translate((-1.4, -0.8, 1.15))
    rot = o3d.geometry.get_rotation_matrix_from_xyz((0, 0, yaw))
    for part in (body, cabin):
        part.rotate(rot, center=(0, 0, 0))
        part.translate((x, y, z))
        builder.add(part, reflectivity)
