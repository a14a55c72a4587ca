"""The ``backend`` section of a scanner config: where the Zenoh SIL plant is and how to reach it.

::

    backend:
      kind: zenoh             # zenoh | sim: what ``scanctl run`` uses without --backend
      endpoint: null          # null: start a plant process on a free loopback port (embedded)
      zenoh_config: null      # Zenoh json5 file (TLS, user/password, ACL); relative to this file
      name: tube0             # the plant: keys scanctl/plant/<name>/...
      reply_timeout_s: 0.5    # lockstep: no measurement this long after a command -> DriverTimeout
      connect_timeout_s: 10   # how long to wait for the plant's liveliness token and reset reply
      lease_ms: 1000          # transport/link/tx/lease of the session; null keeps the file's
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from plant_sim.schema import ConfigError, check_keys, choice, integer, mapping, number

from .zenoh_wire import plant_keys

BACKEND_KINDS = ("zenoh", "sim")
_ENDPOINT = re.compile(r"[a-z][a-z0-9]*/\S+")


@dataclass(frozen=True)
class ZenohSettings:
    """The ``backend`` section of a scanner config (times in s, lease in ms).

    ``endpoint`` ``None`` is the embedded default: the driver starts a plant process itself.
    ``lease_ms`` ``None`` keeps the lease of the Zenoh config file (Zenoh's default: 10 s).
    """

    name: str = "tube0"
    endpoint: str | None = None
    zenoh_config: Path | None = None
    reply_timeout_s: float = 0.5
    connect_timeout_s: float = 10.0
    lease_ms: int | None = 1000


def parse_endpoint(value, field: str) -> str:
    if not isinstance(value, str) or not _ENDPOINT.fullmatch(value):
        raise ConfigError(field, f"must be a Zenoh endpoint like tcp/127.0.0.1:7447, got {value!r}")
    return value


def parse_backend(raw, base: Path | None = None, field: str = "backend") -> tuple[str | None, ZenohSettings]:
    """``(kind, settings)`` from a scanner config's ``backend`` section.

    ``kind`` (``zenoh`` | ``sim`` | ``None``) is the backend ``scanctl run`` uses when none is
    given; ``zenoh_config`` is relative to ``base`` (the scanner file's folder).
    """
    if raw is None:
        return None, ZenohSettings()
    raw = mapping(raw, field)
    check_keys(raw, field, set(), {"kind", "endpoint", "zenoh_config", "name", "reply_timeout_s",
                                   "connect_timeout_s", "lease_ms"})
    d = ZenohSettings()
    kind = raw.get("kind")
    kind = None if kind is None else choice(kind, f"{field}.kind", BACKEND_KINDS)
    endpoint = raw.get("endpoint")
    endpoint = None if endpoint is None else parse_endpoint(endpoint, f"{field}.endpoint")
    zc = raw.get("zenoh_config")
    if zc is not None:
        zc = zenoh_config_path(zc, f"{field}.zenoh_config", base)
    name = raw.get("name", d.name)
    plant_keys(name)  # validates the name
    lease = raw.get("lease_ms", d.lease_ms)
    return kind, ZenohSettings(
        name=name,
        endpoint=endpoint,
        zenoh_config=zc,
        reply_timeout_s=number(raw.get("reply_timeout_s", d.reply_timeout_s), f"{field}.reply_timeout_s",
                               lo=1e-3, hi=60.0),
        connect_timeout_s=number(raw.get("connect_timeout_s", d.connect_timeout_s),
                                 f"{field}.connect_timeout_s", lo=0.1, hi=600.0),
        lease_ms=None if lease is None else integer(lease, f"{field}.lease_ms", lo=100, hi=3_600_000),
    )


def zenoh_config_path(value, field: str, base: Path | None = None) -> Path:
    if not isinstance(value, str | Path) or not str(value):
        raise ConfigError(field, f"must be a json5 file name, got {value!r}")
    p = Path(value)
    if not p.is_absolute() and base is not None:
        p = base / p
    if not p.is_file():
        raise ConfigError(field, f"file not found: {p}")
    return p.resolve()
