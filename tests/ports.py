"""Loopback ports for the tests' processes: one helper, a clash retried on another port.

A port is drawn at random below Linux's ephemeral range (32768-60999), so no outgoing
connection is ever given it meanwhile, and concurrent test runs draw different ones. A process
that finds its port taken raises :class:`PortTaken` (see :func:`taken`); :func:`on_a_free_port`
then starts it again on another. Nothing is bound and closed to "find" a free port (another
process may take it between the close and the listen); :func:`closed_port` is a port that
nobody listens on, for the tests of what a client does when nothing answers.
"""

from __future__ import annotations

import random
import socket
from collections.abc import Callable
from typing import TypeVar

__all__ = ["PortTaken", "random_port", "on_a_free_port", "taken", "closed_port"]

T = TypeVar("T")
_PORTS = random.Random()  # seeded from the OS: concurrent test runs draw different ports


class PortTaken(RuntimeError):
    """The process could not listen: its endpoint is taken."""


def random_port() -> int:
    """A random loopback port below the kernel's ephemeral range."""
    return _PORTS.randrange(20000, 32000)


def taken(stderr: str) -> bool:
    """Whether a process's stderr says its endpoint was taken."""
    # the OS's words only: "in use" alone is also how a daemon refuses a results folder another holds
    return "address already in use" in stderr.lower()


def on_a_free_port(start: Callable[[int], T], ports=None, attempts: int = 10) -> T:
    """``start(port)`` on a random port, and again on another while it raises :class:`PortTaken`."""
    ports = iter(ports) if ports is not None else iter(random_port, None)
    tried = []
    for _ in range(attempts):
        port = next(ports)
        try:
            return start(port)
        except PortTaken:
            tried.append(port)
    raise AssertionError(f"every port tried was taken: {tried}")


def closed_port(attempts: int = 20) -> int:
    """A random port nobody listens on now (a connection to it is refused)."""
    for _ in range(attempts):
        port = random_port()
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.settimeout(1.0)
            if s.connect_ex(("127.0.0.1", port)) != 0:
                return port
    raise AssertionError("no closed port found")
