"""Free loopback ports for tests that start real processes (``bench/`` takes its ports from here too)."""

from __future__ import annotations

import socket

__all__ = ["free_base"]


def free_base(n: int) -> int:
    """A base port with ``n`` consecutive free UDP ports on 127.0.0.1."""
    for _ in range(200):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            base = s.getsockname()[1]
        if base + n > 65535:
            continue
        socks: list[socket.socket] = []
        try:
            for k in range(n):
                t = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(t)
                t.bind(("127.0.0.1", base + k))
            return base
        except OSError:
            continue
        finally:
            for t in socks:
                t.close()
    raise RuntimeError("no free block of UDP ports")
