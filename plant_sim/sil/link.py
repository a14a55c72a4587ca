"""The ``backend`` section of a scanner config: where the Zenoh SIL plant is and how to reach it.

::

    backend:
      kind: zenoh             # an installed driver (`scanctl drivers`): what ``scanctl run`` uses
                              # without --backend; zenoh and sim ship with the project
      endpoint: null          # null: start a plant process on a free loopback port (embedded)
      zenoh_config: null      # Zenoh json5 file (TLS, user/password, ACL); relative to this file
      name: tube0             # the plant: keys scanctl/plant/<name>/...
      reply_timeout_s: 0.5    # lockstep: no measurement this long after a command -> DriverTimeout
      connect_timeout_s: 10   # how long to wait for the plant's liveliness token and reset reply
      lease_ms: 1000          # transport/link/tx/lease of the session; null keeps the file's
      link: auto              # per-tick exchange: shm (shared memory, same machine), zenoh, or
                              # auto: shm when the plant can map the driver's segment, else zenoh
      mycard: {...}           # a plug-in driver's own settings, under its kind's name

The zenoh keys stay at the top of the section; any other mapping in it is the section of the
driver kind of that name (``sections``), checked against that driver's settings when a run
builds its driver (:mod:`scanctl.runtime.backends`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from plant_sim.schema import (
    ConfigError,
    mapping,
    one_of,
    optional,
    parse_section,
    path_name,
    real,
    section_schema,
    setting,
    typed,
    whole,
)

from .wire import NAME_PATTERN, plant_keys

BACKEND_KINDS = ("zenoh", "sim")  # the shipped kinds; plug-ins add theirs (drivers.registry)
LINKS = ("auto", "shm", "zenoh")
_KIND = re.compile(r"[a-z][a-z0-9_]*")
_ENDPOINT = re.compile(r"[a-z][a-z0-9]*/\S+")

__all__ = ["BACKEND_KINDS", "LINKS", "ZenohSettings", "parse_endpoint", "parse_backend", "backend_fields",
           "zenoh_config_path"]


def parse_endpoint(value: Any, field: str) -> str:
    """A Zenoh endpoint ``<protocol>/<address>``, e.g. ``tcp/127.0.0.1:7447``."""
    if not isinstance(value, str) or not _ENDPOINT.fullmatch(value):
        raise ConfigError(field, f"must be a Zenoh endpoint like tcp/127.0.0.1:7447, got {value!r}")
    return value


typed(parse_endpoint, {"type": "string", "pattern": "^" + _ENDPOINT.pattern + "$"})


def _plant_name(value: Any, field: str) -> str:
    try:
        plant_keys(value)
    except ConfigError as exc:
        raise ConfigError(field, exc.reason) from None
    return value


def _kind(value: Any, field: str) -> str:
    if not isinstance(value, str) or not _KIND.fullmatch(value):
        raise ConfigError(field, f"must be a driver kind's name (lower case, e.g. zenoh), got {value!r}")
    return value


typed(_kind, {"type": "string", "pattern": "^" + _KIND.pattern + "$"})


typed(_plant_name, {"type": "string", "pattern": "^" + NAME_PATTERN + "$"})


_json5_file = path_name("json5 file")


@dataclass(frozen=True)
class ZenohSettings:
    """The ``backend`` section of a scanner config (times in s, lease in ms).

    ``endpoint`` ``None`` is the embedded default: the driver starts a plant process itself.
    ``lease_ms`` ``None`` keeps the lease of the Zenoh config file (Zenoh's default: 10 s).
    """

    name: str = setting("tube0", _plant_name, "the plant: keys scanctl/plant/<name>/...")
    endpoint: str | None = setting(None, optional(parse_endpoint),
                                   "a standing plant's endpoint; null: start one (embedded)")
    zenoh_config: Path | None = setting(None, optional(_json5_file),
                                        "Zenoh json5 file (TLS, user/password, ACL), relative to the scanner")
    reply_timeout_s: float = setting(0.5, real(1e-3, 60.0), "lockstep: no measurement this long -> timeout")
    connect_timeout_s: float = setting(10.0, real(0.1, 600.0), "wait this long for the plant to answer")
    lease_ms: int | None = setting(1000, optional(whole(100, 3_600_000)),
                                   "transport/link/tx/lease of the session; null keeps the file's")
    kind: str | None = setting(None, optional(_kind),
                               "an installed driver kind (zenoh, sim, plug-ins): what `scanctl run` uses")
    link: str = setting("auto", one_of(*LINKS),
                        "per-tick exchange with the plant process: shm (shared memory, same machine), "
                        "zenoh, or auto (shm when the plant maps the driver's segment)")
    sections: dict | None = setting(None, None, "the backend.<kind> sections of plug-in drivers, by kind")

    @staticmethod
    def schema_adjust(obj: dict) -> dict:
        """In the file, ``sections`` is not a key: each plug-in's section is a mapping under its
        kind's name (checked against that driver's settings when a run builds it)."""
        obj["properties"].pop("sections", None)
        obj["additionalProperties"] = {"type": "object", "description": "a plug-in driver's section"}
        obj["propertyNames"] = {"pattern": "^" + _KIND.pattern + "$"}
        return obj


def parse_backend(raw: Any, base: Path | None = None, field: str = "backend"
                  ) -> tuple[str | None, ZenohSettings]:
    """``(kind, settings)`` from a scanner config's ``backend`` section.

    ``kind`` (``zenoh`` | ``sim`` | ``None``) is the backend ``scanctl run`` uses when none is
    given; ``zenoh_config`` is relative to ``base`` (the scanner file's folder).
    """
    s = backend_fields(raw, field)
    if s.zenoh_config is not None:
        s = replace(s, zenoh_config=zenoh_config_path(s.zenoh_config, f"{field}.zenoh_config", base))
    return s.kind, s


def backend_fields(raw: Any, field: str = "backend") -> ZenohSettings:
    """The ``backend`` section's keys checked (paths not yet resolved): the zenoh keys, and each
    other mapping kept as the section of the driver kind of that name."""
    raw = {} if raw is None else dict(mapping(raw, field))
    if "sections" in raw:  # filled from the driver sections below, never written as a key
        raise ConfigError(f"{field}.sections", "unknown key (a driver's settings go under backend.<kind>)")
    declared = {f.name for f in fields(ZenohSettings)}
    sections = {k: raw.pop(k) for k in list(raw) if k not in declared and isinstance(raw[k], dict)}
    for k in sections:
        _kind(k, f"{field}.{k}")
    s = parse_section(ZenohSettings, raw, field)
    return replace(s, sections=sections) if sections else s


typed(backend_fields, section_schema(ZenohSettings))


def zenoh_config_path(value: Any, field: str, base: Path | None = None) -> Path:
    """An existing Zenoh json5 file, relative to ``base`` when not absolute."""
    p = _json5_file(value, field)
    if not p.is_absolute() and base is not None:
        p = base / p
    if not p.is_file():
        raise ConfigError(field, f"file not found: {p}")
    return p.resolve()
