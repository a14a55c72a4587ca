"""A client of the scan-job daemon over Zenoh, for scripts and the ``scanctl`` commands.

::

    from scanctl.service.client import Client
    with Client("tube0", "tcp/127.0.0.1:7447") as c:   # a daemon, or the lab's router
        ok, body = c.submit(job_dict)
        record = c.wait(body["job_id"])
        for s in c.scanners():                          # every live scanner the endpoint reaches
            print(s["scanner"], s["state"], s["queued"], s["running"])

The session is a Zenoh *client*: it reaches a daemon directly or every daemon behind a router
(``scanctl router``), and connects again by itself when the router is restarted.

With a secured lab's user config (``scanctl lab init``), ``submit`` and ``cancel`` ask on
``scanctl/<s>/as/<user>/...`` (the router lets each certificate use its own name only, and the
daemon records it), and a query the router refused — no reply — raises :class:`NotPermitted`
worded from the config's own role and scanners.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from typing import Any

import zenoh

from plant_sim.schema import ConfigError, NoReply
from scanctl.config.daemon import DEFAULT_ENDPOINT
from scanctl.service.lab import identity_key, lab_identity, refusal
from scanctl.service.session import open_session
from scanctl.service.store import TERMINAL

__all__ = ["TERMINAL", "NoReply", "NotPermitted", "client_session", "Client", "scanners", "live_scanners"]

ALIVE = "scanctl/*/alive"


def live_scanners(session: zenoh.Session, timeout_s: float = 2.0) -> list[str]:
    """Names of the scanners whose daemon's liveliness token ``scanctl/<s>/alive`` is live.

    Parameters
    ----------
    session : an open session (a client of the router, or of one daemon).
    timeout_s : how long to wait for the tokens (s).
    """
    names = set()
    for r in session.liveliness().get(ALIVE, timeout=timeout_s):
        if r.ok is not None:
            parts = str(r.ok.key_expr).split("/")
            if len(parts) == 3:
                names.add(parts[1])
    return sorted(names)


def scanners(session: zenoh.Session, timeout_s: float = 2.0) -> list[dict[str, Any]]:
    """Every live scanner with its daemon's ``info``: state, queue length, running job.

    A live scanner whose daemon does not answer ``scanctl/<s>/info`` (an older daemon, or one
    an ACL hides) is listed with state ``unknown``.

    Parameters
    ----------
    session : an open session (a client of the router, or of one daemon).
    timeout_s : how long to wait for the tokens and for the answers (s).
    """
    names = live_scanners(session, timeout_s)
    info: dict[str, dict[str, Any]] = {}
    if names:
        for r in session.get("scanctl/*/info", target=zenoh.QueryTarget.ALL,
                             consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout_s):
            if r.ok is not None:
                try:
                    body = json.loads(r.ok.payload.to_bytes())
                except json.JSONDecodeError:
                    continue
                info[str(r.ok.key_expr).split("/")[1]] = body
    return [info.get(n, {"scanner": n, "state": "unknown"}) for n in names]



class NotPermitted(NoReply):
    """No reply to a query that this client's own lab certificate may not make (the router drops
    a refused query, so this is what Zenoh's silence most likely means)."""


def client_session(connect: str, zenoh_config: str | None = None) -> zenoh.Session:
    """A client session to the daemon or router at ``connect``; :class:`NoReply` when nothing
    answers there (a client opens only once it reaches its endpoint).

    Parameters
    ----------
    connect : the endpoint of a daemon or of the lab's router.
    zenoh_config : a Zenoh json5 config file (auth, ACL, TLS).
    """
    try:
        return open_session(connect=[connect], config_file=zenoh_config, mode="client")
    except ConfigError as exc:
        if exc.field != "endpoint" or not exc.reason.startswith("cannot open a Zenoh session"):
            raise  # a malformed endpoint or config file: the user's input, exit 2
        raise NoReply(f"nothing answers at {connect}: is `scanctl daemon` (or the lab's `scanctl "
                      f"router`) running there, and may this session use it? ({exc.reason})") from exc


class Client:
    """A Zenoh session to one scanner's daemon."""

    def __init__(self, scanner: str, connect: str = DEFAULT_ENDPOINT, zenoh_config: str | None = None,
                 timeout_s: float = 5.0):
        self.prefix = f"scanctl/{scanner}"
        self.connect = connect
        self.timeout = timeout_s
        self.scanner = scanner
        self.who = lab_identity(zenoh_config)  # a lab user's role and name (its config's metadata)
        self.session = client_session(connect, zenoh_config)

    def close(self) -> None:
        self.session.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def ask(self, key: str, payload: bytes | None = None) -> tuple[bool, dict[str, Any]]:
        """(ok, body) of the daemon's reply; :class:`NoReply` when nobody (allowed) answers."""
        sel = identity_key(self.prefix, self.who, key)  # a lab user submits and cancels as itself
        for r in self.session.get(sel, payload=payload, timeout=self.timeout):
            if r.ok is not None:
                return True, json.loads(r.ok.payload.to_bytes())
            try:
                return False, json.loads(r.err.payload.to_bytes())
            except (UnicodeDecodeError, json.JSONDecodeError):
                break  # not the daemon's error but Zenoh's own (the daemon went away mid-query)
        why = refusal(self.who, self.scanner, key)
        if why:
            raise NotPermitted(f"no reply on {sel}: not permitted or not running — {why}; a lab's router "
                               "drops what a certificate may not do, without a word")
        if self.scanner not in live_scanners(self.session, min(self.timeout, 1.0)):
            live = live_scanners(self.session, min(self.timeout, 1.0))
            raise NoReply(f"scanner {self.scanner!r} is not live at {self.connect}: no daemon serves it "
                          f"(no liveliness token {self.prefix}/alive); live scanners: "
                          f"{', '.join(live) or 'none'}")
        raise NoReply(f"no reply on {sel} within {self.timeout:g} s: is `scanctl daemon` running for "
                      f"this scanner at {self.connect}, and may this session use it?")

    def scanners(self) -> list[dict[str, Any]]:
        """Every live scanner this session reaches (see :func:`scanners`)."""
        return scanners(self.session, min(self.timeout, 2.0))

    def info(self) -> tuple[bool, dict[str, Any]]:
        """(ok, this scanner's daemon info: state, queue length, running job)."""
        return self.ask("info")

    def submit(self, job: dict[str, Any]) -> tuple[bool, dict[str, Any]]:
        return self.ask("jobs/submit", json.dumps(job).encode())

    def status(self, job_id: str | None = None) -> tuple[bool, dict[str, Any]]:
        return self.ask(f"jobs/{job_id}" if job_id else "jobs")

    def cancel(self, job_id: str) -> tuple[bool, dict[str, Any]]:
        """(True, the job's record once it has stopped), or (False, an error: unknown job, a job
        already finished, or one still stopping ``loop.ramp_s`` + 3 s after the cancel)."""
        return self.ask(f"jobs/{job_id}/cancel")

    def wait(self, job_id: str, poll_s: float = 0.2,
             say: Callable[[str], None] | None = None) -> dict[str, Any]:
        """Poll until the job has finished; ``say`` hears each change of state or progress."""
        last = None
        while True:
            ok, body = self.status(job_id)
            if not ok:
                return body
            if say and (body["state"], body.get("progress")) != last:
                last = (body["state"], body.get("progress"))
                say(f"{job_id}: {body['state']} {100 * (body.get('progress') or 0):.0f} %")
            if body["state"] in TERMINAL:
                return body
            time.sleep(poll_s)
