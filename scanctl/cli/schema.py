"""``scanctl schema job|scanner [--check FILE ...]``: the JSON Schema of the job and scanner files.

The schema is generated from the same declarations the loaders check with, so a client in another
language can check a job before it sends it. ``--check`` checks files against it (the loaders
also check what joins several fields, and that model files exist).
"""

from __future__ import annotations

import argparse
import json

from plant_sim.schema import read_yaml, schema_errors
from scanctl.config.job import job_schema
from scanctl.config.scanner import scanner_schema

__all__ = ["add_schema_command", "SCHEMAS"]

SCHEMAS = {"job": job_schema, "scanner": scanner_schema}


def cmd_schema(args: argparse.Namespace) -> int:
    schema = SCHEMAS[args.kind]()
    if not args.check:
        print(json.dumps(schema) if args.json else json.dumps(schema, indent=2))
        return 0
    report = {path: schema_errors(read_yaml(path, f"{args.kind} file"), schema) for path in args.check}
    if args.json:
        print(json.dumps({"kind": args.kind, "valid": not any(report.values()), "errors": report}))
    else:
        for path, errors in report.items():
            print(f"{path}: {'conforms' if not errors else 'does not conform'}")
            for e in errors:
                print(f"  {e}")
    return 0 if not any(report.values()) else 2


def add_schema_command(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("schema", help="the JSON Schema of job or scanner files (or check files by it)")
    p.add_argument("kind", choices=sorted(SCHEMAS), help="which file: job or scanner")
    p.add_argument("--check", nargs="+", metavar="FILE", help="check these files against the schema "
                   "(exit 2 if one does not conform)")
    p.add_argument("--json", action="store_true", help="one JSON object (the schema on one line)")
    p.set_defaults(func=cmd_schema)
