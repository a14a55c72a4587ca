"""Zenoh sessions of the daemon and its clients (peer mode, no multicast scouting).

A thin use of :mod:`plant_sim.sil.session`, which owns how the project configures Zenoh: an
optional json5 file (user/password, access control, TLS) first, explicit endpoints on top, and
no listening anywhere unless asked (a client only connects).
"""

from __future__ import annotations

from pathlib import Path

import zenoh

from plant_sim.sil.session import open_session as _open
from plant_sim.sil.session import session_config
from scanctl.service.settings import DEFAULT_ENDPOINT

__all__ = ["DEFAULT_ENDPOINT", "open_session"]



def open_session(listen: list[str] | None = None, connect: list[str] | None = None,
                 config_file: str | Path | None = None) -> zenoh.Session:
    cfg = session_config(listen=listen, connect=connect or (), config_file=config_file)
    return _open(cfg, where=", ".join(listen or connect or ["(no endpoint)"]))
