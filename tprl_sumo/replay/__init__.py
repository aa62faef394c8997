"""Replays of recorded runs: export a self-contained bundle, play it in sumo-gui, render a video.

`export_bundle` (export.py) writes the bundle; `bundle_play.py` is the standalone player copied into it as
BUNDLE/play.py (traci + sumo-gui only); `play_bundle` and `screenshot` (gui.py) run that player from
tprl-sumo with the CLI's errors; `render_video` (video.py) draws a top-down matplotlib video without a display.
The CLI is `tprl replay export|play|video` (`tprl_sumo.cli.replay`). See docs/replay.md.
"""

from tprl_sumo.lazy import lazy_exports

__all__ = ["export_bundle", "locate", "play_bundle", "screenshot", "render_video", "Bundle", "Replayer"]

__getattr__ = lazy_exports(__name__, {
    "export_bundle": "export", "locate": "export",
    "play_bundle": "gui:play", "screenshot": "gui",
    "render_video": "video",
    "Bundle": "bundle_play", "Replayer": "bundle_play",
})
