"""Runtime with the in-process plant: driver limits, loop check, feedforward accuracy."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from drivers.sim import SimDriver
from plant_sim.schema import ConfigError
from scanctl.config.controller import ControllerSettings
from scanctl.config.job import load_job
from scanctl.config.scanner import load_scanner
from scanctl.feedback.stability import check_loop, require_stable
from scanctl.runtime.run import run_job, setup

CONFIGS = Path(__file__).resolve().parents[1] / "configs"

JOB = load_job(CONFIGS / "jobs" / "paper-raster.yaml")


def with_mode(job, mode):
    return replace(job, control=replace(job.control, mode=mode))


def test_driver_clamps_and_counts(nominal_model):
    d = SimDriver(nominal_model, 2e-5, limit_v=10.0)
    with d:
        d.read(0)
        assert d.write(0, 25.0, -3.0) == (10.0, -3.0)
        d.read(1)
        assert d.write(1, -11.0, 12.0) == (-10.0, 10.0)
    assert d.clamps == 3


def test_pi_stability_limits_match_measurement(nominal_model):
    # measured on the 850 Hz, 0.5 %-damped mode with 1.5 samples of delay at
    # 50 kHz: P alone stable for kp*G0 <= 0.0675, I alone for ki*G0 <= ~57 rad/s
    G0 = nominal_model.static_gain()[0, 0]
    Ts = 2e-5
    ok = lambda **k: check_loop(nominal_model, ControllerSettings(damping="none", **k), Ts).stable  # noqa: E731
    assert ok(kp=0.060 / G0) and not ok(kp=0.075 / G0)
    assert ok(ki=50 / G0) and not ok(ki=70 / G0)
    with pytest.raises(ConfigError, match="spectral radius"):
        require_stable(nominal_model, ControllerSettings(kp=0.1 / G0, damping="none"), Ts)


def test_nominal_feedforward_tracks_paper_raster():
    sc = load_scanner(CONFIGS / "scanner-nominal.yaml")
    ff = run_job(setup(with_mode(JOB, "feedforward"), sc))
    unc = run_job(setup(with_mode(JOB, "uncompensated"), sc))
    for ax in ("x", "y"):
        # the bound: <= 10 nm (damped design) and >= 30x below the uncompensated baseline
        assert ff["rms_error_m"][ax] <= 10e-9
        assert unc["rms_error_m"][ax] >= 30 * ff["rms_error_m"][ax]
    assert ff["ticks"] == ff["ticks_planned"] and ff["state"] == "stopped"
    # every stop ramps the outputs to zero
    assert ff["final_command_v"] == [0.0, 0.0]
    assert ff["clamps"] == 0 and np.isfinite(ff["ticks_per_s"])


class CancelAt(SimDriver):
    """The in-process plant, cancelling its loop at a given tick (as a client would)."""

    def __init__(self, *a, at: int, **k):
        super().__init__(*a, **k)
        self.at = at
        self.loop = None
        self.sent: list[tuple[float, float]] = []  # what the plant received, tick by tick

    def _write(self, tick, ux, uy):
        if tick == self.at and self.loop is not None:
            self.loop.cancel()
        self.sent.append((ux, uy))
        super()._write(tick, ux, uy)


class DiesAt(SimDriver):
    def __init__(self, *a, at: int, **k):
        super().__init__(*a, **k)
        self.at = at
        self.sent = []

    def _write(self, tick, ux, uy):
        self.sent.append((ux, uy))
        if tick == self.at:
            from drivers.base import DriverFault

            raise DriverFault("plant tube0 lost")
        super()._write(tick, ux, uy)


def factory(cls, **kw):
    def make(s, Ts):
        from plant_sim.cache import model_from

        return cls(model_from(s.scanner.plant_model_path), Ts, s.scanner.limit_v, s.sensor, s.dac, **kw)
    return make


def test_cancel_ramps_to_zero():
    sc = load_scanner(CONFIGS / "scanner-sil.yaml")
    drivers = []

    def hook(loop):
        loop.driver.loop = loop
        drivers.append(loop.driver)

    m = run_job(setup(with_mode(JOB, "feedforward"), sc), factory(CancelAt, at=700), on_loop=hook)
    assert m["state"] == "stopped" and m["reason"] == "cancelled"
    assert m["ticks"] == 701 < m["ticks_planned"]
    d = drivers[0]
    assert d.last_command == (0.0, 0.0)
    # the whole ramp the plant received after the cancel: every tick nearer 0 V on the same side
    # (no overshoot through 0), no step beyond the amplifier's slew nor twice the linear ramp's
    # (|u0| / n_ramp a tick; a smooth ramp's steepest is 1.5x that), exactly 0 V at its end
    sent = np.array(d.sent)
    u0, ramp = sent[700], sent[701:]
    assert len(ramp) == d.loop.n_ramp and np.abs(u0).max() > 1.0  # it was driving the tube
    steps = np.abs(np.diff(sent[700:], axis=0))
    assert np.all(np.diff(np.abs(sent[700:]), axis=0) <= 1e-12) and np.all(ramp * np.sign(u0) >= 0.0)
    assert steps.max() <= sc.slew_v_per_s / sc.dac.amp_gain / JOB.control.rate_hz
    assert np.all(steps <= 2 * np.abs(u0) / d.loop.n_ramp + 1e-12)
    assert tuple(ramp[-1]) == (0.0, 0.0)


def test_ramp_is_monotone_and_reaches_zero(tmp_path):
    sc = load_scanner(CONFIGS / "scanner-sil.yaml")
    loops = []

    def hook(loop):
        loop.driver.loop = loop
        loops.append(loop)

    run_job(setup(with_mode(JOB, "feedforward"), sc), factory(CancelAt, at=400), on_loop=hook)
    rec = loops[0].rec
    ramp = np.abs(rec.u[401:rec.n])
    assert ramp.shape[0] == loops[0].n_ramp
    assert np.all(np.diff(ramp, axis=0) <= 1e-12) and np.all(ramp[-1] == 0.0)
    assert np.abs(rec.u[400]).max() > 1.0  # it was driving the tube when cancelled


def test_driver_fault_faults_the_loop_and_commands_zero():
    sc = load_scanner(CONFIGS / "scanner-sil.yaml")
    drivers = []
    m = run_job(setup(with_mode(JOB, "feedforward"), sc), factory(DiesAt, at=300),
                on_loop=lambda loop: drivers.append(loop.driver))
    assert m["state"] == "faulted" and m["reason"] == "fault"
    assert "tube0" in m["error"]
    assert drivers[0].sent[-1] == (0.0, 0.0)  # the last thing tried is zero volts


def test_realtime_clock_moves_the_plant_with_the_wall_clock():
    # in real time the in-process plant follows the wall clock (each command held from when it
    # arrived: tests/test_kernel_realtime.py checks that against the exact answer), so the
    # readings are no longer the lockstep ones; lateness is recorded for every tick. Feedforward:
    # on a loaded machine a closed loop with milliseconds of lateness may go unstable and be
    # stopped by the supervisor (as it would on hardware); an open loop runs to its end
    sc = load_scanner(CONFIGS / "scanner-nominal.yaml")
    # 50 kHz in real time on a shared 2-core machine: late ticks are expected and beside the
    # point here, so they must not fault the run
    sc = replace(sc, loop=replace(sc.loop, overrun_policy="continue"))
    short = replace(JOB, scan=replace(JOB.scan, lines=2))
    loops = {}
    for clock in ("lockstep", "realtime"):
        run_job(setup(with_mode(short, "feedforward"), sc, clock=clock),
                on_loop=lambda loop, c=clock: loops.__setitem__(c, loop))
    a, b = loops["lockstep"].rec, loops["realtime"].rec
    assert a.n == b.n
    assert not np.array_equal(a.w[: a.n], b.w[: b.n])
    assert np.all(b.lateness[: b.n - loops["realtime"].n_ramp] >= 0)
    assert np.all(a.lateness == 0)


class Slow(SimDriver):
    """A backend that takes two periods to answer every write (an overloaded instrument)."""

    def _write(self, tick, ux, uy):
        import time

        time.sleep(2 * self.Ts)
        super()._write(tick, ux, uy)


def test_overrun_policy_fault_stops_a_late_loop(nominal_model):
    from scanctl.config.loop import LoopSettings
    from scanctl.runtime.loop import ControlLoop

    Ts = 1e-3
    n = 200
    u = np.zeros((n, 2))
    loop = ControlLoop(Slow(nominal_model, Ts, 10.0), Ts, u, u, False, ControllerSettings(),
                       LoopSettings(clock="realtime", overrun_policy="fault", max_overruns=5,
                                    max_consecutive_overruns=100, max_sample_age_s=1.0))
    loop.arm()
    out = loop.run()
    # (the converter samples at each deadline, so these late ticks read samples periods old: the
    # stale check is set past that, to test the overrun policy alone)
    # every tick after the first is later than a period: the 6th overrun faults the loop
    assert out.state.value == "faulted" and "overrun" in out.error
    assert out.overruns == 6 and out.ticks < n


def test_cpu_affinity_is_applied_when_permitted(nominal_model):
    import os

    from scanctl.config.loop import LoopSettings
    from scanctl.runtime.loop import ControlLoop

    before = os.sched_getaffinity(0)
    cpu = min(before)
    u = np.zeros((10, 2))
    loop = ControlLoop(SimDriver(nominal_model, 2e-5, 10.0), 2e-5, u, u, False, ControllerSettings(),
                       LoopSettings(cpu=cpu))
    seen = []
    loop.driver.prepare = lambda n: None
    orig = loop.driver._write

    def spy(tick, ux, uy):
        seen.append(os.sched_getaffinity(0))
        orig(tick, ux, uy)

    loop.driver._write = spy
    loop.arm()
    try:
        out = loop.run()
        assert out.sched["cpu"] == cpu or "cpu_error" in out.sched
        if out.sched["cpu"] == cpu:
            assert seen[0] == {cpu}  # pinned while running
        assert os.sched_getaffinity(0) == before  # and given back afterwards
    finally:
        os.sched_setaffinity(0, before)


class Misreported(SimDriver):
    """A backend whose channels disagree with the scanner: another range or amplifier gain."""

    writes = 0

    def __init__(self, *a, limit_scale: float = 1.0, gain_scale: float = 1.0, **k):
        super().__init__(*a, **k)
        from drivers.base import Channel, ChannelInfo

        o = self.info.outputs[0]
        ch = lambda n: Channel(n, "V", o.limit * limit_scale, o.calibration * gain_scale)  # noqa: E731
        self.info = ChannelInfo((ch("u_x"), ch("u_y")), self.info.inputs)

    def _write(self, tick, ux, uy):
        Misreported.writes += 1
        super()._write(tick, ux, uy)


@pytest.mark.parametrize("scales, field", [((2.0, 1.0), "amplifier.limit_v"), ((1.0, 3.0), "dac.amp_gain")])
def test_a_driver_that_disagrees_with_the_scanner_is_refused_before_any_write(scales, field):
    sc = load_scanner(CONFIGS / "scanner-nominal.yaml")
    s = setup(with_mode(JOB, "feedforward"), sc)
    factory = lambda s, Ts: Misreported(s.design, Ts, sc.limit_v, s.sensor, s.dac,  # noqa: E731
                                        limit_scale=scales[0], gain_scale=scales[1])
    Misreported.writes = 0
    with pytest.raises(ConfigError) as err:
        run_job(s, factory)
    assert err.value.field == field and Misreported.writes == 0
    # the same driver with honest channels runs
    honest = lambda s, Ts: Misreported(s.design, Ts, sc.limit_v, s.sensor, s.dac)  # noqa: E731
    assert run_job(s, honest)["reason"] == "done" and Misreported.writes > 0
