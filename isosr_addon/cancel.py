"""Ctrl-C at the points where Python cannot take it: held for a block, raised at its end (stdlib only, so the
CLI can import it before numpy and numba)."""
from __future__ import annotations

import signal
import sys
import threading
from contextlib import contextmanager


@contextmanager
def sigint_deferred():
    """Hold a Ctrl-C that arrives inside the block and raise it at its end (main thread only; elsewhere a
    no-op, as Python delivers signals to the main thread alone, and where the handler is not Python's, as in an
    embedding host). Where it is needed: Thread.start() interrupted half-way leaves a thread that may run yet
    cannot be joined; an import of a C extension (numpy, numba) interrupted fails as an ImportError, or a bare
    `except:` in it swallows the Ctrl-C."""
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGINT) is None:
        yield
        return
    caught = []
    previous = signal.signal(signal.SIGINT, lambda signum, stack: caught.append(stack))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if caught and callable(previous):
            previous(signal.SIGINT, caught[0])
        elif caught and previous == signal.SIG_DFL:
            raise KeyboardInterrupt


class GracefulStop:
    """Ctrl-C as a request to stop between frames: the first sets `requested` and says so on stderr, and the frame
    in progress is finished and written; a second raises KeyboardInterrupt at once. Only where Python's own
    handler is in place in the main thread (a background job that ignores SIGINT keeps ignoring it). Besides the
    whole last frame, this keeps the first Ctrl-C out of numba's compile and cache-load callbacks, which swallow
    an exception raised in them (llvmlite's ctypes callbacks), so the render went on."""

    MESSAGE = "\nisosr: stopping after the frame in progress (Ctrl-C again to stop at once)"

    def __init__(self):
        self.requested = False
        self._previous = None

    def __enter__(self):
        if threading.current_thread() is threading.main_thread() and \
                signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum, stack):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print(self.MESSAGE, file=sys.stderr, flush=True)

    def check(self) -> None:
        """Raise the requested stop (KeyboardInterrupt, as a Ctrl-C), if any."""
        if self.requested:
            raise KeyboardInterrupt

    def release(self) -> None:
        """Back to Python's handler (a Ctrl-C raises at once), after check(): for work that is not a loop of
        frames asking `requested`."""
        self.check()
        self.__exit__()

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None
        return False
