"""Turn one epoch of a training run into the checkpoint that ships: the weights, the recipe, no optimiser.

    .venv/bin/python tools/ship_checkpoint.py RUN/epoch_NNN.pt OUT.pt --recipe "..." --selected-by "..." [--overwrite]

The weights bit for bit, the run's history and recipe, no optimiser (model.checkpoint.ship_checkpoint).
An existing OUT (the bundled checkpoint) is replaced only with ``--overwrite``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from snowlo.model.checkpoint import CheckpointError, ship_checkpoint


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("source", type=Path, help="an epoch_NNN.pt (or last.pt) of a training run")
    parser.add_argument("out", type=Path, help="where the shipped checkpoint is written")
    parser.add_argument("--recipe", required=True, help="how it was trained, in a sentence (and where the docs say more)")
    parser.add_argument("--selected-by", required=True, help="why this epoch: the rule and the sequences it was applied to")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing OUT")
    args = parser.parse_args()
    try:
        meta = ship_checkpoint(args.source, args.out, args.recipe, args.selected_by, args.overwrite)
    except CheckpointError as exc:
        raise SystemExit(f"error: {exc}") from None
    print(f"{args.out}: epoch {meta['epochs']} of {meta['source']}, {meta['train_wall_s']:.0f} s of training, no optimiser state")


if __name__ == "__main__":
    main()
