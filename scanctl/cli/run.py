"""``scanctl run``: plan and run one scan job against a backend, save results, print metrics."""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

from drivers.base import DriverError
from drivers.zenoh_driver import NoPlant
from plant_sim.cache import model_from
from plant_sim.schema import ConfigError
from scanctl.config.job import MODES, load_job
from scanctl.config.scanner import default_configs_dir, load_scanner
from scanctl.runtime.admission import check_cost, estimate
from scanctl.runtime.backends import BACKENDS, DEFAULT_BACKEND, driver_factory
from scanctl.runtime.run import Run, RunHooks, setup

__all__ = ["add_run_command", "cmd_run", "print_run", "default_results_dir", "start_table"]


# 2: bad input
EXIT_DONE, EXIT_FAILED, EXIT_SERVICE, EXIT_SATURATED, EXIT_SUPERVISED = 0, 1, 3, 4, 5


def default_results_dir(job_hash: str) -> Path:
    """``results/<UTC time>-<job hash>``, with ``-2``, ``-3``, … when that folder exists."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    base = Path("results") / f"{stamp}-{job_hash}"
    out, k = base, 1
    while out.exists():
        k += 1
        out = base.with_name(f"{base.name}-{k}")
    return out


def writable_file(value: str, flag: str) -> Path:
    """A file the run may create: its folder is a folder (or can be made), it is not a folder."""
    p = Path(value)
    if p.is_dir():
        raise ConfigError(flag, f"{p} is a folder, give a file name")
    for parent in [p.parent, *p.parent.parents]:
        if parent.exists():
            if not parent.is_dir():
                raise ConfigError(flag, f"cannot create {p}: {parent} is a file, not a folder")
            break
    return p


def results_folder(value: str | None, job_hash: str, force: bool) -> Path:
    """The results folder, checked before anything runs: a file there, or an earlier run's results,
    are refused (``--force`` overwrites a results folder)."""
    if value is None:
        return default_results_dir(job_hash)
    p = Path(value)
    for parent in [p, *p.parents]:
        if parent.exists():
            if not parent.is_dir():
                raise ConfigError("--results", f"{parent} is a file, not a folder: the results would "
                                  f"have nowhere to go")
            break
    if p.is_dir() and any(p.iterdir()) and not force:
        raise ConfigError("--results", f"{p} already holds files (an earlier run?): give another folder, "
                          f"or --force to overwrite its results")
    return p


def cmd_run(args: argparse.Namespace) -> int:
    job = load_job(args.job or default_configs_dir() / "jobs" / "paper-raster.yaml")
    if args.mode:
        job = replace(job, control=replace(job.control, mode=args.mode))
    scanner = load_scanner(args.scanner or default_configs_dir() / "scanner-sil.yaml")
    out = results_folder(args.results, job.hash(), args.force)  # checked before anything runs
    check_cost(job, estimate(job, rrd=bool(args.rrd)), scanner.limits, out)  # memory, disk: before planning
    if args.rrd:
        writable_file(args.rrd, "--rrd")
    start = start_table(args.start_table)  # checked against the planned table before anything runs
    s = setup(job, scanner, clock=args.clock)
    telemetry, viewer = None, args.viewer
    if args.rrd or viewer:
        from scanctl.runtime.telemetry import RerunTelemetry, viewer_unreachable

        if viewer and viewer != "spawn" and (where := viewer_unreachable(viewer)) is not None:
            print(f"warning: telemetry not delivered: no Rerun viewer is listening at {where}; the run "
                  f"goes on without it (start the viewer first, or save with --rrd PATH)", file=sys.stderr)
            viewer = None
    if args.rrd or viewer:
        plant = model_from(scanner.plant_model_path) if scanner.plant_model_path else None
        try:
            telemetry = RerunTelemetry(args.rrd, viewer, design=s.design, plant=plant)
        except RuntimeError as exc:  # rerun's word for a viewer URL it cannot use
            if not viewer:
                raise
            raise ConfigError("--viewer", f"{viewer}: {exc}") from exc
    factory = driver_factory(args.backend, scanner.backend_kind, endpoint=args.plant_endpoint,
                             zenoh_config=args.zenoh_config, name=args.plant_name)
    try:
        m = Run(s, factory, out, RunHooks(telemetry=telemetry), start).run()
    except DriverError as exc:  # the backend could not be opened: nothing ran, nothing to ramp
        if args.json:
            print(json.dumps({"state": "faulted", "reason": "fault", "error": str(exc)}))
        print(f"error: backend: {exc}", file=sys.stderr)
        # no plant answered: a service error; one that answered and refused (a smaller range): faulted
        return EXIT_SERVICE if isinstance(exc, NoPlant) else EXIT_FAILED
    if args.json:
        print(json.dumps(m))
    else:
        print_run(m)
    return exit_code(m)


def start_table(value: str | None):
    """The ``--start-table`` file (a learned ``learned_table.npz``, or any table file), or ``None``;
    errors name the flag."""
    if value is None:
        return None
    from scanctl.planning.table import load_table

    if not Path(value).is_file():
        raise ConfigError("--start-table", f"no table file {value}")
    try:
        return load_table(value)
    except ConfigError as exc:
        raise ConfigError("--start-table", f"{exc.field}: {exc.reason}") from exc


def exit_code(m: dict) -> int:
    """0: done and clean; 1: faulted, cancelled or interrupted; 4: done, but the outputs saturated;
    5: stopped by the supervisor (an unstable loop) or the sensor over-ranged. A job of frames
    gets its worst frame's (:mod:`scanctl.runtime.outcome`)."""
    if m["error"]:
        print(f"error: {m['error']}", file=sys.stderr)
    sup = m.get("supervisor")
    if sup:
        print(f"error: frame {sup.get('frame', 1)} stopped by the supervisor: {sup['message']}; the scan is "
              f"not trustworthy", file=sys.stderr)
        return EXIT_SUPERVISED
    if not (m["state"] == "stopped" and m["reason"] == "done"):
        return EXIT_FAILED
    if m.get("saturated"):
        frames = m.get("saturated_frames") or []
        where = f" in frame{'s' if len(frames) > 1 else ''} {', '.join(map(str, frames))}" if len(
            m.get("frames") or []) > 1 and frames else ""
        print(f"error: the outputs saturated{where} ({m['clamps']} clamps in the last frame): the scan is "
              f"not the planned one", file=sys.stderr)
        return EXIT_SATURATED
    return EXIT_DONE


