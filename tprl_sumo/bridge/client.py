"""A Python client of the decision server (`tprl serve`): `ServeClient` speaks the protocol with the typed
messages of `bridge.protocol` over a blocking socket (tests and `tprl bench serve` use it; docs/bridge.md shows a
standalone client that drives SUMO through traci).
"""

from __future__ import annotations

import socket
from typing import Any

from tprl_sumo.bridge.protocol import (
    PROTOCOL_VERSION,
    Bye,
    Control,
    Error,
    Goodbye,
    Hello,
    Step,
    VehicleIn,
    Welcome,
    decode_server,
    encode,
)

__all__ = ["ServeClient", "ServerError"]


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
        try:
            reply = self.request(Hello(protocol=PROTOCOL_VERSION, token=token, client=name))
            if not isinstance(reply, Welcome):
                raise RuntimeError(f"expected a welcome, got {reply!r}")
        except BaseException:  # refused (full, token, protocol) or gone: do not leak the socket
            self.file.close()
            self.sock.close()
            raise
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
