"""Free loopback tcp ports for the tcp bus tests (the bus uses a port P and P + 1)."""

from __future__ import annotations

import socket


def free_pair() -> int:
    """A port P such that P and P + 1 are both free on 127.0.0.1 (at the time of the call)."""
    for _ in range(50):
        with socket.socket() as a:
            a.bind(("127.0.0.1", 0))
            port = a.getsockname()[1]
        if port >= 65534:
            continue
        with socket.socket() as b:
            try:
                b.bind(("127.0.0.1", port + 1))
                return port
            except OSError:
                continue
    raise RuntimeError("no free port pair")
