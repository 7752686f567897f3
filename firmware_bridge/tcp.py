"""TCP socket options of the remote CAN transport, shared by its client (``transport``) and its
server (``remote_hub``)."""

from __future__ import annotations

import contextlib
import socket

__all__ = ["no_delay"]


def no_delay(sock: socket.socket) -> None:
    """Send each frame at once (TCP_NODELAY): Nagle's algorithm would hold a small write back
    until the previous one is acknowledged, and a cycle is several small writes."""
    with contextlib.suppress(OSError, AttributeError):
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
