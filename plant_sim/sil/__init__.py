"""The software-in-the-loop plant on Eclipse Zenoh: the plant process and its link.

:mod:`.wire` (the binary messages and key expressions), :mod:`.session` (how Zenoh sessions
are configured), :mod:`.link` (the scanner's ``backend`` section: how the two sides find each
other), :mod:`.server` (the plant process) and :mod:`.serve_cmd` (``plant-sim serve``). The
controller's side, the Zenoh driver, lives in :mod:`drivers.zenoh_driver`.
"""

__all__: list[str] = []
