"""The automatic gain design's package: its modules, its former names, its cache of per-rate bases,
and the one way a design model is loaded."""

from __future__ import annotations

import ast
import re
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"


def test_the_former_names_are_the_new_objects():
    """Scripts written against the one-module design keep working: every old name is the new object."""
    import scanctl.feedback.auto as auto
    import scanctl.feedback.design as old
    import scanctl.feedback.robust_tuning as search
    import scanctl.feedback.tuning as tuning

    pairs = [(old.controller_for, auto.job_controller), (old.design_controller, auto.auto_gains),
             (old.AutoDesign, auto.AutoGains), (old.design_key, auto.gains_key),
             (old.design_dir, auto.gains_dir), (old.scaled_model, auto.scaled_model),
             (old.features_of, auto.features_of), (old.predict, auto.predict),
             (old.Basis, auto.Basis), (old.shaping_poles, auto.shaping_poles),
             (old.RasterFeatures, auto.RasterFeatures), (tuning.design_gains, tuning.generic_gains),
             (tuning.Design, tuning.GenericGains), (tuning.design_grid, tuning.generic_grid),
             (search.design_for_job, search.search_gains), (search.JobDesign, search.SearchedGains)]
    for a, b in pairs:
        assert a is b, (a, b)
    assert old.DESIGN_VERSION == auto.GAINS_VERSION == "auto-2"  # in every cache key: unchanged
    assert set(old.__all__) <= set(dir(old))


def _long_functions(path: Path, limit: int) -> list[str]:
    tree = ast.parse(path.read_text())
    return [f"{path.name}:{n.name} ({n.end_lineno - n.lineno + 1} lines)" for n in ast.walk(tree)
            if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef) and n.end_lineno - n.lineno + 1 > limit]


def test_no_function_of_the_auto_design_is_over_60_lines():
    files = sorted((REPO / "scanctl" / "feedback" / "auto").glob("*.py"))
    assert len(files) >= 10
    assert [f for p in files for f in _long_functions(p, 60)] == []


def test_a_design_model_is_loaded_one_way():
    """Only ``ScannerConfig.design_model`` reads ``design_model_path`` into a model: no call site
    builds it by another road (``model_from``, ``load_model``, ``build_cached``)."""
    pat = re.compile(r"(model_from|load_model|build_cached)\([^)]*design_model_path")
    hits = [f"{p.relative_to(REPO)}:{i}" for p in (REPO / "scanctl").rglob("*.py")
            for i, line in enumerate(p.read_text().splitlines(), 1) if pat.search(line)]
    assert hits == ["scanctl/config/scanner.py:" + str(_method_line())]


def _method_line() -> int:
    src = (REPO / "scanctl" / "config" / "scanner.py").read_text().splitlines()
    start = next(i for i, s in enumerate(src) if "def design_model(self)" in s)
    return next(i for i in range(start, len(src)) if "design_model_path" in src[i]) + 1


def test_the_axis_model_is_the_zoh_response_with_the_delay(nominal_model):
    """The design's closed-form ZOH axis (no expm) against the planner's discretisation
    (``expm``, :func:`scanctl.feedback.tuning.axis_response`), computational delay divided out.
    The closed form drops modes whose residue is below 1e-9 of the largest: the bound."""
    from scanctl.feedback.auto.family import AxisModel
    from scanctl.feedback.tuning import axis_response

    Ts = 2e-5
    modes = nominal_model.f_hz[nominal_model.f_hz < 0.49 / Ts]
    f = np.concatenate([np.geomspace(1.0, 0.49 / Ts, 400), modes])
    for ax in (0, 1):
        G = axis_response(nominal_model, Ts, f, ax) / np.exp(2j * np.pi * f * Ts)
        L = AxisModel.of(nominal_model, Ts, ax).loop_frf(f)
        assert np.max(np.abs(L - G)) <= 1e-7 * np.max(np.abs(G)), ax


def test_a_job_at_a_known_rate_starts_from_the_cached_base(nominal_model, model_cache, tmp_path, monkeypatch):
    """The per-rate base is designed once per rate and stored; a second job at that rate (another
    raster: another key) starts from it instead of designing it again, and its design is the same
    as one that designs the base itself (the base is a pure function of model, rate and bounds)."""
    import scanctl.feedback.auto.gains as gains
    from scanctl.config.job import load_job
    from scanctl.config.scanner import load_scanner
    from scanctl.feedback.auto import auto_gains, gains_dir, job_controller
    from scanctl.planning.planner import model_hash, plan

    monkeypatch.setenv("SCANCTL_CACHE", str(tmp_path / "cache"))
    (tmp_path / "cache" / "models").mkdir(parents=True)
    for p in (Path(str(model_cache)) / "models").glob("*.npz"):  # the session's FE models, not built again
        (tmp_path / "cache" / "models" / p.name).symlink_to(p)
    sc = load_scanner(CONFIGS / "scanner-sil.yaml")
    job = load_job(CONFIGS / "jobs" / "paper-raster.yaml")
    design = sc.design_model()
    lm = design.with_input_gain(sc.amp_gain)
    Ts = 1 / job.control.rate_hz
    tables = [plan(replace(job, scan=replace(job.scan, lines=n)), sc, design) for n in (4, 6)]
    args = (sc.controller, lm, Ts)
    job_controller(*args, tables[0], "2dof", model_hash(design), sc.amp_gain)
    assert len(list(gains_dir().glob("base-*.json"))) == 1

    def no_base(*a, **k):
        raise AssertionError("the per-rate base was designed again")

    with monkeypatch.context() as mp:
        mp.setattr(gains, "design_base", no_base)
        s, d = job_controller(*args, tables[1], "2dof", model_hash(design), sc.amp_gain)
    assert not d.cached and len(list(gains_dir().glob("*.json"))) == 3
    fresh, _ = auto_gains(lm, Ts, tables[1], "2dof", sc.controller.auto, sc.controller.antiwindup)
    assert fresh.settings == s


def test_an_lp_is_bounded_by_iterations_not_by_the_clock(nominal_model, monkeypatch):
    """A wall-clock limit makes a design depend on the machine's load (measured: the same job got
    0 to 8 resonators on a loaded machine, and the cache keeps whatever it got). Every LP of the
    design runs under a simplex-iteration bound, and none under a time limit."""
    import scipy.optimize

    from scanctl.config.controller import AutoSettings
    from scanctl.feedback.auto.method import KI_START_G0, LP_MAX_ITER
    from scanctl.feedback.auto.problem import base_weights, build_problem
    from scanctl.feedback.uncertainty import resolve_auto

    seen = []
    real = scipy.optimize.linprog

    def spy(*a, **k):
        seen.append(dict(k.get("options") or {}))
        return real(*a, **k)

    monkeypatch.setattr(scipy.optimize, "linprog", spy)
    from scanctl.feedback.auto.lp import lp_step

    Ts = 2e-5
    P = build_problem(nominal_model, Ts, resolve_auto(AutoSettings(), nominal_model), np.zeros(0), 1.0, 1.0)
    th0 = np.zeros(P.basis.n)
    th0[1] = KI_START_G0 / (2 * np.pi * P.basis.f1)
    step = lp_step(P, th0, np.ones(P.basis.n, bool), base_weights(P), None)
    assert step is not None and seen
    assert all("time_limit" not in o and o["maxiter"] == LP_MAX_ITER for o in seen)
