"""``scanctl commission``: identify the tube, check the model, design and check the loops, and
write a scanner that scans with it (:mod:`scanctl.identify.commission`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from drivers.base import DriverError
from plant_sim.schema import ConfigError, integer, number
from scanctl.cli.identify import stopped
from scanctl.config.scanner import default_configs_dir, load_scanner
from scanctl.runtime.backends import BACKENDS, driver_factory
from scanctl.runtime.hooks import RunStopped

__all__ = ["add_commission_command", "cmd_commission", "NOT_COMMISSIONED"]

NOT_COMMISSIONED = 2  # the tube could not be commissioned: no scanner file (as bad input: no job ran)


def summary(res: Any) -> dict[str, Any]:
    """The ``--json`` object."""
    d: dict[str, Any] = {"ok": res.ok, "reason": res.reason, "out": str(res.out), "files": res.files,
                         "wall_s": res.wall_s, "plant_time_s": res.plant_time_s}
    if res.ident is not None:
        m = res.ident.fit.model
        d.update(f_hz=m.f_hz.tolist(), verdict=res.ident.verdict.as_dict(),
                 uncertainty=m.meta.get("uncertainty"))
    d["loops"] = [{"job": lp.job, "mode": lp.mode, "s_max": lp.s_max, "worst_radius": lp.worst_radius,
                   "stable": lp.stable} for lp in res.loops]
    return d


def cmd_commission(args: argparse.Namespace) -> int:
    from scanctl.identify.commission import commission

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ConfigError("--out", f"{out} is a file, give a folder")
    jobs = [Path(j) for j in (args.jobs or [default_configs_dir() / "jobs" / "paper-raster.yaml"])]
    for j in jobs:
        if not j.is_file():
            raise ConfigError("--jobs", f"no job file {j}")
    periods = integer(args.periods, "--periods", lo=1, hi=100)
    settle = integer(args.settle_periods, "--settle-periods", lo=0, hi=100)
    amplitude = None if args.amplitude is None else number(args.amplitude, "--amplitude", lo=1e-9, hi=1e4)
    scanner = load_scanner(args.scanner)
    factory = driver_factory(args.backend, scanner.backend_kind, endpoint=args.plant_endpoint,
                             zenoh_config=args.zenoh_config)
    try:
        res = commission(scanner, factory, out, jobs, hysteresis=args.hysteresis, force=args.force,
                         periods=periods, settle_periods=settle, amplitude_v=amplitude)
    except (DriverError, RunStopped) as exc:  # the experiment did not run to its end: nothing written
        return stopped(exc, args.json)
    s = summary(res)
    if args.json:
        print(json.dumps(s))
    else:
        print(f"{'commissioned' if res.ok else 'NOT commissioned'} {scanner.name} in {res.wall_s:.1f} s "
              f"({res.plant_time_s:.2f} s of plant time): {res.out}")
        for name, path in res.files.items():
            print(f"  {name}: {path}")
    if not res.ok:
        print(f"error: commission: {res.reason}; no scanner file written", file=sys.stderr)
        return NOT_COMMISSIONED
    return 0


def add_commission_command(sub: argparse._SubParsersAction) -> None:
    """The ``commission`` subcommand."""
    p = sub.add_parser("commission", help="identify a tube, check the model and the loops, write a scanner")
    p.add_argument("--scanner", required=True,
                   help="the scanner YAML as it is (its design model: the FE model)")
    p.add_argument("--out", required=True, help="folder: scanner.yaml, model.npz, report.md, frf.png")
    p.add_argument("--hysteresis", action="store_true", help="identify the hysteresis and creep first")
    p.add_argument("--jobs", nargs="+",
                   help="jobs whose loops are designed and checked (default: the paper raster)")
    p.add_argument("--backend", choices=sorted(BACKENDS), default=None,
                   help="zenoh: plant process (SIL); sim: in-process (default: the scanner's backend.kind)")
    p.add_argument("--plant-endpoint", help="zenoh: a plant already running at this endpoint")
    p.add_argument("--zenoh-config", help="zenoh: Zenoh json5 config")
    p.add_argument("--periods", type=int, default=4, help="multisine periods averaged per axis (default 4)")
    p.add_argument("--settle-periods", type=int, default=2, help="periods dropped while the modes settle")
    p.add_argument("--amplitude", type=float, default=None, help="commanded volts per multisine bin")
    p.add_argument("--force", action="store_true",
                   help="write a model that fails the gate, marked meta.forced (never a scanner file)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=cmd_commission)
