"""The whole study: run every registered case, compare the steps, image the grating, draw, report.

``run_study`` is what ``scanctl study`` calls. Layout of ``out``::

    study.md, study.json            the tables and every number (and the paths below)
    fig4_frf.png ... fig9_xy.png    the paper's figures; steps.png, images.png, distortion.png,
                                    learning_frames.png
    images/<case>.png, .gwy         each case's image and its difference from the ideal
    runs/<case>/                    what scanctl run writes: table.npz, run.npz, metrics.json
"""

from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from plant_sim.cache import model_from
from plant_sim.commands import frf_grid
from plant_sim.schema import ConfigError
from scanctl.config.job import load_job
from scanctl.config.scanner import load_scanner
from scanctl.study.cases import CASES, CaseRun, run_case
from scanctl.study.config import StudySettings
from scanctl.study.distortion import distortion
from scanctl.study.report import write_report
from scanctl.study.sample import Grating, ideal_image, image_grid, scan_image
from scanctl.study.steps import step_table

log = logging.getLogger(__name__)

__all__ = ["STEP_COLOURS", "StudyContext", "shown", "case_summary", "run_cases", "image_cases", "run_study"]

STEP_COLOURS = {"step": "#d62728", "zv": "#8c564b", "zvd": "#c49c94"}  # flatness rows: shades of green
_FLAT_GREENS = ("#98df8a", "#2ca02c", "#145a14")


def _named(load, path: Path, field: str):
    """``load(path)``, its ConfigError naming the study's key and the file first."""
    try:
        return load(path)
    except ConfigError as exc:
        raise ConfigError(field, f"{path}: {exc.field}: {exc.reason}") from exc


class StudyContext:
    """What the cases share: settings, job, scanners, models, the driver factory, the output folder."""

    def __init__(self, settings: StudySettings, out: Path, driver_factory):
        self.settings = settings
        self.out = Path(out)
        self.driver_factory = driver_factory
        self.job = _named(load_job, settings.path(settings.job), "study.job")
        self.scanners = {
            "test": _named(load_scanner, settings.path(settings.scanner), "study.scanner"),
            "nominal": _named(load_scanner, settings.path(settings.nominal_scanner), "study.nominal_scanner"),
        }
        self.designs = {k: s.design_model() for k, s in self.scanners.items()}
        self.plants = {k: model_from(s.plant_model_path) for k, s in self.scanners.items()}

    def run(self, c) -> CaseRun:
        """Run case ``c`` (its own runner, else :func:`~scanctl.study.cases.run_case`)."""
        if c.runner is not None:
            return c.runner(c, self)
        folder = self.out / "runs" / c.name
        if folder.exists():
            shutil.rmtree(folder)
        return run_case(
            c,
            self.job,
            self.scanners[c.tube],
            self.designs[c.tube],
            self.driver_factory,
            folder,
            self.settings.safe_speed_fraction,
        )


def shown(path: str | Path) -> str:
    """``path`` relative to the working folder when it is inside it (as a person typed it), else absolute."""
    p = Path(path).resolve()
    try:
        return str(p.relative_to(Path.cwd()))
    except ValueError:
        return str(p)


def case_summary(run: CaseRun, scanner_path: Path) -> dict[str, Any]:
    """A case's entry in ``study.json``: its ``scanctl run --json`` metrics and what it was.

    Parameters
    ----------
    run : the case's run.
    scanner_path : its scanner file.
    """
    c, m = run.case, run.metrics
    keys = (
        "rms_error_m",
        "max_error_m",
        "u_ff_rms_v",
        "u_fb_rms_v",
        "u_peak_v",
        "saturated",
        "ticks",
        "state",
        "reason",
        "result_path",
    )
    return {
        "label": c.label,
        "tube": c.tube,
        "mode": c.mode,
        "citation": c.citation,
        "colour": c.colour,
        "scanner": shown(scanner_path),
        "same_as_run": c.same_as_run,
        "shaper": c.shaper,
        "fast_axis_hz": run.job.scan.fast_axis_hz,
        "frame_s": run.table.duration_s,
        **{k: m.get(k) for k in keys},
    }


def run_cases(ctx: StudyContext) -> dict[str, CaseRun]:
    """Every registered case, in registry order."""
    runs = {}
    for i, c in enumerate(CASES):
        t0 = time.perf_counter()
        runs[c.name] = r = ctx.run(c)
        e = r.metrics["rms_error_m"]
        log.info(
            "case %d/%d %-22s RMS error x %.4g nm, y %.4g nm (%.1f s)",
            i + 1,
            len(CASES),
            c.name,
            e["x"] * 1e9,
            e["y"] * 1e9,
            time.perf_counter() - t0,
        )
    return runs


