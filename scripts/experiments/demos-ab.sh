#!/usr/bin/env bash
# Does training from A*-Free's demonstrations help? One A/B on the tuning set (issue 42, item 1):
# demonstrations from 100 training fields (E3/150 seeds 1-100, 10 pairs each, A*-Free 80 x 80
# held to the action bounds, so every plan step is one,
# the main command's game), then two single-process runs of 15 minutes each, one after the other
# (never beside each other), seed 1, over E3/150 seeds 1-1000 with the main command's game: the
# paper's training, and the same with half of every minibatch from the demonstrations
# (`train.demos`, `train.demo_share` 0.5). Each is evaluated on the tuning set (10 fields from
# 20 001, 20 pairs, pair seed 11, slow-averaged weights) alone and with `search`. Writes
# docs/results/demos/ab/*.json; OUT (default out/demos-ab) keeps the runs.
set -euo pipefail
cd "$(dirname "$0")/../.."
out=${1:-out/demos-ab}
bin=target/release/hexgait
mkdir -p "$out" docs/results/demos/ab
"$bin" demos --fields 100 --field-seed 1 --pairs 10 --grid 80 --bounded --obs local --foothold reachable --out "$out/demos"
echo "{\"train\": {\"demos\": \"$out/demos\", \"demo_share\": 0.5}}" > "$out/agent-demos.json"
common=(train --fields 1000 --obs local --foothold reachable --minutes 15 --seed 1 --no-eval)
"$bin" "${common[@]}" --out "$out/base"
"$bin" "${common[@]}" --agent-config "$out/agent-demos.json" --out "$out/demos50"
for run in base demos50; do
  "$bin" eval --checkpoint "$out/$run" --weights slow-averaged --fields 10 --field-seed 20001 \
    --pair-seed 11 --pairs 20 --search --out "docs/results/demos/ab/tuning-$run.json"
done
python3 scripts/experiments/curve_minutes.py "$out/base" "$out/demos50" > docs/results/demos/ab/curves.json
