"""Iterative learning control across frames: the law, the safety rule, the store, and
the same numbers through the in-process plant, the Zenoh SIL and the daemon.

The paper raster on the SIL scanner (plant: the eccentric, coupled test tube; design and learning
model: the FE nominal tube) at 50 kHz with the scanner's sensor noise (0.2 nm RMS per sample).
Bounds are the required ones; where a bound is ours, the comment says where it comes from.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

from plant_sim.schema import ConfigError
from scanctl.config.job import Job, parse_job
from scanctl.config.scanner import load_scanner
from scanctl.learning import FrameLearner, build_law, limit_table
from scanctl.learning.store import TableStore
from scanctl.planning.table import load_table
from scanctl.runtime.run import LEARNED_TABLE, Run, RunHooks, plan_job, run_job, setup, sim_driver

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
RASTER = yaml.safe_load((CONFIGS / "jobs" / "paper-raster.yaml").read_text())
PY = sys.executable


def job_of(frames: int = 10, mode: str = "2dof", lines: int | None = None, **learning) -> Job:
    raw = json.loads(json.dumps(RASTER))
    raw["scan"]["frames"] = frames
    raw["control"]["mode"] = mode
    if lines is not None:
        raw["scan"]["lines"] = lines
    raw["learning"] = {"mode": "ilc", **learning}
    return parse_job(raw)


def rms(rows: list[dict], axis: str) -> np.ndarray:
    return np.array([r[f"rms_{axis}_m"] for r in rows])


@pytest.fixture(scope="module")
def sil(test_model, nominal_model):
    return load_scanner(CONFIGS / "scanner-sil.yaml")


@pytest.fixture(scope="module")
def plain_2dof(sil):
    """Today's single-frame 2dof run of the paper raster (no frames, no learning section)."""
    return run_job(setup(parse_job(RASTER), sil), sim_driver)


@pytest.fixture(scope="module")
def ilc_2dof(sil):
    return run_job(setup(job_of(10), sil), sim_driver)


# ----- the claims ---------------------------------------------------------------------------------

def test_single_frame_job_keeps_todays_numbers_and_hash(plain_2dof, sil):
    """A job without frames or learning is today's job: same hash, same numbers (the frame loop
    plays it once, seed unchanged), and its metrics only gain ``frames``."""
    explicit = json.loads(json.dumps(RASTER))
    explicit["scan"]["frames"] = 1
    explicit["learning"] = {"mode": "none", "reset": True}
    assert parse_job(explicit).hash() == parse_job(RASTER).hash()
    assert parse_job(RASTER).hash() == "a0bca6d1ddb37735"  # the paper raster's hash before frames existed
    m = plain_2dof
    assert [r["frame"] for r in m["frames"]] == [1] and "learning" not in m
    assert m["frames"][0]["rms_x_m"] == m["rms_error_m"]["x"]


def test_2dof_ilc_reaches_one_nanometre_in_ten_frames(ilc_2dof, plain_2dof):
    m = ilc_2dof
    rows = m["frames"]
    assert len(rows) == 10 and all(r["reason"] == "done" for r in rows)
    # frame 1 is the plain 2dof run, to the last digit (same tables, same noise seed)
    assert rows[0]["rms_x_m"] == plain_2dof["rms_error_m"]["x"]
    assert rows[0]["rms_y_m"] == plain_2dof["rms_error_m"]["y"]
    x, y = rms(rows, "x"), rms(rows, "y")
    assert x[-1] <= 1.0e-9 and y[-1] <= 1.0e-9, (x, y)
    # after the third frame no frame is worse than 1.1x the one before
    assert np.all(x[3:] <= 1.1 * x[2:-1]) and np.all(y[3:] <= 1.1 * y[2:-1]), (x, y)
    # and it is learning, not luck: at least 20x better than frame 1
    assert x[-1] < x[0] / 20 and y[-1] < y[0] / 20
    lr = m["learning"]
    assert lr["active"] and not lr["stopped"] and lr["clipped_samples"] == 0
    # the top-level numbers are the last frame's
    assert m["rms_error_m"]["x"] == rows[-1]["rms_x_m"]
    assert m["saturated"] is False


