"""The scanner config's ``limits`` section: what one job may cost in memory and disk (checked
by :mod:`scanctl.runtime.admission` before a job is queued, planned or run)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from plant_sim.schema import optional, parse_section, real, setting

__all__ = ["LimitSettings", "parse_limits"]


@dataclass(frozen=True)
class LimitSettings:
    """The scanner's ``limits`` section: what one job may cost (``null``: from the machine)."""

    memory_bytes: float | None = setting(None, optional(real(1e6, lo_open=False)),
                                         "memory one job's planning or run may hold, bytes "
                                         "(null: 80 % of the memory available when it is checked)")
    disk_bytes: float | None = setting(None, optional(real(0.0)),
                                       "disk the results of the waiting jobs may take, bytes "
                                       "(null: 95 % of the results folder's free space)")


def parse_limits(raw: Any) -> LimitSettings:
    """The ``limits`` section (absent: limits from the machine)."""
    return parse_section(LimitSettings, raw, "limits")
