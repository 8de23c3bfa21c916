"""snowlo: the snowy-weather unsupervised LiDAR odometry network, from checkpoint to CPU inference.

Subpackages: ``snowlo.model`` (torch), ``snowlo.export`` (torch + onnx),
``snowlo.runtime`` (numpy + onnxruntime, never torch) and ``snowlo.cli``.
"""

__version__ = "0.1.0"
