"""Commissioning: from a mounted tube to a scanner that scans, or a clear reason why not.

Through the driver (the same path every job takes): the hysteresis and creep first (optional,
:mod:`scanctl.identify.hysteresis`), then the modes (:func:`scanctl.identify.experiment.identify`,
with the data-driven fit and its gate, :mod:`scanctl.identify.validate`); the identified model
becomes the design model of a new scanner file, whose ``controller.auto`` family is the model's
uncertainty set (``meta["uncertainty"]``: what the measurement knows, with a floor); the auto
gains of every job are designed on that model (:func:`scanctl.feedback.design.controller_for`)
and each loop is checked stable at every corner of the set. Only when every step passes is
``scanner.yaml`` written; the model, its FRF and a report are written either way, so a refusal
can be looked at.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from plant_sim.schema import ConfigError
from scanctl.config.scanner import ScannerConfig

log = logging.getLogger(__name__)

__all__ = ["Commissioned", "LoopReport", "commission", "scanner_yaml", "check_on_set"]


@dataclass
class LoopReport:
    """One job's auto design on the identified model, and its check on the uncertainty set."""

    job: str
    mode: str
    s_max: float
    predicted: dict[str, Any]
    worst_radius: float
    stable: bool


@dataclass
class Commissioned:
    """The outcome: ``ok`` and the reason when not; what was written."""

    ok: bool
    reason: str
    out: Path
    ident: Any = None
    hysteresis: Any = None
    loops: list[LoopReport] = field(default_factory=list)
    files: dict[str, str] = field(default_factory=dict)
    wall_s: float = 0.0
    plant_time_s: float = 0.0


def check_on_set(loop_model, s, Ts: float, f_rel: float, g_rel: float) -> tuple[float, bool]:
    """The largest closed-loop spectral radius at the corners and centre of the uncertainty set
    (every frequency ``× (1 ± f_rel)``, the static gain ``× (1 ± g_rel)``), and whether all are
    stable."""
    from scanctl.feedback.design import scaled_model
    from scanctl.feedback.stability import check_loop

    worst, ok = 0.0, True
    for d in (-f_rel, 0.0, f_rel):
        for g in (-g_rel, 0.0, g_rel):
            chk = check_loop(scaled_model(loop_model, d, g), s, Ts)
            worst, ok = max(worst, chk.spectral_radius), ok and chk.stable
    return worst, ok


def scanner_yaml(scanner: ScannerConfig, model_name: str, unc: dict[str, Any]) -> dict[str, Any]:
    """The raw scanner config with the identified model as its design model (the plant stays the
    scanner's), every other path made absolute, and the auto design's family the model's
    uncertainty set (at least what the scanner had)."""
    from plant_sim.schema import read_yaml

    raw = read_yaml(scanner.path, "scanner config")
    raw["scanner"]["design_model"] = model_name
    if scanner.plant_model_path is not None:
        raw["scanner"]["plant_model"] = str(scanner.plant_model_path)
    base = scanner.path.parent
    backend = raw.get("backend") or {}
    if backend.get("zenoh_config"):
        backend["zenoh_config"] = str((base / backend["zenoh_config"]).resolve())
    daemon = raw.get("daemon") or {}
    if daemon.get("results_dir"):
        daemon["results_dir"] = str((base / daemon["results_dir"]).resolve())
    ctl = raw.setdefault("controller", {})
    auto = ctl.get("auto") or {}
    a0 = scanner.controller.auto
    auto["uncertainty"] = float(max(a0.uncertainty, unc["frequency"]))
    auto["gain_uncertainty"] = float(max(a0.gain_uncertainty, unc["gain"]))
    auto["stability_range"] = float(max(a0.stability_range, 2.5 * auto["uncertainty"]))
    ctl["auto"] = auto
    return raw