def _nm(v: float | None) -> str:
    return "     n/a" if v is None else f"{v * 1e9:8.2f}"


def print_run(m: dict) -> None:
    """The run's summary for people (never fails on a partial run: a value it lacks is n/a)."""
    nm = lambda d: f"x {_nm(d['x'])} nm   y {_nm(d['y'])} nm"  # noqa: E731
    v = lambda d: f"x {d['x']:8.3f} V    y {d['y']:8.3f} V"  # noqa: E731
    print(f"{m['mode']} run, {m['clock']} clock at {m['rate_hz']:g} Hz: {m['state']} ({m['reason']})"
          + (f": {m['error']}" if m["error"] else ""))
    print(f"  ticks          {m['ticks']} of {m['ticks_planned']}  ({m['ticks_per_s']:.0f} ticks/s)")
    print(f"  RMS error      {nm(m['rms_error_m'])}   (active samples vs the desired raster)")
    print(f"  max error      {nm(m['max_error_m'])}")
    print(f"  RMS u_ff       {v(m['u_ff_rms_v'])}")
    print(f"  RMS u_fb       {v(m['u_fb_rms_v'])}")
    if m["clock"] == "realtime":
        lat = m["lateness_us"]
        print(f"  lateness       p50 {lat['p50']:.1f} µs  p99 {lat['p99']:.1f} µs  max {lat['max']:.1f} µs, "
              f"{m['overruns']} overruns")
    pl = m.get("planner") or {}
    if pl.get("transition_s") and pl.get("transition_s_requested") and \
            pl["transition_s"] != pl["transition_s_requested"]:
        print(f"  planner        transition lengthened from {pl['transition_s_requested'] * 1e3:.4g} ms to "
              f"{pl['transition_s'] * 1e3:.4g} ms to fit the amplifier")
    sat = m.get("saturation") or {}
    if m["clamps"] or sat.get("saturated"):
        t = sat.get("time_at_limit_s", {"x": 0.0, "y": 0.0})
        print(f"  SATURATED      {m['clamps']} commands clamped to the amplifier range; at the limit "
              f"{t['x'] * 1e3:.3g} ms (x), {t['y'] * 1e3:.3g} ms (y)")
    if m.get("ramp_ticks"):
        print(f"  stop ramp      {m['ramp_ticks']} ticks to 0 V; last command {m['final_command_v']} V")
    frames = m.get("frames") or []
    if len(frames) > 1:
        for r in frames:
            print(f"  frame {r['frame']:<4d}     RMS x {_nm(r['rms_x_m'])} nm   y {_nm(r['rms_y_m'])} nm"
                  + (f"   ({r['learning']})" if r.get("learning") else "")
                  + (f"   {r['late_ticks']} late ticks" if r.get("late_ticks") else ""))
    lr = m.get("learning") or {}
    if lr.get("stop_reason"):
        print(f"  learning       stopped: {lr['stop_reason']}")
    if lr.get("clipped_samples"):
        print(f"  learning       {lr['clipped_samples']} table samples clipped to the amplifier's "
              f"range / slew")
    print(f"  results        {m['result_path']}")


def add_run_command(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="plan and run a scan job (against a plant process on Zenoh by default)")
    p.add_argument("job", nargs="?", default=None,
                   help="job YAML (default: the shipped configs/jobs/paper-raster.yaml)")
    p.add_argument("--scanner", default=None,
                   help="scanner YAML (default: the shipped configs/scanner-sil.yaml)")
    p.add_argument("--backend", choices=sorted(BACKENDS), default=None,
                   help=f"zenoh: plant process (SIL); sim: in-process plant "
                        f"(default: the scanner's backend.kind, else {DEFAULT_BACKEND})")
    p.add_argument("--plant-endpoint", help="zenoh: use the plant running at this endpoint, e.g. "
                   "tcp/127.0.0.1:7447 (default: start one on a free loopback port)")
    p.add_argument("--plant-name", help="zenoh: the plant's name (default: the scanner's backend.name)")
    p.add_argument("--zenoh-config", help="zenoh: Zenoh json5 config (TLS, user/password, access control)")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default=None,
                   help="override the scanner's loop.clock")
    p.add_argument("--mode", choices=MODES, default=None, help="override the job's control.mode")
    p.add_argument("--rrd", help="save a Rerun recording here")
    p.add_argument("--viewer", nargs="?", const="spawn", default=None,
                   help="stream to a Rerun viewer: spawn one, or give its gRPC URL")
    p.add_argument("--results", help="results directory (default results/<time>-<job hash>)")
    p.add_argument("--start-table",
                   help="start from this learned table (a results folder's learned_table.npz)")
    p.add_argument("--force", action="store_true",
                   help="overwrite the results in an existing --results folder")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=cmd_run)
