"""Controller design benchmark (``gains: auto``): prints one JSON object.

1. Per rate (10, 20, 50, 100, 200 kHz), the paper raster at that rate: the cold design time
   (no cache at all, the rate's base included; median of 3: the method is deterministic), the
   time a repeat takes through the design cache, and the design's worst-case predicted error
   fraction on the design model's family (``family``: every mode ±2 %, static gain ±0.5 %;
   ``coupling``: what an x–y coupling carries over) and its max |S|.
2. Against today's ``scanctl tune --job configs/jobs/paper-raster.yaml --method search`` (the
   opt-in differential evolution of :mod:`scanctl.feedback.robust_tuning`, 60 generations): measured in
   this run for ``--generations`` generations (default 3) and extrapolated to 60, next to its
   recorded figure (≈ 4 min); ``--full`` runs all 60 (minutes).

Target: every cold design <= 2 s; a cached one in milliseconds.
Run: ``SCANCTL_CACHE=... python bench/tune.py [--full | --generations N]``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from scanctl.config.job import load_job  # noqa: E402
from scanctl.config.scanner import load_scanner  # noqa: E402
from scanctl.feedback.auto import auto_gains, job_controller  # noqa: E402
from scanctl.planning.planner import model_hash, plan  # noqa: E402

RATES = (10e3, 20e3, 50e3, 100e3, 200e3)
SEARCH_RECORDED_S = 240.0  # `tune --job --method search`: ≈ 4 min for 60 generations, measured here


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--full", action="store_true", help="run the whole 60-generation search")
    ap.add_argument("--generations", type=int, default=3, help="generations of the search to time")
    args = ap.parse_args()
    sc = load_scanner(ROOT / "configs" / "scanner-sil.yaml")
    job = load_job(ROOT / "configs" / "jobs" / "paper-raster.yaml")
    design = sc.design_model()
    loop_model = design.with_input_gain(sc.amp_gain)
    out: dict = {"rates": {}}
    for rate in RATES:
        j = replace(job, control=replace(job.control, rate_hz=rate))
        table = plan(j, sc, design)
        times, d = [], None
        for _ in range(3):
            t0 = time.perf_counter()
            d, _ = auto_gains(loop_model, 1 / rate, table, "2dof", sc.controller.auto)
            times.append(time.perf_counter() - t0)
        with tempfile.TemporaryDirectory() as tmp:
            old = os.environ.get("SCANCTL_CACHE")
            os.environ["SCANCTL_CACHE"] = tmp
            try:
                a = (sc.controller, loop_model, 1 / rate, table, "2dof", model_hash(design), sc.amp_gain)
                job_controller(*a)
                t0 = time.perf_counter()
                _, dc = job_controller(*a)
                cached = time.perf_counter() - t0
            finally:
                if old is None:
                    os.environ.pop("SCANCTL_CACHE", None)
                else:
                    os.environ["SCANCTL_CACHE"] = old
        out["rates"][f"{rate:g}"] = {
            "cold_s": statistics.median(times), "cold_s_runs": times, "cached_ms": 1e3 * cached,
            "cached_same": dc.settings == d.settings, "s_max": d.s_max, "spectral_radius": d.spectral_radius,
            "predicted_error_fraction": d.predicted, "harmonics_hz": d.harmonics,
            "worst_predicted": max(max(v.values()) for v in d.predicted.values()),
        }
    out["cold_s_max"] = max(r["cold_s"] for r in out["rates"].values())
    out["target_cold_s"] = 2.0
    out["meets_target"] = out["cold_s_max"] <= 2.0

    from scanctl.feedback.robust_tuning import search_gains

    gens = 60 if args.full else args.generations
    table = plan(job, sc, design)
    t0 = time.perf_counter()
    r = search_gains(loop_model, 1 / job.control.rate_hz, table.u_ff, table.w_ref, table.w_des,
                     table.active, maxiter=gens, seed=2)
    dt = time.perf_counter() - t0
    out["search"] = {
        "generations_run": r.generations, "seconds": dt, "s_per_generation": dt / max(r.generations, 1),
        "extrapolated_60_s": 60 * dt / max(r.generations, 1), "recorded_60_s": SEARCH_RECORDED_S,
        "measured_in_full": bool(args.full),
        "note": "full 60-generation search run" if args.full else
                f"{r.generations} generations measured here, extrapolated to 60 (the recorded figure "
                f"is {SEARCH_RECORDED_S:g} s); --full runs them all",
    }
    paper = out["rates"][f"{job.control.rate_hz:g}"]
    out["speedup_vs_search"] = out["search"]["extrapolated_60_s"] / paper["cold_s"]
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
