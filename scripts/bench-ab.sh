#!/usr/bin/env bash
# Interleaved A/B of learner bench binaries: runs each binary's `METHOD/update_batch_1024` in
# turn, ROUNDS times, and prints one criterion median per run. This host's speed moves by
# 10-25% between sittings (docs/history/benchmarks.md), so only the binaries of one round
# compare. Build each side with `cargo bench -p hexgait-agents --bench learner --no-run` and copy
# the binary it names (target/release/deps/learner-*) somewhere before building the other.
#
#   scripts/bench-ab.sh ROUNDS BINARY...        (METHOD=hybrid-masac by default)
set -euo pipefail
if [ $# -lt 2 ]; then
  echo "usage: $0 ROUNDS BINARY..." >&2
  exit 2
fi
cd "$(dirname "$0")/.."
export MALLOC_MMAP_THRESHOLD_="${MALLOC_MMAP_THRESHOLD_:-33554432}"
export MALLOC_TRIM_THRESHOLD_="${MALLOC_TRIM_THRESHOLD_:-268435456}"
method="${METHOD:-hybrid-masac}"
export HEXGAIT_BENCH_METHODS="$method"
rounds=$1
shift
for round in $(seq "$rounds"); do
  for bin in "$@"; do
    median=$("$bin" --bench "$method/update_batch_1024\$" --warm-up-time 1 --measurement-time 4 \
      --noplot 2>&1 | awk '/time:/ {print $4, $5}')
    echo "$round $bin ${median:-failed}"
  done
done
