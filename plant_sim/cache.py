"""Content-hashed cache of built modal models: the same config is never solved twice."""

from __future__ import annotations

import contextlib
import logging
import os
from pathlib import Path

from plant_sim import __version__
from plant_sim.fe.tube_config import TubeConfig, load_tube_config
from plant_sim.modal import ModalModel, load_model
from plant_sim.schema import ConfigError

log = logging.getLogger(__name__)

__all__ = ["MODEL_FORMAT", "cache_dir", "config_hash", "build_cached", "model_from"]

# Bump when the FE code changes what a config produces, so old cache entries are not reused.
MODEL_FORMAT = "fe-2"  # fe-2: residual static compliance; electrode rotation, offsets, imbalance


def cache_dir() -> Path:
    root = os.environ.get("SCANCTL_CACHE") or Path.home() / ".cache" / "scanctl"
    return Path(root) / "models"


def config_hash(cfg: TubeConfig) -> str:
    return cfg.content_hash(f"{__version__}/{MODEL_FORMAT}")


def build_model(cfg: TubeConfig) -> ModalModel:
    """:func:`plant_sim.fe.fem.build_model`, imported when a model is built (the FE stack, scipy's
    sparse solvers and scikit-fem, is half a second of every command's start otherwise)."""
    from plant_sim.fe.fem import build_model as build

    return build(cfg)


def build_cached(cfg: TubeConfig) -> tuple[ModalModel, Path, bool]:
    """Return ``(model, path, cache_hit)``; builds and stores the model on a miss.

    A cache entry that cannot be read (truncated, wrong format) is rebuilt, not trusted. A tube
    with hysteresis or creep is the FE model of its linear part (built, or taken from the cache,
    once for both) behind its nonlinearity, stored as its own file so a plant process can load it.
    Processes that miss the same entry at once build it once: the first holds the entry's lock
    (``<hash>.lock``, an advisory ``flock``) while it builds, the others wait for it and load.
    """
    h = config_hash(cfg)
    path = cache_dir() / f"{h}.npz"
    model = _cached(path, h)
    if model is not None:
        return model, path, True
    with _entry_lock(path):
        model = _cached(path, h, quiet=True)  # built by another process while this one waited
        if model is not None:
            return model, path, True
        if cfg.linear:
            model = build_model(cfg)
        else:
            linear, _, _ = build_cached(cfg.fe_part())
            model = linear.with_nonlinearity(*cfg.nonlinearity())
            model.meta["fe_config_hash"] = linear.meta["config_hash"]
        model.meta["config_hash"] = h
        model.save(path)
    return model, path, False


def _cached(path: Path, h: str, quiet: bool = False) -> ModalModel | None:
    """The cache entry at ``path`` when it is readable and of the config hash ``h``."""
    if not path.exists():
        return None
    try:
        model = load_model(path)
        if model.meta.get("config_hash") == h:
            return model
    except ConfigError:
        pass
    if not quiet:
        log.warning("cache entry %s unreadable or stale: rebuilding", path)
    return None


@contextlib.contextmanager
def _entry_lock(path: Path):
    """Hold the advisory lock of a cache entry (no lock where ``fcntl`` or the file cannot be had)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        import fcntl

        fd = os.open(path.with_suffix(".lock"), os.O_CREAT | os.O_RDWR, 0o644)
    except (ImportError, OSError):
        yield
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # (releases the lock)


def model_from(source: str | Path) -> ModalModel:
    """A model from a ``.npz`` file, or from a tube YAML (built or taken from the cache)."""
    p = Path(source)
    if p.suffix == ".npz":
        return load_model(p)
    if p.suffix in (".yaml", ".yml"):
        return build_cached(load_tube_config(p))[0]
    raise ConfigError(str(source), "a model is a .npz file or a tube config .yaml")
