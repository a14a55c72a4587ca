"""Zenoh session configs for the SIL driver and plant: peer mode, no multicast scouting.

An optional json5 config file is loaded first (so TLS links, user/password authentication and
access control work unchanged), then the explicit settings are applied on top: ``mode`` peer,
multicast scouting off, the listen endpoints, the lease. Connect endpoints are *added* to the
file's, so a file may name further peers or a router besides the plant.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import zenoh

from plant_sim.schema import ConfigError
from plant_sim.sil.link import parse_endpoint

__all__ = ["DEFAULT_LISTEN", "ZENOH_OPEN_TIMEOUT_MS", "OPEN_TIMEOUT_MS", "session_config",
           "open_session"]

DEFAULT_LISTEN = {"router": ["tcp/[::]:7447"], "peer": ["tcp/[::]:0"]}  # zenoh's own default
ZENOH_OPEN_TIMEOUT_MS = 10_000  # zenoh's default transport/unicast/open_timeout
OPEN_TIMEOUT_MS = 500  # ours, unless the file sets another


def session_config(*, listen: Sequence[str] | None = None, connect: Sequence[str] = (),
                   config_file: str | Path | None = None, lease_ms: int | None = None,
                   field: str = "zenoh_config") -> zenoh.Config:
    """A session config.

    Parameters
    ----------
    listen : endpoints to listen on; ``None`` keeps the file's, and without a file listens
        nowhere (a driver only connects: nothing is opened on other interfaces).
    connect : endpoints to connect to, added to the file's.
    config_file : a Zenoh json5 config file.
    lease_ms : ``transport/link/tx/lease`` (ms), the lease this session announces: its peers drop
        it about this long after it stops answering (a frozen process); ``None`` keeps the
        file's (Zenoh's default is 10 000 ms).
    field : the config field named in errors.
    """
    for e in [*(listen or ()), *connect]:
        parse_endpoint(e, "endpoint")  # a missing tcp/ would end in Zenoh's own error
    if config_file:
        try:
            text = Path(config_file).read_text()
        except OSError as exc:
            raise ConfigError(field, f"cannot read {config_file}: {exc.strerror or exc}") from exc
        try:
            cfg = zenoh.Config.from_json5(text)
        except Exception as exc:  # zenoh raises its own ZError
            raise ConfigError(field, f"{config_file} is not a valid Zenoh config: {exc}") from exc
    else:
        cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    if listen is not None:
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    elif json.loads(cfg.get_json("listen/endpoints")) == DEFAULT_LISTEN:
        cfg.insert_json5("listen/endpoints", "[]")
    if connect:
        have = json.loads(cfg.get_json("connect/endpoints"))
        have = have if isinstance(have, list) else []
        cfg.insert_json5("connect/endpoints", json.dumps(have + [e for e in connect if e not in have]))
    if lease_ms is not None:
        cfg.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    if json.loads(cfg.get_json("transport/unicast/open_timeout")) == ZENOH_OPEN_TIMEOUT_MS:
        # after a peer is lost, Zenoh keeps re-connecting to it; session.close() waits for the
        # pending handshake, up to this long (measured: 10 s with Zenoh's default, < 0.1 s here)
        cfg.insert_json5("transport/unicast/open_timeout", str(OPEN_TIMEOUT_MS))
    return cfg


def open_session(cfg: zenoh.Config, where: str, field: str = "endpoint") -> zenoh.Session:
    """Open a session; a failure (endpoint taken, bad TLS files) names ``where``."""
    try:
        return zenoh.open(cfg)
    except Exception as exc:
        raise ConfigError(field, f"cannot open a Zenoh session on {where}: {exc}") from exc
