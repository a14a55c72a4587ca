"""``scanctl identify``: the test tube measured through the driver, fitted, and planned on."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import scanner_copy
from ports import closed_port

from plant_sim.modal import load_model
from plant_sim.schema import ConfigError
from scanctl.config.job import load_job
from scanctl.config.scanner import load_scanner
from scanctl.runtime.run import run_job, setup, sim_driver

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
PY = sys.executable


def coupling_db(G):
    return 20 * np.log10(abs(G[1, 0]) / abs(G[0, 0]))


@pytest.fixture(scope="module")
def identified(tmp_path_factory, model_cache):
    out = tmp_path_factory.mktemp("ident") / "tube.npz"
    r = subprocess.run([PY, "-m", "scanctl.cli", "identify", "--backend", "sim", "-o", str(out), "--json"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout), out


def test_the_identified_model_is_the_plant(identified, test_model):
    """The required bounds: first pair within 0.05 % of the plant's frequencies, damping within
    20 %, static gains (residual compliance included) within 0.2 %, the split and the -30 dB
    coupling resolved. Measured: 1e-6, 0.4 %, 0.01 %, 0.02 dB."""
    s, path = identified
    m = load_model(path)
    assert Path(s["frf_path"]).is_file() and s["plant_time_s"] <= 10.0
    np.testing.assert_allclose(m.f_hz[:2], test_model.f_hz[:2], rtol=5e-4)
    split = m.f_hz[1] - m.f_hz[0]
    assert split == pytest.approx(test_model.f_hz[1] - test_model.f_hz[0], rel=0.05)  # 0.94 Hz
    np.testing.assert_allclose(m.zeta[:6], test_model.zeta[:6], rtol=0.2)
    g, gp = m.static_gain(), test_model.static_gain()
    np.testing.assert_allclose(np.diag(g), np.diag(gp), rtol=2e-3)
    assert coupling_db(g) == pytest.approx(coupling_db(gp), abs=0.5)
    assert s["coupling_db"]["x_to_y"] == pytest.approx(coupling_db(g))
    assert 0 < s["fit_error"] < 0.05


def test_the_identified_coupling_has_the_plants_sign(identified, test_model):
    """The x-y coupling compared signed, not in dB (a dB figure is blind to its sign, and a
    coupling-aware feedforward with the wrong sign doubles the coupling instead of removing it):
    each cross term of the static gain, relative to its axis's own, within 6 % (0.5 dB) of the
    plant's, the same sign included."""
    g, gp = load_model(identified[1]).static_gain(), test_model.static_gain()
    for i, j in ((1, 0), (0, 1)):
        ratio, plant_ratio = g[i, j] / g[j, j], gp[i, j] / gp[j, j]
        assert abs(plant_ratio) > 1e-3  # the test tube does couple (-30 dB)
        assert ratio == pytest.approx(plant_ratio, rel=0.06), (i, j, ratio, plant_ratio)


def scanner_on(model_path: Path, where: Path):
    """scanner-sil with ``model_path`` as its design model (the plant stays the test tube)."""
    return scanner_copy("scanner-sil.yaml", where, design_model=model_path,
                        plant_model=CONFIGS / "tube-test.yaml")


def raster_errors(sc, mode: str, coupling: bool = True) -> dict[str, float]:
    job = load_job(CONFIGS / "jobs" / "paper-raster.yaml")
    j = replace(job, planner=replace(job.planner, modes=4, coupling=coupling),
                control=replace(job.control, mode=mode))
    return run_job(setup(j, sc))["rms_error_m"]


# The run's own sensor noise (0.2 nm RMS, seeded) is the floor of every figure below: the oracle
# scanner (the plant itself as design model) gives 0.20 / 0.21 nm feedforward.
FLOOR_M = 0.2e-9


@pytest.fixture(scope="module")
def identified_ff(identified):
    _, path = identified
    return raster_errors(scanner_on(path, path.with_name("scanner.yaml")), "feedforward")


def test_the_identified_model_plans_the_raster(identified, identified_ff):
    """The required bound: planned on the identified model with the coupling-aware feedforward, the
    test tube tracks the paper raster to <= 2 nm on both axes, feedforward alone and 2dof (from
    117 / 203 nm on the FE design model, and 98 / 188 nm with the SISO plan on the same model).
    Measured: 0.20-0.21 nm feedforward, 0.23-0.24 nm 2dof over five sensor seeds, at the floor."""
    _, path = identified
    sc = scanner_on(path, path.with_name("scanner.yaml"))
    siso = raster_errors(sc, "feedforward", coupling=False)
    two = raster_errors(sc, "2dof")
    print(f"identified design model: feedforward SISO {siso}, coupling-aware {identified_ff}, 2dof {two}")
    for ax in ("x", "y"):
        assert FLOOR_M * 0.8 <= identified_ff[ax] <= 2e-9 and two[ax] <= 2e-9
        assert siso[ax] >= 5 * identified_ff[ax]


