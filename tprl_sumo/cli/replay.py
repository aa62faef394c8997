"""`tprl replay export|play|video`: `register(subparsers)` adds the commands to the `tprl` parser.

Handlers raise `UserError` for bad input (the CLI prints it and exits with status 2).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tprl_sumo.cli.argtypes import int_at_least, positive_float
from tprl_sumo.replay import bundle_play as bp

__all__ = ["register"]


def cmd_export(args: argparse.Namespace) -> int:
    from tprl_sumo.replay.export import export_bundle

    res = export_bundle(args.run_dir, args.out, episode=args.episode, net=args.net, force=args.force)
    if args.json:
        print(json.dumps(res))
    else:
        print(f"bundle {res['bundle']}: {res['scenario']}, {res['steps']} steps "
              f"(t = {res['time_s'][0]:g} .. {res['time_s'][1]:g} s), {len(res['vehicles'])} vehicles, "
              f"{res['events']} timeline events (from {res['timeline_from'] or 'no trace/events'}), "
              f"{res['bytes'] / 1e6:.1f} MB in {res['seconds']:.2f} s")
        print(f"  source: {res['source']}")
        print(f"  play:   tprl replay play {res['bundle']}   (or: python {Path(res['bundle']) / 'play.py'})")
    return 0


def cmd_play(args: argparse.Namespace) -> int:
    from tprl_sumo.replay.gui import play

    print(play(args.bundle, screenshot=args.screenshot, at=args.at, begin=args.begin, end=args.end,
               speed=args.speed, window_size=args.window_size, track=args.track, keep_open=args.keep_open,
               quiet=args.quiet))
    return 0


def cmd_video(args: argparse.Namespace) -> int:
    from tprl_sumo.replay.video import render_video

    res = render_video(args.bundle, args.out, fps=args.fps, speed=args.speed, size=args.size, begin=args.begin,
                       end=args.end, progress=not (args.no_progress or args.json))
    if args.json:
        print(json.dumps(res))
    else:
        print(f"video {res['video']}: {res['frames']} frames {res['size'][0]}x{res['size'][1]} at {res['fps']:g} "
              f"fps ({res['video_s']:g} s, one frame every {res['steps_per_frame']} steps = "
              f"x{res['playback_speed']:g} real time), rendered at {res['frames_per_s']} frames/s")
    return 0


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add `replay` with its actions export, play, video to a `tprl` subparsers object."""
    rp = subparsers.add_parser("replay", help="export recorded runs as sumo-gui replays; play them; render videos")
    sub = rp.add_subparsers(dest="replay_command", metavar="ACTION")
    sub.required = True

    e = sub.add_parser("export", help="write a self-contained replay bundle of a recorded run",
                       description="RUN_DIR: a recording (steps.csv + meta.json), an evaluation dir (recording/ "
                                   "inside) or a training run (episodes/epoch_<K>/). trace.csv, events.json, "
                                   "plans.json and metrics.json are taken from beside the recording or one "
                                   "level above it.")
    e.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    e.add_argument("--out", type=Path, required=True, metavar="BUNDLE", help="bundle directory to create")
    e.add_argument("--episode", type=int_at_least(0), default=None, metavar="K",
                   help="training runs: the episode recorded at epoch K (default: the latest)")
    e.add_argument("--net", type=Path, default=None, help="net file, if the one named in meta.json moved")
    e.add_argument("--force", action="store_true", help="replace an existing BUNDLE")
    e.add_argument("--json", action="store_true", help="print one JSON object")
    e.set_defaults(func=cmd_export)

    p = sub.add_parser("play", help="replay a bundle in sumo-gui (or write a screenshot at a time)",
                       description="Needs an X display; without one run it as `xvfb-run -a tprl replay play ...`.")
    p.add_argument("bundle", type=Path, metavar="BUNDLE")
    bp.add_play_arguments(p)
    p.set_defaults(func=cmd_play)

    v = sub.add_parser("video", help="render a bundle as a top-down video (.mp4 or .gif), no display needed")
    v.add_argument("bundle", type=Path, metavar="BUNDLE")
    v.add_argument("--out", type=Path, required=True, metavar="FILE", help="FILE.mp4 or FILE.gif")
    v.add_argument("--fps", type=positive_float, default=None, help="frames per second (default: mp4 25, gif 10)")
    v.add_argument("--speed", type=positive_float, default=1.0,
                   help="playback speed, x real time (default 1): one frame every "
                        "round(speed / (fps * step_length)) simulation steps")
    v.add_argument("--size", default=None, metavar="WxH", help="frame size [px] (default: mp4 1280x720, gif 640x360)")
    v.add_argument("--begin", type=float, default=None, metavar="T", help="start at T [s]")
    v.add_argument("--end", type=float, default=None, metavar="T", help="stop at T [s]")
    v.add_argument("--no-progress", action="store_true")
    v.add_argument("--json", action="store_true", help="print one JSON object")
    v.set_defaults(func=cmd_video)
    return rp
