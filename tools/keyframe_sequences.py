"""Remake the real keyframe sequences with SLAM reference poses that the refinement is checked on (docs/accuracy.md).

    python tools/keyframe_sequences.py --repo DIR --out data/keyframes

DIR is the git folder of daxuanzi515/Fast-LIO2_SC-SLAM (``git clone``, or the search tool's ``fetch``); the files
are read at the pinned COMMIT with ``git archive``, never copied by hand. Each set becomes a folder snowlo reads:
the keyframes' binary PCDs (x, y, z, intensity in the sensor frame), ``times.txt`` (seconds from the first
keyframe) and ``poses.txt`` (the loop-closed poses, KITTI rows). These are keyframes of a LiDAR-inertial SLAM, not
every sweep: the steps are ~1 m or a large turn apart at irregular intervals, the Livox sensor sees a 70 deg cone in
a non-repeating pattern, and the reference is a SLAM solution, not survey-grade truth. Existing folders are kept.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import tarfile
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = "daxuanzi515/Fast-LIO2_SC-SLAM"
COMMIT = "d1990f802fe035afadb92deb87cf3fd6177c79ab"


@dataclass(frozen=True)
class KeyframeSet:
    name: str
    folder: str  # under output/ in the repository
    platform: str  # what carried the sensor (snowlo run --platform)
    max_path_m: float | None  # keep the keyframes up to this path length (the reference holds that far)
    what: str


KEYFRAME_SETS = (
    KeyframeSet("hku-mb-walk", "HKU_MB_2020-09-20-13-34-51_bag", "handheld", None, "Livox Avia walked indoors and out, 457 keyframes, ~95 m"),
    KeyframeSet("quick-shack-room", "2020-09-16-quick-shack_bag", "handheld", None, "Livox Avia walked in a room, 241 keyframes"),
    KeyframeSet("riverside02-car", "new_Riverside02_bag_281", "car", 150.0, "MulRan Riverside02, Ouster OS1-64 on a car, its first ~150 m"),
)


NEEDED = ("Scans", "optimized_poses.txt", "times.txt")  # not the maps beside them (large, and not needed)


def git_archive(repo: Path, folder: str, into: Path) -> Path:
    """The NEEDED files of ``folder`` in the repository at COMMIT, extracted under ``into``."""
    with tempfile.NamedTemporaryFile(suffix=".tar") as tar:
        done = subprocess.run(["git", "-C", str(repo), "archive", "-o", tar.name, COMMIT, *(f"{folder}/{n}" for n in NEEDED)], capture_output=True, text=True)
        if done.returncode != 0:  # (git names the large files it lacks on stderr even where it needs none of them)
            raise SystemExit(f"{repo}: git archive {COMMIT} {folder} failed: {done.stderr.strip()}")
        with tarfile.open(tar.name) as archive:
            archive.extractall(into, filter="data")
    return into / folder


def write_set(chosen: KeyframeSet, repo: Path, out: Path) -> Path:
    target = out / chosen.name
    if (target / "poses.txt").is_file():
        return target
    with tempfile.TemporaryDirectory() as tmp:
        source = git_archive(repo, f"output/{chosen.folder}", Path(tmp))
        poses = np.loadtxt(source / "optimized_poses.txt").reshape(-1, 12)
        times = np.loadtxt(source / "times.txt").reshape(-1)
        scans = sorted((source / "Scans").glob("*.pcd"))
        if not len(poses) == len(times) == len(scans):
            raise SystemExit(f"{chosen.folder}: {len(scans)} scans, {len(poses)} poses and {len(times)} times at {COMMIT}")
        count = len(poses)
        if chosen.max_path_m is not None:  # where the reference stops holding
            path = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poses[:, [3, 7, 11]], axis=0), axis=1))])
            count = int(np.searchsorted(path, chosen.max_path_m, side="right"))
        staging = out / f".{chosen.name}.partial"
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir(parents=True)
        for i, scan in enumerate(scans[:count]):
            shutil.copyfile(scan, staging / f"{i:06d}.pcd")
        np.savetxt(staging / "poses.txt", poses[:count], fmt="%.9g")
        np.savetxt(staging / "times.txt", times[:count] - times[0], fmt="%.6f")
        (staging / "SOURCE.txt").write_text(f"{REPO}@{COMMIT}: output/{chosen.folder} ({chosen.what}); keyframes 0..{count - 1}\n")
        staging.rename(target)
    return target


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repo", type=Path, required=True, help=f"the git folder of {REPO}")
    parser.add_argument("--out", type=Path, default=Path("data/keyframes"))
    args = parser.parse_args()
    for chosen in KEYFRAME_SETS:
        print(f"{chosen.name}: {write_set(chosen, args.repo, args.out)} ({chosen.what}; snowlo run --platform {chosen.platform})")


if __name__ == "__main__":
    main()
