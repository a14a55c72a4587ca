"""``scanctl daemon``, ``submit``, ``status``, ``cancel``: the daemon and its clients over Zenoh."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from plant_sim.schema import ServiceError, read_yaml

from .scanner import default_configs_dir, load_scanner
from .zsession import DEFAULT_ENDPOINT, open_session

TERMINAL = ("done", "failed", "cancelled")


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
        return self.ask(f"jobs/{job_id}/cancel")

    def wait(self, job_id: str, poll_s: float = 0.2, say=None) -> dict[str, Any]:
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


def _client(args) -> Client:
    return Client(args.scanner_name, args.connect, args.zenoh_config, args.timeout)


def _out(args, ok: bool, body: dict[str, Any], human) -> int:
    if args.json:
        print(json.dumps(body))
    elif ok:
        human(body)
    if not ok:
        print(f"error: {body.get('field')}: {body.get('error')}", file=sys.stderr)
        return 2
    return 0


def cmd_submit(args) -> int:
    job = read_yaml(args.job, "job file")
    with _client(args) as c:
        ok, body = c.submit(job)
        if ok and args.wait:
            body = c.wait(body["job_id"], say=None if args.json else lambda m: print(m, file=sys.stderr))
            ok = body.get("state") == "done"
            if not ok and args.json:
                print(json.dumps(body))
                return 1

    def human(b):
        print(f"job {b['job_id']}: {b['state']}")
        if b.get("metrics"):
            r = b["metrics"]["rms_error_m"]
            print(f"  RMS error x {r['x'] * 1e9:.2f} nm, y {r['y'] * 1e9:.2f} nm; results {b.get('result')}")
    if not ok and "error" in body and "job_id" in body:  # a job that ran and failed
        print(f"job {body['job_id']}: {body['state']}: {body['error']}", file=sys.stderr)
        return 1
    return _out(args, ok, body, human)


def cmd_status(args) -> int:
    with _client(args) as c:
        ok, body = c.status(args.job_id)

    def human(b):
        rows = b["jobs"] if "jobs" in b else [b]
        for j in rows:
            extra = f"  {j['error']}" if j.get("error") else ""
            print(f"{j['job_id']}  {j['state']:<9} {100 * (j.get('progress') or 0):5.1f} %{extra}")
    return _out(args, ok, body, human)


def cmd_cancel(args) -> int:
    with _client(args) as c:
        ok, body = c.cancel(args.job_id)
    return _out(args, ok, body, lambda b: print(f"job {b['job_id']}: {b['state']}"))


def cmd_daemon(args) -> int:
    from .daemon import Daemon, parse_daemon, serve
    from .run_cmd import BACKENDS

    sc = load_scanner(args.scanner)
    settings = parse_daemon(sc.sections.get("daemon"), sc.path.parent)
    if args.listen:
        settings = type(settings)(**{**settings.__dict__, "listen": (args.listen,)})
    if args.results:
        settings = type(settings)(**{**settings.__dict__, "results_dir": Path(args.results).resolve()})
    from drivers.zenoh_settings import parse_backend

    kind, _ = parse_backend(sc.sections.get("backend"), sc.path.parent)
    factory = BACKENDS[args.backend or kind or "zenoh"]
    d = Daemon(sc, settings, factory, zenoh_config=args.zenoh_config, clock=args.clock)
    return serve(d)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scanner-name", default="tube0", help="scanner name in the key expressions")
    p.add_argument("--connect", default=DEFAULT_ENDPOINT, help="the daemon's zenoh endpoint")
    p.add_argument("--zenoh-config", help="zenoh json5 config (auth, ACL, TLS)")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for a reply")
    p.add_argument("--json", action="store_true")


def add_daemon_commands(sub: argparse._SubParsersAction) -> None:
    from .run_cmd import BACKENDS

    d = sub.add_parser("daemon", help="serve scan jobs over zenoh")
    d.add_argument("--scanner", default=str(default_configs_dir() / "scanner-sil.yaml"))
    d.add_argument("--zenoh-config", help="zenoh json5 config (auth, ACL, TLS)")
    d.add_argument("--listen", help="zenoh endpoint to listen on (default: the scanner's daemon.listen)")
    d.add_argument("--results", help="results directory (default: the scanner's daemon.results_dir)")
    d.add_argument("--backend", choices=sorted(BACKENDS), default=None,
                   help="driver backend (default: the scanner's backend.kind, else zenoh)")
    d.add_argument("--clock", choices=("lockstep", "realtime"), default=None)
    d.set_defaults(func=cmd_daemon)
    s = sub.add_parser("submit", help="submit a job to a daemon")
    s.add_argument("job", help="job YAML or JSON file")
    s.add_argument("--wait", action="store_true", help="wait until it has finished")
    _common(s)
    s.set_defaults(func=cmd_submit)
    t = sub.add_parser("status", help="state of one job, or of all")
    t.add_argument("job_id", nargs="?")
    _common(t)
    t.set_defaults(func=cmd_status)
    c = sub.add_parser("cancel", help="cancel a queued or running job")
    c.add_argument("job_id")
    _common(c)
    c.set_defaults(func=cmd_cancel)
