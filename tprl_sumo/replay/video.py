"""`tprl replay video`: a top-down video of a replay bundle, drawn with matplotlib (Agg: no display needed).

Frames: one every k recorded simulation steps, k = max(1, round(speed / (fps * step_length))), so the video
plays at `speed` x real time (1 = real time) at `fps` frames per second; since k is an integer, the exact
playback speed is k * step_length * fps (returned and printed). A recording of N steps gives
ceil(N / k) frames. The road (lanes and junctions from the net via sumolib, dashed lane lines) and the legend
are drawn once; per frame only the vehicles (oriented boxes, egos in their status colour, see COLORS), the
accepted plan (rear-axle path) when recorded, and the status text (time, each ego's command, rule status,
emergency brake, the latest event) are redrawn on a copy of that background (blitting).

Output by suffix: `.mp4` (H.264 through ffmpeg: imageio-ffmpeg's binary, else `ffmpeg` on PATH; width and
height must be even) or `.gif` (Pillow; frames are kept in memory until written, so GIFs are for short clips:
defaults 640x360 at 10 fps). The file is written under a temporary name and renamed when complete.
"""

from __future__ import annotations

import bisect
import math
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from PIL import Image, ImageDraw
from tqdm import tqdm

from tprl_sumo.errors import UserError
from tprl_sumo.geometry import box_corners
from tprl_sumo.replay import bundle_play as bp
from tprl_sumo.replay.gui import BundleUserError

__all__ = ["render_video", "frame_plan", "FORMATS", "find_ffmpeg"]

#: suffix -> (default fps, default (width, height) [px])
FORMATS: dict[str, tuple[float, tuple[int, int]]] = {".mp4": (25.0, (1280, 720)), ".gif": (10.0, (640, 360))}
#: a GIF keeps every frame (one byte per pixel) in memory until it is written
GIF_MEMORY_LIMIT = 1_500_000_000
ROAD = "#5a5a5a"
BACKGROUND = "#f4f4f0"
EVENT_SHOW_S = 3.0  # the latest event stays on screen this long [s]


def _rgb(c: tuple[int, int, int]) -> tuple[float, float, float]:
    return (c[0] / 255.0, c[1] / 255.0, c[2] / 255.0)


def frame_plan(n_steps: int, step_length: float, fps: float, speed: float) -> tuple[int, int, float]:
    """(k = simulation steps per frame, number of frames, exact playback speed) for N recorded steps."""
    if not fps > 0:
        raise UserError(f"--fps must be > 0 (got {fps})")
    if not speed > 0:
        raise UserError(f"--speed must be > 0 (got {speed})")
    k = max(1, round(speed / (fps * step_length)))
    return k, (n_steps - 1) // k + 1 if n_steps > 0 else 0, k * step_length * fps


def find_ffmpeg() -> str | None:
    """An ffmpeg executable: imageio-ffmpeg's bundled binary, else one on PATH (None if neither)."""
    try:
        import imageio_ffmpeg

        return imageio_ffmpeg.get_ffmpeg_exe()
    except Exception:  # not installed, or its binary is missing
        return shutil.which("ffmpeg")


# ---------------------------------------------------------------------------------------------- writers
class _Writer(Protocol):
    def add(self, img: Any) -> None: ...

    def finish(self) -> None: ...

    def abort(self) -> None: ...


