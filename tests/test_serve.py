"""The decision server (`tprl serve`, tprl_sumo.bridge): parity with in-process runs through a traci client,
bad input of every kind (a Hypothesis fuzz over frames), sessions side by side, limits, token, the CLI.

Parity: the client of docs/bridge.md (extracted from the file and run as it is) drives SUMO through traci and
the ego through a server in this process; the in-process run is the World with a PlannerDriver and the same
policy on the same scenario and seed. Every vehicle's SUMO position at every step must agree within 1e-6 m and
the commands, outcomes and refusals must be the same.
"""

from __future__ import annotations

import importlib.util
import json
import math
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from tprl_sumo import scenario
from tprl_sumo.bridge.client import ServeClient, ServerError
from tprl_sumo.bridge.protocol import (
    Control,
    Error,
    Goodbye,
    Step,
    VehicleIn,
    Welcome,
    decode_server,
    encode,
)
from tprl_sumo.bridge.server import Connection, DecisionServer, ServerConfig, ServerThread
from tprl_sumo.planning.commands import Command
from tprl_sumo.planning.driver import PlannerDriver
from tprl_sumo.planning.policies import RulePolicy
from tprl_sumo.sim.world import World

ROOT = Path(__file__).resolve().parents[1]
STEPS = 800  # 16 s: the rule policy's first lane change (accepted at 11.1 s on both maps) and its completion


