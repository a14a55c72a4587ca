"""The compiled tick (scanctl.runtime.kernel) against the frozen Python tick (tests/reference_loop.py).

Tolerance: with the shipped 20-bit DAC and ADC the readings, the tables and every stop are
bit-identical, and the commands ``u_fb`` and ``u`` agree to 1e-12 of their largest value
(measured: <= 4e-15); without converters the readings agree to 1e-12 of theirs too. They are not bit-identical
because the Python tick's matrix products ran in OpenBLAS's dgemv, whose blocked, fused
multiply-add summation order is its own (and differs between CPUs), while the compiled products
sum each row's nonzero entries left to right in IEEE order (no fastmath, no contraction). The
20-bit DAC and ADC absorb those last bits: the plant sees, and the loop reads, the same values.
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from reference_loop import RefLoop, RefSupervisor  # noqa: E402

from drivers.sim import SimDriver  # noqa: E402
from plant_sim.chain import SensorSettings  # noqa: E402
from scanctl.config.job import load_job  # noqa: E402
from scanctl.config.loop import LoopSettings  # noqa: E402
from scanctl.config.scanner import load_scanner  # noqa: E402
from scanctl.feedback.envelope import Envelope  # noqa: E402
from scanctl.runtime.loop import ControlLoop  # noqa: E402
from scanctl.runtime.supervisor import Supervisor  # noqa: E402

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
REL = 1e-12  # of each command channel's largest value (module docstring)
MODES = ("uncompensated", "feedforward", "feedback", "2dof")


def same(a: dict, b: dict, quantised: bool = False) -> None:
    """Two recordings: bit-identical but for the commands (and, without the DAC and ADC to absorb
    the last bits, the readings), which agree to REL."""
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].shape == b[k].shape, k
        if k in ("u_fb", "u") or (k == "w" and not quantised):
            scale = np.max(np.abs(b[k]), initial=0.0)
            assert np.max(np.abs(a[k] - b[k]), initial=0.0) <= REL * scale, k
        else:
            assert np.array_equal(a[k], b[k]), k


def both(monkeypatch, run) -> tuple[list, list]:
    """``run()`` with the product's loop, then with the frozen reference (loop, controllers, plant
    product, supervisor); the loops each made."""
    import scanctl.runtime.frames as frames
    import scanctl.runtime.prepare as prepare

    got, ref = [], []
    run(got.append)
    monkeypatch.setattr(frames, "ControlLoop", RefLoop)  # where a job's loop is built
    monkeypatch.setattr(prepare, "Supervisor", RefSupervisor)  # where its supervisor is
    run(ref.append)
    monkeypatch.undo()
    assert ref and all(isinstance(loop, RefLoop) for loop in ref)  # the reference really ran
    return got, ref


@pytest.fixture(scope="module")
def oracle():
    """The shipped scanner with fixed gains (no design per job: the test stays cheap)."""
    return load_scanner(CONFIGS / "scanner-oracle.yaml")


@pytest.mark.parametrize("job", sorted(p.name for p in (CONFIGS / "jobs").glob("*.yaml")
                                       if "ilc" not in p.name))
def test_compiled_equals_reference_on_every_shipped_job_and_mode(job, oracle, test_model, monkeypatch):
    from scanctl.runtime.run import run_job, setup

    j = load_job(CONFIGS / "jobs" / job)
    for mode in MODES:
        s = setup(replace(j, control=replace(j.control, mode=mode)), oracle, design=test_model)
        got, ref = both(monkeypatch, lambda keep, s=s: run_job(s, on_loop=keep))
        assert got[0]._compiled is not None  # the compiled tick ran, not the Python one
        same(got[0].rec.trimmed(), ref[0].rec.trimmed(), quantised=True)
        assert got[0].driver.clamps == ref[0].driver.clamps


def test_learning_frames_equal_the_reference(oracle, test_model, monkeypatch):
    """The learning job (3 of its frames): every frame's tables come from the one before, so any
    difference would grow from frame to frame."""
    from scanctl.runtime.run import run_job, setup

    j = load_job(CONFIGS / "jobs" / "paper-raster-ilc.yaml")
    j = replace(j, scan=replace(j.scan, frames=3))
    s = setup(j, oracle, design=test_model)
    metrics = []

    def run(keep):
        metrics.append(run_job(s, on_loop=keep))

    got, ref = both(monkeypatch, run)
    assert len(got) == len(ref) == 3
    for a, b in zip(got, ref, strict=True):
        same(a.rec.trimmed(), b.rec.trimmed(), quantised=True)
    rms = [[(f["rms_x_m"], f["rms_y_m"]) for f in m["frames"]] for m in metrics]
    assert rms[0] == rms[1]


def _loops(model, Ts, u, r, feedback, ctrl, settings, sup=None, driver=SimDriver, **kw):
    """The product's loop and the reference on two fresh drivers of the same plant."""
    a = ControlLoop(driver(model, Ts, kw.get("limit", 150.0), kw.get("sensor")), Ts, u, r, feedback, ctrl,
                    settings, sup() if sup else None)
    b = RefLoop(driver(model, Ts, kw.get("limit", 150.0), kw.get("sensor")), Ts, u, r, feedback, ctrl,
                settings, sup(ref=True) if sup else None)
    return a, b


