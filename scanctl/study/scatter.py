"""Images of a non-raster scan: scattered samples onto the pixel grid, from where the tip was.

A spiral, Lissajous or cycloid scan visits no pixel centre on purpose; every active sample is a
height at a position the sensor measured (Ziegler et al., Nanotechnology 24:335703, 2013: every
sample used). The image is their piecewise-linear interpolant over the Delaunay triangulation
of the positions (:func:`scipy.interpolate.griddata`, ``method="linear"``), evaluated at the
pixel centres. Linear over Delaunay because it is exact on planes and local (a sample moves only
its own triangles), it never overshoots (a grating's steps get no invented ringing, which the
cubic Clough–Tocher interpolant adds, and no staircase, which the nearest sample gives), and it is
in scipy (natural-neighbour interpolation is as local and smoother, but needs a library this
project does not carry).

A pixel no sample reached is NaN: outside the samples' convex hull (a spiral's corners), or
farther than ``reach`` (default one pixel pitch) from every sample (a gap between turns wider
than a pixel, the hole inside a constant-linear-velocity spiral) — a triangle across such a gap
would otherwise paint a surface nobody measured.

``placement`` says where a sample is put: ``measured`` (the sensor's position: what
"imaged from where the tip was" means, and what such instruments do) or ``intended`` (the
planned position, as the raster's image is binned: tracking errors then move features).
The ideal image is the same construction with the intended positions as both, so a perfect
scanner gives it exactly and :func:`scanctl.study.distortion.distortion` applies unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scanctl.study.sample import Grating

__all__ = ["PLACEMENTS", "PixelGrid", "pixel_grid", "scattered_image", "pattern_image", "pattern_ideal"]

PLACEMENTS = ("measured", "intended")


@dataclass(frozen=True)
class PixelGrid:
    """Rows along x and columns along y (the raster image's orientation), centres in m."""

    x_m: np.ndarray
    y_m: np.ndarray

    @property
    def pixel_m(self) -> float:
        return float(self.y_m[1] - self.y_m[0]) if self.y_m.size > 1 else 0.0

    @property
    def row_pitch_m(self) -> float:
        return float(self.x_m[1] - self.x_m[0]) if self.x_m.size > 1 else 0.0

    # the raster grid's names (:class:`scanctl.study.sample.ImageGrid`), for the study's figures
    @property
    def x_rows_m(self) -> np.ndarray:
        return self.x_m

    @property
    def y0_m(self) -> float:
        return float(self.y_m[0] - 0.5 * self.pixel_m)

    @property
    def y1_m(self) -> float:
        return float(self.y_m[-1] + 0.5 * self.pixel_m)

    @property
    def size_m(self) -> tuple[float, float]:
        """(width along the columns, height along the rows), m (as :func:`save_gwy` wants it)."""
        return self.y_m.size * self.pixel_m, self.x_m.size * self.row_pitch_m


def pixel_grid(center: tuple[float, float], frame_m: tuple[float, float], pixels: int) -> PixelGrid:
    """``pixels × pixels`` centres over the frame ``frame_m`` (x, y) about ``center``."""
    cx, cy = center
    fx, fy = frame_m
    k = (np.arange(pixels) + 0.5) / pixels - 0.5
    return PixelGrid(cx + fx * k, cy + fy * k)


def scattered_image(grid: PixelGrid, xy: np.ndarray, values: np.ndarray, reach_m: float | None = None
                    ) -> np.ndarray:
    """``values`` at the positions ``xy`` (N, 2) on the grid (rows x, columns y); NaN where no
    sample reached (outside the hull or farther than ``reach_m``, default one pixel pitch)."""
    from scipy.interpolate import griddata
    from scipy.spatial import cKDTree

    X, Y = np.meshgrid(grid.x_m, grid.y_m, indexing="ij")
    pts = np.stack([X.ravel(), Y.ravel()], axis=1)
    img = griddata(xy, values, pts, method="linear")
    reach = grid.pixel_m if reach_m is None else reach_m
    d, _ = cKDTree(xy).query(pts, k=1, distance_upper_bound=reach)
    img[~np.isfinite(d)] = np.nan
    return img.reshape(X.shape)


def pattern_image(grating: Grating, grid: PixelGrid, w: np.ndarray, w_des: np.ndarray, active: np.ndarray,
                  placement: str = "measured") -> np.ndarray:
    """The image (rows x, columns y) of heights sampled at the measured ``w`` (m).

    Parameters
    ----------
    grating : the sample.
    grid : the pixel grid.
    w : (N, 2) the measured tip positions, m.
    w_des : (N, 2) the intended positions, m.
    active : (N,) the imaging samples.
    placement : ``measured`` (put each sample at ``w``) or ``intended`` (at ``w_des``).
    """
    if placement not in PLACEMENTS:
        raise ValueError(f"placement must be one of {PLACEMENTS}, got {placement!r}")
    n = min(len(w), len(w_des), len(active))
    act = np.flatnonzero(active[:n])
    h = grating.height(w[act, 0], w[act, 1])
    where = w if placement == "measured" else w_des
    return scattered_image(grid, where[act], h)


def pattern_ideal(grating: Grating, grid: PixelGrid, w_des: np.ndarray, active: np.ndarray) -> np.ndarray:
    """The image of a perfect scanner on the same pattern (every sample where it was intended)."""
    return pattern_image(grating, grid, w_des, w_des, active, "intended")