@pytest.mark.parametrize("rate_hz, lines, fast_hz, rng, transition_s", [
    (20e3, 8, 100.0, (10e-6, 15e-6), 1e-3),
    (100e3, 32, 400.0, (20e-6, 20e-6), 0.4e-3),
], ids=["20kHz-8lines", "100kHz-32lines"])
def test_learning_is_not_tuned_to_the_paper_raster(sil, rate_hz, lines, fast_hz, rng, transition_s):
    """Other rates and rasters, the defaults of the learning section (Q at 0.24 x the rate):
    the same convergence (measured 23 / 18 -> 0.28 / 0.25 nm and 35 / 20 -> 0.27 / 0.25 nm)."""
    raw = json.loads(json.dumps(RASTER))
    raw["scan"].update(frames=10, lines=lines, fast_axis_hz=fast_hz, range=list(rng),
                       transition_s=transition_s)
    raw["control"]["rate_hz"] = rate_hz
    raw["learning"] = {"mode": "ilc"}
    m = run_job(setup(parse_job(raw), sil))
    x, y = rms(m["frames"], "x"), rms(m["frames"], "y")
    assert x[-1] <= 1.0e-9 and y[-1] <= 1.0e-9 and x[-1] < x[0] / 20 and y[-1] < y[0] / 20, (x, y)
    assert np.all(x[3:] <= 1.1 * x[2:-1]) and np.all(y[3:] <= 1.1 * y[2:-1]), (x, y)


@pytest.mark.parametrize("off", [0.02, -0.02], ids=["+2%", "-2%"])
def test_a_learning_model_two_percent_off_still_reaches_two_nanometres(sil, nominal_model, tmp_path, off):
    """The learning model with every mode frequency 2 % off (the plant is -1.5 % off the design
    model already, so +2 % puts the learning model 3.5 % off the plant)."""
    from scanctl.feedback.design import scaled_model

    path = scaled_model(nominal_model, off).save(tmp_path / "learning-model.npz")
    m = run_job(setup(job_of(10, model=str(path)), sil), sim_driver)
    x, y = rms(m["frames"], "x"), rms(m["frames"], "y")
    assert x[-1] <= 2e-9 and y[-1] <= 2e-9, (x, y)
    assert np.all(x[3:] <= 1.1 * x[2:-1]) and np.all(y[3:] <= 1.1 * y[2:-1]), (x, y)


def test_feedforward_ilc_converges_without_feedback(sil):
    """No feedback: the map is P / P_l, lightly damped at the resonances, where Q learns little.
    Measured: 117 / 203 nm in frame 1 to 7.5 / 26.7 nm, where it stalls (the safety rule does not
    fire). The claim here: every frame up to the stall is better, and the end ≥ 4x better than
    frame 1 on both axes."""
    m = run_job(setup(job_of(10, mode="feedforward"), sil), sim_driver)
    x, y = rms(m["frames"], "x"), rms(m["frames"], "y")
    assert x[-1] < x[0] / 4 and y[-1] < y[0] / 4, (x, y)
    lr = m["learning"]
    if lr["stopped"]:  # allowed; then it must say why and play the best table
        assert "grew two frames in a row" in lr["stop_reason"]
    else:
        assert np.all(x[1:] <= 1.1 * x[:-1]) and np.all(y[1:] <= 1.1 * y[:-1]), (x, y)


def test_noise_floor_on_the_nominal_tube(nominal_model):
    """On the nominal tube the feedforward leaves only the sensor noise (0.2 nm RMS): learning
    must not make that worse by more than 50 %."""
    nom = load_scanner(CONFIGS / "scanner-nominal.yaml")
    m = run_job(setup(job_of(10, mode="feedforward"), nom), sim_driver)
    x, y = rms(m["frames"], "x"), rms(m["frames"], "y")
    assert x[0] < 0.3e-9 and y[0] < 0.3e-9  # the floor itself: feedforward alone
    assert np.all(x <= 1.5 * x[0]) and np.all(y <= 1.5 * y[0]), (x, y)


