"""Real time in process: the converter samples on the loop's clock, and the compiled run is one call.

A DAQ card's converter clocked by the loop's period takes tick ``n``'s sample at the tick's
deadline ``t0 + n Ts``, wherever in the period the code gets to read it; a late tick delays its
command, it does not move its sample against its reference. Read at the moment the code got
there (the model before), a tick 14 µs late into a 20 µs period compared the reference with where
the tube was 14 µs later (66 nm off on the paper raster at 50 kHz, measured) and kicked the loop.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

from drivers.sim import SimDriver
from plant_sim.chain import ModalPlant, PlantChain, SensorSettings
from scanctl.config.controller import ControllerSettings
from scanctl.config.loop import LoopSettings
from scanctl.runtime.loop import ControlLoop

TS = 2e-5  # the paper's 50 kHz
U, V = 10.0, -4.0


def _chains(model):
    """A chain sampling on a clock from t0 = 0, and one read at given times (the exact answer)."""
    clocked, exact = PlantChain(model, TS, 150.0), PlantChain(model, TS, 150.0)
    for c in (clocked, exact):
        c.start_clock(0.0)
    clocked.sample_clock(0.0)
    return clocked, exact


def test_a_late_read_gets_the_sample_of_its_deadline(test_model):
    """Read 0.7 periods late, the reading is the tube at the deadline (to 1e-12), not 0.7 periods on
    (which differs by far more: the tube is moving)."""
    clocked, exact = _chains(test_model)
    for c in (clocked, exact):
        c.measure_at(0, 0.0)
        c.apply_at(0, 0.1 * TS, U, 0.0)
    late = np.array(clocked.measure_at(1, 1.7 * TS))
    at_edge = np.array(exact.measure_at(1, TS))
    moved = PlantChain(test_model, TS, 150.0)
    moved.start_clock(0.0)
    moved.measure_at(0, 0.0)
    moved.apply_at(0, 0.1 * TS, U, 0.0)
    then = np.array(moved.measure_at(1, 1.7 * TS))
    scale = np.max(np.abs(at_edge))
    assert late == pytest.approx(at_edge, rel=1e-12, abs=1e-12 * scale)
    assert np.max(np.abs(then - at_edge)) > 0.5 * scale  # from rest x ~ t^2: 1.6^2 / 0.9^2 ≈ 3x


def test_a_command_a_period_late_leaves_the_next_sample_to_the_old_one(test_model):
    """Tick 1 writes after tick 2's edge: tick 2's sample was taken at its edge with tick 0's
    command still held (the converter held it), and the late command acts only from its arrival."""
    clocked, exact = _chains(test_model)
    for c in (clocked, exact):
        c.measure_at(0, 0.0)
        c.apply_at(0, 0.1 * TS, U, 0.0)
    clocked.measure_at(1, 1.2 * TS)
    clocked.apply_at(1, 2.3 * TS, V, 0.0)  # past tick 2's edge at 2 Ts
    exact.measure_at(1, TS)
    exact.apply_at(1, 2.0 * TS, U, 0.0)  # U still held at tick 2's edge
    want = exact.measure_at(2, 2.0 * TS)
    assert clocked.measure_at(2, 2.4 * TS) == pytest.approx(want, rel=1e-12, abs=1e-18)
    clocked.apply_at(2, 2.5 * TS, V, 0.0)  # tick 2 holds V on
    # tick 3's sample: U until 2.3 Ts, V from there (exact: a chain given those arrival times)
    ref = PlantChain(test_model, TS, 150.0)
    ref.start_clock(0.0)
    ref.measure_at(0, 0.0)
    ref.apply_at(0, 0.1 * TS, U, 0.0)
    ref.measure_at(1, 2.3 * TS)
    ref.apply_at(1, 2.3 * TS, V, 0.0)
    assert clocked.measure_at(3, 3.1 * TS) == pytest.approx(ref.measure_at(2, 3.0 * TS), rel=1e-12, abs=1e-18)


def _quiet(model, Ts: float) -> SimDriver:
    return SimDriver(model, Ts, 150.0, sensor=SensorSettings(noise_m=0.0, adc_bits=0))


def test_the_compiled_tick_samples_at_its_deadlines(test_model):
    """Periods of 0.1 µs, far shorter than a tick (policy continue): the compiled loop runs 200
    ticks in tens of µs, yet tick ``n`` reads the tube at ``t0 + n Ts``. A command held since t0
    can have moved it no more than the step response does within ``n Ts``; a reading taken when the
    code got there (200 ticks at >= 0.1 µs each, 20 µs and more) would be far beyond that."""
    Ts, n = 1e-7, 200
    u = np.zeros((n, 2))
    u[:, 0] = U
    lp = ControlLoop(_quiet(test_model, Ts), Ts, u, u * 0, False, ControllerSettings(),
                     LoopSettings(clock="realtime", overrun_policy="continue", ramp_s=2 * Ts))
    lp.arm()
    out = lp.run()
    assert lp._compiled is not None and out.reason == "done" and out.ticks == n
    w = lp.rec.w[:n, 0]
    grid = np.linspace(0.0, n * Ts, 401)[1:]
    bound = max(abs(_step(test_model, t)) for t in grid)
    assert np.max(np.abs(w)) <= bound * (1 + 1e-9)
    # what reading at the run's own times would have shown: the run took elapsed_s for its ticks
    assert abs(_step(test_model, out.elapsed_s)) > 3 * bound


def _step(model, t: float) -> float:
    p = ModalPlant(model, t)
    p.step(U, 0.0)
    return p.wx


def test_a_realtime_run_is_one_call_watched_from_the_caller(test_model):
    """The compiled real-time run: the progress marks come in order, as many as in lockstep, from
    the caller's thread; a cancel from another thread stops it within the run and it ramps."""
    Ts, n = 1e-4, 400  # 40 ms
    u = np.zeros((n, 2))
    marks: dict[str, list] = {}
    for clock in ("lockstep", "realtime"):
        lp = ControlLoop(_quiet(test_model, Ts), Ts, u, u, False, ControllerSettings(),
                         LoopSettings(clock=clock, overrun_policy="continue", ramp_s=2 * Ts))
        lp.arm()
        seen = marks[clock] = []
        out = lp.run(lambda k, N, seen=seen: seen.append((k, N, threading.current_thread().name)))
        assert out.reason == "done" and out.ticks == n
    assert [m[:2] for m in marks["realtime"]] == [m[:2] for m in marks["lockstep"]]
    assert len(marks["lockstep"]) == 20
    assert {m[2] for m in marks["realtime"]} == {threading.current_thread().name}
    lp = ControlLoop(_quiet(test_model, Ts), Ts, np.zeros((20 * n, 2)), np.zeros((20 * n, 2)), False,
                     ControllerSettings(), LoopSettings(clock="realtime", overrun_policy="continue",
                                                        ramp_s=3 * Ts))
    lp.arm()
    timer = threading.Timer(0.05, lp.cancel)  # 0.05 s into a 0.8 s run
    timer.start()
    out = lp.run()
    timer.join()
    assert out.reason == "cancelled" and 0 < out.ticks < 20 * n and lp.ramp_ticks == 3


