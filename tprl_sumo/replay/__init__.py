"""Replays of recorded runs: export a self-contained bundle, play it in sumo-gui, render a video.

`export_bundle` (export.py) writes the bundle; `bundle_play.py` is the standalone player copied into it
(traci + sumo-gui only); `play_bundle` and `screenshot` (play.py) run it from tprl-sumo; `render_video`
(video.py) draws a top-down matplotlib video without a display. (`play` is not re-exported: it is also the name
of the submodule.) The CLI is `tprl replay export|play|video` (cli.py). See docs/replay.md.
"""

from __future__ import annotations

from typing import Any

__all__ = ["export_bundle", "locate", "play_bundle", "screenshot", "render_video", "Bundle", "Replayer"]


def __getattr__(name: str) -> Any:
    # lazy: matplotlib (video) and the bundle readers load only when used
    if name in ("export_bundle", "locate"):
        from tprl_sumo.replay import export

        return getattr(export, name)
    if name in ("play_bundle", "screenshot"):
        from tprl_sumo.replay import play as _play

        return _play.play if name == "play_bundle" else _play.screenshot
    if name == "render_video":
        from tprl_sumo.replay.video import render_video

        return render_video
    if name in ("Bundle", "Replayer"):
        from tprl_sumo.replay import bundle_play

        return getattr(bundle_play, name)
    raise AttributeError(f"module 'tprl_sumo.replay' has no attribute {name!r}")
