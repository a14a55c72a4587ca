"""The scanner config's ``loop`` section: the fixed-period loop's clock, stop ramp, overrun
policy and scheduling (run by :class:`scanctl.runtime.loop.ControlLoop`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from plant_sim.schema import flag, one_of, optional, parse_section, real, setting, whole

__all__ = ["LoopSettings", "parse_loop"]


@dataclass(frozen=True)
class LoopSettings:
    """The scanner config's ``loop`` section: clock, stop ramp, overrun policy, scheduling."""

    clock: str = setting("lockstep", one_of("lockstep", "realtime"),
                         "lockstep: virtual time; realtime: the wall clock paces every tick")
    ramp_s: float = setting(2e-3, real(0.0, 1.0), "ramp of the outputs to zero at every stop, s")
    overrun_policy: str = setting("fault", one_of("continue", "fault"),
                                  "what ticks later than one period do: fault (and ramp), or continue")
    max_overruns: int = setting(100, whole(lo=0), "with policy fault: fault past this many late ticks")
    max_consecutive_overruns: int = setting(3, whole(lo=0),
                                            "with policy fault: fault past this many late ticks in a row")
    spin_s: float = setting(200e-6, real(0.0, 0.1),
                            "realtime: sleep until this long before a deadline, then spin, s")
    cpu: int | None = setting(None, optional(whole(lo=0)), "pin the loop thread to this CPU when permitted")
    fifo_priority: int | None = setting(None, optional(whole(1, 99)), "SCHED_FIFO priority when permitted")
    max_sample_age_s: float | None = setting(None, optional(real(0.0, 1.0, lo_open=True)),
                                             "realtime: fault when a measurement is older than this when "
                                             "used, s; null: two periods")
    mlock: bool = setting(True, flag, "realtime: lock the process's memory (mlockall) when permitted")


def parse_loop(raw: Any, field_: str = "loop") -> LoopSettings:
    """Loop settings from a scanner config's ``loop`` section (``None``: defaults)."""
    return parse_section(LoopSettings, raw, field_)
