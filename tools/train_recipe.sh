#!/usr/bin/env bash
# Start, or resume, a stage of the next checkpoint's training run, kept in the tracked folder training-run/
# (last.pt with optimiser, scheduler and history; train_log.csv; command.txt), under nohup and nice.
# Epoch checkpoints go to data/epochs/ (ignored), prepared frames to data/cache/.
#   bash tools/train_recipe.sh                   stage 1, configs/recipe.toml (N0 = 4096): start or resume
#   bash tools/train_recipe.sh recipe-finetune   stage 2, configs/recipe-finetune.toml (N0 = 8192): starts from
#                                                stage 1's final state (commit 7afe157), or resumes
#   bash tools/train_recipe.sh recipe-identity   stage 3, configs/recipe-identity.toml: starts from stage 2's final
#                                                state (commit 8cf1b79), or resumes
#   bash tools/train_recipe.sh recipe-identity-only   stage 4, configs/recipe-identity-only.toml: starts from stage 3's
#                                                final state (commit ba2b26b), or resumes
#   bash tools/train_recipe.sh recipe-wide-prior stage 5, configs/recipe-wide-prior.toml: starts from stage 4's final
#                                                state (commit 15c76ed), or resumes (stopped after epoch 5: its state
#                                                is training-run/ at commit d5c709a)
# Each stage's log is kept in docs/training/ once it ends.
set -euo pipefail
cd "$(dirname "$0")/.."
stage=${1:-recipe}
declare -A FROM=([recipe-finetune]=7afe157 [recipe-identity]=8cf1b79 [recipe-identity-only]=ba2b26b [recipe-wide-prior]=15c76ed)  # training-run/ after the stage before's last epoch
declare -A BEFORE=([recipe-finetune]=stage1 [recipe-identity]=stage2 [recipe-identity-only]=stage3 [recipe-wide-prior]=stage4)
[ -f "configs/$stage.toml" ] || { echo "train_recipe.sh: no configs/$stage.toml (stages: recipe, recipe-finetune, recipe-identity, recipe-identity-only, recipe-wide-prior)" >&2; exit 2; }
D=data/recipe
train=(); for s in "$D"/sim-1??-* "$D"/*-train; do train+=("$s"); done
val=(--val "$D/sim-val-200" --val "$D/sim-val-201-rural" --val "$D/kitti-urban-val" --val "$D/radiate-fog-val" --val "$D/snowy-kitti-val")
cmd=(.venv/bin/snowlo train "${train[@]}" "${val[@]}" --config "configs/$stage.toml" --out training-run --epoch-dir "data/epochs/$stage" --cache data/cache --device cpu)
mkdir -p training-run data
if [ -f training-run/last.pt ] && grep -q -- "--config configs/$stage.toml" training-run/command.txt; then
  cmd+=(--resume)
elif [ -n "${FROM[$stage]:-}" ]; then
  # the stage before's state leaves the run folder (its weights stay in the history at its commit, its log in docs/training/)
  before=${BEFORE[$stage]}
  git show "${FROM[$stage]}:training-run/last.pt" > "data/recipe-$before.pt"
  rm -f training-run/last.pt training-run/train_log.csv
  cmd+=(--init "data/recipe-$before.pt")
fi
printf '%q ' "${cmd[@]}" > training-run/command.txt; echo >> training-run/command.txt
echo "$(date -u +%FT%TZ) $(git rev-parse --short HEAD) ${cmd[*]}" >> training-run/starts.log
nohup nice -n 10 "${cmd[@]}" >> training-run/train.out 2>&1 &
echo "$!" > data/train.pid
echo "training: pid $(cat data/train.pid), log training-run/train.out"