class _FfmpegWriter:
    """Streams RGBA frames to ffmpeg (H.264, yuv420p) writing `path`."""

    def __init__(self, exe: str, path: Path, size: tuple[int, int], fps: float) -> None:
        self.path = path
        self._log = tempfile.TemporaryFile()
        cmd = [exe, "-y", "-loglevel", "error", "-f", "rawvideo", "-vcodec", "rawvideo", "-pix_fmt", "rgba",
               "-s", f"{size[0]}x{size[1]}", "-r", f"{fps:g}", "-i", "-", "-an", "-vcodec", "libx264",
               "-pix_fmt", "yuv420p", "-preset", "veryfast", "-crf", "20", "-movflags", "+faststart", str(path)]
        self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=self._log)

    def _error(self) -> str:
        self._log.seek(0)
        return self._log.read().decode("utf-8", "replace").strip()[-800:]

    def add(self, img: Any) -> None:
        try:
            assert self._proc.stdin is not None
            self._proc.stdin.write(img.tobytes())
        except BrokenPipeError:
            self._proc.wait()
            raise UserError(f"ffmpeg failed writing {self.path}: {self._error()}") from None

    def finish(self) -> None:
        assert self._proc.stdin is not None
        self._proc.stdin.close()
        if self._proc.wait() != 0:
            raise UserError(f"ffmpeg failed writing {self.path} (exit {self._proc.returncode}): {self._error()}")
        self._log.close()

    def abort(self) -> None:
        if self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait()
        self._log.close()


class _GifWriter:
    """Collects palette frames and writes an animated GIF (frame duration rounded to GIF's 10 ms)."""

    def __init__(self, path: Path, fps: float) -> None:
        self.path = path
        self.duration_ms = max(10, int(round(100.0 / fps)) * 10)
        self.frames: list[Any] = []

    def add(self, img: Any) -> None:
        from PIL import Image

        self.frames.append(img.convert("RGB").quantize(colors=128, method=Image.Quantize.FASTOCTREE))

    def finish(self) -> None:
        if not self.frames:
            raise UserError("no frames to write")
        self.frames[0].save(self.path, format="GIF", save_all=True, append_images=self.frames[1:],
                            duration=self.duration_ms, loop=0)
        self.frames.clear()

    def abort(self) -> None:
        self.frames.clear()


# ---------------------------------------------------------------------------------------------- drawing
def _road_patch(net_file: Path):
    """One PathPatch of every lane (buffered centre line) and junction of the net, and the lane lines."""
    import sumolib
    from matplotlib.patches import PathPatch
    from matplotlib.path import Path as MPath
    from shapely.geometry import LineString, Polygon
    from shapely.ops import unary_union

    net = sumolib.net.readNet(str(net_file), withInternal=True)
    parts = []
    lines: list[np.ndarray] = []
    for edge in net.getEdges(withInternal=True):
        internal = edge.getFunction() == "internal"
        lanes = edge.getLanes()
        for lane in lanes:
            shape = lane.getShape()
            if len(shape) < 2 or LineString(shape).length < 1e-6:
                continue
            parts.append(LineString(shape).buffer(0.5 * lane.getWidth(), cap_style="flat", join_style="round"))
        if internal:
            continue
        for lane in lanes[:-1]:  # the line between lane i and i + 1 (left of lane i)
            off = LineString(lane.getShape()).offset_curve(0.5 * lane.getWidth())
            if not off.is_empty:
                lines.append(np.asarray(off.coords))
    for j in net.getNodes():
        shp = j.getShape()
        if len(shp) >= 3:
            poly = Polygon(shp)
            if poly.is_valid and poly.area > 0:
                parts.append(poly)
    road = unary_union(parts)
    verts: list[tuple[float, float]] = []
    codes: list[int] = []
    for poly in getattr(road, "geoms", [road]):
        if poly.is_empty or poly.geom_type != "Polygon":
            continue
        for ring in (poly.exterior, *poly.interiors):
            xy = list(ring.coords)
            verts += xy
            codes += [MPath.MOVETO] + [MPath.LINETO] * (len(xy) - 2) + [MPath.CLOSEPOLY]
    patch = PathPatch(MPath(verts, codes), facecolor=ROAD, edgecolor="none", zorder=1) if verts else None
    return patch, lines