# ------------------------------------------------------------------------------------------------ helpers
def doc_client(tmp_path: Path, marker: str = "serve-client", max_lines: int = 75):
    """A client of docs/bridge.md as a module: its code block between the `marker` markers (serve-client: the
    SUMO client of the parity tests; serve-minimal-client: the standard-library one)."""
    text = (ROOT / "docs" / "bridge.md").read_text(encoding="utf-8")
    m = re.search(rf"<!-- {marker} -->\n```python\n(.*?)```\n<!-- /{marker} -->", text, re.S)
    assert m, f"docs/bridge.md lost its client example ({marker})"
    code = m.group(1)
    assert len(code.splitlines()) <= max_lines
    path = tmp_path / f"{marker}.py"
    path.write_text(code, encoding="utf-8")
    spec = importlib.util.spec_from_file_location(marker.replace("-", "_"), path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def in_process(sc, policy, steps: int, seed: int | None = None):
    """The in-process run: SUMO positions of every vehicle per step, and the drivers' commands."""
    drivers = {v.id: PlannerDriver(policy=policy()) for v in sc.egos}
    world = World(sc, drivers)
    trace = []

    def record(w):
        tv = w.traci.vehicle
        trace.append((w.time, {vid: tv.getPosition(vid) for vid in tv.getIDList()}))

    world.listeners.append(record)
    try:
        world.reset(seed)
        for _ in range(steps):
            world.step()
    finally:
        world.close()
    commands = [(e.time, vid, e.kind, e.detail) for vid, d in drivers.items() for e in d.events
                if e.kind.startswith("command")]
    return trace, sorted(commands)


def served_commands(trace) -> list:
    """The commands of the served run, but for the last reply's (its step was not run, as in process)."""
    out = []
    for t, _, egos in trace[:-1]:
        for e in egos:
            if e["command"] != "stay":
                out.append((t, e["id"], "command_accepted" if e["accepted"] else "command_refused",
                            e["command"] if e["accepted"] else e["reason"]))
    return sorted(out)


def assert_same_positions(ref, got) -> float:
    assert len(ref) == len(got)
    worst = 0.0
    for (t_ref, pos_ref), (t_got, pos_got, _) in zip(ref, got):
        assert t_ref == t_got
        assert pos_ref.keys() == pos_got.keys(), f"t={t_ref}: different vehicles present"
        for vid, p in pos_ref.items():
            worst = max(worst, abs(p[0] - pos_got[vid][0]), abs(p[1] - pos_got[vid][1]))
    assert worst <= 1e-6, f"positions differ by up to {worst} m"
    return worst


class Probing:
    """The rule policy, and every 50th step a lane change it cannot get (towards no lane; or while one runs):
    refusals of two kinds beside the rule policy's accepted lane changes."""

    name = "probing"

    def __init__(self) -> None:
        self.rule = RulePolicy()

    def act(self, world, vid, driver) -> int:
        if round(world.time / world.step_length) % 50 == 0:
            return int(Command.RIGHT if driver.lane == 0 else Command.LEFT)
        return int(self.rule.act(world, vid, driver))

    decide = act


# ----------------------------------------------------------------------------------------------- parity
@pytest.mark.parametrize("name, steps, expected", [
    ("oval_train", STEPS, [("ego", "command_accepted", "left")]),
    ("crossroad_test", STEPS, [("ego", "command_accepted", "left")]),
    # two egos, the second departing at 16 s: both driven by one session
    ("oval_two_egos", 1300, [("ego_0", "command_accepted", "left"), ("ego_0", "command_accepted", "right")]),
])
def test_served_rule_policy_reproduces_the_in_process_run(tmp_path, name, steps, expected):
    sc = scenario.load(name)
    ref, ref_commands = in_process(sc, RulePolicy, steps)
    client = doc_client(tmp_path)
    with ServerThread(sc, "rule") as srv:
        got = client.drive(srv.address[1], name, steps)
    assert_same_positions(ref, got)
    assert served_commands(got) == ref_commands
    assert [c[1:] for c in ref_commands] == expected  # the lane changes of the run
    assert any(e["plan"] is not None for _, _, egos in got for e in egos)
    assert {e["id"] for _, _, egos in got for e in egos} == {v.id for v in sc.egos}


def test_the_minimal_client_of_the_doc_drives_an_overtake(tmp_path, capsys):
    """docs/bridge.md's standard-library client (its own straight-road simulator) against a server in this
    process: a valid control reply for every frame, no error, and the rule policy's overtake of its target."""
    client = doc_client(tmp_path, "serve-minimal-client", 45)
    code = (tmp_path / "serve-minimal-client.py").read_text()
    assert set(re.findall(r"^import (\w+)$", code, re.M)) == {"json", "socket", "sys"}  # the standard library
    assert not re.search(r"^\s*(from \S+ )?import (?!json$|socket$|sys$)", code, re.M)
    with ServerThread(_oval(), "rule") as srv:
        replies = client.run(srv.address[1], STEPS)  # an error reply raises in the client
    assert len(replies) == STEPS
    for k, r in enumerate(replies, start=1):
        control = decode_server(json.dumps(r).encode())
        assert isinstance(control, Control) and math.isclose(control.time, k * 0.02)
        assert [e.id for e in control.egos] == ["ego"]
    said = capsys.readouterr().out
    assert "left -> accepted" in said and "right -> accepted" in said and "'lane_changes_completed': 1" in said
    assert any(e["plan"] is not None for r in replies for e in r["egos"])


def test_served_refusals_reproduce_the_in_process_run(tmp_path):
    sc = scenario.load("oval_train")
    ref, ref_commands = in_process(sc, Probing, STEPS)
    kinds = {(c[2], c[3]) for c in ref_commands}
    assert ("command_refused", "no lane on that side") in kinds and ("command_refused", "trajectory executing") \
        in kinds and ("command_accepted", "left") in kinds, kinds
    with ServerThread(sc, Probing) as srv:
        got = doc_client(tmp_path).drive(srv.address[1], "oval_train", STEPS)
    assert_same_positions(ref, got)
    assert served_commands(got) == ref_commands


def _random_policy(tmp_path: Path, variant: str) -> Path:
    import torch

    from tprl_sumo.agents.policy import build_mlp, policy_record

    torch.manual_seed(1)  # (a net that asks for left mostly and right sometimes)
    net = build_mlp(5, 3, [16], "tanh")
    rec = policy_record(net, algo="ppo", variant=variant, scenario="oval_train", obs_size=5, rule_names=["R1"],
                        hidden=[16], activation="tanh", epoch=1, config={"env": {"observation": "paper"}})
    path = tmp_path / f"run_{variant}"
    path.mkdir()
    torch.save(rec, path / "policy.pt")
    return path


@pytest.mark.parametrize("variant", ["no-skip", "tprl"])
def test_served_learned_policy_acts_as_in_tprl_evaluate(tmp_path, variant):
    """A RUN policy behind the server: the same commands at the same steps as the env of `tprl evaluate`."""
    from tprl_sumo.agents.policy import PolicyController
    from tprl_sumo.envs.core import EnvConfig, TPRLParallelEnv

    sc = scenario.load("oval_train")
    run = _random_policy(tmp_path, variant)
    ctl = PolicyController(run, sc)
    env = TPRLParallelEnv(sc, EnvConfig(variant=ctl.variant, observation=ctl.observation, k_nearest=ctl.k_nearest))
    ref = []
    env.listeners.append(lambda w: ref.append(
        (w.time, {vid: w.traci.vehicle.getPosition(vid) for vid in w.traci.vehicle.getIDList()})))
    try:
        obs, _ = env.reset(seed=sc.seed)
        sumo_seed = env.world.session.seed
        while env.agents and len(ref) < STEPS:
            obs, *_ = env.step({a: ctl.act(env, a, obs[a]) for a in env.agents})
        ref_commands = sorted((e.time, "ego", e.kind, e.detail) for e in env.driver("ego").events
                              if e.kind.startswith("command") and e.time < ref[STEPS - 1][0] - 1e-9)
    finally:
        env.close()
    ref = ref[:STEPS]
    with ServerThread(sc, run) as srv:
        got = doc_client(tmp_path).drive(srv.address[1], "oval_train", STEPS, seed=sumo_seed)
    assert_same_positions(ref, got)
    assert served_commands(got) == ref_commands
    assert ref_commands, "the random policy asked for no lane change: the test shows nothing"


# --------------------------------------------------------------------------------------- frames by hand
def _oval():
    return scenario.load("oval_train")


class Synthetic:
    """Valid frames without SUMO: the target at constant speed on lane 0, the ego (from 0.2 s on) where the
    server's last pose put it."""

    def __init__(self, sc) -> None:
        from tprl_sumo.sim.route import route_geometry

        self.sc = sc
        self.dt = sc.step_length
        self.geom = {v.id: route_geometry(str(sc.net_file), v.route, v.loop) for v in sc.vehicles}
        self.k = 0
        self.pose = None

    def frame(self) -> Step:
        self.k += 1
        t = round(self.k * self.dt, 10)
        tgt = self.geom["target"].frame.pose_at(2.0 + 0.278 * t, 0.0)
        vehicles = [VehicleIn("target", tgt[0], tgt[1], 0.278, accel=0.0)]
        if self.k >= 10:
            if self.pose is None:
                x, y, _ = self.geom["ego"].frame.pose_at(0.5, 0.0)
                vehicles.append(VehicleIn("ego", x, y, 0.5))
            else:
                vehicles.append(VehicleIn("ego", self.pose.x, self.pose.y, self.pose.speed, psi=self.pose.psi))
        return Step(time=t, vehicles=vehicles)

    def took(self, reply: Control) -> None:
        for e in reply.egos:
            self.pose = e.pose


def _conn(server: DecisionServer) -> Connection:
    conn = Connection(server)
    reply, close = conn.handle(b'{"type":"hello","protocol":1}')
    assert isinstance(decode_server(reply), Welcome) and not close
    return conn


@pytest.fixture(scope="module")
def oval_server():
    return DecisionServer(_oval(), "rule")


def _step(conn: Connection, msg) -> object:
    reply, close = conn.handle(encode(msg) if not isinstance(msg, bytes) else msg)
    assert reply.endswith(b"\n") and reply.count(b"\n") == 1
    return decode_server(reply), close


def test_error_replies_name_the_field_and_change_nothing(oval_server):
    conn = _conn(oval_server)
    frames = Synthetic(oval_server.scenario)
    clean = _conn(oval_server)
    clean_frames = Synthetic(oval_server.scenario)
    cases = [  # (line with TIME for the frame's time, the field the error must name)
        (b'{"type":"step","time":"TIME","vehicles":[]}', "$.time"),
        (b'{"type":"step","vehicles":[]}', "$.time"),
        (b'{"type":"step","time":TIME,"vehicles":[{"id":"target","x":NaN,"y":0,"speed":0.2}]}', "$.vehicles[0].x"),
        (b'{"type":"step","time":TIME,"vehicles":[{"id":"target","x":1,"y":Infinity,"speed":0.2}]}',
         "$.vehicles[0].y"),
        (b'{"type":"step","time":TIME,"vehicles":[{"id":"target","x":1,"y":1,"speed":1e9}]}',
         "$.vehicles[0].speed"),
        (b'{"type":"step","time":TIME,"vehicles":[{"id":"target","x":1,"y":1}]}', "$.vehicles[0].speed"),
        (b'{"type":"step","time":TIME,"vehicles":[{"id":"target","x":1,"y":1,"speed":1,"colour":"red"}]}',
         "$.vehicles[0].colour"),
        (b'{"type":"step","time":TIME,"vehicles":[{"id":"nobody","x":1,"y":1,"speed":1}]}', "$.vehicles[0].id"),
        (b'{"type":"step","time":TIME,"vehicles":[{"id":"target","x":900,"y":900,"speed":0.2}]}', "$.vehicles[0]"),
        (b'{"type":"step","time":TIME,"vehicles":[{"id":"target","x":1,"y":1,"speed":50}]}', "$.vehicles[0].speed"),
        (b'{"type":"step","time":TIME,"vehicles":[{"id":"target","x":1,"y":1,"speed":-1}]}', "$.vehicles[0].speed"),
        (b'{"type":"step","time":TIME,"vehicles":{"id":"target"}}', "$.vehicles"),
        (b'{"type":"teleport"}', "$.type"),
        (b'{"type":"hello","protocol":1}', "$.type"),  # a second hello
        (b"not json at all", "$"),
        (b"\xff\xfe\x00", "$"),
        (b"[1, 2, 3]", "$"),
    ]
    for k in range(40):
        msg = frames.frame()
        if k < len(cases):
            line, field = cases[k]
            reply, close = _step(conn, line.replace(b"TIME", repr(msg.time).encode()))
            assert isinstance(reply, Error) and not reply.fatal and not close, (line, reply)
            assert reply.field == field, (line, reply)
        reply, close = _step(conn, msg)
        assert isinstance(reply, Control), reply
        frames.took(reply)
        ref, _ = _step(clean, clean_frames.frame())
        clean_frames.took(ref)
        assert encode(ref) == encode(reply)  # the bad lines changed nothing
    # a duplicated id, a time that does not follow, a driven ego without heading, a jump along the route
    bad = frames.frame()
    tx, ty, _ = frames.geom["target"].frame.pose_at(2.0 + 0.278 * bad.time + 3.0, 0.0)
    jump = Step(time=bad.time, vehicles=[VehicleIn("target", tx, ty, 0.278), bad.vehicles[1]])
    reply = _step(conn, jump)[0]
    assert reply.field == "$.vehicles[0]" and "moved 3.0" in reply.message, reply
    dup = Step(time=bad.time, vehicles=[bad.vehicles[0], bad.vehicles[0]])
    assert _step(conn, dup)[0].field == "$.vehicles[1].id"
    assert _step(conn, Step(time=bad.time + 0.04, vehicles=bad.vehicles))[0].field == "$.time"
    ego = bad.vehicles[1]
    headless = Step(time=bad.time, vehicles=[bad.vehicles[0], VehicleIn("ego", ego.x, ego.y, ego.speed)])
    assert _step(conn, headless)[0].field == "$.vehicles[1].psi"
    assert isinstance(_step(conn, bad)[0], Control)
    reply, close = _step(conn, b'{"type":"bye"}')
    assert isinstance(reply, Goodbye) and close and reply.steps == 41


def test_steps_before_hello_are_refused_and_a_wrong_token_closes():
    server = DecisionServer(_oval(), "keep", ServerConfig(token="s3cret"))
    conn = Connection(server)
    reply, close = _step(conn, Synthetic(server.scenario).frame())
    assert isinstance(reply, Error) and reply.field == "$.type" and not close
    reply, close = _step(conn, b'{"type":"hello","protocol":1,"token":"guess"}')
    assert isinstance(reply, Error) and reply.field == "$.token" and reply.fatal and close
    reply, close = _step(Connection(server), b'{"type":"hello","protocol":1}')
    assert reply.field == "$.token" and close
    reply, close = _step(Connection(server), b'{"type":"hello","protocol":2,"token":"s3cret"}')
    assert reply.field == "$.protocol" and close
    reply, close = _step(Connection(server), b'{"type":"hello","protocol":1,"token":"s3cret"}')
    assert isinstance(reply, Welcome) and reply.egos == ["ego"] and reply.step_length == 0.02


# ---------------------------------------------------------------------------------------------- the fuzz
_FIELDS = ["type", "time", "vehicles", "id", "x", "y", "speed", "accel", "psi", "protocol", "token"]
_junk = st.one_of(
    st.none(), st.booleans(), st.text(max_size=8), st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1e12]),
    st.integers(min_value=10**9, max_value=10**30), st.lists(st.integers(), max_size=3),
    st.dictionaries(st.sampled_from(_FIELDS), st.integers(), max_size=3),
)


