"""A pattern run's image, as the study makes the raster's: PNG, ``.gwy`` and the distortion figures.

:func:`pattern_images` takes the planned table and the measured positions of a run (``run.npz``'s
``w``), rebuilds the image of the study's grating (:mod:`scanctl.study.scatter`) with the samples at
their measured and at their intended positions, and reads both against the ideal image with the
study's metrics (:func:`scanctl.study.distortion.distortion`). Unreached pixels are NaN in the
arrays, grey in the PNG, and 0 in the ``.gwy`` with a ``reached`` mask channel beside them (1:
some sample within a pixel, 0: none).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from scanctl.study.distortion import distortion
from scanctl.study.gwy import save_gwy
from scanctl.study.sample import Grating
from scanctl.study.scatter import PixelGrid, pattern_ideal, pattern_image, pixel_grid

__all__ = ["pattern_images", "fig_pattern"]


def fig_pattern(path: Path, grid: PixelGrid, w_des: np.ndarray, w: np.ndarray, active: np.ndarray,
                image: np.ndarray, ideal: np.ndarray, label: str, d: dict[str, Any], height_m: float) -> Path:
    """The path (intended, and measured), the image (nm, unreached grey) and image − ideal (nm)."""
    from scanctl.study.figures import _image_axes, _nm, _plt, _save

    plt = _plt()
    fig, axs = plt.subplots(1, 3, figsize=(15, 5.2))
    a = np.flatnonzero(active[: len(w)])
    axs[0].plot(w_des[:, 1] * 1e6, w_des[:, 0] * 1e6, color="0.7", lw=0.5, label="planned (entry, exit)")
    axs[0].plot(w[a, 1] * 1e6, w[a, 0] * 1e6, color="C0", lw=0.5, label="measured, imaging")
    axs[0].set_aspect("equal")
    axs[0].set_xlabel("y [µm]")
    axs[0].set_ylabel("x [µm]")
    axs[0].set_title(f"path: {label}", fontsize=9)
    axs[0].legend(fontsize=7, loc="upper right")
    for ax, img, title, vmax, cmap, sym in (
            (axs[1], image, "image (grey: no sample reached)", height_m * 1e9, "afmhot", False),
            (axs[2], image - ideal, "image − ideal image", None, "RdBu_r", True)):
        if vmax is None:
            vmax = max(float(np.nanmax(np.abs(img))) * 1e9 if np.isfinite(img).any() else 0.0, 1e-3)
        cm = plt.get_cmap(cmap).with_extremes(bad="0.6")
        im = _image_axes(ax, grid, np.ma.masked_invalid(img), title, vmax, cm, sym=sym)
        fig.colorbar(im, ax=ax, label="[nm]", shrink=0.8)
    fig.suptitle(f"{label}: RMS height error {_nm(d['rms_height_error_m'])}, RMS edge error "
                 f"{_nm(d['rms_edge_error_m'])}, {100 * d['reached_fraction']:.1f} % of the pixels reached",
                 fontweight="bold")
    fig.tight_layout()
    return _save(fig, path)


def pattern_images(table: Any, w: np.ndarray, grating: Grating, pixels: int, out_dir: str | Path,
                   label: str = "pattern", placement: str = "measured", figure: bool = True
                   ) -> dict[str, Any]:
    """Image a pattern run: ``<label>.png``, ``<label>.gwy`` in ``out_dir``; returns the figures.

    Parameters
    ----------
    table : the run's :class:`scanctl.planning.table.FeedforwardTable`.
    w : (N, 2) the measured positions of the run (its first ``table.samples`` ticks are used).
    grating : the sample (e.g. ``Grating.of(load_study(None).sample)``).
    pixels : pixels a side over the job's ``scan.range`` frame.
    out_dir : where the files go.
    label : the files' stem and the figure's title.
    placement : where the image puts each sample (``measured`` or ``intended``).
    figure : write the PNG (matplotlib: ~2 s); the ``.gwy`` is always written.

    Returns
    -------
    dict : the distortion figures for ``placement`` (and, under ``other``, for the other
        placement), ``reached_fraction``, ``pixel_m`` and the files written.
    """
    scan = table.meta["job"]["scan"]
    grid = pixel_grid(tuple(scan.get("center", (0.0, 0.0))), tuple(scan["range"]), pixels)
    n = min(len(w), table.samples)
    w, w_des, act = np.asarray(w[:n], float), table.w_des[:n], table.active[:n]
    ideal = pattern_ideal(grating, grid, w_des, act)
    cols = grid.y_m
    figures = {}
    for where in ("measured", "intended"):
        img = pattern_image(grating, grid, w, w_des, act, where)
        figures[where] = (img, distortion(img, ideal, cols, grating.height_m, grating.pitch_m))
    image, d = figures[placement]
    reached = np.isfinite(image)
    d = {**d, "placement": placement, "reached_fraction": float(reached.mean()), "pixel_m": grid.pixel_m,
         "other": {k: v[1] for k, v in figures.items() if k != placement}}
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    gwy = save_gwy(out / f"{label}.gwy", {f"{label} ({placement} positions)": image, "ideal": ideal,
                                          "reached": reached.astype(float)}, grid.size_m)
    d["files"] = {"gwy": str(gwy)}
    if figure:
        d["files"]["png"] = str(fig_pattern(out / f"{label}.png", grid, w_des, w, act, image, ideal, label, d,
                                            grating.height_m))
    return d
