"""Spiral, Lissajous, cycloid and user-path scans: the job keys, the plan (stable inversion of the
design model, flat entry and exit, the amplifier's refusals), tracking and learning on the SIL
scanner (design: FE nominal tube; plant: the test tube), and the image from the measured positions.

Jobs are short (a few tens of ms) so the file stays cheap; the shipped example jobs are checked
for validity only (they run in docs/patterns.md's commands).
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from plant_sim.schema import ConfigError, schema_errors
from plant_sim.zoh import simulate
from scanctl.config.job import job_schema, load_job, parse_job
from scanctl.config.scanner import load_scanner
from scanctl.planning.patterns import pattern_path, sample_pattern
from scanctl.planning.planner import plan
from scanctl.planning.smoothstep import make_step
from scanctl.runtime.run import Run, plan_job, run_job, setup, sim_driver

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
JOBS = CONFIGS / "jobs"
RATE = 50e3
# Short versions of the three patterns: 10 µm frame, 250 Hz (0.3 of the nominal tube's 830 Hz
# first mode), 8 turns (32 ms): long enough for the loop's resonators to settle, cheap to run.
SHORT = {
    "spiral": {"spiral": {"frequency_hz": 250.0, "revolutions": 8}},
    "lissajous": {"lissajous": {"fx_hz": 260.0, "fy_hz": 250.0, "frame_s": 0.04}},
    "cycloid": {"cycloid": {"frequency_hz": 250.0, "revolutions": 8}},
}


def raw_job(pattern: str, mode: str = "2dof", rate: float = RATE, size: float = 10e-6, **scan) -> dict:
    return {"scan": {"range": [size, size], "pattern": pattern, **scan}, **copy.deepcopy(SHORT[pattern]),
            "control": {"mode": mode, "rate_hz": rate}}


@pytest.fixture(scope="module")
def sil(test_model, nominal_model):
    return load_scanner(CONFIGS / "scanner-sil.yaml")


@pytest.fixture(scope="module")
def runs(sil, tmp_path_factory):
    """Feedforward and 2dof runs of each short pattern: metrics, table and measured positions."""
    out = {}
    for p in SHORT:
        for mode in ("feedforward", "2dof"):
            d = tmp_path_factory.mktemp(f"{p}-{mode}")
            s = setup(parse_job(raw_job(p, mode)), sil)
            tab, _ = plan_job(s)
            m = Run(s, sim_driver, d).run(tab, 0.0)
            out[p, mode] = m
            out[p, mode, "run"] = (tab, np.load(d / "run.npz")["w"])
    return out


# ----- the job ---------------------------------------------------------------------------------

def test_every_raster_job_keeps_its_meaning_and_hash():
    """The shipped rasters hash as they did before patterns existed (the hashes of the commit
    before), and writing ``pattern: raster`` changes nothing."""
    before = {"paper-raster.yaml": "a0bca6d1ddb37735", "paper-raster-ilc.yaml": "e60afd2c8aae2182"}
    for name, h in before.items():
        job = load_job(JOBS / name)
        assert job.hash() == h and job.scan.pattern == "raster" and job.pattern is None
        raw = yaml.safe_load((JOBS / name).read_text())
        raw["scan"]["pattern"] = "raster"
        assert parse_job(raw) == job and parse_job(raw).hash() == h
        assert parse_job(job.to_dict()) == job


def test_the_shipped_pattern_jobs_validate():
    for name in ("spiral.yaml", "lissajous.yaml", "cycloid.yaml", "rosette.yaml"):
        raw = yaml.safe_load((JOBS / name).read_text())
        assert schema_errors(raw, job_schema()) == [], name
        job = load_job(JOBS / name)
        assert job.scan.pattern != "raster"
        assert parse_job(json.loads(json.dumps(job.to_dict()))) == job  # a JSON message
    assert load_job(JOBS / "lissajous.yaml").lissajous.tones_hz() == (380.0, 370.0)
    # the schema still wants the raster's keys for a raster
    raw = yaml.safe_load((JOBS / "paper-raster.yaml").read_text())
    del raw["scan"]["lines"]
    assert schema_errors(raw, job_schema())


BAD = [
    (lambda r: r["scan"].update(lines=16), "scan.lines", "belongs to the raster"),
    (lambda r: r.pop("spiral"), "spiral", "required section is missing"),
    (lambda r: r.update(cycloid={"frequency_hz": 250.0, "revolutions": 4}), "cycloid", "belongs to"),
    (lambda r: r["spiral"].update(pitch_m=0.2e-6), "spiral.pitch_m", "exactly one"),
    (lambda r: r["spiral"].update(radius_m=5.0), "spiral.radius_m", "<="),
    (lambda r: r["spiral"].update(velocity="fast"), "spiral.velocity", "must be one of"),
    (lambda r: r["control"].update(rate_hz=1500.0), "control.rate_hz", "samples a period"),
    (lambda r: r["scan"].update(path="x.txt"), "scan.path", ".npz"),
    (lambda r: r["scan"].update(path="x.csv"), "scan.path", "pattern: path"),
]


@pytest.mark.parametrize("edit, field, reason", BAD, ids=[b[1] + ":" + b[2] for b in BAD])
def test_bad_pattern_jobs_are_refused_naming_the_field(edit, field, reason):
    raw = raw_job("spiral")
    edit(raw)
    with pytest.raises(ConfigError) as e:
        parse_job(raw)
    assert e.value.field == field and reason in e.value.reason, (e.value.field, e.value.reason)


def test_a_lissajous_that_never_repeats_is_refused():
    raw = raw_job("lissajous")
    raw["lissajous"] = {"fx_hz": 250.0 * np.sqrt(2), "fy_hz": 250.0}
    with pytest.raises(ConfigError, match="ratio of whole numbers") as e:
        parse_job(raw)
    assert e.value.field == "lissajous.fy_hz"


# ----- the plan --------------------------------------------------------------------------------

@pytest.mark.parametrize("pattern", list(SHORT))
def test_entry_and_exit_are_flat(pattern):
    """No jump in the position or any of its derivatives: the third difference of a smooth path
    shrinks as Ts³ (8× at twice the rate), a jump in the acceleration as Ts² (4×), in the
    velocity as Ts (2×). The table starts and ends at rest at 0."""
    job = parse_job(raw_job(pattern))
    p = pattern_path(job)
    step = make_step("gevrey", 1.0)
    d3 = []
    for rate in (200e3, 400e3):
        sp = sample_pattern(p, (0.0, 0.0), rate, 4e-3, step, 1e-3, 1e-3)
        assert np.all(sp.w_des[0] == 0) and np.abs(sp.w_des[-1]).max() == 0
        assert np.abs(sp.w_des[sp.kinds == 1][0]).max() < 1e-15  # the entry starts from rest
        d3.append(np.abs(np.diff(sp.w_des, 3, axis=0)).max())
    assert d3[0] / d3[1] > 7.0, d3


def test_the_plan_makes_the_pattern_on_the_design_model(sil):
    """The table's u_ff, played on the design model, gives w_des everywhere (the stable inversion
    converges: three passes, each leaving ~1e-3 of the residual; 1 pm is far below the sensor's
    0.2 nm), and w_ref is that response; the active mask is the imaging interval."""
    design = setup(parse_job(raw_job("cycloid")), sil).design
    job = parse_job(raw_job("cycloid"))
    tab = plan(job, sil, design)
    w = simulate(design, tab.u_ff * sil.amp_gain, tab.Ts)
    assert np.sqrt(np.mean((w - tab.w_des) ** 2)) < 1e-12
    assert np.allclose(tab.w_ref, w)
    assert tab.active.sum() == pytest.approx(job.cycloid.imaging_s(job.scan) * RATE, abs=2)
    assert set(np.unique(tab.line[tab.active])) == set(range(8))  # one line a revolution
    assert np.abs(tab.u_ff[[0, -1]]).max() < 1e-3 * np.abs(tab.u_ff).max()  # from rest, back to rest
    assert tab.meta["range_mode"] == "pattern" and tab.meta["base_hz"] == 250.0


def test_the_auto_design_puts_resonators_on_both_lissajous_tones(sil):
    from scanctl.feedback.design import controller_for
    from scanctl.planning.planner import model_hash

    s = setup(parse_job(raw_job("lissajous")), sil)
    tab = plan(s.job, sil, s.design)
    ctl, _ = controller_for(sil.controller, s.design.with_input_gain(sil.amp_gain), 1 / RATE, tab, "2dof",
                            model_hash(s.design), sil.amp_gain)
    resonators = {round(t.freq_hz, 6) for t in ctl.terms if t.zeta == 0}
    assert {250.0, 260.0} <= resonators, resonators


def test_the_loop_design_tells_patterns_apart(runs):
    """The spiral and the cycloid share base tone, entry and length; their designs (cached by
    the table's features) must not be taken for each other's, nor for a raster's."""
    from scanctl.feedback.design import features_of

    f = {p: features_of(runs[p, "2dof", "run"][0], "2dof") for p in ("spiral", "cycloid")}
    assert f["spiral"].fast_axis_hz == f["cycloid"].fast_axis_hz == 250.0
    assert f["spiral"].lines == f["cycloid"].lines == 16 and f["spiral"].range_mode == "pattern"
    assert f["spiral"] != f["cycloid"]


def test_a_pattern_beyond_the_amplifier_is_refused_with_the_limit(sil, nominal_model):
    raw = raw_job("spiral")
    raw["spiral"]["radius_m"] = 40e-6  # 40 µm: beyond ±150 V at the static gain (~0.2 µm/V)
    with pytest.raises(ConfigError) as e:
        plan(parse_job(raw), sil, nominal_model)
    assert e.value.field == "spiral" and "±150 V" in e.value.reason and "ms into the spiral" in e.value.reason
    raw = raw_job("spiral", rate=200e3)
    raw["spiral"]["frequency_hz"] = 20e3  # 20 kHz turns of 5 µm: 0.63 m/s, ~3e6 V/s: beyond the slew
    with pytest.raises(ConfigError, match="slew rate 2e"):
        plan(parse_job(raw), sil, nominal_model)
    # turns at 1.8 kHz, above the first mode: the static gain asks 52 V and 0.6e6 V/s for 10 µm,
    # but past the resonance the tube answers ~3x weaker and the inverse needs ~3x the voltage:
    # only the check of the inverted table sees it
    raw = raw_job("spiral", rate=100e3)
    raw["spiral"].update(frequency_hz=1800.0, radius_m=10e-6)
    with pytest.raises(ConfigError) as e:
        plan(parse_job(raw), sil, nominal_model)
    assert e.value.field == "spiral" and "the inverted plan needs" in e.value.reason
    assert "table sample" in e.value.reason and "±150 V" in e.value.reason


# ----- tracking and learning on the test tube ------------------------------------------------------

@pytest.mark.parametrize("pattern", list(SHORT))
def test_each_pattern_tracks_within_the_issue_bound_with_2dof(runs, pattern):
    """The required bound: 2dof RMS error <= 0.3 % of the range without learning, at 250 Hz
    (0.3 f1), on the test tube (a plant the design never saw); and no worse than feedforward."""
    ff, fb = runs[pattern, "feedforward"], runs[pattern, "2dof"]
    for ax in "xy":
        assert fb["rms_error_m"][ax] <= 0.003 * 10e-6, (pattern, fb["rms_error_m"])
        assert fb["rms_error_m"][ax] < ff["rms_error_m"][ax], (pattern, ff["rms_error_m"], fb["rms_error_m"])
    assert not fb["saturated"]


def test_learning_on_a_pattern_reaches_a_nanometre_in_ten_frames(sil):
    raw = raw_job("lissajous")
    raw["scan"]["frames"] = 10
    raw["learning"] = {"mode": "ilc", "reset": True}
    m = run_job(setup(parse_job(raw), sil), sim_driver)
    rows = m["frames"]
    x, y = (np.array([r[f"rms_{a}_m"] for r in rows]) for a in "xy")
    assert len(rows) == 10 and x[-1] <= 1e-9 and y[-1] <= 1e-9, (x, y)
    assert x[-1] < x[0] / 5 and y[-1] < y[0] / 5  # learning, not luck
    assert not m["learning"]["stopped"]


# ----- a user's path -----------------------------------------------------------------------------

def _rosette(path: Path, amplitude: float, turns_hz: float) -> Path:
    t = np.arange(0, 0.02, 1 / 20e3)
    th = 2 * np.pi * turns_hz * t
    r = amplitude * np.cos(3 * th)
    np.savez(path, t=t, x=r * np.cos(th), y=r * np.sin(th))
    return path


def test_a_user_path_runs_and_one_beyond_the_amplifier_is_refused(sil, tmp_path):
    ok = _rosette(tmp_path / "ok.npz", 3e-6, 50.0)
    job = parse_job({"scan": {"range": [6e-6, 6e-6], "path": str(ok)},
                     "control": {"mode": "2dof", "rate_hz": RATE}})
    assert job.scan.pattern == "path"
    m = run_job(setup(job, sil), sim_driver)
    assert max(m["rms_error_m"].values()) <= 0.003 * 6e-6 and not m["saturated"]
    big = _rosette(tmp_path / "big.npz", 40e-6, 50.0)  # 40 µm petals: beyond ±150 V
    with pytest.raises(ConfigError) as e:
        plan(parse_job({"scan": {"range": [6e-6, 6e-6], "path": str(big)},
                        "control": {"mode": "2dof", "rate_hz": RATE}}), sil, setup(job, sil).design)
    assert e.value.field == "scan.path" and "sample 0 of" in e.value.reason and "±150 V" in e.value.reason
    fast = tmp_path / "fast.csv"
    t = np.arange(2000) * 5e-6
    x = np.where(np.arange(2000) < 1000, 0.0, 5e-6)  # 5 µm in 5 µs at sample 1000: ~5e6 V/s
    np.savetxt(fast, np.stack([t, x, 0 * t], axis=1), delimiter=",", header="t,x,y")
    with pytest.raises(ConfigError) as e:
        plan(parse_job({"scan": {"range": [6e-6, 6e-6], "path": str(fast)},
                        "control": {"mode": "2dof", "rate_hz": RATE}}), sil, setup(job, sil).design)
    assert "sample 999 of" in e.value.reason and "slew rate" in e.value.reason, e.value.reason


# ----- the image -------------------------------------------------------------------------------

def test_the_image_from_the_measured_positions(runs, tmp_path):
    from scanctl.study.config import load_study
    from scanctl.study.gwy import load_gwy
    from scanctl.study.pattern_images import pattern_images
    from scanctl.study.sample import Grating

    grating = Grating.of(load_study(None).sample)
    tab, w = runs["spiral", "2dof", "run"]
    # a perfect scanner gives the ideal image exactly
    d = pattern_images(tab, tab.w_des, grating, 24, tmp_path, "perfect")
    assert d["rms_height_error_m"] == 0.0 and d["edges_missing"] == 0
    # the spiral fills its inscribed disc: pi/4 of the square frame, less the pixels its 0.625 µm
    # turns leave farther than a 0.42 µm pixel from every sample
    assert 0.5 < d["reached_fraction"] < np.pi / 4 + 0.03
    assert Path(d["files"]["png"]).stat().st_size > 10_000
    g = load_gwy(d["files"]["gwy"])
    assert set(g) == {"perfect (measured positions)", "ideal", "reached"}
    assert g["reached"]["data"].mean() == pytest.approx(d["reached_fraction"])
    # the 2dof run: placed where the sensor saw the tip, the image differs from the ideal one by
    # the interpolation of sub-nm position differences on the 0.2 µm/nm sidewalls (100 nm over
    # 0.5 µm): well under a nanometre; and the feedforward run's 100 nm errors, placed where they
    # were meant (as a raster bins them), move its edges by tens of nm
    d = pattern_images(tab, w, grating, 24, tmp_path, "spiral-2dof", figure=False)
    assert d["rms_height_error_m"] < 1e-9 and d["edges_missing"] == 0
    tab_ff, w_ff = runs["spiral", "feedforward", "run"]
    d_ff = pattern_images(tab_ff, w_ff, grating, 24, tmp_path, "spiral-ff", placement="intended",
                          figure=False)
    assert d_ff["rms_edge_error_m"] > 10 * d["other"]["intended"]["rms_edge_error_m"]
