"""Checkpoints through the deployed pipeline on the same sequences: how an epoch is chosen, and the shipping gates.
    .venv/bin/python tools/compare_checkpoints.py CKPT... --seq SEQ_DIR [--seq ...] [--exports DIR]
    .venv/bin/python tools/compare_checkpoints.py TODAY.pt CANDIDATE.pt... --held-out DATA --gate [--json OUT]

Each CKPT is exported once (into ``--exports``; again when the file's sha256 changes) and run deployed and as the
network alone on every sequence: ``--seq`` ones the report never uses (seeds 906, 960), ``--held-out DATA`` the
report's held-out sets (seed 909, simulated into DATA once, each with its platform); t_rel % / r_rel deg/100 m and
the guard's replacements. ``--gate``: each checkpoint after the first (today's) is held to the shipping gates
(docs/accuracy.md, "Gates"): every weight alive, the network alone (from the prior, as deployed) better everywhere,
deployed no worse (t_rel; ATE on a path under 100 m); the network alone from the identity is printed beside, not gated.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

from snowlo.evaluation import methods
from snowlo.evaluation.report import EVALUATION_SETS, evaluation_sequence
from snowlo.export.exporter import export_model
from snowlo.runtime.manifest import MANIFEST_NAME, sha256_file
from snowlo.runtime.metrics import KITTI_LENGTHS, fitting_lengths

ROWS = ("snowlo (runtime)", "network only", "network only, from the prior")
# the gate's network alone: as deployed (from the constant-velocity prior), nothing after it, i.e. snowlo run
# --no-refine --no-ground-alignment --no-guard; "network only" (from the identity) is printed beside it
ALONE = "network only, from the prior"
# "no worse" allows the rounding of the last digit that snowlo run prints: t_rel percentage points on a KITTI-length
# path; ATE metres on a path under 100 m, where t_rel's segments are 2-37 m and the docs read ATE (docs/accuracy.md)
DEPLOYED_SLACK = {"t_rel": 0.005, "ate": 0.0005}
GATE_SEED, GATE_FRAMES = 909, 300  # the report's


def exported(checkpoint: Path, exports: Path) -> Path:
    out = exports / f"{checkpoint.parent.name}-{checkpoint.stem}"
    manifest = out / MANIFEST_NAME
    if manifest.is_file() and json.loads(manifest.read_text())["checkpoint"]["sha256"] == sha256_file(checkpoint):
        return out
    return export_model(checkpoint, out, overwrite=True)  # none yet, or graphs of an earlier state of this file


def sequences(args) -> list[tuple[str, Path, str]]:
    """(name, folder, platform) of every sequence: the --seq ones, then the report's held-out sets."""
    chosen = [(seq.name, seq, "car") for seq in args.sequences]
    if args.held_out is not None:
        for held_out in (s for s in EVALUATION_SETS if s.held_out):
            seq = evaluation_sequence(args.held_out, held_out, GATE_SEED, GATE_FRAMES)
            chosen.append((held_out.key, seq, "handheld" if held_out.motion == "handheld" else "car"))
    return chosen


def weights_alive(checkpoint: Path, drive: Path) -> tuple[list[str], list[str]]:
    """What the gate's weight check finds wrong with ``checkpoint`` (model/health.py): empty when all is alive;
    and the parameters that learn from a weak gradient (printed, not gated)."""
    from snowlo.model import load_checkpoint
    from snowlo.model.health import WEAK, dead_weights, gradient_rms, weak_gradients

    model = load_checkpoint(checkpoint)
    rms = gradient_rms(model, drive)
    return dead_weights(model) + weak_gradients(rms), weak_gradients(rms, WEAK)


