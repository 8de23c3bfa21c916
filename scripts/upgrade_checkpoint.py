"""Carry a checkpoint of the architecture before ``attention_prenorm`` over to today's default, to fine-tune it.

    .venv/bin/python scripts/upgrade_checkpoint.py OLD.pt NEW.pt
    snowlo train DATA... --init NEW.pt --config configs/finetune-prenorm.toml --out training/prenorm

Every weight whose name and shape are unchanged is copied. The attention projections that the old
architecture starved (MPWP's W_Q2, W_K2, W_V2, W_O, W_Q, W_K and the non-local block's query and
key, decayed to ~1e-37 and ~5e-4 in the first shipped checkpoint) are freshly initialised instead:
at zero, a query and a key give each other no gradient, so fine-tuning alone cannot revive them.
The new LayerNorms start as the identity map of a normalisation (weight 1, bias 0).
"""

from __future__ import annotations

import dataclasses
import sys

import torch

from snowlo.model import SnowLO, load_checkpoint, save_checkpoint

RESTART = ("ppwp.mpwp.w_q2.", "ppwp.mpwp.w_k2.", "ppwp.mpwp.w_v2.", "ppwp.mpwp.w_o.", "ppwp.mpwp.w_q.", "ppwp.mpwp.w_k.", "non_local.query.", "non_local.key.")


def upgrade(old_path: str, new_path: str, seed: int = 0) -> None:
    old = load_checkpoint(old_path)
    if old.config.attention_prenorm:
        raise SystemExit(f"{old_path}: already has attention_prenorm; nothing to upgrade")
    torch.manual_seed(seed)
    new = SnowLO(dataclasses.replace(old.config, attention_prenorm=True))
    state, old_state = new.state_dict(), old.state_dict()
    copied, fresh = [], []
    for name, value in state.items():
        if name in old_state and old_state[name].shape == value.shape and not any(part in name for part in RESTART):
            state[name] = old_state[name].clone()
            copied.append(name)
        else:
            fresh.append(name)
    new.load_state_dict(state)
    save_checkpoint(new, new_path, extra_meta={"upgraded_from": str(old_path), "fresh": ", ".join(fresh)})
    print(f"{new_path}: {len(copied)} tensors copied, {len(fresh)} fresh: {', '.join(fresh)}")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    upgrade(sys.argv[1], sys.argv[2])
