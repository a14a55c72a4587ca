"""The scan-job service over Zenoh: :mod:`.daemon`, its job :mod:`.store` (SQLite), :mod:`.client`
(for scripts, with discovery), :mod:`.router` (``scanctl router``), :mod:`.watch` (live telemetry
into Rerun) and :mod:`.session`; the scanner's ``daemon`` section is
:mod:`scanctl.config.daemon`."""

__all__: list[str] = []
