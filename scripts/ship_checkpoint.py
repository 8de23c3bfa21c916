"""Turn one epoch of a training run into the checkpoint that ships: the weights, the recipe, no optimiser.

    .venv/bin/python scripts/ship_checkpoint.py RUN/epoch_NNN.pt OUT.pt --recipe "..." --selected-by "..." [--overwrite]

A training checkpoint carries everything ``--resume`` needs (optimiser and scheduler state, about
twice the weights' size); a user needs the weights and how they were made. The shipped file keeps
the run's per-epoch history, its data, its ``--init`` and placement (so the recipe can be checked),
the total training time of this run, and the two sentences a reader asks first: how it was trained
(``--recipe``) and why this epoch (``--selected-by``). The weights are copied bit for bit. An existing
OUT (the bundled checkpoint) is replaced only with ``--overwrite``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from snowlo.model import load_checkpoint, read_checkpoint, save_checkpoint


def ship(source: Path, out: Path, recipe: str, selected_by: str, overwrite: bool = False) -> dict:
    """Write ``out`` from the training checkpoint ``source``; returns the meta written."""
    training = read_checkpoint(source)["meta"].get("training")
    if not isinstance(training, dict) or "history" not in training:
        raise SystemExit(f"{source}: not a training checkpoint (no meta.training.history; is it shipped already?)")
    if out.exists() and not overwrite:
        raise SystemExit(f"{out}: already exists; pass --overwrite to replace it")
    history = json.loads(training["history"])
    meta = {
        "recipe": recipe,
        "selected_by": selected_by,
        "epochs": len(history),  # of this run; what its --init had before is in the recipe
        "train_wall_s": round(sum(row["seconds"] for row in history), 1),
        "source": f"{source.parent.name}/{source.name}",
        **{key: training[key] for key in ("history", "train_config", "data", "init", "placement")},
    }
    save_checkpoint(load_checkpoint(source), out, extra_meta=meta)
    return meta


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("source", type=Path, help="an epoch_NNN.pt (or last.pt) of a training run")
    parser.add_argument("out", type=Path, help="where the shipped checkpoint is written")
    parser.add_argument("--recipe", required=True, help="how it was trained, in a sentence (and where the docs say more)")
    parser.add_argument("--selected-by", required=True, help="why this epoch: the rule and the sequences it was applied to")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing OUT")
    args = parser.parse_args()
    meta = ship(args.source, args.out, args.recipe, args.selected_by, args.overwrite)
    print(f"{args.out}: epoch {meta['epochs']} of {meta['source']}, {meta['train_wall_s']:.0f} s of training, no optimiser state")


if __name__ == "__main__":
    main()
