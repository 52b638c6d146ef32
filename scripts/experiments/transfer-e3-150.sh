#!/usr/bin/env bash
# Table 5's direct transfer on new layouts: the general E3/150 policy
# (scripts/experiments/general-e3-150.sh, slow-averaged weights) and the paper's protocol
# (scripts/experiments/paper-e3-150.sh, the weights as trained), each evaluated with one try a
# step on 20 E1 and 20 E2 fields of 150 piles of the reporting set (field seeds 30001-30020:
# layouts neither trained on), 100 pairs each from pair seed 21, beside A*-Free and A*-Tripod.
# Writes docs/results/{general,paper}-e3-150/transfer-{e1,e2}.json and regenerates the figure
# blocks.
#
# How long: about 2 minutes on the 2-vCPU machine (evaluations only; the two runs must exist:
# GENERAL defaults to out/general-e3-150, PAPER to out/paper-e3-150).
set -euo pipefail
cd "$(dirname "$0")/../.."
general="${1:-out/general-e3-150}/hybrid-masac-e3-150-fields1000-s1-local-reachable"
paper="${2:-out/paper-e3-150}/hybrid-masac-e3-150-s1"
cargo build --release --locked --bin hexgait --bin hexgait-full
for kind in e1 e2; do
  ./target/release/hexgait eval --checkpoint "$general" --weights slow-averaged \
    --env "$kind" --piles 150 --fields 20 --field-seed 30001 --pairs 100 --pair-seed 21 \
    --out "docs/results/general-e3-150/transfer-$kind.json"
  ./target/release/hexgait eval --checkpoint "$paper" --weights current \
    --env "$kind" --piles 150 --fields 20 --field-seed 30001 --pairs 100 --pair-seed 21 \
    --out "docs/results/paper-e3-150/transfer-$kind.json"
done
./target/release/hexgait report --docs README.md docs/results/*.md
echo "transfer-e3-150.sh: docs/results/{general,paper}-e3-150/transfer-{e1,e2}.json"
