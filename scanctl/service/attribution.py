"""Who submitted and who cancelled a job, as far as the daemon can know it.

A lab daemon (:func:`scanctl.service.lab.attributes_identity`) also serves

- ``scanctl/<s>/as/<user>/jobs/submit``: the same as ``scanctl/<s>/jobs/submit``, recorded as
  submitted by ``<user>``;
- ``scanctl/<s>/as/<user>/jobs/<job_id>/cancel``: the same as ``.../jobs/<job_id>/cancel``,
  recorded as cancelled by ``<user>`` (who asked for the cancel: a job that ended first keeps
  its own final state).

The router's access control lets each user's certificate ask under its own name only, so the
name in the key is the one the router authenticated (Zenoh shows a queryable nothing else that
a client cannot write itself). A daemon that is not a lab daemon does not serve these keys, so
it never records a name nobody proved. The names go to the job store's ``submitted_by`` and
``cancelled_by`` columns, committed before the reply.
"""

from __future__ import annotations

import logging
import re
from typing import Any

from plant_sim.schema import ConfigError

log = logging.getLogger(__name__)

__all__ = ["declare_attributed", "parse_attributed"]

_USER = re.compile(r"[A-Za-z0-9_-]{1,64}")  # a literal key chunk: no wildcard ever names anyone


def parse_attributed(prefix: str, key: str) -> tuple[str, list[str]]:
    """``(user, parts after jobs/)`` of ``<prefix>/as/<user>/jobs/...``; :class:`ConfigError`
    for anything else (a wildcard, another scanner, a key that is not submit or cancel)."""
    head = f"{prefix}/as/"
    if not key.startswith(head):
        raise ConfigError("key", f"unknown key expression {key}")
    user, _, rest = key[len(head):].partition("/")
    parts = rest.split("/")
    if not _USER.fullmatch(user) or parts[0] != "jobs":
        raise ConfigError("key", f"{key}: not {head}<user>/jobs/... with a user name")
    parts = parts[1:]
    if parts != ["submit"] and not (len(parts) == 2 and parts[1] == "cancel" and _USER.fullmatch(parts[0])):
        raise ConfigError("key", f"{key}: only submit and <job_id>/cancel are served under {head}<user>/")
    return user, parts


def _note(daemon, jid: str, **who: Any) -> None:
    """Record who did it: in memory and in the store (committed when this returns)."""
    with daemon.lock:
        daemon.jobs[jid].update(who)
        daemon.journal.append({"job_id": jid, **who}, sync=False)


def _on_attributed(daemon, query) -> None:
    from scanctl.service.daemon import _QueryReply, error_body

    reply = _QueryReply(query)
    try:
        user, parts = parse_attributed(daemon.prefix, str(query.key_expr))
        if parts == ["submit"]:
            raw = query.payload.to_bytes() if query.payload is not None else b""
            body = daemon.submit(raw)
            _note(daemon, body["job_id"], submitted_by=user)
            reply(True, body)
        else:
            jid = parts[0]
            with daemon.lock:
                if jid not in daemon.jobs:
                    raise ConfigError("job_id", f"unknown job {jid!r}")
                state = daemon.jobs[jid]["state"]
            if state in ("done", "failed", "cancelled"):
                raise ConfigError("job_id", f"job {jid} is already {state}: nothing to cancel")
            _note(daemon, jid, cancelled_by=user)
            daemon.cancel(jid, reply)
    except Exception as exc:  # noqa: BLE001 - nothing a client sends may kill the daemon
        reply(False, error_body(exc))


def declare_attributed(daemon):
    """Declare the ``as/<user>`` queryable of a lab daemon (``None`` for any other, with the reason
    logged); call once the daemon's session is open."""
    from scanctl.service.lab import attributes_identity

    ok, why = attributes_identity(daemon.zenoh_config, daemon.scanner.name, daemon.listen, daemon.connect)
    if not ok:
        log.info("jobs are not attributed to users (%s): %s/as/<user>/... is not served", why, daemon.prefix)
        return None
    log.info("jobs are attributed to the user in %s/as/<user>/... (%s)", daemon.prefix, why)
    return daemon.session.declare_queryable(f"{daemon.prefix}/as/*/jobs/**",
                                            lambda q: _on_attributed(daemon, q))
