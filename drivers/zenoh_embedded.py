"""The embedded default: a ``plant-sim serve`` process started on a free loopback port, always ended.

The child runs in its own session (a Ctrl-C at the terminal reaches the controller, which
ramps the outputs down through a still-running plant), exits by itself if its parent dies
(``--exit-with-parent``), and is ended by :meth:`EmbeddedPlant.stop` (SIGTERM, then SIGKILL)
from the driver's ``close`` and, failing that, at interpreter exit.
"""

from __future__ import annotations

import atexit
import collections
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import weakref
from collections.abc import Sequence

from drivers.base import DriverFault, DriverTimeout

log = logging.getLogger(__name__)

__all__ = ["READY", "free_port", "EmbeddedPlant"]

READY = ": ready: "  # what the plant prints on stderr once it serves
_running: weakref.WeakSet = weakref.WeakSet()


@atexit.register
def _stop_all() -> None:
    for p in list(_running):
        p.stop()


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class EmbeddedPlant:
    """One plant process for one driver.

    Parameters
    ----------
    args : ``plant-sim serve`` arguments other than ``--listen`` (model, name, clock, ...).
    name : the plant name (for messages).
    startup_timeout_s : how long the process may take to print its readiness line.
    attempts : ports tried when the one picked was taken in between.
    avoid_cpu : a core the plant must not run on (the loop's ``loop.cpu``): the process is kept on
        the others, so that its spinning thread never shares the loop's core.
    """

    def __init__(self, args: Sequence[str], name: str, startup_timeout_s: float = 30.0, attempts: int = 3,
                 avoid_cpu: int | None = None):
        self.args = list(args)
        self.name = name
        self.avoid_cpu = avoid_cpu
        self.startup_timeout_s = startup_timeout_s
        self.attempts = attempts
        self.proc: subprocess.Popen | None = None
        self.endpoint: str | None = None
        self._lines: collections.deque[str] = collections.deque(maxlen=12)
        self._ready = threading.Event()

    def start(self) -> str:
        """Start the plant; returns its endpoint once it says it serves."""
        for attempt in range(self.attempts):
            endpoint = f"tcp/127.0.0.1:{free_port()}"
            self._spawn(endpoint)
            deadline = time.monotonic() + self.startup_timeout_s
            while not self._ready.wait(0.02):
                if self.proc.poll() is not None:
                    break
                if time.monotonic() > deadline:
                    self.stop()
                    raise DriverTimeout(f"embedded plant {self.name!r} did not start serving within "
                                        f"{self.startup_timeout_s:g} s: {self.tail()}")
            if self._ready.is_set():
                self.endpoint = endpoint
                return endpoint
            self._reader.join(timeout=1.0)
            taken = "in use" in self.tail().lower()
            if not taken or attempt == self.attempts - 1:
                raise DriverFault(f"embedded plant {self.name!r} exited with code {self.proc.returncode} "
                                  f"before serving: {self.tail()}")
        raise AssertionError("unreachable")

    def _spawn(self, endpoint: str) -> None:
        self._ready.clear()
        self._lines.clear()
        cmd = [sys.executable, "-m", "plant_sim.sil.serve_cmd", *self.args, "--listen", endpoint,
               "--exit-with-parent"]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE, text=True, start_new_session=True)
        _running.add(self)
        _keep_off(self.proc.pid, self.avoid_cpu)
        self._reader = threading.Thread(target=self._read_stderr, args=(self.proc,), daemon=True,
                                        name=f"plant-{self.name}-stderr")
        self._reader.start()

    def _read_stderr(self, proc: subprocess.Popen) -> None:
        for line in proc.stderr:
            line = line.rstrip()
            self._lines.append(line)
            if READY in line:
                self._ready.set()

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def poll(self) -> int | None:
        """The exit code if the process ended, else ``None``."""
        return None if self.proc is None else self.proc.poll()

    def tail(self) -> str:
        """The last lines the plant wrote on stderr (for error messages)."""
        return " | ".join(self._lines) or "(no output)"

    def stop(self, timeout_s: float = 2.0) -> None:
        """End the process: SIGTERM, SIGKILL after ``timeout_s``. Safe to repeat."""
        p = self.proc
        if p is None:
            return
        if p.poll() is None:
            try:
                os.kill(p.pid, signal.SIGTERM)
                os.kill(p.pid, signal.SIGCONT)  # a stopped (frozen) plant acts on SIGTERM once continued
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                log.warning("plant-sim (pid %d) did not end within %g s of SIGTERM: killed", p.pid, timeout_s)
                p.kill()
                p.wait(timeout_s)
            except ProcessLookupError:
                pass
        self._reader.join(timeout=0.5)  # EOF once the process is gone
        if p.stderr is not None and not self._reader.is_alive():
            p.stderr.close()
        _running.discard(self)


def _keep_off(pid: int, cpu: int | None) -> None:
    """Keep process ``pid`` off core ``cpu`` (set before it starts its threads, which inherit it),
    when there is another core for it."""
    if cpu is None or not hasattr(os, "sched_setaffinity"):
        return
    try:
        others = os.sched_getaffinity(0) - {cpu}
        if others:
            os.sched_setaffinity(pid, others)
    except OSError:  # gone already, or not ours to place: its own choice of core stands
        pass
