#!/usr/bin/env bash
# Start, or resume, the training run of configs/recipe.toml, kept in the tracked folder training-run/
# (last.pt with optimiser, scheduler and history; train_log.csv; command.txt), under nohup and nice.
# Epoch checkpoints go to data/epochs/ (ignored), prepared frames to data/cache/.
#   bash tools/train_recipe.sh            start, or resume where training-run/last.pt is
set -euo pipefail
cd "$(dirname "$0")/.."
D=data/recipe
train=(); for s in "$D"/sim-1??-* "$D"/*-train; do train+=("$s"); done
val=(--val "$D/sim-val-200" --val "$D/sim-val-201-rural" --val "$D/kitti-urban-val" --val "$D/radiate-fog-val" --val "$D/snowy-kitti-val")
cmd=(.venv/bin/snowlo train "${train[@]}" "${val[@]}" --config configs/recipe.toml --out training-run --epoch-dir data/epochs --cache data/cache --device cpu)
[ -f training-run/last.pt ] && cmd+=(--resume)
mkdir -p training-run
printf '%q ' "${cmd[@]}" > training-run/command.txt; echo >> training-run/command.txt
echo "$(date -u +%FT%TZ) $(git rev-parse --short HEAD) ${cmd[*]}" >> training-run/starts.log
nohup nice -n 10 "${cmd[@]}" >> training-run/train.out 2>&1 &
echo "$!" > data/train.pid
echo "training: pid $(cat data/train.pid), log training-run/train.out"
