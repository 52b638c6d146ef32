#!/usr/bin/env bash
# Table 1 on held-out fields from a committed policy export, without retraining (the
# experiment scripts of the runs write the same files from their checkpoints): POLICY (default
# the general E3/150 policy, policies/default, the slow-averaged weights of
# scripts/experiments/general-e3-150.sh) evaluated with one try a step
# on the first FIELDS (default 10) fields of the reporting set (field seeds 30001-, pair seed 21,
# 100 pairs each; docs/results/protocol.md) in each of the paper's nine environments (E1, E2,
# E3 with 300, 200 and 150 piles), A*-Free and A*-Tripod on the same pairs. One policy for all
# nine, where the paper trains one in each. Writes DEST/ENV-PILES.json (default
# DEST: docs/results/general-e3-150/table1) and regenerates the figure blocks.
#
# How long: about 3 minutes on the 2-vCPU machine (evaluations only, no training; measured
# 2026-12-20: 9 evaluations of 10 fields, 100 pairs each).
set -euo pipefail
cd "$(dirname "$0")/../.."
fields="${1:-10}"
policy="${POLICY:-policies/default}"
dest="${DEST:-docs/results/general-e3-150/table1}"
./scripts/libtorch.sh >/dev/null
cargo build --release --locked --bin hexgait --bin hexgait-full
mkdir -p "$dest"
for piles in 300 200 150; do
  for kind in e1 e2 e3; do
    ./target/release/hexgait eval --checkpoint "$policy" --env "$kind" --piles "$piles" \
      --fields "$fields" --field-seed 30001 --pairs 100 --pair-seed 21 \
      --out "$dest/$kind-$piles.json"
  done
done
./target/release/hexgait report --docs README.md docs/results/*.md
echo "table1-e3-150.sh: $dest/"
