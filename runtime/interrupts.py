"""SIGINT and SIGTERM as exceptions in the main thread, and never lost.

A signal handler raises where the main thread happens to be; when that is a ``__del__``
or a callback whose exceptions Python ignores (jax's garbage-collection callback, seen
here), the exception vanishes, with a traceback printed through ``sys.unraisablehook``.
So the handler also records the signal, :func:`raise_if_pending` (called before an output
is moved into place and when a command returns) raises it again, and while the handlers
are installed the unraisable report of an interrupt that is recorded is dropped: the
command still ends with its one line.
"""

from __future__ import annotations

import contextlib
import signal
import sys
from collections.abc import Iterator


class Terminated(BaseException):
    """SIGTERM: raised like KeyboardInterrupt so that ``finally`` blocks (venting the
    valves, removing a stage) run."""


_pending: list[int] = []
_depth = [0]  # nesting of handled(): the outermost installs and clears


def _handler(signum, frame) -> None:
    _pending.append(signum)
    raise KeyboardInterrupt if signum == signal.SIGINT else Terminated


def _unraisable(previous):
    def hook(unraisable) -> None:
        if _pending and isinstance(unraisable.exc_value, KeyboardInterrupt | Terminated):
            return  # recorded: raise_if_pending raises it where it can be handled
        previous(unraisable)

    return hook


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
    hook = None
    if _depth[0] == 0:
        _pending.clear()
        hook = sys.unraisablehook
        sys.unraisablehook = _unraisable(hook)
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
        if hook is not None:
            sys.unraisablehook = hook
