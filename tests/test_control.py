"""The feedback design: frequency-domain model vs the running loop, and the paper's four cases."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from drivers.sim import SimDriver
from scanctl.config.controller import ControllerSettings, Velocity, parse_controller
from scanctl.config.job import load_job
from scanctl.config.loop import LoopSettings
from scanctl.config.scanner import load_scanner
from scanctl.feedback.robust_tuning import JobObjective, scaled_model
from scanctl.feedback.stability import check_loop
from scanctl.feedback.tuning import sensitivity
from scanctl.planning.planner import plan
from scanctl.runtime.loop import ControlLoop
from scanctl.runtime.run import run_job, setup

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
JOB = load_job(CONFIGS / "jobs" / "paper-raster.yaml")
TS = 2e-5
# the 50 kHz gains the scanners shipped before gains: auto (PI + velocity damping + notch, from
# `scanctl tune --job paper-raster.yaml --method search --fresh`)
FIXED_50K = parse_controller({
    "kp": 84242.7, "ki": 2.02533e+10, "damping": "velocity",
    "velocity": {"gain": 1484.1, "cutoff_hz": 3022.37, "zeta": 0.0468044},
    "notch": {"freq_hz": 10156.3, "zeta_zero": 0.016365, "zeta_pole": 1.3049}})


def test_sensitivity_predicts_the_running_loop(nominal_model):
    """|S| from tuning.sensitivity equals the error/reference ratio the real loop produces."""
    s = FIXED_50K
    for f in (120.0, 850.0, 2500.0):
        n = int(0.25 / TS)
        t = np.arange(n) * TS
        ref = np.zeros((n, 2))
        ref[:, 0] = 1e-9 * np.sin(2 * np.pi * f * t)
        loop = ControlLoop(SimDriver(nominal_model, TS, 150.0), TS, np.zeros((n, 2)), ref, True, s,
                           LoopSettings(ramp_s=0.0))
        loop.arm()
        loop.run()
        e = ref[:, 0] - loop.rec.w[:n, 0]
        tail = slice(n // 2, n)  # after the transient (slowest closed-loop pole decays in < 0.1 s)
        c = np.exp(-2j * np.pi * f * t[tail])
        measured = abs(2 * np.mean(e[tail] * c)) / 1e-9
        predicted = abs(sensitivity(nominal_model, s, TS, np.array([f]))[0])
        assert measured == pytest.approx(predicted, rel=0.02), f


def test_design_meets_its_constraints(nominal_model, generic_design):
    """The generic design (shared with the tour's ``scanctl tune``, tests/conftest.py) keeps its
    |S| bounds on a fine grid, is stable, and damps the first mode's band."""
    d = generic_design
    f = np.geomspace(2, 24000, 3000)
    a = np.abs(sensitivity(nominal_model, d.settings, TS, f))
    f1 = nominal_model.f_hz[0]
    assert check_loop(nominal_model, d.settings, TS).stable
    # ms_max = 2 with a small tolerance for the optimiser's penalty; no gain below 1.6 f1
    assert a.max() <= 2.05
    assert a[f <= 1.6 * f1].max() <= 1.15
    # and it does something: around the first mode (±10 %, where a 1-2 % frequency error
    # puts its disturbance) the error drops by a third at least on average. Measured 0.61 (0.42
    # before the design model carried the FE's residual compliance D: that feedthrough keeps the
    # loop gain up above the modes, where the delay's phase is worst, so the generic |S| design
    # gives up band performance for its |S| bound; the job-aware designs are the better tool)
    fb = np.linspace(0.9 * f1, 1.1 * f1, 400)
    ab = np.abs(sensitivity(nominal_model, d.settings, TS, fb))
    assert np.exp(np.log(ab).mean()) <= 0.67


def test_the_former_fixed_gains_keep_the_promises_of_their_design(nominal_model):
    """The 50 kHz gains shipped before gains: auto came from `scanctl tune --job paper-raster.yaml
    --method search --fresh` (a 4-minute search, not rerun here); what their comment promised is
    checked on the design model's family (they remain the baseline of tests/test_auto_gains.py)."""
    sc = load_scanner(CONFIGS / "scanner-sil.yaml")
    s = FIXED_50K
    assert load_scanner(CONFIGS / "scanner-nominal.yaml").controller == sc.controller  # both auto
    table = plan(JOB, sc, nominal_model)
    obj = JobObjective(nominal_model, TS, "velocity", table.u_ff, table.w_ref, table.w_des,
                       table.active, uncertainty=0.02, stability_range=0.05, ms_max=2.5)
    assert obj.s_max(s) <= 2.46 + 0.005
    assert obj.stable(s)
    # the search checked five points of ±5 %; the loop is stable between them too
    for d in np.linspace(-0.05, 0.05, 21):
        for g in (-0.005, 0.005):
            assert check_loop(scaled_model(nominal_model, d, g), s, TS).stable, (d, g)
    worst = obj.ratios(s).max(axis=0)
    assert worst[0] <= 0.31 + 0.005 and worst[1] <= 0.39 + 0.005


def test_unstable_gains_are_refused_with_the_spectral_radius(nominal_model):
    G0 = nominal_model.static_gain()[0, 0]
    bad = ControllerSettings(kp=0.0, ki=200.0 / G0, damping="none")  # ki*G0 >> 2 zeta w1
    sc = load_scanner(CONFIGS / "scanner-nominal.yaml")
    s = setup(replace(JOB, control=replace(JOB.control, mode="2dof")), sc)
    s.controller = bad
    from plant_sim.schema import ConfigError

    with pytest.raises(ConfigError, match=r"spectral radius 1\.\d+"):
        run_job(s)


@pytest.fixture(scope="module")
def four_modes(model_cache):
    """The paper's four cases on the test tube with the shipped scanner: gains: auto, so the
    feedback and 2dof runs each get the controller designed for them (from the design model)."""
    out = {}
    sc = load_scanner(CONFIGS / "scanner-sil.yaml")
    for mode in ("uncompensated", "feedforward", "feedback", "2dof"):
        out[mode] = run_job(setup(replace(JOB, control=replace(JOB.control, mode=mode)), sc))
    # the paper's PI alone (no damping loop): integral gain at 70 % of its stability limit
    # ki*G0 <= ~57 rad/s (measured on this model, tests/test_runtime.py)
    G0 = 1.93e-7
    s = setup(replace(JOB, control=replace(JOB.control, mode="2dof")), sc)
    s.controller = ControllerSettings(kp=0.0, ki=40.0 / G0, damping="none")
    out["2dof_pi_only"] = run_job(s)
    print(json.dumps({k: {"rms_error_nm": {a: v * 1e9 for a, v in m["rms_error_m"].items()},
                          "u_fb_rms_v": m["u_fb_rms_v"]} for k, m in out.items()}, indent=1))
    return out


def test_test_plant_feedback_helps_and_stays_small(four_modes):
    ff, fb, tdof = four_modes["feedforward"], four_modes["feedback"], four_modes["2dof"]
    for ax in ("x", "y"):
        assert tdof["rms_error_m"][ax] < ff["rms_error_m"][ax]
        assert tdof["rms_error_m"][ax] < fb["rms_error_m"][ax]
        # paper Fig. 8: the feedforward carries the motion, the feedback only corrects
        assert tdof["u_fb_rms_v"][ax] <= 0.1 * tdof["u_ff_rms_v"][ax]
    # the y error (resonance mismatch of the fast axis) drops by a third at least
    assert tdof["rms_error_m"]["y"] <= 0.67 * ff["rms_error_m"]["y"]


def test_test_plant_2dof_halves_the_feedforward_error(four_modes):
    """The bar: with gains designed on the nominal model only (robust to ±2 % on the mode
    frequencies and ±0.5 % on the static gain), the loop at least halves the feedforward's error
    on the test tube: on y (measured 20.5 against 203 nm; the former fixed gains 21.7 nm)."""
    ff, tdof = four_modes["feedforward"], four_modes["2dof"]
    assert tdof["rms_error_m"]["y"] <= 0.5 * ff["rms_error_m"]["y"]
    assert tdof["rms_error_m"]["x"] < ff["rms_error_m"]["x"]


def test_test_plant_2dof_halves_the_coupled_x_error(four_modes):
    """And on x, whose error is mostly the y triangle leaking through the test tube's −30 dB
    coupling: the job's design puts resonators at the triangle's harmonics (measured 24.5 against
    117 nm; the former fixed 50 kHz gains, designed before the coupling, 65.5 nm = 0.56)."""
    ff, tdof = four_modes["feedforward"], four_modes["2dof"]
    assert tdof["rms_error_m"]["x"] <= 0.5 * ff["rms_error_m"]["x"]


def test_the_designed_feedback_beats_pi_only(four_modes):
    """The paper's PI alone barely helps (118.7 / 194 nm); the loop that damps the resonance and
    rejects the raster's harmonics is far better on both axes (24.5 / 20.5 nm)."""
    pi, tdof = four_modes["2dof_pi_only"], four_modes["2dof"]
    assert tdof["rms_error_m"]["y"] < 0.5 * pi["rms_error_m"]["y"]
    assert tdof["rms_error_m"]["x"] < 0.75 * pi["rms_error_m"]["x"]


def test_velocity_settings_round_trip():
    s = parse_controller({"damping": "velocity", "velocity": {"gain": 1.0, "cutoff_hz": 2000.0}})
    assert s.velocity == Velocity(1.0, 2000.0)
    f, z, cq, cqd = s.damping_filter()
    assert (f, cq) == (2000.0, 0.0) and cqd == pytest.approx((2 * np.pi * 2000.0) ** 2)
