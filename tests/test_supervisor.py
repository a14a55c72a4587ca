"""The loop's supervisor: a loop that diverges is stopped within milliseconds, ramped to 0 V, and
no wrecked scan exits 0.

The family: six tubes the FE nominal design model does not describe (longer and shorter tubes,
a heavier sample, more x-y coupling; first mode from -15 % to +10 % of the design model's),
each the plant of a scanner whose design model is the FE nominal tube (what a new user has),
across five short rasters at 20, 50 and 100 kHz. The plants are built at a coarser mesh than the
shipped tubes (16 x 12: a few seconds each, their first mode within 0.2 % of the fine mesh's):
they stand for tubes nobody measured, so what matters is how far they are from the design model,
which each test states.
"""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from conftest import CONFIGS, scanner_copy
from scipy.signal import lfilter

from plant_sim.cache import build_cached
from plant_sim.fe.tube_config import parse_tube_config
from scanctl.config.job import load_job, parse_job
from scanctl.feedback.design import controller_for
from scanctl.feedback.envelope import Envelope, highpass, predict_envelope, running_rms
from scanctl.feedback.stability import check_loop
from scanctl.planning.planner import model_hash
from scanctl.runtime.run import execute, mode_tables, plan_job, run_job, setup

JOB = load_job(CONFIGS / "jobs" / "paper-raster.yaml")
# tube-test.yaml (the SIL plant: eccentric, rotated electrodes, -30 dB coupling) with one change each
PLANTS = {
    "tube 9 % longer": {"tube": {"length": 0.0545}},
    "tube 5.4 % longer": {"tube": {"length": 0.0527}},
    "sample 1.1 g (2x)": {"holder": {"sample_mass": 0.0011}},
    "electrodes 5 deg (-21 dB coupling)": {"tube": {"electrode_rotation_deg": 5.0}},
    "tube 3 % shorter": {"tube": {"length": 0.0485}},
    "tube 7 % shorter": {"tube": {"length": 0.0466}},
}
# (rate Hz, range µm, fast axis Hz, lines, transition ms): short rasters over the rates
RASTERS = [(50e3, 20, 250, 8, 0.5), (20e3, 10, 250, 8, 0.5), (100e3, 10, 500, 8, 0.3),
           (50e3, 5, 700, 8, 0.2), (20e3, 20, 100, 4, 1.0)]
STOP_WITHIN_S = 20e-3


def raster_job(rate, rng_um, f_fast, lines, tr_ms, mode="2dof"):
    d = JOB.to_dict()
    d["scan"].update(range=[rng_um * 1e-6, rng_um * 1e-6], fast_axis_hz=f_fast, lines=lines,
                     transition_s=tr_ms * 1e-3, range_mode="path" if f_fast >= 700 else "image")
    d["control"] = {"mode": mode, "rate_hz": rate}
    return parse_job(d)


@pytest.fixture(scope="module")
def plants(model_cache, nominal_model, tmp_path_factory):
    """name -> (scanner, plant model, f1 relative to the design model's)."""
    where = tmp_path_factory.mktemp("plants")
    f0 = float(nominal_model.f_hz.min())
    out = {}
    for name, change in PLANTS.items():
        raw = yaml.safe_load((CONFIGS / "tube-test.yaml").read_text())
        for sec, d in change.items():
            raw[sec].update(d)
        raw["mesh"] = {"n_theta": 16, "n_z": 12, "n_r": 1}
        model, path, _ = build_cached(parse_tube_config(raw, source=name))
        sc = scanner_copy("scanner-sil.yaml", where / f"{len(out)}.yaml", plant_model=path,
                          design_model=CONFIGS / "tube-nominal.yaml")
        out[name] = (sc, model, float(model.f_hz.min()) / f0 - 1)
    return out


def onset_tick(rec: dict, env: Envelope, Ts: float, stop: int) -> int:
    """Where the growth starts in the recording: the first tick of the run of ticks before the
    stop whose band RMS of u_fb (as the supervisor computes it, offline) is beyond the design's
    prediction itself (no margin)."""
    b, a = highpass(env.band_hz, Ts)
    band = running_rms(lfilter(b, a, rec["u_fb"][: stop + 1], axis=0), Ts, env.window_s)
    pred = env.band_t[: stop + 1] + np.array(env.noise_band_rms_v)
    beyond = np.any(band > pred, axis=1)
    if not beyond[stop]:
        return stop
    below = np.flatnonzero(~beyond)
    return int(below[-1] + 1) if below.size else 0


