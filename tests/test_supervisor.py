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

import json

import numpy as np
import pytest
import test_daemon
import yaml
from conftest import CONFIGS, scanner_copy
from scipy.signal import lfilter

from plant_sim.cache import build_cached
from plant_sim.fe.tube_config import parse_tube_config
from scanctl.config.job import load_job, parse_job
from scanctl.config.scanner import load_scanner
from scanctl.feedback.design import controller_for
from scanctl.feedback.envelope import Envelope, highpass, predict_envelope, running_rms
from scanctl.feedback.stability import check_loop
from scanctl.planning.planner import model_hash
from scanctl.runtime import supervisor as sv
from scanctl.runtime.run import Run, mode_tables, plan_job, run_job, setup

JOB = load_job(CONFIGS / "jobs" / "paper-raster.yaml")
daemon, client = test_daemon.daemon, test_daemon.client  # the daemon's fixtures, for the outcome it records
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
            fb = Run(s, results_dir=d).run(table)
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


# ----- each rule on its own (synthetic ticks: the rule, not a plant) ------------------------------

TS = 2e-5
N_SYN = 5000


def flat_envelope(band_v=0.1, peak_v=1.0, band_hz=1200.0, n=N_SYN):
    return Envelope(np.full((n, 2), peak_v), np.full((n, 2), band_v), (0.01, 0.01), (0.002, 0.002), band_hz,
                    0.5e-3)


def feed(sup, bx, by=None, w=None, clamped=None):
    """Tick the supervisor through the samples; the tick it fired at (its exception), or None."""
    by = np.zeros_like(bx) if by is None else by
    w = np.zeros((bx.size, 2)) if w is None else w
    clamped = np.zeros(bx.size, bool) if clamped is None else clamped
    rec = np.stack([bx, by], axis=1)
    sup.bind(rec)
    for n in range(bx.size):
        try:
            sup.tick(n, w[n, 0], w[n, 1], bx[n], by[n], bool(clamped[n]), False)
        except sv.Supervised as exc:
            return exc
    return None


def test_a_healthy_loop_within_its_envelope_never_trips():
    rng = np.random.default_rng(0)
    t = np.arange(N_SYN) * TS
    # the raster's correction (250 Hz, inside the 1 V peak) and noise at the predicted band level
    bx = 0.8 * np.sin(2 * np.pi * 250 * t) + 0.1 * rng.standard_normal(N_SYN)
    sup = sv.Supervisor(TS, (50e-6, 50e-6), flat_envelope(band_v=0.1, peak_v=1.0), 150.0)
    assert feed(sup, bx) is None


def test_a_growing_oscillation_is_stopped_and_named_with_its_frequency():
    """4.6 kHz growing at 300 /s (an unstable pole 0.6 % outside the unit circle per period of it)
    from 0.01 V: past 3 x 0.102 V RMS (the prediction with its noise, times the margin) at
    ln(0.306 sqrt 2 / 0.01) / 300 = 12.5 ms, plus the RMS window's lag (0.5 ms)."""
    t = np.arange(N_SYN) * TS
    bx = 0.01 * np.exp(300 * t) * np.sin(2 * np.pi * 4600 * t)
    exc = feed(sv.Supervisor(TS, None, flat_envelope(), 150.0), bx)
    assert exc is not None and exc.rule == "unstable" and exc.axis == "x"
    assert 11.5e-3 <= exc.tick * TS <= 14e-3, exc.tick * TS
    assert "growing oscillation at 4.6 kHz on x" in str(exc) and "predicted <= 0.10 V" in str(exc), str(exc)


def test_a_feedback_command_out_of_its_envelope_is_stopped():
    bx = np.zeros(N_SYN)
    bx[1000:] = 3.5  # 3 x (1 V + 0.01 V noise) = 3.03 V bound; slow (no band content after the step)
    exc = feed(sv.Supervisor(TS, None, flat_envelope(band_v=10.0), 150.0), bx)
    assert exc is not None and "feedback command out of its envelope on x" in str(exc)
    assert exc.tick == 1000 + round(sv.PEAK_TICKS_S / TS) - 1


