"""Benchmark of the control runtime; prints one JSON object.

(a) lockstep ticks/s through the full runtime (in-process plant, PI + damping, recording)
    against a bare loop doing the same arithmetic with no runtime objects, in the same run;
(b) realtime pacing at 10 kHz and 20 kHz (lateness percentiles, overruns) against a bare
    sleep-then-spin loop to the same deadlines: what the machine allows vs what the runtime adds;
(c) lockstep ticks/s with Rerun telemetry to an .rrd file vs without;
(d) lockstep ticks/s of the real tube (tube-real.yaml: hysteresis + creep) against the linear test
    tube, the same runtime and tables (±140 V at 50 Hz, so every play operator moves, and 0.2 nm
    sensor noise, so the feedback reverses the input nearly every tick), alternated in one run
    (``python bench/loop.py --hysteresis``: this part alone);
(e) lockstep ticks/s of the compiled tick (scanctl/runtime/kernel.py) against the Python tick it
    replaced (the frozen copy in tests/reference_loop.py: the old loop, controllers, plant product
    and supervisor), and against the Python tick over a Python driver (the same compiled law called
    per tick), for the paper raster in 2dof with recording and the supervisor, alternated in one
    run; the raster has 160 lines (ten times the paper's 16, 0.33 s of ticks, so the fixed cost of a
    run stays out of the rate), rates from the wall clock and from the loop thread's CPU time
    (thread_time: what a quiet machine would show on a loaded one); medians of 3
    (``python bench/loop.py --compiled``: this part alone).
"""

from __future__ import annotations

import gc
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

from drivers.sim import SimDriver  # noqa: E402
from plant_sim.cache import model_from  # noqa: E402
from plant_sim.chain import ModalPlant, SensorSettings  # noqa: E402
from scanctl.config.controller import PPF, ControllerSettings, Notch  # noqa: E402
from scanctl.config.loop import LoopSettings  # noqa: E402
from scanctl.runtime.loop import ControlLoop  # noqa: E402

TS = 2e-5


def controller(G0: float) -> ControllerSettings:
    """PPF through a notch: every branch of the runtime's controller arithmetic is live."""
    return ControllerSettings(kp=0.01 / G0, ki=50 / G0, damping="ppf",
                              ppf=PPF(gain=0.3 / G0, freq_hz=850, zeta=0.3),
                              notch=Notch(freq_hz=4000.0, zeta_zero=0.05, zeta_pole=1.4))  # < 10 kHz Nyquist


