"""What the vehicle runs: numpy + onnxruntime (+ scipy, numba, pykdtree); no torch, Open3D or matplotlib.

It never imports the simulator or the evaluation code (tests prove both). ``Odometry`` is loaded on
first use, so that importing the geometry (as the torch model's data pipeline does) does not pull in
onnxruntime.
"""

from .config import ModelConfig

__all__ = ["ModelConfig", "Odometry", "Scan", "read_scan"]


def __getattr__(name: str):
    if name == "Odometry":
        from .odometry import Odometry

        return Odometry
    if name in ("Scan", "read_scan"):
        from . import io

        return getattr(io, name)
    raise AttributeError(f"module 'snowlo.runtime' has no attribute {name!r}")
