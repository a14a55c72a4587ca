"""``gains: auto``: the controller each job runs, designed for it from the design model alone.

The plant in every run here is the test tube (``scanner-sil.yaml``, in process): 1.6 % softer
than the design model and coupling x and y at −30 dB, neither of which any design sees.
"""

import json
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import scanctl.feedback.auto.gains as gains_module
from plant_sim.schema import ConfigError
from scanctl.config.controller import AutoSettings, ControllerSettings, Term, parse_controller
from scanctl.config.job import load_job, parse_job
from scanctl.config.scanner import load_scanner
from scanctl.feedback.design import (
    AutoDesign,
    controller_for,
    design_controller,
    design_key,
    features_of,
    scaled_model,
)
from scanctl.feedback.laws import controller_ss
from scanctl.feedback.stability import check_loop
from scanctl.planning.planner import model_hash, plan
from scanctl.runtime.run import Run, plan_job, run_job, setup

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SIL = load_scanner(CONFIGS / "scanner-sil.yaml")
JOB = load_job(CONFIGS / "jobs" / "paper-raster.yaml")
# the 50 kHz gains scanner-sil.yaml shipped before gains: auto (`tune --job paper-raster.yaml
# --method search --fresh`, a 4-minute search designed before the test tube coupled)
FIXED_50K = parse_controller({
    "kp": 84242.7, "ki": 2.02533e+10, "damping": "velocity",
    "velocity": {"gain": 1484.1, "cutoff_hz": 3022.37, "zeta": 0.0468044},
    "notch": {"freq_hz": 10156.3, "zeta_zero": 0.016365, "zeta_pole": 1.3049}})

# The family of rasters (rate Hz, range µm, fast axis Hz, lines, transition ms), chosen to span
# range 5–40 µm, fast axis 100–1000 Hz, 8–128 lines and transitions 0.2–1 ms at 20, 50 and
# 100 kHz, five jobs a rate, each transition at most 40 % of its line (a raster images most of
# every line). Ranges are the image (range_mode image) but for fast axes of 700 Hz and up, whose
# turnarounds would need more than the ±150 V amplifier (those use the paper's range_mode path).
FAMILY = [
    (20e3, 20, 250, 16, 0.5), (20e3, 5, 100, 8, 1.0), (20e3, 30, 500, 32, 0.3),
    (20e3, 10, 1000, 64, 0.2), (20e3, 30, 150, 128, 0.8),
    (50e3, 20, 250, 16, 0.5), (50e3, 40, 100, 32, 1.0), (50e3, 5, 700, 8, 0.2),
    (50e3, 10, 1000, 128, 0.2), (50e3, 25, 400, 64, 0.5),
    (100e3, 20, 250, 16, 0.5), (100e3, 10, 100, 128, 0.4), (100e3, 40, 300, 32, 0.25),
    (100e3, 5, 500, 8, 0.4), (100e3, 30, 200, 64, 1.0),
]


def family_job(rate, rng_um, f_fast, lines, tr_ms, mode):
    d = JOB.to_dict()
    d["scan"].update(range=[rng_um * 1e-6, rng_um * 1e-6], fast_axis_hz=f_fast, lines=lines,
                     transition_s=tr_ms * 1e-3, range_mode="path" if f_fast >= 700 else "image")
    d["control"] = {"mode": mode, "rate_hz": rate}
    return parse_job(d)


def with_mode(job, mode, rate=None):
    return replace(job, control=replace(job.control, mode=mode, rate_hz=rate or job.control.rate_hz))


