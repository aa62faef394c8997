"""The decision server (`tprl serve`): the whole stack (policy -> hybrid A* -> MPC -> emergency brake, and the
rule verdicts) for another simulator or a car's computer, over TCP (protocol: `bridge.protocol`,
docs/bridge.md).

One session per connection, each with its own world view (`sim.frame_world.FrameWorld`), ego drivers
(`planning.driver.PlannerDriver`), policy and rule book: the in-process code, fed from the client's frames, so a
client that reports SUMO's vehicles reproduces an in-process run. The event loop only frames and dispatches;
each session's work runs in a thread pool, so a session that is planning does not hold up the others (one frame
of a session at a time). A line that is not a valid message, or that does not fit the scenario, gets an `error`
reply naming the field and changes nothing; a client that sends no complete line for `idle_timeout` seconds is
told so and disconnected; an internal error ends that session only.
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import math
import signal
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tprl_sumo.bridge.protocol import (
    IDLE_TIMEOUT_S,
    MAX_FRAME_BYTES,
    PROTOCOL_VERSION,
    Bye,
    Control,
    EgoControl,
    Error,
    Goodbye,
    Hello,
    Plan,
    Pose,
    ProtocolError,
    Rules,
    Step,
    SumoMove,
    VehicleInfo,
    Welcome,
    decode_client,
    encode,
)
from tprl_sumo.envs.core import EnvConfig, observation_scales, observation_si, observation_size
from tprl_sumo.envs.variants import sim_steps_per_env_step
from tprl_sumo.errors import UserError
from tprl_sumo.planning import mpc
from tprl_sumo.planning.commands import Command, Outcome
from tprl_sumo.planning.driver import PlannerDriver
from tprl_sumo.planning.policies import KeepPolicy, RulePolicy
from tprl_sumo.rules.reward import RuleBook
from tprl_sumo.scenario import Scenario
from tprl_sumo.sim.frame_world import FrameError, FrameWorld, Reading
from tprl_sumo.sim.world import MOVE_EXACT_HINTED

__all__ = ["ServerConfig", "PolicySpec", "Session", "Connection", "DecisionServer", "ServerThread",
           "make_policy_factory", "LearnedPolicy"]

log = logging.getLogger(__name__)

_COMMAND_NAMES = {int(c): c.name.lower() for c in Command}


@dataclass(frozen=True)
class ServerConfig:
    """Where the server listens and what it enforces (defaults: loopback only, no token)."""

    host: str = "127.0.0.1"
    port: int = 0  # 0: a free port (the server reports the one it got)
    token: str | None = None  # a shared secret every hello must carry
    idle_timeout: float = IDLE_TIMEOUT_S  # [s] without a complete line, the client is disconnected
    max_frame_bytes: int = MAX_FRAME_BYTES  # [bytes] longer lines get an error and are skipped
    max_sessions: int = 64  # connections beyond this get an error and are closed
    workers: int = 8  # threads that run the sessions' frames (per worker process with `processes`)
    processes: int = 0  # 0: sessions in threads of the server process; N: spread over N worker processes (cores)

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise UserError(f"--port: must be in 0..65535 (got {self.port})")
        if not (math.isfinite(self.idle_timeout) and self.idle_timeout > 0):
            raise UserError(f"--idle-timeout: must be a positive number of seconds (got {self.idle_timeout!r})")
        if self.max_frame_bytes < 1024:
            raise UserError(f"--max-frame-bytes: must be at least 1024 (got {self.max_frame_bytes})")
        if self.max_sessions < 1 or self.workers < 1:
            raise UserError(f"--max-sessions and --workers: must be >= 1 (got {self.max_sessions}, {self.workers})")
        if self.token is not None and not self.token:
            raise UserError("--token: must not be empty")
        if self.processes < 0:
            raise UserError(f"--processes: must be >= 0 (got {self.processes})")


# ------------------------------------------------------------------------------------------------ policies
class LearnedPolicy:
    """A trained policy (`agents.policy.load_policy`) acting as it does in `tprl evaluate`: greedy, on the
    env's scaled observation, on its time-period variant's schedule (every step for no-skip; else every N
    simulation steps from the first frame with an ego present, N = the scenario's decision period).

    `controller`: the loaded `agents.policy.PolicyController` (one for all sessions: its net is only read)."""

    def __init__(self, controller: Any, scenario: Scenario) -> None:
        ctl = controller
        self.policy = ctl.policy
        self.config = EnvConfig(variant=ctl.variant, observation=ctl.observation, k_nearest=ctl.k_nearest)
        assert observation_size(self.config) == self.policy.obs_size
        self.every = sim_steps_per_env_step(ctl.variant, scenario.decision_period) if ctl.variant != "period-skip" \
            else scenario.decision_period
        self.name = ctl.name
        self._start: int | None = None  # frame index of the first decision
        self._scales: dict[str, np.ndarray] = {}  # per ego: observation_scales

    @staticmethod
    def load(path: str | Path, scenario: Scenario) -> Any:
        """The controller of a RUN directory or policy file, with `tprl evaluate`'s checks (observation size, the
        rules it was trained with); `UserError` otherwise."""
        from tprl_sumo.agents.policy import PolicyController

        return PolicyController(path, scenario)

    def decide(self, world: FrameWorld, vid: str, driver: PlannerDriver) -> int | None:
        """The action at this frame, or None when this is not a decision step of the variant."""
        if self._start is None:
            self._start = world.step_count
        if (world.step_count - self._start) % self.every:
            return None
        st = world.states[vid]
        scales = self._scales.get(vid)
        if scales is None:  # this ego's divisors, as the env computes them (the first: its sensing range [m])
            scales = self._scales[vid] = observation_scales(self.config, st.spec, st.geometry.lane_width)
        obs = (observation_si(world, vid, self.config, float(scales[0])) / scales).astype(np.float32)
        return int(self.policy.act(obs))


class _HandWritten:
    """`rule` or `keep` (planning.policies), asked every step as in `tprl evaluate --policy rule`."""

    def __init__(self, name: str) -> None:
        self.policy = RulePolicy() if name == "rule" else KeepPolicy()
        self.name = name

    def decide(self, world: FrameWorld, vid: str, driver: PlannerDriver) -> int | None:
        return int(self.policy.act(world, vid, driver))  # type: ignore[arg-type]


#: what `DecisionServer` serves: `rule`, `keep`, a RUN directory or policy file, or (programmatic use) a
#: factory of one session's policy, an object with `decide(world, vid, driver) -> 0 | 1 | 2 | None` (None: no
#: decision this step) and a `name`
PolicySpec = str | Path | Callable[[], Any]


def make_policy_factory(policy: PolicySpec, scenario: Scenario) -> tuple[Callable[[], Any], str]:
    """A factory of one session's policy, checked now (a bad RUN fails at start-up), and its display name."""
    if callable(policy):
        return policy, str(getattr(policy(), "name", "custom"))
    if str(policy) in ("rule", "keep"):
        name = str(policy)
        return (lambda: _HandWritten(name)), name
    controller = LearnedPolicy.load(Path(policy), scenario)  # UserError on a bad run or a mismatch
    return (lambda: LearnedPolicy(controller, scenario)), str(policy)


