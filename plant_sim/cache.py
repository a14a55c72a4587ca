"""Content-hashed cache of built modal models: the same config is never solved twice."""

from __future__ import annotations

import os
from pathlib import Path

from . import __version__
from .fem import Progress, build_model
from .modal import ModalModel, load_model
from .schema import ConfigError
from .tube_config import TubeConfig, load_tube_config

# Bump when the FE code changes what a config produces, so old cache entries are not reused.
MODEL_FORMAT = "fe-2"  # fe-2: electrode rotation, quadrant offsets, drive imbalance


def cache_dir() -> Path:
    root = os.environ.get("SCANCTL_CACHE") or Path.home() / ".cache" / "scanctl"
    return Path(root) / "models"


def config_hash(cfg: TubeConfig) -> str:
    return cfg.content_hash(f"{__version__}/{MODEL_FORMAT}")


def build_cached(cfg: TubeConfig, progress: Progress | None = None) -> tuple[ModalModel, Path, bool]:
    """Return ``(model, path, cache_hit)``; builds and stores the model on a miss.

    A cache entry that cannot be read (truncated, wrong format) is rebuilt, not trusted.
    """
    h = config_hash(cfg)
    path = cache_dir() / f"{h}.npz"
    if path.exists():
        try:
            model = load_model(path)
            if model.meta.get("config_hash") == h:
                return model, path, True
        except ConfigError:
            pass
        if progress:
            progress(f"cache entry {path} unreadable or stale: rebuilding")
    model = build_model(cfg, progress)
    model.meta["config_hash"] = h
    model.save(path)
    return model, path, False


def model_from(source: str | Path, progress: Progress | None = None) -> ModalModel:
    """A model from a ``.npz`` file, or from a tube YAML (built or taken from the cache)."""
    p = Path(source)
    if p.suffix == ".npz":
        return load_model(p)
    if p.suffix in (".yaml", ".yml"):
        return build_cached(load_tube_config(p), progress)[0]
    raise ConfigError(str(source), "a model is a .npz file or a tube config .yaml")
