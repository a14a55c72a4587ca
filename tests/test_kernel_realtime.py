"""In-process real time: the tube between the real arrival times of the commands, the age of a
measurement, memory locking."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.sim import SimDriver
from plant_sim.chain import ModalPlant, PlantChain
from plant_sim.modal import ModalModel
from scanctl.feedback.laws import ControllerSettings
from scanctl.runtime.loop import ControlLoop, LoopSettings, apply_sched, restore_sched


def _mid_period(model: ModalModel, Ts: float, arrive: float, U: float = 10.0):
    """A command ``U`` on x from rest, arriving ``arrive`` × Ts into the first period, read at Ts:
    (the honest in-process plant, the exact continuous-time answer, the period-per-write plant)."""
    chain = PlantChain(model, Ts, 150.0)
    chain.start_clock(0.0)
    assert chain.measure_at(0, 0.0) == (0.0, 0.0)
    chain.apply_at(0, arrive * Ts, U, 0.0)
    honest = chain.measure_at(1, Ts)
    # exact: the tube held at rest until the arrival, then U for the rest of the period; a ZOH
    # discretised at that interval (scipy's expm, not the code under test) is that exactly
    exact = ModalPlant(model, (1.0 - arrive) * Ts)
    exact.step(U, 0.0)
    whole = ModalPlant(model, Ts)  # what the plant did before: the command held from the period start
    whole.step(U, 0.0)
    return np.array(honest), np.array([exact.wx, exact.wy]), np.array([whole.wx, whole.wy])


@pytest.mark.parametrize("arrive", [0.3, 0.5, 0.9])
def test_a_command_arriving_mid_period_acts_from_its_arrival(test_model, arrive):
    """On the test tube at 50 kHz: the honest plant is the exact answer; the period-per-write plant
    counts the command from the start of the period and is far off."""
    honest, exact, whole = _mid_period(test_model, 2e-5, arrive)
    assert honest == pytest.approx(exact, rel=1e-9, abs=1e-9 * np.max(np.abs(exact)))
    assert np.max(np.abs(whole - exact)) > 0.2 * np.max(np.abs(exact))


def test_the_early_response_grows_as_the_square_of_the_hold():
    """The physics of the case: from rest, a held force accelerates a mode, x ≈ f t^2 / 2 while
    w t ≪ 1 (inertia). A command arriving half a period late has acted for Ts/2 when the next
    sample is taken: a quarter of the displacement the period-per-write plant shows (to
    (w Ts)^2 / 12 ≈ 0.1 % for an 850 Hz mode at 50 kHz), not a half."""
    w = 2 * np.pi * 850.0
    m = ModalModel(np.array([w]), np.array([[1e4, 0.0]]), np.array([[1.0], [0.0]]), np.array([0.01]), ("x",))
    honest, exact, whole = _mid_period(m, 2e-5, 0.5)
    assert honest[0] / whole[0] == pytest.approx(0.25, abs=(w * 2e-5) ** 2 / 6)
    assert honest[0] == pytest.approx(exact[0], rel=1e-12)


class _Old(SimDriver):
    """Stamps every sample a second before it returns it (a backend that hands out an old one)."""

    def read(self, tick):
        w = super().read(tick)
        self.sample_time_s = self.clock() - 1.0
        return w


@pytest.mark.parametrize("driver, faults", [(_Old, True), (SimDriver, False)])
def test_a_stale_measurement_faults_in_real_time(nominal_model, driver, faults):
    """With max_sample_age_s 0.5 s a sample taken 1 s ago faults (and ramps) at the first tick; the
    in-process plant's own samples (stamped at the read) run through. 0.5 s: far above any
    scheduler stall between the read and the check, so the fresh case cannot fault by accident."""
    Ts, n = 1e-3, 20
    u = np.zeros((n, 2))
    lp = ControlLoop(driver(nominal_model, Ts, 10.0), Ts, u, u, False, ControllerSettings(),
                     LoopSettings(clock="realtime", overrun_policy="continue", max_sample_age_s=0.5,
                                  ramp_s=3 * Ts))
    lp.arm()
    out = lp.run()
    if faults:
        assert out.reason == "fault" and "stale measurement at tick 0" in out.error and out.ticks == 0
        assert lp.ramp_ticks == 3
    else:
        assert out.reason == "done" and out.ticks == n


def test_default_sample_age_is_two_periods(nominal_model):
    u = np.zeros((4, 2))
    lp = ControlLoop(SimDriver(nominal_model, 2e-5, 10.0), 2e-5, u, u, False, ControllerSettings(),
                     LoopSettings())
    assert lp.max_sample_age_s == pytest.approx(4e-5)


def test_realtime_locks_memory_and_says_so():
    """mlockall where permitted: the metrics' sched dict says whether it held, or why not."""
    sched, restore = apply_sched(LoopSettings(clock="realtime"))
    try:
        assert isinstance(sched["mlock"], bool)
        assert sched["mlock"] or sched["mlock_error"]
    finally:
        restore_sched(restore)
    sched, restore = apply_sched(LoopSettings(clock="lockstep"))
    assert "mlock" not in sched


def test_the_compiled_tick_runs_in_real_time(test_model):
    """In real time against the in-process plant the compiled tick paces itself (lateness recorded
    for every tick) and follows the wall clock; with policy continue it runs to the end on any load."""
    Ts, n = 1e-3, 60
    u = np.zeros((n, 2))
    u[:, 0] = 5.0
    lp = ControlLoop(SimDriver(test_model, Ts, 10.0), Ts, u, u * 0, False, ControllerSettings(),
                     LoopSettings(clock="realtime", overrun_policy="continue", ramp_s=2 * Ts))
    lp.arm()
    out = lp.run()
    assert lp._compiled is not None and lp._compiled.realtime
    assert out.reason == "done" and out.ticks == n and lp.ramp_ticks == 2
    assert np.all(lp.rec.lateness[:n] > 0)  # every tick waited for its deadline and measured how late
    # a 5 V step held from tick 0: the tube rings about its static answer (its lightly damped first
    # mode, ~850 Hz, still +-25 % of the step at 30-60 ms: measured), and the ring seen at 1 kHz
    # (aliased to ~150 Hz) averages out over the last 30 samples (4.5 of its periods) to a few %,
    # whatever the scheduler did to the ticks' times
    static = test_model.static_gain()[0, 0] * 5.0
    assert abs(np.mean(lp.rec.w[n - 30:n, 0]) - static) < 0.3 * abs(static)


def test_the_compiled_tick_keeps_the_overrun_policy(test_model):
    """A period of 0.1 µs no tick can keep: the policy (no late tick allowed) faults at the first,
    ramped, and counts it."""
    Ts, n = 1e-7, 100
    u = np.zeros((n, 2))
    lp = ControlLoop(SimDriver(test_model, Ts, 10.0), Ts, u, u, False, ControllerSettings(),
                     LoopSettings(clock="realtime", max_overruns=0, max_consecutive_overruns=0,
                                  ramp_s=3 * Ts))
    lp.arm()
    out = lp.run()
    assert lp._compiled is not None
    assert out.reason == "fault" and "overrun policy" in out.error and out.overruns == 1 and out.ticks == 0
    assert lp.ramp_ticks == 3
