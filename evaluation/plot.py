"""Top-view trajectory plot (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..runtime.errors import UsageError
from ..runtime.files import atomic_output


def plot_trajectories(path: str | Path, gt: np.ndarray | None, estimates: dict[str, np.ndarray], title: str = "", axes: tuple[int, int] = (0, 1)) -> Path:
    """Ground truth and any number of estimates from above, equal axis scale, start and end marked."""
    try:
        import matplotlib
    except ImportError:
        raise UsageError(f"{path}: plotting needs matplotlib, which the vehicle install leaves out: pip install 'snowlo[plot]'") from None

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a, b = axes
    fig, ax = plt.subplots(figsize=(7, 6), dpi=120)
    if gt is not None:
        ax.plot(gt[:, a, 3], gt[:, b, 3], color="black", lw=2.2, label="ground truth")
        ax.plot(gt[0, a, 3], gt[0, b, 3], "o", color="black", ms=7)
    colours = ["tab:red", "tab:blue", "tab:green", "tab:orange", "tab:purple"]
    for (name, poses), colour in zip(estimates.items(), colours):
        ax.plot(poses[:, a, 3], poses[:, b, 3], color=colour, lw=1.4, label=name)
        ax.plot(poses[-1, a, 3], poses[-1, b, 3], "x", color=colour, ms=8, mew=2)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("xyz"[a] + " (m)")
    ax.set_ylabel("xyz"[b] + " (m)")
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    ax.set_title(title or "trajectory (top view); o start, x end")
    fig.tight_layout()
    with atomic_output(path, overwrite=True) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return Path(path)


def plot_top_view(path: str | Path, gt: np.ndarray, estimates: dict[str, np.ndarray], title: str = "") -> Path:
    """Trajectories rebased to start at the identity, seen along the axis the ground truth moves least
    in (LiDAR frames: from above on x-y; KITTI camera-0 frames: on x-z)."""
    rebase = lambda poses: np.linalg.inv(poses[0]) @ poses  # noqa: E731
    gt = rebase(gt)
    a, b = sorted(int(i) for i in np.argsort(np.ptp(gt[:, :3, 3], axis=0))[-2:])
    return plot_trajectories(path, gt, {k: rebase(v) for k, v in estimates.items()}, title=title, axes=(a, b))
