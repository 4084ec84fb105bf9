"""Errors raised on bad input (SPEC §8), and interrupts.

Every :class:`InputError` message is one line that names the file, line, key or field at fault;
the command line prints it and exits with status 2.

Interrupts (SPEC §8): :func:`handle_interrupts` installs handlers for SIGINT and SIGTERM that
record the signal and raise :class:`Interrupted` (a ``KeyboardInterrupt``) where the program is.
Inside a CasADi solve the exception does not survive as such: CasADi aborts the solve and
hands back a ``SystemError`` or ``RuntimeError`` (which the OCP may even report as a failed
solve). The signal stays recorded, so the next safe point (:func:`check_interrupt`, called by
the simulator every step and wherever a broad ``except`` could swallow it) raises
:class:`Interrupted` again, and the command line treats any exception raised while an interrupt
is pending as that interrupt. After the first signal the handlers only record: cleanup (removing
temporary files) is not cut short by a second Ctrl-C. :func:`deferred_interrupts` holds the
exception back over a few lines that must not be split (swapping an output folder in).
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType
from typing import Any

__all__ = [
    "InputError",
    "Interrupted",
    "check_interrupt",
    "deferred_interrupts",
    "handle_interrupts",
    "pending_interrupt",
]


class InputError(ValueError):
    """Bad input: a malformed file, an unknown key, a value out of range, a NaN command."""


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived; ``exit_code`` is 128 + the signal number (130, 143)."""

    def __init__(self, signum: int = signal.SIGINT) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


_pending: int | None = None
_deferred = 0


def pending_interrupt() -> int | None:
    """The signal number received (SIGINT, SIGTERM) since the handlers were installed, or None."""
    return _pending


def check_interrupt() -> None:
    """Raise :class:`Interrupted` if a signal is pending (a cheap global read)."""
    if _pending is not None:
        raise Interrupted(_pending)


def _handler(signum: int, frame: FrameType | None) -> None:
    global _pending
    first = _pending is None
    _pending = signum
    if first and _deferred == 0:
        raise Interrupted(signum)


@contextmanager
def handle_interrupts() -> Iterator[None]:
    """Handle SIGINT and SIGTERM as described in the module docstring, restoring the previous
    handlers on exit. Only in the main thread (elsewhere it does nothing)."""
    global _pending
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _pending = None
    old: dict[int, Any] = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        old[int(sig)] = signal.signal(sig, _handler)
    try:
        yield
    finally:
        for num, h in old.items():
            signal.signal(num, h)
        _pending = None


@contextmanager
def deferred_interrupts() -> Iterator[None]:
    """Record a signal arriving inside the block without raising; raise it at the end."""
    global _deferred
    _deferred += 1
    try:
        yield
    finally:
        _deferred -= 1
    if _deferred == 0:
        check_interrupt()
