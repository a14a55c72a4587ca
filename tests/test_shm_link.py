"""The shared-memory link to the plant process, with real processes on 127.0.0.1.

The plant is a ``plant-sim serve`` process found over Zenoh (peer mode, multicast scouting off,
loopback ports from tests/ports.py, as tests/test_sil.py does); only the per-tick exchange goes
through the segment. Lockstep over shm must give the in-process numbers to the last bit; a dead
or frozen plant must end a wait as on Zenoh; commands that stop must zero the plant's outputs;
a realtime sample must carry the time it was taken, so a stale one is seen as stale.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from test_sil import plant, sim_reference, trajectories, wait_until, write_job, write_scanner

from drivers.base import DriverFault, DriverTimeout
from drivers.zenoh_driver import ZenohDriver
from plant_sim.sil.link import parse_backend
from plant_sim.sil.shm import SHM_DIR
from scanctl.config.job import load_job
from scanctl.config.scanner import load_scanner
from scanctl.runtime.backends import zenoh_driver
from scanctl.runtime.run import run_job, setup


def segments() -> set[str]:
    return {p for p in os.listdir(SHM_DIR) if p.startswith(f"scanctl-{os.getpid()}-")}


@pytest.mark.parametrize("link", ["shm", "zenoh"])
def test_lockstep_through_the_plant_process_equals_in_process_to_the_bit(tmp_path, model_cache, link):
    """A 2-line raster with sensor noise, ADC and DAC quantisation through the embedded plant
    process: the recordings equal the in-process plant's exactly, over either link; the segment
    is gone afterwards (the plant unlinked it at once)."""
    job, sc = write_job(tmp_path, 2), write_scanner(tmp_path, reply_timeout_s=5.0, name=f"l{link}", link=link)
    used: list[ZenohDriver] = []

    def factory(s, Ts):
        used.append(zenoh_driver(s, Ts))
        return used[-1]

    before = segments()
    m = run_job(setup(load_job(job), load_scanner(sc)), factory, results_dir=tmp_path / "z")
    assert m["reason"] == "done" and m["ticks"] == 1038
    assert [d.link for d in used] == [link]
    z, s = trajectories(tmp_path / "z"), sim_reference(job, sc, tmp_path / "s")
    assert np.array_equal(z["w"], s["w"]) and np.array_equal(z["u"], s["u"])
    assert np.array_equal(z["t"], s["t"])
    assert segments() == before


def test_the_link_setting_defaults_to_auto_and_names_the_field_when_wrong():
    assert parse_backend({})[1].link == "auto"
    with pytest.raises(Exception, match="backend.link"):
        parse_backend({"link": "udp"})


def standing_driver(endpoint: str, clock: str, Ts: float, link: str = "shm", reply_timeout_s: float = 5.0,
                    ticks: int = 100_000) -> ZenohDriver:
    _, b = parse_backend({"endpoint": endpoint, "name": "tube0", "link": link,
                          "reply_timeout_s": reply_timeout_s, "lease_ms": 1000})
    d = ZenohDriver(b, Ts, 150.0, clock=clock)
    d.prepare(ticks)
    return d


def stopped(pid: int, timeout_s: float = 10.0) -> None:
    """Wait until process ``pid`` is stopped (state T in /proc)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] in ("T", "t"):
            return
        time.sleep(0.001)
    raise AssertionError(f"process {pid} did not stop")


@pytest.mark.parametrize("sig, reply_timeout_s, says, error", [
    (signal.SIGKILL, 5.0, "liveliness token", DriverFault),  # the link closes: the token goes at once
    (signal.SIGSTOP, 0.3, "no measurement of tick", DriverTimeout),  # frozen: the reply timeout
], ids=["kill", "stop"])
def test_a_dead_or_frozen_plant_ends_a_shm_wait(tmp_path, model_cache, sig, reply_timeout_s, says, error):
    sc = write_scanner(tmp_path)
    with plant(sc, "tube0") as (pl, endpoint):
        d = standing_driver(endpoint, "lockstep", 2e-5, reply_timeout_s=5.0)
        try:
            d.open()
            assert d.link == "shm"
            for n in range(200):
                d.read(n)
                d.write(n, 1.0, -1.0)
            d.read(200)
            # the timeout under test from here on (a loaded machine may stall the start for longer);
            # 0.3 s is below the 1 s lease, so a frozen plant is the timeout's to catch
            d.shm.timeout_s = reply_timeout_s
            os.kill(pl.pid, sig)
            if sig == signal.SIGSTOP:  # the stop lands when the plant next enters the kernel: wait
                stopped(pl.pid)  # for it, or a spinning plant may still answer tick 200
            d.write(200, 1.0, -1.0)
            with pytest.raises(error, match=says):
                d.read(201)
        finally:
            if sig == signal.SIGSTOP:
                os.kill(pl.pid, signal.SIGCONT)
            d.close()


def test_commands_that_stop_on_shm_zero_the_plant_and_the_driver_hears_it(tmp_path, model_cache):
    """Realtime over shm at 1 kHz: the plant holds 20 V; when the commands stop, its watchdog
    (0.2 s) drives the outputs to zero, the status says so, and the driver's next read faults."""
    sc = write_scanner(tmp_path)
    with plant(sc, "tube0", "--clock", "realtime", "--rate-hz", "1000", "--watchdog-s", "0.2") as (pl, ep):
        d = standing_driver(ep, "realtime", 1e-3)
        try:
            d.open()
            assert d.link == "shm"
            for n in range(20):
                d.read(n)
                d.write(n, 20.0, 0.0)
                time.sleep(1e-3)
            assert d.control("status")["held_v"] == [20.0, 0.0]
            st = wait_until(lambda: (s := d.control("status"))["watchdog_tripped"] and s, timeout=10.0)
            assert st["held_v"] == [0.0, 0.0] and st["link"] == "shm"
            with pytest.raises(DriverFault, match="WATCHDOG"):
                d.read(21)
        finally:
            d.close()


