"""A run's first step: everything checked and built before any voltage is written.

From the planned table: the mode's tables, the controller (fixed gains, or designed for the job
from the design model), its stability, the supervisor of each frame, the learner of the frames,
and whether the feedforward goes through the design model's hysteresis/creep inverse.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from drivers.base import Driver
from plant_sim.cache import model_from
from plant_sim.modal import ModalModel
from plant_sim.schema import ConfigError
from scanctl.config.controller import ControllerSettings
from scanctl.config.job import Job
from scanctl.feedback.design import controller_for
from scanctl.feedback.envelope import predict_envelope
from scanctl.feedback.stability import require_stable
from scanctl.learning.frames import FrameLearner
from scanctl.learning.law import build_law
from scanctl.learning.store import check_start_table
from scanctl.planning.hysteresis_inverse import compensates
from scanctl.planning.planner import model_hash
from scanctl.planning.table import FeedforwardTable
from scanctl.runtime.supervisor import Supervisor

log = logging.getLogger(__name__)

__all__ = ["LEARNING_CONTROL_MODES", "Prepared", "prepare", "mode_tables", "check_learning", "learning_model",
           "frame_learner", "watchdog"]

LEARNING_CONTROL_MODES = ("feedforward", "2dof")


@dataclass
class Prepared:
    """What the frames of a run play, checked (:func:`prepare`).

    Attributes
    ----------
    table : the planned table; ``plan_s`` the seconds its planning took.
    Ts : the control period.
    feedback : whether the loop is closed; ``axes`` on which axes.
    controller : the controller that runs (the scanner's, or the job's auto design).
    auto : the auto design (:func:`scanctl.feedback.design.controller_for`), ``None``: fixed gains.
    chk : the closed loop's stability check, ``None`` without feedback.
    inverted : the feedforward is played through the design model's hysteresis/creep inverse.
    learner : the tables of every frame.
    watch : ``(driver, u_ff, ref) -> Supervisor``, the supervisor of each frame.
    notes : what the auto design decided (``metrics["auto_notes"]``).
    """

    table: FeedforwardTable
    plan_s: float
    Ts: float
    feedback: bool
    axes: tuple[bool, bool]
    controller: ControllerSettings
    auto: Any
    chk: Any
    inverted: bool
    learner: FrameLearner
    watch: Callable[[Driver, np.ndarray, np.ndarray], Supervisor]
    notes: list[str] = field(default_factory=list)


def mode_tables(table, mode: str) -> tuple[np.ndarray, np.ndarray, bool]:
    """(u_ff, reference, feedback on) that the loop plays for each of the paper's four cases."""
    if mode == "uncompensated":
        return table.u_unc, table.w_des, False
    if mode == "feedforward":
        return table.u_ff, table.w_ref, False
    if mode == "feedback":
        return np.zeros_like(table.u_ff), table.w_des, True
    return table.u_ff, table.w_ref, True


def prepare(s, table: FeedforwardTable, plan_s: float = 0.0, start_table: FeedforwardTable | None = None
            ) -> Prepared:
    """Check and build what the frames play (a :class:`ConfigError` before any voltage otherwise).

    With ``controller: {gains: auto}`` and a mode with feedback, the controller is designed for
    this job from the design model (:func:`scanctl.feedback.design.controller_for`, cached), then
    checked like fixed gains. A design model with hysteresis or creep has the feedforward of
    ``feedforward`` and ``2dof`` played through its inverse
    (:func:`scanctl.planning.hysteresis_inverse.inverse`, each frame's learned table too).

    Parameters
    ----------
    s : the run's :class:`scanctl.runtime.run.RunSetup`.
    table : the planned table.
    plan_s : the seconds its planning took.
    start_table : a learned table to start from (checked against ``table``).
    """
    job = s.job
    mode = job.control.mode
    Ts = 1.0 / job.control.rate_hz
    u_ff, ref, feedback = mode_tables(table, mode)
    check_learning(job, start_table)
    if start_table is not None:
        check_start_table(start_table, table, "--start-table")
    inverted = mode in ("feedforward", "2dof") and compensates(s.design)
    if inverted:  # the design model knows the tube's hysteresis / creep: play the table through its inverse
        log.info("feedforward through the inverse of the design model's%s%s",
                 " hysteresis" if s.design.hysteresis is not None else "",
                 " creep" if s.design.creep is not None else "")
    chk = auto = None
    controller = s.controller
    notes: list[str] = []
    axes = (True, True)
    if feedback:
        loop_model = s.design.with_input_gain(s.dac.amp_gain)  # the loop commands the DAC
        if controller.is_auto:  # designed for this job from the design model (or from the cache)
            controller, auto, feedback, axes = _auto_controller(s, controller, loop_model, Ts, table, mode,
                                                                notes)
        if feedback:
            chk = require_stable(loop_model, controller, Ts)
            log.info("closed loop stable: spectral radius %.6f, first mode damped to %.3f",
                     chk.spectral_radius, chk.first_mode_damping)
    learner = frame_learner(s, table, u_ff, ref, controller if feedback else None, start_table, axes)
    watch = watchdog(s, Ts, controller if feedback else None, auto)
    return Prepared(table, plan_s, Ts, feedback, axes, controller, auto, chk, inverted, learner, watch, notes)