@pytest.fixture(scope="module")
def family(model_cache):
    """Each raster of the family run feedforward and 2dof, from one plan (the table does not
    depend on the mode; each mode plays its part of it) and one loaded design model."""
    design = SIL.design_model()
    rows = []
    for spec in FAMILY:
        s_fb = setup(family_job(*spec, "2dof"), SIL, design=design)
        table, plan_s = plan_job(s_fb)
        ff = Run(setup(family_job(*spec, "feedforward"), SIL, design=design)).run(table, plan_s)
        t0 = time.perf_counter()
        fb = Run(s_fb).run(table, plan_s)
        rows.append((spec, ff, fb, time.perf_counter() - t0))
    print("\n  rate   range  fast  lines trans |  feedforward x / y  |   2dof x / y (nm)   | "
          "ratio x / y  | design")
    for (rate, rng, f, lines, tr), ff, fb, _ in rows:
        a, b = ff["rms_error_m"], fb["rms_error_m"]
        print(f"  {rate / 1e3:3.0f} kHz {rng:3d} µm {f:4d} Hz {lines:4d} {tr:4.2f} ms | {a['x'] * 1e9:7.1f} "
              f"{a['y'] * 1e9:7.1f}     | {b['x'] * 1e9:7.1f} {b['y'] * 1e9:7.1f}     | "
              f"{b['x'] / a['x']:5.3f} {b['y'] / a['y']:5.3f} | {fb['auto_gains']['design_s']:.2f} s")
    return rows


def test_2dof_is_never_worse_than_feedforward_and_halves_it_on_most_rasters(family):
    """The bar: never worse than the feedforward on either axis, and at most half of it
    on both axes for 80 % of the jobs. What limits x is the coupling: x's error is mostly the y
    triangle (its harmonics f_fast, 3 f_fast, ...) leaking in at −30 dB, which a SISO loop can only
    reject where it has gain. The resonators at the fast axis's harmonics give it that gain in the
    steady state, but they need a few lines to converge, and above ~2 kHz (3 f_fast at 700 Hz) no
    loop with 1.5 samples of delay and |S| <= 2.5 has any: the short, fast jobs (8 lines at
    500–700 Hz) are where the bar is tight. Measured: 14 of 15 (the 8-line 700 Hz job leaves
    0.64 of x)."""
    halved = 0
    for spec, ff, fb, _ in family:
        assert fb["reason"] == "done" and not fb["saturated"], spec
        for ax in ("x", "y"):
            assert fb["rms_error_m"][ax] <= ff["rms_error_m"][ax], (spec, ax)
        halved += all(fb["rms_error_m"][ax] <= 0.5 * ff["rms_error_m"][ax] for ax in ("x", "y"))
    assert halved >= 0.8 * len(family), f"{halved} of {len(family)} jobs at 0.5x or better"


def test_every_design_keeps_its_promises(family):
    """Each job's design: |S| <= ms_max on the frequency family (fine grid), all closed-loop poles
    of the stability family inside the unit circle. (The cold budget, 2 s, is measured by
    ``bench/tune.py``, not here: a test asserts no wall-clock time.)"""
    for spec, _, fb, _ in family:
        ag = fb["auto_gains"]
        assert not ag["cached"] and ag["s_max"] <= SIL.controller.auto.ms_max, spec
        assert ag["spectral_radius"] < 1.0 and fb["loop_check"]["spectral_radius"] < 1.0, spec


def test_the_paper_raster_beats_the_shipped_50khz_gains(model_cache):
    """On the same (coupled) test tube: the 50 kHz gains that shipped gave 65.5 / 21.7 nm (x / y);
    the auto design for the job gives less on both (measured 24.5 / 20.5 nm against 117 / 203 nm
    feedforward)."""
    auto = run_job(setup(JOB, SIL))
    fixed = run_job(setup(JOB, replace(SIL, controller=FIXED_50K)))
    print({"auto": auto["rms_error_m"], "fixed": fixed["rms_error_m"]})
    for ax in ("x", "y"):
        assert auto["rms_error_m"][ax] <= fixed["rms_error_m"][ax], ax
    assert auto["provenance"]["controller"]["gains"] == "auto"
    assert auto["provenance"]["controller_designed"]["terms"]  # what ran, next to what was asked


