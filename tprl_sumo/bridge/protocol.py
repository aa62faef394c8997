"""The decision server's wire protocol (docs/bridge.md, "Decision server"): JSON Lines over TCP, one JSON object
per line (UTF-8, ending in a newline), each with a `type`.

Client -> server: `hello` (first, once: the protocol version and the optional shared token), then one `step` per
simulation step (the time and every present vehicle's front bumper x, y [m] in the net's frame and speed [m/s]),
finally `bye`. Server -> client: `welcome`, one `control` per `step` (per ego: the command and its outcome, the
pose for the next step and how to give it to SUMO, the MPC's steering and acceleration, the emergency brake, the
active plan and the rule verdicts), `goodbye`, or an `error` naming the field (`$.vehicles[2].speed`).

Messages are msgspec Structs: decoding validates types, required fields and ranges in one pass (NaN, infinities
and absurd magnitudes fail the range checks), and encoding is a few microseconds.
"""

from __future__ import annotations

import json
import math
import re
from typing import Annotated, Any

import msgspec

__all__ = [
    "PROTOCOL_VERSION", "MAX_FRAME_BYTES", "IDLE_TIMEOUT_S", "MAX_VEHICLES", "ProtocolError",
    "Hello", "VehicleIn", "Step", "Bye", "ClientMessage",
    "Welcome", "VehicleInfo", "Pose", "SumoMove", "Plan", "Rules", "EgoControl", "Control", "Goodbye", "Error",
    "ServerMessage", "decode_client", "decode_server", "encode",
]

PROTOCOL_VERSION = 1
#: [bytes] the longest line the server reads (a frame of 512 vehicles is ~60 kB); longer ones get an error
MAX_FRAME_BYTES = 1 << 20
#: [s] a client that sends no complete line for this long is sent an error and disconnected
IDLE_TIMEOUT_S = 30.0
#: vehicles in one step frame
MAX_VEHICLES = 512

# ranges: anything outside (NaN and +-inf included) is an error naming the field
Coordinate = Annotated[float, msgspec.Meta(ge=-1e7, le=1e7, description="[m] net frame")]
Speed = Annotated[float, msgspec.Meta(ge=-100.0, le=200.0, description="[m/s]")]
Accel = Annotated[float, msgspec.Meta(ge=-200.0, le=200.0, description="[m/s^2]")]
Heading = Annotated[float, msgspec.Meta(ge=-100.0, le=100.0, description="[rad] CCW from +x")]
Time = Annotated[float, msgspec.Meta(ge=0.0, le=1e8, description="[s] simulation time")]
VehicleId = Annotated[str, msgspec.Meta(min_length=1, max_length=128)]
Token = Annotated[str, msgspec.Meta(max_length=1024)]


class ProtocolError(ValueError):
    """A line that is not a valid client message: `field` is its JSON path (`$` for the whole line)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


# ------------------------------------------------------------------------------------------ client -> server
class Hello(msgspec.Struct, tag="hello", tag_field="type", forbid_unknown_fields=True):
    """Opens a session: the protocol version the client speaks, the server's shared token if it has one."""

    protocol: int
    token: Token | None = None
    client: Annotated[str, msgspec.Meta(max_length=256)] = ""
    #: False (default): each ego's driver integrates its own vehicle model from the pose it sent (as in SUMO runs,
    #: which apply that pose exactly); True: the pose the client reports replaces the model's state every step (a
    #: real vehicle, which does not end exactly where it was sent)
    closed_loop: bool = False


class VehicleIn(msgspec.Struct, forbid_unknown_fields=True):
    """One present vehicle: front-bumper centre x, y [m] (SUMO's position) in the net's frame, speed [m/s];
    accel [m/s^2] (default: from the speeds); psi [rad, CCW from +x] (default: the route's tangent; required for
    an ego the server drives: the pose the client applied)."""

    id: VehicleId
    x: Coordinate
    y: Coordinate
    speed: Speed
    accel: Accel | None = None
    psi: Heading | None = None


class Step(msgspec.Struct, tag="step", tag_field="type", forbid_unknown_fields=True):
    """One simulation step: its time [s] and every present vehicle (absent ones have not departed or arrived)."""

    time: Time
    vehicles: Annotated[list[VehicleIn], msgspec.Meta(max_length=MAX_VEHICLES)]


class Bye(msgspec.Struct, tag="bye", tag_field="type", forbid_unknown_fields=True):
    """Ends the session (the server answers `goodbye` with the drivers' counters and closes)."""


ClientMessage = Hello | Step | Bye


# ------------------------------------------------------------------------------------------ server -> client
class VehicleInfo(msgspec.Struct):
    id: str
    role: str
    length: float  # [m]
    width: float  # [m]
    route: list[str]
    loop: bool


class Welcome(msgspec.Struct, tag="welcome", tag_field="type"):
    """The session is open: what the server runs and the limits it enforces."""

    protocol: int
    scenario: str
    net: str
    step_length: float  # [s] frames must be this far apart in time
    seed: int
    policy: str
    egos: list[str]
    vehicles: list[VehicleInfo]
    max_frame_bytes: int
    idle_timeout_s: float