@pytest.fixture(scope="module")
def family(plants, nominal_model, tmp_path_factory):
    rows = []
    for spec in RASTERS:
        for name, (sc, plant, df1) in plants.items():
            s_ff = setup(raster_job(*spec, mode="feedforward"), sc, design=nominal_model)
            ff = run_job(s_ff)
            s = setup(raster_job(*spec), sc, design=nominal_model)
            table, _ = plan_job(s)
            d = tmp_path_factory.mktemp("run")
            fb = execute(s, table, results_dir=d)
            Ts = 1 / spec[0]
            loop_model = nominal_model.with_input_gain(sc.amp_gain)
            ctrl, _ = controller_for(sc.controller, loop_model, Ts, table, "2dof", model_hash(nominal_model),
                                     sc.amp_gain)
            rho = check_loop(plant.with_input_gain(sc.amp_gain), ctrl, Ts).spectral_radius  # the truth
            rec = dict(np.load(d / "run.npz"))
            u, r, _ = mode_tables(table, "2dof")
            env = predict_envelope(loop_model, ctrl, Ts, u, r, sc.controller.auto.uncertainty,
                                   sc.controller.auto.gain_uncertainty, 0.2e-9)
            rows.append(dict(spec=spec, plant=name, df1=df1, ff=ff, fb=fb, rho=rho, rec=rec, env=env, Ts=Ts))
    print("\n  raster                       plant                               f1     rho      outcome  "
          " stop-onset  ff x/y nm        2dof x/y nm")
    for w in rows:
        fb, ff = w["fb"], w["ff"]
        lag = ""
        if fb.get("supervisor"):
            t = fb["supervisor"]["tick"]
            lag = f"{(t - onset_tick(w['rec'], w['env'], w['Ts'], t)) * w['Ts'] * 1e3:5.2f} ms"
        print(f"  {str(w['spec']):28s} {w['plant']:35s} {w['df1']:+.3f} {w['rho']:.5f} {fb['outcome']:10s} "
              f"{lag:9s} {ff['rms_error_m']['x'] * 1e9:7.1f} {ff['rms_error_m']['y'] * 1e9:7.1f}  "
              f"{(fb['rms_error_m']['x'] or 0) * 1e9:7.1f} {(fb['rms_error_m']['y'] or 0) * 1e9:7.1f}"
              + (f"  {fb['supervisor']['message']}" if fb.get("supervisor") else ""))
    return rows


def test_the_family_spans_minus_15_to_plus_10_percent_of_the_first_mode(plants):
    df1 = [p[2] for p in plants.values()]
    assert min(df1) <= -0.14 and max(df1) >= 0.10, df1


def test_no_run_exits_0_with_an_unstable_loop(family):
    """The truth is the closed loop on the plant (its spectral radius, which no run sees): every
    run whose loop is unstable there ends non-zero, stopped by the supervisor."""
    unstable = [w for w in family if w["rho"] >= 1.0]
    for w in unstable:
        assert w["fb"]["exit_code"] == 5 and w["fb"]["outcome"] == "supervised", (w["spec"], w["plant"])
    assert unstable, "the family has no unstable loop: it tests nothing"


def test_every_divergence_is_stopped_within_20_ms_and_ramped_to_0_v(family):
    stopped = [w for w in family if w["fb"].get("supervisor")]
    assert stopped
    for w in stopped:
        fb, Ts = w["fb"], w["Ts"]
        t = fb["supervisor"]["tick"]
        assert (t - onset_tick(w["rec"], w["env"], Ts, t)) * Ts <= STOP_WITHIN_S, (w["spec"], w["plant"])
        assert fb["state"] == "faulted" and fb["ramp_ticks"] == round(2e-3 / Ts)
        assert fb["final_command_v"] == [0.0, 0.0]
        a = np.abs(w["rec"]["u"][fb["ticks"] - 1:])  # the last command, then the ramp: down to 0 V
        assert np.all(np.diff(a, axis=0) <= 1e-9) and np.all(a[-1] == 0.0)


def test_2dof_is_never_worse_than_feedforward_by_10_percent_where_it_runs(family):
    ran = [w for w in family if w["fb"]["outcome"] == "done"]
    assert ran
    for w in ran:
        for ax in "xy":
            assert w["fb"]["rms_error_m"][ax] <= 1.1 * w["ff"]["rms_error_m"][ax], (w["spec"], w["plant"], ax)
