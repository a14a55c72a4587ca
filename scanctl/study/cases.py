"""The study's cases: a registry of what runs, and how one case runs.

Every case runs through :func:`scanctl.runtime.run.setup`, :func:`~scanctl.runtime.run.plan_job`
and a :class:`~scanctl.runtime.run.Run`, the code path of ``scanctl run``, with its results
folder; a case whose job and scanner ``scanctl run`` can name gives the same numbers as
``scanctl run --mode MODE --json`` (a test compares them). A baseline that changes the command
(an input-shaped triangle) replaces the table's uncompensated command before the run.

To add a case, :func:`register` a :class:`Case` (or append to :data:`CASES`); everything
downstream (table, images, distortion, figures, ordering) loops over the registry.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from scanctl.config.job import Job
from scanctl.config.scanner import ScannerConfig
from scanctl.runtime.run import Run, RunSetup, plan_job, setup
from scanctl.study.shaping import shape, shaper

__all__ = ["Case", "CaseRun", "CASES", "DISTORTION_ORDER", "register", "case", "first_mode", "run_case"]


@dataclass(frozen=True)
class Case:
    """One run of the study.

    Attributes
    ----------
    name : key in study.json, folder name.
    label : for people (legends, table).
    tube : ``test`` (the SIL scanner: design model nominal, plant the test tube) or ``nominal``.
    mode : the job's ``control.mode``.
    colour : the case's colour in every figure.
    citation : where the method comes from (baselines).
    shaper : ``zv`` / ``zvd``: the uncompensated command is input-shaped on the design model's
        first mode (advanced by the shaper's centroid, so the raster is not delayed).
    safe_speed : the fast axis slowed to ``safe_speed_fraction · f1`` of the design model.
    image : the case gets an AFM image (and a distortion figure).
    frames : frames scanned (``scan.frames``); the image and the errors are the last frame's.
    learning : the job's ``learning.mode`` (``ilc``: learned between the frames, the section's
        defaults otherwise, as ``configs/jobs/paper-raster-ilc.yaml``).
    runner : ``runner(case, context) -> CaseRun`` instead of :func:`run_case` (a case that
        needs another loop, e.g. learning over frames).
    """

    name: str
    label: str
    tube: str
    mode: str
    colour: str
    citation: str = ""
    shaper: str | None = None
    safe_speed: bool = False
    image: bool = False
    frames: int = 1
    learning: str = "none"
    runner: Callable[[Case, Any], CaseRun] | None = None

    @property
    def same_as_run(self) -> bool:
        """``scanctl run --mode MODE`` on the study's job and scanner runs exactly this case."""
        return (self.shaper is None and not self.safe_speed and self.runner is None and self.frames == 1
                and self.learning == "none")


@dataclass
class CaseRun:
    """What a case left: its metrics (``scanctl run --json``'s object), per-tick arrays, table, job."""

    case: Case
    metrics: dict[str, Any]
    arrays: dict[str, np.ndarray]
    table: Any
    job: Job
    setup: RunSetup


