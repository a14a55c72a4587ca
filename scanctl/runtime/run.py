"""Run one scan job: plan (design model) → check the loop → run against a driver → results.

One :class:`Run` is what ``scanctl run``, the daemon, the study, identification and learning
play a job (or an experiment's table, :func:`play_table`) through, in three steps of their own
modules: :func:`~scanctl.runtime.prepare.prepare` (everything checked before any voltage),
:func:`~scanctl.runtime.frames.play_frames` (the frames against fresh drivers) and
:mod:`~scanctl.runtime.record` (metrics and files); the caller sees it through one
:class:`~scanctl.runtime.hooks.RunHooks`. It never lets the planner see the plant.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from drivers.base import Driver
from drivers.sim import SimDriver
from plant_sim.cache import model_from
from plant_sim.chain import DacSettings, SensorSettings
from plant_sim.modal import ModalModel
from plant_sim.schema import ConfigError
from scanctl.config.controller import ControllerSettings
from scanctl.config.job import Job
from scanctl.config.loop import LoopSettings
from scanctl.config.scanner import ScannerConfig
from scanctl.planning.planner import plan
from scanctl.planning.table import FeedforwardTable
from scanctl.runtime.admission import estimate, hold_disk
from scanctl.runtime.frames import Played, check_driver, frame_row, play_frames, play_loop
from scanctl.runtime.hooks import RunCancelled, RunHooks
from scanctl.runtime.loop import ControlLoop, RunOutcome
from scanctl.runtime.prepare import (
    LEARNING_CONTROL_MODES,
    Prepared,
    check_learning,
    frame_learner,
    learning_model,
    mode_tables,
    prepare,
)
from scanctl.runtime.record import LEARNED_TABLE, job_metrics, save_results, stamp_design, summarise

log = logging.getLogger(__name__)

__all__ = ["LEARNED_TABLE", "LEARNING_CONTROL_MODES", "Run", "RunHooks", "RunCancelled", "RunSetup",
           "setup", "mode_tables", "sim_driver", "run_job", "plan_job", "play_table", "check_learning",
           "learning_model", "frame_learner", "frame_row", "summarise", "check_driver"]


@dataclass
class RunSetup:
    """Everything a run needs, validated before any voltage is written.

    ``controller``, ``loop``, ``sensor`` and ``dac`` start as the scanner's sections; ``loop``
    carries the clock the run uses (a command line may override the scanner's). ``job`` is
    ``None`` for a table played without a job (:func:`play_table`).
    """

    job: Job | None
    scanner: ScannerConfig
    design: ModalModel
    controller: ControllerSettings
    loop: LoopSettings
    sensor: SensorSettings
    dac: DacSettings


def setup(job: Job, scanner: ScannerConfig, clock: str | None = None, design: ModalModel | None = None
          ) -> RunSetup:
    """A run of ``job`` on ``scanner``: loads the design model (building it if new) unless given.

    Parameters
    ----------
    job : the scan job.
    scanner : the loaded scanner config.
    clock : ``lockstep`` or ``realtime`` to override the scanner's ``loop.clock``.
    design : the design model, when the caller has it already.
    """
    loop = scanner.loop if clock is None else replace(scanner.loop, clock=clock)
    design = scanner.design_model() if design is None else design
    return RunSetup(job, scanner, design, scanner.controller, loop, scanner.sensor, scanner.dac)


def sim_driver(s: RunSetup, Ts: float) -> SimDriver:
    """Driver factory of the ``sim`` backend: the scanner's plant model, in process."""
    if s.scanner.plant_model_path is None:
        raise ConfigError("scanner.plant_model", "the sim backend needs a plant model")
    plant = model_from(s.scanner.plant_model_path)
    return SimDriver(plant, Ts, s.scanner.command_limit_v, s.sensor, s.dac)


def plan_job(s: RunSetup) -> tuple[FeedforwardTable, float]:
    """The feedforward table of the job on the design model, and the seconds it took."""
    t0 = time.perf_counter()
    table = plan(s.job, s.scanner, s.design)
    plan_s = time.perf_counter() - t0
    log.info("planned %d samples (%.4f s) in %.2f s", table.t.size, table.t.size / s.job.control.rate_hz,
             plan_s)
    for w in table.meta.get("warnings", []):
        log.warning("planner: %s", w)
    for note in table.meta.get("notes", []):
        log.debug("planner: %s", note)
    return table, plan_s


class Run:
    """One scan job: :meth:`prepare` → :meth:`frames` → :meth:`record` (:meth:`run`: all three).

    Parameters
    ----------
    s : the run's setup.
    driver_factory : ``(setup, Ts) -> Driver``, a fresh driver each frame.
    results_dir : where ``table.npz``, ``run.npz``, ``metrics.json`` (and, when learning,
        ``learned_table.npz``) go (``None``: nowhere).
    hooks : progress, per-loop and per-frame callbacks, telemetry, cancel
        (:mod:`scanctl.runtime.hooks`, their order).
    start_table : a learned table to start from (``--start-table``; checked against the plan).
    results_field : the field a results folder that cannot take the results is charged to.

    Before the first frame, the results folder must take a file and hold the results' estimated
    size (:func:`scanctl.runtime.admission.hold_disk`, a :class:`ConfigError` otherwise); the
    results are written after the loop has ramped (:func:`scanctl.runtime.record.save_results`).
    With ``controller: {gains: auto}`` and feedback the controller is designed for the job
    (``auto_gains`` in the metrics, ``controller_designed`` in the provenance); with
    ``learning.mode: ilc`` the tables are learned between frames
    (:class:`scanctl.learning.FrameLearner`); every frame runs under the loop's supervisor
    (:mod:`scanctl.runtime.supervisor`): a frame it stops is faulted, ramped, and ends the job
    with exit code 5. A design model with hysteresis or creep has the feedforward (each frame's
    learned table too) played through its inverse (``hysteresis_inverse`` in the metrics;
    ``run.npz``'s ``u_ff`` is what was played).
    """

    def __init__(self, s: RunSetup, driver_factory: Callable[[RunSetup, float], Driver] = sim_driver,
                 results_dir: Path | None = None, hooks: RunHooks | None = None,
                 start_table: FeedforwardTable | None = None, results_field: str = "--results"):
        self.setup = s
        self.driver_factory = driver_factory
        self.results_dir = None if results_dir is None else Path(results_dir)
        self.hooks = hooks or RunHooks()
        self.start_table = start_table
        self.results_field = results_field
        self.prepared: Prepared | None = None
        self.played: Played | None = None
        self._reserve = None

    def prepare(self, table: FeedforwardTable | None = None, plan_s: float = 0.0) -> Prepared:
        """Plan (unless given the table), check and build the frames, hold the results' disk."""
        s = self.setup
        if table is None:
            table, plan_s = plan_job(s)
        self.prepared = prepare(s, table, plan_s, self.start_table)
        # the results' disk, checked and held before any voltage (a disk that fills meanwhile cannot
        # take them from the run)
        if self.results_dir is not None:
            need = estimate(s.job, rrd=self.hooks.telemetry is not None).disk_bytes
            self._reserve = hold_disk(self.results_dir, need, self.results_field)
        return self.prepared

    def frames(self) -> Played:
        """Play the prepared frames (:func:`scanctl.runtime.frames.play_frames`)."""
        try:
            self.played = play_frames(self.setup, self.prepared, self.driver_factory, self.hooks)
        except BaseException:
            if self._reserve is not None:
                self._reserve.abandon()  # refused (or lost) before anything was written: no folder left
            raise
        return self.played

    def record(self) -> dict[str, Any]:
        """The job's metrics; its files written into the results folder (when there is one)."""
        s, p, played = self.setup, self.prepared, self.played
        metrics = job_metrics(s, p, played, self.start_table)
        tel = self.hooks.telemetry
        if tel is not None and hasattr(tel, "log_frames"):
            tel.log_frames(played.rows)
        stamp_design(s, p, metrics)
        if self.results_dir is not None:
            if self._reserve is not None:
                self._reserve.release()  # the space held for the results since before the first tick
            save_results(self.results_dir, p.table, played.rec, played.outcome, metrics, p.learner)
        return metrics

    def run(self, table: FeedforwardTable | None = None, plan_s: float = 0.0) -> dict[str, Any]:
        """Prepare (planning unless given ``table``), play the frames, record; the metrics."""
        self.prepare(table, plan_s)
        self.frames()
        return self.record()


def run_job(
    s: RunSetup,
    driver_factory: Callable[[RunSetup, float], Driver] = sim_driver,
    results_dir: Path | None = None,
    telemetry=None,
    on_loop: Callable[[ControlLoop], None] | None = None,
    start_table: FeedforwardTable | None = None,
) -> dict[str, Any]:
    """Plan, check, run and record one job (a :class:`Run`); returns the metrics (also saved as JSON).

    Parameters
    ----------
    s : the run's setup.
    driver_factory : ``(setup, Ts) -> Driver``, a fresh driver for the run.
    results_dir : the results folder (``None``: nowhere).
    telemetry : a :class:`scanctl.runtime.telemetry.RerunTelemetry`, or ``None``.
    on_loop : called with the armed loop before it runs (e.g. to keep a handle for cancel).
    start_table : a learned table to start from (``--start-table``).
    """
    hooks = RunHooks(telemetry=telemetry, on_loop=on_loop)
    return Run(s, driver_factory, results_dir, hooks, start_table).run()


OPEN_LOOP_MAX_AGE_S = 50e-3  # real time, open loop: how long a tick waits for its sample at most


def open_loop_timing(ls: LoopSettings, Ts: float) -> LoopSettings:
    """The loop settings of an open-loop experiment in real time: late ticks counted, not faulted
    (``overrun_policy: continue``), and a sample as old as :data:`OPEN_LOOP_MAX_AGE_S` allowed.

    The overrun policy and the sample age bound guard a *closed* loop: its stability check
    assumes every period is kept and every reading is fresh. Open loop, nothing closes on the
    reading, so a late tick costs only its command's timing, and a tick that waits for the
    sample of its own edge (a plant process late in publishing it) records the right sample;
    what the late ticks cost the measurement is the experiment's to judge (identification refuses
    a run with too many: :data:`scanctl.identify.experiment.LATE_MAX`)."""
    if ls.clock != "realtime":
        return ls
    age = max(OPEN_LOOP_MAX_AGE_S, 2.0 * Ts if ls.max_sample_age_s is None else ls.max_sample_age_s)
    return replace(ls, overrun_policy="continue", max_sample_age_s=age)


def play_table(scanner: ScannerConfig, design: ModalModel, driver_factory, u: np.ndarray, Ts: float,
               clock: str, hooks: RunHooks | None = None) -> tuple[RunOutcome, dict[str, np.ndarray]]:
    """Play a commanded table ``u`` (N, 2) open loop through a fresh driver, without a job.

    The identification experiments' path: the same loop and hooks as a job's frame (feedback
    off, reference 0), ended by the ramp to 0 V, in real time with :func:`open_loop_timing`.
    Returns the outcome and the trimmed recording.

    Parameters
    ----------
    scanner : the scanner (range, sensor, DAC, loop).
    design : the design model (for the driver factory's setup).
    driver_factory : ``(RunSetup, Ts) -> Driver``, as for a job.
    u : the commanded volts.
    Ts : the period (s).
    clock : ``lockstep`` or ``realtime``.
    hooks : the caller's callbacks (``None``: none).
    """
    loop_settings = open_loop_timing(replace(scanner.loop, clock=clock), Ts)
    s = RunSetup(None, scanner, design, ControllerSettings(), loop_settings, scanner.sensor, scanner.dac)
    driver = driver_factory(s, Ts)
    loop_class = getattr(driver, "loop_class", ControlLoop)  # a device that runs the loop itself
    loop = loop_class(driver, Ts, u, np.zeros_like(u), False, ControllerSettings(), loop_settings)
    loop.arm()
    return play_loop(loop, hooks or RunHooks())
