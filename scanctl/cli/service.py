"""``scanctl daemon``, ``submit``, ``status``, ``cancel``, ``router``, ``scanners``, ``watch``: the
daemon, the lab's router and their clients over Zenoh."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from plant_sim.schema import read_yaml
from scanctl.cli.lab import check_exposure
from scanctl.config.daemon import DEFAULT_ENDPOINT
from scanctl.config.scanner import default_configs_dir, load_scanner
from scanctl.service.client import Client

__all__ = ["add_daemon_commands"]


def _timeout(args) -> float:
    from plant_sim.schema import number

    return number(args.timeout, "--timeout", lo=0.0, lo_open=True, hi=3600.0)


def _endpoint(args) -> str:
    """``--connect``, else the first connect endpoint of the ``--zenoh-config`` file (a lab user's
    names its router), else :data:`DEFAULT_ENDPOINT`; kept in ``args.connect`` for messages."""
    if args.connect is None:
        from scanctl.service.lab import file_endpoints

        args.connect = (file_endpoints(args.zenoh_config, "connect") or [DEFAULT_ENDPOINT])[0]
    return args.connect


def _client(args) -> Client:
    from scanctl.config.scanner import check_scanner_name

    return Client(check_scanner_name(args.scanner_name, "--scanner-name"), _endpoint(args), args.zenoh_config,
                  _timeout(args))


def _out(args, ok: bool, body: dict[str, Any], human) -> int:
    if args.json:
        print(json.dumps(body))
    elif ok:
        human(body)
    if not ok:
        print(f"error: {body.get('field')}: {body.get('error')}", file=sys.stderr)
        return 3 if body.get("service") else 2  # the daemon's own trouble (its store) is not bad input
    return 0


def _failure(b: dict[str, Any]) -> str:
    """``<field>: <reason>`` of a failed job (``<reason>`` alone from an old journal without one)."""
    return f"{b['field']}: {b.get('error')}" if b.get("field") else str(b.get("error"))


def cmd_submit(args) -> int:
    job = read_yaml(args.job, "job file")
    with _client(args) as c:
        ok, body = c.submit(job)
        if ok and args.wait:
            try:
                body = c.wait(body["job_id"], say=None if args.json else lambda m: print(m, file=sys.stderr))
            except KeyboardInterrupt:  # only the waiting ends: the job is the daemon's
                print(f"interrupted: job {body['job_id']} goes on at the daemon (scanctl cancel "
                      f"{body['job_id']} stops it)", file=sys.stderr)
                return 1
            ok = body.get("state") == "done"
            if not ok and args.json:
                print(json.dumps(body))
                return int(body.get("exit_code") or 1)  # 5: stopped by the supervisor, as scanctl run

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
        return int(body.get("exit_code") or 1)
    return _out(args, ok, body, human)


def cmd_status(args) -> int:
    if args.job_id is not None:
        _job_id(args.job_id)
    with _client(args) as c:
        ok, body = c.status(args.job_id)

    def human(b):
        rows = b["jobs"] if "jobs" in b else [b]
        for j in rows:
            extra = f"  {_failure(j)}" if j.get("error") else ""
            extra += f"  ({j.get('lost') or j.get('note')})" if j.get("lost") or j.get("note") else ""
            print(f"{j['job_id']}  {j['state']:<9} {100 * (j.get('progress') or 0):5.1f} %{_who(j)}{extra}")
    return _out(args, ok, body, human)


def _who(j: dict[str, Any]) -> str:
    """``  by alice, cancel asked by bob`` of a lab's job record (``""``: nobody recorded)."""
    who = [f"by {j['submitted_by']}"] if j.get("submitted_by") else []
    who += [f"cancel asked by {j['cancelled_by']}"] if j.get("cancelled_by") else []
    return "  " + ", ".join(who) if who else ""


def _job_id(value: str) -> str:
    """A job id as the daemon makes them: one Zenoh key chunk, not empty."""
    from plant_sim.schema import ConfigError
    from scanctl.config.scanner import KEY_CHARS

    if not value or value != value.strip() or KEY_CHARS & set(value):
        raise ConfigError("job_id", f"{value!r} is not a job id (12 hex digits, as submit printed)")
    return value