@pytest.mark.parametrize("rate", [10e3, 200e3])
def test_10_and_200_khz_jobs_run(rate, model_cache):
    """The paper raster at the ends of the range. Measured on the test tube (x / y against the
    feedforward): 10 kHz 1.00 / 0.78 (the delay, 150 µs, leaves the loop little gain at the
    triangle's harmonics: the design predicts x no better with feedback, so x runs on its
    feedforward and the run says why), 200 kHz 0.20 / 0.10. Where an axis's loop runs it beats
    the feedforward; where the design left it open it is within 10 % of it (the other axis's loop
    still acts on it through the coupling)."""
    job = with_mode(JOB, "2dof", rate)
    fb = run_job(setup(job, SIL))
    ff = run_job(setup(with_mode(job, "feedforward"), SIL))
    print(rate, {ax: fb["rms_error_m"][ax] / ff["rms_error_m"][ax] for ax in "xy"}, fb.get("feedback_axes"))
    assert fb["reason"] == "done" and fb["loop_check"]["spectral_radius"] < 1
    closed = fb.get("feedback_axes", {"x": True, "y": True})
    assert any(closed.values())
    for ax in ("x", "y"):
        if closed[ax]:
            assert fb["rms_error_m"][ax] < ff["rms_error_m"][ax]
        else:
            assert fb["rms_error_m"][ax] <= 1.1 * ff["rms_error_m"][ax]
            assert any(n.startswith(f"{ax} runs without feedback") for n in fb.get("auto_notes", []))


def test_modes_without_feedback_design_nothing_at_20khz(model_cache):
    """The shipped scanner (gains: auto) runs feedforward and uncompensated jobs without any
    controller: nothing is designed, nothing checked."""
    for mode in ("feedforward", "uncompensated"):
        m = run_job(setup(with_mode(JOB, mode, 20e3), SIL))
        assert m["reason"] == "done" and "auto_gains" not in m and "loop_check" not in m


def _no_design(*a, **k):
    raise AssertionError("designed again: the cache did not answer")


@pytest.fixture(scope="module")
def rate_designs(model_cache):
    design = SIL.design_model()
    loop_model = design.with_input_gain(SIL.amp_gain)
    out = {}
    for rate in (10e3, 20e3, 50e3, 100e3, 200e3):
        table = plan(with_mode(JOB, "2dof", rate), SIL, design)
        t0 = time.perf_counter()  # cold: no cache at all, the rate's base included
        d, _ = design_controller(loop_model, 1 / rate, table, "2dof", SIL.controller.auto)
        cold = time.perf_counter() - t0
        args = (SIL.controller, loop_model, 1 / rate, table, "2dof", model_hash(design), SIL.amp_gain)
        controller_for(*args)  # designed and stored (or stored already, by a run of the same job)
        t0 = time.perf_counter()
        with pytest.MonkeyPatch.context() as mp:  # the cache answers: nothing is designed again
            mp.setattr(gains_module, "auto_gains", _no_design)
            s2, d2 = controller_for(*args)
        out[rate] = (d.settings, d, cold, s2, d2, time.perf_counter() - t0, loop_model)
    return out


def family_of(auto: AutoSettings, n: int = 9) -> list[tuple[float, float]]:
    """The models a design with ``auto`` claims to be stable on, as (frequency, gain) errors:
    every mode frequency moved over ±stability_range (``n`` steps, and ±uncertainty, where |S| is
    bounded too), the static gain at both ends of ±gain_uncertainty and at 0."""
    d = np.union1d(np.linspace(-auto.stability_range, auto.stability_range, n),
                   [-auto.uncertainty, auto.uncertainty])
    return [(float(dd), g) for dd in d for g in (-auto.gain_uncertainty, 0.0, auto.gain_uncertainty)]


def unstable_on(loop_model, s, Ts, family) -> list[tuple[float, float, float]]:
    out = []
    for dd, g in family:
        chk = check_loop(scaled_model(loop_model, dd, g), s, Ts)
        if not chk.stable:
            out.append((dd, g, chk.spectral_radius))
    return out


