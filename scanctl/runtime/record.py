"""A run's last step: the metrics of what the frames played, and the results folder's files.

The top-level metrics are those of the last frame played (for ``frames: 1`` the one frame's),
but for the job's outcome: ``outcome``, ``exit_code``, ``worst_frame``, ``saturated`` (any
frame's, ``saturated_frames``) and ``supervisor`` are the worst frame's
(:func:`scanctl.runtime.outcome.job_outcome`); ``frames`` has one row per frame, ``learning``
what the learning did (``learned_from``: the frames the tables were learned from).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from plant_sim.files import save_npz
from plant_sim.modal import ModalModel
from scanctl.learning.store import learned_table
from scanctl.runtime.frames import Played
from scanctl.runtime.loop import RunOutcome, State
from scanctl.runtime.outcome import job_outcome
from scanctl.runtime.prepare import Prepared
from scanctl.runtime.provenance import provenance
from scanctl.runtime.results import rms_xy, run_arrays, saturation, save_json, tracking_metrics

log = logging.getLogger(__name__)

__all__ = ["LEARNED_TABLE", "job_metrics", "summarise", "save_results", "rescue_dir"]

LEARNED_TABLE = "learned_table.npz"  # in the results folder: the best table a learning job played


def job_metrics(s, p: Prepared, played: Played, start_table=None) -> dict[str, Any]:
    """The job's metrics (``scanctl run --json``'s object, before its files are written).

    Parameters
    ----------
    s : the run's :class:`scanctl.runtime.run.RunSetup`.
    p : what the frames played (:func:`scanctl.runtime.prepare.prepare`).
    played : what they left (:func:`scanctl.runtime.frames.play_frames`).
    start_table : the learned table the run started from, if any.
    """
    metrics = summarise(s, p.table, played.rec, played.outcome, p.plan_s, p.chk)
    metrics["frames"] = played.rows
    metrics.update(job_outcome(metrics, played.rows, played.outcome))
    if s.job.learning.mode != "none" or start_table is not None:
        metrics["learning"] = p.learner.summary()
    return metrics


def stamp_design(s, p: Prepared, metrics: dict[str, Any]) -> None:
    """What ran, next to what was asked: provenance, the inverse, the feedback axes, the auto design;
    the supervisor's stop and a saturation logged."""
    metrics["provenance"] = provenance(s, p.table)
    metrics["hysteresis_inverse"] = p.inverted
    if p.feedback:
        metrics["feedback_axes"] = {"x": p.axes[0], "y": p.axes[1]}
    if p.notes:
        metrics["auto_notes"] = p.notes
    auto = p.auto
    if auto is not None:  # the scanner's section says auto; what ran is recorded next to it
        sets = auto.auto_settings
        metrics["auto_gains"] = {"uncertainty": None if sets is None else {
                                     "frequency": sets.uncertainty, "gain": sets.gain_uncertainty,
                                     "source": _set_source(s.controller.auto, s.design)},
                                 "cached": auto.cached, "design_s": auto.design_s, "key": auto.key,
                                 "s_max": auto.s_max, "spectral_radius": auto.spectral_radius,
                                 "predicted_error_fraction": auto.predicted, "harmonics_hz": auto.harmonics}
        metrics["provenance"]["controller_designed"] = dataclasses.asdict(p.controller)
    if metrics.get("supervisor"):
        log.error("supervisor: %s", metrics["supervisor"]["message"])
    if metrics["saturation"]["saturated"]:
        log.warning("warning: the outputs saturated: %d commands clamped, %.3g / %.3g ms at the ±%g V "
                    "limit (x / y): this scan is not the planned one", metrics["clamps"],
                    1e3 * metrics["saturation"]["time_at_limit_s"]["x"],
                    1e3 * metrics["saturation"]["time_at_limit_s"]["y"], s.scanner.limit_v)


def _set_source(auto, design: ModalModel) -> str:
    """Where the design's uncertainty set came from: the scanner's ``controller.auto``, or the model."""
    from scanctl.feedback.uncertainty import model_uncertainty

    if auto.uncertainty is not None and auto.gain_uncertainty is not None:
        return "controller.auto"
    return model_uncertainty(design)[2]


def summarise(s, table, rec: dict[str, np.ndarray], out: RunOutcome, plan_s: float,
              chk) -> dict[str, Any]:
    """The metrics of one frame's recording (the last frame's are the job's top level)."""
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
    kept, lost = _write(results_dir, files)
    metrics["results"] = {"kept": kept, "lost": lost}
    if lost:
        _rescued(results_dir, files, kept, lost, metrics)


def _write(results_dir: Path, files: dict[str, Callable[[Path], Any]]) -> tuple[list[str], dict[str, str]]:
    """Write each file into the folder; the names kept, and those lost with the reason."""
    kept: list[str] = []
    lost: dict[str, str] = {}
    for name, fn in files.items():
        try:
            fn(results_dir / name)
            kept.append(name)
        except OSError as exc:
            lost[name] = exc.strerror or str(exc)
            log.error("results: could not write %s: %s", results_dir / name, exc)
    return kept, lost


def _rescued(results_dir: Path, files: dict[str, Callable[[Path], Any]], kept: list[str],
             lost: dict[str, str], metrics: dict[str, Any]) -> None:
    """The lost files to the rescue folder; the run recorded faulted, saying where what went."""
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
