#!/usr/bin/env python3
"""Issue 34, target 4: the training ASR(200) curve against minutes of runs of the main command.

Usage: scripts/time_to_quality.py OUT [OUT ...] > docs/results/benchmarks/time-to-quality-NAME.json

Each OUT is an output folder of `./scripts/run.sh --out OUT` (its metrics.json names the run
folder, whose curve.json has one row per training episode). For each run it prints the training
ASR(200) (the share of successes among the last 200 episodes) at whole minutes, its peak, the
first minute it passes 90% and 96% (null when it never does), the updates and episodes, and the
held-out ASR (mean over the held-out fields). Reads only; stdlib only.
"""

import json
import sys
from pathlib import Path

WINDOW = 200


def one(out: Path) -> dict:
    metrics = json.loads((out / "metrics.json").read_text())
    run = Path(metrics["run"])
    curve = json.loads((run / "curve.json").read_text())
    asr = []  # (minute, ASR(200)) after each episode, once 200 have ended
    wins = []
    for row in curve:
        wins.append(1 if row["success"] else 0)
        if len(wins) >= WINDOW:
            asr.append((row["secs"] / 60.0, sum(wins[-WINDOW:]) / WINDOW))

    def at(minute: float):
        before = [a for (m, a) in asr if m <= minute]
        return round(before[-1], 3) if before else None

    def passes(level: float):
        for m, a in asr:
            if a >= level:
                return round(m, 2)
        return None

    peak = max(asr, key=lambda x: x[1]) if asr else (None, None)
    held = metrics.get("held_out") or []
    held_asr = held[0]["learned"]["asr"]["mean"] if held and "learned" in held[0] else None
    if held_asr is None and held:
        fields = held[0].get("fields", [])
        vals = [f["learned"]["asr"] for f in fields if f.get("learned")]
        held_asr = sum(vals) / len(vals) if vals else None
    last = curve[-1] if curve else {}
    return {
        "out": str(out),
        "run": str(run),
        "episodes": len(curve),
        "updates": last.get("updates"),
        "training_minutes": round(last.get("secs", 0.0) / 60.0, 2),
        "training_asr200_at_minutes": {str(m): at(m) for m in (5, 10, 15, 20, 25, 30)},
        "training_asr200_peak": {
            "asr": round(peak[1], 3) if peak[1] is not None else None,
            "minute": round(peak[0], 2) if peak[0] is not None else None,
        },
        "minute_training_asr200_passes_90": passes(0.90),
        "minute_training_asr200_passes_96": passes(0.96),
        "held_out_asr_mean": round(held_asr, 4) if held_asr is not None else None,
    }


def main() -> None:
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    runs = [one(Path(a)) for a in sys.argv[1:]]
    json.dump({"window": WINDOW, "runs": runs}, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
