"""Rerun telemetry of a run: per-axis time series, the xy raster (paper Fig. 9), loop timing,
the design model's FRF (Fig. 4), with a default blueprint laid out like Figs. 5–9.

Rows are sent in batches with ``rr.send_columns`` (several series per entity and row, the
cheapest form) from the loop's preallocated recording. With a live viewer a background thread
sends what the loop has recorded so far every ``period_s``, so the cycle never waits on it;
with only an ``.rrd`` file everything is sent once the loop has stopped, so the cycle pays
nothing. Units in the viewer are for people: positions in µm, errors in nm, voltages in V.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from plant_sim.modal import ModalModel

log = logging.getLogger(__name__)

__all__ = ["TIMELINE", "FRAME_TIMELINE", "SERIES", "spawn_viewer", "viewer_unreachable", "layout",
           "blueprint",
           "RerunTelemetry", "log_frf_curves"]

TIMELINE = "time"
FRAME_TIMELINE = "frame"  # a job of frames: per-frame errors (metrics["frames"])
SERIES = {"position": ("reference", "measured"), "error": ("error",), "voltage": ("u_ff", "u_fb", "u")}


def viewer_unreachable(url: str, timeout_s: float = 1.0) -> str | None:
    """``host:port`` of a viewer's gRPC URL when nothing accepts a TCP connection there (refused,
    or no answer within ``timeout_s``), else ``None`` (listening, or a URL this does not parse).

    Rerun's gRPC sink keeps trying an address nobody listens on for about 10 s and then waits 5 s
    more at exit, after the run: a viewer that is not there is better said before the run."""
    import socket
    from urllib.parse import urlsplit

    try:
        u = urlsplit(url.removeprefix("rerun+"))
        host, port = u.hostname, u.port
    except ValueError:
        return None
    if not host or not port:
        return None
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return None
    except OSError:
        return f"{host}:{port}"


def spawn_viewer(rec: rr.RecordingStream) -> None:
    """Start a Rerun viewer; the ``rerun`` of this environment is found even when not on PATH."""
    import os
    import sys

    from plant_sim.schema import ServiceError

    bindir = str(Path(sys.executable).parent)
    if bindir not in os.environ.get("PATH", "").split(os.pathsep):
        os.environ["PATH"] = bindir + os.pathsep + os.environ.get("PATH", "")
    try:
        rec.spawn(connect=False, default_blueprint=blueprint())
    except Exception as exc:  # rerun raises plain Exceptions for a missing or failing viewer
        raise ServiceError(f"cannot start a Rerun viewer ({exc.__class__.__name__}); give the URL of a "
                           f"running one with --viewer URL, or save with --rrd PATH") from exc


def layout(root: str = "", name: str | None = None) -> rrb.Horizontal:
    """The views of one run under the entity ``root`` (``""``: the recording's root; ``scanctl
    watch`` puts each scanner under ``/<scanner>``).

    Parameters
    ----------
    root : the entity path the run's entities are under.
    name : the container's name (a tab's title when several are shown).
    """
    axis_views = []
    for ax in ("x", "y"):
        axis_views.append(rrb.Vertical(
            rrb.TimeSeriesView(origin=f"{root}/{ax}/position", name=f"{ax}: reference vs measured (µm)"),
            rrb.TimeSeriesView(origin=f"{root}/{ax}/error", name=f"{ax}: tracking error w_ref - w (nm)"),
            rrb.TimeSeriesView(origin=f"{root}/{ax}/voltage", name=f"{ax}: u_ff, u_fb, u (V)"),
            name=f"{ax} axis",
        ))
    return rrb.Horizontal(
        *axis_views,
        rrb.Vertical(
            rrb.Spatial2DView(origin=f"{root}/raster", name="xy raster (µm)"),
            rrb.Spatial2DView(origin=f"{root}/frf", name="FRF u_x→w_x, u_x→w_y (dB re 1 m/V)"),
            rrb.TimeSeriesView(origin=f"{root}/timing", name="loop timing (µs)"),
            rrb.TimeSeriesView(origin=f"{root}/frames", name="error per frame (nm)"),
        ),
        column_shares=[2, 2, 2],
        name=name,
    )


def blueprint() -> rrb.Blueprint:
    """The default blueprint of a run's recording: :func:`layout` at the root."""
    return rrb.Blueprint(layout(), collapse_panels=True)


