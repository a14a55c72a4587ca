"""Hysteresis and creep: the PI operator and its inverse, the plant on ``tube-real``, the
identification through the driver, the feedforward through the inverse, the Zenoh plant."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import scanner_copy

from drivers.sim import SimDriver
from plant_sim.chain import SensorSettings
from plant_sim.hysteresis import (
    Creep,
    Hysteresis,
    PlayStack,
    creep_inverse,
    creep_output,
    inverse_weights,
    major_loop_width,
    pi_output,
    uniform_weights,
)
from plant_sim.modal import load_model
from plant_sim.schema import ConfigError
from scanctl.planning.hysteresis_inverse import inverse

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
PY = sys.executable
WIDTH, RANGE_V = 0.12, 150.0  # tube-real.yaml's hysteresis
CREEP_F, CREEP_TAU = 0.03, (0.1, 1.0, 10.0)  # and its creep


def tube_real_raw() -> dict:
    return yaml.safe_load((CONFIGS / "tube-real.yaml").read_text())


@pytest.fixture(scope="module")
def real_model(test_model):
    """tube-real: the test tube's FE model (built once, shared) behind the nonlinearity."""
    from plant_sim.cache import build_cached
    from plant_sim.fe.tube_config import load_tube_config

    model, path, _ = build_cached(load_tube_config(CONFIGS / "tube-real.yaml"))
    assert model.meta["fe_config_hash"] == test_model.meta["config_hash"]  # no second FE build
    assert load_model(path).hysteresis is not None  # the cache file carries it (the plant process loads it)
    return model


def triangle(rate_hz: float, f_hz: float, amplitude: float, periods: float) -> np.ndarray:
    """A triangle from 0 rising, ``periods`` periods."""
    ph = np.arange(round(periods * rate_hz / f_hz)) / rate_hz * f_hz
    return amplitude * (1 - 4 * np.abs(ph - np.floor(ph + 0.75) + 0.25))


def play_open_loop(model, u: np.ndarray, Ts: float, noise_m: float = 0.2e-9) -> np.ndarray:
    """x-axis commands ``u`` through the driver (y at 0): ``w_x[n + 1]``, the answer to ``u[n]``."""
    d = SimDriver(model, Ts, RANGE_V, SensorSettings(noise_m=noise_m, adc_bits=20, seed=3))
    d.prepare(u.size)
    d.open()
    w = np.empty(u.size + 1)
    for n, x in enumerate(u.tolist()):
        w[n] = d.read(n)[0]
        d._write(n, x, 0.0)
    w[-1] = d.read(u.size)[0]
    return w[1:]