def cmd_cancel(args) -> int:
    _job_id(args.job_id)
    with _client(args) as c:
        ok, body = c.cancel(args.job_id)
    return _out(args, ok, body, lambda b: print(f"job {b['job_id']}: {b['state']}"))


def cmd_daemon(args) -> int:
    from scanctl.runtime.backends import driver_factory
    from scanctl.service.daemon import Daemon, nonblocking_log, serve

    nonblocking_log()  # no thread waits on a stderr nobody reads
    sc = load_scanner(args.scanner)
    settings = sc.daemon
    if args.results:
        settings = replace(settings, results_dir=Path(args.results).resolve())
    # through the log (a stderr nobody reads must not block the start); also in the ready line
    logging.getLogger(__name__).info("scanctl daemon: results in %s", settings.results_dir)
    factory = driver_factory(args.backend, sc.backend_kind)
    if not (args.connect or settings.connect):  # where it will listen, checked before anything opens
        from scanctl.service.session import file_listen_endpoints

        where = [args.listen] if args.listen else file_listen_endpoints(args.zenoh_config) or settings.listen
        check_exposure(list(where), args.zenoh_config, args.insecure, "--listen")
    # --listen, else the --zenoh-config file's listen/endpoints, else daemon.listen (a conflict is logged)
    d = Daemon(sc, settings, factory, zenoh_config=args.zenoh_config, clock=args.clock,
               listen=[args.listen] if args.listen else None, connect=args.connect or None)
    return serve(d)


def cmd_router(args) -> int:
    from scanctl.service.router import router_endpoints, serve_router

    listen = [args.listen] if args.listen else None
    check_exposure(router_endpoints(listen, args.zenoh_config), args.zenoh_config, args.insecure, "--listen")
    return serve_router(listen, args.zenoh_config)


def cmd_scanners(args) -> int:
    from scanctl.service.client import client_session, scanners

    timeout = _timeout(args)
    session = client_session(_endpoint(args), args.zenoh_config)
    try:
        rows = scanners(session, timeout)
    finally:
        session.close()
    if args.json:
        print(json.dumps({"scanners": rows}))
        return 0
    if not rows:
        print(f"no live scanner at {args.connect}")
    for r in rows:
        job = r.get("running") or r.get("planning") or "-"
        print(f"{r['scanner']:<16} {r['state']:<8} queued {r.get('queued', '?'):>3}  job {job}")
    return 0


def cmd_watch(args) -> int:
    import signal
    import threading
    import time

    import rerun as rr

    from plant_sim.schema import ConfigError
    from scanctl.cli.run import writable_file
    from scanctl.config.scanner import check_scanner_name
    from scanctl.runtime.telemetry import spawn_viewer
    from scanctl.service.client import client_session
    from scanctl.service.watch import Watch

    if not args.rrd and not args.viewer:
        raise ConfigError("--rrd", "give --rrd PATH (a recording) or --viewer [URL] (a live viewer)")
    if args.seconds is not None and not args.seconds > 0:
        raise ConfigError("--seconds", f"must be a positive number of seconds, got {args.seconds}")
    if args.scanner_name is not None:
        check_scanner_name(args.scanner_name, "--scanner-name")
    if args.rrd:
        writable_file(args.rrd, "--rrd").parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(application_id="scanctl-watch")
    sinks = []
    try:
        if args.viewer == "spawn":
            spawn_viewer(rec)
            sinks.append(rr.GrpcSink())
        elif args.viewer:
            sinks.append(rr.GrpcSink(args.viewer))
    except RuntimeError as exc:  # rerun's word for a URL it cannot use
        raise ConfigError("--viewer", f"{args.viewer}: {exc}") from exc
    try:
        if args.rrd:
            sinks.append(rr.FileSink(str(args.rrd)))
    except RuntimeError as exc:
        raise ConfigError("--rrd", f"{args.rrd}: {exc}") from exc
    rec.set_sinks(*sinks)
    session = client_session(_endpoint(args), args.zenoh_config)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda signum, frame: stop.set())
    w = Watch(session, rec, args.scanner_name)
    print(f"watching {args.scanner_name or 'every scanner'} at {args.connect}; Ctrl-C ends", file=sys.stderr)
    t_end = None if args.seconds is None else time.monotonic() + args.seconds
    while not stop.wait(0.2):
        if t_end is not None and time.monotonic() >= t_end:
            break
    w.close()
    session.close()
    rec.flush(timeout_sec=10.0)
    rec.disconnect()
    out = {"scanners": {n: {"samples": w.samples[n], "events": w.events[n]} for n in w.seen},
           "rrd": str(args.rrd) if args.rrd else None}
    if args.json:
        print(json.dumps(out))
    else:
        for n, c in out["scanners"].items():
            print(f"{n}: {c['samples']} samples, {c['events']} events")
    return 0


