"""Switch a checkpoint's l0 non-local block to the ``superpoint`` variant, keeping every weight.

    .venv/bin/python scripts/superpoint_checkpoint.py IN.pt OUT.pt [global|superpoint]

The first shipped checkpoint was trained with ``nonlocal_variant = "global"`` (every l0 point attends
to all N0 = 8192), and its attention learnt nothing: the query and key weights are ~2e-3, and the
attention entropy is log(N0) to six digits (every weight 1/8192 +- 1 %). The block then adds the
mean of the values over all points. The ``superpoint`` variant takes the keys and values at the
N3 = 128 l3 points instead: the same parameters, so the same state dict, and a mean over 128 FPS
samples instead of 8192 points. On a simulated hdl64 frame the block's output moves by 3.7 %, the
encoder graph runs in a third of the time (49 -> 16 ms on 2 cores), and the deployed and network-only
accuracy on the seed-904 development sets did not change (docs/paper-silent.md, row "non-local block
at l0"). A checkpoint whose attention has learnt something needs retraining instead.
The third argument switches back (the default: superpoint).
"""

from __future__ import annotations

import dataclasses
import sys

from snowlo.model import SnowLO, load_checkpoint, read_checkpoint, save_checkpoint


def switch(old_path: str, new_path: str, variant: str = "superpoint") -> None:
    old = load_checkpoint(old_path)
    if old.config.nonlocal_variant == variant:
        raise SystemExit(f"{old_path}: already nonlocal_variant = {variant!r}")
    new = SnowLO(dataclasses.replace(old.config, nonlocal_variant=variant))
    new.load_state_dict(old.state_dict())  # strict: the variants share every parameter
    meta = {k: v for k, v in read_checkpoint(old_path)["meta"].items() if k not in ("snowlo_version", "torch_version", "created")}
    meta["nonlocal_variant_switched"] = f"{old.config.nonlocal_variant!r} -> {variant!r} by scripts/superpoint_checkpoint.py, weights unchanged, not retrained"
    save_checkpoint(new, new_path, extra_meta=meta)  # the recipe, history and selection of the original kept
    print(f"{new_path}: nonlocal_variant {old.config.nonlocal_variant!r} -> {variant!r}, {len(new.state_dict())} tensors kept")


if __name__ == "__main__":
    if len(sys.argv) not in (3, 4):
        raise SystemExit(__doc__)
    switch(*sys.argv[1:])
