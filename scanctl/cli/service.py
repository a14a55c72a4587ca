"""``scanctl daemon``, ``submit``, ``status``, ``cancel``: the daemon and its clients over Zenoh."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from plant_sim.schema import read_yaml
from scanctl.config.scanner import default_configs_dir, load_scanner
from scanctl.service.client import Client
from scanctl.service.settings import DEFAULT_ENDPOINT

__all__ = ["add_daemon_commands"]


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


def _failure(b: dict[str, Any]) -> str:
    """``<field>: <reason>`` of a failed job (``<reason>`` alone from an old journal without one)."""
    return f"{b['field']}: {b.get('error')}" if b.get("field") else str(b.get("error"))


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
    if not ok and "job_id" in body:  # a job that ran and did not end done
        if body.get("state") == "failed":
            print(f"job {body['job_id']}: failed: {_failure(body)}", file=sys.stderr)
        else:
            print(f"job {body['job_id']}: {body.get('state')}", file=sys.stderr)
        return 1
    return _out(args, ok, body, human)


def cmd_status(args) -> int:
    with _client(args) as c:
        ok, body = c.status(args.job_id)

    def human(b):
        rows = b["jobs"] if "jobs" in b else [b]
        for j in rows:
            extra = f"  {_failure(j)}" if j.get("error") else ""
            print(f"{j['job_id']}  {j['state']:<9} {100 * (j.get('progress') or 0):5.1f} %{extra}")
    return _out(args, ok, body, human)


def cmd_cancel(args) -> int:
    with _client(args) as c:
        ok, body = c.cancel(args.job_id)
    return _out(args, ok, body, lambda b: print(f"job {b['job_id']}: {b['state']}"))


def cmd_daemon(args) -> int:
    from scanctl.runtime.backends import driver_factory
    from scanctl.service.daemon import Daemon, serve

    sc = load_scanner(args.scanner)
    settings = sc.daemon
    if args.results:
        settings = replace(settings, results_dir=Path(args.results).resolve())
    factory = driver_factory(args.backend, sc.backend_kind)
    # --listen, else the --zenoh-config file's listen/endpoints, else daemon.listen (a conflict is logged)
    d = Daemon(sc, settings, factory, zenoh_config=args.zenoh_config, clock=args.clock,
               listen=[args.listen] if args.listen else None)
    return serve(d)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scanner-name", default="tube0", help="scanner name in the key expressions")
    p.add_argument("--connect", default=DEFAULT_ENDPOINT, help="the daemon's zenoh endpoint")
    p.add_argument("--zenoh-config", help="zenoh json5 config (auth, ACL, TLS)")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for a reply")
    p.add_argument("--json", action="store_true")


def add_daemon_commands(sub: argparse._SubParsersAction) -> None:
    """The ``daemon``, ``submit``, ``status`` and ``cancel`` subcommands."""
    from scanctl.runtime.backends import BACKENDS

    d = sub.add_parser("daemon", help="serve scan jobs over zenoh")
    d.add_argument("--scanner", default=str(default_configs_dir() / "scanner-sil.yaml"))
    d.add_argument("--zenoh-config", help="zenoh json5 config (auth, ACL, TLS); its listen/endpoints, if "
                   "any, win over the scanner's daemon.listen")
    d.add_argument("--listen", help="zenoh endpoint to listen on (default: the --zenoh-config file's "
                   "listen/endpoints, else the scanner's daemon.listen)")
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
    c = sub.add_parser("cancel", help="cancel a queued, planning or running job")
    c.add_argument("job_id")
    _common(c)
    c.set_defaults(func=cmd_cancel)
