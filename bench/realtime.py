"""Real time against lockstep, in process and through the plant process; prints one JSON object.

For each rate (default 10, 20, 50 and 100 kHz) and backend — ``sim`` (the in-process plant),
``shm`` (the plant process, per tick over shared memory) and ``zenoh`` (the plant process, per
tick over Zenoh, for reference) — the job (default: the paper raster cut to ``--lines`` lines) runs
once in lockstep and once in real time with the same seed, and the bench reports:

- ``late_ticks`` (the loop's ticks later than one period), ``lateness_us`` {p50, p99, max};
- ``state`` / ``reason`` / ``faults`` (1 when the realtime run did not end done; a backend that
  refuses the rate before any voltage — the Zenoh driver's measured round trip — is ``refused``);
- ``rms_error_nm`` of the realtime run and of lockstep (tracking, x / y), and
  ``rms_vs_lockstep_nm``: the RMS of the difference of the two recorded trajectories;
- ``plant_timing``: the plant process's own samples, late samples, overruns and lateness.

Then lockstep ticks/s through the plant process over shm and over Zenoh, measured in the same
run (``--throughput-lines``), and the shm and Zenoh raw round trips the drivers measured at open.

The realtime runs use ``overrun_policy: continue`` by default (``--policy fault`` keeps the
scanner's), so a late loop costs accuracy, as on hardware, and the numbers show how much.
Defaults run ~1 s of raster per case; ``--lines`` lengthens them. A loaded machine (other
processes on the cores) shows its load here: say so with the numbers.

    .venv/bin/python bench/realtime.py [--rates 10000,50000] [--backends sim,shm] [--lines 100]
        [--job configs/jobs/paper-raster-ilc.yaml] [--fifo-priority 80 --cpu 1] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from scanctl.config.job import load_job  # noqa: E402
from scanctl.config.scanner import load_scanner  # noqa: E402
from scanctl.runtime.backends import zenoh_driver  # noqa: E402
from scanctl.runtime.run import run_job, setup, sim_driver  # noqa: E402

BACKENDS = ("sim", "shm", "zenoh")


def factory(backend: str, seen: list):
    """A driver factory for ``backend`` that keeps the drivers it made (their links, round trips)."""
    def make(s, Ts):
        if backend == "sim":
            d = sim_driver(s, Ts)
        else:
            s = replace(s, scanner=replace(s.scanner, backend=replace(s.scanner.backend, link=backend,
                                                                        reply_timeout_s=5.0)))
            d = zenoh_driver(s, Ts)
        seen.append(d)
        return d
    return make


def job_at(job_path: Path, rate_hz: float, lines: int, where: Path) -> Path:
    import yaml

    raw = yaml.safe_load(job_path.read_text())
    raw["scan"]["lines"] = lines
    raw["control"]["rate_hz"] = float(rate_hz)
    p = where / f"job-{int(rate_hz)}-{lines}.yaml"
    p.write_text(yaml.safe_dump(raw))
    return p


def one_run(scanner, job: Path, backend: str, clock: str, policy: str | None, out: Path,
            sched: dict | None = None) -> dict:
    """One run: its metrics, trajectory ``w`` and the drivers used (``sched``: loop settings of a
    realtime run, ``cpu`` / ``fifo_priority`` / ``max_sample_age_s``)."""
    loop = replace(scanner.loop, clock=clock)
    if policy is not None:
        loop = replace(loop, overrun_policy=policy)
    if clock == "realtime" and sched:
        loop = replace(loop, **sched)
    s = setup(load_job(job), replace(scanner, loop=loop))
    seen: list = []
    try:
        m = run_job(s, factory(backend, seen), results_dir=out)
    except Exception as exc:  # refused before any voltage (e.g. a rate beyond the link's round trip)
        return {"refused": f"{type(exc).__name__}: {exc}", "drivers": seen}
    with np.load(out / "run.npz") as z:
        w = z["w"][: m["ticks"]].copy()
    return {"metrics": m, "w": w, "drivers": seen}


def nm(d: dict | None) -> dict | None:
    return None if d is None else {k: (None if v is None else 1e9 * v) for k, v in d.items()}


def case(scanner, job: Path, backend: str, policy: str | None, tmp: Path, sched: dict | None = None) -> dict:
    ls = one_run(scanner, job, backend, "lockstep", None, tmp / f"{backend}-ls")
    rt = one_run(scanner, job, backend, "realtime", policy, tmp / f"{backend}-rt", sched)
    row: dict = {"backend": backend}
    if "refused" in rt:
        row.update(refused=rt["refused"], faults=0)
        return row
    m = rt["metrics"]
    n = min(len(rt["w"]), len(ls["w"]))
    diff = rt["w"][:n] - ls["w"][:n]
    d = rt["drivers"][-1]
    row.update(
        link=getattr(d, "link", "in-process"), state=m["state"], reason=m["reason"], error=m["error"],
        faults=int(m["state"] != "stopped" or m["reason"] != "done"), ticks=m["ticks"],
        ticks_planned=m["ticks_planned"], late_ticks=m["overruns"],
        late_fraction=m["overruns"] / max(1, m["ticks"]), lateness_us=m["lateness_us"],
        rms_error_nm=nm(m["rms_error_m"]), rms_error_lockstep_nm=nm(ls["metrics"]["rms_error_m"]),
        rms_vs_lockstep_nm={"x": 1e9 * float(np.sqrt(np.mean(diff[:, 0] ** 2))) if n else None,
                            "y": 1e9 * float(np.sqrt(np.mean(diff[:, 1] ** 2))) if n else None},
        plant_timing=m.get("plant_timing"), sched=m.get("sched"),
        round_trip_p90_us=None if getattr(d, "min_period_s", None) is None else 1e6 * d.min_period_s,
    )
    return row


def throughput(scanner, job: Path, link: str, tmp: Path) -> dict:
    r = one_run(scanner, job, link, "lockstep", None, tmp / f"tp-{link}")
    if "refused" in r:
        return {"refused": r["refused"]}
    m = r["metrics"]
    return {"ticks": m["ticks"], "ticks_per_s": m["ticks_per_s"], "link": r["drivers"][-1].link}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scanner", default=str(ROOT / "configs" / "scanner-sil.yaml"))
    p.add_argument("--job", default=str(ROOT / "configs" / "jobs" / "paper-raster.yaml"))
    p.add_argument("--rates", default="10000,20000,50000,100000", help="Hz, comma separated")
    p.add_argument("--backends", default=",".join(BACKENDS), help="sim, shm, zenoh")
    p.add_argument("--lines", type=int, default=100, help="raster lines per realtime case (2 ms each)")
    p.add_argument("--throughput-lines", type=int, default=100, help="raster lines of the lockstep ticks/s")
    p.add_argument("--policy", choices=("continue", "fault", "scanner"), default="continue")
    p.add_argument("--fifo-priority", type=int, default=None, help="realtime runs: loop.fifo_priority")
    p.add_argument("--cpu", type=int, default=None, help="realtime runs: loop.cpu (pin the ticks to it)")
    p.add_argument("--max-sample-age-s", type=float, default=None,
                   help="realtime runs: loop.max_sample_age_s (default two periods)")
    p.add_argument("--json", action="store_true", help="only the JSON object on stdout")
    args = p.parse_args(argv)
    sched = {k: v for k, v in (("fifo_priority", args.fifo_priority), ("cpu", args.cpu),
                               ("max_sample_age_s", args.max_sample_age_s)) if v is not None}
    scanner = load_scanner(Path(args.scanner))
    rates = [float(r) for r in args.rates.split(",") if r]
    backends = [b for b in args.backends.split(",") if b]
    policy = None if args.policy == "scanner" else args.policy
    out: dict = {"machine": {"cpus": os.cpu_count(), "load_avg": list(os.getloadavg())},
                 "lines": args.lines, "policy": args.policy, "job": Path(args.job).name, "sched": sched,
                 "cases": []}
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for rate in rates:
            job = job_at(Path(args.job), rate, args.lines, tmp)
            for b in backends:
                print(f"realtime.py: {rate:g} Hz, {b} ...", file=sys.stderr, flush=True)
                row = {"rate_hz": rate, **case(scanner, job, b, policy, tmp / f"{int(rate)}", sched)}
                out["cases"].append(row)
                if not args.json:
                    print(summary_line(row), file=sys.stderr, flush=True)
        tp_job = job_at(Path(args.job), 50000.0, args.throughput_lines, tmp)
        out["lockstep_ticks_per_s"] = {}
        for link in ("shm", "zenoh"):
            print(f"realtime.py: lockstep throughput over {link} ...", file=sys.stderr, flush=True)
            out["lockstep_ticks_per_s"][link] = throughput(scanner, tp_job, link, tmp)
    out["machine"]["load_avg_end"] = list(os.getloadavg())
    out["elapsed_s"] = time.perf_counter() - t_start
    print(json.dumps(out, indent=None if args.json else 1, default=float))
    return 0


def summary_line(r: dict) -> str:
    if "refused" in r:
        return f"  {r['rate_hz']:>8g} Hz {r['backend']:>5}: refused ({r['refused'][:100]})"
    lu, e, el = r["lateness_us"], r["rms_error_nm"], r["rms_error_lockstep_nm"]
    f = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
    return (f"  {r['rate_hz']:>8g} Hz {r['backend']:>5}: {r['reason']:<10} "
            f"late {r['late_ticks']}/{r['ticks']} "
            f"p50/p99/max {lu['p50']:.1f}/{lu['p99']:.1f}/{lu['max']:.0f} us; "
            f"RMS x/y {f(e['x'])}/{f(e['y'])} nm "
            f"(lockstep {f(el['x'])}/{f(el['y'])}); vs lockstep {f(r['rms_vs_lockstep_nm']['x'])}/"
            f"{f(r['rms_vs_lockstep_nm']['y'])} nm")


if __name__ == "__main__":
    raise SystemExit(main())
