#!/usr/bin/env python3
"""Training ASR(200) (the share of successes among the last 200 episodes) at each whole minute
of the run folders given, from their curve.json, with their updates and episodes, and the commit
and command that made this file. Usage: curve_minutes.py RUN [RUN ...] > curves.json.
Reads only; stdlib only."""

import json
import subprocess
import sys
from pathlib import Path

WINDOW = 200


def one(run: Path) -> dict:
    curve = json.loads((run / "curve.json").read_text())
    meta = json.loads((run / "checkpoint.json").read_text())
    wins, at = [], {}
    for row in curve:
        wins.append(1 if row["success"] else 0)
        if len(wins) >= WINDOW:
            at[int(row["secs"] // 60)] = sum(wins[-WINDOW:]) / WINDOW
    return {
        "run": str(run),
        "demos": meta["agent"]["train"].get("demos"),
        "demo_share": meta["agent"]["train"].get("demo_share"),
        "updates": meta["counters"]["updates"],
        "episodes": meta["counters"]["episodes"],
        "asr200_at_minute": {str(m): round(a, 4) for m, a in sorted(at.items())},
        "peak": round(max(at.values()), 4) if at else None,
    }


def main() -> None:
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    print(json.dumps({"commit": commit or None, "command": " ".join(sys.argv),
                      "runs": [one(Path(p)) for p in sys.argv[1:]]}, indent=1))


if __name__ == "__main__":
    main()
