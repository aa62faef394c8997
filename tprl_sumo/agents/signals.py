"""Signals during training: SIGTERM acts like Ctrl-C, a metrics row and its checkpoint are written with both
held, and env worker processes ignore SIGINT (so Ctrl-C reaches only the trainer, which closes them)."""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator

__all__ = ["ignore_sigint", "termination_as_interrupt", "deferred_interrupts", "workers_ignore_sigint"]


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextlib.contextmanager
def termination_as_interrupt() -> Iterator[None]:
    """SIGTERM raises KeyboardInterrupt like Ctrl-C, so both leave the run resumable."""
    if not _main_thread():
        yield
        return

    def handler(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


@contextlib.contextmanager
def deferred_interrupts() -> Iterator[None]:
    """Hold SIGINT/SIGTERM while a metrics row + checkpoint are written; re-raise afterwards."""
    if not _main_thread():
        yield
        return
    got: list[int] = []

    def handler(signum, frame):
        got.append(signum)

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if got:
            raise KeyboardInterrupt(f"signal {got[0]}")


@contextlib.contextmanager
def workers_ignore_sigint() -> Iterator[None]:
    """Start env worker processes with SIGINT ignored (inherited across spawn), so Ctrl-C reaches only the
    trainer, which then shuts the workers down in order."""
    if not _main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


def ignore_sigint() -> None:
    """In a worker process: Ctrl-C belongs to the trainer, which stops the workers itself."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