def loop_width(u: np.ndarray, w: np.ndarray) -> float:
    """Opening of the last full loop of ``w`` over ``u`` at u = 0, over its peak-to-peak."""
    n = u.size
    u, w = u[n // 2 - n // 8:], w[n // 2 - n // 8:]  # the last period, from a bottom corner on
    du = np.diff(u, append=u[-1])
    up, dn = du > 0, du < 0
    o = np.argsort(u[dn])
    return float((np.interp(0.0, u[dn][o], w[dn][o]) - np.interp(0.0, u[up], w[up])) / np.ptp(w))


# -- the operator ----------------------------------------------------------------------------

def test_the_per_tick_operator_is_the_pi_operator_and_its_inverse_undoes_it():
    """The O(1) update equals the direct max/min form; the closed-form inverse (Kuhnen 2003)
    composes to the identity; the width rule gives its width and unit mean gain; the operator is
    odd (why one per axis channel is one per electrode in twin drive)."""
    r, p = uniform_weights(WIDTH, 12, RANGE_V)
    assert major_loop_width(r, p, RANGE_V) == pytest.approx(WIDTH, rel=1e-12)
    assert np.sum(p * (RANGE_V - r)) == pytest.approx(RANGE_V, rel=1e-12)  # ±150 V -> ±150 V
    rng = np.random.default_rng(0)
    t = np.arange(20000) / 20000
    u = 140 * np.sin(2 * np.pi * 3 * t) * np.exp(-t)  # minor loops inside minor loops
    u = u + rng.standard_normal(u.size) * 2.0  # noise: a reversal nearly every sample
    y = pi_output(u, r, p)
    assert np.abs(PlayStack(r, p).run(u) - y).max() <= 1e-9
    ri, pi_ = inverse_weights(r, p)
    assert pi_[0] == 1 / p[0] and np.all(pi_[1:] < 0) and np.all(np.diff(ri) > 0)
    assert np.abs(PlayStack(ri, pi_).run(y) - u).max() <= 1e-9
    assert np.abs(pi_output(-u, r, p) + y).max() <= 1e-12
    assert np.abs(y - u).max() > 5.0  # and it is not the identity
    # the creep inverse is exact too
    c = Creep(np.array(CREEP_TAU), np.full((2, 3), CREEP_F / 3))
    assert np.abs(creep_output(creep_inverse(u, c, 1e-4), c, 1e-4) - u).max() <= 1e-9


# -- the plant -------------------------------------------------------------------------------

def test_a_slow_full_range_triangle_shows_the_configured_loop_width(real_model):
    """2 Hz at ±150 V open loop through the driver: the required bound, 10 % of the width. The
    creep adds a little (its lag opens the loop by ≈ 0.4 % of the range at 2 Hz): measured
    12.4 %; a linear tube shows < 0.1 %."""
    rate = 5000.0
    u = triangle(rate, 2.0, RANGE_V, 2.0)
    w = play_open_loop(real_model, u, 1 / rate)
    width = loop_width(u, w)
    print(f"loop width {100 * width:.2f} % of {np.ptp(w) * 1e6:.1f} µm")
    assert width == pytest.approx(WIDTH, rel=0.10)
    lin = play_open_loop(real_model.with_nonlinearity(None, None), u, 1 / rate)
    assert abs(loop_width(u, lin)) < 0.001


def test_a_step_holds_the_configured_creep_law(real_model):
    """A 50 V step held 20 s: after the instantaneous answer (the static gain of the modes times
    H[50 V]) it creeps as ``1 + Σ f_j (1 − e^{−t/τ_j})`` to 10 % of the creep at every time from
    0.1 s to 20 s: amplitude and time constants (the fastest constant 2× off moves the creep at
    0.1 s by 30 %). The step is a 20 ms raised cosine at 10 kHz (t from its middle), so the
    ζ = 0.005 modes hardly ring (< 1 nm at 0.1 s, against 70 nm of creep)."""
    rate, T, U = 10000.0, 20.0, 50.0
    n, m = int(T * rate), 200
    k = np.arange(1, m + 1)
    u = np.concatenate([U * 0.5 * (1 - np.cos(np.pi * k / m)), np.full(n - m, U)])
    w = play_open_loop(real_model, u, 1 / rate, noise_m=0.0)
    t = (np.arange(n) + 0.5 - m / 2) / rate  # w[n + 1] answers u[n], held from t_n on
    h = real_model.hysteresis
    w0 = real_model.static_gain()[0, 0] * pi_output(np.array([U]), h.thresholds_v[0], h.weights[0])[0]
    c = Creep(np.array(CREEP_TAU), np.full((2, 3), CREEP_F / 3))
    law = c.step_response(t) - 1
    sel = t >= 0.1
    measured = w[sel] / w0 - 1
    dev = np.abs(measured / law[sel] - 1)
    print(f"creep: worst deviation from the law {100 * dev.max():.3f} % of the creep")
    assert np.all(dev <= 0.1)
    # a wrong law fails the same check: the fastest constant twice as long
    wrong = Creep(np.array([0.2, 1.0, 10.0]), np.full((2, 3), CREEP_F / 3)).step_response(t) - 1
    assert not np.all(np.abs(measured / wrong[sel] - 1) <= 0.1)


# -- identification and the inverse ----------------------------------------------------------

@pytest.fixture(scope="module")
def identified(tmp_path_factory, real_model, nominal_model):
    """``scanctl identify --hysteresis`` on scanner-real through the in-process driver."""
    out = tmp_path_factory.mktemp("hyst") / "real.npz"
    r = subprocess.run([PY, "-m", "scanctl.cli", "identify", "--hysteresis", "--backend", "sim", "--scanner",
                        str(CONFIGS / "scanner-real.yaml"), "--hold-s", "5", "--periods", "1", "-o", str(out),
                        "--json"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout), out


def test_identify_writes_the_operators_into_the_model_file(identified, nominal_model):
    """The file is the design model (the nominal tube's modes) carrying what was measured; the
    identified loop at ±142.5 V is the configured operator's there (11.6 %) to 5 %."""
    s, path = identified
    m = load_model(path)
    np.testing.assert_array_equal(m.omega_rad_s, nominal_model.omega_rad_s)
    np.testing.assert_array_equal(m.hysteresis.weights, s["hysteresis"]["weights"])
    np.testing.assert_array_equal(m.creep.fraction, s["creep"]["fraction"])
    r, p = uniform_weights(WIDTH, 12, RANGE_V)
    want = major_loop_width(r, p, s["amplitude_v"])
    for ax in ("x", "y"):
        assert s["hysteresis"]["width"][ax] == pytest.approx(want, rel=0.05)
        assert 0.5 * CREEP_F < s["creep"]["total"][ax] < 1.5 * CREEP_F
        assert s["fit_error"][ax] < 0.005


def test_the_identified_inverse_closes_the_loop_to_one_percent(identified, real_model):
    """The required bound: a 2 Hz triangle (±135 V of linear command) through the identified
    inverse shows a loop ≤ 1 % of the range (measured 0.1 %), against ≈ 11 % without."""
    _, path = identified
    design = load_model(path)
    rate = 5000.0
    u_lin = triangle(rate, 2.0, 135.0, 2.0)
    u = inverse(np.column_stack([u_lin, np.zeros_like(u_lin)]), design, rate)[:, 0]
    w = play_open_loop(real_model, u, 1 / rate)
    width = abs(loop_width(u_lin, w))
    print(f"with the inverse: loop width {100 * width:.3f} %")
    assert width <= 0.01
    assert loop_width(u_lin, play_open_loop(real_model, u_lin, 1 / rate)) > 0.09


def test_the_run_plays_the_feedforward_through_the_inverse(identified, tmp_path):
    """The paper raster cut to 2 lines on scanner-real, feedforward: on the nominal design model
    the tube's hysteresis leaves 1.64 / 0.88 µm RMS (x / y); with the identified operators in the
    design model the run inverts them and 0.23 / 0.31 µm are left (the linear design error and
    the short job's approach; on the 16-line raster 0.90 / 0.88 -> 0.12 / 0.20 µm)."""
    from scanctl.config.job import load_job
    from scanctl.runtime.run import run_job, setup

    _, path = identified
    job = yaml.safe_load((CONFIGS / "jobs" / "paper-raster.yaml").read_text())
    job["scan"]["lines"] = 2
    job["control"]["mode"] = "feedforward"
    (tmp_path / "job.yaml").write_text(yaml.safe_dump(job))
    out = {}
    for name, design in (("nominal", CONFIGS / "tube-nominal.yaml"), ("identified", path)):
        sc = scanner_copy("scanner-real.yaml", tmp_path / f"{name}.yaml", design_model=design,
                          plant_model=CONFIGS / "tube-real.yaml")
        out[name] = run_job(setup(load_job(tmp_path / "job.yaml"), sc))
    print({k: v["rms_error_m"] for k, v in out.items()})
    assert not out["nominal"]["hysteresis_inverse"] and out["identified"]["hysteresis_inverse"]
    for ax in ("x", "y"):
        assert out["identified"]["rms_error_m"][ax] * 2 < out["nominal"]["rms_error_m"][ax]


def test_2dof_and_learning_on_the_real_tube(identified, tmp_path):
    """The target for learning on scanner-real: the paper raster, 2dof + ILC over 10
    frames (configs/jobs/paper-raster-ilc.yaml) with the identified operators inverted under the
    learned table, <= 2 nm RMS by frame 10 on both axes. Frame 1 is plain 2dof with the inverse
    (34 / 24 nm measured: the FE nominal tube's linear error); measured at frame 10 0.4 / 0.7 nm."""
    from scanctl.config.job import load_job
    from scanctl.runtime.run import run_job, setup

    _, path = identified
    sc = scanner_copy("scanner-real.yaml", tmp_path / "sc.yaml", design_model=path,
                      plant_model=CONFIGS / "tube-real.yaml")
    m = run_job(setup(load_job(CONFIGS / "jobs" / "paper-raster-ilc.yaml"), sc))
    rows = m["frames"]
    print([(r["rms_x_m"], r["rms_y_m"]) for r in rows], m["learning"].get("stop_reason"))
    assert m["hysteresis_inverse"] and len(rows) == 10
    assert min(rows[0]["rms_x_m"], rows[0]["rms_y_m"]) > 10e-9  # what learning starts from
    assert rows[-1]["rms_x_m"] <= 2e-9 and rows[-1]["rms_y_m"] <= 2e-9


def test_bad_identify_input_errors_cleanly_and_writes_nothing(tmp_path):
    for flag, value in (("--operators", "1"), ("--triangle-hz", "50"), ("--hold-s", "0"),
                        ("--periods", "0")):
        r = subprocess.run([PY, "-m", "scanctl.cli", "identify", "--hysteresis", "--backend", "sim",
                            "-o", str(tmp_path / "m.npz"), flag, value], capture_output=True, text=True,
                           timeout=120)
        assert r.returncode == 2 and f"error: {flag}: " in r.stderr and "Traceback" not in r.stderr
    assert not list(tmp_path.glob("m*"))


# -- config and model files ------------------------------------------------------------------

@pytest.mark.parametrize("section, value, field", [
    ("hysteresis", {"width": 0.6, "range_v": 150}, "hysteresis.width"),
    ("hysteresis", {"width": 0.0, "range_v": 150}, "hysteresis.width"),
    ("hysteresis", {"width": 0.1, "operators": 1, "range_v": 150}, "hysteresis.operators"),
    ("hysteresis", {"width": 0.1}, "hysteresis.range_v"),
    ("hysteresis", {"width": 0.1, "range_v": -5}, "hysteresis.range_v"),
    ("hysteresis", {"width": 0.1, "weights": [1.0], "range_v": 150}, "hysteresis"),
    ("hysteresis", {"range_v": 150}, "hysteresis"),
    ("hysteresis", {"weights": [0.0, 0.1], "range_v": 150}, "hysteresis.weights[0]"),
    ("hysteresis", {"weights": [0.8, -0.1], "range_v": 150}, "hysteresis.weights[1]"),
    ("hysteresis", {"weights": "0.8", "range_v": 150}, "hysteresis.weights"),
    ("hysteresis", {"width": 0.1, "range_v": 150, "shape": 2}, "hysteresis.shape"),
    ("hysteresis", [0.1], "hysteresis"),
    ("creep", {"fraction": -0.1, "tau_s": [1.0]}, "creep.fraction"),
    ("creep", {"fraction": 0.9, "tau_s": [1.0]}, "creep.fraction"),
    ("creep", {"fraction": 0.03, "tau_s": [1.0, 0.1]}, "creep.tau_s"),
    ("creep", {"fraction": 0.03, "tau_s": [0.0]}, "creep.tau_s[0]"),
    ("creep", {"fraction": [0.01, 0.02], "tau_s": [1.0]}, "creep.fraction"),
    ("creep", {"fraction": 0.03}, "creep.tau_s"),
    ("creep", {"fraction": 0.03, "tau_s": "fast"}, "creep.tau_s"),
])
def test_bad_nonlinear_tube_keys_name_the_field(section, value, field):
    from plant_sim.fe.tube_config import parse_tube_config

    raw = tube_real_raw()
    raw[section] = value
    with pytest.raises(ConfigError) as exc:
        parse_tube_config(raw)
    assert exc.value.field == field, exc.value


def test_explicit_weights_and_the_linear_tube_hash():
    from plant_sim.fe.tube_config import parse_tube_config

    raw = tube_real_raw()
    cfg = parse_tube_config(raw)
    h, c = cfg.nonlinearity()
    raw["hysteresis"] = {"weights": h.weights[0].tolist(), "range_v": RANGE_V}
    h2, _ = parse_tube_config(raw).nonlinearity()
    np.testing.assert_allclose(h2.thresholds_v, h.thresholds_v)
    assert c.fraction.sum() == pytest.approx(2 * CREEP_F)
    test = yaml.safe_load((CONFIGS / "tube-test.yaml").read_text())
    assert cfg.fe_part().content_hash("v") == parse_tube_config(test).content_hash("v")  # same FE model
    assert cfg.content_hash("v") != cfg.fe_part().content_hash("v")


def test_model_files_carry_the_nonlinearity_and_old_ones_load_linear(real_model, tmp_path):
    from plant_sim.files import read_npz, save_npz

    path = real_model.save(tmp_path / "real.npz")
    m = load_model(path)
    np.testing.assert_array_equal(m.hysteresis.weights, real_model.hysteresis.weights)
    np.testing.assert_array_equal(m.creep.tau_s, real_model.creep.tau_s)
    arrays = read_npz(path, "model")
    old = {k: v for k, v in arrays.items() if not k.startswith(("hysteresis_", "creep_"))}
    save_npz(tmp_path / "old.npz", old)
    assert load_model(tmp_path / "old.npz").linear
    half = {k: v for k, v in arrays.items() if k != "creep_fraction"}
    save_npz(tmp_path / "half.npz", half)
    with pytest.raises(ConfigError) as exc:
        load_model(tmp_path / "half.npz")
    assert exc.value.field.endswith(":creep.fraction") and "missing" in exc.value.reason
    bad = dict(arrays, hysteresis_weights=-arrays["hysteresis_weights"])
    save_npz(tmp_path / "bad.npz", bad)
    with pytest.raises(ConfigError) as exc:
        load_model(tmp_path / "bad.npz")
    assert exc.value.field.endswith(":hysteresis.weights")
    with pytest.raises(ConfigError):
        Hysteresis(np.array([[0.0, 2.0, 1.0]] * 2), np.array([[1.0, 0.1, 0.1]] * 2))


# -- the Zenoh plant -------------------------------------------------------------------------

def test_zenoh_equals_sim_with_hysteresis_and_creep(tmp_path, real_model):
    """The SIL plant process runs the same chain: with tube-real (hysteresis + creep), noise,
    quantisation and the feedback on, the trajectories equal the in-process ones to the last bit."""
    import os

    from test_sil import (
        assert_same,
        run_cli,
        scanctl_run,
        sim_reference,
        trajectories,
        write_job,
        write_scanner,
    )

    shipped = yaml.safe_load((CONFIGS / "scanner-sil.yaml").read_text())["controller"]
    name = f"hyst{os.getpid()}"
    job = write_job(tmp_path, 2)
    sc = write_scanner(tmp_path, plant="tube-real.yaml", reply_timeout_s=2.0, name=name, controller=shipped)
    m = run_cli(scanctl_run(job, sc, tmp_path / "z"))
    assert m["ticks"] == 1038 and m["u_fb_rms_v"]["x"] > 0.1
    z = trajectories(tmp_path / "z")
    s = sim_reference(job, sc, tmp_path / "s")
    assert_same(z, s)
    # and both ran the nonlinear tube: offline, the played commands through H, creep and the modes
    # give what was measured (to the 2 nm noise and the 16-bit DAC), the modes alone do not
    from plant_sim.zoh import simulate

    h, c, Ts = real_model.hysteresis, real_model.creep, 1 / 50000
    v = np.column_stack([creep_output(pi_output(z["u"][:, a], h.thresholds_v[a], h.weights[a]), c, Ts, a)
                         for a in range(2)])
    linear = real_model.with_nonlinearity(None, None)
    assert np.abs(simulate(linear, v, Ts) - z["w"]).max() < 15e-9
    assert np.abs(simulate(linear, z["u"], Ts) - z["w"]).max() > 200e-9
