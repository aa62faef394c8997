"""Replay bundles: export (contents, lookup, timeline, bad input), video frames, sumo-gui playback under Xvfb.

One short real recording (oval, rule policy, 16 s: the ego departs at 8 s and starts a lane change at 12 s) is
made per module; evaluation-style side files (trace.csv, events.json, plans.json) are written by hand in the
documented format, with known violation, brake and lane-change windows, to test the colouring and timeline.
"""

from __future__ import annotations

import ast
import csv
import json
import math
import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from tprl_sumo.cli import main as replay_main
from tprl_sumo.replay import bundle_play as bp
from tprl_sumo.replay.export import export_bundle

ROOT = Path(__file__).resolve().parent.parent
OVAL = ROOT / "scenarios" / "oval_train.toml"
DURATION = 16.0  # [s] of the test recording

# hand-written evaluation windows [steps] (the ego is present from step 401)
LEFT_ACCEPTED, LEFT_DONE = 500, 560  # accepted left change executing in [500, 560]
RIGHT_REFUSED = 550  # refused while executing
R1_WINDOW = (600, 650)  # R1 violated in [600, 650)
BRAKE_WINDOW = (700, 720)  # emergency brake active in [700, 720)


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real 16 s recording of the oval with the rule policy (tprl scenario run --record)."""
    from tprl_sumo.cli import main

    rec = tmp_path_factory.mktemp("rec") / "run"
    rc = main(["scenario", "run", str(OVAL), "--policy", "rule", "--record", str(rec), "--duration", str(DURATION),
               "--no-progress"])
    assert rc == 0
    return rec


def _write_eval(rec: Path, root: Path) -> Path:
    """EVAL_DIR/{recording/, trace.csv, events.json, plans.json, metrics.json} with known windows."""
    ev = root / "eval"
    shutil.copytree(rec, ev / "recording")
    ego = [r for r in _rows(rec / "steps.csv") if r["id"] == "ego"]
    with (ev / "trace.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["step", "time", "ego", "command", "accepted", "refusal", "executing", "emergency_brake", "lane",
                    "label_dense", "violated_R1", "violated_R2"])
        for r in ego:
            s = int(r["step"])
            cmd, acc, ref = "", "", ""
            if s == LEFT_ACCEPTED:
                cmd, acc = "1", "1"
            elif s == RIGHT_REFUSED:
                cmd, acc, ref = "2", "0", "trajectory executing"
            elif s % 100 == 0:
                cmd, acc = "0", "1"
            w.writerow([s, r["time"], "ego", cmd, acc, ref, int(LEFT_ACCEPTED <= s <= LEFT_DONE),
                        int(BRAKE_WINDOW[0] <= s < BRAKE_WINDOW[1]), r["lane"], 0,
                        int(R1_WINDOW[0] <= s < R1_WINDOW[1]), 0])
    t = {int(r["step"]): float(r["time"]) for r in ego}
    (ev / "events.json").write_text(json.dumps({
        "violations": [{"ego": "ego", "rule": "R1", "step": s, "time": t[s]} for s in range(*R1_WINDOW)],
        "commands": [
            {"time": t[LEFT_ACCEPTED], "ego": "ego", "kind": "command_accepted", "detail": "left"},
            {"time": t[RIGHT_REFUSED], "ego": "ego", "kind": "command_refused", "detail": "trajectory executing"},
            {"time": t[LEFT_DONE], "ego": "ego", "kind": "lane_change_completed", "detail": "lane 1"},
        ],
        "emergency_brakes": [{"time": t[BRAKE_WINDOW[0]], "ego": "ego", "reason": "front gap"}],
    }))
    seg = [r for r in ego if LEFT_ACCEPTED <= int(r["step"]) <= LEFT_ACCEPTED + 200]
    (ev / "plans.json").write_text(json.dumps([{
        "ego": "ego", "time": t[LEFT_ACCEPTED], "t": [float(r["time"]) for r in seg],
        "x": [float(r["x"]) for r in seg], "y": [float(r["y"]) for r in seg]}]))
    (ev / "metrics.json").write_text(json.dumps({"rule_compliance": {"R1": 0.9}}))
    return ev


@pytest.fixture(scope="module")
def eval_dir(recording: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _write_eval(recording, tmp_path_factory.mktemp("eval"))


@pytest.fixture(scope="module")
def bundle(recording: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("b") / "bundle"
    export_bundle(recording, out)
    return out


@pytest.fixture(scope="module")
def eval_bundle(eval_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("eb") / "bundle"
    export_bundle(eval_dir, out)
    return out


def _run(argv: list[str], capsys: pytest.CaptureFixture) -> tuple[int, str, str]:
    rc = replay_main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


# ------------------------------------------------------------------------------------------------ export
def test_bundle_is_self_contained(recording: Path, bundle: Path) -> None:
    """Net, config, view, poses and FCD are copies/valid files; play.py imports nothing of tprl_sumo."""
    mf = json.loads((bundle / "bundle.json").read_text())
    assert mf["format"] == bp.BUNDLE_FORMAT and mf["scenario"] == "oval_train"
    for name in mf["files"].values():
        assert (bundle / name).is_file(), name
    meta = json.loads((recording / "meta.json").read_text())
    assert (bundle / "net.net.xml").read_bytes() == Path(meta["net_file"]).read_bytes()
    assert (bundle / "steps.csv").read_bytes() == (recording / "steps.csv").read_bytes()
    assert (bundle / "fcd.xml").read_bytes() == (recording / "fcd.xml").read_bytes()
    assert mf["n_steps"] == meta["sim_steps"] and mf["end"] == pytest.approx(DURATION)
    assert mf["vehicles"]["ego"]["length"] == 0.5 and mf["vehicles"]["ego"]["color"] == list(bp.COLORS["stay"])
    cfg = ET.parse(bundle / "replay.sumocfg").getroot()
    assert cfg.find("input/net-file").get("value") == "net.net.xml"
    assert cfg.find("gui_only/gui-settings-file").get("value") == "view.xml"
    assert float(cfg.find("time/step-length").get("value")) == meta["step_length"]
    view = ET.parse(bundle / "view.xml").getroot()
    edges = view.find("scheme/edges")
    assert {k: edges.get(k) for k in ("laneShowBorders", "showLinkDecals", "showLinkRules", "showDirection")} == \
        dict.fromkeys(("laneShowBorders", "showLinkDecals", "showLinkRules", "showDirection"), "0")
    assert view.find("delay").get("value") == "1000"  # ms per simulated second: real time
    vp = view.find("viewport")
    xmin, ymin, xmax, ymax = mf["boundary"]
    assert float(vp.get("x")) == pytest.approx(0.5 * (xmin + xmax), abs=1e-3)
    tree = ast.parse((bundle / "play.py").read_text())
    imported = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert "tprl_sumo" not in imported and "traci" in imported
    assert "play.py" in (bundle / "README.md").read_text()


def test_generated_fcd_when_the_recording_has_none(recording: Path, tmp_path: Path) -> None:
    """Without fcd.xml the bundle's FCD comes from steps.csv: front bumper, SUMO angle, SUMO's time convention."""
    rec = tmp_path / "rec"
    shutil.copytree(recording, rec)
    (rec / "fcd.xml").unlink()
    res = export_bundle(rec, tmp_path / "b")
    assert res["fcd"] == "generated from steps.csv"
    dt = json.loads((rec / "meta.json").read_text())["step_length"]
    rows = {(r["id"], round(float(r["time"]), 3)): r for r in _rows(rec / "steps.csv")}
    n = 0
    for ts in ET.parse(tmp_path / "b" / "fcd.xml").getroot().iter("timestep"):
        for v in ts.iter("vehicle"):
            r = rows[(v.get("id"), round(float(ts.get("time")) + dt, 3))]
            fx, fy = bp.front_bumper(float(r["x"]), float(r["y"]), float(r["psi"]), 0.5)
            assert abs(float(v.get("x")) - fx) < 1e-4 and abs(float(v.get("y")) - fy) < 1e-4
            n += 1
    assert n == len(rows)


def test_existing_out_is_refused_and_force_replaces(bundle: Path, recording: Path,
                                                    capsys: pytest.CaptureFixture) -> None:
    rc, _, err = _run(["replay", "export", str(recording), "--out", str(bundle)], capsys)
    assert rc == 2 and "already exists" in err
    marker = bundle / "extra.txt"
    marker.write_text("old")
    rc, out, _ = _run(["replay", "export", str(recording), "--out", str(bundle), "--force"], capsys)
    assert rc == 0 and not marker.exists() and (bundle / "bundle.json").is_file()
    assert not [p for p in bundle.parent.iterdir() if p.name.startswith(".")]  # no temporary leftovers


def _truncate(p: Path) -> None:
    p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2])


CORRUPTIONS = {
    "steps.csv missing": ("steps.csv", lambda d: (d / "steps.csv").unlink()),
    "meta.json missing": ("meta.json", lambda d: (d / "meta.json").unlink()),
    "steps.csv bad number": ("steps.csv:3", lambda d: (d / "steps.csv").write_text(
        (d / "steps.csv").read_text().replace("\n2,0.04,target,target,", "\n2,0.04,target,target,x", 1))),
    "steps.csv no header": ("steps.csv", lambda d: (d / "steps.csv").write_text("a,b,c\n1,2,3\n")),
    "steps.csv unknown vehicle": ("steps.csv:2", lambda d: (d / "steps.csv").write_text(
        (d / "steps.csv").read_text().replace("\n1,0.02,target,", "\n1,0.02,ghost,", 1))),
    "meta.json not json": ("meta.json", lambda d: (d / "meta.json").write_text("{not json")),
    "meta.json no vehicles": ("meta.json", lambda d: (d / "meta.json").write_text(json.dumps(
        {k: v for k, v in json.loads((d / "meta.json").read_text()).items() if k != "vehicles"}))),
    "fcd.xml truncated": ("fcd.xml", lambda d: _truncate(d / "fcd.xml")),
    "net missing": (".net.xml", lambda d: (d / "meta.json").write_text(json.dumps(
        {**json.loads((d / "meta.json").read_text()), "net_file": str(d / "nowhere.net.xml")}))),
    "trace of another run": ("trace.csv", lambda d: (d / "trace.csv").write_text(
        "step,time,ego,command\n401,99.0,ego,\n")),
    "trace unknown ego": ("trace.csv:2", lambda d: (d / "trace.csv").write_text("step,time,ego\n401,8.02,car_9\n")),
    "events.json bad": ("events.json", lambda d: (d / "events.json").write_text('{"violations": 3}')),
    "plans.json bad": ("plans.json", lambda d: (d / "plans.json").write_text('[{"ego": "ego", "time": 1}]')),
}


@pytest.mark.parametrize("case", list(CORRUPTIONS), ids=list(CORRUPTIONS))
def test_bad_recordings_exit_2_naming_the_file_and_write_nothing(case: str, recording: Path, tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture) -> None:
    rec = tmp_path / "rec"
    shutil.copytree(recording, rec)
    named, corrupt = CORRUPTIONS[case]
    corrupt(rec)
    out = tmp_path / "out" / "bundle"
    rc, _, err = _run(["replay", "export", str(rec), "--out", str(out)], capsys)
    assert rc == 2, err
    assert named in err, err
    assert not out.exists()
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").iterdir())


def test_not_a_directory_and_not_a_bundle(tmp_path: Path, recording: Path, capsys: pytest.CaptureFixture) -> None:
    rc, _, err = _run(["replay", "export", str(tmp_path / "nope"), "--out", str(tmp_path / "b")], capsys)
    assert rc == 2 and "nope" in err
    rc, _, err = _run(["replay", "video", str(recording), "--out", str(tmp_path / "v.gif")], capsys)
    assert rc == 2 and "is a recording, not a replay bundle" in err and "tprl replay export" in err


def test_lookup_of_evaluation_and_training_layouts(recording: Path, eval_dir: Path, tmp_path: Path) -> None:
    res = export_bundle(eval_dir, tmp_path / "e")
    assert res["timeline_from"] == "trace.csv"
    assert {"trace.csv", "events.json", "plans.json", "metrics.json"} <= set(res["files"])
    res = export_bundle(eval_dir / "recording", tmp_path / "e2")  # side files one level above
    assert res["timeline_from"] == "trace.csv"
    run = tmp_path / "run"
    for k in (0, 10):
        shutil.copytree(recording, run / "episodes" / f"epoch_{k}")
    (run / "episodes" / "epoch_10" / "meta.json").write_text(json.dumps(
        {**json.loads((recording / "meta.json").read_text()), "seed": 1010}))
    assert export_bundle(run, tmp_path / "t")["source"].startswith("episode 10 (latest of 2)")
    assert json.loads((tmp_path / "t" / "bundle.json").read_text())["seed"] == 1010
    assert export_bundle(run, tmp_path / "t0", episode=0)["source"].startswith("episode 0 of")
    from tprl_sumo.errors import UserError

    with pytest.raises(UserError, match=r"--episode 5: .*recorded epochs: 0, 10"):
        export_bundle(run, tmp_path / "t5", episode=5)
    with pytest.raises(UserError, match="--episode is for training runs"):
        export_bundle(recording, tmp_path / "t6", episode=0)


# ---------------------------------------------------------------------------------------------- timeline
def test_timeline_from_trace(eval_bundle: Path) -> None:
    b = bp.Bundle.load(eval_bundle)
    st = b.status_at
    assert st("ego", LEFT_ACCEPTED - 1) == bp.Status("stay")
    assert st("ego", LEFT_ACCEPTED + 10).command == "left" and not st("ego", LEFT_ACCEPTED + 10).warning
    assert st("ego", LEFT_DONE + 1).command == "stay"
    assert st("ego", R1_WINDOW[0]).violated == ("R1",) and st("ego", R1_WINDOW[1]).violated == ()
    assert st("ego", BRAKE_WINDOW[0] + 5).emergency_brake and not st("ego", BRAKE_WINDOW[1]).emergency_brake
    assert b.color("ego", R1_WINDOW[0] + 1) == bp.COLORS["warning"]
    assert b.color("ego", LEFT_ACCEPTED + 1) == bp.COLORS["left"]
    assert b.color("target", R1_WINDOW[0] + 1) == bp.COLORS["target"]
    t = dict(zip(b.steps, b.times))
    kinds = [(e["kind"], e.get("rule") or e.get("command") or e.get("detail")) for e in b.events]
    assert ("violation", "R1") in kinds and ("lane_change_completed", "lane 1") in kinds
    viol = next(e for e in b.events if e["kind"] == "violation")
    assert viol["time"] == pytest.approx(t[R1_WINDOW[0]]) and viol["end"] == pytest.approx(t[R1_WINDOW[1] - 1])
    brake = next(e for e in b.events if e["kind"] == "emergency_brake")
    assert brake["detail"] == "front gap" and brake["end"] == pytest.approx(t[BRAKE_WINDOW[1] - 1])
    refused = next(e for e in b.events if e["kind"] == "command" and not e["accepted"])
    assert refused["detail"] == "trajectory executing" and refused["time"] == pytest.approx(t[RIGHT_REFUSED])
    plan = b.plan_at("ego", t[LEFT_ACCEPTED] + 1.0)
    assert plan is not None and b.plan_at("ego", t[LEFT_ACCEPTED] - 0.1) is None
    assert b.plan_at("ego", plan.end + 0.1) is None
    assert "rule R1 violated" in (eval_bundle / "README.md").read_text()


def test_timeline_from_events_only(eval_dir: Path, tmp_path: Path) -> None:
    """No trace: violations at their steps, the lane change from accepted to completed, brakes flashed."""
    ev = tmp_path / "ev"
    shutil.copytree(eval_dir, ev)
    (ev / "trace.csv").unlink()
    export_bundle(ev, tmp_path / "b")
    b = bp.Bundle.load(tmp_path / "b")
    assert b.status_at("ego", R1_WINDOW[0] + 3).violated == ("R1",)
    assert b.status_at("ego", R1_WINDOW[1] + 3).violated == ()
    assert b.status_at("ego", LEFT_ACCEPTED + 3).command == "left"
    assert b.status_at("ego", LEFT_DONE + 1).command == "stay"
    assert b.status_at("ego", BRAKE_WINDOW[0]).emergency_brake  # shown for BRAKE_FLASH_S
    assert not b.status_at("ego", BRAKE_WINDOW[0] - 1).emergency_brake


# -------------------------------------------------------------------------------------------------- video
@pytest.mark.parametrize("fps,speed", [(10.0, 1.0), (5.0, 4.0)])
def test_gif_frames_and_size(bundle: Path, tmp_path: Path, fps: float, speed: float,
                             capsys: pytest.CaptureFixture) -> None:
    from PIL import Image

    out = tmp_path / "v.gif"
    rc, stdout, err = _run(["replay", "video", str(bundle), "--out", str(out), "--fps", str(fps), "--speed",
                            str(speed), "--size", "320x180", "--begin", "8", "--json"], capsys)
    assert rc == 0, err
    res = json.loads(stdout)
    b = bp.Bundle.load(bundle)
    n_steps = len(b.steps) - b.index_at(8.0)
    k = max(1, round(speed / (fps * b.step_length)))
    assert res["steps_per_frame"] == k and res["playback_speed"] == pytest.approx(speed)
    with Image.open(out) as im:
        assert im.size == (320, 180)
        assert im.n_frames == res["frames"] == (n_steps - 1) // k + 1


def test_mp4_frames_and_size(bundle: Path, tmp_path: Path) -> None:
    from tprl_sumo.replay.video import find_ffmpeg, render_video

    if find_ffmpeg() is None:
        pytest.skip("no ffmpeg (pip install imageio-ffmpeg)")
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg", reason="reading mp4 back needs imageio-ffmpeg")
    out = tmp_path / "v.mp4"
    res = render_video(bundle, out, fps=25, size=(480, 270), begin=10, end=12, progress=False)
    assert res["frames"] == (101 - 1) // 2 + 1  # 2 s = 101 recorded steps, one frame every 2 steps
    gen = imageio_ffmpeg.read_frames(str(out))
    meta = next(gen)
    assert tuple(meta["size"]) == (480, 270)
    assert sum(1 for _ in gen) == res["frames"]


def test_video_draws_status_colours(eval_bundle: Path) -> None:
    """The ego's box has the warning colour while R1 is violated and the left colour while changing left."""
    from tprl_sumo.replay.video import _Scene

    b = bp.Bundle.load(eval_bundle)
    scene = _Scene(b, (800, 450), 100.0, 1.0)
    for step, colour in ((R1_WINDOW[0] + 5, "warning"), (LEFT_ACCEPTED + 5, "left"), (800, "stay")):
        i = b.steps.index(step)
        img = scene.render(i)
        pose = b.frames[i]["ego"]
        px, py = scene.ax.transData.transform((pose.x, pose.y))
        rgb = img.getpixel((int(px), int(img.size[1] - py)))[:3]
        assert max(abs(a - e) for a, e in zip(rgb, bp.COLORS[colour])) <= 3, (step, rgb)
        tpose = b.frames[i]["target"]
        tx, ty = scene.ax.transData.transform((tpose.x, tpose.y))
        assert img.getpixel((int(tx), int(img.size[1] - ty)))[:3] == bp.COLORS["target"]


