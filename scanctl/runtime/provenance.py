"""Where a result came from: the job, the scanner, the models, the gains, the software, the seeds.

Every ``metrics.json`` and ``run.npz`` carries this, so a result found on a disk months later
says what produced it without the files that did.
"""

from __future__ import annotations

import dataclasses
import hashlib
import platform
from importlib import metadata
from pathlib import Path
from typing import Any

__all__ = ["PACKAGES", "versions", "file_sha256", "model_file_hash", "provenance"]

PACKAGES = ("scanctl", "numpy", "scipy", "eclipse-zenoh", "rerun-sdk", "scikit-fem", "pyyaml")


def versions() -> dict[str, str | None]:
    """Installed versions of the project and what it computes with (``None``: not installed)."""
    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def file_sha256(path: Path | None) -> str | None:
    """First 16 hex digits of a file's sha256 (``None`` for no file or an unreadable one)."""
    if path is None:
        return None
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]
    except OSError:
        return None


def model_file_hash(path: Path | None) -> str | None:
    """The identity of a model file: a tube YAML's config hash (config, materials and FE code
    version, as the model cache keys it), else the file's sha256."""
    if path is None:
        return None
    if Path(path).suffix in (".yaml", ".yml"):
        from plant_sim.cache import config_hash
        from plant_sim.fe.tube_config import load_tube_config

        return config_hash(load_tube_config(path))
    return file_sha256(path)


def provenance(s: Any, table: Any) -> dict[str, Any]:
    """The provenance block of a run.

    Parameters
    ----------
    s : the run's :class:`scanctl.runtime.run.RunSetup`.
    table : the :class:`scanctl.planning.table.FeedforwardTable` it played.
    """
    from scanctl.planning.planner import model_hash

    sc = s.scanner
    return {
        "job": s.job.to_dict(),
        "job_hash": s.job.hash(),
        "scanner": {"name": sc.name, "path": str(sc.path), "sha256": file_sha256(sc.path)},
        "design_model": {"path": str(sc.design_model_path), "hash": model_hash(s.design)},
        "plant_model": {"path": None if sc.plant_model_path is None else str(sc.plant_model_path),
                        "hash": model_file_hash(sc.plant_model_path)},
        "table_model_hash": table.model_hash,
        "controller": dataclasses.asdict(s.controller),
        "loop": dataclasses.asdict(s.loop),
        "sensor": dataclasses.asdict(s.sensor),
        "dac": dataclasses.asdict(s.dac),
        "amplifier": {"limit_v": sc.limit_v, "slew_v_per_s": sc.slew_v_per_s},
        "seeds": {"sensor_noise": s.sensor.seed},
        "versions": versions(),
    }
