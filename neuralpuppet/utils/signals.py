"""Stopping a long job between two of its steps, so that nothing is lost.

``timeout``, ``docker stop`` and ``kill`` send SIGTERM, Ctrl-C sends SIGINT. Inside
:func:`stop_between_steps` either one only asks the loop to stop: the loop finishes the step
it is in, writes its checkpoint and raises :class:`KeyboardInterrupt`, so at most that one
step's work is redone on ``--resume``. A second signal stops at once.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from typing import Iterator


class StopRequest:
    """Falsy until a stop was asked for; then ``name`` is the signal's name."""

    def __init__(self) -> None:
        self.name: str | None = None

    def __bool__(self) -> bool:
        return self.name is not None


@contextlib.contextmanager
def stop_between_steps() -> Iterator[StopRequest]:
    """SIGINT and SIGTERM set the yielded :class:`StopRequest` instead of stopping the process.

    Outside the main thread (a job of the server) signals cannot be caught: the request then
    stays false and nothing changes.
    """
    stop = StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def ask(signum, frame) -> None:
        if stop:
            raise KeyboardInterrupt
        stop.name = signal.Signals(signum).name
        print(f"\n{stop.name}: stopping after this step, with a checkpoint (send it again to stop at once)",
              file=sys.stderr, flush=True)

    previous = {s: signal.signal(s, ask) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