def _common(p: argparse.ArgumentParser, scanner: bool = True) -> None:
    if scanner:
        p.add_argument("--scanner-name", default="tube0", help="scanner name in the key expressions")
    p.add_argument("--connect", default=None,
                   help="zenoh endpoint of the daemon, or of the router it serves through (default: the "
                   f"--zenoh-config file's first connect endpoint, else {DEFAULT_ENDPOINT})")
    p.add_argument("--zenoh-config", help="zenoh json5 config (auth, ACL, TLS)")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for a reply")
    p.add_argument("--json", action="store_true")


def add_daemon_commands(sub: argparse._SubParsersAction) -> None:
    """The ``daemon``, ``submit``, ``status``, ``cancel``, ``router``, ``scanners`` and ``watch``
    subcommands."""
    from scanctl.runtime.backends import BACKENDS

    d = sub.add_parser("daemon", help="serve scan jobs over zenoh")
    d.add_argument("--scanner", default=str(default_configs_dir() / "scanner-sil.yaml"))
    d.add_argument("--zenoh-config", help="zenoh json5 config (auth, ACL, TLS); its listen/endpoints, if "
                   "any, win over the scanner's daemon.listen")
    d.add_argument("--listen", help="zenoh endpoint to listen on (default: the --zenoh-config file's "
                   "listen/endpoints, else the scanner's daemon.listen)")
    d.add_argument("--connect", action="append", default=None,
                   help="serve through the zenoh router at this endpoint (scanctl router) and listen "
                   "nowhere (default: the scanner's daemon.connect); repeat for several")
    d.add_argument("--results", help="results directory (default: the scanner's daemon.results_dir, else "
                   "the user's data folder ~/.local/share/scanctl/<scanner name>)")
    d.add_argument("--backend", choices=sorted(BACKENDS), default=None,
                   help="driver backend (default: the scanner's backend.kind, else zenoh)")
    d.add_argument("--clock", choices=("lockstep", "realtime"), default=None)
    d.add_argument("--insecure", action="store_true", help="listen on a non-loopback endpoint without "
                   "TLS client certificates anyway (a loud warning instead of a refusal)")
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
    r = sub.add_parser("router", help="a zenoh router the lab's daemons and clients connect to")
    r.add_argument("--listen", help=f"zenoh endpoint to listen on (default: the --zenoh-config file's "
                   f"listen/endpoints, else {DEFAULT_ENDPOINT})")
    r.add_argument("--zenoh-config", help="zenoh json5 config (auth, ACL, TLS)")
    r.add_argument("--insecure", action="store_true", help="listen on a non-loopback endpoint without "
                   "TLS client certificates anyway (a loud warning instead of a refusal)")
    r.set_defaults(func=cmd_router)
    ls = sub.add_parser("scanners", help="every live scanner: state, queue length, running job")
    _common(ls, scanner=False)
    ls.set_defaults(func=cmd_scanners, timeout=2.0)
    w = sub.add_parser("watch", help="stream the live telemetry of running scanners into Rerun")
    w.add_argument("--scanner-name", default=None, help="one scanner (default: every scanner)")
    w.add_argument("--rrd", help="save the recording here")
    w.add_argument("--viewer", nargs="?", const="spawn", default=None,
                   help="stream to a Rerun viewer: spawn one, or give its gRPC URL")
    w.add_argument("--seconds", type=float, default=None, help="stop after this long (default: Ctrl-C)")
    _common(w, scanner=False)
    w.set_defaults(func=cmd_watch)