@pytest.mark.parametrize("link", ["shm", "zenoh"])
def test_a_realtime_sample_carries_its_time_and_a_frozen_plant_leaves_it_stale(tmp_path, model_cache, link):
    """The driver stamps each realtime sample with the time it was taken (perf_counter, shared
    on one machine). Freeze the plant: the stamp stops moving, so its age — what the loop checks —
    grows past any bound (here, 2 periods) while the value read stays the old one."""
    sc = write_scanner(tmp_path)
    Ts = 1e-3
    with plant(sc, "tube0", "--clock", "realtime", "--rate-hz", "1000", "--watchdog-s", "5") as (pl, ep):
        d = standing_driver(ep, "realtime", Ts, link=link, reply_timeout_s=30.0)
        try:
            d.open()
            assert d.link == link and d.sample_time_s is not None
            stamps = []
            for n in range(30):
                d.read(n)
                stamps.append(d.sample_time_s)
                d.write(n, 5.0, 0.0)
                time.sleep(Ts)
            assert stamps[-1] > stamps[0]  # it moves while the plant runs
            # a stamp is a boundary of the plant's grid: t0 + k Ts
            k = (stamps[-1] - d._t0) / Ts
            assert abs(k - round(k)) < 1e-6
            assert stamps[-1] <= time.perf_counter()
            os.kill(pl.pid, signal.SIGSTOP)
            try:
                time.sleep(0.05)  # anything in flight lands
                d.read(30)
                frozen = d.sample_time_s
                time.sleep(0.05)
                w = d.read(31)
                assert d.sample_time_s == frozen  # nothing newer exists
                assert time.perf_counter() - d.sample_time_s > 2 * Ts  # stale, and it shows
                assert w == d._have
            finally:
                os.kill(pl.pid, signal.SIGCONT)
        finally:
            d.close()


def test_a_realtime_run_reports_the_plant_timing(tmp_path, model_cache):
    """A short realtime job over shm: the run's metrics carry the plant's own timing."""
    job = write_job(tmp_path, 2)
    import yaml

    raw = yaml.safe_load(Path(job).read_text())
    raw["control"]["rate_hz"] = 2000.0
    Path(job).write_text(yaml.safe_dump(raw))
    sc = write_scanner(tmp_path, reply_timeout_s=5.0, name=f"rt{os.getpid()}", link="shm")
    s = load_scanner(sc)
    from dataclasses import replace

    # an age bound above a loaded machine's scheduler stalls: this test is about the metrics
    s = replace(s, loop=replace(s.loop, clock="realtime", overrun_policy="continue", max_sample_age_s=0.25))

    def factory(s_, Ts):
        d = zenoh_driver(s_, Ts)
        opened = d.open

        def open_() -> None:  # the rate this loaded machine's round trip allows is not this test's
            opened()          # business (the loop refuses a faster one before any voltage)
            d.min_period_s = None
        d.open = open_
        return d

    m = run_job(setup(load_job(job), s), factory, results_dir=tmp_path / "r")
    assert m["reason"] == "done", m["error"]
    t = m["plant_timing"]
    assert t is not None and t["samples"] > 0
    assert set(t) >= {"samples", "late", "overruns", "lateness_us"}
    assert set(t["lateness_us"]) == {"p50", "p99", "max"}


def test_the_loop_faults_on_a_stale_sample_when_the_plant_freezes(tmp_path, model_cache):
    """A realtime job over shm against a standing plant; the plant is frozen (SIGSTOP) once the
    loop runs: the driver's stamp stops moving and the loop's age check faults the job with
    "stale measurement" (long before the driver's 5 s reply timeout), ramped to zero."""
    import threading

    import yaml

    job = write_job(tmp_path, 200)  # ~0.5 s at 2 kHz: the freeze lands in the middle
    raw = yaml.safe_load(Path(job).read_text())
    raw["control"]["rate_hz"] = 2000.0
    Path(job).write_text(yaml.safe_dump(raw))
    sc = write_scanner(tmp_path, reply_timeout_s=5.0, link="shm")
    from dataclasses import replace

    with plant(sc, "tube0", "--clock", "realtime", "--rate-hz", "2000", "--watchdog-s", "5") as (pl, ep):
        s = load_scanner(sc)
        # an age bound well above the scheduler stalls of a loaded machine (1-12 ms), well below the
        # 1 s freeze: only the freeze can trip it
        loop = replace(s.loop, clock="realtime", overrun_policy="continue", max_sample_age_s=0.25)
        s = replace(s, loop=loop,
                    backend=replace(s.backend, endpoint=ep))
        frozen = threading.Event()

        def freeze(_loop) -> None:
            def later() -> None:
                time.sleep(0.05)
                os.kill(pl.pid, signal.SIGSTOP)
                frozen.set()
                time.sleep(1.0)  # the loop has long faulted: let the plant answer the close
                os.kill(pl.pid, signal.SIGCONT)
            threading.Thread(target=later, daemon=True).start()

        def factory(s_, Ts):
            d = zenoh_driver(s_, Ts)
            opened = d.open

            def open_() -> None:  # (as above: the round trip this loaded machine allows is not at issue)
                opened()
                d.min_period_s = None
            d.open = open_
            return d

        try:
            m = run_job(setup(load_job(job), s), factory, results_dir=tmp_path / "r", on_loop=freeze)
        finally:
            os.kill(pl.pid, signal.SIGCONT)
    assert frozen.is_set()
    assert m["state"] == "faulted" and "stale measurement" in m["error"], m["error"]
    assert m["ticks"] < m["ticks_planned"]
