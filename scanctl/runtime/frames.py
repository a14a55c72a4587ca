"""A run's second step: the frames, each one whole run of the loop against a fresh driver.

Every frame: a fresh driver (the plant reset to rest at tick 0; a real scanner's driver waits
for rest), the frame's tables played, the stop ramp from the table's last value (the raster ends
at rest: 0 V, so the ramp holds 0 V), the driver closed — so every frame starts from the same
state and learning sees a repeatable system. Frame ``k`` (from 0) measures with sensor noise
seed ``sensor.seed + k``: the noise of one frame is not the next one's, as on a real sensor (one
seed for all would be noise the law could learn). A frame that does not end ``done`` (cancel,
fault) ends the job. Every frame runs under its supervisor
(:func:`scanctl.runtime.prepare.watchdog`).

In real time every frame's row carries its lateness: ``late_ticks`` (the job's ticks later
than one period, those the overrun policy counts; the stop ramp's come after the measurement),
``lateness_max_s``, ``timing_kick_m`` (what the lateness added to the output, predicted by the
learning model: :func:`timing_kick`) and ``plant_late_samples`` (a realtime plant process's own
late or unpublished samples). A frame the learner finds late
(:class:`scanctl.learning.frames.FrameLearner`) is never learned from and, while learning, is
played again with the same tables (``learning: retried``), up to ``learning.late_retries`` times
in the job. ``scan.frames`` counts the frames that are not replayed, so a job plays
``scan.frames`` plus its retries; every frame played has its row, its number (from 1, in the
order played) and its own seed; the results' arrays are the last frame's.
"""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from plant_sim.schema import ConfigError
from scanctl.learning.safety import limit_table
from scanctl.planning.hysteresis_inverse import inverse
from scanctl.runtime.hooks import RunCancelled, RunHooks, say_progress
from scanctl.runtime.loop import ControlLoop, RunOutcome, State
from scanctl.runtime.prepare import Prepared
from scanctl.runtime.results import tracking_metrics

log = logging.getLogger(__name__)

__all__ = ["Played", "play_frames", "play_loop", "frame_row", "late_ticks", "plant_late_samples",
           "timing_kick", "check_driver"]


@dataclass
class Played:
    """What the frames left: the last frame's outcome and recording, one row per frame played."""

    outcome: RunOutcome
    rec: dict[str, np.ndarray]
    rows: list[dict[str, Any]]


def check_driver(driver, s) -> None:
    """Refuse a driver whose channels disagree with the scanner (range, amplifier gain, units)."""
    bad = driver.info.mismatch(s.scanner.command_limit_v, s.dac.amp_gain)
    if bad is not None:
        raise ConfigError(*bad)


def play_frames(s, p: Prepared, driver_factory, hooks: RunHooks) -> Played:
    """Play the job's ``scan.frames`` frames, and the late ones played again
    (:mod:`the module <scanctl.runtime.frames>`).

    Parameters
    ----------
    s : the run's :class:`scanctl.runtime.run.RunSetup`.
    p : what :func:`scanctl.runtime.prepare.prepare` built.
    driver_factory : ``(setup, Ts) -> Driver``, a fresh driver each frame.
    hooks : the caller's callbacks (:mod:`scanctl.runtime.hooks`).
    """
    frames = s.job.scan.frames
    rows: list[dict[str, Any]] = []
    base = hooks.progress or say_progress()
    offset_s = 0.0
    counted = k = 0  # the frames that count (``scan.frames`` of them), the frames played
    with FrameInterrupt(frames) as ctrl_c:
        while counted < frames:
            if hooks.cancelled():
                raise RunCancelled
            s_k = s if k == 0 else replace(s, sensor=replace(s.sensor, seed=s.sensor.seed + k))
            loop = _open_frame(s, s_k, p, k, driver_factory)
            if ctrl_c.requested:  # Ctrl-C while the frame was being set up: it stops at once, ramped
                loop.interrupt()
            total = frames + k - counted  # the frames the job plays, as far as it knows
            outcome, rec = play_loop(loop, hooks, _job_progress(base, k, total), p.table,
                                     None if k == 0 else offset_s)  # later frames follow on the time line
            offset_s += len(rec["t"]) * p.Ts
            done = outcome.state is State.STOPPED and outcome.reason == "done"
            row = _frame_row(s, p, k, s_k.sensor.seed, outcome, rec, done, counted == frames - 1, total)
            rows.append(row)
            if hooks.on_frame:
                hooks.on_frame(row)
            if not done:
                break
            counted += row.get("learning") != "retried"
            k += 1
    return Played(outcome, rec, rows)


