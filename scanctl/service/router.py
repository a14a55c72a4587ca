"""``scanctl router``: a Zenoh router from zenoh-python, the lab's one meeting point.

Daemons (``scanctl daemon --connect E``) and clients (``scanctl scanners|status|submit|watch
--connect E``) connect to it, not to each other; it routes their queries, publications and
liveliness tokens (the key expressions ``scanctl/<scanner>/…`` are unchanged). A stock ``zenohd``
listening on the same endpoint should do the same job (not tested here: none ships in the
wheel). Killed and started again on its endpoint, the router is found again by every daemon
and client within about a second (:data:`scanctl.service.session.RETRY`).
"""

from __future__ import annotations

import json
import logging
import signal
import threading
from collections.abc import Sequence
from pathlib import Path

from scanctl.config.daemon import DEFAULT_ENDPOINT
from scanctl.service.session import file_listen_endpoints, open_router

log = logging.getLogger(__name__)

__all__ = ["router_endpoints", "serve_router"]


def router_endpoints(listen: Sequence[str] | None, config_file: str | Path | None) -> list[str]:
    """Where the router listens: ``listen``, else the file's ``listen/endpoints`` (a per-mode
    value by its ``router`` entry), else :data:`DEFAULT_ENDPOINT`.

    Parameters
    ----------
    listen : endpoints given on the command line, or ``None``.
    config_file : a Zenoh json5 config file, or ``None``.
    """
    if listen:
        return list(listen)
    return file_listen_endpoints(config_file, role="router") or [DEFAULT_ENDPOINT]


def serve_router(listen: Sequence[str] | None = None, config_file: str | Path | None = None) -> int:
    """Run a router until SIGTERM or SIGINT; prints ``{"ready", "router", "listen"}`` once it listens.

    Parameters
    ----------
    listen : endpoints to listen on (see :func:`router_endpoints`).
    config_file : a Zenoh json5 config file (auth, ACL, TLS).
    """
    endpoints = router_endpoints(listen, config_file)
    stop = threading.Event()

    def handler(signum, frame):
        log.info("signal %d: stopping the router", signum)
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    session = open_router(endpoints, config_file)
    try:
        print(json.dumps({"ready": True, "router": str(session.zid()), "listen": endpoints}), flush=True)
        log.info("zenoh router %s listening on %s", session.zid(), ", ".join(endpoints))
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
    return 0
