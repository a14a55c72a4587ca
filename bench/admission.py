"""Benchmark of the admission cost model: estimated against measured peak memory and disk.

Each case runs in a fresh process (``python bench/admission.py --one LINES KIND``): the design
model is loaded and the sim driver opened first, then the peak RSS is reset (``VmHWM``, Linux's
``/proc/self/clear_refs``), so that the peak above that start-up is what planning and running
the job add; the job is the paper raster with ``LINES``
lines, ``KIND`` one of ``plan`` (planning only), ``run`` (plan + lockstep sim run + results),
``rrd`` (the same with a Rerun recording, as the daemon makes), ``ilc`` (3 frames of
``learning.mode: ilc``). Prints one JSON object: per case the samples, the measured bytes per
sample (memory and disk) and the estimate's (:mod:`scanctl.runtime.admission`).

    python bench/admission.py                 # 2e5 and 1e6 samples, every kind
    python bench/admission.py --lines 2000    # one size
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

KINDS = ("plan", "run", "rrd", "ilc")


def job_dict(lines: int, kind: str) -> dict:
    """The paper raster with ``lines`` lines, as case ``kind`` runs it."""
    raw = yaml.safe_load((ROOT / "configs" / "jobs" / "paper-raster.yaml").read_text())
    raw["scan"]["lines"] = lines
    if kind == "ilc":
        raw["scan"]["frames"] = 3
        raw["learning"] = {"mode": "ilc"}
    return raw


def _status(key: str) -> float | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return float(line.split()[1]) * 1024.0  # kB
    except OSError:
        pass
    return None


def _reset_peak() -> None:
    """Start the peak RSS afresh from here (Linux: ``5`` to ``/proc/self/clear_refs``), so the
    start-up's own transient peak (loading the models) does not hide a small job's."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        pass


def _peak() -> float:
    hwm = _status("VmHWM")  # the peak since _reset_peak
    return hwm if hwm is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024.0


def one(lines: int, kind: str, scanner: str | None = None) -> dict:
    """Measure one case in this process (call it in a fresh one)."""
    from scanctl.config.job import parse_job
    from scanctl.config.scanner import load_scanner
    from scanctl.runtime.admission import estimate
    from scanctl.runtime.run import Run, RunHooks, plan_job, setup, sim_driver

    sc = load_scanner(scanner or ROOT / "configs" / "scanner-sil.yaml")
    job = parse_job(job_dict(lines, kind))
    s = setup(job, sc)
    sim_driver(s, 1.0 / job.control.rate_hz).close()  # the plant model loaded: start-up, not the job
    _reset_peak()
    base = _status("VmRSS") or _peak()
    table, _ = plan_job(s)
    plan_peak = _peak() - base
    disk = 0
    if kind != "plan":
        with tempfile.TemporaryDirectory() as td:
            telemetry = None
            if kind == "rrd":
                from scanctl.runtime.telemetry import RerunTelemetry

                telemetry = RerunTelemetry(Path(td) / "run.rrd", design=s.design)
            Run(s, sim_driver, Path(td), RunHooks(telemetry=telemetry)).run(table, 0.0)
            disk = sum(f.stat().st_size for f in Path(td).iterdir())
    run_peak = _peak() - base
    c = estimate(job, rrd=kind == "rrd")
    return {"lines": lines, "kind": kind, "samples": int(table.t.size), "estimated_samples": c.samples,
            "plan_bytes": plan_peak, "run_bytes": run_peak, "disk_bytes": disk,
            "estimate_plan_bytes": c.plan_bytes, "estimate_run_bytes": c.run_bytes,
            "estimate_disk_bytes": c.disk_bytes}


def measure(lines: int, kind: str, scanner: str | None = None, timeout: float = 900.0) -> dict:
    """:func:`one` in a fresh process."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--one", str(lines), kind]
    if scanner:
        cmd += ["--scanner", str(scanner)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--one", nargs=2, metavar=("LINES", "KIND"))
    ap.add_argument("--lines", type=int, action="append")
    ap.add_argument("--kinds", default=",".join(KINDS))
    ap.add_argument("--scanner")
    a = ap.parse_args()
    if a.one:
        print(json.dumps(one(int(a.one[0]), a.one[1], a.scanner)))
        return
    rows = []
    for lines in a.lines or [2000, 10000]:
        for kind in a.kinds.split(","):
            r = measure(lines, kind, a.scanner)
            n = r["samples"]
            r["per_sample"] = {k: r[k] / n for k in ("plan_bytes", "run_bytes", "disk_bytes",
                                                     "estimate_plan_bytes", "estimate_run_bytes",
                                                     "estimate_disk_bytes")}
            rows.append(r)
            print(json.dumps(r["per_sample"] | {"lines": lines, "kind": kind, "samples": n}), file=sys.stderr)
    print(json.dumps({"cases": rows}))


if __name__ == "__main__":
    main()