def test_a_progress_hook_that_raises_stops_the_ticks_first(test_model):
    """Ctrl-C raised in the progress callback (the watching thread): the ticks' thread stops where it
    is (no tick after the stop), then the loop ramps, as from the Python tick."""
    Ts, n = 1e-4, 4000  # 0.4 s
    u = np.zeros((n, 2))
    lp = ControlLoop(_quiet(test_model, Ts), Ts, u, u, False, ControllerSettings(),
                     LoopSettings(clock="realtime", overrun_policy="continue", ramp_s=2 * Ts))
    lp.arm()

    def hook(k, N):
        raise KeyboardInterrupt

    out = lp.run(hook)
    assert out.reason == "interrupted" and 0 < out.ticks < n and lp.ramp_ticks == 2
    assert int(lp._compiled.io[0]) == out.ticks  # nothing ticked on behind the ramp


def test_a_tube_with_hysteresis_runs_compiled_in_real_time(test_model):
    """The play operators act once per command, when it arrives: rate-independent, so after a real-
    time run their state is exactly that of the commands sent (the recorded ones, then the ramp's)
    replayed through fresh operators, whatever the scheduler did to the ticks' times."""
    from plant_sim.chain import DacSettings, Play
    from plant_sim.hysteresis import Hysteresis, uniform_weights

    r, p = uniform_weights(0.12, 16, 150.0)
    real = test_model.with_nonlinearity(Hysteresis(np.stack([r, r]), np.stack([p, p])), None)
    Ts, n = 1e-4, 300
    t = np.arange(n) * Ts
    u = 120.0 * np.stack([np.sin(2 * np.pi * 20 * t), np.cos(2 * np.pi * 30 * t)], axis=1)  # plays move
    drv = _quiet(real, Ts)
    lp = ControlLoop(drv, Ts, u, u * 0, False, ControllerSettings(),
                     LoopSettings(clock="realtime", overrun_policy="continue", ramp_s=3 * Ts))
    lp.arm()
    close, seen = drv.close, []
    drv.close = lambda: (seen.extend(h.z.copy() for h in drv.chain.hyst), close())  # the state at the stop
    out = lp.run()
    assert lp._compiled is not None and out.reason == "done"
    sent = lp.rec.trimmed()["u"]
    assert len(sent) == n + 3
    gain = DacSettings().amp_gain
    for ax, h in enumerate(drv.chain.hyst):
        fresh = Play(np.concatenate([[0.0], h.r]), np.concatenate([[h.hs[0]], h.p]))
        for v in sent[:, ax]:
            fresh.step(v * gain)
        assert np.any(seen[ax] != 0.0) and np.array_equal(fresh.z, seen[ax])