class Pose(msgspec.Struct):
    """An ego's pose after the coming step: front-bumper centre x, y [m], heading psi [rad], speed [m/s]."""

    x: float
    y: float
    psi: float
    speed: float


class SumoMove(msgspec.Struct):
    """The pose as the World gives it to SUMO: `vehicle.moveToXY(id, edge, lane, x, y, angle, keep_route,
    match_range)` then `vehicle.setPreviousSpeed(id, previous_speed)` (x, y moved onto the hinted lane by at most
    a few millimetres; angle in SUMO's degrees, clockwise from north). `route_pos`: where the lane's edge is in
    the vehicle's route (one lap): a loop's SUMO route window starts there (docs/bridge.md)."""

    edge: str
    lane: int
    x: float
    y: float
    angle: float
    keep_route: int
    match_range: float
    previous_speed: float
    route_pos: int


class Plan(msgspec.Struct):
    """The executing lane change (REAR-AXLE poses, absolute time [s]); `id` counts this session's plans."""

    id: int
    target_lane: int
    t: list[float]
    x: list[float]
    y: list[float]
    psi: list[float]
    v: list[float]


class Rules(msgspec.Struct):
    """The rule verdicts of the state this frame reported: the rules violated, the rule reward, the labels."""

    violated: list[str]
    reward: float
    labels: dict[str, bool]


class EgoControl(msgspec.Struct):
    """One ego's answer. `command` is what the policy chose this step (stay / left / right); `accepted` and
    `reason` its outcome (an Outcome or a Refusal text). `steer` [rad] and `accel` [m/s^2] are the inputs applied
    over the coming step (the MPC's, or full braking when `emergency_brake`)."""

    id: str
    command: str
    accepted: bool
    reason: str
    pose: Pose
    sumo: SumoMove
    steer: float
    accel: float
    emergency_brake: bool
    brake_reason: str
    executing: bool
    lane: int
    laps: int
    plan: Plan | None
    rules: Rules | None


class Control(msgspec.Struct, tag="control", tag_field="type"):
    time: float
    egos: list[EgoControl]


class Goodbye(msgspec.Struct, tag="goodbye", tag_field="type"):
    steps: int
    drivers: dict[str, Any]


class Error(msgspec.Struct, tag="error", tag_field="type"):
    """A refused line: `field` is the JSON path of the culprit (`$` = the line), `fatal`: the server closes the
    connection after it (else the session goes on as if the line had not been sent)."""

    field: str
    message: str
    fatal: bool = False


ServerMessage = Welcome | Control | Goodbye | Error

_client = msgspec.json.Decoder(ClientMessage)
_server = msgspec.json.Decoder(ServerMessage)
_encoder = msgspec.json.Encoder()
_AT = re.compile(r" - at `(\$[^`]*)`$")
_MISSING = re.compile(r"^Object (?:missing required|contains unknown) field `([^`]*)`")


def _path(err: msgspec.ValidationError) -> tuple[str, str]:
    """(JSON path, message) of a msgspec validation error."""
    text = str(err)
    m = _AT.search(text)
    path = m.group(1) if m else "$"
    msg = text[: m.start()] if m else text
    missing = _MISSING.match(msg)
    if missing:
        path = f"{path}.{missing.group(1)}"
    return path, msg


def decode_client(line: bytes) -> Hello | Step | Bye:
    """A client line -> its message; `ProtocolError` naming the field otherwise. Lines with NaN or Infinity
    literals (what Python's json writes for non-finite floats) are read by the standard library and then
    validated, so the error names the field rather than a byte offset."""
    try:
        return _client.decode(line)
    except msgspec.ValidationError as exc:
        raise ProtocolError(*_path(exc)) from None
    except msgspec.DecodeError as exc:
        first = str(exc)
    try:
        obj = json.loads(line)
    except (ValueError, RecursionError):  # (UnicodeDecodeError and JSONDecodeError are ValueErrors)
        raise ProtocolError("$", f"not a JSON object on one line: {first}") from None
    try:
        return msgspec.convert(obj, ClientMessage)
    except msgspec.ValidationError as exc:
        path, msg = _path(exc)
        value = _at(obj, path)
        if isinstance(value, float) and not math.isfinite(value):
            msg = f"must be a finite number (got {value!r})"
        raise ProtocolError(path, msg) from None


_STEP = re.compile(r"\.([^.\[]+)|\[(\d+)\]")


def _at(obj: Any, path: str) -> Any:
    """The value at a JSON path `$.a[0].b` of a decoded object (None when it is not there)."""
    for key, index in _STEP.findall(path[1:]):
        try:
            obj = obj[int(index)] if index else obj[key]
        except (KeyError, IndexError, TypeError):
            return None
    return obj


def decode_server(line: bytes) -> Welcome | Control | Goodbye | Error:
    """A server line -> its message (for clients written in Python, tests and the benchmark)."""
    return _server.decode(line)


def encode(msg: Any) -> bytes:
    """One message as a JSON line (newline included)."""
    return _encoder.encode(msg) + b"\n"
