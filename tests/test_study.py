"""``scanctl study``: every output written, its numbers those of ``scanctl run``, the image
distortion zero for a perfect scan and ordered as the tracking errors are, the ``.gwy`` files
readable, the input shapers and the step comparison right.

The study runs once for the module (in process, on the session's model cache, ≈ 10 s).
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from plant_sim.schema import ConfigError

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
MISSING = [m for m in ("matplotlib", "gwyfile") if importlib.util.find_spec(m) is None]


def needs_study_extra() -> None:
    """The study writes its figures and ``.gwy`` files with the ``study`` extra (in the ``test``
    extra): without it, the tests that run the study fail in CI (``CI=true``, where the test
    extra is installed, so a missing one is a broken install) and are skipped, saying why,
    elsewhere. The tests that need no extra (shapers, bad input) run either way."""
    if not MISSING:
        return
    why = f"the study extra is not installed (no {', '.join(MISSING)}): pip install -e '.[study]'"
    if os.environ.get("CI", "").lower() in ("true", "1", "yes"):
        pytest.fail(f"in CI the test extra must be installed: {why}", pytrace=False)
    pytest.skip(why)


def scanctl(*args):
    return [sys.executable, "-m", "scanctl.cli", *args]


@pytest.fixture(scope="module")
def study(tmp_path_factory, nominal_model, test_model):
    """``scanctl study --json`` as a user runs it (the models from the session's cache)."""
    needs_study_extra()
    out = tmp_path_factory.mktemp("study")
    r = subprocess.run(scanctl("study", "--out", str(out), "--json"), capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    from scanctl.study.cases import CASES

    n = len(CASES)
    assert f"case {n}/{n}" in r.stderr  # progress goes to stderr, stdout is one JSON object
    return out, json.loads(r.stdout)


def test_every_output_is_written(study):
    out, s = study
    assert json.loads((out / "study.json").read_text()) == json.loads(json.dumps(s))
    md = (out / "study.md").read_text()
    for name in ("fig4_frf.png", "fig5_uncompensated_nominal.png", "fig6_feedforward_nominal.png",
                 "fig7_feedforward_vs_2dof.png", "fig8_components.png", "fig9_xy.png", "steps.png",
                 "images.png", "distortion.png", "learning_frames.png"):
        p = out / name
        assert p.is_file() and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert name in s["figures"] and name in md
    imaged = [k for k, c in s["cases"].items() if "distortion" in c]
    assert {"uncompensated", "feedforward", "2dof", "zv", "zvd", "feedback", "safe-speed",
            "learning"} <= set(imaged)
    for k in imaged:
        assert Path(s["cases"][k]["image_gwy"]).is_file() and Path(s["cases"][k]["image_png"]).is_file()
    for c in s["cases"].values():  # every case ran to its end, nothing clamped
        assert c["state"] == "stopped" and c["reason"] == "done" and not c["saturated"]
        assert c["label"] in md


RUN_CASES = [("2dof", "scanner-sil.yaml", "paper-raster.yaml"),
             ("feedforward", "scanner-sil.yaml", "paper-raster.yaml"),
             ("nominal-feedforward", "scanner-nominal.yaml", "paper-raster.yaml"),
             ("learning", "scanner-sil.yaml", "paper-raster-ilc.yaml")]


@pytest.mark.parametrize(("case", "scanner", "job"), RUN_CASES)
def test_numbers_are_those_of_scanctl_run(study, tmp_path, case, scanner, job):
    """Each row is what ``scanctl run`` gives (the learning case: the shipped 10-frame ILC job,
    its last frame)."""
    from scanctl.study.report import nm, volts

    out, s = study
    c = s["cases"][case]
    r = subprocess.run(scanctl("run", str(CONFIGS / "jobs" / job), "--scanner",
                               str(CONFIGS / scanner), "--backend", "sim", "--mode", c["mode"], "--json",
                               "--results", str(tmp_path / "res")),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    for key in ("rms_error_m", "max_error_m", "u_peak_v", "u_ff_rms_v", "u_fb_rms_v", "ticks"):
        assert c[key] == m[key], key  # bit for bit: the same code path, seeds and design
    md = (out / "study.md").read_text().splitlines()
    row = next(line for line in md if line.startswith(f"| {c['label']} |"))
    e, mx, up = m["rms_error_m"], m["max_error_m"], m["u_peak_v"]
    assert (f"| {nm(e['x'])} / {nm(e['y'])} | {nm(mx['x'])} / {nm(mx['y'])} | "
            f"{volts(up['x'])} / {volts(up['y'])} |") in row


def test_distortion_orders_the_cases_as_their_errors(study):
    from scanctl.study.cases import DISTORTION_ORDER

    _, s = study
    cases = s["cases"]
    err = [np.hypot(*cases[k]["rms_error_m"].values()) for k in DISTORTION_ORDER]
    assert all(a > b for a, b in zip(err, err[1:], strict=False)), err  # the premise
    for key in ("rms_height_error_m", "rms_edge_error_m"):
        d = [cases[k]["distortion"][key] for k in DISTORTION_ORDER]
        assert all(a > b for a, b in zip(d, d[1:], strict=False)), (key, d)
    # uncompensated ≫ feedforward: its error is ≈ 10× larger (2.9 µm vs 0.23 µm, x and y together);
    # the image's height error grows less than linearly once features move by more than a sidewall
    # (a 0.5 µm wall saturates the error at the pillar height), so ≫ is asked as 2×
    u, f = (cases[k]["distortion"]["rms_height_error_m"] for k in ("uncompensated", "feedforward"))
    assert u > 2 * f


def test_a_perfect_scan_gives_the_ideal_image(study):
    from scanctl.study.config import SampleSettings
    from scanctl.study.distortion import distortion
    from scanctl.study.sample import Grating, ideal_image, image_grid, scan_image

    out, _ = study
    with np.load(out / "runs" / "2dof" / "run.npz") as z:
        a = {k: z[k] for k in ("w", "w_des", "active", "line")}
    g = Grating.of(SampleSettings())
    grid = image_grid(a["w_des"], a["active"], a["line"], 48)
    ideal = ideal_image(g, grid, a["w_des"], a["active"], a["line"])
    assert np.isfinite(ideal).all() and ideal.shape == (16, 48)
    img = scan_image(g, grid, a["w_des"], a["w_des"], a["active"], a["line"])  # the tip where it should be
    d = distortion(img, ideal, grid.y_centres_m, g.height_m, g.pitch_m)
    assert d["rms_height_error_m"] == 0.0 and d["max_height_error_m"] == 0.0
    assert d["rms_edge_error_m"] == 0.0 and d["edges_missing"] == 0
    assert d["edges"] >= 40  # 6 on each of the 8 rows that cross pillars
    # and it sees a known error: the whole scan 40 nm off along the fast axis moves every edge
    # by 40 nm (the image shows h(w_des + d) at w_des: features appear d earlier); linear
    # interpolation between pixel averages of a 0.5 µm sidewall misplaces an edge by at most a
    # few nm when the crossing pixels are not both on the wall
    shifted = a["w_des"] + np.array([0.0, 40e-9])
    img = scan_image(g, grid, shifted, a["w_des"], a["active"], a["line"])
    d = distortion(img, ideal, grid.y_centres_m, g.height_m, g.pitch_m)
    assert d["rms_edge_error_m"] == pytest.approx(40e-9, rel=0.15)
    assert d["rms_height_error_m"] > 0


def test_gwy_files_read_back(study):
    from scanctl.study.gwy import load_gwy

    _, s = study
    im = s["image"]
    for k in ("uncompensated", "2dof"):
        ch = load_gwy(s["cases"][k]["image_gwy"])
        assert len(ch) == 3
        for title, f in ch.items():
            assert f["data"].shape == (im["rows"], im["pixels"]) == (16, 48), title
            assert f["xreal"] == pytest.approx(im["size_m"][0])
            assert f["yreal"] == pytest.approx(im["size_m"][1])
            assert f["unit_xy"] == "m" and f["unit_z"] == "m"
        # the paper raster's image: 15 µm of constant-velocity y (range_mode: path), 16 lines 4/3 µm apart
        assert im["size_m"][0] == pytest.approx(15e-6, rel=0.02)
        assert im["size_m"][1] == pytest.approx(16 * 20e-6 / 15, rel=1e-6)
        height = next(f for t, f in ch.items() if t.endswith("height"))["data"]
        assert 0 <= height.min() and height.max() <= 100e-9 + 1e-15


@pytest.mark.parametrize("kind", ["zv", "zvd"])
def test_shapers_cancel_the_mode(kind):
    """Σ A_i e^{ζω t_i} e^{iω_d t_i} = 0 at the tuned mode (Singer & Seering's residual
    vibration), and ZVD's residual also stays small when the mode is 2 % off."""
    from scanctl.study.shaping import shape, shaper

    f, z = 848.0, 0.005
    sh = shaper(kind, f, z)
    assert sh.amplitudes.sum() == pytest.approx(1.0)

    def V(f_true):
        w = 2 * np.pi * f_true
        wd = w * np.sqrt(1 - z * z)
        return abs(np.sum(sh.amplitudes * np.exp(z * w * sh.times_s) * np.exp(1j * wd * sh.times_s)))

    assert V(f) < 1e-12
    if kind == "zvd":  # robust: ≈ (π δ)² / 2 ... against ZV's π δ / 2 at δ = 2 %
        assert V(0.98 * f) < 0.3 * abs(np.pi * 0.02 / 2)
    assert sh.duration_s == pytest.approx((0.5 if kind == "zv" else 1.0) / (f * np.sqrt(1 - z * z)))
    # a shaped step reaches the step; an impulse split between samples keeps its weight
    Ts = 2e-5
    u = np.r_[np.zeros(5), np.ones(200)]
    y = shape(u[:, None], sh, Ts)[:, 0]
    assert y[-1] == pytest.approx(1.0) and y[:5].max() == 0 and np.all(np.diff(y) >= -1e-15)


def test_flatness_step_against_shaping(study):
    _, s = study
    rows = {r["name"]: r for r in s["steps"]}
    zv, zvd = rows["zv"], rows["zvd"]
    flat = [r for r in s["steps"] if r["name"].startswith("flatness")]
    flat_zv = next(r for r in flat if r["transition_s"] == zv["transition_s"])
    # the shapers cannot be shorter than half a period of the first mode (0.59 ms at 848 Hz)
    assert zv["transition_s"] == pytest.approx(0.5 / 848.08, rel=1e-3)
    assert zvd["transition_s"] == pytest.approx(2 * zv["transition_s"])
    # on the design model the flatness step at ZV's time leaves ≈ 1e-5 of the step (every
    # modelled mode is in the plan); ZV cancels the first mode only, the 5.4 kHz mode rings on
    assert flat_zv["design"]["residual"] < 1e-3 < zv["design"]["residual"]
    # the shapers never exceed the final voltage; the flatness step pays in peak voltage
    assert zv["peak_v"] == pytest.approx(rows["step"]["peak_v"])
    assert flat_zv["peak_v"] > zv["peak_v"]
    # a step the shapers cannot make: the job's 0.5 ms
    assert min(r["transition_s"] for r in flat) < zv["transition_s"]


def test_bad_study_input_is_named(tmp_path):
    from scanctl.study.config import parse_study

    with pytest.raises(ConfigError) as e:
        parse_study({"study": {"sample": {"pitch_m": -1}}})
    assert e.value.field == "study.sample.pitch_m"
    with pytest.raises(ConfigError) as e:
        parse_study({"study": {"sample": {"edge_width_m": 3e-6}}})
    assert e.value.field == "study.sample.edge_width_m"
    with pytest.raises(ConfigError) as e:
        parse_study({"study": {"job": "nope.yaml"}})
    assert e.value.field == "study.job"
    bad = tmp_path / "study.yaml"
    bad.write_text("study:\n  safe_speed: 0.1\n")
    r = subprocess.run(scanctl("study", "--config", str(bad), "--out", str(tmp_path / "o"), "--json"),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert json.loads(r.stdout)["field"] == "study.safe_speed"
    f = tmp_path / "a-file"
    f.write_text("")
    r = subprocess.run(scanctl("study", "--out", str(f)), capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--out" in r.stderr and not (tmp_path / "o").exists()
