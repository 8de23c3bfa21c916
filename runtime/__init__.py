"""Torch-free deployment runtime: numpy + onnxruntime (+ open3d/scipy/numba for geometry and I/O).

Never import torch here (a test proves it).
"""

from .config import ModelConfig

__all__ = ["ModelConfig"]
