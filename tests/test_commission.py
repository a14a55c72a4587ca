"""Identification with no close prior, its gate, and ``scanctl commission``, on a family of tubes.

Every tube is identified through the driver (in-process) with the FE *nominal* tube as the
design model, which sits 9-30 % from them in f1 (-30 % to +20 %): the fit must find the modes
from the measurement.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import test_daemon
import yaml
from conftest import scanner_copy

from plant_sim.modal import ModalModel, load_model
from scanctl.config.job import load_job
from scanctl.config.scanner import load_scanner
from scanctl.runtime.run import run_job, setup, sim_driver

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
daemon, client = test_daemon.daemon, test_daemon.client  # a daemon runs the commissioned scanner
PY = sys.executable

# one key of the test tube changed (f1 of the nominal FE tube: 848.1 Hz)
FAMILY = {
    "longer-23pc": {"tube": {"length": 0.0615}},  # f1 590.5 Hz: -30.4 %
    "longer-5pc": {"tube": {"length": 0.0525}},  # 769.9 Hz: -9 %
    "shorter-11pc": {"tube": {"length": 0.0443}},  # 1016.9 Hz: +19.9 %
    "heavy-sample": {"holder": {"sample_mass": 0.0012}},  # 727.5 Hz: -14 %
    "damped-x4": {"damping": 0.02},
    "rotated-4deg": {"tube": {"electrode_rotation_deg": 4.0}},  # coupling -22.6 dB
}
_IDENTIFIED: dict[str, object] = {}


def coupling(G) -> float:
    return float(20 * np.log10(abs(G[1, 0]) / abs(G[0, 0])))


def tube_file(where: Path, name: str) -> Path:
    raw = yaml.safe_load((CONFIGS / "tube-test.yaml").read_text())
    for k, v in FAMILY[name].items():
        if isinstance(v, dict):
            raw[k].update(v)
        else:
            raw[k] = v
    path = where / f"{name}.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


@pytest.fixture(scope="module")
def family(tmp_path_factory, model_cache):
    """Each tube built once (session cache) and its scanner: nominal design model, that plant."""
    from plant_sim.cache import build_cached
    from plant_sim.fe.tube_config import load_tube_config

    where = tmp_path_factory.mktemp("family")
    out = {}
    for name in FAMILY:
        path = tube_file(where, name)
        plant = build_cached(load_tube_config(path))[0]
        sc = scanner_copy("scanner-sil.yaml", where / f"scanner-{name}.yaml",
                          design_model=CONFIGS / "tube-nominal.yaml", plant_model=path)
        out[name] = (sc, plant)
    return out


def identified(family, name: str):
    """The tube ``name`` identified once per module (identify's default experiment)."""
    from scanctl.identify.experiment import identify

    if name not in _IDENTIFIED:
        sc, _ = family[name]
        _IDENTIFIED[name] = identify(sc, sc.design_model(), sim_driver)
    return _IDENTIFIED[name]


@pytest.mark.parametrize("name", list(FAMILY))
def test_a_tube_far_from_its_design_model_is_found(family, name):
    """The required bounds: first pair within 0.1 %, static gains within 1 %, static coupling
    within 1 dB and of the same sign, the fit at the noise and accepted. Measured (these short
    on the in-process fits): frequencies within 1e-6, gains within 2e-5, coupling within 0.002 dB."""
    _, plant = family[name]
    ident = identified(family, name)
    m = ident.fit.model
    assert ident.verdict.ok, ident.verdict.reasons
    np.testing.assert_allclose(m.f_hz[:2], plant.f_hz[:2], rtol=1e-3)
    g, gp = m.static_gain(), plant.static_gain()
    np.testing.assert_allclose(np.diag(g), np.diag(gp), rtol=1e-2)
    assert coupling(g) == pytest.approx(coupling(gp), abs=1.0)
    assert np.sign(g[1, 0] * g[0, 0]) == np.sign(gp[1, 0] * gp[0, 0])
    assert np.sign(g[0, 1] * g[1, 1]) == np.sign(gp[0, 1] * gp[1, 1])
    assert 0.8 < ident.fit.misfit <= 2.0  # at the noise: neither over- nor under-fitted
    unc = m.meta["uncertainty"]
    assert unc["source"] == "identified" and unc["frequency"] >= 0.02 and unc["gain"] >= 0.005


def raster(sc, mode: str) -> dict[str, float]:
    job = load_job(CONFIGS / "jobs" / "paper-raster.yaml")
    j = replace(job, planner=replace(job.planner, modes=4, coupling=True),
                control=replace(job.control, mode=mode))
    return run_job(setup(j, sc))["rms_error_m"]


@pytest.mark.parametrize("name", ["longer-23pc", "shorter-11pc"])
def test_the_raster_planned_on_the_identified_tube_tracks(family, name, tmp_path):
    """The required bound: planned on the identified model (4 modes, coupling-aware), feedforward
    and 2dof track the paper raster to <= 2 nm on both axes, on the tubes farthest from the
    design model (from the FE nominal they are tens to hundreds of nm off). Measured 0.21-0.24 nm:
    the run's own 0.2 nm sensor noise."""
    sc, _ = family[name]
    m = identified(family, name).fit.model
    on = scanner_copy("scanner-sil.yaml", tmp_path / "s.yaml", design_model=m.save(tmp_path / "m.npz"),
                      plant_model=sc.plant_model_path)
    for mode in ("feedforward", "2dof"):
        e = raster(on, mode)
        assert e["x"] <= 2e-9 and e["y"] <= 2e-9, (mode, e)



def test_learning_on_the_identified_tube_reaches_1_nm_by_frame_10(family, tmp_path):
    """The required bound: the shipped 10-frame learning job, planned (4 modes, coupling-aware) and
    learned on the identified model of the tube farthest from the design model (-30 % in f1),
    ends at <= 1 nm RMS on both axes by frame 10; no frame is stopped or clamps. What is left is
    the run's 0.2 nm sensor noise and the part of it the learning keeps (gamma / (2 - gamma))."""
    sc, _ = family["longer-23pc"]
    m = identified(family, "longer-23pc").fit.model
    on = scanner_copy("scanner-sil.yaml", tmp_path / "s.yaml", design_model=m.save(tmp_path / "m.npz"),
                      plant_model=sc.plant_model_path)
    job = load_job(CONFIGS / "jobs" / "paper-raster-ilc.yaml")
    job = replace(job, planner=replace(job.planner, modes=4, coupling=True))
    metrics = run_job(setup(job, on))
    rows = metrics["frames"]
    assert len(rows) == 10 and metrics["reason"] == "done", metrics.get("error")
    assert not any(r.get("saturated") for r in rows)
    last = rows[-1]
    assert last["rms_x_m"] <= 1e-9 and last["rms_y_m"] <= 1e-9, [(r["rms_x_m"], r["rms_y_m"]) for r in rows]

def test_a_triplet_the_pairs_cannot_hold_is_refused(model_cache):
    """A resonance of three modes within 1 % (the fit puts one pair per resonance): the misfit
    stays far above the noise and the gate refuses it, naming the misfit."""
    from scanctl.identify.fit import fit_modal_model, mode_basis
    from scanctl.identify.frf import Frf
    from scanctl.identify.validate import validate

    Ts, n = 2e-5, 8192
    f = np.arange(1, int(0.49 * n)) / (n * Ts)
    w = 2 * np.pi * np.array([800.0, 804.0, 808.0, 5000.0, 5005.0])
    b = np.array([[1.0, 0.0], [0.0, 1.0], [0.7, 0.7], [0.3, 0.0], [0.0, 0.3]]) * 2000.0
    c = b.T.copy()
    zeta = np.full(5, 0.005)
    phi = mode_basis(w, zeta, Ts, f)
    H = np.einsum("fn,in,nj->fij", phi[:, :-1], c, b)
    rng = np.random.default_rng(0)
    sigma = np.full(H.shape, 1e-4 * np.abs(H[0, 0, 0]))
    H = H + sigma / np.sqrt(2) * (rng.standard_normal(H.shape) + 1j * rng.standard_normal(H.shape))
    frf = Frf(f, H, np.ones(H.shape), Ts, n, sigma)
    start = ModalModel(w[[0, 1, 3, 4]], b[[0, 1, 3, 4]], c[:, [0, 1, 3, 4]], zeta[:4], ("x", "y", "x", "y"))
    fit = fit_modal_model(frf, start, f[-1])
    v = validate(fit, frf, 0.01, 1.0)
    assert not v.ok and fit.misfit > 2.0 and "misses the measurement" in v.reasons[0]


def commission_cli(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([PY, "-m", "scanctl.cli", "commission", "--backend", "sim", *args],
                          capture_output=True, text=True, timeout=timeout)


def test_too_weak_an_excitation_is_refused_and_writes_nothing(tmp_path, model_cache):
    """A thousandth of the default excitation on the test tube: the fit is at the noise but the
    static gains are known to ±0.4 % only (the gate asks ±0.2 %): refused, exit 2, no scanner and
    no model; the refusal says to raise --amplitude. With --force the model is written, marked,
    and still no scanner file. (Loosening GAIN_CI_MAX to 1e-2 once made this test fail: the
    two-mode model was accepted, and the raster could not be planned on it.)"""
    sc = scanner_copy("scanner-sil.yaml", tmp_path / "sc.yaml", design_model=CONFIGS / "tube-nominal.yaml",
                      plant_model=CONFIGS / "tube-test.yaml")
    r = commission_cli("--scanner", str(sc.path), "--out", str(tmp_path / "out"), "--amplitude", "1.5e-5",
                       "--json")
    assert r.returncode == 2, r.stderr[-2000:]
    s = json.loads(r.stdout)
    assert not s["ok"] and "--amplitude" in s["reason"] and "static gains" in s["reason"]
    assert not (tmp_path / "out" / "scanner.yaml").exists() and not (tmp_path / "out" / "model.npz").exists()
    assert (tmp_path / "out" / "report.md").is_file()
    r = commission_cli("--scanner", str(sc.path), "--out", str(tmp_path / "out"), "--amplitude", "1.5e-5",
                       "--force")
    assert r.returncode == 2 and not (tmp_path / "out" / "scanner.yaml").exists()
    assert load_model(tmp_path / "out" / "model.npz").meta["forced"] is True


def test_ten_times_the_sensor_noise_commissions_and_scans(tmp_path, model_cache, daemon, client):
    """2 nm of sensor noise (10x the shipped): commissioned with the default excitation, and the
    scanner written runs the paper raster (``scanctl run``, 4 modes, coupling-aware) with its
    feedforward at that plant's own floor: the run's RMS error is its 2 nm sensor noise. And
    ``scanctl daemon --scanner DIR/scanner.yaml`` runs a 2dof job on it."""
    raw = yaml.safe_load((CONFIGS / "scanner-sil.yaml").read_text())
    raw["scanner"].update(design_model=str(CONFIGS / "tube-nominal.yaml"),
                          plant_model=str(CONFIGS / "tube-test.yaml"))
    raw["sensor"]["noise_m"] = 2e-9
    (tmp_path / "sc.yaml").write_text(yaml.safe_dump(raw))
    r = commission_cli("--scanner", str(tmp_path / "sc.yaml"), "--out", str(tmp_path / "out"), "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout)
    assert s["ok"] and all(lp["stable"] for lp in s["loops"])
    out = tmp_path / "out"
    assert {"scanner.yaml", "model.npz", "report.md", "frf.png"} <= {p.name for p in out.iterdir()}
    sc = load_scanner(out / "scanner.yaml")
    assert sc.design_model_path == out / "model.npz"
    assert sc.plant_model_path == CONFIGS / "tube-test.yaml"
    job = yaml.safe_load((CONFIGS / "jobs" / "paper-raster.yaml").read_text())
    job["planner"].update(modes=4, coupling=True)
    (tmp_path / "job.yaml").write_text(yaml.safe_dump(job))
    r = subprocess.run([PY, "-m", "scanctl.cli", "run", str(tmp_path / "job.yaml"), "--scanner",
                        str(out / "scanner.yaml"), "--backend", "sim", "--mode", "feedforward", "--json"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    e = json.loads(r.stdout)["rms_error_m"]
    assert e["x"] <= 1.2 * 2e-9 and e["y"] <= 1.2 * 2e-9, e
    d = daemon("--scanner", str(out / "scanner.yaml"))
    c = client(d)
    short = {**test_daemon.JOB, "planner": {"modes": 4, "coupling": True}}
    ok, ack = c.submit(short)
    assert ok, ack
    def finished():
        body = c.status(ack["job_id"])[1]
        return body if body["state"] in test_daemon.TERMINAL else None

    rec = test_daemon.until(finished, 300, "the job on the commissioned scanner")
    assert rec["state"] == "done" and rec.get("exit_code", 0) == 0, rec


def test_a_refusal_names_a_split_pair_that_cancels(model_cache):
    """A design model whose first resonance is two modes 0.1 % apart with opposing x residues (a
    fit of the wrong tube; its x static gain a tenth of a tube's): the raster asks 357 V, and
    the refusal says the pair is the cause, not the range or the transitions. (Without the
    diagnosis the message named only the voltage: asserting on it failed.)"""
    from plant_sim.schema import ConfigError
    from scanctl.planning.planner import plan

    f = np.array([830.0, 830.8, 831.5, 5400.0, 5401.0, 14000.0, 14001.0])
    w = 2 * np.pi * f
    on_x = np.array([1.0, 1.0, 0.0, 1.0, 0.0, 1.0, 0.0])
    b = np.column_stack([on_x, 1.0 - on_x])
    share = np.array([1.0, -0.96, 1.0, 0.05, 0.05, 0.01, 0.01]) * 2.8e-7 * w**2  # m/V per mode at DC
    c = np.stack([share * on_x, share * (1.0 - on_x)])
    m = ModalModel(w, b, c, np.full(f.size, 0.005), ("x", "x", "y", "x", "y", "x", "y"))
    sc = load_scanner(CONFIGS / "scanner-sil.yaml")
    job = load_job(CONFIGS / "jobs" / "paper-raster.yaml")
    with pytest.raises(ConfigError) as exc:
        plan(job, sc, m)
    assert "closely split pair" in exc.value.reason and "830.00 and 830.80 Hz" in exc.value.reason
