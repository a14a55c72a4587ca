"""Learning under real time: a frame the loop's lateness disturbed is never learned from.

A command that reaches the tube late leaves the one before it there longer: the frame measures a
kick of the loop's timing that no other frame repeats. The learning model predicts the kick from
every tick's lateness (``IlcLaw.timing_kick``); a frame is late when the kick raised its RMS error
beyond ``growth_tolerance`` (without a prediction: when a tick was later than one period), or when
a realtime plant process published samples late. The learner never learns from a late frame,
never judges it (worse / growth rules) nor the next frame against it, never keeps it as the best,
and plays it again with the same tables up to ``learning.late_retries`` times in the job; the
next late frame stops learning.

No real-time run here: the unit tests mark frames late by hand, and the job tests inject the late
tick deterministically in lockstep (the commands delivered late, the recording and the lateness
as the realtime loop leaves them, the supervisor told).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from plant_sim.schema import ConfigError
from scanctl.config.job import parse_job
from scanctl.config.scanner import load_scanner
from scanctl.learning import FrameLearner, build_law
from scanctl.runtime.frames import late_ticks, plant_late_samples
from scanctl.runtime.loop import ControlLoop
from scanctl.runtime.run import Run, plan_job, setup, sim_driver

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
ILC = yaml.safe_load((CONFIGS / "jobs" / "paper-raster-ilc.yaml").read_text())
W = np.full((64, 2), 1e-9)


def _learner(nominal_model, **kw) -> FrameLearner:
    law = build_law(nominal_model, None, 2e-5, 64, gain=0.5, cutoff_hz=5e3, order=4, uncertainty=0.0)
    return FrameLearner(law, np.zeros((64, 2)), np.zeros((64, 2)), 150.0, 40.0, growth_tolerance=0.05, **kw)


# ----- the learner ----------------------------------------------------------------------------------

def test_a_late_frame_is_not_learned_from_not_judged_and_played_again(nominal_model):
    """Frame 2 is late and 5x worse (the worse rule would stop learning if it judged it): it is
    retried, its tables unchanged, not learned from, not the best; frame 3 (its replay, 1.9 nm) is
    judged against frame 1 (2 nm), not against the late frame."""
    fl = _learner(nominal_model)
    assert fl.observe(1, W, (2.0e-9, 2.0e-9))["learning"] == "updated"
    u, r = (a.copy() for a in fl.tables())
    assert fl.observe(2, W * 5, (10e-9, 10e-9), late_ticks=3, late_max_s=50e-6)["learning"] == "retried"
    np.testing.assert_array_equal(fl.tables()[0], u)  # played again with the same tables
    np.testing.assert_array_equal(fl.tables()[1], r)
    assert fl.learned_from == [1] and fl.best.frame == 1 and fl.judged == [1] and fl.stop_reason is None
    assert fl.observe(3, W, (1.9e-9, 1.9e-9))["learning"] == "updated"
    sm = fl.summary()
    assert sm["learned_from"] == [1, 3] and sm["retries"] == 1 and sm["retried_frames"] == [2]
    assert sm["late_frames"] == [2] and not sm["stopped"]


def test_a_lucky_late_frame_is_never_the_best_nor_the_frame_before(nominal_model):
    """A late frame that scored better (0.5 nm) is not the best, and the next frame (1 nm: 2x the
    late one, beyond the factor 1.5) is not judged worse than it: it is compared with frame 1."""
    fl = _learner(nominal_model)
    fl.observe(1, W, (1.2e-9, 1.2e-9))
    assert fl.observe(2, W, (0.5e-9, 0.5e-9), late_ticks=1, late_max_s=30e-6)["learning"] == "retried"
    assert fl.best.frame == 1
    assert fl.observe(3, W, (1.0e-9, 1.0e-9))["learning"] == "updated"
    assert fl.best.frame == 3 and fl.stop_reason is None


def test_late_frames_past_the_retries_stop_learning_back_to_the_best_table(nominal_model):
    """``late_retries: 2``: the first two late frames are played again; the third stops learning,
    naming its late ticks and the setting, back to the best table (frame 1's), never the best."""
    fl = _learner(nominal_model, late_retries=2)
    fl.observe(1, W, (2.0e-9, 2.0e-9))
    best_u = fl.best.u_ff.copy()
    fl.observe(2, W, (1.0e-9, 1.0e-9))  # updated: the tables change
    seen = [fl.observe(k, W, (0.1e-9, 0.1e-9), late_ticks=4, late_max_s=61.5e-6)["learning"]
            for k in (3, 4, 5)]
    assert seen == ["retried", "retried", "stopped"]
    why = fl.stop_reason
    assert "frame 5 had 4 ticks later than one period (the latest 61.5 µs late)" in why, why
    assert "learning.late_retries: 2" in why and "back to the table of frame 2" in why, why
    assert fl.best.frame == 2 and not fl.learning and fl.learned_from == [1, 2]
    np.testing.assert_array_equal(fl.tables()[0], fl.best.u_ff)
    assert not np.array_equal(best_u, fl.best.u_ff)
    # after the stop: a late frame is still never the best, the learner plays the best table
    assert fl.observe(6, W, (0.01e-9, 0.01e-9), late_ticks=1)["learning"] == "off" and fl.best.frame == 2
    assert fl.summary()["late_frames"] == [3, 4, 5, 6] and fl.summary()["retries"] == 2


def test_no_retries_stops_learning_at_the_first_late_frame(nominal_model):
    fl = _learner(nominal_model, late_retries=0)
    fl.observe(1, W, (2.0e-9, 2.0e-9))
    assert fl.observe(2, W, (1.0e-9, 1.0e-9), late_ticks=1, late_max_s=25e-6)["learning"] == "stopped"
    assert "frame 2 had 1 tick later than one period" in fl.stop_reason and fl.best.frame == 1


def test_a_late_frame_that_clamped_stops_learning_as_any_clamped_frame(nominal_model):
    """The amplifier's limit comes first: a clamped frame is not played again, late or not."""
    fl = _learner(nominal_model)
    fl.observe(1, W, (2.0e-9, 2.0e-9))
    assert fl.observe(2, W, (1.0e-9, 1.0e-9), clamped=12, late_ticks=2)["learning"] == "stopped"
    assert "frame 2 clamped 12 commands" in fl.stop_reason and fl.best.frame == 1 and fl.retried == []


def test_a_late_last_frame_is_played_again_so_the_job_ends_on_a_clean_one(nominal_model):
    fl = _learner(nominal_model)
    fl.observe(1, W, (2.0e-9, 2.0e-9))
    assert fl.observe(2, W, (1.0e-9, 1.0e-9), last=True, late_ticks=2)["learning"] == "retried"
    assert fl.observe(3, W, (1.0e-9, 1.0e-9), last=True)["learning"] == "done" and fl.best.frame == 3


def test_without_learning_a_late_frame_is_only_never_the_best(nominal_model):
    fl = FrameLearner(None, np.zeros((64, 2)), np.zeros((64, 2)), 150.0, 40.0, growth_tolerance=0.05)
    fl.observe(1, W, (2.0e-9, 2.0e-9))
    assert fl.observe(2, W, (1.0e-9, 1.0e-9), late_ticks=1)["learning"] == "off" and fl.best.frame == 1
    assert fl.retried == []


def test_the_growth_rule_skips_a_late_frame_and_names_the_frames_it_judged(nominal_model):
    """x grows 10 % a frame over frames 1, 2, 4 (frame 3 late in between): the growth rule sees
    three judged frames in a row and names them."""
    fl = _learner(nominal_model)
    fl.observe(1, W, (1.0e-9, 1.0e-9))
    fl.observe(2, W, (1.1e-9, 0.8e-9))
    fl.observe(3, W, (0.2e-9, 0.2e-9), late_ticks=1)
    assert fl.observe(4, W, (1.21e-9, 0.5e-9))["learning"] == "stopped"
    assert "grew two frames in a row" in fl.stop_reason and "frames 1, 2, 4" in fl.stop_reason


def test_a_kick_within_the_growth_tolerance_is_learned_from_and_beyond_it_is_not(nominal_model):
    """With the learning model's prediction of the kick: the frame is late when the kick raised its
    RMS error beyond the growth tolerance (5 %: a kick over sqrt(1 − 1/1.05²) = 0.305 of the RMS),
    late ticks or not; a late tick whose kick is nothing (the commands did not move) is not."""
    fl = _learner(nominal_model)
    fl.observe(1, W, (2.0e-9, 2.0e-9))
    assert fl.observe(2, W, (1.0e-9, 1.0e-9), late_ticks=2, late_max_s=45e-6,
                      kick_m=(0.0, 0.0))["learning"] == "updated"
    assert fl.observe(3, W, (1.0e-9, 1.0e-9), kick_m=(0.1e-9, 0.29e-9))["learning"] == "updated"
    assert fl.observe(4, W, (1.0e-9, 1.0e-9), kick_m=(0.1e-9, 0.32e-9))["learning"] == "retried"
    assert fl.late_frames == [4] and fl.learned_from == [1, 2, 3]
    assert "frame 4's lateness (0 ticks later than one period" in fl.late_why
    assert "kicked it by 0.100 / 0.320 nm RMS" in fl.late_why


def test_the_timing_kick_is_zero_on_time_linear_in_the_lateness_and_lags(nominal_model):
    """``IlcLaw.timing_kick``: nothing in lockstep or where the commands hold still; twice the
    lateness, twice the kick; a step up that arrives late leaves the output below (a lag first)."""
    Ts, n = 2e-5, 64
    law = build_law(nominal_model, None, Ts, n, gain=0.5, cutoff_hz=5e3, order=4, uncertainty=0.0)
    u = np.zeros((n, 2))
    u[10:, 1] = 1.0  # a 1 V step on y at tick 10
    lat = np.zeros(n)
    assert np.all(law.timing_kick(u, lat, Ts) == 0.0)
    lat[30] = 3 * Ts  # late where the command holds still
    assert np.all(law.timing_kick(u, lat, Ts) == 0.0)
    lat[:] = 0.0
    lat[10] = 0.5 * Ts
    k1 = law.timing_kick(u, lat, Ts)
    lat[10] = Ts
    k2 = law.timing_kick(u, lat, Ts)
    np.testing.assert_allclose(k2, 2 * k1, rtol=1e-12, atol=1e-30)
    assert np.all(k1[:, 0] == 0.0) and k1[:, 1].min() < 0 and abs(k1[:, 1].min()) > abs(k1[:, 1].max())


def test_late_means_later_than_one_period():
    """The overrun policy's count: a tick exactly one period late is not counted, one past it is."""
    Ts = 20e-6
    lat = np.array([0.0, 5e-6, Ts, Ts * 1.0001, 3 * Ts, 0.0])
    assert late_ticks(lat, Ts) == (2, 3 * Ts)
    assert late_ticks(np.zeros(10), Ts) == (0, 0.0)  # lockstep: never late


def test_a_frame_whose_plant_process_was_late_is_late_too(nominal_model):
    """The plant process's own late or unpublished samples (its timing counts) make the frame late:
    the loop read an older measurement than its period promised."""
    assert plant_late_samples(None) == 0
    assert plant_late_samples({"samples": 2151, "late": 2, "overruns": 1, "lateness_us": {}}) == 3
    fl = _learner(nominal_model, late_retries=1)
    fl.observe(1, W, (2.0e-9, 2.0e-9))
    assert fl.observe(2, W, (1.0e-9, 1.0e-9), plant_late=3)["learning"] == "retried"
    assert fl.observe(3, W, (1.0e-9, 1.0e-9), late_ticks=1, plant_late=1)["learning"] == "stopped"
    assert "frame 3 had 1 tick later than one period" in fl.stop_reason
    assert "frame 3 had 1 plant sample published later than one period or never" in fl.stop_reason


def test_late_retries_is_a_checked_setting_that_keeps_the_jobs_hash():
    raw = json.loads(json.dumps(ILC))
    assert parse_job(raw).learning.late_retries == 3
    raw["learning"]["late_retries"] = 3
    assert parse_job(raw).hash() == parse_job(ILC).hash()  # the default: the job's hash from before
    raw["learning"]["late_retries"] = 0
    assert parse_job(raw).learning.late_retries == 0 and parse_job(raw).hash() != parse_job(ILC).hash()
    for bad in (-1, 1.5, "two"):
        raw["learning"]["late_retries"] = bad
        with pytest.raises(ConfigError, match="learning.late_retries"):
            parse_job(raw)


# ----- a job of frames with a late tick injected ------------------------------------------------------

N0, HOLD = 1000, 3  # the late tick: mid-raster (a fast ramp of y), three periods late


class Played(ControlLoop):
    """The loop, keeping the tables it was given (to see what each frame played)."""

    tables: list[np.ndarray]

    def __init__(self, driver, Ts, u_ff, w_ref, *args, **kw):
        Played.tables.append(np.array(u_ff))
        super().__init__(driver, Ts, u_ff, w_ref, *args, **kw)


class LateTick(Played):
    """Tick ``N0`` ``HOLD`` periods late, deterministically in lockstep: the commands of ticks
    ``N0 .. N0 + HOLD − 1`` reach the tube late, so the one before them stays there (the table's
    feedforward held), while the loop computed and sent them (the recording says so: its ``u``
    is the table's), each tick's lateness recorded (``HOLD − j`` periods and a hair: the
    schedule is absolute, so the ticks after a late one are late by a period less each) and the
    supervisor told, as the realtime loop does."""

    def __init__(self, driver, Ts, u_ff, w_ref, *args, **kw):
        Played.tables.append(np.array(u_ff))
        self.planned = np.array(u_ff)
        held = np.array(u_ff)
        held[N0:N0 + HOLD] = held[N0 - 1]
        ControlLoop.__init__(self, driver, Ts, held, w_ref, *args, **kw)

    def run(self, *args, **kw):
        if self.supervisor is not None:
            self.supervisor.late(N0)
        out = super().run(*args, **kw)
        fix = self.planned[N0:N0 + HOLD] - self.u_ff[N0:N0 + HOLD]  # what the loop sent, not what arrived
        self.rec.u[N0:N0 + HOLD] += fix
        self.rec.u_ff[N0:N0 + HOLD] += fix
        self.rec.lateness[N0:N0 + HOLD] = (HOLD - np.arange(HOLD) + 0.01) * self.Ts
        out.overruns += HOLD
        return out


@pytest.fixture(scope="module")
def sil(test_model, nominal_model):
    return load_scanner(CONFIGS / "scanner-sil.yaml")


def _late_job(sil, late_frame: int, frames: int = 5, plant_late: bool = False, **learning):
    """The 10-frame learning job cut to ``frames``, frame ``late_frame`` (as played) late (the
    loop's tick, or with ``plant_late`` the plant process's counts alone)."""
    raw = json.loads(json.dumps(ILC))
    raw["scan"]["frames"] = frames
    raw["learning"].update(learning)
    s = setup(parse_job(raw), sil)
    table, plan_s = plan_job(s)
    Played.tables = []

    def factory(s_k, Ts):
        d = sim_driver(s_k, Ts)
        here = len(Played.tables) + 1 == late_frame
        d.loop_class = LateTick if here and not plant_late else Played
        if here and plant_late:  # what a realtime plant process reports at close
            d.plant_timing = {"samples": 2151, "late": 1, "overruns": 0, "lateness_us": {}}
        return d

    return Run(s, factory).run(table, plan_s)


def _rms(row: dict) -> np.ndarray:
    return np.array([row["rms_x_m"], row["rms_y_m"]])


def test_a_late_frame_in_a_learning_job_is_played_again_and_learning_goes_on(sil):
    """Frame 4 of 5 is three periods late on the fast ramp: the kick makes it more than 1.5x worse
    than frame 3 on y (the worse rule stops learning on it if it judged it: measured 5.07 -> 9.44
    nm); it is played again (frame 5, the same tables), learning goes on, the job plays 6 frames
    for its 5. The learning model's prediction of the kick is what the kick measured: the late
    frame's y error beyond its replay's (the same tables), ``sqrt(9.44² − 2.55²) = 9.09`` nm,
    against 8.90 nm predicted (2 %; the bound 25 % leaves room for the plant 1.6 % off the
    learning model and the pulse's place within its period)."""
    m = _late_job(sil, late_frame=4)
    rows = m["frames"]
    assert [r["frame"] for r in rows] == [1, 2, 3, 4, 5, 6]
    assert [r["late_ticks"] for r in rows] == [0, 0, 0, HOLD, 0, 0]
    assert rows[3]["lateness_max_s"] == (HOLD + 0.01) * 20e-6 and rows[4]["lateness_max_s"] == 0.0
    assert [r["learning"] for r in rows] == ["updated", "updated", "updated", "retried", "updated", "done"]
    assert np.any(_rms(rows[3]) > 1.5 * _rms(rows[2])), (rows[2], rows[3])  # what would have stopped it
    assert all(r["timing_kick_m"] == {"x": 0.0, "y": 0.0} for r in rows if r["frame"] != 4)  # on time
    excess = np.sqrt(rows[3]["rms_y_m"] ** 2 - rows[4]["rms_y_m"] ** 2)
    assert abs(rows[3]["timing_kick_m"]["y"] - excess) < 0.25 * excess, (rows[3]["timing_kick_m"], excess)
    np.testing.assert_array_equal(Played.tables[3], Played.tables[4])  # the replay: the same tables
    assert not np.array_equal(Played.tables[4], Played.tables[5])  # learned from the replay
    lr = m["learning"]
    assert not lr["stopped"] and lr["learned_from"] == [1, 2, 3, 5] and lr["best_frame"] == 6
    assert lr["retries"] == 1 and lr["retried_frames"] == [4] and lr["late_frames"] == [4]
    assert np.all(_rms(rows[5]) < _rms(rows[4])) and np.all(_rms(rows[4]) < _rms(rows[2]))
    assert m["outcome"] == "done" and m["exit_code"] == 0 and m["overruns"] == 0  # the last frame's


def test_a_late_frame_past_the_retries_stops_learning_and_is_never_the_best(sil):
    m = _late_job(sil, late_frame=4, frames=5, late_retries=0)
    rows, lr = m["frames"], m["learning"]
    assert len(rows) == 5 and rows[3]["learning"] == "stopped" and rows[4]["learning"] == "off"
    assert "frame 4's lateness (3 ticks later than one period" in lr["stop_reason"], lr["stop_reason"]
    assert "kicked it by" in lr["stop_reason"] and "learning.late_retries: 0" in lr["stop_reason"]
    assert "back to the table of frame 3" in lr["stop_reason"] and lr["best_frame"] in (3, 5)
    assert lr["learned_from"] == [1, 2, 3] and lr["late_frames"] == [4]
    np.testing.assert_array_equal(Played.tables[4], Played.tables[2])  # frame 3's table, played again


def test_a_frame_whose_plant_process_was_late_is_played_again(sil):
    m = _late_job(sil, late_frame=1, frames=2, plant_late=True)
    rows = m["frames"]
    assert [(r["late_ticks"], r["plant_late_samples"], r["learning"]) for r in rows] == [
        (0, 1, "retried"), (0, 0, "updated"), (0, 0, "done")]
    np.testing.assert_array_equal(Played.tables[0], Played.tables[1])
    assert m["learning"]["learned_from"] == [2] and m["learning"]["retried_frames"] == [1]
