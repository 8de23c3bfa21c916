#!/usr/bin/env bash
# Pause (STOP) or resume (CONT) the recipe's training run and its data-loader processes, e.g. around a benchmark.
#   bash tools/pause_training.sh stop|cont
set -euo pipefail
sig=${1:?usage: pause_training.sh stop|cont}
pids=$(pgrep -f "snowlo train" || true; pgrep -f "multiprocessing.forkserver" || true)
[ -n "$pids" ] && kill -"${sig^^}" $pids
echo "$sig: $(echo $pids | wc -w) processes"
