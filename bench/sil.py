"""Benchmark of the Zenoh SIL; prints one JSON object.

Two processes: this one (the controller side) and one ``plant-sim serve`` process (the
12-mode test model, sensor noise, 18-bit ADC, 16-bit DAC), over one loopback TCP link, with
32-byte messages each way and the same QoS (REAL_TIME, express, BLOCK) on both paths:

(a) raw zenoh-python ping-pong: put 32 bytes on ``.../ping``, the plant's callback puts them
    back on ``.../pong``, this side waits in a blocking ``recv`` (the cheapest wait there is);
(b) lockstep ticks/s through the :class:`ZenohDriver`: ``write(n)`` + ``read(n + 1)``, the plant
    validating, stepping and answering every tick;
    rounds alternate (a) and (b) on the same session, so machine load hits both alike; the
    ratio is the median over rounds of driver rate / raw rate in the adjacent pair (target
    >= 0.8), the ratio of the median rates is given too;
(c) the full control loop (PI + damping, recording) against the same plant, lockstep;
(d) realtime: the plant free-running at a rate, the loop paced at the same rate through the
    driver (feedforward only): the loop's late ticks (later than one period), the plant's
    catch-up periods (integrated late, more than one per wake-up) and commands it received;
(e) ``shm_lockstep``: the paper raster (2DOF, recording, the supervisor; ``configs/scanner-sil.yaml``)
    in lockstep through the plant process over the shared-memory link, with the compiled ends of
    the link (:mod:`scanctl.runtime.kernel_shm`, :mod:`plant_sim.sil.shm_fast`) and without them
    (``SCANCTL_SHM_COMPILED=0``: the Python tick and the plant's Python thread), in alternating
    rounds: ticks/s of each, the median of the paired ratios, and whether the recordings are
    the same bits.

    .venv/bin/python bench/sil.py [--only shm] [--shm-lines 500] [--shm-rounds 3]
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drivers.zenoh_driver import ZenohDriver  # noqa: E402
from drivers.zenoh_embedded import EmbeddedPlant  # noqa: E402
from plant_sim.sil.link import ZenohSettings  # noqa: E402
from plant_sim.sil.wire import encode_command  # noqa: E402

TS = 2e-5
ROUNDS, PER_ROUND, WARMUP = 10, 2000, 500


def pct_us(x: np.ndarray) -> dict:
    us = np.asarray(x) * 1e6
    return {"p50": float(np.percentile(us, 50)), "p99": float(np.percentile(us, 99)), "max": float(us.max())}


def start_plant(model: Path, name: str, clock: str = "lockstep", rate_hz: float = 1 / TS) -> EmbeddedPlant:
    args = ["--model", str(model), "--name", name, "--clock", clock, "--rate-hz", repr(rate_hz),
            "--noise-m", "2e-9", "--adc-bits", "18", "--dac-bits", "16", "--seed", "7"]
    return EmbeddedPlant(args, name)


def raw_round(session, keys, n: int) -> np.ndarray:
    import zenoh

    qos = dict(priority=zenoh.Priority.REAL_TIME, express=True,
               congestion_control=zenoh.CongestionControl.BLOCK)
    pub = session.declare_publisher(keys.ping, **qos)
    sub = session.declare_subscriber(keys.pong)
    time.sleep(0.1)  # the plant learns of the subscriber
    msg = encode_command(1, 0, 1.0, -1.0)  # the command's size and layout
    put, recv, perf = pub.put, sub.recv, time.perf_counter
    lat = np.empty(n)
    for k in range(n):
        t = perf()
        put(msg)
        recv()
        lat[k] = perf() - t
    sub.undeclare()
    pub.undeclare()
    return lat


def driver_round(d: ZenohDriver, n0: int, n: int) -> np.ndarray:
    write, read, perf = d.write, d.read, time.perf_counter
    lat = np.empty(n)
    read(n0)
    for k in range(n):
        t = perf()
        write(n0 + k, 1.0, -1.0)
        read(n0 + k + 1)
        lat[k] = perf() - t
    return lat


def lockstep(model: Path) -> dict:
    total = WARMUP + ROUNDS * PER_ROUND
    d = ZenohDriver(ZenohSettings(name="bench0", reply_timeout_s=5.0, link="zenoh"), TS, 150.0, seed=7,
                    launcher=start_plant(model, "bench0"))
    d.prepare(total + 1)
    d.open()
    try:
        session = d._session  # the driver's own link: the same two processes, the same connection
        raw_round(session, d.keys, WARMUP)
        driver_round(d, 0, WARMUP)
        n0 = WARMUP
        raw_rates, drv_rates, raw_lat, drv_lat = [], [], [], []
        gc.disable()
        for i in range(ROUNDS):  # adjacent pairs, the order alternating: drift cancels in each ratio
            if i % 2 == 0:
                r = raw_round(session, d.keys, PER_ROUND)
                q = driver_round(d, n0, PER_ROUND)
            else:
                q = driver_round(d, n0, PER_ROUND)
                r = raw_round(session, d.keys, PER_ROUND)
            n0 += PER_ROUND
            raw_rates.append(PER_ROUND / r.sum())
            drv_rates.append(PER_ROUND / q.sum())
            raw_lat.append(r)
            drv_lat.append(q)
        gc.enable()
        status = d.control("status")
    finally:
        d.close()
    raw, drv = float(np.median(raw_rates)), float(np.median(drv_rates))
    paired = [q / r for q, r in zip(drv_rates, raw_rates, strict=True)]
    return {
        "payload_bytes": 32, "rounds": ROUNDS, "exchanges_per_round": PER_ROUND,
        "raw_pingpong_per_s": raw, "driver_ticks_per_s": drv,
        "ratio_driver_over_raw": float(np.median(paired)),  # median of the paired rounds' ratios
        "ratio_of_medians": drv / raw, "ratio_per_round": paired,
        "raw_round_trip_us": pct_us(np.concatenate(raw_lat)),
        "driver_round_trip_us": pct_us(np.concatenate(drv_lat)),
        "raw_rates_per_round": raw_rates, "driver_rates_per_round": drv_rates,
        "plant_commands": status["commands"], "plant_errors": status["errors"],
    }


def tables(n: int, Ts: float) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(n) * Ts
    u = np.stack([np.sin(2 * np.pi * 50 * t), np.cos(2 * np.pi * 50 * t)], 1) * 20.0
    return u, u * 1.9e-7


def plant_status(endpoint: str, name: str) -> dict:
    from plant_sim.sil.session import open_session, session_config
    from plant_sim.sil.wire import encode_ctl, plant_keys

    s = open_session(session_config(connect=[endpoint]), endpoint)
    try:
        replies = list(s.get(plant_keys(name).ctl, payload=encode_ctl("status"), timeout=5.0))
        return json.loads(replies[0].ok.payload.to_bytes())
    finally:
        s.close()


def loop_run(model: Path, clock: str, rate_hz: float, n: int, spin_s: float = 200e-6) -> dict:
    """The control loop against a plant process: lockstep (PI + damping on), or realtime with
    the plant free-running at ``rate_hz`` and the loop paced at it (feedforward only)."""
    from plant_sim.cache import model_from
    from plant_sim.schema import ConfigError
    from scanctl.config.controller import PPF, ControllerSettings
    from scanctl.config.loop import LoopSettings
    from scanctl.runtime.loop import ControlLoop

    Ts = 1.0 / rate_hz
    G0 = model_from(model).static_gain()[0, 0]
    c = ControllerSettings(kp=0.01 / G0, ki=50 / G0, damping="ppf",
                           ppf=PPF(gain=0.3 / G0, freq_hz=850, zeta=0.3))
    u, r = tables(n, Ts)
    name = f"loop{int(rate_hz)}"
    plant = start_plant(model, name, clock, rate_hz)
    endpoint = plant.start()
    try:
        zs = ZenohSettings(name=name, endpoint=endpoint, reply_timeout_s=1.0, link="zenoh")
        d = ZenohDriver(zs, Ts, 150.0, seed=7, clock=clock)
        settings = LoopSettings(clock=clock, ramp_s=0.0, spin_s=spin_s, overrun_policy="continue")
        loop = ControlLoop(d, Ts, u, r, clock == "lockstep", c, settings)
        try:
            loop.arm()
        except ConfigError as exc:  # a rate beyond the measured round trip: refused, as a job is
            return {"rate_hz": rate_hz, "refused": exc.reason,
                    "round_trip_p90_us": 1e6 * (d.min_period_s or 0.0)}
        out = loop.run()  # closes the driver
        st0 = plant_status(endpoint, name)  # as the loop ends
        time.sleep(0.3)
        st = plant_status(endpoint, name)  # once every command in flight has landed
    finally:
        plant.stop()
    res = {"rate_hz": rate_hz, "spin_s": spin_s, "ticks": out.ticks, "state": out.state.value,
           "error": out.error, "ticks_per_s": out.ticks / out.elapsed_s}
    if clock == "realtime":
        late = loop.rec.lateness[: out.ticks]
        res.update({"loop_late_ticks": out.overruns, "loop_late_fraction": out.overruns / max(out.ticks, 1),
                    "loop_lateness_us": pct_us(late), "plant_periods": st["tick"],
                    "plant_catch_up_periods": st["overruns"],
                    "plant_catch_up_fraction": st["overruns"] / max(st["tick"], 1),
                    "plant_commands": st["commands"], "plant_refused": st["errors"],
                    # applied only after the loop had ended: how far the plant's callbacks lag
                    "plant_commands_behind_at_end": st["commands"] - st0["commands"]})
    return res


def realtime(model: Path) -> list[dict]:
    """One plant per rate, free-running; the loop paced at the same rate for 1 s through the driver.

    The loop sleeps to each deadline without spinning (``spin_s = 0``): on two cores a spinning
    controller takes the core the plant process and both Zenoh runtimes need.
    """
    return [loop_run(model, "realtime", rate, int(rate), spin_s=0.0) for rate in (1e3, 2e3, 5e3, 1e4)]


def shm_run(job: Path, compiled: bool, out: Path) -> dict:
    """One lockstep run of ``job`` over the shm link, the compiled ends on or off."""
    from dataclasses import replace

    from scanctl.config.job import load_job
    from scanctl.config.scanner import load_scanner
    from scanctl.runtime.backends import zenoh_driver
    from scanctl.runtime.run import run_job, setup

    sc = load_scanner(ROOT / "configs" / "scanner-sil.yaml")
    b = replace(sc.backend, link="shm", reply_timeout_s=5.0)
    sc = replace(sc, backend=b, loop=replace(sc.loop, clock="lockstep"))
    os.environ["SCANCTL_SHM_COMPILED"] = "1" if compiled else "0"  # read by this process and the plant's
    used: list = []

    def factory(s, Ts):
        used.append(zenoh_driver(s, Ts))
        return used[-1]

    kind: list = []
    try:
        m = run_job(setup(load_job(job), sc), factory, results_dir=out,
                    on_loop=lambda lp: kind.append(type(lp._compiled).__module__ if lp._compiled
                                                   else "python"))
    finally:
        os.environ.pop("SCANCTL_SHM_COMPILED", None)
    with np.load(out / "run.npz") as z:
        w = z["w"].copy()
    return {"ticks": m["ticks"], "ticks_per_s": m["ticks_per_s"], "reason": m["reason"],
            "link": used[-1].link, "tick": kind[0], "w": w}


def shm_lockstep(lines: int, rounds: int) -> dict:
    """(e): compiled against Python over shm, in alternating rounds (drift cancels in each ratio)."""
    import yaml

    tmp = Path(tempfile.mkdtemp(prefix="sil-shm-"))
    raw = yaml.safe_load((ROOT / "configs" / "jobs" / "paper-raster.yaml").read_text())
    raw["scan"]["lines"] = lines
    job = tmp / "job.yaml"
    job.write_text(yaml.safe_dump(raw))
    shm_run(job, True, tmp / "warm")  # compile (once per machine) and load, outside the rounds
    py, cc, same = [], [], True
    for i in range(rounds):
        order = (False, True) if i % 2 == 0 else (True, False)
        got = {c: shm_run(job, c, tmp / f"r{i}-{int(c)}") for c in order}
        assert got[True]["tick"] == "scanctl.runtime.kernel_shm" and got[False]["tick"] == "python", got
        py.append(got[False]["ticks_per_s"])
        cc.append(got[True]["ticks_per_s"])
        same = same and np.array_equal(got[True]["w"], got[False]["w"])
        print(f"sil.py: shm round {i}: python {py[-1]:.0f}, compiled {cc[-1]:.0f} ticks/s", file=sys.stderr,
              flush=True)
    return {"job": "paper-raster (2dof, recording)", "lines": lines, "ticks": got[True]["ticks"],
            "rounds": rounds, "python_ticks_per_s": py, "compiled_ticks_per_s": cc,
            "python_median": float(np.median(py)), "compiled_median": float(np.median(cc)),
            "ratio_compiled_over_python": float(np.median([c / p for c, p in zip(cc, py, strict=True)])),
            "same_bits": bool(same)}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--only", choices=("all", "shm"), default="all", help="shm: only part (e)")
    p.add_argument("--shm-lines", type=int, default=500, help="raster lines of part (e) (≈ 100 ticks each)")
    p.add_argument("--shm-rounds", type=int, default=3)
    args = p.parse_args(argv)
    os.environ.setdefault("SCANCTL_CACHE", tempfile.mkdtemp(prefix="sil-bench-"))
    from plant_sim.cache import build_cached
    from plant_sim.fe.tube_config import load_tube_config

    res: dict = {"load_avg": list(os.getloadavg())}
    if args.only == "all":
        model = build_cached(load_tube_config(ROOT / "configs" / "tube-test.yaml"))[1]
        res["lockstep"] = lockstep(model)
        res["loop_lockstep"] = loop_run(model, "lockstep", 1 / TS, 10_000)
        res["loop_realtime"] = realtime(model)
    res["shm_lockstep"] = shm_lockstep(args.shm_lines, args.shm_rounds)
    res["load_avg_end"] = list(os.getloadavg())
    print(json.dumps(res))


if __name__ == "__main__":
    main()