def test_the_loop_puts_its_deadlines_just_after_a_backends_sample_edges(test_model):
    """A backend whose converter has its own clock (a plant process): the loop's tick 0 is due just
    after one of its edges, by half the round trip the backend measured (at least a tenth of a
    period), never at whatever phase the run happened to start at."""
    from scanctl.runtime.loop import SAMPLE_LAG, _first_deadline

    Ts = 1e-4
    drv = _quiet(test_model, Ts)
    assert _first_deadline(drv, Ts, 5.0) == 5.0  # it samples on the loop's clock: no edges to follow
    drv.sample_clock_t0_s, drv.min_period_s = 3.00001234, 30e-6
    for t in (3.5, 3.50002, 3.5000149, 7.123456):
        t0 = _first_deadline(drv, Ts, t)
        k = (t0 - 15e-6 - drv.sample_clock_t0_s) / Ts
        assert t <= t0 < t + Ts and abs(k - round(k)) < 1e-6
    drv.min_period_s = None
    t0 = _first_deadline(drv, Ts, 3.5)
    k = (t0 - SAMPLE_LAG * Ts - drv.sample_clock_t0_s) / Ts
    assert abs(k - round(k)) < 1e-6
    # a run follows it: the Python tick (a driver with a patched read) takes its deadlines from there
    n = 30
    lp = ControlLoop(drv, Ts, np.zeros((n, 2)), np.zeros((n, 2)), False, ControllerSettings(),
                     LoopSettings(clock="realtime", overrun_policy="continue", max_sample_age_s=1.0))
    read = drv.read
    drv.read = lambda tick: read(tick)
    lp.arm()
    assert lp._compiled is None
    out = lp.run()
    k = (lp._t0 - SAMPLE_LAG * Ts - drv.sample_clock_t0_s) / Ts
    assert out.reason == "done" and abs(k - round(k)) < 1e-6


def test_sched_fifo_reports_the_kernels_realtime_throttling():
    """With SCHED_FIFO applied the metrics say whether the kernel throttles it (a busy-waiting
    loop is stopped ~50 ms after each 0.95 s when it does); where FIFO is not permitted, why not."""
    from pathlib import Path

    from scanctl.runtime.loop import RT_RUNTIME, apply_sched, restore_sched

    sched, restore = apply_sched(LoopSettings(clock="realtime", fifo_priority=10, mlock=False))
    try:
        if "fifo_error" in sched:
            assert sched["fifo_priority"] is None
        else:
            assert sched["fifo_priority"] == 10
            assert sched["rt_runtime_us"] == int(Path(RT_RUNTIME).read_text())
    finally:
        restore_sched(restore)