# ------------------------------------------------------------------------------------------------ sessions
class Session:
    """One client's run of the scenario: world view, ego drivers, policy, rule book. `step` takes one validated
    frame and returns the control reply; a `FrameError` leaves everything as it was."""

    def __init__(self, scenario: Scenario, make_policy: Callable[[], Any], closed_loop: bool = False) -> None:
        self.scenario = scenario
        self.closed_loop = closed_loop  # the reported ego pose replaces the driver's model state each step
        self.world = FrameWorld(scenario)
        self.drivers = {v.id: PlannerDriver() for v in scenario.egos}
        self.policy = make_policy()
        self.book = RuleBook.from_scenario(scenario)
        self.book.reset()
        self._plan_ids: dict[str, tuple[int, Any]] = {}
        self._plans = 0

    def step(self, msg: Step) -> Control:
        world = self.world
        readings: dict[str, Reading] = {}
        where: dict[str, str] = {}
        for i, v in enumerate(msg.vehicles):
            if v.id in readings:
                raise FrameError(f"$.vehicles[{i}].id", f"{v.id!r} is listed twice (also at {where[v.id]})")
            readings[v.id] = Reading(v.x, v.y, v.speed, v.accel, v.psi)
            where[v.id] = f"$.vehicles[{i}]"
        world.check(msg.time, readings, where)
        departed = world.update(msg.time, readings)
        for vid in departed:
            if vid in self.drivers:
                self.drivers[vid].attach(world, vid)  # type: ignore[arg-type]
        if self.closed_loop:
            for vid, drv in self.drivers.items():
                st = world.states[vid]
                if st.present and vid not in departed and drv.world is not None:
                    back = drv.params.rear_axle_to_centre_dist  # the model's state is the rear axle
                    drv.state = np.array([st.x - back * math.cos(st.psi), st.y - back * math.sin(st.psi), st.psi,
                                          st.speed])
        verdicts = self.book.step(world)
        out = []
        for vid, drv in self.drivers.items():
            st = world.states[vid]
            if not st.present:
                continue
            action = self.policy.decide(world, vid, drv)
            if action:
                res = drv.command(action)
                accepted, reason = res.accepted, str(res.reason)
            else:
                accepted, reason = True, str(Outcome.STAY)
            pose = drv.control(world, vid)  # type: ignore[arg-type]
            edge, lane, mx, my, angle, route_pos = world.sumo_hint(vid, pose.x, pose.y, pose.psi)
            sr = verdicts.get(vid)
            out.append(EgoControl(
                id=vid, command=_COMMAND_NAMES.get(action or 0, "stay"), accepted=accepted, reason=reason,
                pose=Pose(float(pose.x), float(pose.y), float(pose.psi), float(pose.speed)),
                sumo=SumoMove(edge, lane, mx, my, angle, MOVE_EXACT_HINTED, world.match_range(vid),
                              max(float(pose.speed), 0.0), route_pos),
                steer=float(drv.steer), accel=float(drv.accel), emergency_brake=bool(drv.brake.active),
                brake_reason=str(drv.brake.reason), executing=drv.executing, lane=int(st.lane), laps=int(st.laps),
                plan=self._plan(vid, drv),
                rules=None if sr is None else Rules(list(sr.violated), float(sr.total),
                                                   {k: bool(v) for k, v in sr.labels.items()}),
            ))
        return Control(time=world.time, egos=out)

    def _plan(self, vid: str, drv: PlannerDriver) -> Plan | None:
        traj = drv.trajectory
        if traj is None:
            return None
        hit = self._plan_ids.get(vid)
        if hit is None or hit[1] is not traj:
            self._plans += 1
            hit = self._plan_ids[vid] = (self._plans, traj)
        return Plan(id=hit[0], target_lane=int(drv.target_lane), t=traj.t.tolist(), x=traj.x.tolist(),
                    y=traj.y.tolist(), psi=traj.psi.tolist(), v=traj.v.tolist())

    def stats(self) -> dict[str, Any]:
        return {vid: drv.stats() for vid, drv in self.drivers.items() if drv.world is not None}