def test_error_growing_twice_goes_back_to_the_best_table(sil, nominal_model, tmp_path):
    """A learning model 10 % off, with Q given no uncertainty to allow for and the full gain: the
    law diverges, the rules stop it (the per-axis factor at once: a frame 6x worse on x than the
    one before, never learned from) and the remaining frames replay the best table."""
    from scanctl.feedback.design import scaled_model

    path = scaled_model(nominal_model, 0.10).save(tmp_path / "wrong.npz")
    m = run_job(setup(job_of(7, model=str(path), uncertainty=0.0, gain=1.0), sil), sim_driver)
    rows, lr = m["frames"], m["learning"]
    assert lr["stopped"] and not lr["active"], lr
    assert "worse than frame" in lr["stop_reason"] or "grew two frames in a row" in lr["stop_reason"]
    assert "back to the table of frame" in lr["stop_reason"]
    k = next(i for i, r in enumerate(rows) if r["learning"] == "stopped")
    best = min(rms(rows[:k + 1], "x") ** 2 + rms(rows[:k + 1], "y") ** 2)
    after = rms(rows[k + 1:], "x") ** 2 + rms(rows[k + 1:], "y") ** 2
    assert len(after) >= 2 and all(r["learning"] == "off" for r in rows[k + 1:])
    # the best table replayed: within the noise of its first play (5 % in RMS, ~10 % in power)
    assert np.all(after <= 1.1 * best), (after, best)


# ----- the parts ---------------------------------------------------------------------------------

def test_limit_table_keeps_range_and_slew():
    rng = np.random.default_rng(3)
    u = np.cumsum(rng.standard_normal((2000, 2)) * 2.0, axis=0)  # wanders past ±30 V, steps up to ~8 V
    out, n = limit_table(u, 30.0, 1.5)
    assert np.abs(out).max() <= 30.0 and np.abs(np.diff(out, axis=0)).max() <= 1.5 + 1e-12
    assert n == int((out != u).sum()) > 0
    inside = np.repeat(np.linspace(-29.0, 29.0, 2000)[:, None], 2, axis=1)  # within both limits
    same, n_inside = limit_table(inside, 30.0, 1.5)
    assert n_inside == 0 and np.array_equal(same, inside)


def test_the_rule_needs_two_growths_in_a_row_beyond_the_tolerance(nominal_model):
    law = build_law(nominal_model, None, 2e-5, 64, gain=0.5, cutoff_hz=5e3, order=4, uncertainty=0.0)
    u0, r0 = np.zeros((64, 2)), np.zeros((64, 2))
    fl = FrameLearner(law, u0, r0, 150.0, 40.0, growth_tolerance=0.05)
    w = np.full((64, 2), 1e-9)
    seen = [fl.observe(k + 1, w, s)["learning"] for k, s in enumerate([3.0, 2.0, 2.08, 2.0, 2.2, 2.5])]
    # 2.0 -> 2.08 is within 5 %: no growth; 2.0 -> 2.2 -> 2.5 grows twice: stop after frame 6
    assert seen == ["updated"] * 5 + ["stopped"]
    assert fl.best.frame == 2 and fl.stop_reason and "frame 2" in fl.stop_reason
    assert fl.observe(7, w, 9.0)["learning"] == "off"


def test_the_law_inverts_the_learning_model_where_q_passes(nominal_model):
    """``δu = P_l⁻¹ δr``: the learning model driven by ``δu`` gives back ``δr`` (the consistent
    pair), to the accuracy of the zero-padded FFT (a smooth pulse well inside the frame)."""
    from plant_sim.zoh import simulate

    Ts, n = 2e-5, 3000
    m = nominal_model
    law = build_law(m, None, Ts, n, gain=1.0, cutoff_hz=8e3, order=8, uncertainty=0.0)
    t = np.arange(n) * Ts
    dr = np.zeros((n, 2))
    dr[:, 0] = 1e-9 * np.exp(-(((t - 0.03) / 1e-3) ** 2))
    du = law.feedforward(dr)
    w = simulate(m, du, Ts)
    assert np.abs(w[:, 0] - dr[:, 0]).max() < 0.02 * 1e-9  # 2 % of the pulse


# ----- start tables, the CLI ---------------------------------------------------------------------

