"""Zenoh session configs for the daemon and its clients: peer mode, no multicast scouting.

Endpoints and an optional json5 config file (user/password, access control, TLS) come from the
scanner config or the command line; the file is loaded first and the explicit settings win.
"""

from __future__ import annotations

import json
from pathlib import Path

import zenoh

from plant_sim.schema import ConfigError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def zenoh_config(listen: list[str] | None = None, connect: list[str] | None = None,
                 config_file: str | Path | None = None) -> zenoh.Config:
    if config_file:
        try:
            text = Path(config_file).read_text()
        except OSError as exc:
            raise ConfigError("zenoh_config", f"cannot read {config_file}: {exc.strerror or exc}") from exc
        try:
            cfg = zenoh.Config.from_json5(text)
        except Exception as exc:  # zenoh raises its own ZError
            raise ConfigError("zenoh_config", f"{config_file} is not a valid zenoh config: {exc}") from exc
    else:
        cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return cfg


def open_session(listen=None, connect=None, config_file=None) -> zenoh.Session:
    try:
        return zenoh.open(zenoh_config(listen, connect, config_file))
    except ConfigError:
        raise
    except Exception as exc:
        where = listen or connect
        raise ConfigError("endpoint", f"cannot open a zenoh session on {where}: {exc}") from exc
