"""Zenoh sessions of the daemon, its clients and the router (no multicast scouting).

A thin use of :mod:`plant_sim.sil.session`, which owns how the project configures Zenoh: an
optional json5 file (user/password, access control, TLS) first, explicit endpoints on top, and
no listening anywhere unless asked (a client only connects).

Modes: a daemon that listens is a Zenoh *peer* (clients reach it directly, as before); a daemon
connected to a router and every client are Zenoh *clients*, which reach each other only through
the router they connect to (or the peer daemon they connect to directly). Peers connected to one
router would expect to reach each other directly, so a daemon that does not listen must be a
client. A lost router is connected to again every :data:`RETRY` period (at most 1 s), so
daemons and clients come back by themselves once it is restarted. :func:`open_router` opens the
router itself (``scanctl router``): a zenoh-python session in ``router`` mode routes queries,
publications and liveliness tokens between the clients connected to it; no ``zenohd`` is needed.

Where the daemon listens (:func:`listen_endpoints`), first match wins:

1. endpoints given explicitly (``scanctl daemon --listen``);
2. the ``listen/endpoints`` of the ``--zenoh-config`` file, when it names any (a per-mode value
   counts by its ``peer`` entry: the daemon is a peer);
3. the scanner's ``daemon.listen``.

A source that loses to another with different endpoints is logged as a warning; nothing is
dropped without a word.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path

import zenoh

from plant_sim.sil.session import open_session as _open
from plant_sim.sil.session import session_config
from scanctl.config.daemon import DEFAULT_ENDPOINT

log = logging.getLogger(__name__)

__all__ = ["DEFAULT_ENDPOINT", "RETRY", "open_session", "open_router", "file_listen_endpoints",
           "listen_endpoints"]

# how often a lost connect endpoint is tried again (Zenoh's default ends at 4 s between tries)
RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}


def _mode_config(cfg: zenoh.Config, mode: str) -> zenoh.Config:
    cfg.insert_json5("mode", json.dumps(mode))
    if json.loads(cfg.get_json("connect/retry")) is None:  # the file's own retry settings win
        cfg.insert_json5("connect/retry", json.dumps(RETRY))
    return cfg


def open_session(listen: list[str] | None = None, connect: list[str] | None = None,
                 config_file: str | Path | None = None, mode: str = "peer") -> zenoh.Session:
    """A session; a failure (endpoint taken, bad TLS files, in client mode nothing at the
    endpoint) raises ``ConfigError``.

    Parameters
    ----------
    listen : endpoints to listen on (``None``: the file's, else none; a client listens nowhere).
    connect : endpoints to connect to, added to the file's.
    config_file : a Zenoh json5 config file (auth, ACL, TLS).
    mode : ``peer`` (a daemon that listens) or ``client`` (a client, a daemon behind a router).
    """
    if mode not in ("peer", "client"):
        raise ValueError(f"mode must be peer or client, not {mode!r}")
    cfg = session_config(listen=[] if mode == "client" else listen, connect=connect or (),
                         config_file=config_file)
    return _open(_mode_config(cfg, mode), where=", ".join(listen or connect or ["(no endpoint)"]))


def open_router(listen: Sequence[str], config_file: str | Path | None = None) -> zenoh.Session:
    """A Zenoh router listening on ``listen`` (``scanctl router``); ``ConfigError`` on a failure.

    Parameters
    ----------
    listen : endpoints to listen on.
    config_file : a Zenoh json5 config file (auth, ACL, TLS).
    """
    cfg = session_config(listen=list(listen), config_file=config_file)
    cfg.insert_json5("mode", '"router"')
    return _open(cfg, where=", ".join(listen), field="listen")


def file_listen_endpoints(config_file: str | Path | None, role: str = "peer") -> list[str]:
    """The listen endpoints a Zenoh json5 file names for a peer (``[]``: none, or no file).

    Parameters
    ----------
    config_file : a Zenoh json5 config file, or ``None``.
    role : the entry of a per-mode value that counts (``peer``: a daemon; ``router``).
    """
    if not config_file:
        return []
    value = json.loads(session_config(config_file=config_file).get_json("listen/endpoints"))
    if isinstance(value, dict):  # per-mode endpoints: the daemon is a peer
        value = value.get(role, [])
    return [str(e) for e in value] if isinstance(value, list) else []


def listen_endpoints(explicit: Sequence[str] | None, config_file: str | Path | None,
                     configured: Sequence[str]) -> list[str]:
    """Where the daemon listens: ``explicit``, else the file's endpoints, else ``configured``.

    A losing source whose endpoints differ is logged as a warning.

    Parameters
    ----------
    explicit : endpoints given on the command line (``--listen``), or ``None``.
    config_file : the ``--zenoh-config`` file, or ``None``.
    configured : the scanner's ``daemon.listen``.
    """
    from_file = file_listen_endpoints(config_file)
    configured = list(configured)
    if explicit:
        chosen = list(explicit)
        if from_file and set(from_file) != set(chosen):
            log.warning("warning: listening on %s (--listen), not on %s (listen/endpoints of %s)",
                        ", ".join(chosen), ", ".join(from_file), config_file)
        elif set(configured) != set(chosen):
            log.info("listening on %s (--listen) rather than %s (daemon.listen)", ", ".join(chosen),
                     ", ".join(configured))
        return chosen
    if from_file:
        if set(configured) != set(from_file):
            log.warning("warning: listening on %s (listen/endpoints of %s), not on %s (daemon.listen): the "
                        "file's endpoints take precedence; pass --listen to choose", ", ".join(from_file),
                        config_file, ", ".join(configured))
        return from_file
    return configured