def test_a_run_starts_from_its_learned_table(sil, ilc_2dof, tmp_path):
    """The learned table of one run (saved in its results folder) is the next run's start."""
    s = setup(job_of(3, lines=None), sil)
    table, _ = plan_job(s)
    m1 = Run(s, results_dir=tmp_path / "a").run(table)
    learned = load_table(tmp_path / "a" / LEARNED_TABLE)
    assert learned.meta["learning"]["best_frame"] == m1["learning"]["best_frame"]
    m2 = Run(setup(job_of(1), sil), start_table=learned).run(table)
    best = m1["frames"][m1["learning"]["best_frame"] - 1]
    # frame 1 of the second run plays the first run's best table (other noise: within 10 %)
    assert m2["frames"][0]["rms_x_m"] <= 1.1 * best["rms_x_m"] < m1["frames"][0]["rms_x_m"] / 3
    assert m2["learning"]["started_from_table"]


def scanctl(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess:
    return subprocess.run([PY, "-m", "scanctl.cli", *args], capture_output=True, text=True, timeout=timeout)


def test_a_bad_start_table_is_refused_naming_the_flag(sil, tmp_path):
    short = setup(job_of(1, lines=2), sil)
    table, _ = plan_job(short)
    table.save(tmp_path / "short.npz")
    job = tmp_path / "job.yaml"
    job.write_text(yaml.safe_dump(job_of(2).to_dict()))
    for bad, says in ((tmp_path / "short.npz", "samples"), (tmp_path / "none.npz", "no table file")):
        r = scanctl("run", str(job), "--backend", "sim", "--json", "--results", str(tmp_path / "r"),
                    "--start-table", str(bad))
        assert r.returncode == 2, r.stderr
        out = json.loads(r.stdout)
        assert out["field"] == "--start-table" and says in out["error"], out
        assert "Traceback" not in r.stderr
    assert not (tmp_path / "r").exists()  # refused before anything ran


def test_ctrl_c_between_frames_stops_the_job_ramped_and_keeps_what_it_learned(sil, tmp_path):
    """Ctrl-C while the next frame's driver opens (with a plant process, most of a frame's wall
    time) is no traceback: that frame stops at once, interrupted, and the frames so far, their
    metrics and the learned table are saved."""
    import os
    import signal

    calls = []

    def factory(s, Ts):
        calls.append(1)
        if len(calls) == 2:  # opening frame 2's driver
            os.kill(os.getpid(), signal.SIGINT)
        return sim_driver(s, Ts)

    s = setup(job_of(4, lines=2), sil)
    table, _ = plan_job(s)
    m = Run(s, factory, tmp_path / "r").run(table)
    assert [r["reason"] for r in m["frames"]] == ["done", "interrupted"] and len(calls) == 2
    assert m["reason"] == "interrupted" and m["ticks"] <= 1  # stopped before a command was written
    assert (tmp_path / "r" / LEARNED_TABLE).is_file() and (tmp_path / "r" / "metrics.json").is_file()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # given back


def test_the_stored_table_is_the_one_the_best_frame_played(sil, tmp_path):
    """What a learning job keeps (``learned_table.npz``: ``--start-table`` and the daemon's next
    identical job start from it) is the table the frame ``best_frame`` names *played*, also when
    Ctrl-C comes between two frames: the table learned after the last finished frame was never
    played, and is not kept."""
    import os
    import signal

    played: list[np.ndarray] = []
    s = setup(job_of(4, lines=2), sil)
    table, _ = plan_job(s)

    def on_frame(row):
        if row["frame"] == 2:  # between frames 2 and 3, while frame 3's tables are learned
            os.kill(os.getpid(), signal.SIGINT)

    hooks = RunHooks(on_loop=lambda lp: played.append(lp.u_ff.copy()), on_frame=on_frame)
    m = Run(s, results_dir=tmp_path / "r", hooks=hooks).run(table)
    assert [r["reason"] for r in m["frames"]] == ["done", "done", "interrupted"]
    best = m["learning"]["best_frame"]
    scores = [np.hypot(r["rms_x_m"], r["rms_y_m"]) for r in m["frames"][:2]]
    assert best == 1 + int(np.argmin(scores))  # the best of the frames that finished
    learned = load_table(tmp_path / "r" / LEARNED_TABLE)
    assert learned.meta["learning"]["best_frame"] == best
    assert np.array_equal(learned.u_ff, played[best - 1])  # exactly what that frame played
    assert not np.array_equal(learned.u_ff, played[2])  # not frame 3's, learned but never played
    # the daemon stores that file as the next identical job's start (TableStore), unchanged
    stored = TableStore(tmp_path / "learned")
    stored.save("tube0", learned, s.job.hash())
    assert np.array_equal(stored.load("tube0", table, s.job.hash()).u_ff, played[best - 1])


def test_every_frame_measures_with_its_own_sensor_noise(sil):
    """Frame ``k`` measures with noise seed ``seed + k``, as a real sensor's noise is never the
    same twice: without learning every frame plays the same table from the same rest, so two
    frames' measurements differ by the noise alone, sqrt(2) x the sensor's RMS per sample
    (0.2 nm; the 95 pm ADC step adds 27 pm RMS). One seed for all would make them equal, and
    let learning learn the noise."""
    raw = json.loads(json.dumps(RASTER))
    raw["scan"].update(frames=3, lines=2)
    raw["control"]["mode"] = "feedforward"
    loops = []
    m = run_job(setup(parse_job(raw), sil), sim_driver, on_loop=loops.append)
    assert [r["reason"] for r in m["frames"]] == ["done"] * 3
    N = m["ticks_planned"]
    w = [lp.rec.w[:N] for lp in loops]
    sigma = np.hypot(sil.sensor.noise_m, 2 * sil.sensor.adc_range_m / 2**sil.sensor.adc_bits / np.sqrt(12))
    for a, b in ((0, 1), (1, 2), (0, 2)):
        d = w[a] - w[b]
        rms_d = np.sqrt(np.mean(d**2, axis=0))
        assert np.all(rms_d > 0.7 * np.sqrt(2) * sigma) and np.all(rms_d < 1.4 * np.sqrt(2) * sigma), rms_d
    assert len({r["seed"] for r in m["frames"]}) == 3


def test_what_the_inverse_adds_is_limited_again(sil, tmp_path, monkeypatch):
    """The learned table is clipped to the amplifier, then played through the hysteresis inverse,
    which may reach further (its slope up to 1/p_0 on a fresh branch): what is played is limited
    again. A stand-in inverse that triples the table shows it."""
    import scanctl.runtime.frames as frames
    import scanctl.runtime.prepare as prepare

    monkeypatch.setattr(prepare, "compensates", lambda model: True)
    monkeypatch.setattr(frames, "inverse", lambda u, model, rate_hz, amp_gain: 3.0 * u)
    s = setup(job_of(1, lines=2), sil)
    table, _ = plan_job(s)
    m = Run(s, results_dir=tmp_path / "r").run(table)
    assert m["hysteresis_inverse"]
    with np.load(tmp_path / "r" / "run.npz") as z:
        u_ff = z["u_ff"]
    limit, step = sil.command_limit_v, sil.slew_v_per_s / s.dac.amp_gain / s.job.control.rate_hz
    assert 3.0 * np.abs(table.u_ff).max() > limit  # the stand-in does reach past the range
    assert np.abs(u_ff).max() <= limit + 1e-9 and np.abs(np.diff(u_ff, axis=0)).max() <= step * (1 + 1e-9)


def test_a_start_table_for_another_amplifier_or_loop_is_refused(sil):
    """A table commands the DAC: learned at another amp_gain its volts reach the tube scaled, and
    learned in another control mode it is that loop's correction. Both are refused."""
    from scanctl.learning.store import check_start_table

    table, _ = plan_job(setup(job_of(1, lines=2), sil))
    learned = replace(table, meta={**table.meta, "learning": {"best_frame": 3}})
    check_start_table(learned, table, "--start-table")  # the same job: accepted
    for meta, says in (({"amp_gain": 15.0}, "amplifier of gain"), ({"mode": "feedforward"}, "control.mode")):
        other = replace(learned, meta={**learned.meta, **meta})
        with pytest.raises(ConfigError) as exc:
            check_start_table(other, table, "--start-table")
        assert exc.value.field == "--start-table" and says in exc.value.reason


def test_a_compensating_design_model_has_its_own_hash(sil):
    """A table (or learned table) planned without the hysteresis compensator is not one planned
    with it: the model hash says which (a linear model keeps its FE cache identity)."""
    from plant_sim.hysteresis import Creep
    from scanctl.planning.planner import model_hash

    d = sil.design_model()
    creeping = d.with_nonlinearity(None, Creep(np.array([0.1, 1.0]), np.full((2, 2), 0.01)))
    assert model_hash(d) == d.meta["config_hash"]
    assert model_hash(creeping).startswith(model_hash(d) + "+") and model_hash(creeping) != model_hash(d)


@pytest.mark.parametrize("learning, field", [
    ({"mode": "ilc", "gain": 0}, "learning.gain"),
    ({"mode": "ilc", "q_cutoff_hz": 30000}, "learning.q_cutoff_hz"),
    ({"mode": "ilc", "model": "tube.yaml"}, "learning.model"),
    ({"mode": "often"}, "learning.mode"),
    ({"mode": "ilc", "speed": 2}, "learning.speed"),
])
def test_bad_learning_sections_name_the_field(learning, field):
    raw = json.loads(json.dumps(RASTER))
    raw["learning"] = learning
    with pytest.raises(ConfigError) as e:
        parse_job(raw)
    assert e.value.field == field


def test_learning_in_a_mode_without_a_feedforward_table_is_refused(sil):
    s = setup(replace(job_of(2), control=replace(job_of(2).control, mode="feedback")), sil)
    table, _ = plan_job(s)
    with pytest.raises(ConfigError) as e:
        Run(s).run(table)
    assert e.value.field == "learning.mode"


def test_frames_field_is_checked():
    raw = json.loads(json.dumps(RASTER))
    raw["scan"]["frames"] = 0
    with pytest.raises(ConfigError) as e:
        parse_job(raw)
    assert e.value.field == "scan.frames"


def test_reset_does_not_change_the_job_hash():
    assert job_of(10, reset=True).hash() == job_of(10).hash() != job_of(9).hash()


def test_telemetry_has_a_series_over_frames(sil, tmp_path):
    from rerun.chunk import RrdReader

    from scanctl.runtime.telemetry import RerunTelemetry

    s = setup(job_of(2, lines=2), sil)
    tel = RerunTelemetry(tmp_path / "run.rrd", design=s.design)
    m = run_job(s, sim_driver, telemetry=tel)
    del tel
    paths = {}
    for ch in RrdReader(str(tmp_path / "run.rrd")).stream():
        paths[ch.entity_path] = paths.get(ch.entity_path, 0) + ch.num_rows
    assert paths.get("/frames/x", 0) >= len(m["frames"]) == 2
    assert paths.get("/x/error", 0) >= 2 * m["ticks"]  # both frames on the time line


# ----- the same numbers through the Zenoh SIL and the daemon ----------------------------------------

def test_zenoh_sil_gives_the_in_process_numbers(sil, tmp_path):
    """Three frames of a 4-line raster through the embedded Zenoh plant (a plant process per
    frame) against the in-process plant: every frame's numbers and the last frame's trajectories
    to the last bit (lockstep is deterministic; 10 frames of the paper raster, measured: the
    same, 32 s)."""
    job = tmp_path / "job.yaml"
    job.write_text(yaml.safe_dump(job_of(3, lines=4).to_dict()))
    r = scanctl("run", str(job), "--backend", "zenoh", "--json", "--results", str(tmp_path / "z"))
    assert r.returncode == 0, r.stderr
    z = json.loads(r.stdout)
    s = run_job(setup(job_of(3, lines=4), sil), sim_driver, results_dir=tmp_path / "s")
    assert z["frames"] == s["frames"]
    with np.load(tmp_path / "z" / "run.npz") as a, np.load(tmp_path / "s" / "run.npz") as b:
        assert np.array_equal(a["w"], b["w"]) and np.array_equal(a["u"], b["u"])
    assert (tmp_path / "z" / LEARNED_TABLE).exists()
    assert "frame 3/3" in r.stderr  # progress per frame on stderr


def test_daemon_runs_frames_like_in_process_and_starts_the_next_job_from_the_stored_table(sil, tmp_path):
    from test_daemon import DaemonProcess, Events, on_a_free_port, until, wait_for

    from scanctl.service.client import Client

    job = job_of(10, lines=4)
    d = on_a_free_port(lambda port: DaemonProcess(tmp_path / "results", port=port))
    c = Client("tube0", d.endpoint)
    try:
        ev = Events(c)
        ok, body = c.submit(job.to_dict())
        assert ok, body
        rec = wait_for(c, body["job_id"], timeout=300)
        assert rec["state"] == "done", rec
        local = run_job(setup(job, sil), sim_driver)
        assert rec["metrics"]["frames"] == local["frames"]  # to the last digit
        until(lambda: len([e for e in ev.got if e["job_id"] == body["job_id"] and "frame" in e]) == 10, 10,
              "an event per frame")
        stored = TableStore(tmp_path / "results" / "learned")
        start = stored.load("tube0", plan_job(setup(job, sil))[0], job.hash())
        assert start is not None
        # the next identical job starts from it; in process with that start table: the same numbers
        ok, body2 = c.submit(job.to_dict())
        rec2 = wait_for(c, body2["job_id"], timeout=300)
        s = setup(job, sil)
        again = Run(s, start_table=start).run(plan_job(s)[0])
        assert rec2["metrics"]["frames"] == again["frames"]
        assert rec2["metrics"]["frames"][0]["rms_x_m"] < local["frames"][0]["rms_x_m"] / 3
        # learning.reset: true starts over from the planned table
        raw = job.to_dict()
        raw["learning"]["reset"] = True
        ok, body3 = c.submit(raw)
        rec3 = wait_for(c, body3["job_id"], timeout=300)
        assert rec3["metrics"]["frames"] == local["frames"]
        ev.sub.undeclare()
    finally:
        c.close()
        d.stop()


def test_the_default_q_cutoff_follows_the_rate():
    """No cutoff given: 0.24 × the control rate (12 kHz at 50 kHz), below Nyquist at any rate."""
    raw = json.loads(json.dumps(RASTER))
    raw["control"]["rate_hz"] = 20000
    raw["learning"] = {"mode": "ilc"}
    assert parse_job(raw).learning.cutoff_hz(20000) == pytest.approx(4800)
    assert job_of(2).learning.cutoff_hz(50000) == pytest.approx(12000)


def test_an_identified_learning_model_lets_feedforward_ilc_converge(sil, tmp_path):
    """With the model ``scanctl identify`` measured on the plant (through the driver, not the plant
    model: first pair within 0.05 %), Q need allow for only 0.5 %: feedforward + ILC, no feedback,
    then learns the resonance band too. Measured: 117 / 203 nm to 0.34 / 0.48 nm in 10 frames
    (with the design model and 4 %: it stalls at 7.5 / 27 nm). Claim: ≤ 2 nm by frame 10, and
    from frame 2 on every frame better than the one before."""
    out = tmp_path / "identified.npz"
    r = scanctl("identify", "--backend", "sim", "-o", str(out), "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    m = run_job(setup(job_of(10, mode="feedforward", model=str(out), uncertainty=0.005), sil), sim_driver)
    x, y = rms(m["frames"], "x"), rms(m["frames"], "y")
    assert x[-1] <= 2e-9 and y[-1] <= 2e-9, (x, y)
    assert np.all(x[1:] < x[:-1]) and np.all(y[1:] < y[:-1]), (x, y)


# ----- supervised learning: per axis, clamped frames, the outcome at the top ------------------------

def _learner(nominal_model, **kw):
    law = build_law(nominal_model, None, 2e-5, 64, gain=0.5, cutoff_hz=5e3, order=4, uncertainty=0.0)
    return FrameLearner(law, np.zeros((64, 2)), np.zeros((64, 2)), 150.0, 40.0, growth_tolerance=0.05, **kw)


def test_the_per_axis_rule_fires_where_one_axis_grows_and_the_other_shrinks(nominal_model):
    """x 2 -> 3.5 nm (1.75x, beyond the factor 1.5) while y 2 -> 1 nm: the combined score falls
    (2.83 -> 3.64 is a growth of 29 %, once: the old two-in-a-row rule waits), the per-axis rule
    stops at once, frame 3 never learned from, frame 2's table replayed."""
    fl = _learner(nominal_model)
    w = np.full((64, 2), 1e-9)
    seen = [fl.observe(k + 1, w, s)["learning"] for k, s in enumerate([(3.0, 3.0), (2.0, 2.0), (3.5, 1.0)])]
    assert seen == ["updated", "updated", "stopped"]
    assert "1.75x worse than frame 2 on x" in fl.stop_reason and fl.best.frame == 2
    assert fl.summary()["learned_from"] == [1, 2]
    assert fl.observe(4, w, (1.0, 1.0))["learning"] == "off"


def test_a_slow_growth_of_one_axis_stops_learning_over_three_frames(nominal_model):
    """x grows 10 % a frame (within the factor, beyond the 5 % tolerance) while y shrinks faster:
    the combined score falls every frame, the per-axis rule stops at the third."""
    fl = _learner(nominal_model)
    w = np.full((64, 2), 1e-9)
    scores = [(1.0, 1.0), (1.1, 0.8), (1.21, 0.5)]
    assert np.all(np.diff([np.hypot(*s) for s in scores]) < 0)  # what the combined rule saw
    seen = [fl.observe(k + 1, w, s)["learning"] for k, s in enumerate(scores)]
    assert seen == ["updated", "updated", "stopped"]
    assert "on x grew two frames in a row" in fl.stop_reason


def test_a_frame_that_clamped_stops_learning_at_once_and_is_never_learned_from(nominal_model):
    fl = _learner(nominal_model)
    w = np.full((64, 2), 1e-9)
    assert fl.observe(1, w, (2.0, 2.0))["learning"] == "updated"
    assert fl.observe(2, w, (1.0, 1.0), clamped=434)["learning"] == "stopped"  # better, but clamped
    assert fl.best.frame == 1 and "frame 2 clamped 434 commands" in fl.stop_reason
    assert fl.summary()["learned_from"] == [1]


def test_a_learning_job_with_a_saturating_frame_exits_non_zero_naming_it(sil, capsys):
    """The amplifier's range drops to 90 % of the table's peak for frame 2 only (what a
    fold-back would do): frame 2 clamps, learning stops there, and the job's top level says
    saturated, frame 2, exit 4 — though its last frame is clean."""
    from scanctl.cli.run import exit_code

    job = job_of(4, mode="feedforward")
    s = setup(job, sil)
    table, plan_s = plan_job(s)
    calls = []

    def factory(s_k, Ts):
        d = sim_driver(s_k, Ts)
        calls.append(d)
        if len(calls) == 2:
            d.limit_v = 0.9 * float(np.abs(table.u_ff).max())
        return d

    m = Run(s, factory).run(table, plan_s)
    rows = m["frames"]
    assert rows[1]["saturated"] and not rows[-1]["saturated"] and m["clamps"] == 0
    assert m["saturated"] and m["saturated_frames"] == [2] and m["outcome"] == "saturated"
    assert m["worst_frame"] == 2 and m["exit_code"] == 4
    assert m["learning"]["stopped"] and "frame 2 clamped" in m["learning"]["stop_reason"]
    assert 2 not in m["learning"]["learned_from"] and m["learning"]["best_frame"] != 2
    assert exit_code(m) == 4 and "in frame 2" in capsys.readouterr().err


def test_the_supervisor_never_fires_on_learning_frames(ilc_2dof):
    """The ten learning frames of the paper raster (2dof, the SIL tube): every frame done, none
    stopped; every frame but the last learned from. Counted false alarms: 0 of 10."""
    rows = ilc_2dof["frames"]
    assert len(rows) == 10 and all(r["supervisor"] is None and r["state"] == "stopped" for r in rows)
    assert ilc_2dof["outcome"] == "done" and ilc_2dof["exit_code"] == 0
    assert ilc_2dof["learning"]["learned_from"] == list(range(1, 10))
