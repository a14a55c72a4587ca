"""``scanctl plan JOB --scanner SCANNER [-o TABLE.npz] [--json]``: a job to a feedforward table."""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from scanctl.config.job import load_job
from scanctl.config.scanner import default_configs_dir, load_scanner
from scanctl.planning.planner import plan
from scanctl.planning.table import FeedforwardTable

log = logging.getLogger(__name__)

__all__ = ["add_plan_command", "summary"]


def default_scanner() -> Path:
    return default_configs_dir() / "scanner-sil.yaml"


def summary(tab: FeedforwardTable, path: Path, plan_s: float) -> dict[str, Any]:
    """The ``--json`` object (all SI)."""
    m = tab.meta
    ratio = {ax: m["u_peak_v"][ax] / m["u_unc_peak_v"][ax] if m["u_unc_peak_v"][ax] > 0 else None
             for ax in ("x", "y")}
    return {
        "samples": tab.samples,
        "rate_hz": tab.rate_hz,
        "duration_s": tab.duration_s,
        "transition_s": m["transition_s"],
        "transition_s_requested": m["transition_s_requested"],
        "approach_s": m["approach_s"],
        "lines": m["lines"],
        "active_samples": int(np.count_nonzero(tab.active)),
        "u_peak_v": m["u_peak_v"],
        "u_unc_peak_v": m["u_unc_peak_v"],
        "peak_ratio": ratio,
        "slew_peak_v_per_s": m["slew_peak_v_per_s"],
        "limits": m["limits"],
        "planner": m["planner"],
        "warnings": m["warnings"],
        "notes": m["notes"],
        "range_mode": m["range_mode"],
        "active_range_m": m["active_range_m"],
        "peak_excursion_m": m["peak_excursion_m"],
        "turnaround_peak_m": m["turnaround_peak_m"],
        "job_hash": tab.job_hash,
        "model_hash": tab.model_hash,
        "plan_s": plan_s,
        "table_path": str(path),
    }


def print_summary(s: dict[str, Any]) -> None:
    print(f"table {s['table_path']}")
    print(f"  {s['lines']} lines, {s['samples']} samples at {s['rate_hz']:g} Hz, "
          f"{s['duration_s'] * 1e3:.2f} ms ({s['active_samples']} active), planned in "
          f"{s['plan_s'] * 1e3:.0f} ms")
    t, tr = s["transition_s"], s["transition_s_requested"]
    note = "" if t == tr else f" (lengthened from {tr * 1e3:.4g} ms)"
    print(f"  transition {t * 1e3:.4g} ms{note}, approach {s['approach_s'] * 1e3:.4g} ms")
    a, p = s["active_range_m"], s["peak_excursion_m"]
    print(f"  image {a['x'] * 1e6:.4g} × {a['y'] * 1e6:.4g} µm (range_mode {s['range_mode']}); y "
          f"turnarounds peak at ±{s['turnaround_peak_m'] * 1e6:.4g} µm, the run-up starts at "
          f"±{p['y'] * 1e6:.4g} µm")
    lim = s["limits"]
    for ax in ("x", "y"):
        r = s["peak_ratio"][ax]
        print(f"  u_{ax} peak {s['u_peak_v'][ax]:7.2f} V planned vs {s['u_unc_peak_v'][ax]:7.2f} V "
              f"uncompensated (ratio {r:.3f}); slew {s['slew_peak_v_per_s'][ax]:.3g} V/s")
    print(f"  amplifier ±{lim['limit_v']:g} V, {lim['slew_v_per_s']:.3g} V/s")
    c = s.get("controller")
    if c:
        print(f"  controller     designed for this job in {c['design_s']:.2f} s"
              f"{' (cached)' if c['cached'] else ''}: |S| max {c['s_max']:.2f}, spectral radius "
              f"{c['spectral_radius']:.6f}")


def cmd_plan(args: argparse.Namespace) -> int:
    args.job = args.job or str(default_configs_dir() / "jobs" / "paper-raster.yaml")
    job = load_job(args.job)
    scanner = load_scanner(args.scanner)
    model = scanner.design_model()
    t0 = time.perf_counter()
    tab = plan(job, scanner, model)
    plan_s = time.perf_counter() - t0
    out = Path(args.output) if args.output else Path.cwd() / f"{Path(args.job).stem}.npz"
    tab.save(out)
    for w in tab.meta["warnings"]:
        log.warning("warning: %s", w)
    for note in tab.meta["notes"]:
        log.debug("note: %s", note)
    s = summary(tab, out.resolve(), plan_s)
    if job.control.mode in ("feedback", "2dof") and scanner.controller.is_auto:
        # the controller this job will run, designed now (and cached for the run)
        from scanctl.feedback.design import controller_for
        from scanctl.planning.planner import model_hash

        ctl, auto = controller_for(scanner.controller, model.with_input_gain(scanner.amp_gain),
                                   1.0 / job.control.rate_hz, tab, job.control.mode, model_hash(model),
                                   scanner.amp_gain)
        s["controller"] = {"gains": "auto", "cached": auto.cached, "design_s": auto.design_s,
                           "s_max": auto.s_max, "spectral_radius": auto.spectral_radius,
                           "predicted_error_fraction": auto.predicted, "harmonics_hz": auto.harmonics}
    if args.json:
        print(json.dumps(s))
    else:
        print_summary(s)
    return 0


def add_plan_command(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plan", help="plan the feedforward table of a raster job (paper §3)")
    p.add_argument("job", nargs="?", default=None,
                   help="scan job YAML or JSON (default: the shipped configs/jobs/paper-raster.yaml)")
    p.add_argument("--scanner", default=str(default_scanner()),
                   help="scanner config YAML (default: configs/scanner-sil.yaml)")
    p.add_argument("-o", "--output", help="table .npz to write (default: ./JOB.npz)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_plan)