def _open_frame(s, s_k, p: Prepared, k: int, driver_factory) -> ControlLoop:
    """Frame ``k``'s driver (checked against the scanner), tables and supervisor, as an armed loop."""
    driver = driver_factory(s_k, p.Ts)
    check_driver(driver, s)
    u_k, r_k = p.learner.tables()
    sup = p.watch(driver, u_k, r_k)  # the linear tables: what the design model predicts for
    if p.inverted:  # the inverse may reach past what the (clipped) linear table did: limited again
        u_k, clipped = limit_table(inverse(u_k, s.design, s.job.control.rate_hz, s.dac.amp_gain),
                                   p.learner.limit_v, p.learner.max_step_v)
        if clipped:
            log.warning("frame %d: the inverse of the hysteresis/creep reached past the amplifier's "
                        "range or slew: %d samples limited", k + 1, clipped)
    # a driver whose device runs the loop itself brings its own (scanctl.runtime.device.DeviceLoop)
    loop_class = getattr(driver, "loop_class", ControlLoop)
    loop = loop_class(driver, p.Ts, u_k, r_k, p.feedback, p.controller, s.loop, sup, p.axes)
    loop.arm()
    return loop


def play_loop(loop: ControlLoop, hooks: RunHooks, progress: Callable[[int, int], None] | None = None,
              table=None, offset_s: float | None = None) -> tuple[RunOutcome, dict[str, np.ndarray]]:
    """Run one armed loop with the hooks: ``on_loop``, the telemetry, progress and cancel.

    A hook ``on_loop`` that raises closes the driver (nothing was written: the outputs are at 0 V).
    ``cancel()`` is asked at every progress step and cancels the loop (ramped). Returns the
    outcome and the trimmed recording.

    Parameters
    ----------
    loop : the armed loop.
    hooks : the caller's callbacks.
    progress : ``(n, N)`` of this loop (default: ``hooks.progress``).
    table : the planned table (for the telemetry).
    offset_s : where this loop starts on the telemetry's time line (``None``: at 0).
    """
    if hooks.on_loop:
        try:
            hooks.on_loop(loop)
        except BaseException:
            loop.driver.close()  # armed, never written: the outputs are still at 0 V
            raise
    tel = hooks.telemetry
    if tel is not None:
        if offset_s is None:
            tel.start(loop, table)
        else:
            tel.start(loop, table, offset_s=offset_s)
    say = progress or hooks.progress

    def step(n: int, N: int) -> None:
        if say is not None:
            say(n, N)
        if hooks.cancelled():
            loop.cancel()

    try:
        outcome = loop.run(step if (say is not None or hooks.cancel is not None) else None)
    finally:
        if tel is not None:
            tel.stop()
    # a realtime plant process's own lateness and overruns (the driver asked it at close)
    outcome.plant_timing = getattr(getattr(loop, "driver", None), "plant_timing", None)
    return outcome, loop.rec.trimmed()


def _job_progress(base: Callable[[int, int], None], k: int, frames: int) -> Callable[[int, int], None]:
    """Frame ``k``'s progress as the job's, over all frames."""
    if frames == 1:
        return base
    return lambda n, N: base(k * N + n, frames * N)


def _frame_row(s, p: Prepared, k: int, seed: int, outcome: RunOutcome, rec: dict[str, np.ndarray],
               done: bool, last: bool, total: int) -> dict[str, Any]:
    """Frame ``k``'s row (of ``total`` played so far); the learner observes a frame that ended
    ``done`` (``last``: the last one that counts, if it is not played again)."""
    frames = s.job.scan.frames
    table, learner = p.table, p.learner
    tm = tracking_metrics(rec["w"][:outcome.ticks], table.w_des, table.active)
    late, late_max_s = late_ticks(rec["lateness"][:outcome.ticks], p.Ts)
    row = frame_row(k + 1, tm, outcome, seed, late)
    row["lateness_max_s"] = late_max_s
    row["plant_late_samples"] = plant_late = plant_late_samples(outcome.plant_timing)
    kick = timing_kick(learner.law, rec, table, p.Ts) if done else None
    row["timing_kick_m"] = None if kick is None else {"x": kick[0], "y": kick[1]}
    if done and tm["rms_error_m"]["x"] is not None:
        rms = (tm["rms_error_m"]["x"], tm["rms_error_m"]["y"])
        row.update(learner.observe(k + 1, rec["w"][:table.t.size], rms, last=last, clamped=outcome.clamps,
                                   late_ticks=late, late_max_s=late_max_s, plant_late=plant_late,
                                   kick_m=kick))
    if frames > 1 and not done:
        log.info("frame %d/%d: %s %s", k + 1, total, outcome.state.value, outcome.reason)
    elif frames > 1:
        log.info("frame %d/%d: RMS x %.3f nm, y %.3f nm; max x %.3f nm, y %.3f nm%s", k + 1, total,
                 *(1e9 * (row[key] or 0.0) for key in ("rms_x_m", "rms_y_m", "max_x_m", "max_y_m")),
                 f" ({row['learning']})" if "learning" in row else "")
    if learner.late_frames and learner.late_frames[-1] == k + 1:
        log.warning("frame %d: %s: %s", k + 1, learner.late_why, _late_verdict(row["learning"], learner))
    if learner.stop_reason and row.get("learning") == "stopped":
        log.warning("learning: %s", learner.stop_reason)
    return row