def tables(n: int, amplitude_v: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(n) * TS
    u = amplitude_v * np.stack([np.sin(2 * np.pi * 50 * t), np.cos(2 * np.pi * 50 * t)], 1)
    return u, u * 1.9e-7


def runtime_rate(model, n: int, clock: str = "lockstep", rate_hz: float = 1 / TS, telemetry=None,
                 amplitude_v: float = 1.0, noise_m: float = 0.0) -> tuple[float, np.ndarray, int]:
    Ts = 1.0 / rate_hz
    u, r = tables(n, amplitude_v)
    G0 = model.static_gain()[0, 0]
    driver = SimDriver(model, Ts, 150.0, SensorSettings(noise_m=noise_m, seed=1))
    if noise_m > 0:  # (a)-(c) as before: no noise drawn
        driver.prepare(n)
    loop = ControlLoop(driver, Ts, u, r, True, controller(G0),
                       LoopSettings(clock=clock, ramp_s=0.0, overrun_policy="continue"))  # measure every tick
    loop.arm()
    if telemetry is not None:
        telemetry.start(loop, None)
    out = loop.run()
    if telemetry is not None:
        telemetry.stop()
    return out.ticks / out.elapsed_s, loop.rec.lateness[: out.ticks].copy(), out.overruns


def bare_rate(model, n: int) -> float:
    """The runtime's per-tick arithmetic (fused plant update, PI + damping filter per axis,
    clamp, recording of the same channels) written as one plain loop with no objects."""
    from scanctl.feedback.laws import filter_discrete, notch_discrete

    p = ModalPlant(model, TS)
    M, n2 = p.M, p.n2
    bufs = [np.zeros(n2 + 2), np.zeros(n2 + 2)]
    mvs = [memoryview(b) for b in bufs]
    cur = 0
    wx = wy = 0.0
    u, r = tables(n)
    ul, rl = u.tolist(), r.tolist()
    G0 = model.static_gain()[0, 0]
    c = controller(G0)
    kp, ki_ts = c.kp, c.ki * TS
    f, z, cq, cqd = c.damping_filter()
    Af, bf = filter_discrete(f, z, TS)
    a11, a12, a21, a22 = Af.ravel().tolist()
    b1, b2 = bf.tolist()
    nb0, nb1, nb2, na1, na2 = notch_discrete(c.notch, TS)
    ix = iy = qx = qdx = qy = qdy = px = py = 0.0
    n1x = n2x = n1y = n2y = 0.0
    lim = 150.0
    rec = {k: np.zeros((n, 2)) for k in ("ref", "w", "ff", "fb", "u")}
    rt = np.zeros(n)
    mr, mw, mf, mb, mu = (memoryview(rec[k].reshape(-1)) for k in ("ref", "w", "ff", "fb", "u"))
    mt = memoryview(rt)
    gc.disable()
    t0 = time.perf_counter()
    for k in range(n):
        rx, ry = rl[k]
        fx, fy = ul[k]
        ex, ey = rx - wx, ry - wy
        bx, by = px, py
        ix += ki_ts * ex
        iy += ki_ts * ey
        vx, vy = cq * qx + cqd * qdx, cq * qy + cqd * qdy
        yx, yy = nb0 * vx + n1x, nb0 * vy + n1y
        n1x, n2x = nb1 * vx - na1 * yx + n2x, nb2 * vx - na2 * yx
        n1y, n2y = nb1 * vy - na1 * yy + n2y, nb2 * vy - na2 * yy
        px = kp * ex + ix + yx
        py = kp * ey + iy + yy
        qx, qdx = a11 * qx + a12 * qdx + b1 * ex, a21 * qx + a22 * qdx + b2 * ex
        qy, qdy = a11 * qy + a12 * qdy + b1 * ey, a21 * qy + a22 * qdy + b2 * ey
        ux, uy = min(max(fx + bx, -lim), lim), min(max(fy + by, -lim), lim)
        mv = mvs[cur]
        mv[n2], mv[n2 + 1] = ux, uy
        np.dot(M, bufs[cur], out=bufs[1 - cur])
        mt[k] = k * TS
        j = 2 * k
        mr[j], mr[j + 1] = rx, ry
        mw[j], mw[j + 1] = wx, wy
        mf[j], mf[j + 1] = fx, fy
        mb[j], mb[j + 1] = bx, by
        mu[j], mu[j + 1] = ux, uy
        cur = 1 - cur
        wx, wy = mvs[cur][n2], mvs[cur][n2 + 1]
    dt = time.perf_counter() - t0
    gc.enable()
    return n / dt


def bare_pacing(rate_hz: float, seconds: float, spin_s: float = 200e-6) -> tuple[np.ndarray, int]:
    Ts = 1.0 / rate_hz
    n = int(seconds * rate_hz)
    late = np.zeros(n)
    perf, sleep = time.perf_counter, time.sleep
    t0 = perf()
    for k in range(n):
        deadline = t0 + k * Ts
        now = perf()
        if deadline - now > spin_s:
            sleep(deadline - now - spin_s)
        while perf() < deadline:
            pass
        late[k] = perf() - deadline
    return late, int(np.sum(late > Ts))


def pct(late: np.ndarray) -> dict:
    us = late * 1e6
    return {"p50": float(np.percentile(us, 50)), "p99": float(np.percentile(us, 99)),
            "p99.9": float(np.percentile(us, 99.9)), "max": float(us.max())}


def main() -> None:
    os.environ.setdefault("SCANCTL_CACHE", tempfile.mkdtemp(prefix="loop-bench-"))
    model = model_from(ROOT / "configs" / "tube-test.yaml")
    n = 200_000
    if sys.argv[1:] == ["--hysteresis"]:  # (d) alone
        print(json.dumps({"hysteresis": hysteresis_rates(model, n)}))
        return
    if sys.argv[1:] == ["--compiled"]:  # (e) alone
        print(json.dumps({"compiled": compiled_rates()}))
        return
    # alternate and take medians, so both see the same (shared, noisy) machine
    bares, rts = [], []
    for _ in range(3):
        bares.append(bare_rate(model, n))
        rts.append(runtime_rate(model, n)[0])
    bare, rt = float(np.median(bares)), float(np.median(rts))
    out: dict = {"lockstep": {"ticks": n, "runtime_ticks_per_s": rt, "bare_ticks_per_s": bare,
                              "ratio_runtime_over_bare": rt / bare, "repeats": 3}}
    pacing = {}
    for rate in (10_000, 20_000):
        seconds = 5.0
        runs = []
        for _ in range(2):  # alternate, so both see the same (shared, noisy) machine
            _, late, over = runtime_rate(model, int(seconds * rate), "realtime", rate)
            bl, bover = bare_pacing(rate, seconds)
            runs.append({
                "ticks": late.size, "runtime_lateness_us": pct(late), "runtime_overruns": over,
                "runtime_overrun_fraction": over / late.size,
                "bare_lateness_us": pct(bl), "bare_overruns": bover,
                "bare_overrun_fraction": bover / bl.size,
            })
        pacing[f"{rate // 1000}kHz"] = runs
    out["realtime"] = pacing
    from scanctl.runtime.telemetry import RerunTelemetry

    tel_out: dict = {"repeats": 3}
    runs: dict[str, list] = {"off": [], "rrd_after_run": [], "live_stream": []}
    for _ in range(3):  # off, file, live in turn; medians of each
        runs["off"].append((runtime_rate(model, n)[0], 0.0, 0))
        for live in (False, True):
            with tempfile.TemporaryDirectory() as d:
                tel = RerunTelemetry(Path(d) / "bench.rrd", live=live)
                t0 = time.perf_counter()
                with_tel, _, _ = runtime_rate(model, n, telemetry=tel)
                total = time.perf_counter() - t0
                runs["live_stream" if live else "rrd_after_run"].append(
                    (with_tel, total, (Path(d) / "bench.rrd").stat().st_size))
    off = float(np.median([r[0] for r in runs["off"]]))
    tel_out["ticks_per_s_off"] = off
    for key in ("rrd_after_run", "live_stream"):
        on = float(np.median([r[0] for r in runs[key]]))
        tel_out[key] = {"ticks_per_s": on, "cost_fraction": 1 - on / off,
                        "job_wall_s": float(np.median([r[1] for r in runs[key]])),
                        "rrd_bytes": runs[key][-1][2]}
    out["telemetry"] = tel_out
    out["hysteresis"] = hysteresis_rates(model, n)
    out["compiled"] = compiled_rates()
    print(json.dumps(out))


def compiled_rates(repeats: int = 3) -> dict:
    """(e): the paper raster, 2dof, the shipped fixed-gain scanner (scanner-oracle.yaml: no design
    per job), recorded and supervised, through a job's Run (scanctl.runtime.run.Run)."""
    import scanctl.runtime.frames as frames
    import scanctl.runtime.prepare as prepare
    import scanctl.runtime.run as runmod
    from scanctl.config.job import load_job
    from scanctl.config.scanner import load_scanner
    from scanctl.runtime.hooks import RunHooks

    sys.path.insert(0, str(ROOT / "tests"))
    from reference_loop import RefLoop, RefSupervisor

    class PythonDriver(SimDriver):
        """The in-process plant as any other driver: read and write from Python each tick."""

    job = load_job(ROOT / "configs" / "jobs" / "paper-raster.yaml")
    job = replace(job, scan=replace(job.scan, lines=160))
    s = runmod.setup(job, load_scanner(ROOT / "configs" / "scanner-oracle.yaml"))
    table, _ = runmod.plan_job(s)
    py_driver = lambda st, Ts: PythonDriver(model_from(st.scanner.plant_model_path), Ts,  # noqa: E731
                                            st.scanner.command_limit_v, st.sensor, st.dac)
    names = ("compiled", "python_tick_before", "python_driver_compiled_law")
    rates: dict[str, list] = {k: [] for k in names}
    cpu: dict[str, list] = {k: [] for k in names}
    outcome = {}

    def one(name: str, **kw) -> dict:
        seen = []

        def timed(lp):  # the loop thread's CPU time over the ticks (and the short ramp)
            cycle = lp._cycle

            def run(progress):
                c0 = time.thread_time()
                out = cycle(progress)
                seen.append((out.ticks + lp.ramp_ticks) / (time.thread_time() - c0))
                return out

            lp._cycle = run

        m = runmod.Run(s, hooks=RunHooks(on_loop=timed), **kw).run(table)
        rates[name].append(m["ticks_per_s"])
        cpu[name].append(seen[0])
        return m

    for _ in range(repeats):
        m = one("compiled")
        outcome = {"ticks": m["ticks"], "rms_error_m": m["rms_error_m"]}
        one("python_driver_compiled_law", driver_factory=py_driver)
        loop, sup = frames.ControlLoop, prepare.Supervisor
        frames.ControlLoop, prepare.Supervisor = RefLoop, RefSupervisor
        try:
            outcome["rms_error_m_before"] = one("python_tick_before")["rms_error_m"]
        finally:
            frames.ControlLoop, prepare.Supervisor = loop, sup
    med = {k: float(np.median(v)) for k, v in rates.items()}
    cmed = {k: float(np.median(v)) for k, v in cpu.items()}
    return {"job": "paper-raster 2dof, 160 lines", "scanner": "scanner-oracle.yaml", "repeats": repeats,
            **outcome, **{f"{k}_ticks_per_s": v for k, v in med.items()},
            **{f"{k}_ticks_per_cpu_s": v for k, v in cmed.items()},
            "speedup_compiled_over_before": med["compiled"] / med["python_tick_before"],
            "cpu_speedup_compiled_over_before": cmed["compiled"] / cmed["python_tick_before"]}


def hysteresis_rates(linear, n: int) -> dict:
    """(d): the real tube against the linear one, alternated, medians of 3."""
    real = model_from(ROOT / "configs" / "tube-real.yaml")
    lin, nonlin = [], []
    for _ in range(3):
        lin.append(runtime_rate(linear, n, amplitude_v=140.0, noise_m=0.2e-9)[0])
        nonlin.append(runtime_rate(real, n, amplitude_v=140.0, noise_m=0.2e-9)[0])
    a, b = float(np.median(lin)), float(np.median(nonlin))
    return {"ticks": n, "repeats": 3, "linear_ticks_per_s": a, "real_ticks_per_s": b,
            "ratio_real_over_linear": b / a, "cost_fraction": 1 - b / a, "operators": int(real.hysteresis.n),
            "creep_time_constants": int(real.creep.tau_s.size)}


if __name__ == "__main__":
    main()
