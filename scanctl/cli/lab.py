"""``scanctl lab init``: the CA, certificates and Zenoh configs of a secured lab (see
:mod:`scanctl.service.lab`)."""

from __future__ import annotations

import argparse
import json
import sys

__all__ = ["add_lab_command", "check_exposure"]


def check_exposure(endpoints, config_file, insecure: bool, field: str) -> None:
    """Refuse to listen where the network may reach a daemon or router unauthenticated
    (:func:`scanctl.service.lab.exposure`), unless ``insecure``: then say so loudly on stderr.

    Parameters
    ----------
    endpoints : where it would listen.
    config_file : its ``--zenoh-config`` (TLS settings), or ``None``.
    insecure : ``--insecure`` was given.
    field : the flag named in the error.
    """
    from plant_sim.schema import ConfigError
    from scanctl.service.lab import exposure

    why = exposure(endpoints, config_file)
    if not why:
        return
    if not insecure:
        raise ConfigError(field, "; ".join(why) + ". Listen on tls/ with client certificates "
                          "(scanctl lab init), on 127.0.0.1, or pass --insecure to do it anyway")
    for w in why:
        print(f"WARNING: INSECURE: {w} (--insecure)", file=sys.stderr, flush=True)


def cmd_lab_init(args) -> int:
    from scanctl.service.lab import init_lab, plan_lab

    plan = plan_lab(args.scanners, args.users, router=args.router, plants=args.plants,
                    hosts=[h for h in (args.hosts or "").split(",") if h])
    out = init_lab(args.dir, plan, base_scanner=args.scanner, force=args.force, update=args.update)
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"lab in {out['lab']}: CA {out['ca']}; router {out['router']}")
    print(f"  certificates issued: {', '.join(out['issued']) or 'none'}")
    for s, ep in out["plants"].items():
        print(f"  scanner {s}: plant on {ep}")
    for name, m in out["members"].items():
        drives = f", drives {', '.join(m['scanners'])}" if m["scanners"] else ""
        print(f"  {name}: {m['role']}{drives} ({out['files'][name]})")
    print("keep ca.key off the lab network; give each member its own .key, .crt and .json5 and ca.crt")
    return 0


def add_lab_command(sub: argparse._SubParsersAction) -> None:
    """The ``lab`` command (``lab init``)."""
    from scanctl.config.scanner import default_configs_dir

    lab = sub.add_parser("lab", help="a secured lab network: mutual TLS, default-deny access by role")
    lsub = lab.add_subparsers(dest="lab_cmd", required=True)
    p = lsub.add_parser("init", help="make the lab's CA, certificates and Zenoh configs in DIR")
    p.add_argument("dir", help="the lab folder (created; holds the CA key: keep it private)")
    p.add_argument("--scanners", required=True, help="scanner names, e.g. a,b")
    p.add_argument("--users", required=True,
                   help="NAME:ROLE,...: observer, operator (every scanner) or operator=a+b (those only)")
    p.add_argument("--router", default="tls/127.0.0.1:7447", help="the router's tls/ endpoint")
    p.add_argument("--plants", help="S=tls/HOST:PORT,... (default: the router's host, port + 1, + 2, ...)")
    p.add_argument("--hosts", help="further host names or addresses for the certificates, comma separated")
    p.add_argument("--scanner", default=str(default_configs_dir() / "scanner-sil.yaml"),
                   help="scanner config to derive DIR/scanner-<s>.yaml from")
    p.add_argument("--update", action="store_true", help="keep the CA and certificates of the lab in DIR, "
                   "issue the missing ones, rewrite every config (restart the router to apply its ACL)")
    p.add_argument("--force", action="store_true", help="replace a lab already in DIR (a new CA)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_lab_init)
