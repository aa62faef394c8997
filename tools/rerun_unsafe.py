"""Re-drive the unsafe episodes of a soak with the current code: `python tools/rerun_unsafe.py SOAK_DIR [LAPS]`.

Each kept episode's drawn scenario (`SOAK_DIR/episodes/<k>/scenario.toml`) is evaluated again with the rule
policy (`tprl evaluate rule`, two at a time, into `SOAK_DIR/rerun/<k>/`); prints episode, collisions, off-road
steps and laps per episode, then how many still collide.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path


def rerun(soak: Path, episode: dict, laps: int) -> tuple[int, int, int, int]:
    out = soak / "rerun" / f"{episode['episode']:05d}"
    shutil.rmtree(out, ignore_errors=True)
    proc = subprocess.run([sys.executable, "-m", "tprl_sumo.cli", "evaluate", "rule", "--scenario",
                           str(soak / episode["dir"] / "scenario.toml"), "--laps", str(laps), "--out", str(out),
                           "--json"], capture_output=True, text=True, check=True)
    m = json.loads(proc.stdout.strip().splitlines()[-1])
    return episode["episode"], m["collisions"], m["off_road_steps"], m["laps_completed"]


def main() -> None:
    soak = Path(sys.argv[1]).resolve()
    laps = int(sys.argv[2]) if len(sys.argv) > 2 else 10
    episodes = json.loads((soak / "soak.json").read_text())["unsafe_episodes"]
    with ThreadPoolExecutor(2) as pool:
        results = list(pool.map(lambda e: rerun(soak, e, laps), episodes))
    for r in results:
        print(*r)
    print(f"episodes {len(results)}, still colliding {sum(1 for r in results if r[1])}")


if __name__ == "__main__":
    main()