def test_the_identified_model_plans_other_rates_and_rasters(identified, tmp_path):
    """The model is continuous-time: identified at 50 kHz it plans a 20 kHz raster of 8 lines at
    100 Hz on 10 x 15 um as well (measured 0.21 / 0.22 nm feedforward, at the floor)."""
    _, path = identified
    sc = scanner_on(path, tmp_path / "scanner.yaml")
    job = load_job(CONFIGS / "jobs" / "paper-raster.yaml")
    job = replace(job, scan=replace(job.scan, lines=8, fast_axis_hz=100.0, range=(10e-6, 15e-6),
                                    transition_s=1e-3),
                  control=replace(job.control, mode="feedforward", rate_hz=20e3),
                  planner=replace(job.planner, modes=4, coupling=True))
    e = run_job(setup(job, sc))["rms_error_m"]
    assert e["x"] <= 2e-9 and e["y"] <= 2e-9, e


def test_the_identification_is_repeatable(identified_ff, tmp_path, model_cache):
    """Another noise seed, another model: its feedforward result within 20 % of the first (the
    required bound; measured within 5 %, both at the floor)."""
    from scanctl.identify.experiment import identify

    sc = load_scanner(CONFIGS / "scanner-sil.yaml")
    sc = replace(sc, sensor=replace(sc.sensor, seed=sc.sensor.seed + 10))
    other = identify(sc, sc.design_model(), sim_driver).fit.model
    path = other.save(tmp_path / "other.npz")
    again = raster_errors(scanner_on(path, tmp_path / "scanner.yaml"), "feedforward")
    for ax in ("x", "y"):
        assert again[ax] == pytest.approx(identified_ff[ax], rel=0.2)


def test_a_design_model_off_by_percent_still_finds_the_tube(test_model, model_cache):
    """A real tube's modes sit a few per cent from its FE model's and its damping is a guess: the
    fit starts each cluster at the measured resonance. With every design frequency 5 % high and
    the damping halved, the identified tube is the plant (measured: as from the FE start)."""
    from plant_sim.modal import ModalModel
    from scanctl.identify.experiment import identify

    sc = load_scanner(CONFIGS / "scanner-sil.yaml")
    d = sc.design_model()
    off = ModalModel(d.omega_rad_s * 1.05, d.b, d.c, d.zeta * 0.5, d.axis, d.static_gain_fe, dict(d.meta),
                     d.d_static)
    m = identify(sc, off, sim_driver).fit.model
    np.testing.assert_allclose(m.f_hz[:4], test_model.f_hz[:4], rtol=5e-4)
    np.testing.assert_allclose(m.zeta[:4], test_model.zeta[:4], rtol=0.2)
    np.testing.assert_allclose(np.diag(m.static_gain()), np.diag(test_model.static_gain()), rtol=2e-3)


def test_the_zenoh_plant_identifies_the_same_model(model_cache):
    """Lockstep is deterministic: the same (short) experiment through the Zenoh SIL plant gives
    the in-process model bit for bit."""
    from scanctl.identify.experiment import identify
    from scanctl.runtime.backends import driver_factory

    sc = load_scanner(CONFIGS / "scanner-sil.yaml")
    short = {"period": 4096, "settle_periods": 3, "periods": 3}  # settled: 6 first-mode time constants
    a = identify(sc, sc.design_model(), sim_driver, **short)
    b = identify(sc, sc.design_model(), driver_factory("zenoh"), **short)
    np.testing.assert_array_equal(a.frf.H, b.frf.H)
    np.testing.assert_array_equal(a.fit.model.omega_rad_s, b.fit.model.omega_rad_s)
    np.testing.assert_array_equal(a.fit.model.static_gain(), b.fit.model.static_gain())