def _raster(n, amp=10.0):
    t = np.arange(n) / n
    r = np.stack([amp * 1e-6 * np.sin(2 * np.pi * 3 * t), amp * 1e-6 * np.sin(2 * np.pi * 5 * t)], axis=1)
    return r


@pytest.fixture(scope="module")
def ctrl(oracle):
    return oracle.controller


def test_saturation_clamps_and_antiwindup_equal_the_reference(test_model, ctrl):
    """A 20 V amplifier against a raster that needs more: the clamps, the anti-windup's held
    integrator and the saturated commands, tick for tick."""
    Ts, n = 2e-5, 3000
    r = _raster(n, amp=15.0)
    u = r / 1.3e-7  # a feedforward of about the static gain: well past 20 V
    a, b = _loops(test_model, Ts, u, r, True, ctrl, LoopSettings(), limit=20.0)
    for lp in (a, b):
        lp.arm()
    oa, ob = a.run(), b.run()
    assert a._compiled is not None and oa.clamps > 100
    assert (oa.clamps, oa.reason, oa.ticks) == (ob.clamps, ob.reason, ob.ticks)
    same(a.rec.trimmed(), b.rec.trimmed())


def _tight_supervisor(Ts, n, ref=False):
    """A supervisor whose predicted envelope is 1 µV: any feedback command is out of it."""
    env = Envelope(np.full((n, 2), 1e-6), np.full((n, 2), 1e-6), (0.0, 0.0), (0.0, 0.0), 2000.0, 0.5e-3)
    return (RefSupervisor if ref else Supervisor)(Ts, (50e-6, 50e-6), env, 150.0)


@pytest.mark.parametrize("case", ["unstable", "over-range"])
def test_supervisor_stops_at_the_same_tick_with_the_same_message(test_model, ctrl, case):
    Ts, n = 2e-5, 2000
    r = _raster(n, amp=5.0)
    if case == "over-range":  # a reading past the 50 µm full scale, in a mode without feedback
        u, r, fb = np.full((n, 2), 140.0) * np.linspace(0, 1, n)[:, None], np.zeros((n, 2)), False
        sup = lambda ref=False: Supervisor(Ts, (1e-6, 1e-6)) if not ref else RefSupervisor(Ts, (1e-6, 1e-6))  # noqa: E731
    else:
        u, fb = np.zeros((n, 2)), True
        sup = lambda ref=False: _tight_supervisor(Ts, n, ref)  # noqa: E731
    a, b = _loops(test_model, Ts, u, r, fb, ctrl, LoopSettings(), sup=sup)
    for lp in (a, b):
        lp.arm()
    oa, ob = a.run(), b.run()
    assert a._compiled is not None
    assert oa.reason == "fault" and oa.supervisor is not None and oa.supervisor["rule"] == case
    assert oa.supervisor == ob.supervisor and oa.error == ob.error and oa.ticks == ob.ticks
    same(a.rec.trimmed(), b.rec.trimmed())


