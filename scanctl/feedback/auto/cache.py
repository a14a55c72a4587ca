"""The controller a job runs, and the design cache.

Designs are cached in ``$SCANCTL_CACHE/designs`` by a hash of everything they depend on
(:func:`gains_key`: the design model's hash, the rate, the amplifier gain, ``controller.auto`` and
the raster's :class:`RasterFeatures`), written atomically; the per-rate base is cached beside them
(``base-<key>.json``) so that every later job at that rate starts from it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from plant_sim.files import atomic_write
from plant_sim.modal import ModalModel
from scanctl.config.controller import AutoSettings, ControllerSettings
from scanctl.feedback.auto import gains as _gains
from scanctl.feedback.auto.gains import AutoGains
from scanctl.feedback.auto.method import GAINS_VERSION
from scanctl.feedback.uncertainty import resolve_auto

log = logging.getLogger(__name__)

__all__ = ["RasterFeatures", "features_of", "gains_key", "gains_dir", "job_controller"]


def gains_dir() -> Path:
    """``$SCANCTL_CACHE/designs``, next to the model cache."""
    from plant_sim.cache import cache_dir

    return cache_dir().parent / "designs"


@dataclass(frozen=True)
class RasterFeatures:
    """What of a job its design depends on (besides the model and the rate).

    The loop is linear, so the range and the centre do not matter (each error channel is
    normalised); the shape of the raster in time does.
    """

    mode: str  # 2dof (the loop corrects the feedforward) or feedback (it tracks the raster alone)
    fast_axis_hz: float
    lines: int
    transition_s: float  # as planned (the planner may lengthen the job's)
    approach_s: float
    range_mode: str
    planner: tuple[tuple[str, Any], ...]  # the planner's settings (they shape u_ff)

    def as_dict(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "planner": dict(self.planner)}


def features_of(table: Any, mode: str) -> RasterFeatures:
    """The :class:`RasterFeatures` of a planned table (``table.meta``) run in ``mode``.

    Parameters
    ----------
    table : a :class:`scanctl.planning.table.FeedforwardTable`.
    mode : ``2dof`` or ``feedback``.
    """
    m = table.meta
    return RasterFeatures(mode, round(0.5 / float(m["line_s"]), 9), int(m["lines"]),
                          round(float(m["transition_s"]), 12), round(float(m["approach_s"]), 12),
                          str(m["range_mode"]), tuple(sorted(dict(m["planner"]).items())))


def gains_key(model_hash: str, rate_hz: float, amp_gain: float, auto: AutoSettings,
              features: RasterFeatures | None) -> str:
    """sha256 (24 hex) of everything a design depends on (``features=None``: the rate's base).

    Parameters
    ----------
    model_hash : the design model's hash (:func:`scanctl.planning.planner.model_hash`).
    rate_hz : the control rate.
    amp_gain : ``dac.amp_gain`` (the loop sees the model through it).
    auto : the ``controller.auto`` settings (bounds and structure).
    features : the raster's, or ``None`` for the per-rate base.
    """
    blob = json.dumps({"version": GAINS_VERSION, "model": model_hash, "rate_hz": float(rate_hz),
                       "amp_gain": float(amp_gain), "auto": dataclasses.asdict(auto),
                       "raster": None if features is None else features.as_dict()}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:24]


def _load(path: Path) -> AutoGains | None:
    try:
        d = AutoGains.from_json(json.loads(path.read_text()))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        log.warning("design cache entry %s unreadable (%s): designing again", path, exc)
        return None
    return d


def _load_base(path: Path) -> np.ndarray | None:
    """The cached per-rate base's parameters, or ``None`` (absent or unreadable)."""
    if not path.is_file():
        return None
    try:
        return np.array(json.loads(path.read_text())["theta"], float)
    except (OSError, ValueError, KeyError, TypeError):
        return None


def job_controller(controller: ControllerSettings, model: ModalModel, Ts: float, table: Any,
                   mode: str, model_hash: str, amp_gain: float = 1.0, cache: bool = True
                   ) -> tuple[ControllerSettings, AutoGains | None]:
    """The controller a job runs: ``controller`` itself when its gains are fixed, else the
    design for this job (from the cache when it was designed before).

    Parameters
    ----------
    controller : the scanner's ``controller`` section.
    model : the design model as the loop sees it (``with_input_gain(amp_gain)``).
    Ts : the job's period.
    table : the job's table, planned on the design model.
    mode : the job's mode (only ``feedback`` and ``2dof`` close a loop).
    model_hash : the design model's hash (the cache key's).
    amp_gain : ``dac.amp_gain`` (in the key).
    cache : read and write ``$SCANCTL_CACHE/designs``.
    """
    if not controller.is_auto:
        return controller, None
    mode = "feedback" if mode == "feedback" else "2dof"
    feats = features_of(table, mode)
    rate = 1.0 / Ts
    auto = resolve_auto(controller.auto, model)  # the set: the job's, else the design model's (in the key)
    key = gains_key(model_hash, rate, amp_gain, auto, feats)
    path = gains_dir() / f"{key}.json"
    t0 = time.perf_counter()
    if cache and path.is_file():
        d = _load(path)
        if d is not None and d.key == key:
            d.settings = dataclasses.replace(d.settings, antiwindup=controller.antiwindup)
            d.auto_settings = auto
            log.info("auto gains from the cache (%s, %.1f ms)", path.name, 1e3 * (time.perf_counter() - t0))
            return d.settings, d
    base_path = gains_dir() / f"base-{gains_key(model_hash, rate, amp_gain, auto, None)}.json"
    base = _load_base(base_path) if cache else None
    d, base_theta = _gains.auto_gains(model, Ts, table, mode, auto, controller.antiwindup, base)
    d.key, d.features, d.auto_settings = key, feats.as_dict(), auto
    if cache:
        atomic_write(path, lambda fh: fh.write(json.dumps(d.to_json(), indent=1).encode()))
        if base is None:
            blob = {"theta": [float(v) for v in base_theta], "rate_hz": rate, "version": GAINS_VERSION}
            atomic_write(base_path, lambda fh: fh.write(json.dumps(blob).encode()))
    return d.settings, d
