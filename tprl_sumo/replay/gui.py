"""`tprl replay play`: the bundle's own player (bundle_play.py, shipped as BUNDLE/play.py) run from tprl-sumo.

The player needs only traci and sumo-gui; this wrapper turns its errors into the CLI's: a missing display is a
`DisplayError` whose message suggests `xvfb-run -a tprl replay play BUNDLE ...`, a bad bundle a `UserError`
(exit status 2 either way), never a silent exit of the process.
"""

from __future__ import annotations

import shlex
from pathlib import Path

from tprl_sumo.errors import DisplayError, UserError
from tprl_sumo.replay import bundle_play as bp

__all__ = ["play", "screenshot", "BundleUserError"]


class BundleUserError(UserError):
    """A replay bundle is missing, corrupt, or could not be replayed (the message names the file)."""


def play(
    bundle: str | Path,
    *,
    screenshot: str | Path | None = None,
    at: float | None = None,
    begin: float | None = None,
    end: float | None = None,
    speed: float | None = None,
    window_size: tuple[int, int] = bp.DEFAULT_WINDOW,
    track: str | None = None,
    keep_open: bool = False,
    quiet: bool = False,
    command_hint: str | None = None,
) -> str:
    """Replay BUNDLE in sumo-gui (or write a screenshot at `at` [s]); returns a one-line summary.

    See `bundle_play.play` for the options. `command_hint` is the command the no-display message suggests to
    run under xvfb-run (default: the equivalent `tprl replay play ...`).
    """
    if command_hint is None:
        parts = ["tprl", "replay", "play", str(bundle)]
        if screenshot is not None:
            parts += ["--screenshot", str(screenshot)]
        if at is not None:
            parts += ["--at", f"{at:g}"]
        command_hint = shlex.join(parts)
    try:
        return bp.play(bundle, screenshot=screenshot, at=at, begin=begin, end=end, speed=speed,
                       window_size=window_size, track=track, keep_open=keep_open, quiet=quiet,
                       command_hint=command_hint)
    except bp.NoDisplayError as exc:
        raise DisplayError(str(exc)) from None
    except bp.BundleError as exc:
        raise BundleUserError(str(exc)) from None


def screenshot(bundle: str | Path, out: str | Path, at: float,
               window_size: tuple[int, int] = bp.DEFAULT_WINDOW) -> Path:
    """Write a sumo-gui screenshot of BUNDLE at simulated time `at` [s] (needs a DISPLAY, e.g. Xvfb)."""
    play(bundle, screenshot=out, at=at, window_size=window_size)
    return Path(out).resolve()
