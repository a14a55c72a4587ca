"""The loop on the device, in real time over plain Zenoh, against lockstep; prints one JSON object.

The ``device`` backend with ``backend.device.target: zenoh``: the host compiles each frame into a
program, the SIL plant process (a process of its own on loopback, started per frame) runs the
loop next to its plant at the device's clock, and only the program goes up and the recording
comes down. Each job runs once with the device clock in lockstep and once in real time, with the
same seed:

- ``paper-raster``: ``configs/jobs/paper-raster.yaml`` cut to ``--lines`` lines;
- ``learning``: ``configs/jobs/paper-raster-ilc.yaml`` (10 frames, learned between them).

Reported per job: ``state`` / ``reason`` and ``faults`` (frames of the realtime run that did not
end done), ``late_ticks`` (the device loop's ticks later than one period, every frame, from the
recorded lateness), ``lateness_us`` {p50, p99, max} over them, the tracking RMS of the realtime
run and of lockstep (the last frame's for learning, and each frame's), and
``rms_vs_lockstep_nm``: the RMS of the difference of the two runs' measured trajectories (over
the frames that ran to their end; null when none did).

The device's loop keeps the scanner's overrun policy (``fault``: past 100 late ticks, or 3 in a
row, the frame faults and ramps) unless ``--policy continue``. Real-time numbers on a loaded
machine are its load's: the load average is in the output, say it with the numbers.

    .venv/bin/python bench/device.py [--lines 16] [--jobs paper-raster,learning] [--policy continue]
                                     [--fifo-priority 80 --cpu 1] [--target sil]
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
from scanctl.runtime.backends import driver_factory  # noqa: E402
from scanctl.runtime.hooks import RunHooks  # noqa: E402
from scanctl.runtime.run import Run, setup  # noqa: E402

JOBS = {"paper-raster": "paper-raster.yaml", "learning": "paper-raster-ilc.yaml"}


def device_setup(scanner, job, clock: str, policy: str | None, sched: dict | None = None,
                 target: str = "zenoh"):
    """The run's setup on the device backend (``target``: zenoh, the plant process; sil, this
    process), at ``clock`` (``sched``: the loop's ``cpu`` / ``fifo_priority`` where given)."""
    loop = replace(scanner.loop, clock=clock, **{k: v for k, v in (sched or {}).items() if v is not None})
    if policy is not None:
        loop = replace(loop, overrun_policy=policy)
    b = replace(scanner.backend, kind="device", sections={**(scanner.backend.sections or {}),
                                                          "device": {"target": target}})
    return setup(job, replace(scanner, loop=loop, backend=b))


def one_run(s, out: Path) -> dict:
    """One run: its metrics and each frame's recording (the job's ticks, without the ramp)."""
    loops: list = []
    m = Run(s, driver_factory("device"), out, RunHooks(on_loop=loops.append)).run()
    frames = []
    for lp in loops:
        n = min(lp.rec.n, lp.program["u_ff"].shape[0])
        frames.append({"w": lp.rec.w[:n].copy(), "lateness": lp.rec.lateness[:n].copy(), "Ts": lp.Ts})
    return {"metrics": m, "frames": frames}


def nm(d: dict | None) -> dict | None:
    return None if d is None else {k: (None if v is None else 1e9 * v) for k, v in d.items()}


def rms_nm(a: np.ndarray) -> dict:
    return {ax: (1e9 * float(np.sqrt(np.mean(a[:, i] ** 2))) if a.size else None)
            for i, ax in enumerate("xy")}


def compare(ls: dict, rt: dict, clock_s: float) -> dict:
    """The realtime run against lockstep (see the module docstring)."""
    m, ml = rt["metrics"], ls["metrics"]
    late = np.concatenate([f["lateness"] for f in rt["frames"]]) if rt["frames"] else np.zeros(0)
    late_ticks = sum(int(np.count_nonzero(f["lateness"] > f["Ts"])) for f in rt["frames"])
    rows = m.get("frames") or [m]
    # the frames that ran to their end (a stopped one's recording ends in its ramp)
    diff = [f["w"][: min(len(f["w"]), len(g["w"]))] - g["w"][: min(len(f["w"]), len(g["w"]))]
            for f, g, r in zip(rt["frames"], ls["frames"], rows, strict=False) if r["reason"] == "done"]
    row = {
        "state": m["state"], "reason": m["reason"], "error": m["error"], "exit_code": m.get("exit_code"),
        "frames": len(rt["frames"]), "faults": sum(int(r["state"] != "stopped" or r["reason"] != "done")
                                                  for r in rows),
        "ticks": int(late.size), "late_ticks": late_ticks, "late_fraction": late_ticks / max(1, late.size),
        "lateness_us": {"p50": 1e6 * float(np.percentile(late, 50)) if late.size else None,
                        "p99": 1e6 * float(np.percentile(late, 99)) if late.size else None,
                        "max": 1e6 * float(late.max()) if late.size else None},
        "rms_error_nm": nm(m["rms_error_m"]), "rms_error_lockstep_nm": nm(ml["rms_error_m"]),
        "rms_vs_lockstep_nm": rms_nm(np.concatenate(diff)) if diff else None,
        "wall_s": clock_s, "sched": m.get("sched"),
    }
    if m.get("frames"):
        row["frame_rms_nm"] = [{"rt": [1e9 * (r["rms_x_m"] or 0), 1e9 * (r["rms_y_m"] or 0)],
                                "lockstep": [1e9 * (q["rms_x_m"] or 0), 1e9 * (q["rms_y_m"] or 0)]}
                               for r, q in zip(m["frames"], ml["frames"], strict=False)]
    return row


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scanner", default=str(ROOT / "configs" / "scanner-sil.yaml"))
    p.add_argument("--jobs", default=",".join(JOBS), help="paper-raster, learning")
    p.add_argument("--lines", type=int, default=16, help="raster lines of the paper raster (2 ms each)")
    p.add_argument("--rate", type=float, default=50000.0, help="control.rate_hz, Hz")
    p.add_argument("--policy", choices=("scanner", "continue"), default="scanner",
                   help="the realtime runs' overrun policy (default: the scanner's, fault)")
    p.add_argument("--fifo-priority", type=int, default=None,
                   help="the device loop's SCHED_FIFO priority (loop.fifo_priority; default: the scanner's)")
    p.add_argument("--cpu", type=int, default=None,
                   help="the device loop's CPU (loop.cpu; default: the scanner's)")
    p.add_argument("--target", choices=("zenoh", "sil"), default="zenoh",
                   help="backend.device.target: zenoh (the plant process, default) or sil (this process)")
    p.add_argument("--json", action="store_true", help="only the JSON object on stdout")
    args = p.parse_args(argv)
    sched = {"cpu": args.cpu, "fifo_priority": args.fifo_priority}
    scanner = load_scanner(Path(args.scanner))
    policy = None if args.policy == "scanner" else args.policy
    out: dict = {"machine": {"cpus": os.cpu_count(), "load_avg": list(os.getloadavg())},
                 "rate_hz": args.rate, "lines": args.lines, "policy": args.policy, "sched": sched,
                 "target": args.target, "jobs": {}}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for name in [j for j in args.jobs.split(",") if j]:
            job = load_job(ROOT / "configs" / "jobs" / JOBS[name])
            scan = job.scan if name == "learning" else replace(job.scan, lines=args.lines)
            job = replace(job, scan=scan, control=replace(job.control, rate_hz=args.rate))
            print(f"device.py: {name}, lockstep ...", file=sys.stderr, flush=True)
            ls = one_run(device_setup(scanner, job, "lockstep", None, target=args.target), tmp / f"{name}-ls")
            print(f"device.py: {name}, realtime ...", file=sys.stderr, flush=True)
            t0 = time.perf_counter()
            rt_setup = device_setup(scanner, job, "realtime", policy, sched, args.target)
            rt = one_run(rt_setup, tmp / f"{name}-rt")
            out["jobs"][name] = row = compare(ls, rt, time.perf_counter() - t0)
            if not args.json:
                print(f"  {name}: {row['reason']} faults {row['faults']}/{row['frames']} late "
                      f"{row['late_ticks']}/{row['ticks']}; RMS {row['rms_error_nm']} nm "
                      f"(lockstep {row['rms_error_lockstep_nm']}); "
                      f"vs lockstep {row['rms_vs_lockstep_nm']} nm",
                      file=sys.stderr, flush=True)
    out["machine"]["load_avg_end"] = list(os.getloadavg())
    print(json.dumps(out, indent=None if args.json else 1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
