"""A robustness suite's JSON (`rolle eval --suite --json FILE`) summed up per condition, as a
Markdown table: the lowest autonomy over the tracks, the interventions, the mean cross-track
error and the model's best laps over the expert's (median over the tracks that have both).

    python models/suite_table.py models/pilotnet.suite-unseen.json
"""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path


def table(suite: dict) -> list[str]:
    rows = [
        "| condition | lowest autonomy % | interventions | mean abs CTE (m) | best lap / expert's |",
        "|---|---|---|---|---|",
    ]
    for condition in suite["conditions"]:
        cells = [c for c in suite["cells"] if c["condition"] == condition]
        ratios = [
            c["best_lap_s"] / c["expert_best_lap_s"]
            for c in cells
            if c.get("best_lap_s") and c.get("expert_best_lap_s")
        ]
        ratio = f"{statistics.median(ratios):.2f}" if ratios else "-"
        rows.append(
            f"| {condition} | {min(c['autonomy'] for c in cells):.1f} "
            f"| {sum(c['interventions'] for c in cells)} "
            f"| {statistics.fmean(c['mean_abs_cte_m'] for c in cells):.3f} | {ratio} |"
        )
    held = sum(c["autonomy"] >= 98.0 for c in suite["cells"])
    rows += ["", f"{held} of {len(suite['cells'])} cells at 98% or more."]
    return rows


def main(argv=None) -> int:
    args = argv if argv is not None else sys.argv[1:]
    if len(args) != 1:
        print("usage: python models/suite_table.py SUITE.json", file=sys.stderr)
        return 2
    try:
        suite = json.loads(Path(args[0]).read_text(encoding="utf-8"))
        rows = table(suite)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        print(f"suite_table: {args[0]}: not a suite's JSON ({exc})", file=sys.stderr)
        return 2
    print("\n".join(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
