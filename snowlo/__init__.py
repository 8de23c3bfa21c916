"""snowlo: the snowy-weather unsupervised LiDAR odometry network, from checkpoint to CPU inference.

Subpackages: ``snowlo.runtime`` (what the vehicle runs: numpy + onnxruntime, never torch),
``snowlo.model`` (torch), ``snowlo.export`` (torch + onnx), ``snowlo.sim`` (the simulator),
``snowlo.evaluation`` (baselines, bench, plots, reports) and ``snowlo.cli``.
"""

__version__ = "0.1.0"
