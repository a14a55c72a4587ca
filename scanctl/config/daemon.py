"""The scanner config's ``daemon`` section: where the job service listens and keeps results.

::

    daemon:
      listen: [tcp/127.0.0.1:7447]   # Zenoh endpoints the daemon listens on, unless --listen or the
                                     # --zenoh-config file's listen/endpoints say otherwise
      connect: []                    # a Zenoh router to serve through instead (scanctl router);
                                     # --connect wins; the daemon then listens nowhere
      results_dir: null              # relative to the scanner file; null (the default): the
                                     # user's data folder, data_dir()/<scanner name>
      queue_size: 16                 # queued jobs at most; one more is an error reply
      state_hz: 20                   # decimated live telemetry on scanctl/<s>/state (0: none)
      rrd: true                      # a Rerun recording with every job's results
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from plant_sim.schema import (
    ConfigError,
    flag,
    optional,
    parse_section,
    path_name,
    real,
    setting,
    typed,
    whole,
)

__all__ = ["DEFAULT_ENDPOINT", "DaemonSettings", "data_dir", "parse_daemon"]

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def _endpoints(value: Any, field: str) -> tuple[str, ...]:
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list | tuple) or not all(isinstance(e, str) and "/" in e for e in value):
        raise ConfigError(field, f"must be zenoh endpoints like {DEFAULT_ENDPOINT}, got {value!r}")
    return tuple(value)


def _router_endpoints(value: Any, field: str) -> tuple[str, ...]:
    return _endpoints(value, field) if value else ()


_ENDPOINT_SCHEMA = {"type": "string", "pattern": "/"}
typed(_endpoints, {"anyOf": [_ENDPOINT_SCHEMA, {"type": "array", "items": _ENDPOINT_SCHEMA}]})
typed(_router_endpoints, {"anyOf": [_ENDPOINT_SCHEMA, {"type": "array", "items": _ENDPOINT_SCHEMA},
                                    {"type": "null"}]})


@dataclass(frozen=True)
class DaemonSettings:
    """The ``daemon`` section (``results_dir`` resolved against the scanner file's folder)."""

    listen: tuple[str, ...] = setting((DEFAULT_ENDPOINT,), _endpoints, "Zenoh endpoints to listen on")
    connect: tuple[str, ...] = setting((), _router_endpoints,
                                       "Zenoh router endpoints to serve through (then listen nowhere)")
    results_dir: Path | None = setting(None, optional(path_name("folder")),
                                       "results folder, relative to the scanner file (null: the user's "
                                       "data folder, ~/.local/share/scanctl/<scanner name>)")
    queue_size: int = setting(16, whole(1, 10000), "queued jobs at most")
    state_hz: float = setting(20.0, real(0.0, 1000.0), "rate of the live state on scanctl/<s>/state")
    rrd: bool = setting(True, flag, "save a Rerun recording with every job's results")


def data_dir() -> Path:
    """Where a daemon keeps results without a ``results_dir``: ``$SCANCTL_DATA``, else
    ``$XDG_DATA_HOME/scanctl``, else ``~/.local/share/scanctl`` (never inside the installed
    package, which an upgrade replaces)."""
    if os.environ.get("SCANCTL_DATA"):
        return Path(os.environ["SCANCTL_DATA"]).expanduser()
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base).expanduser() / "scanctl"


def parse_daemon(raw: Any, base: Path, scanner: str = "scanner") -> DaemonSettings:
    """The ``daemon`` section; a relative ``results_dir`` is taken from ``base``, none is
    :func:`data_dir` / ``scanner``."""
    d = parse_section(DaemonSettings, raw, "daemon")
    if d.results_dir is None:
        return replace(d, results_dir=(data_dir() / scanner).resolve())
    rd = d.results_dir if d.results_dir.is_absolute() else base / d.results_dir
    return replace(d, results_dir=rd.resolve())
