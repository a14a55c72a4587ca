"""A client of the scan-job daemon over Zenoh, for scripts and the ``scanctl`` commands.

::

    from scanctl.service.client import Client
    with Client("tube0", "tcp/127.0.0.1:7447") as c:
        ok, body = c.submit(job_dict)
        record = c.wait(body["job_id"])
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from typing import Any

from plant_sim.schema import ServiceError
from scanctl.service.journal import TERMINAL
from scanctl.service.session import open_session
from scanctl.service.settings import DEFAULT_ENDPOINT

__all__ = ["TERMINAL", "NoReply", "Client"]



class NoReply(ServiceError):
    """Nobody (allowed to) answered a query."""


class Client:
    """A Zenoh session to one scanner's daemon."""

    def __init__(self, scanner: str, connect: str = DEFAULT_ENDPOINT, zenoh_config: str | None = None,
                 timeout_s: float = 5.0):
        self.prefix = f"scanctl/{scanner}"
        self.connect = connect
        self.timeout = timeout_s
        self.session = open_session(connect=[connect], config_file=zenoh_config)

    def close(self) -> None:
        self.session.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def ask(self, key: str, payload: bytes | None = None) -> tuple[bool, dict[str, Any]]:
        """(ok, body) of the daemon's reply; :class:`NoReply` when nobody (allowed) answers."""
        sel = f"{self.prefix}/{key}"
        for r in self.session.get(sel, payload=payload, timeout=self.timeout):
            if r.ok is not None:
                return True, json.loads(r.ok.payload.to_bytes())
            return False, json.loads(r.err.payload.to_bytes())
        raise NoReply(f"no reply on {sel} within {self.timeout:g} s: is `scanctl daemon` running for "
                      f"this scanner at {self.connect}, and may this session use it?")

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
