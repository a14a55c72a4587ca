"""What a caller sees of a run while it plays: one :class:`RunHooks`, every field optional.

The order, for each frame ``k`` of a job (``scan.frames`` of them; one for a plain job):

1. ``cancel()``: asked before the frame's driver opens; ``True`` raises :class:`RunCancelled`
   (nothing of the job is recorded; an earlier frame has ramped to 0 V at its end);
2. the driver opens, the loop is armed (no voltage written yet);
3. ``on_loop(loop)``: the armed loop, before its first tick (keep it to cancel it); a hook that
   raises (e.g. :class:`RunCancelled`) closes the driver, the outputs never left 0 V;
4. ``telemetry.start(loop, table[, offset_s])``;
5. ``progress(n, N)`` every 5 % of the frame, ``n`` counted over the whole job (``N``: all its
   frames' ticks); ``cancel()`` is asked there too, and ``True`` cancels the loop (stopped
   ``cancelled``, ramped to 0 V, the job recorded);
6. ``telemetry.stop()``; 7. ``on_frame(row)`` with the frame's row of ``metrics["frames"]``.

After the last frame: ``telemetry.log_frames(rows)`` (when the telemetry has it). Without
``progress`` the run logs its progress twice a second.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

log = logging.getLogger(__name__)

__all__ = ["RunHooks", "RunCancelled", "say_progress"]


class RunCancelled(Exception):
    """A run cancelled before a frame started (``RunHooks.cancel`` or ``on_loop``): no voltage of
    that frame was written, nothing of the job is recorded."""


class RunStopped(RuntimeError):
    """A table played without a job (:func:`scanctl.runtime.run.play_table`: identification) did not
    run to its end: faulted, cancelled, interrupted or stopped by the supervisor, ramped to 0 V.
    ``outcome`` is the loop's :class:`scanctl.runtime.loop.RunOutcome`."""

    def __init__(self, what: str, outcome):
        why = outcome.reason if outcome.error is None else f"{outcome.reason}: {outcome.error}"
        super().__init__(f"the {what} run stopped: {why}")
        self.outcome = outcome

    @property
    def supervised(self) -> bool:
        """Stopped by the supervisor (or the sensor over-ranged): the scan is not trustworthy."""
        return self.outcome.supervisor is not None


@dataclass
class RunHooks:
    """The callbacks of one run (see the module for their order).

    Attributes
    ----------
    progress : ``progress(n, N)``, ticks played of the job's ticks.
    on_loop : ``on_loop(loop)``, each frame's armed :class:`~scanctl.runtime.loop.ControlLoop`.
    on_frame : ``on_frame(row)``, each frame's row of ``metrics["frames"]``.
    telemetry : a :class:`scanctl.runtime.telemetry.RerunTelemetry` (or anything with its
        ``start``/``stop``), ``None``: none.
    cancel : ``cancel() -> bool``, asked before each frame and at each progress step.
    """

    progress: Callable[[int, int], None] | None = None
    on_loop: Callable[[Any], None] | None = None
    on_frame: Callable[[dict[str, Any]], None] | None = None
    telemetry: Any = None
    cancel: Callable[[], bool] | None = None

    def cancelled(self) -> bool:
        """Whether the caller wants the run to stop."""
        return self.cancel is not None and bool(self.cancel())


def say_progress(every_s: float = 0.5) -> Callable[[int, int], None]:
    """The default progress: a log line at most every ``every_s`` seconds, off the hot path."""
    last = [time.perf_counter()]

    def say(n: int, N: int) -> None:
        now = time.perf_counter()
        if now - last[0] >= every_s:
            last[0] = now
            log.info("running: %3d %% (%d/%d ticks)", 100 * n // N, n, N)

    return say
