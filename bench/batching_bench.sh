#!/usr/bin/env bash
# Step-level against request-level batching (diffclone_server --batching step|request), measured
# with diffclone_loadgen on loopback like bench/server_bench.sh: for each batching mode a server
# with the same other flags, the concurrency list run against it, and one markdown table of
# calls, rps, latency percentiles, mean batch, the denoising steps the server used and errors.
# Then, with DEADLINE=1 (or DEADLINE_FLAGS given), the deadline rows: step batching at each
# DEADLINE_CONCURRENCY with DEADLINE_FLAGS, showing the share of calls answered OK within the
# budget and how far the server shortened the schedules. Prints figures, asserts nothing.
#
#   bench/batching_bench.sh WEIGHTS [loadgen flags, e.g. --image F --steps 10 --scheduler ddim]
#   CONCURRENCY="16 64" DURATION=20s SERVER_FLAGS="--max_batch_size 16" bench/batching_bench.sh ...
#   DEADLINE=1 bench/batching_bench.sh ...        adds the deadline rows
#   bench/batching_bench.sh W --arrival poisson --rps 2 ...   open loop: 2 calls/s per client
# Environment: CONCURRENCY ("16 64"), DURATION (20s a row), BATCHING ("request step"),
# SERVER_FLAGS, DEADLINE (0), DEADLINE_FLAGS ("--latency_budget_ms 250 --min_steps 4", after
# the load's flags, so they win), DEADLINE_CONCURRENCY (64; a list gives a row each), PORT
# (50161), BUILD_DIR (build).
#
# docs/benchmarks.md's server figures use the full-size model (DiffClone's architecture:
# ResNet-50 and the 94.7M-parameter U-Net) with random weights in bf16, which the parity
# fixtures make through the real exporter (model/python/export.py --dtype bf16):
#   /usr/bin/python3 model/python/make_parity_fixtures.py --size full --out build/testdata/full \
#       --photos tests/data/photos          # writes build/testdata/full/model_bf16.bin
#   DEADLINE=1 bench/batching_bench.sh build/testdata/full/model_bf16.bin \
#       --image tests/data/photos/rocket.jpg --scheduler ddim --steps 10
# The same from trained weights:
#   /usr/bin/python3 model/python/export.py --agent Agent.pth --stats policy_stats.pkl \
#       --encoder moco_v2_800ep_pretrain.pth.tar --out model_bf16.bin --task pour --dtype bf16
set -euo pipefail
cd "$(dirname "$0")/.."
source bench/bench_lib.sh
weights=${1:?usage: bench/batching_bench.sh WEIGHTS [loadgen flags]}
shift
concurrency=${CONCURRENCY:-16 64}
duration=${DURATION:-20s}
modes=${BATCHING:-request step}
port=${PORT:-50161}
deadline=${DEADLINE:-0}
[[ -n ${DEADLINE_FLAGS:-} ]] && deadline=1
deadline_flags=${DEADLINE_FLAGS:---latency_budget_ms 250 --min_steps 4}
deadline_c=${DEADLINE_CONCURRENCY:-64}

scratch=$(mktemp -d)
trap 'bench_stop_server; rm -rf "$scratch"' EXIT

load() {  # concurrency, report path, then more loadgen flags
  local c=$1 out=$2
  shift 2
  "$bench_loadgen" --target "127.0.0.1:$port" -c "$c" -z "$duration" --skipFirst "$c" \
    --format json --output "$out" "$@"
}

bench_cpu_line >&2
echo "model: $weights; load: $*; ${duration} per row; server flags: ${SERVER_FLAGS:-(defaults)}"
echo
bench_table header --steps --codes batching concurrency
deadline_done=0
for mode in $modes; do
  # shellcheck disable=SC2086
  bench_start_server "$port" --weights "$weights" --batching "$mode" ${SERVER_FLAGS:-}
  for c in $concurrency; do
    load "$c" "$scratch/$mode-$c.json" "$@"
    bench_table row --steps --codes "$scratch/$mode-$c.json" "$mode" "$c"
  done
  if [[ $deadline == 1 && $mode == step ]]; then
    for c in $deadline_c; do
      # shellcheck disable=SC2086
      load "$c" "$scratch/deadline-$c.json" "$@" $deadline_flags
    done
    deadline_done=1
  fi
  bench_stop_server
done
if [[ $deadline == 1 ]]; then
  if [[ $deadline_done == 0 ]]; then  # BATCHING without step: a step server for these rows.
    # shellcheck disable=SC2086
    bench_start_server "$port" --weights "$weights" --batching step ${SERVER_FLAGS:-}
    for c in $deadline_c; do
      # shellcheck disable=SC2086
      load "$c" "$scratch/deadline-$c.json" "$@" $deadline_flags
    done
    bench_stop_server
  fi
  echo
  echo "deadline: $deadline_flags"
  echo
  bench_table header --budget --steps --codes batching concurrency
  for c in $deadline_c; do
    bench_table row --budget --steps --codes "$scratch/deadline-$c.json" step "$c"
  done
fi
