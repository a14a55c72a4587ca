"""Running a job: the fixed-period loop against a driver, and what it leaves behind.

:mod:`.loop` (read → update → write, every period), :mod:`.run` (plan → check → run → record),
:mod:`.backends` (the driver a run uses: in-process or Zenoh SIL), :mod:`.results` (metrics and
files) and :mod:`.telemetry` (Rerun).
"""

__all__: list[str] = []
