"""Files: atomic writes (a crash mid-write never leaves a half file under the final name), arrays
read with errors that name the file, and where the shipped configs are."""

from __future__ import annotations

import os
import tempfile
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

import numpy as np

from plant_sim.errors import ConfigError

__all__ = ["UMASK", "atomic_write", "save_npz", "read_npz", "shipped_configs"]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


UMASK = _umask()  # read once: os.umask can only be read by setting it


def atomic_write(path: str | Path, write: Callable[[BinaryIO], object]) -> Path:
    """Write through a temp file in the same folder, fsync, then rename over ``path``.

    The file gets the mode an ordinary ``open`` would give it (0666 less the umask, so 0644 as
    usual), not the temp file's private 0600.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~UMASK)
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def save_npz(path: str | Path, arrays: dict[str, np.ndarray]) -> Path:
    return atomic_write(path, lambda fh: np.savez(fh, **arrays))


def read_npz(path: str | Path, what: str) -> dict[str, np.ndarray]:
    """All arrays of an ``.npz`` (no pickles); a missing or broken file names the file."""
    where = str(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except FileNotFoundError as exc:
        raise ConfigError(where, f"{what} file not found") from exc
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        if not zipfile.is_zipfile(path):
            raise ConfigError(where, f"not a .npz {what} file (not a zip archive of arrays)") from exc
        raise ConfigError(where, f"not a readable .npz {what} file: {exc}") from exc


def shipped_configs() -> Path:
    """The folder of the configs that ship with the project: tubes, materials, scanners, jobs.

    An installed wheel carries them as package data in ``plant_sim/configs``; in a source
    checkout (and an editable install) they are the repository's ``configs/``, beside
    ``plant_sim/``.
    """
    here = Path(__file__).resolve().parent
    tried = (here / "configs", here.parent / "configs")
    for folder in tried:
        if (folder / "materials.yaml").is_file():
            return folder
    raise ConfigError("configs", "the shipped configs are missing (looked in "
                      + " and ".join(str(f) for f in tried) + ")")
