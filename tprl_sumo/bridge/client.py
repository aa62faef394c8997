"""A Python client of the decision server (`tprl serve`): `ServeClient` speaks the protocol over a blocking
socket; `RemoteEgos` drives a SUMO run's egos through a server (a `sim.world.World`, any backend, with
`RemoteEgos.drivers()` as its ego drivers and the object itself as a listener). Tests, `tprl bench serve` and
the parity check use them; docs/bridge.md shows a standalone client on plain traci.
"""

from __future__ import annotations

import socket
from typing import Any

from tprl_sumo.bridge.protocol import (
    PROTOCOL_VERSION,
    Bye,
    Control,
    EgoControl,
    Error,
    Goodbye,
    Hello,
    Step,
    VehicleIn,
    Welcome,
    decode_server,
    encode,
)
from tprl_sumo.sim.world import BumperPose, World

__all__ = ["ServeClient", "ServerError", "RemoteEgos"]


class ServerError(RuntimeError):
    """The server answered with an `error` message."""

    def __init__(self, err: Error) -> None:
        super().__init__(f"{err.field}: {err.message}" + (" (fatal)" if err.fatal else ""))
        self.error = err


class ServeClient:
    """One session with a decision server at (host, port): `hello` on connect, `step(time, vehicles)` per
    simulation step, `close()` (bye). `timeout` [s] bounds every reply."""

    def __init__(self, host: str, port: int, token: str | None = None, timeout: float = 30.0,
                 name: str = "tprl_sumo.bridge.client") -> None:
        self.sock = socket.create_connection((host, port), timeout=timeout)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.file = self.sock.makefile("rb")
        reply = self.request(Hello(protocol=PROTOCOL_VERSION, token=token, client=name))
        if not isinstance(reply, Welcome):
            raise RuntimeError(f"expected a welcome, got {reply!r}")
        self.welcome = reply

    def send_raw(self, line: bytes) -> Any:
        """Send one line as it is (newline added if missing) and return the decoded reply."""
        self.sock.sendall(line if line.endswith(b"\n") else line + b"\n")
        return self.receive()

    def receive(self) -> Any:
        line = self.file.readline()
        if not line:
            raise ConnectionError("the server closed the connection")
        return decode_server(line)

    def request(self, msg: Any) -> Any:
        """Send a message; return the reply (an `error` reply raises `ServerError`)."""
        reply = self.send_raw(encode(msg))
        if isinstance(reply, Error):
            raise ServerError(reply)
        return reply

    def step(self, time: float, vehicles: list[VehicleIn]) -> Control:
        """One frame: simulation time [s] and the present vehicles; the control reply."""
        reply = self.request(Step(time=time, vehicles=vehicles))
        assert isinstance(reply, Control)
        return reply

    def close(self) -> Goodbye | None:
        """Say bye (returns the goodbye with the drivers' counters) and close the socket."""
        try:
            reply = self.request(Bye())
            return reply if isinstance(reply, Goodbye) else None
        except (OSError, ServerError):
            return None
        finally:
            self.file.close()
            self.sock.close()

    def __enter__(self) -> ServeClient:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class _Proxy:
    """An ego driver that plays the pose the server sent for it (SUMO's own control of it off)."""

    def __init__(self, owner: RemoteEgos, vid: str) -> None:
        self.owner, self.vid, self.name = owner, vid, "remote"

    def attach(self, world: World, vid: str) -> None:
        world.take_control(vid)

    def control(self, world: World, vid: str) -> BumperPose | None:
        return self.owner.poses.get(vid)


class RemoteEgos:
    """Drives a World's egos through a decision server: after every simulation step (as a World listener) it
    sends the frame of SUMO's readings (front bumper position, speed, acceleration of every present vehicle;
    for an ego the server drives, the pose it applied) and keeps the replies; the ego drivers play the poses.

        remote = RemoteEgos(client)
        world = World(scenario, remote.drivers(scenario), backend="traci")
        world.listeners.append(remote)
    """

    def __init__(self, client: ServeClient) -> None:
        self.client = client
        self.poses: dict[str, BumperPose] = {}
        self.replies: list[Control] = []

    def drivers(self, scenario: Any) -> dict[str, Any]:
        return {v.id: _Proxy(self, v.id) for v in scenario.egos}

    def __call__(self, world: World) -> None:
        tv = world.traci.vehicle
        vehicles = []
        for vid, st in world.states.items():
            if not st.present:
                continue
            pose = self.poses.get(vid)
            if pose is not None:  # the pose we applied (SUMO may have nudged it by millimetres onto its lane)
                vehicles.append(VehicleIn(vid, pose.x, pose.y, pose.speed, psi=pose.psi))
            else:
                x, y = tv.getPosition(vid)
                vehicles.append(VehicleIn(vid, x, y, tv.getSpeed(vid), accel=tv.getAcceleration(vid)))
        reply = self.client.step(world.time, vehicles)
        self.replies.append(reply)
        for ego in reply.egos:
            self.poses[ego.id] = BumperPose(ego.pose.x, ego.pose.y, ego.pose.psi, ego.pose.speed)

    def commands(self) -> list[tuple[float, EgoControl]]:
        """(time, ego reply) of every step at which a policy asked for a lane change."""
        return [(r.time, e) for r in self.replies for e in r.egos if e.command != "stay"]
