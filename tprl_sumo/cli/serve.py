"""`tprl serve`: the decision server (policy -> hybrid A* -> MPC -> emergency brake, and the rule verdicts) for
another simulator or a car's computer over TCP (tprl_sumo.bridge.server; protocol in docs/bridge.md)."""

from __future__ import annotations

import argparse
import ipaddress
import sys
from pathlib import Path

from tprl_sumo.cli.argtypes import int_at_least, positive_float
from tprl_sumo.errors import UserError

__all__ = ["register"]


def _token(args: argparse.Namespace) -> str | None:
    if args.token is not None and args.token_file is not None:
        raise UserError("--token and --token-file: give one of them")
    if args.token_file is None:
        return args.token
    try:
        token = args.token_file.read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"--token-file {args.token_file}: cannot read it ({exc})") from None
    if not token:
        raise UserError(f"--token-file {args.token_file}: the file is empty (expected the shared token)")
    return token


def _loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def cmd_serve(args: argparse.Namespace) -> int:
    from tprl_sumo import scenario
    from tprl_sumo.bridge.server import DecisionServer, ServerConfig

    sc = scenario.load(args.scenario)
    config = ServerConfig(host=args.host, port=args.port, token=_token(args), idle_timeout=args.idle_timeout,
                          max_frame_bytes=args.max_frame_bytes, max_sessions=args.max_sessions,
                          workers=args.workers, processes=args.processes)
    policy = args.policy if args.policy in ("rule", "keep") else Path(args.policy)
    server = DecisionServer(sc, policy, config)
    if not _loopback(args.host) and config.token is None:
        print(f"tprl serve: warning: listening on {args.host} without a token: anyone who can reach the port "
              "can drive a session (use --token-file)", file=sys.stderr)

    def ready(addr: tuple[str, int]) -> None:
        print(f"serving {sc.name} on {addr[0]}:{addr[1]} (policy {server.policy_name}, step "
              f"{sc.step_length:g} s, protocol 1; Ctrl-C or SIGTERM stops)", flush=True)

    try:
        server.run(ready)
    except OSError as exc:
        raise UserError(f"--host {args.host} --port {args.port}: cannot listen there ({exc.strerror or exc})") \
            from None
    print("tprl serve: stopped (SIGTERM)", file=sys.stderr)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add `serve` to the `tprl` subparsers."""
    p = sub.add_parser("serve", help="the decision server: the stack behind a TCP protocol (docs/bridge.md)",
                       description="Serve the policy -> hybrid A* -> MPC -> emergency brake stack and the rule "
                                   "verdicts over TCP: one session per connection (protocol in docs/bridge.md).")
    p.add_argument("--scenario", required=True, help="a scenario file or a built-in scenario name")
    p.add_argument("--policy", default="rule",
                   help="rule (default), keep, or a `tprl train` run directory / policy file")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: loopback only)")
    p.add_argument("--port", type=int_at_least(0, 65536), default=7878, help="TCP port (0: a free one; default 7878)")
    p.add_argument("--token", default=None, help="a shared token every hello must carry (visible in `ps`; prefer "
                                                 "--token-file)")
    p.add_argument("--token-file", type=Path, default=None, dest="token_file",
                   help="a file holding the shared token")
    p.add_argument("--idle-timeout", type=positive_float, default=30.0, dest="idle_timeout",
                   help="[s] a client that sends no complete line for this long is disconnected (default 30)")
    p.add_argument("--max-frame-bytes", type=int_at_least(1024), default=1 << 20, dest="max_frame_bytes",
                   help="longest line read [bytes]; longer ones get an error (default 1048576)")
    p.add_argument("--max-sessions", type=int_at_least(1), default=64, dest="max_sessions",
                   help="concurrent sessions (default 64)")
    p.add_argument("--workers", type=int_at_least(1), default=8,
                   help="threads that run the sessions' frames (per worker process with --processes)")
    p.add_argument("--processes", type=int_at_least(0), default=0,
                   help="spread the sessions over this many worker processes, to use several cores (default 0: "
                        "threads of the server process)")
    p.set_defaults(func=cmd_serve)
