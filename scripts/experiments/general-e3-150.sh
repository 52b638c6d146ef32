#!/usr/bin/env bash
# The general E3/150 policy: the README's main command, as given, and its artifacts.
#
# Runs `./scripts/run.sh --out OUT` (Hybrid-MASAC trained 30 minutes through the service over
# E3/150 field seeds 1-1000, then evaluated on the reporting set's 20 held-out fields, seeds
# 30001-30020, 100 pairs each from pair seed 21, beside A*-Free and A*-Tripod, with one try a
# step and with 4 candidate steps), then copies what the docs cite into docs/results/general-e3-150/,
# exports the policy (slow-averaged weights) into policies/default/ (what `hexgait serve` plans
# with by default) and regenerates the figure blocks of README.md and docs/results/*.md.
#
# How long: about 39 minutes on the 2-vCPU machine (measured 2026-12-20: 30 minutes of
# training, then about 4 of evaluations: field 1 and A* there, the 20 held-out fields twice; and
# about 4 for Table 1, the first 10 of them in each of the nine environments, into table1/). Run it alone: a build beside it takes the
# training's cores. OUT defaults to out/general-e3-150; rerunning reuses a finished run.
set -euo pipefail
cd "$(dirname "$0")/../.."
out="${1:-out/general-e3-150}"
./scripts/run.sh --out "$out"
run="$(ls -d "$out"/hybrid-masac-e3-150-fields1000-s1-local-reachable)"
dest=docs/results/general-e3-150
mkdir -p "$dest"
cp "$run/eval-fields.json" "$dest/eval-fields.json"
cp "$run/eval-fields-candidates-4.json" "$dest/eval-fields-candidates-4.json"
cp "$out/metrics.json" "$dest/metrics.json"
cp "$out/report.md" "$dest/report.md"
rm -rf "$dest/table1" && cp -r "$run/table1" "$dest/table1"
# The training curve, thinned to every 50th episode (the full one is megabytes).
python3 - "$run/curve.json" "$dest/curve-every-50th.json" <<'PY'
import json, sys
curve = json.load(open(sys.argv[1]))
json.dump(curve[::50], open(sys.argv[2], "w"))
PY
./target/release/hexgait export --checkpoint "$run" --weights slow-averaged --out policies/default
./target/release/hexgait report --docs README.md docs/results/*.md
echo "general-e3-150.sh: artifacts in $dest, the policy in policies/default/"
