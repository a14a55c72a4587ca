"""Raster against spiral, Lissajous and cycloid at the same frame time and pixel pitch (2dof).

Each case scans the same square frame in the same imaging time with lines, turns or Lissajous
crossings one pixel apart: the raster ``N`` lines (fast axis ``N / 2T``), the spiral ``N/2`` turns
(pitch one pixel), the Lissajous chosen by ``frame_s`` and ``resolution``, the cycloid ``N``
turns (its centre drifts one pixel a turn). Each runs on the SIL scanner; the table has per case
the RMS and max tracking error, the image's height and edge errors against its own ideal image
(the raster's binned at the intended positions, as the study does; the patterns' from the
measured positions and, for comparison, at the intended ones), the peak voltage and the frames
per second (imaging time, and the whole table with entry and exit). A figure shows the paths
and the images.

    python -m scanctl.study.pattern_compare OUT_DIR [--pixels 32] [--frame-s 0.064] [--scanner FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["cases", "compare", "main"]


def cases(pixels: int, frame_s: float, size_m: float, rate_hz: float) -> dict[str, dict]:
    """The four jobs (raw mappings) at one frame time and pixel pitch."""
    pitch = size_m / pixels
    ctl = {"mode": "2dof", "rate_hz": rate_hz}
    sq = [size_m, size_m]
    return {
        "raster": {"scan": {"range": sq, "lines": pixels, "fast_axis_hz": pixels / (2 * frame_s),
                            "transition_s": 0.125 * frame_s / pixels * 2}, "control": ctl},
        "spiral": {"scan": {"range": sq, "pattern": "spiral"}, "control": ctl,
                   "spiral": {"frequency_hz": 0.5 * size_m / pitch / frame_s, "pitch_m": pitch}},
        "lissajous": {"scan": {"range": sq, "pattern": "lissajous"}, "control": ctl,
                      "lissajous": {"frame_s": frame_s, "resolution": pixels}},
        "cycloid": {"scan": {"range": sq, "pattern": "cycloid"}, "control": ctl,
                    "cycloid": {"frequency_hz": pixels / frame_s, "pitch_m": pitch}},
    }


def _raster_image(tab, w, grating, pixels) -> tuple[dict, Any, np.ndarray]:
    from scanctl.study.distortion import distortion
    from scanctl.study.sample import ideal_image, image_grid, scan_image

    grid = image_grid(tab.w_des, tab.active, tab.line, pixels)
    img = scan_image(grating, grid, w, tab.w_des, tab.active, tab.line)
    ideal = ideal_image(grating, grid, tab.w_des, tab.active, tab.line)
    return distortion(img, ideal, grid.y_centres_m, grating.height_m, grating.pitch_m), grid, img


def _run(raw: dict, scanner) -> tuple[Any, np.ndarray, dict]:
    import tempfile

    from scanctl.config.job import parse_job
    from scanctl.runtime.run import Run, plan_job, setup, sim_driver

    s = setup(parse_job(raw), scanner)
    tab, plan_s = plan_job(s)
    with tempfile.TemporaryDirectory() as d:
        m = Run(s, sim_driver, Path(d)).run(tab, plan_s)
        w = np.load(Path(d) / "run.npz")["w"]
    return tab, w, m


def compare(out_dir: Path, pixels: int = 32, frame_s: float = 0.064, size_m: float = 10e-6,
            rate_hz: float = 50e3, scanner_path: Path | None = None) -> dict[str, Any]:
    """Run the four cases; write ``patterns.png``, one PNG and ``.gwy`` a pattern, ``patterns.json``."""
    from scanctl.config.scanner import load_scanner
    from scanctl.study.config import load_study
    from scanctl.study.pattern_images import pattern_images
    from scanctl.study.sample import Grating

    study = load_study(None)
    scanner = load_scanner(scanner_path or study.path(study.scanner))
    grating = Grating.of(study.sample)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows, shown = {}, {}
    for name, raw in cases(pixels, frame_s, size_m, rate_hz).items():
        print(f"{name} ...", file=sys.stderr, flush=True)
        tab, w, m = _run(raw, scanner)
        if name == "raster":
            d, grid, img = _raster_image(tab, w, grating, pixels)
            other = None
        else:
            d = pattern_images(tab, w, grating, pixels, out_dir, name)
            other = d["other"]["intended"]
            from scanctl.study.scatter import pattern_image, pixel_grid

            grid = pixel_grid((0.0, 0.0), (size_m, size_m), pixels)
            img = pattern_image(grating, grid, w, tab.w_des, tab.active)
        imaging = float(tab.active.sum()) / tab.rate_hz
        rows[name] = {"rms_error_m": m["rms_error_m"], "max_error_m": m["max_error_m"],
                      "u_peak_v": max(tab.meta["u_peak_v"].values()), "image": d, "image_intended": other,
                      "tones_hz": tab.meta.get("tones_hz", [raw["scan"].get("fast_axis_hz")]),
                      "fps_imaging": 1.0 / imaging, "fps_table": 1.0 / tab.duration_s,
                      "saturated": m["saturated"]}
        shown[name] = (tab, w, grid, img)
    _figure(out_dir / "patterns.png", shown, rows, grating.height_m)
    (out_dir / "patterns.json").write_text(json.dumps(rows, indent=1, default=str))
    return rows


def _figure(path: Path, shown: dict, rows: dict, height_m: float) -> Path:
    from scanctl.study.figures import _image_axes, _plt, _save

    plt = _plt()
    fig, axs = plt.subplots(2, len(shown), figsize=(4.2 * len(shown), 8.4))
    for k, (name, (tab, w, grid, img)) in enumerate(shown.items()):
        a = np.flatnonzero(tab.active[: len(w)])
        ax = axs[0, k]
        ax.plot(tab.w_des[:, 1] * 1e6, tab.w_des[:, 0] * 1e6, color="0.75", lw=0.4)
        ax.plot(w[a, 1] * 1e6, w[a, 0] * 1e6, color="C0", lw=0.4)
        ax.set_aspect("equal")
        ax.set_title(f"{name}: RMS error {1e9 * max(rows[name]['rms_error_m'].values()):.3g} nm", fontsize=9)
        ax.set_xlabel("y [µm]")
        ax.set_ylabel("x [µm]")
        cm = plt.get_cmap("afmhot").with_extremes(bad="0.6")
        d = rows[name]["image"]
        rms_h = d["rms_height_error_m"]
        _image_axes(axs[1, k], grid, np.ma.masked_invalid(img),
                    f"height error {1e9 * (rms_h or 0):.3g} nm RMS", height_m * 1e9, cm)
    fig.tight_layout()
    return _save(fig, path)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m scanctl.study.pattern_compare",
                                description=__doc__.split("\n")[0])
    p.add_argument("out_dir", type=Path)
    p.add_argument("--pixels", type=int, default=32)
    p.add_argument("--frame-s", type=float, default=0.064)
    p.add_argument("--rate-hz", type=float, default=50e3)
    p.add_argument("--scanner", type=Path, default=None,
                   help="scanner config (default: the study's, configs/scanner-sil.yaml: the test tube)")
    a = p.parse_args(argv)
    rows = compare(a.out_dir, a.pixels, a.frame_s, rate_hz=a.rate_hz, scanner_path=a.scanner)
    print(json.dumps(rows, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