def _design_loops(scanner: ScannerConfig, model, jobs: list[Path]) -> list[LoopReport]:
    """The auto design of each job's loop on ``model`` and its check on the uncertainty set."""
    from scanctl.config.job import load_job
    from scanctl.feedback.design import controller_for
    from scanctl.planning.planner import model_hash, plan

    out = []
    unc = model.meta["uncertainty"]
    for path in jobs:
        job = load_job(path)
        mode = job.control.mode
        if mode not in ("feedback", "2dof") or not scanner.controller.is_auto:
            continue
        table = plan(job, scanner, model)
        Ts = 1.0 / job.control.rate_hz
        loop_model = model.with_input_gain(scanner.amp_gain)
        s, d = controller_for(scanner.controller, loop_model, Ts, table, mode, model_hash(model),
                              scanner.amp_gain)
        radius, stable = check_on_set(loop_model, s, Ts, unc["frequency"], unc["gain"])
        out.append(LoopReport(str(path), mode, float(d.s_max), d.predicted, radius, stable))
    return out


def commission(scanner: ScannerConfig, factory, out: Path, jobs: list[Path], hysteresis: bool = False,
               force: bool = False, rate_hz: float = 50_000.0, **experiment: Any) -> Commissioned:
    """Commission the tube behind ``scanner`` into ``out`` (see the module docstring).

    Parameters
    ----------
    scanner : the scanner as it is (its design model the start: the FE model of the tube).
    factory : the driver factory (:func:`scanctl.runtime.backends.driver_factory`).
    out : the folder written: ``model.npz`` (+ ``model.frf.npz``), ``report.md``, ``frf.png`` and,
        when everything passes, ``scanner.yaml``.
    jobs : the jobs whose loops are designed and checked.
    hysteresis : measure the hysteresis and creep first.
    force : write a model that fails the gate (marked ``meta["forced"]``; no scanner file still).
    rate_hz : the identification's rate.
    **experiment : options of :func:`scanctl.identify.experiment.design_experiment`.
    """
    from scanctl.identify.experiment import identify
    from scanctl.identify.report import write_report

    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    (out / "scanner.yaml").unlink(missing_ok=True)  # a scanner file is only there when all passed
    res = Commissioned(False, "", out)
    design = scanner.design_model()
    if hysteresis:
        from scanctl.identify.hysteresis import identify_hysteresis

        log.info("commission: the hysteresis and creep first")
        res.hysteresis = identify_hysteresis(scanner, design, factory, rate_hz=5000.0)
        design = res.hysteresis.model
        res.plant_time_s += res.hysteresis.plant_time_s
    ident = identify(scanner, design, factory, rate_hz=rate_hz, **experiment)
    res.ident, res.plant_time_s = ident, res.plant_time_s + ident.plant_time_s
    model = ident.fit.model
    if not ident.verdict.ok:
        res.reason = "; ".join(ident.verdict.reasons) + f"; {ident.verdict.remedy}"
    if ident.verdict.ok or force:
        if not ident.verdict.ok:
            model.meta["forced"] = True
        _save_model(ident, out, res)
    if ident.verdict.ok:
        try:
            res.loops = _design_loops(scanner, model, jobs)
        except ConfigError as exc:  # a job that cannot be planned on the model: not commissioned
            res.reason = f"a job cannot be planned on the identified model: {exc.field}: {exc.reason}"
        bad = [lp for lp in res.loops if not lp.stable]
        if bad and not res.reason:
            res.reason = "; ".join(f"the auto design for {Path(lp.job).name} is not stable on the model's "
                                   f"uncertainty set (spectral radius {lp.worst_radius:.6f})" for lp in bad)
        if not res.reason:
            raw = scanner_yaml(scanner, "model.npz", model.meta["uncertainty"])
            (out / "scanner.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
            res.files["scanner"] = str(out / "scanner.yaml")
            res.ok = True
    res.wall_s = time.perf_counter() - t0
    res.files.update(write_report(res, scanner))
    return res


def _save_model(ident, out: Path, res: Commissioned) -> None:
    """The FRF (with its noise) and the model, as ``scanctl identify`` writes them."""
    from plant_sim.files import save_npz

    frf = ident.frf
    arrays = {"f_hz": frf.f_hz, "H_re": frf.H.real, "H_im": frf.H.imag, "coherence": frf.coherence,
              "fit_error": np.array(ident.fit.fit_error)}
    if frf.sigma is not None:
        arrays["sigma"] = frf.sigma
    save_npz(out / "model.frf.npz", arrays)
    ident.fit.model.save(out / "model.npz")
    res.files.update(model=str(out / "model.npz"), frf=str(out / "model.frf.npz"))
