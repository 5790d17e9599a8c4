"""Stopping a process cleanly: SIGTERM and SIGINT become one Stop exception in the main thread."""

from __future__ import annotations

import signal


class Stop(BaseException):
    """Raised in the main thread on SIGINT/SIGTERM so that sessions close and checkpoints are written.

    A BaseException, like KeyboardInterrupt: no `except Exception` on the way (a decoder's, say) may swallow it.
    """


def install_signal_handlers() -> None:
    """The first SIGTERM or SIGINT raises Stop in the main thread; later ones are ignored.

    So the clean-up the first one started (closing sessions, saving checkpoints) is never cut short.
    """
    raised = []

    def handler(signum, frame):  # noqa: ARG001
        if not raised:
            raised.append(signum)
            raise Stop(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
