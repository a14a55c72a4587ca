"""Shared fixtures: a private model cache per test session, and the two paper models."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"


@pytest.fixture(scope="session", autouse=True)
def model_cache(tmp_path_factory):
    """Every test session builds into its own cache, so no test sees a stale model; the workers of
    one parallel session (pytest-xdist) share theirs (``build_cached`` builds an entry once, under
    its lock, whoever asks first)."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        d = tmp_path_factory.getbasetemp().parent / "model-cache"
        d.mkdir(exist_ok=True)
    else:
        d = tmp_path_factory.mktemp("model-cache")
    old = os.environ.get("SCANCTL_CACHE")
    os.environ["SCANCTL_CACHE"] = str(d)
    yield d
    if old is None:
        os.environ.pop("SCANCTL_CACHE", None)
    else:
        os.environ["SCANCTL_CACHE"] = old


@pytest.fixture(scope="session")
def nominal_model(model_cache):
    from plant_sim.cache import build_cached
    from plant_sim.fe.tube_config import load_tube_config

    return build_cached(load_tube_config(CONFIGS / "tube-nominal.yaml"))[0]


@pytest.fixture(scope="session")
def test_model(model_cache):
    from plant_sim.cache import build_cached
    from plant_sim.fe.tube_config import load_tube_config

    return build_cached(load_tube_config(CONFIGS / "tube-test.yaml"))[0]


# the first of design_gains' velocity starts: the one its search keeps for the nominal tube at
# 50 kHz (measured: mean log|S| over the band and the low band -2.39 against -1.63 from the other
# two, which both end at one design), so from it alone the search gives the same design in a third
# of the time
GENERIC_START = [0.0, 50.0, 0.2, 2.0, 0.5]


def once_per_run(tmp_path_factory, name: str, compute):
    """``compute()`` once for the whole test run: in one process, as it is; with parallel workers
    (pytest-xdist), by the first worker that asks, under a lock, the others loading its pickle
    from the run's shared temporary folder (a session fixture is otherwise computed per worker)."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return compute()
    import fcntl
    import pickle

    root = tmp_path_factory.getbasetemp().parent
    path = root / f"{name}.pickle"
    with open(root / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if path.exists():
            return pickle.loads(path.read_bytes())
        value = compute()
        tmp = path.with_suffix(".tmp")
        tmp.write_bytes(pickle.dumps(value))
        tmp.replace(path)
        return value


@pytest.fixture(scope="session")
def generic_design(nominal_model, tmp_path_factory):
    """The generic |S| design (``design_gains``, velocity damping, ms_max 2) of the nominal tube at
    50 kHz: what ``scanctl tune --scanner configs/scanner-sil.yaml`` computes, designed once a
    run (a Nelder-Mead search over the loop check: the slowest single computation of the suite)."""
    from scanctl.feedback.tuning import design_gains

    return once_per_run(tmp_path_factory, "generic-design",
                        lambda: design_gains(nominal_model, 2e-5, "velocity", starts=[GENERIC_START]))


def scanner_copy(name: str, where: Path, **models: str | Path):
    """The shipped scanner ``name`` written to ``where`` with its ``scanner`` keys replaced
    (e.g. ``design_model=...``, ``plant_model=...``, as absolute paths), loaded."""
    import yaml

    from scanctl.config.scanner import load_scanner

    raw = yaml.safe_load((CONFIGS / name).read_text())
    raw["scanner"].update({k: str(v) for k, v in models.items()})
    Path(where).write_text(yaml.safe_dump(raw))
    return load_scanner(where)