_keys = st.text(alphabet="abcdefghijklmnopqrstuvwxyz_0123456789", min_size=1, max_size=6)


@st.composite
def bad_frames(draw):
    """A valid first step frame with one thing broken, and the JSON path the error must name (or a path inside
    it: a list of numbers for `vehicles` is refused at its first element)."""
    frame = json.loads(encode(Synthetic(_oval()).frame()))
    kind = draw(st.sampled_from(["junk", "drop", "extra", "junk_vehicle", "drop_vehicle", "extra_vehicle"]))
    if kind == "junk":
        key = draw(st.sampled_from(["time", "vehicles"]))
        frame[key] = draw(_junk.filter(lambda v: not (key == "vehicles" and v == [])))
        return frame, f"$.{key}"
    if kind == "drop":
        key = draw(st.sampled_from(["type", "time", "vehicles"]))
        del frame[key]
        return frame, f"$.{key}"
    if kind == "extra":
        key = draw(_keys.filter(lambda k: k not in frame))
        frame[key] = draw(_junk)
        return frame, f"$.{key}"
    veh = frame["vehicles"][0]
    if kind == "junk_vehicle":
        key = draw(st.sampled_from(["id", "x", "y", "speed", "accel", "psi"]))
        value = draw(_junk.filter(lambda v: v is not None or key in ("id", "x", "y", "speed")))
        if key == "id" and isinstance(value, str) and value:
            value = value + "?"  # not a vehicle of the scenario (then the id names the field too)
        veh[key] = value
        return frame, f"$.vehicles[0].{key}"
    if kind == "drop_vehicle":
        key = draw(st.sampled_from(["id", "x", "y", "speed"]))
        del veh[key]
        return frame, f"$.vehicles[0].{key}"
    key = draw(_keys.filter(lambda k: k not in veh))
    veh[key] = draw(_junk)
    return frame, f"$.vehicles[0].{key}"


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(case=bad_frames())
def test_fuzz_every_bad_frame_gets_an_error_naming_its_field(oval_server, case):
    frame, field = case
    conn = _conn(oval_server)
    line = json.dumps(frame).encode()  # (NaN and infinities as Python writes them)
    reply, close = _step(conn, line)
    assert isinstance(reply, Error), (line, reply)
    assert reply.field == field or reply.field.startswith(field + "["), (line, reply)
    assert not reply.fatal and not close
    ok, _ = _step(conn, Synthetic(oval_server.scenario).frame())  # the session goes on
    assert isinstance(ok, Control)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(line=st.one_of(st.binary(max_size=200), st.text(max_size=200).map(str.encode),
                      st.recursive(st.none() | st.booleans() | st.floats() | st.text(max_size=5),
                                   lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=5), c,
                                                                                       max_size=3),
                                   max_leaves=10).map(lambda v: json.dumps(v).encode())))
