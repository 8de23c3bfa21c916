"""Checkpoints through the deployed pipeline on the same development sequences: how an epoch is chosen.
    .venv/bin/python tools/compare_checkpoints.py CKPT... --seq SEQ_DIR [--seq SEQ_DIR ...] [--exports DIR]

Each CKPT is exported once (into ``--exports``, default training/exports/<parent>-<stem>, reused while
the manifest's checkpoint sha256 matches the file: a last.pt that has moved on is exported again) and run over every SEQ_DIR (simulated, with ground truth) as
``snowlo run`` deploys it and as the network alone. Prints t_rel % / r_rel deg/100 m and the motion
guard's replacements per checkpoint and sequence, then each checkpoint's mean deployed t_rel, the rule
by which the shipped epoch was chosen (docs/accuracy.md, "Which epoch is shipped"). The sequences
must be ones the report never uses (e.g. val-200 and seeds 906 / 960, not the report's seed 909).
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from snowlo.evaluation import methods
from snowlo.export.exporter import export_model
from snowlo.runtime.manifest import MANIFEST_NAME, sha256_file

ROWS = ("snowlo (runtime)", "network only")


def exported(checkpoint: Path, exports: Path) -> Path:
    out = exports / f"{checkpoint.parent.name}-{checkpoint.stem}"
    manifest = out / MANIFEST_NAME
    if manifest.is_file() and json.loads(manifest.read_text())["checkpoint"]["sha256"] == sha256_file(checkpoint):
        return out
    return export_model(checkpoint, out, overwrite=True)  # none yet, or graphs of an earlier state of this file


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoints", type=Path, nargs="+")
    parser.add_argument("--seq", dest="sequences", type=Path, action="append", required=True)
    parser.add_argument("--exports", type=Path, default=Path("training/exports"))
    args = parser.parse_args()
    deployed: dict[Path, list[float]] = {}
    for checkpoint in args.checkpoints:
        model_dir = exported(checkpoint, args.exports)
        for seq in args.sequences:
            results = methods.compare_methods(model_dir, seq, methods=ROWS)[1]
            cells = [f"{name} {r.t_rel:6.2f} / {r.r_rel:6.2f}" + (f", guard {r.replaced}" if r.replaced is not None else "") for name, r in results.items()]
            print(f"{str(checkpoint):40s} {seq.name:32s} " + " | ".join(cells), flush=True)
            deployed.setdefault(checkpoint, []).append(results[ROWS[0]].t_rel)
    for checkpoint, values in deployed.items():
        print(f"{str(checkpoint):40s} mean deployed t_rel {statistics.fmean(values):.2f} %")


if __name__ == "__main__":
    main()
