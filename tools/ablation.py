"""The paper's ablation (baseline, +PSM, +PSM+MPWP, +PSM+MPWP+M) trained by the recipe's first stage, shortened.
    .venv/bin/python tools/ablation.py [--epochs 5] [--out data/ablation] [--log docs/ablation]

Each variant is configs/recipe.toml (stage 1: N0 = 4096, from scratch, the same seed and so the same pairs) with
the paper's switches set, trained for ``--epochs`` epochs of its 300 pairs on the recipe's training sets. Its last
epoch (no selection), and the two before it to show a run's epoch-to-epoch noise, then run as the network alone,
from the prior as deployed and from the identity, on the report's held-out snow sets (docs/accuracy.md,
"Ablation"). A finished variant is not trained again, an interrupted one resumes. The figures go to
``--log``/ablation.json and each variant's train_log.csv beside it (tracked); the weights stay under ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tomllib
from pathlib import Path

from compare_checkpoints import GATE_FRAMES, GATE_SEED, exported

from snowlo.evaluation import methods
from snowlo.evaluation.report import EVALUATION_SETS, evaluation_sequence

# the paper's rows: M is the intensity mask (eq. mask); the baseline weighs every point 1
VARIANTS = {
    "baseline": dict(use_psm=False, use_mpwp=False, use_mask=False),
    "+PSM": dict(use_psm=True, use_mpwp=False, use_mask=False),
    "+PSM+MPWP": dict(use_psm=True, use_mpwp=True, use_mask=False),
    "+PSM+MPWP+M": dict(use_psm=True, use_mpwp=True, use_mask=True),
}
ROWS = methods.NETWORK_ALONE  # from the identity, and from the prior as deployed
# the report's held-out sets in heavy snow as the run began (a set added later would leave earlier variants' rows short)
SNOW_SETS = ("vlp32-heavy", "heavy-step3", "rural-heavy", "parking-heavy")
ROOT = Path(__file__).resolve().parent.parent
RECIPE = ROOT / "configs" / "recipe.toml"
DATA = Path("data/recipe")


def folder_name(variant: str) -> str:
    return variant.strip("+").replace("+", "-").lower()


def variant_config(variant: str, epochs: int) -> dict:
    """The recipe's stage-1 config (its 'model' and 'train' tables) with the variant's switches and ``epochs``."""
    config = tomllib.loads(RECIPE.read_text())
    config["model"].update(VARIANTS[variant])
    config["train"]["epochs"] = epochs
    return config


def train(variant: str, run: Path, epochs: int) -> None:
    """Train (or resume) one variant, unless its last epoch is there."""
    if (run / f"epoch_{epochs:03d}.pt").is_file():
        return
    run.mkdir(parents=True, exist_ok=True)
    (run / "config.json").write_text(json.dumps(variant_config(variant, epochs), indent=1) + "\n")
    data = sorted(DATA.glob("sim-1??-*")) + sorted(DATA.glob("*-train"))
    cmd = [".venv/bin/snowlo", "train", *map(str, data), "--config", str(run / "config.json"), "--out", str(run), "--cache", "data/cache", "--device", "cpu"]
    if (run / "last.pt").is_file():
        cmd.append("--resume")
    print(f"{variant}: {' '.join(cmd[:2])} ... {' '.join(cmd[-8:])}", flush=True)
    subprocess.run(["nice", "-n", "10", *cmd], check=True)


def held_out_snow() -> list:
    return [s for s in EVALUATION_SETS if s.key in SNOW_SETS]


def evaluate(checkpoint: Path, out: Path, held_out: Path, label: str) -> dict:
    """The network alone on each held-out snow set: {set: {row: {t_rel, r_rel, ate}}}."""
    model_dir = exported(checkpoint, out / "exports")
    figures = {}
    for chosen in held_out_snow():
        seq = evaluation_sequence(held_out, chosen, GATE_SEED, GATE_FRAMES)
        _, results, _ = methods.compare_methods(model_dir, seq, methods=ROWS)
        figures[chosen.key] = {row: {"t_rel": r.t_rel, "r_rel": r.r_rel, "ate": r.ate} for row, r in results.items()}
        cells = " | ".join(f"{row} {r.t_rel:7.2f} % / {r.r_rel:7.2f} deg/100 m" for row, r in results.items())
        print(f"{label:20s} {chosen.key:14s} {cells}", flush=True)
    return figures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--out", type=Path, default=Path("data/ablation"))
    parser.add_argument("--log", type=Path, default=Path("docs/ablation"))
    parser.add_argument("--held-out", type=Path, default=Path("accuracy-data"), help="where the report's held-out sets are (simulated once)")
    args = parser.parse_args()
    os.chdir(ROOT)
    args.log.mkdir(parents=True, exist_ok=True)
    table_file = args.log / "ablation.json"
    table = json.loads(table_file.read_text()) if table_file.is_file() else {}
    # the last epoch is the variant's figure; the median of the last three (and their spread) shows how far one
    # epoch moves it, the run's noise
    evaluated = tuple(range(max(1, args.epochs - 2), args.epochs + 1))
    for variant in VARIANTS:
        run = args.out / folder_name(variant)
        train(variant, run, args.epochs)
        shutil.copyfile(run / "train_log.csv", args.log / f"{folder_name(variant)}_log.csv")
        entry = table.get(variant, {})
        if entry.get("trained_epochs") != args.epochs or "by_epoch" not in entry:
            entry = {"switches": VARIANTS[variant], "trained_epochs": args.epochs, "by_epoch": {}}
        for epoch in evaluated:
            if str(epoch) not in entry["by_epoch"]:
                entry["by_epoch"][str(epoch)] = evaluate(run / f"epoch_{epoch:03d}.pt", args.out, args.held_out, f"{variant} epoch {epoch}")
        table[variant] = entry
        tmp = table_file.with_suffix(".tmp")
        tmp.write_text(json.dumps(table, indent=1) + "\n")
        tmp.replace(table_file)
    sets = [s.key for s in held_out_snow()]
    for row in ROWS:
        print(f"\n{row}: t_rel % at epoch {evaluated[-1]} (median, min-max of epochs {evaluated[0]}-{evaluated[-1]})")
        print("| variant | " + " | ".join(sets) + " |\n|---|" + "---:|" * len(sets))
        for variant, entry in table.items():
            cells = []
            for k in sets:
                t_rel = [entry["by_epoch"][str(e)][k][row]["t_rel"] for e in evaluated]
                cells.append(f"{t_rel[-1]:.2f} ({statistics.median(t_rel):.2f}, {min(t_rel):.2f}-{max(t_rel):.2f})")
            print(f"| {variant} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