def test_bad_input_writes_nothing(tmp_path, model_cache):
    base = [PY, "-m", "scanctl.cli", "identify"]
    cases = [  # (arguments, exit code, what stderr must say); the processes run at once
        (["--backend", "sim", "-o", str(tmp_path / "m.txt")], 2, "error: -o: "),
        # a plant that does not answer: a service error (exit 3), nothing is written
        (["--backend", "zenoh", "--plant-endpoint", f"tcp/127.0.0.1:{closed_port()}", "-o",
          str(tmp_path / "m.npz")], 3, "error: backend: "),
    ]
    # an excitation beyond the amplifier's range and slew is refused before any voltage
    for flag, value in (("--rate-hz", "-5"), ("--periods", "0"), ("--settle-periods", "-1"),
                        ("--amplitude", "100")):
        cases.append((["--backend", "sim", "-o", str(tmp_path / "m.npz"), flag, value], 2,
                      f"error: {flag}: "))
    procs = [subprocess.Popen(base + args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for args, _, _ in cases]
    try:
        for (args, code, says), p in zip(cases, procs, strict=True):
            _, err = p.communicate(timeout=120)
            assert p.returncode == code and says in err and "Traceback" not in err, (args, p.returncode, err)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert not list(tmp_path.glob("m*"))


def test_an_experiment_too_late_for_its_rate_is_refused_and_writes_nothing(tmp_path, model_cache):
    """In real time at 10 MHz (a 0.1 µs period no tick keeps) the open-loop experiment runs to its
    end (late ticks are counted, not faulted: nothing closes on the readings), and identify
    refuses the model because nearly every tick was late (the excitation played is not the one
    planned), at once, without fitting it (a fit of that took 30-50 s here): exit 2, the reason in
    the JSON, no model file."""
    r = subprocess.run([PY, "-m", "scanctl.cli", "identify", "--backend", "sim", "--clock", "realtime",
                        "--rate-hz", "1e7", "--periods", "1", "--settle-periods", "0", "-o",
                        str(tmp_path / "m.npz"), "--json"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2, (r.returncode, r.stderr[-500:])
    out = json.loads(r.stdout)
    assert out["field"] == "identify" and "ticks" in out["error"] and "were late" in out["error"], out
    assert not out["verdict"]["ok"]
    assert "not fitted, refused" in r.stderr
    assert "Traceback" not in r.stderr and not list(tmp_path.glob("m*"))


def test_an_experiment_stopped_mid_run_exits_1_and_writes_nothing(tmp_path, model_cache):
    """Ctrl-C (SIGINT) once the experiment runs, in real time at 50 kHz (7.9 s of it): the loop
    stops between two ticks and ramps to 0 V, so exit 1 (stopped), not 2 (bad input, which means
    nothing was ever written to the tube), the reason in the JSON, no model file."""
    p = subprocess.Popen([PY, "-m", "scanctl.cli", "identify", "--backend", "sim", "--clock", "realtime",
                          "-o", str(tmp_path / "m.npz"), "--json"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        for line in p.stderr:  # the experiment's plan is said just before it plays
            if line.startswith("identify: ") and "periods per axis" in line:
                break
        time.sleep(2.0)  # into the experiment (it plays for 7.9 s), after its arming on most machines
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 1, (p.returncode, err[-500:])
    res = json.loads(out)  # stopped in the loop (field backend: ramped), or before it started (none)
    assert res["reason"] == "interrupted" and res["field"] in ("backend", None), res
    assert "Traceback" not in err and not list(tmp_path.glob("m*"))


def test_an_frf_that_is_noise_is_refused(model_cache, tmp_path):
    """A sensor 10⁴ times noisier than the shipped one: the FRF is noise. Either no resonance
    stands above it (a ConfigError on the sensor noise) or the gate refuses the fit, with raising
    the excitation as the remedy (the coherence gate it replaced refused good noisy data too)."""
    from scanctl.identify.experiment import identify

    sc = load_scanner(CONFIGS / "scanner-sil.yaml")
    sc = replace(sc, sensor=replace(sc.sensor, noise_m=2e-6))
    try:
        ident = identify(sc, sc.design_model(), sim_driver, period=4096, periods=2)
    except ConfigError as exc:
        assert exc.field == "sensor.noise_m" and "above the measured noise" in exc.reason
    else:
        assert not ident.verdict.ok and "--amplitude" in ident.verdict.remedy


def test_the_rerun_view_holds_every_entry_measured_and_fitted(identified, tmp_path):
    from rerun.chunk import RrdReader

    from scanctl.identify.fit import ModalFit
    from scanctl.identify.frf import Frf
    from scanctl.identify.view import ENTRIES, save_view

    s, path = identified
    with np.load(s["frf_path"]) as z:
        frf = Frf(z["f_hz"], z["H_re"] + 1j * z["H_im"], z["coherence"], 2e-5, 32768)
    out = save_view(tmp_path / "v.rrd", frf, ModalFit(load_model(path), s["fit_error"], frf.f_hz.size))
    paths = {c.entity_path for c in RrdReader(out).stream()}
    for name in ENTRIES:
        assert f"/frf/measured/{name}" in paths and f"/frf/fitted/{name}" in paths


def test_modes_above_nyquist_are_found_where_they_alias(model_cache):
    """A mode above Nyquist shows in the sampled response at its alias; the fit looks for it
    there, and identify warns when the aliases of modes that matter fall inside the band."""
    from scanctl.identify.experiment import aliased_modes
    from scanctl.identify.fit import alias

    for f, fs in ((14298.6, 20e3), (25384.3, 20e3), (25384.3, 50e3), (800.0, 50e3)):
        fa, k, s = alias(f, fs)
        assert 0 <= fa <= fs / 2 and k * fs + s * fa == pytest.approx(f)
    d = load_scanner(CONFIGS / "scanner-sil.yaml").design_model()
    assert aliased_modes(d, 50e3).size == 0  # the 25.4 kHz pair aliases to the band's top: fitted
    assert np.all(np.round(aliased_modes(d, 20e3) / 1e3) == [14, 14, 25, 25])