class _Scene:
    """The figure: static background (road, legend) cached once; vehicles, plans and texts redrawn per frame."""

    def __init__(self, bundle: bp.Bundle, size: tuple[int, int], dpi: float, speed: float) -> None:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from matplotlib.lines import Line2D
        from matplotlib.patches import Patch, Polygon

        self.b = bundle
        w, h = size
        self.fig = Figure(figsize=(w / dpi, h / dpi), dpi=dpi, facecolor=BACKGROUND)
        self.canvas = FigureCanvasAgg(self.fig)
        ax = self.ax = self.fig.add_axes((0, 0, 1, 1))
        ax.set_facecolor(BACKGROUND)
        ax.set_axis_off()
        # layout [px]: a top band for the texts (title, clock, one line per ego, latest event), a bottom band
        # for the legend, the map (the bundle's boundary, equal aspect) as large as fits in between
        font_px = max(9, round(h / 48))
        self.line_px = round(1.45 * font_px)
        top_px = (3 + len(bundle.egos)) * self.line_px + 6
        bottom_px = round(2.2 * font_px)
        xmin, ymin, xmax, ymax = bundle.boundary
        pad = max(0.5, 0.03 * max(xmax - xmin, ymax - ymin))  # [m] the boundary runs along lane centres
        bw, bh = xmax - xmin + 2 * pad, ymax - ymin + 2 * pad
        scale = min(0.96 * w / bw, max(h - top_px - bottom_px, 0.3 * h) / bh)  # [px/m]
        cx, cy = 0.5 * (xmin + xmax), 0.5 * (ymin + ymax)
        row_c = top_px + 0.5 * (h - top_px - bottom_px)  # pixel row (from the top) of the map centre
        y_top = cy + row_c / scale
        ax.set_xlim(cx - 0.5 * w / scale, cx + 0.5 * w / scale)
        ax.set_ylim(y_top - h / scale, y_top)
        self.px_per_m = scale
        pt_per_m = scale * 72.0 / dpi
        road, lines = _road_patch(bundle.net_file)
        if road is not None:
            ax.add_patch(road)
        for xy in lines:
            ax.plot(xy[:, 0], xy[:, 1], color="white", lw=max(0.5, 0.025 * pt_per_m), zorder=2,
                    dashes=(0.15 * pt_per_m / max(0.025 * pt_per_m, 0.5),) * 2, solid_capstyle="butt")
        title = bundle.manifest.get("scenario") or "replay"
        pt = font_px * 72.0 / dpi  # [pt] of one text line
        self.fig.text(0.01, 1.0 - 4.0 / h, f"{title}  (seed {bundle.manifest.get('seed')})", ha="left", va="top",
                      fontsize=1.1 * pt, weight="bold", color="0.15")
        handles = [Patch(color=_rgb(bp.COLORS[k]), label=lab) for k, lab in (
            ("stay", "ego: stay"), ("left", "ego: changing left"), ("right", "ego: changing right"),
            ("warning", "rule violated / emergency brake"), ("target", "traffic"))]
        if bundle.plans:
            handles.append(Line2D([], [], color=_rgb(bp.COLORS["plan"]), ls="--", label="plan (rear axle)"))
        self.fig.legend(handles=handles, loc="lower center", fontsize=0.85 * pt, frameon=False, ncol=len(handles),
                        bbox_to_anchor=(0.5, 0.0), handlelength=1.2, columnspacing=1.2, borderaxespad=0.2)
        # dynamic artists (animated: left out of the background)
        self.boxes: dict[str, Any] = {}
        self.noses: dict[str, Any] = {}
        for vid in bundle.vehicles:
            self.boxes[vid] = ax.add_patch(Polygon(np.zeros((4, 2)), closed=True, lw=0.8, ec="0.1", zorder=5,
                                                   animated=True, visible=False))
            (self.noses[vid],) = ax.plot([], [], color="0.1", lw=1.2, zorder=6, animated=True, visible=False)
        self.plans = {ego: ax.plot([], [], ls="--", lw=1.4, color=_rgb(bp.COLORS["plan"]), zorder=4,
                                   animated=True, visible=False)[0] for ego in bundle.egos}
        # per-frame texts are drawn with PIL after matplotlib (matplotlib's text layout costs ~13 ms per string)
        from matplotlib import font_manager
        from PIL import ImageFont

        font_path = font_manager.findfont(font_manager.FontProperties(family="DejaVu Sans Mono"))
        bold = font_path.replace("Mono.ttf", "Mono-Bold.ttf")
        self.font = ImageFont.truetype(font_path, font_px)
        self.font_bold = ImageFont.truetype(bold, font_px) if Path(bold).exists() else self.font
        self.font_small = ImageFont.truetype(font_path, max(8, round(0.9 * font_px)))
        self.text_x, self.text_y = round(0.01 * w), 4 + self.line_px
        self.speed = speed
        self.canvas.draw()
        self.background = self.canvas.copy_from_bbox(self.fig.bbox)
        self.rules = list(bundle.manifest.get("rules") or [])
        self._events = sorted(bundle.events, key=lambda e: float(e["time"]))
        self._event_times = [float(e["time"]) for e in self._events]

    def render(self, i: int) -> Any:
        """The frame of recorded step index i as a PIL RGBA image (w x h)."""
        b = self.b
        step, t = b.steps[i], b.times[i]
        frame = b.frames[i]
        self.canvas.restore_region(self.background)
        ax = self.ax
        for ego, line in self.plans.items():
            plan = b.plan_at(ego, t) if ego in frame else None
            if plan is not None:
                line.set_data(plan.x, plan.y)
                line.set_visible(True)
                ax.draw_artist(line)
        for vid, pose in frame.items():
            spec = b.vehicles[vid]
            length, width = float(spec["length"]), float(spec["width"])
            box = self.boxes[vid]
            box.set_xy(box_corners(pose.x, pose.y, pose.psi, length, width))
            box.set_facecolor(_rgb(b.color(vid, step)))
            box.set_visible(True)
            ax.draw_artist(box)
            c, s = math.cos(pose.psi), math.sin(pose.psi)
            fx, fy = pose.x + 0.3 * length * c, pose.y + 0.3 * length * s  # a windscreen line shows the heading
            nose = self.noses[vid]
            hw = 0.35 * width
            nose.set_data([fx - hw * s, fx + hw * s], [fy + hw * c, fy - hw * c])
            nose.set_visible(True)
            ax.draw_artist(nose)
        w, h = self.canvas.get_width_height()
        img = Image.frombytes("RGBA", (w, h), bytes(self.canvas.buffer_rgba()))
        draw = ImageDraw.Draw(img)
        if len(frame) > 1:  # vehicle ids beside the boxes (several egos share a colour)
            for vid, pose in frame.items():
                px, py = self.ax.transData.transform((pose.x, pose.y))
                off = 0.45 * float(b.vehicles[vid]["length"]) * self.px_per_m
                draw.text((px + off, h - py - off - self.line_px), vid, font=self.font_small,
                          fill=(40, 40, 40, 255))
        x, y = self.text_x, self.text_y
        draw.text((x, y), f"t = {t:8.2f} s   step {step}   x{self.speed:g} real time", font=self.font,
                  fill=(25, 25, 25, 255))
        for ego in self.b.egos:
            y += self.line_px
            st = b.status_at(ego, step)
            if ego not in frame:
                draw.text((x, y), f"{ego}: not on the road", font=self.font, fill=(100, 100, 100, 255))
                continue
            rules = "  ".join(f"{r} {'VIOLATED' if r in st.violated else 'ok'}" for r in self.rules)
            brake = "  EMERGENCY BRAKE" if st.emergency_brake else ""
            draw.text((x, y), f"{ego}: {st.command.upper():<5}  {rules}{brake}", font=self.font_bold,
                      fill=(*st.color, 255))
        k = bisect.bisect_right(self._event_times, t + 1e-9) - 1
        if k >= 0 and t - self._event_times[k] <= EVENT_SHOW_S:
            y += self.line_px
            draw.text((x, y), bp.describe_event(self._events[k]).strip(), font=self.font_small,
                      fill=(60, 60, 60, 255))
        return img


