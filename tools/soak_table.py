"""One markdown row per soak directory for docs/reliability.md, from its soak.json (`tprl soak ... --out DIR`).

    python tools/soak_table.py runs/soak1k_oval runs/soak1k_highway runs/soak1k_cross

Columns as in the "1,000 episodes a map" table; the snapshot of a soak still running counts what it has done.
"""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path

HEADER = ("| scenario | episodes run | laps | sim steps | collisions (ours) | fcd_collisions | offroad_steps | "
          "teleports | sumo_collisions (unconfirmed) | emergency_brakes | sumo_offnet_steps | unsafe episodes | "
          "incomplete episodes | rule compliance, min over episodes | median wall time per episode [s] |")


def row(soak_dir: Path) -> str:
    """The table row of one soak directory."""
    path = soak_dir / "soak.json"
    try:
        soak = json.loads(path.read_text())
        cfg, tot, done = soak["config"], soak["totals"], soak["episodes_done"]
    except (OSError, ValueError, KeyError) as exc:
        raise SystemExit(f"{path}: not a soak result ({exc})") from None
    name = Path(cfg["scenario"]).stem
    unsafe = ", ".join(str(e["episode"]) for e in soak["unsafe_episodes"])
    incomplete = ", ".join(str(e["episode"]) for e in soak["incomplete_episodes"])
    compliance = ", ".join(f"{k} {v:.3f}" for k, v in sorted(tot.get("rule_compliance_min", {}).items()))
    wall = statistics.median(e["wall_time_s"] for e in soak["episodes"]) if soak["episodes"] else float("nan")
    cells = [f"`{name}`", f"{done:,} of {cfg['episodes']:,}", f"{tot['laps_completed']:,}", f"{tot['sim_steps']:,}",
             tot["collisions"], tot["fcd_collisions"], tot["offroad_steps"], tot["teleports"],
             f"{tot['sumo_collisions']} ({tot['sumo_unconfirmed_collisions']})", f"{tot['emergency_brakes']:,}",
             tot["sumo_offnet_steps"], f"**{soak['episodes_unsafe']}**" + (f" ({unsafe})" if unsafe else ""),
             f"{soak['episodes_incomplete']}" + (f" ({incomplete})" if incomplete else ""), compliance,
             f"{wall:.1f}"]
    return "| " + " | ".join(str(c) for c in cells) + " |"


def main(argv: list[str]) -> int:
    if not argv:
        raise SystemExit(__doc__)
    print(HEADER)
    print("|" + "---|" * HEADER.count(" | ") + "---|")
    for d in argv:
        print(row(Path(d)))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
