#!/usr/bin/env bash
# The main job on one machine: installs libtorch (PyPI torch, once), builds hexgait and runs
# `hexgait run`: Hybrid-MASAC trained for 30 minutes over 1000 E3 fields with 150 piles (field
# seeds 1-1000, each episode on a field drawn from them), then evaluated on 20 held-out fields
# (seeds 30001-30020, pair seed 21, docs/results/protocol.md) beside A*-Free and A*-Tripod, through the
# service (learner + 1 actor as processes; `--actors 0`: in one process), with `--obs local` (the
# legs also see the piles nearest each foot: the mode with the best recorded figures at home and
# on unseen fields, docs/history/learning.md; `--obs paper` for eq. 12 alone) and
# `--foothold reachable` (a swing foot lands on the nearest pile inside its workspace, beyond the
# paper: the rule that reaches the E3/150 headline with one try a step; `--foothold nearest` for
# the paper's rule), evaluated on
# 100 seeded pairs beside A*-Tripod and A*-Free with the slow average of the trained weights
# (`--weights slow-averaged`, the best recorded at home; `--weights current` for the policy as
# trained, the paper's protocol), and out/report.md with the figures. Extra flags
# go to `hexgait run` (see `hexgait run --help`, e.g. --minutes 5 --out other). Rerunning resumes
# an unfinished run and reuses a finished one.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v cargo >/dev/null 2>&1; then
  echo "run.sh: cargo is not on PATH; install the Rust toolchain (rustup) first" >&2
  exit 1
fi
./scripts/libtorch.sh >/dev/null
# glibc's allocator: keep freed tensor memory in the heap instead of returning it to the kernel
# after every update (a batch-1024 update then takes 17x fewer page faults and about 6% less
# time; docs/decisions.md). Inherited by the roles `hexgait run` starts. Set them to override.
export MALLOC_MMAP_THRESHOLD_="${MALLOC_MMAP_THRESHOLD_:-33554432}"
export MALLOC_TRIM_THRESHOLD_="${MALLOC_TRIM_THRESHOLD_:-268435456}"
cargo build --release --locked --bin hexgait --bin hexgait-full
obs=(--obs local)
foothold=(--foothold reachable)
weights=(--weights slow-averaged)
# One policy for every field: each episode on a field drawn from E3/150 seeds 1-1000 (the
# training range of docs/results/protocol.md); `--fields 1` trains on field 1 alone.
fields=(--fields 1000)
for a in "$@"; do
  case "$a" in
    --fields|--fields=*|--terrain|--terrain=*) fields=() ;;
    --obs|--obs=*) obs=() ;;
    --foothold|--foothold=*) foothold=() ;;
    --weights|--weights=*) weights=() ;;
  esac
done
exec ./target/release/hexgait run "${obs[@]}" "${foothold[@]}" "${weights[@]}" "${fields[@]}" "$@"
