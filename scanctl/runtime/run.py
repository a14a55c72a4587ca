"""Run one scan job: plan (design model) → check the loop → run against a driver → results.

This is what ``scanctl run`` and the daemon call; it never lets the planner see the plant.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import signal
import threading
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
from plant_sim.files import save_npz
from plant_sim.modal import ModalModel
from plant_sim.schema import ConfigError
from scanctl.config.job import Job
from scanctl.config.scanner import ScannerConfig
from scanctl.feedback.design import controller_for
from scanctl.feedback.envelope import predict_envelope
from scanctl.feedback.laws import ControllerSettings
from scanctl.feedback.stability import require_stable
from scanctl.learning.frames import FrameLearner
from scanctl.learning.law import build_law
from scanctl.learning.safety import limit_table
from scanctl.learning.store import check_start_table, learned_table
from scanctl.planning.hysteresis_inverse import compensates, inverse
from scanctl.planning.planner import model_hash, plan
from scanctl.planning.table import FeedforwardTable
from scanctl.runtime.admission import estimate, hold_disk
from scanctl.runtime.loop import ControlLoop, LoopSettings, RunOutcome, State
from scanctl.runtime.outcome import job_outcome
from scanctl.runtime.provenance import provenance
from scanctl.runtime.results import rms_xy, run_arrays, saturation, save_json, tracking_metrics
from scanctl.runtime.supervisor import Supervisor

log = logging.getLogger(__name__)

__all__ = ["LEARNED_TABLE", "LEARNING_CONTROL_MODES", "RunSetup", "setup", "mode_tables", "sim_driver",
           "run_job", "plan_job", "execute", "check_learning", "learning_model", "frame_learner", "frame_row",
           "summarise", "check_driver"]

LEARNED_TABLE = "learned_table.npz"  # in the results folder: the best table a learning job played
LEARNING_CONTROL_MODES = ("feedforward", "2dof")


@dataclass
class RunSetup:
    """Everything a run needs, validated before any voltage is written.

    ``controller``, ``loop``, ``sensor`` and ``dac`` start as the scanner's sections; ``loop``
    carries the clock the run uses (a command line may override the scanner's).
    """

    job: Job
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
    design = model_from(scanner.design_model_path) if design is None else design
    return RunSetup(job, scanner, design, scanner.controller, loop, scanner.sensor, scanner.dac)


def mode_tables(table, mode: str) -> tuple[np.ndarray, np.ndarray, bool]:
    """(u_ff, reference, feedback on) that the loop plays for each of the paper's four cases."""
    if mode == "uncompensated":
        return table.u_unc, table.w_des, False
    if mode == "feedforward":
        return table.u_ff, table.w_ref, False
    if mode == "feedback":
        return np.zeros_like(table.u_ff), table.w_des, True
    return table.u_ff, table.w_ref, True


def sim_driver(s: RunSetup, Ts: float) -> SimDriver:
    """Driver factory of the ``sim`` backend: the scanner's plant model, in process."""
    if s.scanner.plant_model_path is None:
        raise ConfigError("scanner.plant_model", "the sim backend needs a plant model")
    plant = model_from(s.scanner.plant_model_path)
    return SimDriver(plant, Ts, s.scanner.command_limit_v, s.sensor, s.dac)


def check_driver(driver: Driver, s: RunSetup) -> None:
    """Refuse a driver whose channels disagree with the scanner (range, amplifier gain, units)."""
    bad = driver.info.mismatch(s.scanner.command_limit_v, s.dac.amp_gain)
    if bad is not None:
        raise ConfigError(*bad)


def run_job(
    s: RunSetup,
    driver_factory: Callable[[RunSetup, float], Driver] = sim_driver,
    results_dir: Path | None = None,
    telemetry=None,
    on_loop: Callable[[ControlLoop], None] | None = None,
    start_table: FeedforwardTable | None = None,
) -> dict[str, Any]:
    """Plan, check, run and record one job; returns the metrics (also saved as JSON).

    Parameters
    ----------
    s : the run's setup.
    driver_factory : ``(setup, Ts) -> Driver``, a fresh driver for the run.
    results_dir : where ``table.npz``, ``run.npz``, ``metrics.json`` (and, when learning,
        ``learned_table.npz``) go (``None``: nowhere).
    telemetry : a :class:`scanctl.runtime.telemetry.RerunTelemetry`, or ``None``.
    on_loop : called with the armed loop before it runs (e.g. to keep a handle for cancel).
    start_table : a learned table to start from (``--start-table``).
    """
    table, plan_s = plan_job(s)
    return execute(s, table, plan_s, driver_factory, results_dir, telemetry, on_loop, start_table=start_table)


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


def execute(
    s: RunSetup,
    table,
    plan_s: float = 0.0,
    driver_factory: Callable[[RunSetup, float], Driver] = sim_driver,
    results_dir: Path | None = None,
    telemetry=None,
    on_loop: Callable[[ControlLoop], None] | None = None,
    progress: Callable[[int, int], None] | None = None,
    start_table: FeedforwardTable | None = None,
    on_frame: Callable[[dict[str, Any]], None] | None = None,
    results_field: str = "--results",
) -> dict[str, Any]:
    """Check the loop, run the planned table against a fresh driver, record and summarise.

    Parameters are those of :func:`run_job`, plus the table and the seconds its planning took,
    and ``progress(n, N)`` called every 5 % of the job (default: a log line twice a second),
    ``start_table`` a learned table to start from (checked against ``table``), and
    ``on_frame(row)`` called with each frame's row of ``metrics["frames"]``, and
    ``results_field`` the field a results folder that cannot take the results is charged to.

    Before the first frame, the results folder must take a file and hold the results' estimated
    size (:func:`scanctl.runtime.admission.hold_disk`, a :class:`ConfigError` otherwise);
    the results are written after the loop has ramped (:func:`save_results`).

    With ``controller: {gains: auto}`` and a mode with feedback, the controller is designed for
    this job from the design model (:func:`scanctl.feedback.design.controller_for`, cached), then
    checked like fixed gains; ``auto_gains`` in the metrics and ``controller_designed`` in the
    provenance say what ran.

    Frames (``scan.frames: K``): every frame is one whole run of the loop — a fresh driver (the
    plant reset to rest at tick 0; a real scanner's driver waits for rest), the table played, the
    stop ramp from the table's last value (the raster ends at rest: 0 V, so the ramp holds 0 V),
    the driver closed — so every frame starts from the same state and learning sees a repeatable
    system. Frame ``k`` (from 0) measures with sensor noise seed ``sensor.seed + k``: the noise of
    one frame is not the next one's, as on a real sensor (one seed for all would be noise the law
    could learn). With ``learning.mode: ilc`` the tables are updated between frames
    (:class:`scanctl.learning.FrameLearner`). A frame that does not end ``done`` (cancel, fault)
    ends the job. The top-level metrics are those of the last frame played (for ``frames: 1``
    exactly today's), but for the job's outcome: ``outcome``, ``exit_code``, ``worst_frame``,
    ``saturated`` (any frame's, ``saturated_frames``) and ``supervisor`` are the worst frame's
    (:func:`scanctl.runtime.outcome.job_outcome`); ``frames`` has one row per frame, ``learning``
    what the learning did (``learned_from``: the frames the tables were learned from).

    Every frame runs under the loop's supervisor (:mod:`scanctl.runtime.supervisor`): with
    feedback it holds the loop to the envelope its design predicts for the frame's tables, and in
    every mode the sensor to its full scale; a frame it stops is faulted, ramped, and ends the job
    with exit code 5.

    A design model with hysteresis or creep (identified: ``scanctl identify --hysteresis``) has the
    feedforward of ``feedforward`` and ``2dof`` played through their inverse
    (:func:`scanctl.planning.hysteresis_inverse.inverse`); ``hysteresis_inverse`` in the metrics
    says whether it was, and ``run.npz``'s ``u_ff`` is what was played. With learning, the
    learned (linear) table of each frame is played through the inverse: the law learns the
    linearised tube.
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
    chk = None
    auto = None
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
    # the results' disk, checked and held before any voltage (a disk that fills meanwhile cannot
    # take them from the run)
    reserve = None if results_dir is None else hold_disk(
        Path(results_dir), estimate(job, rrd=telemetry is not None).disk_bytes, results_field)
    frames = job.scan.frames
    last = [time.perf_counter()]

    def say_progress(n: int, N_: int) -> None:  # at most twice a second, off the hot path
        now = time.perf_counter()
        if now - last[0] >= 0.5:
            last[0] = now
            log.info("running: %3d %% (%d/%d ticks)", 100 * n // N_, n, N_)

    rows: list[dict[str, Any]] = []
    watch = _watchdog(s, Ts, controller if feedback else None, auto)
    try:
        with _FrameInterrupt(frames) as ctrl_c:
            outcome, rec = _frames(s, table, Ts, frames, (feedback, axes), controller, learner, inverted,
                                   driver_factory, telemetry, on_loop, progress, say_progress, on_frame, rows,
                                   ctrl_c, watch)
    except BaseException:
        if reserve is not None:
            reserve.abandon()  # refused (or lost) before anything was written: no folder left behind
        raise
    metrics = summarise(s, table, rec, outcome, plan_s, chk)
    metrics["frames"] = rows
    metrics.update(job_outcome(metrics, rows, outcome))
    if job.learning.mode != "none" or start_table is not None:
        metrics["learning"] = learner.summary()
    if telemetry is not None and hasattr(telemetry, "log_frames"):
        telemetry.log_frames(rows)
    metrics["provenance"] = provenance(s, table)
    metrics["hysteresis_inverse"] = inverted
    if feedback:
        metrics["feedback_axes"] = {"x": axes[0], "y": axes[1]}
    if notes:
        metrics["auto_notes"] = notes
    if auto is not None:  # the scanner's section says auto; what ran is recorded next to it
        sets = auto.auto_settings
        metrics["auto_gains"] = {"uncertainty": None if sets is None else {
                                     "frequency": sets.uncertainty, "gain": sets.gain_uncertainty,
                                     "source": _set_source(s.controller.auto, s.design)},
                                 "cached": auto.cached, "design_s": auto.design_s, "key": auto.key,
                                 "s_max": auto.s_max, "spectral_radius": auto.spectral_radius,
                                 "predicted_error_fraction": auto.predicted, "harmonics_hz": auto.harmonics}
        metrics["provenance"]["controller_designed"] = dataclasses.asdict(controller)
    if metrics.get("supervisor"):
        log.error("supervisor: %s", metrics["supervisor"]["message"])
    if metrics["saturation"]["saturated"]:
        log.warning("warning: the outputs saturated: %d commands clamped, %.3g / %.3g ms at the ±%g V "
                    "limit (x / y): this scan is not the planned one", metrics["clamps"],
                    1e3 * metrics["saturation"]["time_at_limit_s"]["x"],
                    1e3 * metrics["saturation"]["time_at_limit_s"]["y"], s.scanner.limit_v)
    if results_dir is not None:
        if reserve is not None:
            reserve.release()  # the space held for the results since before the first tick
        save_results(Path(results_dir), table, rec, outcome, metrics, learner)
    return metrics


def save_results(results_dir: Path, table, rec: dict[str, np.ndarray], outcome: RunOutcome,
                 metrics: dict[str, Any], learner) -> None:
    """Write a run's files, the measurement first: ``run.npz``, ``metrics.json``, ``table.npz``
    (which the job can plan again), the learned table.

    A file that cannot be written (a full disk, a folder made read-only) is skipped and the
    rest still tried; the files it refused are then written to :func:`rescue_dir` (another disk,
    usually), and the run is recorded ``faulted`` with the reason, what was kept and where the
    rest went (``metrics["results"]``: ``kept``, ``lost``, ``rescued_to``), ``metrics.json``
    written again with it where it can be. The loop has ramped to 0 V before any of this.
    """
    kept: list[str] = []
    lost: dict[str, str] = {}

    def write(name: str, fn) -> None:
        try:
            fn(results_dir / name)
            kept.append(name)
        except OSError as exc:
            lost[name] = exc.strerror or str(exc)
            log.error("results: could not write %s: %s", results_dir / name, exc)

    metrics["result_path"] = str(results_dir)

    def run_npz(path: Path) -> None:
        arrays = run_arrays(rec, table, outcome.ticks)
        arrays["meta"] = np.array(json.dumps(metrics["provenance"], sort_keys=True))
        save_npz(path, arrays)

    files = {"run.npz": run_npz, "metrics.json": lambda path: save_json(path, metrics),
             "table.npz": table.save}
    if "learning" in metrics and learner.best is not None:
        best = learned_table(table, learner.best.u_ff, learner.best.ref, metrics["learning"])
        files[LEARNED_TABLE] = best.save
    for name, fn in files.items():
        write(name, fn)
    metrics["results"] = {"kept": kept, "lost": lost}
    if not lost:
        return
    rescue = _rescue(results_dir, {k: files[k] for k in lost})
    why = "; ".join(f"{k}: {v}" for k, v in lost.items())
    metrics["results"]["rescued_to"] = None if rescue is None else str(rescue)
    metrics.update(state=State.FAULTED.value, reason="fault",
                   error=f"results: could not write {why} in {results_dir} (kept "
                         f"{', '.join(kept) or 'nothing'} there"
                         + (f"; the rest saved to {rescue}" if rescue is not None else "") + ")")
    for where in (results_dir, rescue):  # the rescue folder gets its own: it stands alone
        if where is not None and (where is rescue or (where / "metrics.json").exists()):
            try:
                save_json(where / "metrics.json", metrics)
            except OSError as exc:
                log.error("results: could not rewrite %s: %s", where / "metrics.json", exc)


def rescue_dir() -> Path:
    """Where results go that their folder cannot take: ``$SCANCTL_RESCUE``, else
    ``<tmp>/scanctl-rescue-<uid>``."""
    import os
    import tempfile

    default = Path(tempfile.gettempdir()) / f"scanctl-rescue-{os.getuid()}"
    return Path(os.environ["SCANCTL_RESCUE"]) if os.environ.get("SCANCTL_RESCUE") else default


def _rescue(results_dir: Path, files: dict[str, Callable[[Path], Any]]) -> Path | None:
    """Write the files a results folder refused into :func:`rescue_dir` / its name; the folder,
    or ``None`` when that fails too."""
    where = rescue_dir() / results_dir.name.lstrip(".")
    try:
        where.mkdir(parents=True, exist_ok=True)
        for name, fn in files.items():
            fn(where / name)
    except OSError as exc:
        log.error("results: the rescue folder %s cannot take them either: %s", where, exc)
        return None
    log.error("results: saved to %s instead", where)
    return where


class _FrameInterrupt:
    """Ctrl-C over a job of frames: between two frames (opening the next driver, learning) it is
    a request the next frame honours at once (stopped ``interrupted``, ramped, the frames so far
    kept); inside a frame the loop's own handler takes it, as for one frame."""

    def __init__(self, frames: int):
        self.requested = False
        self._old = None
        self._on = frames > 1 and threading.current_thread() is threading.main_thread()

    def __enter__(self) -> _FrameInterrupt:
        if self._on:
            self._old = signal.signal(signal.SIGINT, self._handler)
        return self

    def _handler(self, signum, frame) -> None:
        self.requested = True

    def __exit__(self, *exc) -> None:
        if self._on:
            signal.signal(signal.SIGINT, self._old)


def _set_source(auto, design: ModalModel) -> str:
    """Where the design's uncertainty set came from: the scanner's ``controller.auto``, or the model."""
    from scanctl.feedback.uncertainty import model_uncertainty

    if auto.uncertainty is not None and auto.gain_uncertainty is not None:
        return "controller.auto"
    return model_uncertainty(design)[2]


def _auto_controller(s: RunSetup, controller, loop_model: ModalModel, Ts: float, table, mode: str,
                     notes: list[str]):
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


def _watchdog(s: RunSetup, Ts: float, controller, auto
              ) -> Callable[[Driver, np.ndarray, np.ndarray], Supervisor]:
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


def _frames(s: RunSetup, table, Ts: float, frames: int, feedback: tuple[bool, tuple[bool, bool]], controller,
            learner, inverted: bool, driver_factory, telemetry, on_loop, progress, say_progress, on_frame,
            rows: list, ctrl_c: _FrameInterrupt, watch):
    """Play the frames of :func:`execute` (one loop run each); returns the last outcome and record.
    ``feedback``: whether the loop is closed, and on which axes."""
    job = s.job
    feedback, axes = feedback
    N = table.t.size
    offset_s = 0.0
    for k in range(frames):
        frame_progress = progress or say_progress
        if frames > 1:  # the job's progress over all frames
            def frame_progress(n: int, N_: int, k=k, p=progress or say_progress) -> None:
                p(k * N_ + n, frames * N_)
        s_k = s if k == 0 else replace(s, sensor=replace(s.sensor, seed=s.sensor.seed + k))
        driver = driver_factory(s_k, Ts)
        check_driver(driver, s)
        u_k, r_k = learner.tables()
        sup = watch(driver, u_k, r_k)  # the linear tables: what the design model predicts for
        if inverted:  # the inverse may reach past what the (clipped) linear table did: limited again
            u_k, clipped = limit_table(inverse(u_k, s.design, job.control.rate_hz, s.dac.amp_gain),
                                       learner.limit_v, learner.max_step_v)
            if clipped:
                log.warning("frame %d: the inverse of the hysteresis/creep reached past the amplifier's "
                            "range or slew: %d samples limited", k + 1, clipped)
        loop = ControlLoop(driver, Ts, u_k, r_k, feedback, controller, s.loop, sup, axes)
        loop.arm()
        if ctrl_c.requested:  # Ctrl-C while the frame was being set up: it stops at once, ramped
            loop.interrupt()
        if on_loop:
            on_loop(loop)
        if telemetry is not None:
            if k == 0:  # later frames follow the earlier ones on the time line
                telemetry.start(loop, table)
            else:
                telemetry.start(loop, table, offset_s=offset_s)
        try:
            outcome = loop.run(frame_progress)
        finally:
            if telemetry is not None:
                telemetry.stop()
        outcome.plant_timing = getattr(driver, "plant_timing", None)  # closed: the plant said it
        rec = loop.rec.trimmed()
        offset_s += len(rec["t"]) * Ts
        done = outcome.state is State.STOPPED and outcome.reason == "done"
        tm = tracking_metrics(rec["w"][:outcome.ticks], table.w_des, table.active)
        row = frame_row(k + 1, tm, outcome, s_k.sensor.seed)
        if done and tm["rms_error_m"]["x"] is not None:
            row.update(learner.observe(k + 1, rec["w"][:N], (tm["rms_error_m"]["x"], tm["rms_error_m"]["y"]),
                                       last=k == frames - 1, clamped=outcome.clamps))
        rows.append(row)
        if frames > 1 and not done:
            log.info("frame %d/%d: %s %s", k + 1, frames, outcome.state.value, outcome.reason)
        elif frames > 1:
            log.info("frame %d/%d: RMS x %.3f nm, y %.3f nm; max x %.3f nm, y %.3f nm%s", k + 1, frames,
                     *(1e9 * (row[key] or 0.0) for key in ("rms_x_m", "rms_y_m", "max_x_m", "max_y_m")),
                     f" ({row['learning']})" if "learning" in row else "")
        if learner.stop_reason and row.get("learning") == "stopped":
            log.warning("learning: %s", learner.stop_reason)
        if on_frame:
            on_frame(row)
        if not done:
            break
    return outcome, rec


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


def learning_model(s: RunSetup) -> ModalModel:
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


def frame_learner(s: RunSetup, table, u_ff: np.ndarray, ref: np.ndarray, controller,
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
                        L.worse_factor)


def frame_row(frame: int, tm: dict[str, Any], out: RunOutcome, seed: int) -> dict[str, Any]:
    """One frame's row of ``metrics["frames"]``."""
    return {"frame": frame, "rms_x_m": tm["rms_error_m"]["x"], "rms_y_m": tm["rms_error_m"]["y"],
            "max_x_m": tm["max_error_m"]["x"], "max_y_m": tm["max_error_m"]["y"], "state": out.state.value,
            "reason": out.reason, "ticks": out.ticks, "clamps": out.clamps, "saturated": out.clamps > 0,
            "seed": seed, "error": out.error, "supervisor": out.supervisor}


def summarise(s: RunSetup, table, rec: dict[str, np.ndarray], out: RunOutcome, plan_s: float,
              chk) -> dict[str, Any]:
    n = out.ticks
    late = rec["lateness"][:n] * 1e6
    realtime = s.loop.clock == "realtime"

    def pct(q: float) -> float:
        return float(np.percentile(late, q)) if realtime and n else 0.0

    m: dict[str, Any] = {
        "mode": s.job.control.mode,
        "state": out.state.value,
        "reason": out.reason,
        "error": out.error,
        "clock": s.loop.clock,
        "rate_hz": s.job.control.rate_hz,
        "ticks": n,
        "ticks_planned": int(table.t.size),
        "ticks_per_s": n / out.elapsed_s if out.elapsed_s > 0 else 0.0,
        "elapsed_s": out.elapsed_s,
        "plan_s": plan_s,
        "overruns": out.overruns,
        "clamps": out.clamps,
        "lateness_us": {"p50": pct(50), "p99": pct(99), "max": float(late.max()) if realtime and n else 0.0},
        "plant_timing": out.plant_timing,  # a realtime plant process's own lateness and overruns
        "u_ff_rms_v": rms_xy(rec["u_ff"][:n]),
        "u_fb_rms_v": rms_xy(rec["u_fb"][:n]),
        "u_peak_v": {"x": float(np.abs(rec["u"][:, 0]).max(initial=0)) * s.dac.amp_gain,  # at the tube
                     "y": float(np.abs(rec["u"][:, 1]).max(initial=0)) * s.dac.amp_gain},
        "final_command_v": [float(v) for v in rec["u"][-1]] if len(rec["u"]) else [0.0, 0.0],
        "job_hash": s.job.hash(),
        "sched": out.sched,
        "result_path": None,
        "ramp_ticks": int(len(rec["t"]) - n),
        "saturation": saturation(rec["u"], s.scanner.command_limit_v, out.clamps,
                                 1.0 / s.job.control.rate_hz),
        "planner": {k: table.meta.get(k) for k in ("transition_s", "transition_s_requested", "approach_s",
                                                    "range_mode", "active_range_m", "warnings")},
    }
    m["saturated"] = m["saturation"]["saturated"]
    if chk is not None:
        m["loop_check"] = {"spectral_radius": chk.spectral_radius,
                           "first_mode_damping": chk.first_mode_damping}
    m.update(tracking_metrics(rec["w"][:n], table.w_des, table.active))
    return m

