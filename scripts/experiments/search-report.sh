#!/usr/bin/env bash
# Every planner on the reporting set's pairs (docs/results/protocol.md: field seeds 30001-30020,
# pair seed 21, 100 pairs a field), one after another in one run per kind of field: the committed
# policy alone (one try a step), `search` at its defaults, `auto`, A*-Free 20 x 20 (the paper's),
# A*-Free 80 x 80 and A*-Tripod, with each planner's plan time and TFM solves. E3/150 (what the
# policy trained on) and the sparser E3/120 and E3/100. Writes docs/results/search/report-*.json;
# docs/results/search.md and the README's Status show them (`hexgait report --docs ...`).
set -euo pipefail
cd "$(dirname "$0")/../.."
out=docs/results/search
mkdir -p "$out"
for piles in 150 120 100; do
  target/release/hexgait eval --checkpoint policies/default --fields 20 --field-seed 30001 \
    --pair-seed 21 --pairs 100 --env e3 --piles "$piles" --search --astar-fine-grid 80 \
    --out "$out/report-e3-$piles.json"
done