def test_cancel_from_progress_stops_at_the_same_tick(test_model, ctrl):
    """A cancel requested from the progress callback (as the daemon's cancel lands between ticks):
    both stop at the tick after it, ramped; the progress marks are the same."""
    Ts, n = 2e-5, 10000
    r = _raster(n)
    a, b = _loops(test_model, Ts, np.zeros((n, 2)), r, True, ctrl, LoopSettings())
    marks = {id(a): [], id(b): []}
    for lp in (a, b):
        lp.arm()

        def progress(k, N, lp=lp):
            marks[id(lp)].append(k)
            if k >= N // 2:
                lp.cancel()

        lp.out = lp.run(progress)
    assert a.out.reason == b.out.reason == "cancelled"
    assert a.out.ticks == b.out.ticks == n // 2 + 1
    assert marks[id(a)] == marks[id(b)]
    same(a.rec.trimmed(), b.rec.trimmed())


def test_a_non_finite_command_faults_as_before(test_model, ctrl):
    Ts, n = 2e-5, 500
    u = np.zeros((n, 2))
    u[321, 1] = np.nan
    a, b = _loops(test_model, Ts, u, np.zeros((n, 2)), False, ctrl, LoopSettings())
    for lp in (a, b):
        lp.arm()
    oa, ob = a.run(), b.run()
    assert a._compiled is not None
    assert oa.error == ob.error and "non-finite command (0.0, nan) at tick 321" in oa.error
    assert oa.ticks == ob.ticks == 321
    same(a.rec.trimmed(), b.rec.trimmed())


def test_a_patched_driver_runs_the_python_tick(test_model, ctrl):
    """A driver with something replaced on it (a test spy, an instrument's wrapper) is not the
    in-process plant the compiled tick knows: the Python tick runs it, through the same law."""
    Ts, n = 2e-5, 400
    a, b = _loops(test_model, Ts, np.zeros((n, 2)), _raster(n), True, ctrl, LoopSettings())
    seen = []
    read = a.driver.read
    a.driver.read = lambda tick: (seen.append(tick), read(tick))[1]
    for lp in (a, b):
        lp.arm()
    a.run(), b.run()
    assert a._compiled is None and seen[:3] == [0, 1, 2]
    same(a.rec.trimmed(), b.rec.trimmed())


def test_noise_and_adc_as_the_reference(test_model, ctrl):
    """Sensor noise past the drawn ticks and a coarse ADC (12 bits: its rounding is exercised on
    every reading)."""
    Ts, n = 2e-5, 1500
    sensor = SensorSettings(noise_m=2e-9, adc_bits=12, adc_range_m=50e-6, seed=7)
    a, b = _loops(test_model, Ts, np.zeros((n, 2)), _raster(n), True, ctrl, LoopSettings(), sensor=sensor)
    for lp in (a, b):
        lp.arm()
    a.run(), b.run()
    assert a._compiled is not None
    same(a.rec.trimmed(), b.rec.trimmed(), quantised=True)


def test_a_tube_with_hysteresis_and_creep_equals_the_reference(test_model, ctrl):
    """The test tube behind a 12 %-wide PI operator of 16 plays and two creep relaxations (the
    shipped real tube's kind), driven over most of the range so that plays move and reverse, with
    feedback and noise (which reverses the input nearly every tick): the compiled play operators
    against PlayStack, tick for tick."""
    from plant_sim.hysteresis import Creep, Hysteresis, uniform_weights

    r, p = uniform_weights(0.12, 16, 150.0)
    h = Hysteresis(np.stack([r, r]), np.stack([p, p]))
    cr = Creep(np.array([0.01, 0.1]), np.array([[0.01, 0.02], [0.015, 0.01]]))
    real = test_model.with_nonlinearity(h, cr)
    Ts, n = 2e-5, 4000
    t = np.arange(n) * Ts
    u = 120.0 * np.stack([np.sin(2 * np.pi * 50 * t), np.cos(2 * np.pi * 30 * t)], axis=1)
    sensor = SensorSettings(noise_m=0.2e-9, adc_bits=20, adc_range_m=50e-6, seed=3)
    a, b = _loops(real, Ts, u, u * 1.3e-7, True, ctrl, LoopSettings(), sensor=sensor)
    for lp in (a, b):
        lp.arm()
    a.run(), b.run()
    assert a._compiled is not None and a.driver.chain.hyst is not None
    same(a.rec.trimmed(), b.rec.trimmed(), quantised=True)
