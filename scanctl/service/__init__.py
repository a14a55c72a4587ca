"""The scan-job service over Zenoh: :mod:`.daemon`, its :mod:`.journal`, :mod:`.client` (for scripts),
:mod:`.session` and the scanner's ``daemon`` section (:mod:`.settings`)."""

__all__: list[str] = []
