"""The one validation routine: compare every graph output by name, report the largest differences."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class OutputDiff:
    name: str
    shape: tuple[int, ...]
    dtype: str
    max_abs: float
    max_rel: float
    ok: bool
    problem: str = ""  # shape/dtype mismatch, non-finite values

    def describe(self) -> str:
        if self.problem:
            return f"{self.name}: {self.problem}"
        return f"{self.name}: max abs {self.max_abs:.3g}, max rel {self.max_rel:.3g}"


def compare_outputs(reference: dict[str, np.ndarray], candidate: dict[str, np.ndarray], atol: float, rtol: float, prefix: str = "") -> list[OutputDiff]:
    """Per output: ok iff shapes and dtypes match and |c - r| <= atol + rtol |r| everywhere."""
    diffs = []
    for name, ref in reference.items():
        full = prefix + name
        if name not in candidate:
            diffs.append(OutputDiff(full, tuple(ref.shape), str(ref.dtype), np.inf, np.inf, False, "missing from the candidate"))
            continue
        cand = candidate[name]
        if cand.shape != ref.shape or cand.dtype != ref.dtype:
            problem = f"shape/dtype {cand.shape} {cand.dtype} vs reference {ref.shape} {ref.dtype}"
            diffs.append(OutputDiff(full, tuple(ref.shape), str(ref.dtype), np.inf, np.inf, False, problem))
            continue
        r, c = ref.astype(np.float64), cand.astype(np.float64)
        if not (np.isfinite(r).all() and np.isfinite(c).all()):
            diffs.append(OutputDiff(full, tuple(ref.shape), str(ref.dtype), np.inf, np.inf, False, "non-finite values"))
            continue
        err = np.abs(c - r)
        max_abs = float(err.max()) if err.size else 0.0
        max_rel = float((err / np.maximum(np.abs(r), 1e-12)).max()) if err.size else 0.0
        ok = bool(np.all(err <= atol + rtol * np.abs(r)))
        diffs.append(OutputDiff(full, tuple(ref.shape), str(ref.dtype), max_abs, max_rel, ok))
    return diffs


def failures(diffs: list[OutputDiff]) -> list[OutputDiff]:
    return [d for d in diffs if not d.ok]