def test_video_bad_options_exit_2(bundle: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    rc, _, err = _run(["replay", "video", str(bundle), "--out", str(tmp_path / "v.avi")], capsys)
    assert rc == 2 and ".avi" in err
    rc, _, err = _run(["replay", "video", str(bundle), "--out", str(tmp_path / "v.mp4"), "--size", "321x180"], capsys)
    assert rc == 2 and "even" in err
    rc, _, err = _run(["replay", "video", str(bundle), "--out", str(tmp_path / "v.gif"), "--begin", "99"], capsys)
    assert rc == 2 and "outside the recording" in err
    assert not list(tmp_path.iterdir())


# ------------------------------------------------------------------------------------------------ display
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the DISPLAY check applies to X11 (Linux)")
def test_no_display_is_a_clear_error_not_a_silent_exit(bundle: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
    for cmd, hint in (
        ([sys.executable, "-m", "tprl_sumo.cli", "replay", "play", str(bundle)], "xvfb-run -a tprl replay play"),
        ([sys.executable, str(bundle / "play.py"), "--screenshot", "x.png", "--at", "9"], "xvfb-run -a python"),
    ):
        res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
        assert res.returncode == 2, res.stderr
        assert "DISPLAY is not set" in res.stderr and hint in res.stderr, res.stderr


@pytest.mark.display
def test_play_moves_every_vehicle_exactly_as_recorded(eval_bundle: Path) -> None:
    """Positions and angles read back through traci during the replay equal the recording (<= 1e-3 m)."""
    b = bp.Bundle.load(eval_bundle)
    recorded = {(int(r["step"]), r["id"]): r for r in _rows(eval_bundle / "steps.csv")}
    worst, checked, colours = 0.0, 0, {}
    with bp.Replayer(b, delay=0) as rp:
        for step, t in rp.run():
            assert t == pytest.approx(b.times[b.steps.index(step)], abs=1e-9)
            if step % 23 and step not in (R1_WINDOW[0] + 1, LEFT_ACCEPTED + 1):
                continue
            ids = set(rp.conn.vehicle.getIDList())
            assert ids == {vid for (s, vid) in recorded if s == step}
            for vid in ids:
                r = recorded[(step, vid)]
                fx, fy = bp.front_bumper(float(r["x"]), float(r["y"]), float(r["psi"]), 0.5)
                x, y = rp.conn.vehicle.getPosition(vid)
                worst = max(worst, math.hypot(x - fx, y - fy))
                da = (rp.conn.vehicle.getAngle(vid) - bp.sumo_angle(float(r["psi"])) + 180) % 360 - 180
                assert abs(da) < 1e-3, (step, vid, da)
                checked += 1
            if "ego" in ids:
                colours[step] = tuple(rp.conn.vehicle.getColor("ego")[:3])
    assert checked > 30 and worst <= 1e-3, worst
    assert colours[R1_WINDOW[0] + 1] == bp.COLORS["warning"]
    assert colours[LEFT_ACCEPTED + 1] == bp.COLORS["left"]


@pytest.mark.display
def test_screenshot_at_a_time(eval_bundle: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from PIL import Image

    out = tmp_path / "shot.png"
    t = bp.Bundle.load(eval_bundle).times[R1_WINDOW[0] + 10 - 1]  # the ego is red then
    rc, stdout, err = _run(["replay", "play", str(eval_bundle), "--screenshot", str(out), "--at", f"{t}",
                            "--window-size", "900,600", "--track", "ego"], capsys)
    assert rc == 0, err
    assert f"t = {t:g} s" in stdout
    with Image.open(out) as im:
        rgb = im.convert("RGB")
        assert rgb.size[0] > 600 and rgb.size[1] > 300
        hist = rgb.getcolors(maxcolors=1 << 20)
    near = sum(n for n, c in hist if max(abs(a - e) for a, e in zip(c, bp.COLORS["warning"])) <= 12)
    assert near >= 20, "the violating ego should be drawn in the warning colour"


@pytest.mark.display
def test_bundle_play_py_runs_without_tprl_sumo(bundle: Path, tmp_path: Path) -> None:
    """python BUNDLE/play.py with tprl_sumo made unimportable writes the screenshot."""
    out = tmp_path / "p.png"
    code = ("import runpy, sys; sys.modules['tprl_sumo'] = None; "
            f"sys.argv = ['play.py', '--screenshot', {str(out)!r}, '--at', '12']; "
            f"runpy.run_path({str(bundle / 'play.py')!r}, run_name='__main__')")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert out.stat().st_size > 1000


def test_cli_wiring(recording: Path, tmp_path: Path) -> None:
    """`tprl replay ...` through the `tprl` entry point."""
    from tprl_sumo.cli import build_parser, main

    sub = next(a for a in build_parser()._actions if a.__class__.__name__ == "_SubParsersAction")
    assert "replay" in sub.choices
    assert main(["replay", "export", str(recording), "--out", str(tmp_path / "b")]) == 0
    assert main(["replay", "export", str(tmp_path / "missing"), "--out", str(tmp_path / "c")]) == 2