def image_cases(runs: dict[str, CaseRun], grating: Grating, pixels: int) -> tuple[Any, dict[str, dict]]:
    """The grid, and per imaged case its image, its ideal image and its distortion figures.

    The grid is the first imaged case's raster (all imaged cases scan the same region); each case's
    ideal image bins its own samples, so a perfect trajectory gives exactly its ideal image.

    Parameters
    ----------
    runs : the cases' runs.
    grating : the sample.
    pixels : pixels per line.
    """
    imaged = [r for r in runs.values() if r.case.image]
    if not imaged:
        return None, {}
    a0 = imaged[0].arrays
    grid = image_grid(a0["w_des"], a0["active"], a0["line"], pixels)
    out = {}
    for r in imaged:
        a = r.arrays
        img = scan_image(grating, grid, a["w"], a["w_des"], a["active"], a["line"])
        ideal = ideal_image(grating, grid, a["w_des"], a["active"], a["line"])
        out[r.case.name] = {
            "image": img,
            "ideal": ideal,
            "distortion": distortion(img, ideal, grid.y_centres_m, grating.height_m, grating.pitch_m),
        }
    return grid, out


FIGURE_NOTES = {
    "fig4_frf.png": "Fig. 4: |u_x→w_x| and |u_x→w_y| of the nominal and the test tube (and an "
    "identified model)",
    "fig5_uncompensated_nominal.png": "Fig. 5: the uncompensated raster on the nominal tube: w_x, w_y "
    "against the reference, and the error",
    "fig6_feedforward_nominal.png": "Fig. 6: the flatness feedforward on the nominal tube (error: the sensor "
    "noise)",
    "fig7_feedforward_vs_2dof.png": "Fig. 7: feedforward against 2DOF on the test tube: the tracking error",
    "fig8_components.png": "Fig. 8: the feedforward u_ff and feedback u_fb components of the 2DOF run",
    "fig9_xy.png": "Fig. 9: the xy path, reference against measured (uncompensated, feedforward, 2DOF)",
    "steps.png": "one x step: flatness against ZV/ZVD input shaping, commands and residual vibration",
    "images.png": "the calibration grating as each case images it, and the difference from the ideal image",
    "distortion.png": "RMS height error and RMS edge-position error of each case's image",
    "learning_frames.png": "2DOF + learning: the RMS error of each of the 10 frames, against "
    "feedforward and 2DOF",
}


def _figures(
    out: Path, ctx: StudyContext, runs: dict[str, CaseRun], steps: list, grid, imgs: dict, identified
) -> dict[str, str]:
    from scanctl.study import figures as F

    models = {"nominal": ctx.designs["test"], "test": ctx.plants["test"]}
    if identified is not None:
        models["identified"] = identified
    f = np.unique(np.concatenate([frf_grid(m, 10.0, 20000.0, 400) for m in models.values()]))
    done = [F.fig_frf(out / "fig4_frf.png", models, f)]
    if "nominal-uncompensated" in runs:
        done.append(
            F.fig_tracking(
                out / "fig5_uncompensated_nominal.png",
                runs["nominal-uncompensated"],
                "Fig. 5: uncompensated triangle on the nominal tube: the first mode rings",
            )
        )
    if "nominal-feedforward" in runs:
        done.append(
            F.fig_tracking(
                out / "fig6_feedforward_nominal.png",
                runs["nominal-feedforward"],
                "Fig. 6: flatness feedforward on the nominal tube: tracks to the sensor noise",
            )
        )
    pair = [runs[k] for k in ("feedforward", "2dof") if k in runs]
    if pair:
        done.append(
            F.fig_compare(
                out / "fig7_feedforward_vs_2dof.png",
                pair,
                "Fig. 7: test tube: feedforward alone against 2DOF (the loop removes what the "
                "model mismatch and the coupling leave)",
            )
        )
    if "2dof" in runs:
        done.append(
            F.fig_components(
                out / "fig8_components.png",
                runs["2dof"],
                "Fig. 8: 2DOF on the test tube: the feedforward carries the motion, the feedback corrects",
            )
        )
    xy = [runs[k] for k in ("uncompensated", "feedforward", "2dof") if k in runs]
    if xy:
        done.append(
            F.fig_xy(out / "fig9_xy.png", xy, "Fig. 9: test tube: the xy path, reference against measured")
        )
    if "learning" in runs:
        done.append(
            F.fig_frames(
                out / "learning_frames.png",
                runs["learning"],
                [runs[k] for k in ("feedforward", "2dof") if k in runs],
                "Learning across frames: 2DOF + ILC on the test tube, RMS error per frame",
            )
        )
    colours = dict(STEP_COLOURS)
    flat = [r["name"] for r in steps if r["name"] not in colours]
    colours.update(zip(flat, _FLAT_GREENS, strict=False))
    done.append(
        F.fig_steps(out / "steps.png", steps, ctx.plants["test"], 1.0 / ctx.job.control.rate_hz, colours)
    )
    if imgs:
        h = ctx.settings.sample.height_m
        first = next(iter(imgs.values()))
        done.append(
            F.fig_images(
                out / "images.png",
                grid,
                first["ideal"],
                {k: (runs[k].case.label, v["image"]) for k, v in imgs.items()},
                h,
            )
        )
        done.append(
            F.fig_distortion(
                out / "distortion.png",
                [(runs[k].case.label, runs[k].case.colour, v["distortion"]) for k, v in imgs.items()],
            )
        )
        for k, v in imgs.items():
            F.fig_case_image(
                out / "images" / f"{k}.png",
                grid,
                v["image"],
                v["ideal"],
                runs[k].case.label,
                v["distortion"],
                h,
            )
    return {p.name: str(p) for p in done}