def test_fuzz_arbitrary_lines_never_crash_a_session(oval_server, line):
    try:
        assume(json.loads(line) != {"type": "bye"})  # (the one valid message these strategies can make)
    except ValueError:
        pass
    conn = _conn(oval_server)
    reply, close = _step(conn, line.replace(b"\n", b" "))
    assert isinstance(reply, Error) and not reply.fatal and not close
    ok, _ = _step(conn, Synthetic(oval_server.scenario).frame())
    assert isinstance(ok, Control)


# ------------------------------------------------------------------------------------------- over TCP
def _raw(address, timeout=10.0):
    sock = socket.create_connection(address, timeout=timeout)
    return sock, sock.makefile("rb")


def test_sessions_side_by_side_and_bad_clients_do_not_disturb_them():
    sc = _oval()
    with ServerThread(sc, "rule", ServerConfig(max_frame_bytes=4096, idle_timeout=1.0)) as srv:
        assert srv.address[0] == "127.0.0.1"  # loopback unless told otherwise
        clients = [ServeClient(*srv.address) for _ in range(3)]
        frames = [Synthetic(sc) for _ in clients]
        # an oversized line is refused and skipped; the session goes on
        sock, rf = _raw(srv.address)
        sock.sendall(b'{"type":"hello","protocol":1}\n')
        assert isinstance(decode_server(rf.readline()), Welcome)
        sock.sendall(b'{"type":"step","pad":"' + b"x" * 20000 + b'"}\n')
        err = decode_server(rf.readline())
        assert isinstance(err, Error) and "longer than 4096" in err.message and not err.fatal
        sock.sendall(encode(Synthetic(sc).frame()))
        assert isinstance(decode_server(rf.readline()), Control)
        # a client that stalls mid-line is timed out; one that vanishes mid-line is dropped
        stall, stall_f = _raw(srv.address)
        stall.sendall(b'{"type":"hello","protocol":1}\n{"type":"st')
        assert isinstance(decode_server(stall_f.readline()), Welcome)
        gone = socket.create_connection(srv.address)
        gone.sendall(b'{"type":"hello","protocol":1}\n{"type":"step","time":')
        gone.close()
        t0 = time.monotonic()
        replies = [[] for _ in clients]
        for _ in range(60):
            for i, (c, f) in enumerate(zip(clients, frames)):
                r = c.request(f.frame())
                f.took(r)
                replies[i].append(encode(r))
        timeout = decode_server(stall_f.readline())
        assert isinstance(timeout, Error) and timeout.fatal and "no complete line" in timeout.message
        assert stall_f.readline() == b""  # closed
        assert time.monotonic() - t0 >= 0.9
        assert replies[0] == replies[1] == replies[2]  # independent sessions, same input, same answers
        for c in clients:
            bye = c.close()
            assert bye is not None and bye.steps == 60
        sock.close()


