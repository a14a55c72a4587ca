"""Progress for people: every module logs to its own logger; a command line prints them on stderr.

Library code never prints: it calls ``logging.getLogger(__name__).info(...)``. The command
lines (``scanctl``, ``plant-sim``) install one stderr handler on the project's loggers with
:func:`log_to_stderr`, at INFO, or WARNING with ``--quiet``.
"""

from __future__ import annotations

import logging
import sys

__all__ = ["LOGGERS", "log_to_stderr"]

LOGGERS = ("plant_sim", "drivers", "scanctl")


def log_to_stderr(quiet: bool = False, fmt: str = "%(message)s") -> None:
    """Print the project's log records on stderr (warnings and errors only when ``quiet``).

    Parameters
    ----------
    quiet : only warnings and errors.
    fmt : the :class:`logging.Formatter` format of a line.
    """
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(fmt))
    for name in LOGGERS:
        lg = logging.getLogger(name)
        lg.handlers[:] = [handler]
        lg.setLevel(logging.WARNING if quiet else logging.INFO)
        lg.propagate = False