class Connection:
    """The protocol state of one connection (hello, then steps, then bye): `handle(line) -> (reply, close)`.
    Runs in a worker thread, one line at a time."""

    def __init__(self, server: DecisionServer) -> None:
        self.server = server
        self.session: Session | None = None

    def handle(self, line: bytes) -> tuple[bytes, bool]:
        try:
            return self._handle(line)
        except Exception as exc:  # a bug of ours anywhere (hello, bye, encoding): end this session, not the server
            log.exception("session failed")
            self.session = None
            return encode(Error("$", f"internal error, session closed: {type(exc).__name__}: {exc}", fatal=True)), \
                True

    def _handle(self, line: bytes) -> tuple[bytes, bool]:
        try:
            msg = decode_client(line)
        except ProtocolError as exc:
            return encode(Error(exc.field, exc.message)), False
        if isinstance(msg, Hello):
            return self._hello(msg)
        if self.session is None:
            return encode(Error("$.type", f"the first message must be a hello (got {type(msg).__name__.lower()})")), \
                False
        if isinstance(msg, Bye):
            return encode(Goodbye(steps=self.session.world.step_count, drivers=self.session.stats())), True
        try:
            return encode(self.session.step(msg)), False
        except FrameError as exc:
            return encode(Error(exc.field if exc.field.startswith("$") else f"$.{exc.field}", exc.message)), False
        except Exception as exc:  # a bug of ours: end this session (its state may be half-updated), not the server
            log.exception("session failed on a frame")
            self.session = None
            return encode(Error("$", f"internal error, session closed: {type(exc).__name__}: {exc}", fatal=True)), \
                True

    def _hello(self, msg: Hello) -> tuple[bytes, bool]:
        srv = self.server
        if self.session is not None:
            return encode(Error("$.type", "hello was already sent in this session")), False
        if msg.protocol != PROTOCOL_VERSION:
            return encode(Error("$.protocol", f"this server speaks protocol {PROTOCOL_VERSION} "
                                              f"(got {msg.protocol})", fatal=True)), True
        token = srv.config.token
        if token is not None and not hmac.compare_digest((msg.token or "").encode(), token.encode()):
            return encode(Error("$.token", "missing or wrong token", fatal=True)), True
        self.session = Session(srv.scenario, srv.make_policy, closed_loop=msg.closed_loop)
        sc = srv.scenario
        return encode(Welcome(
            protocol=PROTOCOL_VERSION, scenario=sc.name, net=str(sc.net), step_length=sc.step_length, seed=sc.seed,
            policy=srv.policy_name, egos=[v.id for v in sc.egos],
            vehicles=[VehicleInfo(v.id, v.role, v.length, v.width, list(v.route), v.loop) for v in sc.vehicles],
            max_frame_bytes=srv.config.max_frame_bytes, idle_timeout_s=srv.config.idle_timeout)), False