def test_max_sessions():
    with ServerThread(_oval(), "keep", ServerConfig(max_sessions=1)) as srv:
        first = ServeClient(*srv.address)
        with pytest.raises(ServerError, match="server full"):
            ServeClient(*srv.address)
        first.close()
        for _ in range(50):  # the slot frees once the first session has ended
            try:
                ServeClient(*srv.address).close()
                break
            except ServerError:
                time.sleep(0.05)
        else:
            pytest.fail("the session slot was not freed")


def test_cli_serve_starts_reports_its_port_and_rejects_bad_arguments(tmp_path):
    import os
    import signal

    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "tprl_sumo.cli", "serve", "--scenario", "oval_train", "--port", "0"]
    bad = subprocess.run(cmd + ["--policy", str(tmp_path / "nothing")], capture_output=True, text=True, env=env,
                         cwd=tmp_path, timeout=120)
    assert bad.returncode == 2 and "no such run directory" in bad.stderr
    empty = tmp_path / "token"
    empty.write_text("\n")
    bad = subprocess.run(cmd + ["--token-file", str(empty)], capture_output=True, text=True, env=env, cwd=tmp_path,
                         timeout=120)
    assert bad.returncode == 2 and "--token-file" in bad.stderr and "empty" in bad.stderr
    token = tmp_path / "token2"
    token.write_text("abc\n")
    proc = subprocess.Popen(cmd + ["--token-file", str(token)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env, cwd=tmp_path)
    try:
        line = proc.stdout.readline()
        m = re.search(r"serving oval_train on 127\.0\.0\.1:(\d+)", line)
        assert m, line + proc.stderr.read() if proc.poll() is not None else line
        client = ServeClient("127.0.0.1", int(m.group(1)), token="abc")
        assert client.welcome.scenario == "oval_train" and client.welcome.policy == "rule"
        assert client.close() is not None
        taken = subprocess.run(cmd[:-1] + [m.group(1)], capture_output=True, text=True, env=env, cwd=tmp_path,
                               timeout=120)
        assert taken.returncode == 2 and "cannot listen there" in taken.stderr  # the port is in use
    finally:
        proc.send_signal(signal.SIGTERM)  # a service manager's stop: a clean exit
        assert proc.wait(timeout=30) == 0
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # (a background job
    # of a shell ignores SIGINT and its children inherit that: give the server the default, as in a terminal)
    try:
        assert "serving oval_train" in proc.stdout.readline()
    finally:
        proc.send_signal(signal.SIGINT)  # Ctrl-C
        assert proc.wait(timeout=30) == 130


def test_the_doc_exchanges_are_what_the_server_says():
    """docs/bridge.md's example lines parse as the protocol says; its error examples are the server's replies."""
    from tprl_sumo.bridge.protocol import decode_client

    text = (ROOT / "docs" / "bridge.md").read_text(encoding="utf-8")
    blocks = [b.split("```", 1)[0] for b in text.split("\n```\n")[1:]]
    exchange = next(b for b in blocks if '"type":"hello"' in b)
    lines = [ln for ln in exchange.splitlines() if ln.startswith(("> ", "< ")) and "..." not in ln]
    assert len(lines) >= 6
    for ln in lines:
        (decode_client if ln.startswith("> ") else decode_server)(ln[2:].encode())
    errors = next(b for b in blocks if '"type":"error"' in b).splitlines()
    assert len(errors) == 6
    server = DecisionServer(_oval(), "rule")
    for ask, answer in zip(errors[::2], errors[1::2]):
        conn = _conn(server)
        reply, close = conn.handle(ask[2:].encode())
        assert reply.decode().rstrip() == answer[2:] and not close


def test_plan_steps_carry_the_trajectory(oval_server):
    """While a lane change executes, every reply carries its plan (same id), rear-axle samples over time."""
    sc = oval_server.scenario
    conn = _conn(oval_server)
    frames = Synthetic(sc)
    plans = []
    for _ in range(1500):
        reply, _ = _step(conn, frames.frame())
        frames.took(reply)
        for e in reply.egos:
            if e.plan is not None:
                plans.append(e.plan)
                assert e.executing
    assert plans, "the rule policy made no lane change behind the synthetic target"
    ids = [p.id for p in plans]
    assert ids == sorted(ids) and ids[0] == 1  # numbered in order, each sent while it runs
    for p in plans:
        same = next(q for q in plans if q.id == p.id)
        assert p.t == same.t and p.x == same.x  # the same trajectory in every reply of its lane change
    t = np.asarray(plans[0].t)
    assert len(t) > 10 and np.all(np.diff(t) > 0) and len(plans[0].x) == len(t) == len(plans[0].psi)


def test_cli_bench_serve_json_reports_both_kinds_of_step(capsys):
    """`tprl bench serve --json` runs (a short free-running replay) and reports its keys; no timing assertions."""
    from tprl_sumo.cli import main

    assert main(["bench", "serve", "--steps", "300", "--repeats", "1", "--clients", "1", "2", "--speedup", "free",
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["steps"] == 300 and out["speedup"] is None and [r["clients"] for r in out["rows"]] == [1, 2]
    for row in out["rows"]:
        assert row["plan"]["steps"] + row["other"]["steps"] == 300 * row["clients"]
        assert row["plan"]["steps"] == row["clients"]  # the rule policy's lane change at 11.1 s, once per client
        assert 0 < row["other"]["median_ms"] <= row["other"]["p99_ms"] <= row["other"]["max_ms"]
    with pytest.raises(SystemExit) as exc:
        main(["bench", "serve", "--speedup", "0"])
    assert exc.value.code == 2


def test_sessions_in_worker_processes_answer_as_in_threads(tmp_path):
    """--processes 2: sessions spread over two worker processes give the replies of the in-thread sessions, and
    the doc's client still reproduces the in-process run through them."""
    sc = _oval()
    ref_conn = _conn(DecisionServer(sc, "rule"))
    ref_frames = Synthetic(sc)
    expected = []
    for _ in range(60):
        r, _ = _step(ref_conn, ref_frames.frame())
        ref_frames.took(r)
        expected.append(encode(r))
    with ServerThread(sc, "rule", ServerConfig(processes=2)) as srv:
        clients = [ServeClient(*srv.address) for _ in range(3)]
        frames = [Synthetic(sc) for _ in clients]
        got = [[] for _ in clients]
        for _ in range(60):
            for c, f, out in zip(clients, frames, got):
                r = c.request(f.frame())
                f.took(r)
                out.append(encode(r))
        bad = clients[0].send_raw(b'{"type":"step","time":1e99,"vehicles":[]}')
        assert isinstance(bad, Error) and bad.field == "$.time"
        assert all(out == expected for out in got)
        for c in clients:
            assert c.close().steps == 60
        ref, ref_commands = in_process(sc, RulePolicy, STEPS)
        trace = doc_client(tmp_path).drive(srv.address[1], "oval_train", STEPS)
    assert_same_positions(ref, trace)
    assert served_commands(trace) == ref_commands
    with pytest.raises(Exception, match="--processes"):
        with ServerThread(sc, Probing, ServerConfig(processes=1)):
            pass


def test_closed_loop_sessions_start_each_step_from_the_reported_pose(oval_server):
    """hello closed_loop: the ego's reported pose replaces the driver's model state (a real vehicle); by default
    the driver integrates its own model (SUMO applies its pose exactly), so a reported offset does not move it."""
    replies = {}
    for closed in (False, True):
        for shifted in (False, True):
            conn = Connection(oval_server)
            hello = b'{"type":"hello","protocol":1,"closed_loop":' + (b"true" if closed else b"false") + b"}"
            assert isinstance(decode_server(conn.handle(hello)[0]), Welcome)
            frames = Synthetic(oval_server.scenario)
            for k in range(31):
                msg = frames.frame()
                if shifted and k == 30:  # the vehicle ended 2 cm to the left of where it was sent
                    ego = msg.vehicles[1]
                    msg.vehicles[1] = VehicleIn("ego", ego.x, ego.y + 0.02, ego.speed, psi=ego.psi)
                reply, _ = _step(conn, msg)
                frames.took(reply)
            replies[closed, shifted] = reply.egos[0].pose  # the pose the server sends back for that frame
    def gap(a, b):
        return math.hypot(a.x - b.x, a.y - b.y)

    assert gap(replies[False, False], replies[False, True]) < 1e-3  # open loop: the model ignores the offset
    assert gap(replies[True, False], replies[True, True]) > 0.015  # closed loop: it starts from the reported pose
    assert gap(replies[False, False], replies[True, False]) < 1e-9  # (every pose applied exactly: the same run)
