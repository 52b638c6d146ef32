#!/usr/bin/env python3
"""Interleaved A/B of the learner's update benches, into JSON (issue 45).

    .venv/bin/python scripts/update_ab.py --json OUT [--rounds 5] [--env K=V ...] \\
        NAME=BINARY[:BENCH] ...

Each NAME=BINARY[:BENCH] is a learner bench binary (`cargo bench -p hexgait-agents --bench
learner --no-run` names it; copy it aside before building the other side) and the bench it
runs (default `update_batch_1024`; `update_batch_1024_cpu_kernels` is the CPU path). The
sides run in turn, `--rounds` times, each a criterion run of `--measurement-time` seconds; this
host's speed moves by 10-25% between minutes, so only sides of one round compare, and the JSON
keeps every round's median beside the median of the rounds. glibc's allocator is set as
scripts/run.sh sets it, and `HEXGAIT_BENCH_METHODS` (default hybrid-masac) picks the method.
"""

import argparse
import json
import os
import re
import statistics
import subprocess
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from update_limit import cpu_model  # noqa: E402  (the same host line as the other JSONs)


def median_ms(binary, bench, env, seconds):
    cmd = [binary, "--bench", f"{bench}$", "--warm-up-time", "1", "--measurement-time",
           str(seconds), "--noplot"]
    text = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
    m = re.search(r"time:\s+\[[\d.]+ \w+ ([\d.]+) (\w+) [\d.]+ \w+\]", text)
    if not m:
        raise SystemExit(f"no criterion time for {bench} in the output of {binary}:\n{text}")
    return float(m.group(1)) * {"ms": 1.0, "s": 1e3, "µs": 1e-3, "us": 1e-3}[m.group(2)]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sides", nargs="+", metavar="NAME=BINARY[:BENCH]")
    ap.add_argument("--json", required=True)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--measurement-time", type=int, default=4)
    ap.add_argument("--env", action="append", default=[], metavar="K=V",
                    help="an environment variable for every side (repeat)")
    ap.add_argument("--what", default="", help="what the comparison is, for the JSON")
    args = ap.parse_args()
    method = os.environ.get("HEXGAIT_BENCH_METHODS", "hybrid-masac")
    env = dict(os.environ, HEXGAIT_BENCH_METHODS=method)
    env.setdefault("MALLOC_MMAP_THRESHOLD_", "33554432")
    env.setdefault("MALLOC_TRIM_THRESHOLD_", "268435456")
    for kv in args.env:
        k, v = kv.split("=", 1)
        env[k] = v
    sides = []
    for s in args.sides:
        name, rest = s.split("=", 1)
        binary, _, bench = rest.partition(":")
        sides.append((name, binary, f"{method}/{bench or 'update_batch_1024'}"))
    runs = {name: [] for name, _, _ in sides}
    for r in range(args.rounds):
        for name, binary, bench in sides:
            ms = median_ms(binary, bench, env, args.measurement_time)
            runs[name].append(round(ms, 3))
            print(f"round {r + 1} {name}: {ms:.2f} ms", flush=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    out = {
        "what": args.what or "interleaved A/B of the learner's update benches",
        "commit": commit,
        "command": " ".join([".venv/bin/python"] + sys.argv),
        "host": f"{cpu_model()}, {os.cpu_count()} cores",
        "env": {k: env[k] for k in sorted(env) if k.startswith(("HEXGAIT_", "MALLOC_", "OMP_", "GOMP_"))},
        "sides": {
            name: {
                "binary": binary,
                "bench": bench,
                "round_medians_ms": runs[name],
                "median_ms": round(statistics.median(runs[name]), 3),
            }
            for name, binary, bench in sides
        },
    }
    first = sides[0][0]
    for name, _, _ in sides[1:]:
        out["sides"][name]["speedup_over_" + first] = round(
            out["sides"][first]["median_ms"] / out["sides"][name]["median_ms"], 3)
    with open(args.json, "w") as fh:
        json.dump(out, fh, indent=1)
        fh.write("\n")
    print(json.dumps({k: v["median_ms"] for k, v in out["sides"].items()}))


if __name__ == "__main__":
    main()
