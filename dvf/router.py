"""`dvf router`: a Zenoh router in a Python session, for client-mode deployments (compose, many hosts)."""

from __future__ import annotations

import threading

from dvf.service import Stop, install_signal_handlers
from dvf.transport import TransportConfig, open_session


def main(tc: TransportConfig) -> int:
    """Route for the clients of a grid until SIGTERM/SIGINT; returns an exit code."""
    install_signal_handlers()
    session = open_session(TransportConfig(mode="router", listen=tc.listen or ("tcp/0.0.0.0:7447",),
                                           connect=tc.connect, lease_ms=tc.lease_ms,
                                           config_file=tc.config_file))
    print(f"dvf router: routing on {', '.join(tc.listen or ('tcp/0.0.0.0:7447',))}", flush=True)
    try:
        threading.Event().wait()
    except Stop:
        return 0
    finally:
        session.close()
    return 0