def gate(today: Path, candidate: Path, table: dict, health: tuple[list[str], list[str]]) -> bool:
    """Print the candidate's gate verdicts against ``today``; True when it passes every one."""
    from snowlo.model.health import WEAK

    rows = table[str(candidate)]
    base = table[str(today)]

    def worse(row: str) -> list[str]:
        return [name for name, r in rows.items() if not r[row]["t_rel"] < base[name][row]["t_rel"]]

    def worse_deployed(name: str) -> bool:
        figure = "ate" if rows[name]["short_path"] else "t_rel"
        return rows[name]["snowlo (runtime)"][figure] > base[name]["snowlo (runtime)"][figure] + DEPLOYED_SLACK[figure]

    problems, weak = health
    verdicts = {
        "every weight alive": problems,
        f"the network alone (from the prior, as deployed) better than {today.name} on every sequence": worse(ALONE),
        f"deployed no worse than {today.name} on any sequence": [name for name in rows if worse_deployed(name)],
    }
    for what, failures in verdicts.items():
        print(f"gate {candidate}: {what}: " + ("pass" if not failures else f"FAIL ({', '.join(failures[:6])})"))
    from_identity = worse("network only")
    answer = "yes" if not from_identity else f"no ({', '.join(from_identity)})"
    print(f"not a gate, {candidate}: the network alone from the identity better on every sequence: {answer}")
    print(f"not a gate, {candidate}: gradients under {WEAK:.0e} x the median: " + (", ".join(weak[:6]) or "none"))
    return not any(verdicts.values())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoints", type=Path, nargs="+")
    parser.add_argument("--seq", dest="sequences", type=Path, action="append", default=[])
    parser.add_argument("--held-out", type=Path, default=None, help="where the report's held-out sets are (simulated once)")
    parser.add_argument("--gate", action="store_true", help="hold every checkpoint after the first to the shipping gates")
    parser.add_argument("--json", type=Path, default=None, help="also write every figure here")
    parser.add_argument("--exports", type=Path, default=Path("training/exports"))
    parser.add_argument("--rows", nargs="+", choices=ROWS, default=list(ROWS), help="run only these rows (the gate needs all three)")
    args = parser.parse_args()
    if args.gate and set(args.rows) != set(ROWS):
        parser.error("--gate needs every row (leave --rows out)")
    chosen = sequences(args)
    if not chosen:
        parser.error("name sequences: --seq SEQ_DIR or --held-out DATA")
    table: dict[str, dict] = {}
    for checkpoint in args.checkpoints:
        model_dir = exported(checkpoint, args.exports)
        for name, seq, platform in chosen:
            gt, results, _ = methods.compare_methods(model_dir, seq, methods=tuple(args.rows), platform=platform)
            guard = {row: f", guard {r.replaced}" if r.replaced is not None else "" for row, r in results.items()}
            cells = [f"{row} {r.t_rel:6.2f} / {r.r_rel:6.2f} / ATE {r.ate:.4f}{guard[row]}" for row, r in results.items()]
            print(f"{str(checkpoint):40s} {name:32s} " + " | ".join(cells), flush=True)
            row_figures = {row: {"t_rel": r.t_rel, "r_rel": r.r_rel, "ate": r.ate, "replaced": r.replaced} for row, r in results.items()}
            table.setdefault(str(checkpoint), {})[name] = {**row_figures, "short_path": tuple(fitting_lengths(gt)) != KITTI_LENGTHS}
    for checkpoint, rows in table.items():
        if ROWS[0] in args.rows:
            print(f"{checkpoint:40s} mean deployed t_rel {statistics.fmean(r[ROWS[0]]['t_rel'] for r in rows.values()):.2f} %")
    passed = True
    if args.gate and len(args.checkpoints) > 1:
        drive = chosen[0][1]
        for candidate in args.checkpoints[1:]:
            passed &= gate(args.checkpoints[0], candidate, table, weights_alive(candidate, drive))
    if args.json is not None:
        args.json.write_text(json.dumps(table, indent=1) + "\n")
    sys.exit(0 if passed else 1)


if __name__ == "__main__":
    main()