def _auto_controller(s, controller, loop_model: ModalModel, Ts: float, table, mode: str, notes: list[str]):
    """The job's auto design, and where it runs: ``(controller, design, feedback, (x, y))``.

    No controller meeting the bounds over the design model's set: a 2dof job runs its
    feedforward alone (a feedback job cannot, and is refused). An axis whose predicted error
    fraction is above 1 (the loop would leave more of the feedforward's error, or of what a
    coupling carries in, than it found, on the design model's own set) runs without feedback:
    the better of the two.
    """
    try:
        ctrl, auto = controller_for(controller, loop_model, Ts, table, mode, model_hash(s.design),
                                    s.dac.amp_gain)
    except ConfigError as exc:
        if exc.field != "controller.gains" or mode == "feedback":
            raise
        notes.append(f"no controller meets the bounds over the design model's uncertainty set "
                     f"({exc.reason}): the feedforward runs alone, without feedback")
        log.warning("auto gains: %s", notes[-1])
        return controller, None, False, (False, False)
    axes = [True, True]
    if mode != "feedback":
        for i, ax in enumerate("xy"):
            group, frac = max(((g, auto.predicted[g][ax]) for g in ("family", "coupling")),
                              key=lambda v: v[1])
            if frac > 1.0:
                axes[i] = False
                what = "the feedforward's error" if group == "family" else "what an x-y coupling carries in"
                notes.append(f"{ax} runs without feedback: the design predicts it would leave {frac:.3f} of "
                             f"{what} on {ax} (on the design model's uncertainty set), more than none")
                log.warning("auto gains: %s", notes[-1])
    if not any(axes):
        return ctrl, auto, False, (False, False)
    return ctrl, auto, True, (axes[0], axes[1])


def watchdog(s, Ts: float, controller, auto) -> Callable[[Driver, np.ndarray, np.ndarray], Supervisor]:
    """The supervisor of each frame: ``(driver, u_ff, ref) -> Supervisor``, the frame's linear tables.

    With feedback it holds the loop to the envelope the design model predicts for the frame's
    tables (:func:`scanctl.feedback.envelope.predict_envelope`) over the uncertainty set the
    controller was designed for (an auto design's; fixed gains: ``controller.auto``'s, else the
    ±2 % / ±0.5 % ``scanctl tune`` designs for by default); in every mode the
    sensor to its full scale (the driver's input channels).
    """
    loop_model = s.design.with_input_gain(s.dac.amp_gain)
    sets = getattr(auto, "auto_settings", None)
    if sets is None:  # fixed gains carry no set: the controller.auto one, else scanctl tune's default
        a = s.controller.auto
        sets = replace(a, uncertainty=0.02 if a.uncertainty is None else a.uncertainty,
                       gain_uncertainty=0.005 if a.gain_uncertainty is None else a.gain_uncertainty)
    lsb = 2.0 * s.sensor.adc_range_m / 2**s.sensor.adc_bits if s.sensor.adc_bits else 0.0
    noise = float(np.hypot(s.sensor.noise_m, lsb / np.sqrt(12.0)))

    def make(driver: Driver, u_ff: np.ndarray, ref: np.ndarray) -> Supervisor:
        fs = tuple(float(ch.limit) for ch in driver.info.inputs)
        env = None
        if controller is not None:
            env = predict_envelope(loop_model, controller, Ts, u_ff, ref, sets.uncertainty,
                                   sets.gain_uncertainty, noise)
        return Supervisor(Ts, fs, env, s.scanner.command_limit_v)

    return make


def check_learning(job: Job, start_table) -> None:
    """Refuse learning (or a start table) in a mode that plays no feedforward table."""
    if job.control.mode in LEARNING_CONTROL_MODES:
        return
    if job.learning.mode != "none":
        raise ConfigError("learning.mode", f"ilc learns the feedforward table: control.mode must be "
                          f"{' or '.join(LEARNING_CONTROL_MODES)}, got {job.control.mode}")
    if start_table is not None:
        raise ConfigError("--start-table", f"control.mode {job.control.mode} plays no learned feedforward "
                          f"table: use {' or '.join(LEARNING_CONTROL_MODES)}")


def learning_model(s) -> ModalModel:
    """The learning model in commanded volts: the design model, or the job's model file."""
    src = s.job.learning.model
    if src == "design":
        m = s.design
    else:
        if not Path(src).is_file():
            raise ConfigError("learning.model", f"no model file {src}")
        try:
            m = model_from(src)
        except ConfigError as exc:
            raise ConfigError("learning.model", f"{src}: {exc.field}: {exc.reason}") from exc
    return m.with_input_gain(s.dac.amp_gain)


def frame_learner(s, table, u_ff: np.ndarray, ref: np.ndarray, controller,
                  start_table: FeedforwardTable | None = None, axes: tuple[bool, bool] = (True, True)
                  ) -> FrameLearner:
    """The tables of every frame: learned with ``learning.mode: ilc``, else the same each frame.

    Parameters
    ----------
    s : the run's setup.
    table : the planned table.
    u_ff, ref : the mode's planned feedforward and reference.
    controller : the controller that runs (fixed gains), ``None`` without feedback.
    start_table : a learned table to start from.
    axes : the axes the controller runs on.
    """
    L = s.job.learning
    Ts = 1.0 / s.job.control.rate_hz
    law = None
    if L.mode == "ilc":
        t0 = time.perf_counter()
        law = build_law(learning_model(s), controller, Ts, table.t.size, gain=L.gain,
                        cutoff_hz=L.cutoff_hz(s.job.control.rate_hz), order=L.q_order,
                        uncertainty=L.uncertainty, axes=axes)
        log.info("learning law: %d bins, learned up to %s Hz (x, y), built in %.3f s", law.q.shape[0],
                 "/".join(f"{v:.0f}" for v in law.learned_band_hz.values()), time.perf_counter() - t0)
    start = None if start_table is None else (start_table.u_ff, start_table.w_ref)
    max_step_v = s.scanner.slew_v_per_s / s.dac.amp_gain * Ts  # the slew limit, in commanded volts a tick
    return FrameLearner(law, u_ff, ref, s.scanner.command_limit_v, max_step_v, L.growth_tolerance, start,
                        L.worse_factor, L.late_retries)