CASES: list[Case] = [
    Case(
        "nominal-uncompensated",
        "uncompensated, nominal tube (Fig. 5)",
        "nominal",
        "uncompensated",
        "#d62728",
        "paper §4.2, Fig. 5",
    ),
    Case(
        "nominal-feedforward",
        "feedforward, nominal tube (Fig. 6)",
        "nominal",
        "feedforward",
        "#2ca02c",
        "paper §3, eq. (13), Fig. 6",
    ),
    Case("uncompensated", "uncompensated", "test", "uncompensated", "#d62728", "paper §4.2", image=True),
    Case(
        "safe-speed",
        "uncompensated at the safe speed (f1/10)",
        "test",
        "uncompensated",
        "#ff9896",
        "the conventional rule: fast axis ≲ f1/10 (e.g. the survey of Devasia, Eleftheriou & "
         "Moheimani, IEEE TCST 15, 2007)",
        safe_speed=True,
        image=True,
    ),
    Case(
        "zv",
        "ZV input shaping",
        "test",
        "uncompensated",
        "#8c564b",
        "Singer & Seering 1990",
        shaper="zv",
        image=True,
    ),
    Case(
        "zvd",
        "ZVD input shaping",
        "test",
        "uncompensated",
        "#c49c94",
        "Singer & Seering 1990",
        shaper="zvd",
        image=True,
    ),
    Case(
        "feedback",
        "feedback only (PI + damping + resonators)",
        "test",
        "feedback",
        "#9467bd",
        "the job's auto-designed loop without u_ff (docs/feedback.md: PI + resonators + damped shaping "
        "terms); PI + damping as in the survey of Devasia, Eleftheriou & Moheimani, IEEE TCST 15, 2007",
        image=True,
    ),
    Case(
        "feedforward",
        "feedforward (flatness)",
        "test",
        "feedforward",
        "#2ca02c",
        "paper §3, eq. (13)",
        image=True,
    ),
    Case("2dof", "2DOF (feedforward + feedback)", "test", "2dof", "#1f77b4", "paper §4, Fig. 3", image=True),
    Case(
        "learning",
        "2DOF + learning (ILC, 10 frames)",
        "test",
        "2dof",
        "#17becf",
        "model-inverse ILC with a zero-phase Q (Bristow, Tharayil & Alleyne 2006; Tien, Zou & "
        "Devasia 2005): scanctl/learning",
        image=True,
        frames=10,
        learning="ilc",
    ),
]

# the cases the distortion must order as their errors do, worst first (tests/test_study.py)
DISTORTION_ORDER: list[str] = ["uncompensated", "feedforward", "2dof", "learning"]


def register(c: Case) -> Case:
    """Add a case to the registry (a name already there is replaced in place)."""
    for i, old in enumerate(CASES):
        if old.name == c.name:
            CASES[i] = c
            return c
    CASES.append(c)
    return c


def case(name: str) -> Case:
    """The registered case ``name``."""
    for c in CASES:
        if c.name == name:
            return c
    raise KeyError(f"no study case {name!r}: {[c.name for c in CASES]}")


def first_mode(design) -> tuple[float, float]:
    """(f, ζ) of the design model's lowest mode: what the baselines are tuned to, Hz."""
    k = int(np.argmin(design.f_hz))
    return float(design.f_hz[k]), float(np.asarray(design.zeta)[k])


def case_job(c: Case, job: Job, design, fraction: float) -> Job:
    """The job of case ``c``: the study's job in the case's mode (and speed)."""
    scan = job.scan
    if c.safe_speed:
        scan = replace(scan, fast_axis_hz=fraction * first_mode(design)[0])
    scan = replace(scan, frames=c.frames)
    return replace(job, scan=scan, control=replace(job.control, mode=c.mode),
                   learning=replace(job.learning, mode=c.learning))


def run_case(
    c: Case, job: Job, scanner: ScannerConfig, design, driver_factory, out: Path, safe_fraction: float
) -> CaseRun:
    """Run case ``c`` like ``scanctl run`` does, into ``out`` (table.npz, run.npz, metrics.json).

    Parameters
    ----------
    c : the case.
    job : the study's job (its mode and speed are the case's).
    scanner : the case's scanner config.
    design : the scanner's design model.
    driver_factory : ``(setup, Ts) -> Driver``.
    out : the case's results folder.
    safe_fraction : the safe speed as a fraction of f1.
    """
    job_c = case_job(c, job, design, safe_fraction)
    s = setup(job_c, scanner, design=design)
    table, plan_s = plan_job(s)
    if c.shaper is not None:
        f1, z1 = first_mode(design)
        sh = shaper(c.shaper, f1, z1)
        u = shape(table.u_unc, sh, table.Ts, advance=True)
        table = replace(
            table,
            u_unc=u,
            meta={
                **table.meta,
                "shaper": {
                    "kind": sh.kind,
                    "f_hz": f1,
                    "zeta": z1,
                    "times_s": sh.times_s.tolist(),
                    "amplitudes": sh.amplitudes.tolist(),
                    "advance_s": sh.centroid_s,
                },
            },
        )
    m = Run(s, driver_factory, out).run(table, plan_s)
    with np.load(out / "run.npz") as z:
        arrays = {k: z[k] for k in z.files if k != "meta"}
    return CaseRun(c, m, arrays, table, job_c, s)