def test_sustained_clamping_is_stopped():
    clamped = np.zeros(N_SYN, bool)
    clamped[2000:] = True
    big = flat_envelope(band_v=1e3, peak_v=1e3)
    exc = feed(sv.Supervisor(TS, None, big, 150.0), np.zeros(N_SYN), clamped=clamped)
    assert exc is not None and "sat at the ±150 V limit" in str(exc)
    # a running window of 1 ms past 20 %: ~0.22 ms of continuous clamping
    assert 0.15e-3 <= (exc.tick - 2000) * TS <= 0.3e-3
    clamped[:] = False
    clamped[::10] = True  # a tenth of the ticks (a peak now and then): below the fraction
    assert feed(sv.Supervisor(TS, None, big, 150.0), np.zeros(N_SYN), clamped=clamped) is None


def test_sensor_over_range_is_stopped_in_every_mode():
    w = np.zeros((N_SYN, 2))
    w[3000:, 1] = 50e-6  # y at the ADC's full scale
    exc = feed(sv.Supervisor(TS, (50e-6, 50e-6)), np.zeros(N_SYN), w=w)  # no envelope: no feedback
    assert exc is not None and exc.rule == "over-range" and exc.axis == "y" and exc.tick == 3000
    assert "lower bound" in str(exc)


# ----- through the runtime and the CLI ------------------------------------------------------------

def test_an_over_ranged_scan_exits_5_and_reports_no_rms(sil_like, tmp_path):
    """A 20 µm raster (±10 µm) on a sensor whose full scale is ±8 µm: stopped at the first reading
    at full scale, ramped to 0 V, and its RMS reported as the lower bound it is."""
    sc, job = sil_like
    from dataclasses import replace

    small = replace(sc, sensor=replace(sc.sensor, adc_range_m=8e-6))
    m = run_job(setup(raster_job(50e3, 20, 250, 4, 0.5, mode="feedforward"), small))
    assert m["outcome"] == "supervised" and m["exit_code"] == 5 and m["supervisor"]["rule"] == "over-range"
    assert m["rms_error_m"] == {"x": None, "y": None} and "rms_error_lower_bound_m" in m
    assert m["final_command_v"] == [0.0, 0.0] and m["state"] == "faulted"


