"""Remake the training data of the recipe (docs/accuracy.md, "Recipe"): simulated drives and real scans.

    python tools/training_data.py --repos DIR --out data/recipe

Real scans come from five public repositories pinned to commits (REAL_SETS), each as a KITTI-layout folder split
into ``<set>-train`` and ``<set>-val`` (held out). DIR holds their git folders (``git clone``, or the search tool's
``fetch``). Real scans have no ground truth: ``estimated_poses.txt`` holds snowlo's refinement from the prior (no
network, so no checkpoint), used only for the prior start. The simulated drives (SIM_SETS) have fixed seeds.
Existing folders are kept (delete one to remake it).
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from snowlo.runtime.io import read_scan


@dataclass(frozen=True)
class RealSet:
    name: str
    repo: str  # owner/name
    commit: str
    path: str  # folder of scans inside the repository
    layout: str  # pcd | kitti-bin | radiate-csv | snowy-bin
    val_from: int  # scans from this index on are held out
    what: str


REAL_SETS = (
    RealSet("kitti-urban", "udacity/SFND_Lidar_Obstacle_Detection", "ef15da2", "src/sensors/data/pcd/data_2", "pcd", 124, "154 KITTI-raw HDL-64 scans"),
    RealSet("kitti-urban-b", "udacity/SFND_Lidar_Obstacle_Detection", "ef15da2", "src/sensors/data/pcd/data_1", "pcd", 0, "22 more (all held out)"),
    RealSet("kitti-slow", "udacity/SFND_3D_Object_Tracking", "3f28643", "images/KITTI/2011_09_26/velodyne_points/data", "kitti-bin", 62, "78 KITTI scans"),
    RealSet("radiate-fog", "marcelsheeny/radiate_sdk", "b1d5de5", "data/radiate/tiny_foggy/velo_lidar", "radiate-csv", 48, "60 HDL-32E scans in fog"),
    RealSet("snowy-kitti", "alvariseppanen/4DenoiseNet", "ea08238", "toy_snowyKITTI/dataset/sequences/22/snow_velodyne", "snowy-bin", 71, "89, simulated snow"),
)

# (folder, snowlo simulate options): scene families, sensors, mountings, weather, speeds and frame rates
# (vlp32 is left out of training: the report's held-out sensor)
SIM_SETS = (
    ("sim-100-city", dict(seed=100, frames=100, snow="none")),
    ("sim-101-city-light", dict(seed=101, frames=100, snow="light")),
    ("sim-102-city-heavy", dict(seed=102, frames=100, snow="heavy")),
    ("sim-103-city-os1", dict(seed=103, frames=100, snow="none", sensor="os1-128", sensor_height=2.1, sensor_tilt_deg=1.5)),
    ("sim-104-city-vlp16", dict(seed=104, frames=100, snow="light", sensor="vlp16", intensity_scale=1.0)),
    ("sim-105-rural", dict(seed=105, frames=100, snow="none", scene="rural")),
    ("sim-106-rural-heavy", dict(seed=106, frames=100, snow="heavy", scene="rural")),
    ("sim-107-parking", dict(seed=107, frames=100, snow="none", scene="parking", sensor_height=1.5)),
    ("sim-108-city-fast", dict(seed=108, frames=100, snow="none", speed_range=(15.0, 30.0))),
    ("sim-109-city-3hz", dict(seed=109, frames=80, snow="light", frame_step=3)),
    ("sim-110-rural-5hz-os1", dict(seed=110, frames=80, snow="light", scene="rural", sensor="os1-128", frame_step=2)),
    ("sim-111-city-2hz-heavy", dict(seed=111, frames=60, snow="heavy", frame_step=5)),
)
SIM_VAL = (("sim-val-200", dict(seed=200, frames=40, snow="none")), ("sim-val-201-rural", dict(seed=201, frames=40, snow="light", scene="rural")))


def git_dir(repos: Path, repo: str) -> list[str]:
    owner, name = repo.split("/")
    for candidate in (repos / f"{owner}+{name}" / "repo", repos / f"{owner}+{name}", repos / name, repos / f"{name}.git"):
        if (candidate / ".git").is_dir():
            return ["git", "-C", str(candidate)]
        if (candidate / "HEAD").is_file():
            return ["git", "--git-dir", str(candidate)]
    sys.exit(f"error: {repo} not found under {repos} (clone it there: git clone https://github.com/{repo})")


def real_scans(git: list[str], s: RealSet) -> list[tuple[str, np.ndarray]]:
    """(name, (N, 4) float32 x y z intensity) of every scan of the set, in file order."""
    listing = subprocess.run([*git, "ls-tree", "--name-only", s.commit, f"{s.path}/"], check=True, capture_output=True, text=True)
    names = sorted(n for n in listing.stdout.split() if n.endswith((".pcd", ".bin", ".csv")))
    scans = []
    for name in names:
        blob = subprocess.run([*git, "show", f"{s.commit}:{name}"], check=True, capture_output=True).stdout
        scans.append((Path(name).stem, decode(blob, s.layout, name)))
    return scans


def decode(blob: bytes, layout: str, name: str) -> np.ndarray:
    if layout in ("kitti-bin", "snowy-bin"):
        points = np.frombuffer(blob, np.float32).reshape(-1, 4)
        if layout == "snowy-bin":  # a 131,072-slot range image: empty slots are (-1, -1, -1, -1)
            points = points[~(points[:, :3] == -1).all(axis=1)]
        return points
    if layout == "radiate-csv":  # x, y, z, intensity, ring
        return np.loadtxt(blob.decode().splitlines(), delimiter=",", dtype=np.float64)[:, :4].astype(np.float32)
    if layout == "pcd":  # snowlo's own reader (it takes POINTS from the header: these files have trailing bytes)
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / Path(name).name
            path.write_bytes(blob)
            scan = read_scan(path)
        return np.column_stack([scan.xyz, scan.intensity]).astype(np.float32)
    raise ValueError(layout)


def write_folder(folder: Path, scans: list[tuple[str, np.ndarray]], model_dir: Path) -> None:
    """The scans, times.txt and estimated_poses.txt in a staging folder, renamed into place when complete."""
    staging = folder.with_name(folder.name + ".partial")
    if staging.exists():
        shutil.rmtree(staging)
    (staging / "velodyne").mkdir(parents=True)
    for i, (_, points) in enumerate(scans):
        np.ascontiguousarray(points, dtype=np.float32).tofile(staging / "velodyne" / f"{i:06d}.bin")
    (staging / "times.txt").write_text("".join(f"{i / 10:.6e}\n" for i in range(len(scans))))  # 10 Hz sensors
    (staging / "source.txt").write_text("".join(f"{name}\n" for name, _ in scans))
    estimate_poses(staging, model_dir)
    staging.rename(folder)


def estimate_poses(folder: Path, model_dir: Path) -> None:
    """estimated_poses.txt: the deployed refinement from the constant-velocity prior, guard and ground alignment on."""
    from snowlo.runtime.odometry import Odometry
    from snowlo.runtime.poses import format_kitti
    from snowlo.runtime.refine import Refinement
    from snowlo.runtime.sources import open_sequence

    sequence = open_sequence(folder)
    odometry = Odometry(model_dir, refinement=Refinement(starts="prior"))
    poses = np.stack([odometry.register(sequence.read(i)) for i in range(len(sequence))])
    (folder / "estimated_poses.txt").write_text(format_kitti(poses))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repos", type=Path, required=True, help="folder holding the five repositories' git folders")
    parser.add_argument("--out", type=Path, default=Path("data/recipe"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    from snowlo.sim.simulator import SimConfig, write_sequence

    for name, options in SIM_SETS + SIM_VAL:
        if not (args.out / name).exists():
            print(f"simulate {name}", flush=True)
            write_sequence(args.out / name, SimConfig(**options))
    with tempfile.TemporaryDirectory() as tmp:
        model_dir = None
        for s in REAL_SETS:
            parts = {f"{s.name}-train": slice(0, s.val_from), f"{s.name}-val": slice(s.val_from, None)}
            todo = [p for p, part in parts.items() if not (args.out / p).exists() and (part.stop is None or part.stop > 0)]
            if not todo:
                continue
            print(f"real {s.name}: {s.repo} @ {s.commit}:{s.path}", flush=True)
            scans = real_scans(git_dir(args.repos, s.repo), s)
            if model_dir is None:
                from snowlo.data import bundled_model_dir

                model_dir = bundled_model_dir(Path(tmp))
            for part in todo:
                write_folder(args.out / part, scans[parts[part]], model_dir)
                print(f"  {args.out / part}: {len(scans[parts[part]])} scans", flush=True)


if __name__ == "__main__":
    main()
