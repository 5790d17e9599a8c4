"""Stopping a process cleanly: SIGTERM and SIGINT become one Stop exception in the main thread."""

from __future__ import annotations

import os
import signal
import threading
from types import CodeType

# Code of the functions a signal must not interrupt (defers_signals): zenoh runs them, and an exception
# raised in them ends in zenoh's "callback error" line, lost.
_DEFERRING: set[CodeType] = set()
RESEND_S = 0.005  # s after which a deferred signal is sent again


class Stop(BaseException):
    """Raised in the main thread on SIGINT/SIGTERM so that sessions close and checkpoints are written.

    A BaseException, like KeyboardInterrupt: no `except Exception` on the way (a decoder's, say) may swallow it.
    """


def install_signal_handlers() -> None:
    """The first SIGTERM or SIGINT raises Stop in the main thread; later ones are ignored.

    So the clean-up the first one started (closing sessions, saving checkpoints) is never cut short.
    """
    raised = []

    def handler(signum, frame):
        if raised:
            return
        f = frame
        while f is not None:
            if f.f_code in _DEFERRING:  # in a zenoh callback: the same signal again once it has returned
                threading.Timer(RESEND_S, os.kill, (os.getpid(), signum)).start()
                return
            f = f.f_back
        raised.append(signum)
        raise Stop(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def defers_signals(fn):
    """Mark fn as one that SIGTERM or SIGINT never interrupts: Stop comes once it has returned.

    For zenoh callbacks: a put to a key that a subscriber of the same session matches runs that
    subscriber's callback in the putting thread, which may be the main thread (a node group).
    """
    _DEFERRING.add(fn.__code__)
    return fn
