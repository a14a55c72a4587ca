"""The notch, the controller as a state-space system, and the job-aware robust design."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drivers.sim import SimDriver
from plant_sim.schema import ConfigError
from scanctl.config.controller import PPF, ControllerSettings, Notch, Term, Velocity
from scanctl.config.job import load_job
from scanctl.config.loop import LoopSettings
from scanctl.config.scanner import load_scanner
from scanctl.feedback.laws import AxisController, controller_ss, notch_discrete
from scanctl.feedback.robust_tuning import JobObjective, LinearPlant, closed_loop_run, scaled_model
from scanctl.feedback.stability import closed_loop_matrix
from scanctl.feedback.tuning import controller_response
from scanctl.metrics import active_rms
from scanctl.planning.planner import plan
from scanctl.runtime.loop import ControlLoop
from scanctl.runtime.run import run_job, setup

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
JOB = load_job(CONFIGS / "jobs" / "paper-raster.yaml")
TS = 2e-5
SHIPPED = load_scanner(CONFIGS / "scanner-sil.yaml")  # gains: auto
# the 50 kHz gains the scanners shipped before gains: auto: what `tune --job --method search` made
FIXED_50K = ControllerSettings(kp=84242.7, ki=2.02533e+10, damping="velocity",
                               velocity=Velocity(1484.1, 3022.37, 0.0468044),
                               notch=Notch(10156.3, 0.016365, 1.3049))


def shipped_controller() -> ControllerSettings:
    return FIXED_50K


def test_notch_stops_its_centre_and_passes_dc():
    n = Notch(freq_hz=11000.0, zeta_zero=0.05, zeta_pole=1.4)
    b0, b1, b2, a1, a2 = notch_discrete(n, TS)
    H = lambda f: np.polyval([b0, b1, b2][::-1], np.exp(-2j * np.pi * f * TS)) / np.polyval(  # noqa: E731
        [1.0, a1, a2][::-1], np.exp(-2j * np.pi * f * TS))
    assert abs(H(0.0)) == pytest.approx(1.0, abs=1e-12)
    # prewarped bilinear map: at the centre exactly the analog depth zeta_zero / zeta_pole
    assert abs(H(11000.0)) == pytest.approx(0.05 / 1.4, rel=1e-9)
    assert abs(H(500.0)) > 0.99  # the first mode's band is left alone
    assert notch_discrete(Notch(), TS) == (1.0, 0.0, 0.0, 0.0, 0.0)
    with pytest.raises(ConfigError, match="controller.notch.freq_hz"):
        notch_discrete(Notch(freq_hz=30000.0), TS)


@pytest.mark.parametrize("s", [
    shipped_controller(),
    ControllerSettings(kp=1e3, ki=1e8, damping="ppf", ppf=PPF(1e5, 900.0, 0.3),
                       notch=Notch(9000.0, 0.0, 0.8)),
    ControllerSettings(kp=1e3, ki=1e8, damping="velocity", velocity=Velocity(500.0, 3000.0, 0.5)),
    # with parallel second-order terms (resonator and damped), as the auto designs have them
    ControllerSettings(kp=1e3, ki=1e8, damping="velocity", terms=(
        Term(freq_hz=250.0, gain=1e9, phase_deg=-60.0),
        Term(freq_hz=900.0, gain=3e10, zeta=0.3, phase_deg=120.0))),
])
def test_state_space_is_the_running_controller(s):
    """controller_ss (what the loop check and the designs analyse) computes what
    AxisController (what the loop runs) computes, sample for sample."""
    A, B, C, D = controller_ss(s, TS)
    c = AxisController(s, TS)
    e = np.random.default_rng(3).normal(size=400) * 1e-8
    x = np.zeros(A.shape[0])
    want, got = [], []
    for v in e:
        got.append(c.update(v, 0.0))
        want.append(C @ x + D * v)
        x = A @ x + B * v
    # update() returns last tick's output: the one-sample delay
    np.testing.assert_allclose(got[1:], want[:-1], rtol=1e-9, atol=1e-18)
    # and the frequency response is that of the same system: DC of the filter parts
    K0 = controller_response(ControllerSettings(kp=s.kp, damping=s.damping, ppf=s.ppf, velocity=s.velocity,
                                                notch=s.notch), TS, np.array([1e-3]))[0]
    dc = s.kp - (s.ppf.gain if s.damping == "ppf" else 0.0)
    assert K0.real == pytest.approx(dc, rel=1e-6)


def test_scaled_model_moves_frequencies_not_the_static_gain(nominal_model):
    m = scaled_model(nominal_model, -0.02)
    np.testing.assert_allclose(m.f_hz, 0.98 * nominal_model.f_hz, rtol=1e-12)
    np.testing.assert_allclose(m.static_gain(), nominal_model.static_gain(), rtol=1e-12, atol=1e-25)


def test_the_design_simulation_is_the_control_loop(nominal_model):
    """closed_loop_run (the design's fast simulation) equals ControlLoop + SimDriver on a plant
    2 % softer than designed, noise and quantisation off."""
    s = shipped_controller()
    table = plan(JOB, SHIPPED, nominal_model)
    plant = scaled_model(nominal_model, -0.02)
    loop = ControlLoop(SimDriver(plant, TS, 150.0), TS, table.u_ff, table.w_ref, True, s,
                       LoopSettings(ramp_s=0.0))
    loop.arm()
    loop.run()
    w = loop.rec.w[: table.t.size]
    fast = closed_loop_run(LinearPlant.of(plant, TS), s, TS, table.u_ff, table.w_ref)
    assert np.max(np.abs(fast - w)) <= 1e-6 * np.max(np.abs(w))
    r = active_rms(fast, table.w_des, table.active)
    assert np.allclose(r, active_rms(w, table.w_des, table.active), rtol=1e-6)


def test_the_objective_refuses_what_its_constraints_exclude(nominal_model):
    table = plan(JOB, SHIPPED, nominal_model)

    def objective(ms_max):
        return JobObjective(nominal_model, TS, "velocity", table.u_ff, table.w_ref, table.w_des,
                            table.active, uncertainty=0.02, stability_range=0.05, ms_max=ms_max)
    shipped = shipped_controller()
    obj = objective(2.5)
    assert obj.s_max(shipped) > 2.0  # so a 2.0 bound must refuse it
    # an aggressive design an unconstrained search found (|S| 3.6), its velocity gain 10 % up: stable
    # on the design model, unstable with every mode 3 % stiffer (spectral radius 0.99907 against
    # 1.00107; the found design itself turned stable there once the residual compliance D was in
    # the design model); refused on stability alone when |S| is not bounded
    p = np.array([0.01637, 46.48, 1.1744, 3.5073, 0.02232, 0.32878 * 25e3 / 848.1, 0.023549, 0.92925])
    loose = objective(50.0)
    s = loose.settings(p)
    rho = lambda m: np.abs(np.linalg.eigvals(closed_loop_matrix(m, s, TS))).max()  # noqa: E731
    assert rho(nominal_model) < 1.0 < rho(scaled_model(nominal_model, 0.03))
    assert loose(p) == 10.0  # 2 x INFEASIBLE: unstable within the range
    assert objective(2.0)(p) > 5.0
    # the shipped design passes both and is scored by its ratios
    q = obj.ratios(shipped)
    x0 = [shipped.kp * obj.G0, shipped.ki * obj.G0]
    assert q.max() < 0.5 and x0[0] > 0 and x0[1] > 0


def test_the_auto_gains_halve_the_error_on_plants_they_never_saw(nominal_model):
    """Beyond the paper's test tube: a tube 1.5 % stiffer than designed (a lighter sample), the
    other side of the uncertainty the design assumed; the shipped scanner designs the job's gains."""
    stiff = scaled_model(nominal_model, 0.015)
    s = setup(JOB, SHIPPED)
    table = plan(JOB, SHIPPED, nominal_model)
    w_ff = closed_loop_run(LinearPlant.of(stiff, TS), ControllerSettings(damping="none"), TS,
                           table.u_ff, table.w_ref)
    ff = active_rms(w_ff, table.w_des, table.active)
    m = run_job(s, lambda st, Ts: SimDriver(stiff, Ts, SHIPPED.limit_v, st.sensor, st.dac))
    for k, ax in enumerate("xy"):
        assert m["rms_error_m"][ax] <= 0.5 * ff[k]


@pytest.mark.parametrize("flag, value", [("--uncertainty", "0"), ("--ms-max", "0.5"),
                                         ("--stability-range", "0.01")])
def test_tune_job_flags_are_checked(flag, value):
    r = subprocess.run([sys.executable, "-m", "scanctl.cli", "tune", "--job",
                        str(CONFIGS / "jobs" / "paper-raster.yaml"), flag, value],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert flag in r.stderr


def test_a_search_from_the_present_gains_keeps_them_or_does_better(nominal_model):
    """design_for_job with a tiny budget, started from the shipped gains: the best of its first
    generation is at least those gains, and whatever it returns meets the constraints."""
    from scanctl.feedback.robust_tuning import design_for_job

    table = plan(JOB, SHIPPED, nominal_model)
    shipped = shipped_controller()
    args = (nominal_model, TS, table.u_ff, table.w_ref, table.w_des, table.active)
    obj = JobObjective(*args[:2], "velocity", *args[2:], uncertainty=0.02, stability_range=0.05,
                       ms_max=2.5)
    gens = []
    d = design_for_job(*args, maxiter=2, popsize=3, start=shipped,
                       progress=lambda g, best: gens.append(best))
    assert gens and d.generations == len(gens)
    assert d.cost <= obj(obj_params(obj, shipped)) + 1e-12
    assert d.s_max <= 2.5 and obj.stable(d.settings)
    assert d.ratios.shape == (4, 2) and d.ratios.max() < 0.5


def obj_params(obj, s):
    from scanctl.feedback.tuning import params_from

    return params_from(s, obj.G0, obj.f1)


@pytest.mark.parametrize("notch, field, reason", [
    ({"freq_hz": 9000.0, "zeta_zero": 0.5, "zeta_pole": 0.4}, "controller.notch.zeta_pole", "exceed"),
    ({"freq_hz": -1.0}, "controller.notch.freq_hz", ""),
    ({"freq_hz": 9000.0, "width": 1.0}, "controller.notch.width", "unknown key"),
    ({"freq_hz": "high"}, "controller.notch.freq_hz", ""),
])
def test_bad_notch_settings_name_their_field(notch, field, reason):
    from scanctl.config.controller import parse_controller

    with pytest.raises(ConfigError) as err:
        parse_controller({"damping": "velocity", "notch": notch})
    assert err.value.field == field and reason in str(err.value)


def test_a_notch_above_the_jobs_nyquist_is_refused_before_any_voltage(nominal_model):
    """Fixed gains for 50 kHz run at 20 kHz: the 10.2 kHz notch cannot exist there."""
    from dataclasses import replace as dc_replace

    job = dc_replace(JOB, control=dc_replace(JOB.control, rate_hz=20000.0))
    loops = []
    with pytest.raises(ConfigError, match="controller.notch.freq_hz|Nyquist"):
        run_job(setup(job, dc_replace(SHIPPED, controller=FIXED_50K)), on_loop=loops.append)
    assert not loops
