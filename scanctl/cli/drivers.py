"""``scanctl drivers`` (what is installed) and ``scanctl driver check KIND`` (the driver contract).

``driver check`` builds the kind's drivers as a run would (the scanner's range, gain, sensor and
``backend.<kind>`` section), runs every rule of :mod:`drivers.contract` against them, with short
loops of the project's own :class:`scanctl.runtime.loop.ControlLoop`, and prints one line per
rule. Exit codes: 0 every rule passed (or was skipped with its reason), 1 a rule failed, 2 bad
input (an unknown kind, a bad scanner file or setting).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace

import numpy as np

from drivers.contract import RULES, CheckSetup, LoopRun, check
from drivers.registry import installed, kind
from plant_sim.schema import ConfigError, number
from scanctl.config.controller import ControllerSettings
from scanctl.config.scanner import default_configs_dir, load_scanner
from scanctl.runtime.backends import driver_context, driver_factory, kind_settings
from scanctl.runtime.loop import ControlLoop
from scanctl.runtime.run import RunSetup

__all__ = ["add_drivers_commands", "check_setup", "loop_runner"]


def cmd_drivers(args: argparse.Namespace) -> int:
    rows = [i.describe() for i in installed().values()]
    if args.json:
        print(json.dumps({"drivers": rows}))
        return 0
    for r in rows:
        pkg = f"{r['package']} {r['version']}" if r["package"] else "?"
        print(f"{r['name']:<12} {pkg:<28} {r['error'] or r['summary']}")
        for s in r["settings"]:
            print(f"{'':<14}backend.{r['name']}.{s['name']} = {s['default']!r}: {s['doc']}")
    return 0


def loop_runner(s: RunSetup):
    """``run_loop`` of :class:`drivers.contract.CheckSetup`: a feedforward-only ControlLoop with
    the scanner's loop settings (stop ramp) on the given clock."""
    def run_loop(make, u_ff: np.ndarray, Ts: float, clock: str, on_progress) -> LoopRun:
        drv = make(clock)
        loop = ControlLoop(drv, Ts, u_ff, np.zeros_like(u_ff), False, ControllerSettings(),
                           replace(s.loop, clock=clock))
        loop.arm()
        progress = None if on_progress is None else (lambda n, N: on_progress(loop, n))
        out = loop.run(progress)
        rec = loop.rec
        return LoopRun(out.reason, out.state.value, out.error, out.ticks, loop.n_ramp,
                       rec.u[:rec.n].copy(), drv)
    return run_loop


def check_setup(name: str, s: RunSetup, Ts: float) -> CheckSetup:
    """The :class:`CheckSetup` of kind ``name`` on setup ``s`` at period ``Ts`` (settings checked)."""
    k = kind(name, "KIND")
    kind_settings(name, k, s)  # a bad backend.<kind> section: exit 2 before any rule
    factory = driver_factory(name)

    def make(clock: str):
        return factory(replace(s, loop=replace(s.loop, clock=clock)), Ts)

    return CheckSetup(name, k, driver_context(s, Ts), make, loop_runner(s))


def cmd_check(args: argparse.Namespace) -> int:
    scanner = load_scanner(args.scanner or default_configs_dir() / "scanner-sil.yaml")
    rate = number(args.rate_hz, "--rate-hz", lo=1.0, hi=1e7)
    only = None
    if args.rule:
        for r in args.rule:
            if r not in RULES:
                raise ConfigError("--rule", f"no rule {r!r} (rules: {', '.join(RULES)})")
        only = args.rule
    s = RunSetup(None, scanner, None, scanner.controller, scanner.loop, scanner.sensor, scanner.dac)
    cs = check_setup(args.kind, s, 1.0 / rate)

    def say(row: dict) -> None:
        mark = {"pass": "ok  ", "fail": "FAIL", "skip": "skip"}[row["status"]]
        print(f"{mark} {row['rule']:<15} {row['message']}", file=sys.stderr if args.json else sys.stdout)

    rows = check(cs, only, on_rule=say)
    failed = [r["rule"] for r in rows if r["status"] == "fail"]
    if args.json:
        print(json.dumps({"kind": args.kind, "scanner": str(scanner.path), "rate_hz": rate,
                          "passed": not failed, "failed": failed, "rules": rows}))
    else:
        print(f"{args.kind}: {'every rule holds' if not failed else 'FAILED: ' + ', '.join(failed)} "
              f"({sum(r['status'] == 'skip' for r in rows)} skipped)")
    return 1 if failed else 0


def add_drivers_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("drivers", help="list the installed driver kinds (backend.kind)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_drivers)
    d = sub.add_parser("driver", help="driver tools")
    dsub = d.add_subparsers(dest="driver_cmd", required=True)
    c = dsub.add_parser("check", help="run the driver contract against an installed driver kind")
    c.add_argument("kind", help="the driver kind (`scanctl drivers` lists them)")
    c.add_argument("--scanner", default=None,
                   help="scanner YAML (default: the shipped configs/scanner-sil.yaml)")
    c.add_argument("--rate-hz", type=float, default=50_000.0,
                   help="the loop rate of the check (default 50 kHz)")
    c.add_argument("--rule", action="append", help="run only this rule (repeatable)")
    c.add_argument("--json", action="store_true", help="print one JSON object")
    c.add_argument("-q", "--quiet", action="store_true", help="no log lines on stderr")
    c.set_defaults(func=cmd_check)
