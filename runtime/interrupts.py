"""SIGINT and SIGTERM as exceptions in the main thread, and never lost.

A signal handler raises where the main thread happens to be; when that is a ``__del__``
or a callback whose exceptions Python ignores, the exception vanishes. So the handler
also records the signal, and :func:`raise_if_pending` (called before an output is moved
into place and when a command returns) raises it again.
"""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Iterator


class Terminated(BaseException):
    """SIGTERM: raised like KeyboardInterrupt so that ``finally`` blocks (venting the
    valves, removing a stage) run."""


_pending: list[int] = []
_depth = [0]  # nesting of handled(): the outermost installs and clears


def _handler(signum, frame) -> None:
    _pending.append(signum)
    raise KeyboardInterrupt if signum == signal.SIGINT else Terminated


def raise_if_pending() -> None:
    """Raise the exception of a signal received since :func:`handled` began, if any."""
    if _pending:
        raise KeyboardInterrupt if _pending[0] == signal.SIGINT else Terminated


def received() -> int | None:
    """The first signal received since :func:`handled` began, or None."""
    return _pending[0] if _pending else None


@contextlib.contextmanager
def handled() -> Iterator[None]:
    """Install the handlers for the block (main thread only; elsewhere a no-op). Nested
    blocks share the outermost one's handlers and record."""
    previous = {}
    if _depth[0] == 0:
        _pending.clear()
        for s in (signal.SIGINT, signal.SIGTERM):
            try:
                if signal.getsignal(s) is not signal.SIG_IGN:  # ignored by the parent: stays
                    previous[s] = signal.signal(s, _handler)
            except ValueError:  # not the main thread (a test calling main() from a thread)
                break
    _depth[0] += 1
    try:
        yield
    finally:
        _depth[0] -= 1
        for s, h in previous.items():
            signal.signal(s, h)