class RerunTelemetry:
    """Stream a run to a ``.rrd`` file and/or a viewer.

    Parameters
    ----------
    rrd : path of the recording to save, or None.
    viewer : None, ``"spawn"`` (start a viewer) or a gRPC URL of a running viewer.
    period_s : how often the background thread sends a batch (s).
    design, plant : the design and plant models, whose FRFs go into the recording (optional).
    live : stream batches while the loop runs (default: only when a viewer is given; a file
        alone is written after the loop, so it costs the loop nothing).
    """

    def __init__(self, rrd: str | Path | None = None, viewer: str | None = None,
                 period_s: float = 0.1, design: ModalModel | None = None,
                 plant: ModalModel | None = None, live: bool | None = None):
        self.rec = rr.RecordingStream(application_id="scanctl", recording_id=None)
        sinks = []
        if viewer == "spawn":
            spawn_viewer(self.rec)
            sinks.append(rr.GrpcSink())
        elif viewer:
            sinks.append(rr.GrpcSink(viewer))
        if rrd is not None:
            Path(rrd).parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(rrd)))
        if not sinks:
            raise ValueError("telemetry needs an .rrd path or a viewer")
        self.rec.set_sinks(*sinks, default_blueprint=blueprint())
        self.period_s = period_s
        self.design, self.plant = design, plant
        self.live = bool(viewer) if live is None else live
        self._sent = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.batches = 0

    def start(self, loop, table=None, offset_s: float = 0.0) -> None:
        """Record ``loop`` from its first tick; ``offset_s`` places it on the time line (a later
        frame of a job follows the earlier ones)."""
        self.loop, self.table = loop, table
        self.offset_s = float(offset_s)
        self.frame_starts_s = [*getattr(self, "frame_starts_s", []), self.offset_s]
        self._sent = 0
        self._stop.clear()
        for ax in ("x", "y"):
            for group, names in SERIES.items():
                self.rec.log(f"/{ax}/{group}", rr.SeriesLines(names=list(names)), static=True)
        self.log_frf(self.design, self.plant)
        if self.live:
            self._thread = threading.Thread(target=self._pump, name="rerun-telemetry", daemon=True)
            self._thread.start()

    def _pump(self) -> None:
        while not self._stop.wait(self.period_s):
            try:
                self.send_up_to(self.loop.rec.n)
            except Exception:  # noqa: BLE001 - the final send in stop() reports it
                return

    def send_up_to(self, n: int) -> None:
        lo = self._sent
        if n <= lo:
            return
        rec = self.loop.rec
        sl = slice(lo, n)
        times = rr.TimeColumn(TIMELINE, duration=rec.t[sl] + getattr(self, "offset_s", 0.0))
        for i, ax in enumerate(("x", "y")):
            ref, w = rec.w_ref[sl, i], rec.w[sl, i]
            cols = {
                f"/{ax}/position": np.stack([ref, w], 1) * 1e6,
                f"/{ax}/error": ((ref - w) * 1e9)[:, None],
                f"/{ax}/voltage": np.stack([rec.u_ff[sl, i], rec.u_fb[sl, i], rec.u[sl, i]], 1),
            }
            for path, vals in cols.items():  # a 2-D array: one row of k scalars per tick
                rr.send_columns(path, indexes=[times], columns=rr.Scalars.columns(scalars=vals),
                                recording=self.rec)
        rr.send_columns("/timing/lateness_us", indexes=[times],
                        columns=rr.Scalars.columns(scalars=rec.lateness[sl] * 1e6), recording=self.rec)
        self._sent = n
        self.batches += 1

    def stop(self) -> None:
        """Send what is left and flush; a viewer that went away costs the viewer, not the run."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        try:
            self.send_up_to(self.loop.rec.n)
            self.log_raster()
            self.rec.flush(timeout_sec=10.0)
        except Exception as exc:  # noqa: BLE001 - results are saved whatever the viewer does
            log.warning("warning: telemetry not delivered: %s", exc)

    def log_raster(self) -> None:
        rec = self.loop.rec
        n = rec.n
        step = max(1, n // 20000)  # a path of ≤ 20 k points is plenty on screen
        ref = rec.w_ref[:n:step] * 1e6
        meas = rec.w[:n:step] * 1e6
        # the 2D view's y axis points down: flip y so the raster reads as in Fig. 9
        flip = np.array([1.0, -1.0])
        self.rec.log("/raster/reference", rr.LineStrips2D([ref * flip], colors=[[150, 150, 150]], radii=0.02),
                     static=True)
        self.rec.log("/raster/measured", rr.LineStrips2D([meas * flip], colors=[[230, 80, 40]], radii=0.02),
                     static=True)

    def log_frames(self, frames: list[dict]) -> None:
        """Per-frame RMS and max error (nm) of a job of frames, on the ``frame`` timeline and, at
        each frame's start, on the time line (so the view shows them whichever is active).

        Parameters
        ----------
        frames : the rows of ``metrics["frames"]`` (``frame``, ``rms_x_m``, ``rms_y_m``,
            ``max_x_m``, ``max_y_m``).
        """
        rows = [r for r in frames if r.get("rms_x_m") is not None]
        if not rows:
            return
        starts = getattr(self, "frame_starts_s", [])
        idx = [rr.TimeColumn(FRAME_TIMELINE, sequence=[r["frame"] for r in rows])]
        if len(starts) >= rows[-1]["frame"]:
            idx.append(rr.TimeColumn(TIMELINE, duration=[starts[r["frame"] - 1] for r in rows]))
        try:
            for ax in ("x", "y"):
                vals = np.array([[r[f"rms_{ax}_m"], r[f"max_{ax}_m"]] for r in rows]) * 1e9
                self.rec.log(f"/frames/{ax}", rr.SeriesLines(names=["RMS error", "max error"]), static=True)
                rr.send_columns(f"/frames/{ax}", indexes=idx, columns=rr.Scalars.columns(scalars=vals),
                                recording=self.rec)
            self.rec.flush(timeout_sec=10.0)
        except Exception as exc:  # noqa: BLE001 - results are saved whatever the viewer does
            log.warning("warning: telemetry not delivered: %s", exc)

    def log_frf(self, design: ModalModel | None, plant: ModalModel | None = None) -> None:
        """Bode magnitude (Fig. 4): u_x→w_x and u_x→w_y of the design model and, when known, of
        the plant (:func:`log_frf_curves`)."""
        f = np.geomspace(10.0, 20000.0, 400)
        curves = {}
        for who, model in (("design", design), ("plant", plant)):
            if model is None:
                continue
            H = model.frf(f)
            for name, (i, j) in {"x_to_x": (0, 0), "x_to_y": (1, 0)}.items():
                curves[f"{who}/{name}"] = (f, H[:, i, j])
        colours = {"design/x_to_x": [70, 140, 230], "design/x_to_y": [120, 190, 255],
                   "plant/x_to_x": [230, 90, 40], "plant/x_to_y": [240, 170, 60]}
        log_frf_curves(self.rec, curves, colours)


def log_frf_curves(rec: rr.RecordingStream, curves: dict[str, tuple[np.ndarray, np.ndarray]],
                   colours: dict[str, list[int]]) -> None:
    """Bode magnitudes as a static 2D plot under ``/frf``: x = 100 per decade from 10 Hz, y = dB.

    A time-series view can only plot against the active timeline, so an FRF, whose axis is
    frequency, is drawn as line strips with labelled decade and 20 dB grid points.

    Parameters
    ----------
    rec : the recording.
    curves : entity name (under ``/frf``) -> (frequencies in Hz, complex response in m/V).
    colours : entity name -> RGB.
    """
    db = {k: (100 * np.log10(np.maximum(f, 1e-9) / 10.0), 20 * np.log10(np.maximum(np.abs(h), 1e-30)))
          for k, (f, h) in curves.items()}
    if not db:
        return
    top = np.ceil(max(v.max() for _, v in db.values()) / 20) * 20
    bottom = max(top - 160, np.floor(min(v.min() for _, v in db.values()) / 20) * 20)
    for name, (x, v) in db.items():
        keep = x >= 0
        pts = np.stack([x[keep], -np.maximum(v[keep], bottom)], 1)  # y down in 2D views: plot -dB
        label = name.replace("/", " ").replace("_to_", "→")
        rec.log(f"/frf/{name}", rr.LineStrips2D([pts], colors=[colours.get(name, [200, 200, 200])],
                                                 radii=0.6, labels=[label]), static=True)
    decades = [10, 100, 1000, 10000]
    levels = np.arange(bottom, top + 1, 20)
    grid = [(100 * np.log10(d / 10), -bottom + 6) for d in decades] + [(-25, -lv) for lv in levels]
    labels = [f"{d:g} Hz" for d in decades] + [f"{lv:.0f} dB" for lv in levels]
    rec.log("/frf/grid", rr.Points2D(grid, labels=labels, radii=0.8, colors=[[90, 90, 90]]), static=True)