# ------------------------------------------------------------------------------------------------ dispatch
class _InThreads:
    """Sessions in this process: each frame runs in a thread of the pool (one frame of a session at a time)."""

    def __init__(self, server: DecisionServer) -> None:
        self.server = server
        self.pool = ThreadPoolExecutor(max_workers=server.config.workers, thread_name_prefix="tprl-serve")

    def open(self) -> Connection:
        return Connection(self.server)

    async def handle(self, conn: Connection, line: bytes) -> tuple[bytes, bool]:
        return await asyncio.get_running_loop().run_in_executor(self.pool, conn.handle, line)

    def release(self, conn: Connection) -> None:
        """Nothing to free: the session lives in its Connection, which the connection's task drops."""

    def shutdown(self) -> None:
        self.pool.shutdown(wait=False, cancel_futures=True)


def _set(fut: asyncio.Future, value: Any) -> None:
    if not fut.done():
        fut.set_result(value)


class _Worker:
    def __init__(self, proc: Any, conn: Any) -> None:
        self.proc, self.conn = proc, conn
        self.sessions = 0
        self.pending: dict[int, asyncio.Future] = {}
        self.send_lock = threading.Lock()
        self.dead = False  # its pipe broke: it gets no new session


class _InProcesses:
    """Sessions spread over worker processes (the least loaded takes a new one), so that sessions use several
    cores; each worker runs its sessions' frames in threads, as `_InThreads` does. Lines and replies go over one
    pipe per worker."""

    def __init__(self, server: DecisionServer, loop: asyncio.AbstractEventLoop) -> None:
        import multiprocessing

        cfg = server.config
        if not isinstance(server.policy_spec, (str, Path)):
            raise UserError("--processes: the policy must be rule, keep or a RUN path (a Python object cannot be "
                            "sent to another process)")
        ctx = multiprocessing.get_context("spawn")
        self.loop = loop
        self.workers: list[_Worker] = []
        self._next = 0
        for i in range(cfg.processes):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker_main, args=(child, server.scenario, server.policy_spec, cfg),
                               name=f"tprl-serve-{i}", daemon=True)
            proc.start()
            child.close()
            self.workers.append(_Worker(proc, parent))
        for w in self.workers:
            msg = w.conn.recv() if w.conn.poll(300.0) else ("failed", "no answer in 300 s")
            if msg[0] != "ready":
                self.shutdown()
                raise UserError(f"--processes: a worker process did not start: {msg[1]}")
            threading.Thread(target=self._read, args=(w,), name="tprl-serve-pipe", daemon=True).start()

    def open(self) -> tuple[_Worker, int]:
        """A new session on the least loaded live worker (raises ConnectionError when none is left)."""
        live = [w for w in self.workers if not w.dead]
        if not live:
            raise ConnectionError("every worker process of the server is gone")
        w = min(live, key=lambda w: w.sessions)
        self._next += 1
        try:
            with w.send_lock:
                w.conn.send(("open", self._next))
        except (OSError, ValueError) as exc:
            w.dead = True
            raise ConnectionError(f"a worker process of the server is gone: {exc}") from exc
        w.sessions += 1
        return w, self._next

    async def handle(self, handle: tuple[_Worker, int], line: bytes) -> tuple[bytes, bool]:
        w, sid = handle
        fut = self.loop.create_future()
        w.pending[sid] = fut
        try:
            with w.send_lock:
                w.conn.send(("line", sid, line))
        except (OSError, ValueError):
            _set(fut, (encode(Error("$", "internal error: the worker process is gone", fatal=True)), True))
        return await fut

    def release(self, handle: tuple[_Worker, int]) -> None:
        w, sid = handle
        w.sessions -= 1
        w.pending.pop(sid, None)
        try:
            with w.send_lock:
                w.conn.send(("close", sid))
        except (OSError, ValueError):
            pass

    def _read(self, w: _Worker) -> None:
        while True:
            try:
                _, sid, reply, close = w.conn.recv()
            except (EOFError, OSError):
                w.dead = True  # no new session goes to it
                break
            fut = w.pending.pop(sid, None)
            if fut is not None:
                self.loop.call_soon_threadsafe(_set, fut, (reply, close))
        gone = (encode(Error("$", "internal error: the worker process is gone", fatal=True)), True)
        for sid in list(w.pending):
            fut = w.pending.pop(sid, None)
            if fut is not None:
                self.loop.call_soon_threadsafe(_set, fut, gone)

    def shutdown(self) -> None:
        for w in self.workers:
            try:
                with w.send_lock:
                    w.conn.send(None)
            except (OSError, ValueError):
                pass
        for w in self.workers:
            w.proc.join(5.0)
            if w.proc.is_alive():
                w.proc.kill()
                w.proc.join(5.0)
            w.conn.close()


