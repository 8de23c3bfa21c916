"""Top-view trajectory plot (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_trajectories(path: str | Path, gt: np.ndarray | None, estimates: dict[str, np.ndarray], title: str = "", axes: tuple[int, int] = (0, 1)) -> Path:
    """Ground truth and any number of estimates from above, equal axis scale, start and end marked."""
    import matplotlib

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
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)
    return path