def run_study(
    settings: StudySettings,
    out: str | Path,
    driver_factory,
    backend: str = "sim",
    identified=None,
    figures: bool = True,
) -> dict[str, Any]:
    """Run the study into ``out``; returns the summary (what ``study.json`` holds).

    Parameters
    ----------
    settings : the study config.
    out : the output folder (created).
    driver_factory : ``(setup, Ts) -> Driver`` of the backend every case runs on.
    backend : its name (for the report).
    identified : an identified ModalModel to add to Fig. 4, or ``None``.
    figures : draw the PNGs (``False``: numbers, images and .gwy only).
    """
    from scanctl.study.gwy import save_gwy

    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ctx = StudyContext(settings, out, driver_factory)
    runs = run_cases(ctx)
    job = ctx.job
    sc = job.scan
    delta = sc.range[0] / (sc.lines - 1)  # the raster's x step (line pitch)
    steps = step_table(job, ctx.designs["test"], ctx.plants["test"], delta)
    grating = Grating.of(settings.sample)
    grid, imgs = image_cases(runs, grating, settings.sample.pixels)
    cases = {}
    for name, r in runs.items():
        cases[name] = case_summary(r, ctx.scanners[r.case.tube].path)
        if name in imgs:
            v = imgs[name]
            cases[name]["distortion"] = v["distortion"]
            gwy = save_gwy(
                out / "images" / f"{name}.gwy",
                {
                    f"{r.case.label}: height": v["image"],
                    "ideal image": v["ideal"],
                    "image - ideal": v["image"] - v["ideal"],
                },
                grid.size_m,
            )
            cases[name]["image_gwy"] = str(gwy)
            cases[name]["image_png"] = str(out / "images" / f"{name}.png")
    figs = _figures(out, ctx, runs, steps, grid, imgs, identified) if figures else {}
    sm = settings.sample
    summary: dict[str, Any] = {
        "job": shown(settings.path(settings.job)),
        "scanner": shown(ctx.scanners["test"].path),
        "nominal_scanner": shown(ctx.scanners["nominal"].path),
        "backend": backend,
        "rate_hz": job.control.rate_hz,
        "raster": f"{sc.lines} lines, {sc.range[0] * 1e6:.3g} × {sc.range[1] * 1e6:.3g} µm "
        f"({sc.range_mode}), "
        f"{sc.fast_axis_hz:g} Hz fast axis, {sc.transition_s * 1e3:g} ms transitions",
        "safe_speed_fraction": settings.safe_speed_fraction,
        "sample": f"square pillars, pitch {sm.pitch_m * 1e6:g} µm, height {sm.height_m * 1e9:g} nm, "
        f"duty {sm.duty:g}, sidewalls {sm.edge_width_m * 1e6:g} µm; {sm.pixels} pixels per line",
        "image": None
        if grid is None
        else {
            "rows": int(grid.x_rows_m.size),
            "pixels": grid.pixels,
            "size_m": list(grid.size_m),
            "pixel_m": grid.pixel_m,
            "row_pitch_m": grid.row_pitch_m,
        },
        "cases": cases,
        "distortion_order": [k for k in cases if "distortion" in cases[k]],
        "steps": [{k: v for k, v in r.items() if k != "u"} for r in steps],
        "figures": figs,
        "figure_notes": {k: v for k, v in FIGURE_NOTES.items() if k in figs},
        "study_md": str(out / "study.md"),
        "study_json": str(out / "study.json"),
    }
    summary["wall_s"] = time.perf_counter() - t0
    write_report(out, summary)
    log.info("study written to %s in %.1f s", out, summary["wall_s"])
    return summary
