#!/usr/bin/env bash
# The tuning sweep behind `search`'s defaults (docs/results/search.md, docs/decisions.md): the
# committed policy on the tuning set (10 fields from seed 20 001, 20 pairs each, pair seed 11),
# one setting changed at a time from samples 16, weight 5, visits 2, 300 expansions, prefilter on
# (the defaults when the sweep began; weight 10 was then chosen from it), and the A* baselines on
# the same pairs. Writes docs/results/search/tuning/*.json; each file's `search_params` and
# `provenance` say what made it.
set -euo pipefail
cd "$(dirname "$0")/../.."
out=docs/results/search/tuning
mkdir -p "$out"
bin=target/release/hexgait
eval_on() { # PILES NAME ARGS...
  local piles=$1 name=$2; shift 2
  "$bin" eval --checkpoint policies/default --fields 10 --field-seed 20001 --pair-seed 11 \
    --pairs 20 --env e3 --piles "$piles" "$@" --out "$out/e3-$piles-$name.json" 2>/dev/null \
    | tr ';' '\n' | grep -E "search|A\*-Free 80" | tr '\n' ' '
  echo " <- e3/$piles $name"
}
base=(--no-astar --search --search-samples 16 --search-visits 2 --search-expansions 300)
for piles in 150 100; do
  eval_on "$piles" astar --astar-fine-grid 80
  for w in 3 5 10 20; do eval_on "$piles" "weight-$w" "${base[@]}" --search-weight "$w"; done
  eval_on "$piles" expansions-1000 "${base[@]}" --search-weight 5 --search-expansions 1000
  eval_on "$piles" samples-32 "${base[@]}" --search-weight 5 --search-samples 32
done
for w in 1 2; do eval_on 150 "weight-$w" "${base[@]}" --search-weight "$w"; done
for n in 4 8; do eval_on 150 "samples-$n" "${base[@]}" --search-weight 5 --search-samples "$n"; done
for v in 1 4; do eval_on 150 "visits-$v" "${base[@]}" --search-weight 5 --search-visits "$v"; done
eval_on 150 no-prefilter "${base[@]}" --search-weight 5 --search-no-prefilter