# ------------------------------------------------------------------------------------------------- main
def _parse_size(size: tuple[int, int] | str | None, default: tuple[int, int]) -> tuple[int, int]:
    if size is None:
        return default
    if isinstance(size, str):
        try:
            w, h = (int(v) for v in size.lower().replace(",", "x").split("x"))
        except ValueError:
            raise UserError(f"--size must be WIDTHxHEIGHT in pixels (got {size!r})") from None
    else:
        w, h = size
    if w < 64 or h < 64 or w > 7680 or h > 4320:
        raise UserError(f"--size must be between 64x64 and 7680x4320 px (got {w}x{h})")
    return int(w), int(h)


def render_video(
    bundle: str | Path,
    out: str | Path,
    *,
    fps: float | None = None,
    speed: float = 1.0,
    size: tuple[int, int] | str | None = None,
    begin: float | None = None,
    end: float | None = None,
    dpi: float = 100.0,
    progress: bool = True,
) -> dict[str, Any]:
    """Render BUNDLE to OUT (.mp4 or .gif); returns frames, size, fps, steps per frame, timings.

    `fps` [1/s] and `size` (W, H) [px] default per format (FORMATS); `speed` x real time; `begin`/`end` [s]
    restrict the time window.
    """
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in FORMATS:
        raise UserError(f"--out {out}: unknown video format {out.suffix!r}; use one of {', '.join(FORMATS)}")
    fps_default, size_default = FORMATS[suffix]
    fps = fps_default if fps is None else float(fps)
    w, h = _parse_size(size, size_default)
    if suffix == ".mp4" and (w % 2 or h % 2):
        raise UserError(f"--size {w}x{h}: H.264 needs an even width and height")
    try:
        b = bp.Bundle.load(bundle)
        i0 = b.index_at(begin) if begin is not None else 0
        i1 = b.index_at(end) if end is not None else len(b.steps) - 1
    except bp.BundleError as exc:
        raise BundleUserError(str(exc)) from None
    if i1 < i0:
        raise UserError(f"--end {end} is before --begin {begin}")
    k, n_frames, eff_speed = frame_plan(i1 - i0 + 1, b.step_length, fps, speed)
    if suffix == ".gif" and n_frames * w * h > GIF_MEMORY_LIMIT:
        raise UserError(f"a GIF of {n_frames} frames of {w}x{h} px needs ~{n_frames * w * h / 1e9:.1f} GB of "
                        "memory; write an .mp4, or use --begin/--end, a lower --fps or a smaller --size")
    exe = None
    if suffix == ".mp4":
        exe = find_ffmpeg()
        if exe is None:
            raise UserError("writing .mp4 needs ffmpeg: `pip install imageio-ffmpeg` (or apt-get install ffmpeg), "
                            "or write a .gif")
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{out.stem}.", suffix=f".partial{suffix}", dir=out.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    t0 = time.perf_counter()
    writer: _Writer = _FfmpegWriter(exe, tmp, (w, h), fps) if exe else _GifWriter(tmp, fps)
    try:
        scene = _Scene(b, (w, h), dpi, eff_speed)
        t_setup = time.perf_counter() - t0
        t1 = time.perf_counter()
        indices = range(i0, i1 + 1, k)
        for i in tqdm(indices, total=n_frames, unit="frame", disable=not progress, leave=False,
                      desc=f"video {out.name}"):
            img = scene.render(i)
            if img.size != (w, h):
                raise RuntimeError(f"frame size {img.size[0]}x{img.size[1]} != requested {w}x{h}")
            writer.add(img)
        writer.finish()
        t_frames = time.perf_counter() - t1
        umask = os.umask(0)
        os.umask(umask)
        tmp.chmod(0o666 & ~umask)  # mkstemp makes it private
        os.replace(tmp, out)
    except BaseException:
        writer.abort()
        tmp.unlink(missing_ok=True)
        raise
    return {
        "video": str(out),
        "frames": n_frames,
        "size": [w, h],
        "fps": fps,
        "steps_per_frame": k,
        "playback_speed": round(eff_speed, 6),
        "video_s": round(n_frames / fps, 3),
        "time_s": [b.times[i0], b.times[i1]],
        "setup_s": round(t_setup, 3),
        "render_s": round(t_frames, 3),
        "frames_per_s": round(n_frames / t_frames, 1) if t_frames > 0 else None,
        "bytes": out.stat().st_size,
    }
