"""How late the realtime plant is: its own lateness and overruns, for the run's metrics.

A sample of tick ``k`` belongs to the boundary ``t_k = t0 + k Ts``; the plant publishes it at
some ``t ≥ t_k``. Its **lateness** is ``t - t_k``; a boundary that passes without its sample ever
being published (a newer one went out instead) is an **overrun** — a driver reading then saw a
sample more than a period old. Both are the plant's, measured on its own clock
(``time.perf_counter``, CLOCK_MONOTONIC), and reported in the status and so in the run's metrics.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["TimingStats", "boot_id"]

MAX_KEPT = 1 << 22  # lateness samples kept for the percentiles (a ring past this many)


def boot_id() -> str | None:
    """This machine's boot id (Linux): two processes reporting the same one share CLOCK_MONOTONIC."""
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return None


class TimingStats:
    """Lateness of every published sample and the overruns, preallocated (no per-sample allocation).

    Parameters
    ----------
    Ts : the period (s): a sample later than this is counted late.
    capacity : samples expected (the job's ticks); at most :data:`MAX_KEPT` are kept.
    """

    def __init__(self, Ts: float, capacity: int):
        self.Ts = float(Ts)
        self._late = np.zeros(max(1, min(int(capacity) + 1, MAX_KEPT)))
        # the counts as arrays, so that a compiled publisher (:mod:`plant_sim.sil.shm_rt`) keeps them
        # in place and a status reads them live: [samples, late, overruns] and [max lateness (s)]
        self._c = np.zeros(3, np.int64)
        self._m = np.zeros(1)

    n = property(lambda self: int(self._c[0]), doc="samples published")
    late = property(lambda self: int(self._c[1]), doc="of which later than one period")
    overruns = property(lambda self: int(self._c[2]), doc="boundaries never published")
    max_s = property(lambda self: float(self._m[0]), doc="the largest lateness (s)")

    def published(self, lateness_s: float, skipped: int) -> None:
        """One sample went out ``lateness_s`` after its boundary, ``skipped`` boundaries unpublished
        since the previous one."""
        c = self._c
        n = int(c[0])
        self._late[n % len(self._late)] = lateness_s
        c[0] = n + 1
        if lateness_s > self.Ts:
            c[1] += 1
        if lateness_s > self._m[0]:
            self._m[0] = lateness_s
        c[2] += skipped

    def summary(self) -> dict:
        """``samples``, ``late``, ``overruns``, ``lateness_us`` {p50, p99, max} (JSON-ready)."""
        kept = self._late[: min(self.n, len(self._late))]
        pct = (lambda q: float(np.percentile(kept, q)) * 1e6) if kept.size else (lambda q: 0.0)
        return {"samples": self.n, "late": self.late, "overruns": self.overruns,
                "lateness_us": {"p50": pct(50), "p99": pct(99), "max": self.max_s * 1e6}}
