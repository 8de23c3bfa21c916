"""Evaluation and benchmarking: classical baselines (ICP-po2pl, constant velocity), snow filters,
``snowlo bench``, trajectory plots, the demo's comparison and the accuracy report. May import every
other package; the vehicle runtime never imports this one."""