@pytest.mark.parametrize("rate", [10e3, 20e3, 50e3, 100e3, 200e3])
def test_a_design_per_rate_is_stable_on_its_family_and_cached(rate_designs, rate):
    """The loop check (both axes, ZOH, delay) on every model of the family the design's settings
    name (the scanner's ``controller.auto``: 9 frequency steps over ±stability_range and
    ±uncertainty, the gain at both ends and the middle of its range: 33 models, of which the
    design checked 10); the cache
    gives back the same design in milliseconds."""
    s, d, cold, s2, d2, warm, loop_model = rate_designs[rate]
    Ts = 1 / rate
    assert not unstable_on(loop_model, s, Ts, family_of(SIL.controller.auto)), rate
    assert d2.cached and s2 == s  # and the same design as a cold one: the method is deterministic
    assert d.s_max <= SIL.controller.auto.ms_max and d.spectral_radius < 1
    print(f"{rate / 1e3:.0f} kHz: cold {cold:.2f} s, cached {1e3 * warm:.1f} ms, |S| max {d.s_max:.2f}, "
          f"predicted {d.predicted}")


def test_a_design_unstable_on_part_of_its_family_is_refused(model_cache, monkeypatch):
    """Whatever the design's iterations end with, what it returns is stable on every model of
    its family, or it is refused naming ``controller.gains`` before any voltage. Its last stage is
    spoiled here: every gain scaled up just past where the family's extreme corners (mode
    frequencies ±stability_range, static gain ±gain_uncertainty) go unstable, while the design
    model itself (all a run checks) stays stable. (No job was found where the method itself ends
    there: measured, the worst spectral radius over the family is 0.9993 at 100 kHz with 12 %
    frequency and 15 % gain uncertainty.)"""
    auto = SIL.controller.auto
    design = SIL.design_model()
    loop_model = design.with_input_gain(SIL.amp_gain)
    rate = 50e3
    Ts = 1 / rate
    table = plan(with_mode(replace(JOB, scan=replace(JOB.scan, lines=8)), "2dof", rate), SIL, design)
    corners = [(d, g) for d in (-auto.stability_range, auto.stability_range)
               for g in (-auto.gain_uncertainty, auto.gain_uncertainty)]
    last_stage = gains_module.prune
    spoiled = {}

    def spoil(P, theta, *a, **k):
        theta = last_stage(P, theta, *a, **k)
        lo, hi = 1.0, 2.0  # gain scale: stable on the corners at lo, unstable at hi
        while not unstable_on(loop_model, P.basis.settings(theta * hi), Ts, corners):
            lo, hi = hi, 2 * hi
        for _ in range(12):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if not unstable_on(loop_model, P.basis.settings(theta * mid), Ts, corners) \
                else (lo, mid)
        spoiled["settings"] = P.basis.settings(theta * hi)
        return theta * hi

    monkeypatch.setattr(gains_module, "prune", spoil)
    with pytest.raises(ConfigError) as err:
        design_controller(loop_model, Ts, table, "2dof", auto)
    assert err.value.field == "controller.gains" and "family" in err.value.reason
    s = spoiled["settings"]
    assert check_loop(loop_model, s, Ts).stable  # the run's own check would have let it through
    assert unstable_on(loop_model, s, Ts, corners)


def test_the_cache_key_names_what_a_design_depends_on(model_cache):
    table = plan(JOB, SIL, SIL.design_model())
    f = features_of(table, "2dof")
    assert f.fast_axis_hz == 250 and f.lines == 16 and f.transition_s == 0.5e-3
    auto = AutoSettings()
    k = design_key("m", 5e4, 1.0, auto, f)
    assert k != design_key("m2", 5e4, 1.0, auto, f) != design_key("m", 1e5, 1.0, auto, f)
    assert k != design_key("m", 5e4, 2.0, auto, f) != design_key("m", 5e4, 1.0, replace(auto, ms_max=2.0), f)
    assert k != design_key("m", 5e4, 1.0, auto, replace(f, lines=32)) != design_key("m", 5e4, 1.0, auto, None)
    assert k == design_key("m", 5e4, 1.0, auto, features_of(table, "2dof"))