def test_the_cli_exits_5_when_the_sensor_over_ranges(tmp_path, model_cache):
    import subprocess
    import sys

    raw = yaml.safe_load((CONFIGS / "scanner-sil.yaml").read_text())
    raw["scanner"].update(design_model=str(CONFIGS / "tube-nominal.yaml"),
                          plant_model=str(CONFIGS / "tube-test.yaml"))
    raw["sensor"]["adc_range_m"] = 8e-6
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(raw))
    job = raster_job(50e3, 20, 250, 4, 0.5, mode="feedforward").to_dict()
    (tmp_path / "j.yaml").write_text(yaml.safe_dump(job))
    r = subprocess.run([sys.executable, "-m", "scanctl.cli", "run", str(tmp_path / "j.yaml"), "--scanner",
                        str(tmp_path / "s.yaml"), "--backend", "sim", "--json", "-q", "--results",
                        str(tmp_path / "out")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 5, r.stderr
    m = json.loads(r.stdout)
    assert m["outcome"] == "supervised" and "sensor over-range" in m["error"]
    assert "stopped by the supervisor" in r.stderr


@pytest.fixture(scope="module")
def sil_like(test_model, nominal_model):
    return load_scanner(CONFIGS / "scanner-sil.yaml"), JOB


SHIPPED = ["scanner-sil.yaml", "scanner-nominal.yaml", "scanner-real.yaml", "scanner-oracle.yaml"]


def test_no_false_alarm_on_the_shipped_cases(test_model, nominal_model):
    """The paper raster in every mode on every shipped scanner (the real tube, with its hysteresis
    and creep, among them): the supervisor never fires. Counted: 0 of 16."""
    alarms, runs = [], 0
    for name in SHIPPED:
        sc = load_scanner(CONFIGS / name)
        for mode in ("uncompensated", "feedforward", "feedback", "2dof"):
            from dataclasses import replace

            job = replace(JOB, control=replace(JOB.control, mode=mode))
            m = run_job(setup(job, sc))
            runs += 1
            if m.get("supervisor"):
                alarms.append((name, mode, m["supervisor"]["message"]))
    print(f"\n  false alarms on the shipped cases: {len(alarms)} of {runs}")
    assert not alarms, alarms


# ----- the design on the design model's own uncertainty set -----------------------------------------

FE_RASTERS = [(50e3, 20, 250, 8, 0.5), (50e3, 20, 250, 16, 0.5)]


@pytest.fixture(scope="module")
def fe_family(plants, nominal_model, tmp_path_factory):
    """The family's plants under scanners that leave the uncertainty set to the design model (the
    FE nominal tube: ±12 % frequency, ±15 % gain): 8 and 16 lines of the paper's raster (a design
    on the wide set takes several seconds)."""
    where = tmp_path_factory.mktemp("fe-scanners")
    rows = []
    for spec in FE_RASTERS:
        for name, (sc, plant, df1) in plants.items():
            raw = yaml.safe_load(sc.path.read_text())
            for k in ("uncertainty", "gain_uncertainty"):
                raw["controller"]["auto"].pop(k)
            p = where / f"{len(rows)}.yaml"
            p.write_text(yaml.safe_dump(raw))
            fe = load_scanner(p)
            ff = run_job(setup(raster_job(*spec, mode="feedforward"), fe, design=nominal_model))
            s = setup(raster_job(*spec), fe, design=nominal_model)
            table, _ = plan_job(s)
            fb = Run(s).run(table)
            Ts = 1 / spec[0]
            lm = nominal_model.with_input_gain(fe.amp_gain)
            ctrl, _ = controller_for(fe.controller, lm, Ts, table, "2dof", model_hash(nominal_model),
                                     fe.amp_gain)
            rho = check_loop(plant.with_input_gain(fe.amp_gain), ctrl, Ts).spectral_radius
            rows.append(dict(spec=spec, plant=name, df1=df1, ff=ff, fb=fb, rho=rho))
    print("\n  FE set: raster                 plant                               f1     rho      outcome    "
          "ff x/y nm         2dof x/y nm")
    for w in rows:
        fb, ff = w["fb"], w["ff"]
        print(f"  {str(w['spec']):28s} {w['plant']:35s} {w['df1']:+.3f} {w['rho']:.5f} {fb['outcome']:10s} "
              f"{ff['rms_error_m']['x'] * 1e9:7.1f} {ff['rms_error_m']['y'] * 1e9:7.1f}  "
              f"{(fb['rms_error_m']['x'] or 0) * 1e9:7.1f} {(fb['rms_error_m']['y'] or 0) * 1e9:7.1f}  "
              f"{fb.get('feedback_axes')} {fb.get('auto_notes') or ''}")
    return rows


def test_the_design_on_the_fe_set_knows_what_it_was_designed_on(fe_family):
    for w in fe_family:
        assert w["fb"]["auto_gains"]["uncertainty"] == {"frequency": 0.12, "gain": 0.15, "source": "fe"}


def test_on_the_fe_set_the_loop_runs_where_it_is_predicted_to_help(fe_family):
    """8 lines: the design on the wide set predicts no axis better with feedback (x leaves 0.83 of
    the feedforward's error but 1.08 of the coupling's, y 1.11): the feedforward runs alone, and
    says so. 16 lines: the resonators have time to act, and the loop runs."""
    for w in fe_family:
        notes = " ".join(w["fb"].get("auto_notes") or [])
        if w["spec"][3] == 8:
            assert "x runs without feedback" in notes and "y runs without feedback" in notes
        else:
            assert w["fb"]["feedback_axes"] == {"x": True, "y": True}, (w["plant"], notes)


def test_on_the_fe_set_no_unstable_loop_exits_0_and_2dof_is_never_worse_than_feedforward(fe_family):
    for w in fe_family:
        if w["rho"] >= 1.0:
            assert w["fb"]["exit_code"] == 5, (w["spec"], w["plant"])
        if w["fb"]["outcome"] == "done":
            for ax in "xy":
                worse = w["fb"]["rms_error_m"][ax] / w["ff"]["rms_error_m"][ax]
                assert worse <= 1.1, (w["spec"], w["plant"], ax)


# ----- the design's set and the axes it runs on ----------------------------------------------------

def test_a_model_without_a_measured_set_is_an_fe_model(nominal_model):
    from dataclasses import replace

    from scanctl.config.controller import AutoSettings
    from scanctl.feedback.design import design_key
    from scanctl.feedback.uncertainty import model_uncertainty, resolve_auto

    assert model_uncertainty(nominal_model) == (0.12, 0.15, "fe")
    measured = {"frequency": 0.01, "gain": 0.02, "source": "identified"}
    ident = replace(nominal_model, meta={**nominal_model.meta, "uncertainty": measured})
    assert model_uncertainty(ident) == (0.01, 0.02, "identified")
    fe = resolve_auto(AutoSettings(), nominal_model)
    assert (fe.uncertainty, fe.gain_uncertainty, fe.stability_range) == (0.12, 0.15, 0.12)
    assert resolve_auto(AutoSettings(), ident).uncertainty == 0.01
    given = AutoSettings(uncertainty=0.02, gain_uncertainty=0.005)
    assert resolve_auto(given, nominal_model) == given  # the scanner's own set wins
    keys = {design_key("m", 5e4, 1.0, a, None) for a in (fe, resolve_auto(AutoSettings(), ident), given)}
    assert len(keys) == 3  # another set, another design


def test_an_axis_predicted_worse_with_feedback_runs_without_it(monkeypatch):
    from types import SimpleNamespace

    from plant_sim.schema import ConfigError
    from scanctl.runtime import prepare as run

    design = SimpleNamespace(predicted={"family": {"x": 1.62, "y": 0.4}, "coupling": {"x": 0.3, "y": 0.5}})
    monkeypatch.setattr(run, "model_hash", lambda m: "h")
    monkeypatch.setattr(run, "controller_for", lambda *a: ("K", design))
    s = SimpleNamespace(design=None, dac=SimpleNamespace(amp_gain=1.0))
    notes = []
    ctrl, d, fb, axes = run._auto_controller(s, None, None, 2e-5, None, "2dof", notes)
    assert fb and axes == (False, True) and "x runs without feedback" in notes[0] and "1.620" in notes[0]
    design.predicted["coupling"]["y"] = 1.08  # the loop would amplify what a coupling carries into y
    notes.clear()
    assert run._auto_controller(s, None, None, 2e-5, None, "2dof", notes)[2:] == (False, (False, False))
    assert "y runs without feedback" in notes[1] and "coupling" in notes[1]

    def no_design(*a):
        raise ConfigError("controller.gains", "auto: the design at 50000 Hz is unstable on the family")

    monkeypatch.setattr(run, "controller_for", no_design)
    notes.clear()
    _, d, fb, axes = run._auto_controller(s, None, None, 2e-5, None, "2dof", notes)
    assert not fb and d is None and "the feedforward runs alone" in notes[0]
    with pytest.raises(ConfigError):  # a feedback job has no feedforward to fall back on
        run._auto_controller(s, None, None, 2e-5, None, "feedback", notes)


def test_the_loop_closes_only_the_axes_it_is_given(nominal_model):
    from drivers.sim import SimDriver
    from scanctl.config.controller import ControllerSettings
    from scanctl.config.loop import LoopSettings
    from scanctl.runtime.loop import ControlLoop

    Ts, N = 2e-5, 2000
    ref = np.full((N, 2), 1e-6)  # a 1 µm step on both axes, no feedforward
    # an integrator alone, ki G0 = 20 rad/s (a PI alone on this tube is stable up to ~57 rad/s)
    ctrl = ControllerSettings(ki=20.0 / float(nominal_model.static_gain()[0, 0]), damping="none")
    drv = SimDriver(nominal_model, Ts, 150.0)
    loop = ControlLoop(drv, Ts, np.zeros((N, 2)), ref, True, ctrl, LoopSettings(), axes=(False, True))
    loop.arm()
    loop.run()
    ufb = loop.rec.trimmed()["u_fb"]
    assert np.all(ufb[:, 0] == 0.0) and np.abs(ufb[:, 1]).max() > 0


def test_the_daemon_records_and_publishes_the_supervisors_stop(daemon, client, tmp_path):
    """Through the daemon: the job record and its failed event carry the outcome, the field is
    ``supervisor``, and ``submit --wait`` exits 5 as ``scanctl run`` does."""
    d = daemon("--scanner", str(test_daemon.scanner_file(tmp_path, sensor={"adc_range_m": 8e-6})))
    c = client(d)
    ev = test_daemon.Events(c)
    job = raster_job(50e3, 20, 250, 4, 0.5, mode="feedforward").to_dict()
    (tmp_path / "j.yaml").write_text(yaml.safe_dump(job))
    r = test_daemon.scanctl("submit", str(tmp_path / "j.yaml"), "--wait", "--connect", d.endpoint)
    assert r.returncode == 5, (r.stdout, r.stderr)
    ok, listing = c.status()
    (rec,) = listing["jobs"]
    assert rec["state"] == "failed" and rec["field"] == "supervisor" and "sensor over-range" in rec["error"]
    assert rec["outcome"] == "supervised" and rec["exit_code"] == 5
    test_daemon.until(lambda: any(e["state"] == "failed" for e in ev.got), 10, "the failed event")
    failed = next(e for e in ev.got if e["state"] == "failed")
    assert failed["outcome"] == "supervised" and failed["field"] == "supervisor"
