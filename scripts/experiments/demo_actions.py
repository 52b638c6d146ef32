#!/usr/bin/env python3
"""How near the edges of the action box a `hexgait demos` folder's actions are (issue 42: the
first check of why training from demonstrations lost its A/B). Reads DIR/demos.ot (libtorch's
format) with the torch of .venv/ (scripts/libtorch.sh installs it); writes JSON with the commit and
the command. Usage: .venv/bin/python scripts/experiments/demo_actions.py DIR > out.json"""

import json
import subprocess
import sys
import warnings

warnings.filterwarnings("ignore")
import torch  # noqa: E402


def main() -> None:
    folder = sys.argv[1]
    m = torch.jit.load(f"{folder}/demos.ot")
    p = dict(m.named_parameters())
    a = p["action"].abs()
    n, width = a.shape
    per_leg = width // 6
    share = lambda t: round(float(t.float().mean()), 4)  # noqa: E731
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    out = {
        "commit": commit or None,
        "command": " ".join(sys.argv),
        "demonstrations": n,
        "values_per_leg": per_leg,
        "share_of_action_values_with_abs_at_least": {
            str(x): share(a >= x) for x in (0.5, 0.9, 0.95, 0.99, 1.0)
        },
        "share_at_least_0.95_by_value_index": [share(a[:, k::per_leg] >= 0.95)
                                                for k in range(per_leg)],
        "mean_abs_by_value_index": [round(float(a[:, k::per_leg].mean()), 4)
                                    for k in range(per_leg)],
        # Option 1 is support (the phase value 1.0 of `game::Phase`), 0 swing.
        "share_of_legs_in_support": share(p["option"] == 1),
        "terminal_share": share(p["terminal"] > 0),
        "mean_reward": round(float(p["reward"].mean()), 4),
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