def _late_verdict(action: str, learner) -> str:
    """What a late frame's log line says was done with it."""
    if action == "retried":
        return (f"not learned from, played again with the same tables (retry {len(learner.retried)} of "
                f"{learner.late_retries})")
    return "never learned from, never the best frame"


def timing_kick(law, rec: dict[str, np.ndarray], table, Ts: float) -> tuple[float, float] | None:
    """The RMS per axis over the active samples (m) of what the frame's lateness added to its
    output, predicted by the learning model (:meth:`scanctl.learning.law.IlcLaw.timing_kick`);
    ``None`` without learning. 0 in lockstep."""
    if law is None:
        return None
    n = table.t.size
    act = table.active[:n]
    if not act.any():
        return None
    k = law.timing_kick(rec["u"][:n], rec["lateness"][:n], Ts)[act]
    return float(np.sqrt(np.mean(k[:, 0] ** 2))), float(np.sqrt(np.mean(k[:, 1] ** 2)))


def late_ticks(lateness: np.ndarray, Ts: float) -> tuple[int, float]:
    """The ticks later than one period (those the overrun policy counts) and the latest lateness (s).

    Parameters
    ----------
    lateness : (N,) each tick's lateness past its deadline (s; 0 in lockstep).
    Ts : the period (s).
    """
    late = lateness > Ts
    return int(np.count_nonzero(late)), float(lateness.max(initial=0.0))


def plant_late_samples(timing: dict | None) -> int:
    """The samples a realtime plant process published later than one period (``late``) or never
    (``overruns``) in the frame (its own counts, :class:`plant_sim.sil.timing.TimingStats`; 0
    without a plant process or in lockstep)."""
    if not timing:
        return 0
    return int(timing.get("late", 0)) + int(timing.get("overruns", 0))


def frame_row(frame: int, tm: dict[str, Any], out: RunOutcome, seed: int, late: int = 0) -> dict[str, Any]:
    """One frame's row of ``metrics["frames"]`` (``late_ticks``: its ticks later than one period;
    the runner adds ``lateness_max_s``, its latest tick's lateness, and what the learner did)."""
    return {"frame": frame, "rms_x_m": tm["rms_error_m"]["x"], "rms_y_m": tm["rms_error_m"]["y"],
            "max_x_m": tm["max_error_m"]["x"], "max_y_m": tm["max_error_m"]["y"], "state": out.state.value,
            "reason": out.reason, "ticks": out.ticks, "clamps": out.clamps, "saturated": out.clamps > 0,
            "seed": seed, "error": out.error, "supervisor": out.supervisor, "late_ticks": late}


class FrameInterrupt:
    """Ctrl-C over a job of frames: between two frames (opening the next driver, learning) it is
    a request the next frame honours at once (stopped ``interrupted``, ramped, the frames so far
    kept); inside a frame the loop's own handler takes it, as for one frame."""

    def __init__(self, frames: int):
        self.requested = False
        self._old = None
        self._on = frames > 1 and threading.current_thread() is threading.main_thread()

    def __enter__(self) -> FrameInterrupt:
        if self._on:
            self._old = signal.signal(signal.SIGINT, self._handler)
        return self

    def _handler(self, signum, frame) -> None:
        self.requested = True

    def __exit__(self, *exc) -> None:
        if self._on:
            signal.signal(signal.SIGINT, self._old)