def _worker_main(conn: Any, scenario: Scenario, policy: str | Path, config: ServerConfig) -> None:
    """A worker process of `_InProcesses`: its sessions' Connections, frames run in its own thread pool."""
    import signal
    from dataclasses import replace

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the server process; it stops the workers
    try:
        server = DecisionServer(scenario, policy, replace(config, processes=0))
    except BaseException as exc:
        conn.send(("failed", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready",))
    pool = ThreadPoolExecutor(max_workers=config.workers, thread_name_prefix="tprl-serve")
    sessions: dict[int, Connection] = {}
    lock = threading.Lock()

    def run(sid: int, line: bytes) -> None:
        c = sessions.get(sid)
        try:
            reply, close = c.handle(line) if c is not None else (
                encode(Error("$", "internal error: no such session", fatal=True)), True)
        except Exception as exc:  # (Connection.handle answers its own errors; this is the last resort)
            reply, close = encode(Error("$", f"internal error: {type(exc).__name__}: {exc}", fatal=True)), True
        with lock:
            conn.send(("reply", sid, reply, close))

    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            break
        if msg is None:
            break
        if msg[0] == "open":
            sessions[msg[1]] = Connection(server)
        elif msg[0] == "line":
            pool.submit(run, msg[1], msg[2])
        elif msg[0] == "close":
            sessions.pop(msg[1], None)
    pool.shutdown(wait=False, cancel_futures=True)


# -------------------------------------------------------------------------------------------------- server
class DecisionServer:
    """Serves `scenario` with `policy` (`rule`, `keep` or a RUN directory) on `config.host:config.port`.

    `run()` blocks (Ctrl-C or SIGTERM stops it); `ServerThread` runs one in the background (tests, the
    benchmark).
    """

    def __init__(self, scenario: Scenario, policy: PolicySpec = "rule", config: ServerConfig | None = None) -> None:
        self.scenario = scenario
        self.config = config or ServerConfig()
        self.policy_spec = policy
        self.make_policy, self.policy_name = make_policy_factory(policy, scenario)
        warm = Session(scenario, self.make_policy)  # builds the route geometry and corridor caches once, and:
        for vid, labeler in warm.book.labelers.items():  # the label tables (else built at a first frame)
            labeler.tables(warm.world.states[vid].geometry)
        mpc.warm_up()  # and the MPC's compiled kernels (else loaded at the first frame with an ego: 0.2-0.8 s)
        self.sessions = 0
        self.address: tuple[str, int] | None = None
        self._dispatch: _InThreads | _InProcesses | None = None
        self._server: asyncio.Server | None = None
        self._writers: set[asyncio.StreamWriter] = set()  # open connections (closed by `close`)

    async def start(self) -> tuple[str, int]:
        """Listen; returns the (host, port) bound (worker processes, if any, are up by then)."""
        loop = asyncio.get_running_loop()
        self._dispatch = _InProcesses(self, loop) if self.config.processes else _InThreads(self)
        try:
            self._server = await asyncio.start_server(self._client, self.config.host, self.config.port,
                                                      limit=self.config.max_frame_bytes)
        except BaseException:  # (a taken port): the worker processes must not outlive the failed start
            self._dispatch.shutdown()
            self._dispatch = None
            raise
        sock = self._server.sockets[0].getsockname()
        self.address = (str(sock[0]), int(sock[1]))
        return self.address

    async def serve_until(self, stop: asyncio.Event) -> None:
        if self._server is None:
            await self.start()
        try:
            await stop.wait()
        finally:
            await self.close()

    async def close(self) -> None:
        """Stop listening, drop every open connection, stop the workers."""
        if self._server is not None:
            self._server.close()
            for w in list(self._writers):
                w.transport.abort()  # (Server.wait_closed waits for open connections on Python >= 3.12)
            await self._server.wait_closed()
            self._server = None
        if self._dispatch is not None:
            self._dispatch.shutdown()
            self._dispatch = None

    def run(self, ready: Callable[[tuple[str, int]], None] | None = None) -> None:
        """Serve until SIGTERM (returns) or Ctrl-C (KeyboardInterrupt propagates), closing the sockets and worker
        processes either way."""

        async def main() -> None:
            stop = asyncio.Event()
            try:
                asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
            except (NotImplementedError, RuntimeError, ValueError):
                pass  # (no signal handlers on this platform or outside the main thread: Ctrl-C only)
            addr = await self.start()
            if ready is not None:
                ready(addr)
            try:
                await stop.wait()
            finally:
                await self.close()

        asyncio.run(main())

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        cfg = self.config
        self._writers.add(writer)
        try:
            if self.sessions >= cfg.max_sessions:
                await self._send(writer, encode(Error("$", f"server full ({cfg.max_sessions} sessions); try again "
                                                           "later", fatal=True)))
                return
            self.sessions += 1
            try:
                await self._serve(reader, writer)
            finally:
                self.sessions -= 1
        except asyncio.TimeoutError:
            writer.transport.abort()  # it stopped reading: drop what it did not take (close() would wait for it)
        except (ConnectionError, OSError):
            pass  # the client went away
        finally:
            self._writers.discard(writer)
            writer.close()
            try:
                await writer.wait_closed()
            except (ConnectionError, OSError):
                pass

    async def _send(self, writer: asyncio.StreamWriter, data: bytes) -> None:
        """Write one reply; a client that does not read it within the idle timeout (its receive buffer full) is
        disconnected (TimeoutError, handled by the caller)."""
        writer.write(data)
        await asyncio.wait_for(writer.drain(), self.config.idle_timeout)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        dispatch = self._dispatch
        assert dispatch is not None
        try:
            handle: Any = dispatch.open()
        except ConnectionError as exc:  # no live worker process left: say so before closing
            await self._send(writer, encode(Error("$", f"internal error: {exc}", fatal=True)))
            return
        try:
            await self._lines(reader, writer, dispatch, handle)
        finally:
            dispatch.release(handle)

    async def _lines(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, dispatch: Any,
                     handle: Any) -> None:
        cfg = self.config
        skipping = False  # the rest of an oversized line is being discarded
        while True:
            try:
                line = await asyncio.wait_for(reader.readuntil(b"\n"), cfg.idle_timeout)
            except asyncio.TimeoutError:
                await self._send(writer, encode(Error("$", f"no complete line for {cfg.idle_timeout:g} s: closing",
                                                      fatal=True)))
                return
            except asyncio.LimitOverrunError as exc:
                await reader.readexactly(exc.consumed)  # (buffered already: drop it and read on)
                if not skipping:
                    skipping = True
                    await self._send(writer, encode(Error("$", f"line longer than {cfg.max_frame_bytes} bytes: "
                                                               "skipped")))
                continue
            except asyncio.IncompleteReadError:
                return  # end of stream (a partial line without its newline is dropped)
            if skipping:  # the tail of the oversized line, up to its newline
                skipping = False
                continue
            if not line.strip():
                continue  # blank lines are allowed (keep-alives)
            reply, close = await dispatch.handle(handle, line)
            await self._send(writer, reply)
            if close:
                return


class ServerThread:
    """A `DecisionServer` on its own event loop in a background thread: `with ServerThread(...) as srv:` then
    connect to `srv.address`. For tests and the benchmark (the CLI runs the server in the main thread)."""

    def __init__(self, scenario: Scenario, policy: PolicySpec = "rule", config: ServerConfig | None = None) -> None:
        self.server = DecisionServer(scenario, policy, config)
        self._loop = asyncio.new_event_loop()
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._run, name="tprl-serve-loop", daemon=True)
        self._ready = threading.Event()
        self._error: BaseException | None = None

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)

        async def main() -> None:
            self._stop = asyncio.Event()
            try:
                await self.server.start()
            except BaseException as exc:
                self._error = exc
                self._ready.set()
                return
            self._ready.set()
            await self.server.serve_until(self._stop)

        self._loop.run_until_complete(main())
        self._loop.close()

    @property
    def address(self) -> tuple[str, int]:
        assert self.server.address is not None
        return self.server.address

    def start(self) -> ServerThread:
        self._thread.start()
        self._ready.wait(300.0)
        if self._error is not None:
            raise self._error
        return self

    def stop(self) -> None:
        if self._thread.is_alive() and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
            self._thread.join(10.0)

    def __enter__(self) -> ServerThread:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()