def test_a_design_round_trips_through_its_json(rate_designs):
    _, d, *_ = rate_designs[50e3]
    back = AutoDesign.from_json(json.loads(json.dumps(d.to_json())))
    assert back.settings == d.settings and back.predicted == d.predicted


def test_a_term_above_nyquist_is_refused_by_its_field():
    """(That the running controller is its state space, terms and all, is checked sample for
    sample in tests/test_robust_tuning.py::test_state_space_is_the_running_controller.)"""
    s = ControllerSettings(kp=1e3, ki=1e8, damping="velocity", terms=(Term(freq_hz=30e3, gain=1.0),))
    with pytest.raises(ConfigError) as err:
        controller_ss(s, 2e-5)
    assert err.value.field == "controller.terms[0].freq_hz"


@pytest.mark.parametrize("raw, field", [
    ({"gains": "auto", "kp": 1.0}, "controller.kp"),
    ({"gains": "auto", "notch": {"freq_hz": 9e3}}, "controller.notch"),
    ({"auto": {"ms_max": 2.0}}, "controller.auto"),
    ({"gains": "automatic"}, "controller.gains"),
    ({"gains": "auto", "auto": {"ms_max": 0.5}}, "controller.auto.ms_max"),
    ({"gains": "auto", "auto": {"uncertainty": 0.06}}, "controller.auto.stability_range"),
    ({"terms": [{"freq_hz": 100.0}]}, "controller.terms[0].gain"),
    ({"terms": {"freq_hz": 100.0}}, "controller.terms"),
])
def test_controller_sections_name_the_bad_field(raw, field):
    with pytest.raises(ConfigError) as err:
        parse_controller(raw)
    assert err.value.field == field


def test_the_shipped_scanners_design_their_gains():
    assert parse_controller("auto") == parse_controller({"gains": "auto"})
    # they state their uncertainty set (without it, an FE design model's: scanctl/feedback/uncertainty.py)
    stated = {"gains": "auto", "auto": {"uncertainty": 0.02, "gain_uncertainty": 0.005}}
    for name in ("scanner-sil.yaml", "scanner-nominal.yaml"):
        assert load_scanner(CONFIGS / name).controller == parse_controller(stated)
    # fixed gains stay as they were
    assert not FIXED_50K.is_auto and FIXED_50K.velocity.gain == 1484.1


def test_fixed_gains_for_another_rate_are_refused_by_field(model_cache):
    """Fixed 50 kHz gains at 20 kHz: the 10.2 kHz notch cannot exist there; the run stops before
    any voltage, naming the field."""
    with pytest.raises(ConfigError) as err:
        run_job(setup(with_mode(JOB, "2dof", 20e3), replace(SIL, controller=FIXED_50K)))
    assert err.value.field == "controller.notch.freq_hz"


def test_tune_shows_the_jobs_design(tmp_path, model_cache):
    """`scanctl tune --job --json`: the design, its |S| and its worst-case error fractions."""
    r = subprocess.run([sys.executable, "-m", "scanctl.cli", "tune", "--job",
                        str(CONFIGS / "jobs" / "paper-raster.yaml"), "--json"],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    d = json.loads(r.stdout)
    assert d["method"] == "auto" and d["rate_hz"] == 50000 and d["controller"]["terms"]
    assert d["s_max"] <= 2.5 and set(d["predicted_error_fraction"]) == {"family", "coupling"}
    assert {"kp_g0", "ki_g0_rad_s", "predicted_ratio", "spectral_radius", "harmonics_hz"} <= set(d)


def test_the_supervisor_never_fires_on_the_family(family):
    """Every run of the family, feedforward and 2dof (30), ends done with the supervisor silent:
    its bounds hold a healthy loop on a tube 1.6 % off its design model, coupling at -30 dB."""
    alarms = [(spec, m["supervisor"]["message"]) for spec, ff, fb, _ in family for m in (ff, fb)
              if m.get("supervisor")]
    print(f"\n  false alarms over the auto-gain family: {len(alarms)} of {2 * len(family)}")
    assert not alarms, alarms
