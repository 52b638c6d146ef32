#!/usr/bin/env bash
# The recorded runs behind docs/history/learning.md, after `./scripts/run.sh` has written out/
# (Hybrid-MASAC, E3, 150 piles, seed 1, 30 minutes, and the A* baselines). Each command is one
# line of docs/results/commands.txt. Budgets are minutes of this 2-core machine.
# Usage: ./scripts/recorded-runs.sh [RUNS_DIR]   (default: results/, which git ignores)
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/libtorch.sh >/dev/null
cargo build --release --locked --bin hexgait --bin hexgait-full
runs="${1:-results}"
mkdir -p "$runs"
h=./target/release/hexgait
main=out/hybrid-masac-e3-150-s1
log() { echo "$*" >> "$runs/commands.txt"; echo "+ $*" >&2; "$@"; }
: > "$runs/commands.txt"
echo "./scripts/run.sh   # = hexgait run --minutes 30 --out out (E3, 150 piles, seed 1, 100 pairs, pair seed 2)" >> "$runs/commands.txt"
# The learned baselines of Table 2, same field, same defaults.
for m in masac sac-free sac-tripod hfg-drl; do
  log $h train --method $m --env e3 --piles 150 --seed 1 --minutes 4 --out "$runs/$m-e3-150-s1"
done
# Table 5: direct transfer of the main run, then fine-tuning for 100 episodes.
log $h eval --checkpoint $main --env e1 --piles 150 --seed 1 --out $main/transfer-e1.json
log $h eval --checkpoint $main --env e2 --piles 150 --seed 1 --out $main/transfer-e2.json
log $h eval --checkpoint $main --env e3 --piles 150 --seed 7 --out $main/transfer-e3.json
for e in "e1 1" "e2 1" "e3 7"; do
  set -- $e
  log $h train --init $main --env $1 --piles 150 --seed $2 --episodes 100 --out "$runs/ft100-$1-s$2"
done
# Table 1: two more cells, the easiest field (flat, 300 piles, 20 minutes) and the stairs with
# 300 piles (15 minutes).
log $h train --method hybrid-masac --env e1 --piles 300 --seed 1 --minutes 20 --out "$runs/hybrid-masac-e1-300-s1"
log $h train --method hybrid-masac --env e3 --piles 300 --seed 1 --minutes 15 --out "$runs/hybrid-masac-e3-300-s1"
log $h report --runs out --runs "$runs" --astar out/astar.json --out docs/history/learning/report.md --commands "$runs/commands.txt"
