#!/usr/bin/env bash
# The main job on one machine: builds hexgait and runs `hexgait run` (until training exists: the
# A*-Tripod and A*-Free baselines on E3 with 150 piles, 100 seeded pairs), writing out/report.md,
# out/metrics.json and pictures. Extra flags go to `hexgait run` (see `hexgait run --help`).
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v cargo >/dev/null 2>&1; then
  echo "run.sh: cargo is not on PATH; install the Rust toolchain (rustup) first" >&2
  exit 1
fi
cargo build --release --locked --bin hexgait
exec ./target/release/hexgait run "$@"
