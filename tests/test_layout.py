"""The house keeps its plan: one-way imports, a public API with honest docstrings, an installable
package, and the public contracts (``--json`` keys) unchanged.

One way between the packages, ``plant_sim`` <- ``drivers`` <- ``scanctl``, and one way inside
``scanctl``, layer on layer (a part imports only parts below it; :data:`LAYERS` says exactly which)::

    5  cli                                  the commands
    4  service     identify     study       the daemon | identification | the study
    3  runtime                              a run: plan, design, play, record
    2  learning                             learned tables (ILC) and their store
    1  feedback    planning                 laws, loop check, gain design | feedforward tables
    0  config      metrics      errors      every section declared | shared leaf helpers | errors
    -- drivers, plant_sim (below scanctl) --------------------------------------------------------

``config`` is the bottom: the job, the scanner and every section of the scanner file
(controller, loop, limits, daemon) are declared there, so each stage reads its own settings from
below instead of the scanner reaching up into the stages. ``scanctl/__init__.py`` is the facade
over all of them (lazy, by name); nothing inside scanctl imports it.

Every ``import`` counts, wherever it is: at the top of a module, inside a function (a deferred
import is still a dependency: it only moves the cycle from import time to run time) or under
``if TYPE_CHECKING:`` (a type named across layers couples them the same way; a lower layer that
needs one declares a Protocol instead).
"""

from __future__ import annotations

import ast
import importlib
import inspect
import json
import os
import re
import subprocess
import sys
import venv
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("plant_sim", "drivers", "scanctl")
# what each package may import from the project: the stack plant_sim <- drivers <- scanctl
ALLOWED = {"plant_sim": {"plant_sim"}, "drivers": {"plant_sim", "drivers"},
           "scanctl": {"plant_sim", "drivers", "scanctl"}}


def modules() -> list[tuple[str, Path]]:
    out = []
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*.py")):
            rel = path.relative_to(REPO).with_suffix("")
            name = ".".join(rel.parts).removesuffix(".__init__")
            out.append((name, path))
    return out


def imported(tree: ast.AST, module: str, is_pkg: bool) -> list[tuple[int, str]]:
    """Every module an ``import`` names (relative ones resolved), with its line."""
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_pkg else module.split(".")[:-1]
                base = base[: len(base) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            found.append((node.lineno, name))
    return found


def test_imports_run_one_way():
    bad = []
    for name, path in modules():
        top = name.split(".")[0]
        tree = ast.parse(path.read_text())
        for line, target in imported(tree, name, path.name == "__init__.py"):
            root = target.split(".")[0]
            if root in PACKAGES and root not in ALLOWED[top]:
                bad.append(f"{path.relative_to(REPO)}:{line} imports {target}")
    assert not bad, "imports against the stack plant_sim <- drivers <- scanctl:\n" + "\n".join(bad)


def test_the_import_checker_sees_a_violation():
    tree = ast.parse("from scanctl.runtime.loop import ControlLoop\nfrom ..modal import ModalModel\n")
    names = [t for _, t in imported(tree, "plant_sim.sil.server", False)]
    assert names == ["scanctl.runtime.loop", "plant_sim.modal"]


# ----- one way inside scanctl ------------------------------------------------------------------

# what each part of scanctl imports from scanctl (a subpackage, or a top-level module), exactly:
# every import must be allowed here, and everything allowed here is used (the table is the plan)
LAYERS = {
    "errors": set(),
    "metrics": set(),
    "config": set(),
    "planning": {"config"},
    "feedback": {"config", "metrics"},
    "learning": {"feedback", "planning"},
    "runtime": {"config", "feedback", "learning", "metrics", "planning"},
    "service": {"config", "learning", "planning", "runtime"},
    "identify": {"config", "feedback", "planning", "runtime"},
    "study": {"config", "planning", "runtime"},
    "cli": {"config", "feedback", "identify", "planning", "runtime", "service", "study"},
}


def part(module: str) -> str | None:
    """The part of scanctl a module belongs to (``scanctl.runtime.loop`` -> ``runtime``);
    ``"scanctl"`` for the package's facade; ``None`` outside scanctl."""
    bits = module.split(".")
    if bits[0] != "scanctl":
        return None
    return bits[1] if len(bits) > 1 else "scanctl"


def scanctl_sources() -> dict[str, str]:
    return {name: path.read_text() for name, path in modules() if name.split(".")[0] == "scanctl"}


def part_edges(sources: dict[str, str]) -> dict[tuple[str, str], list[str]]:
    """``(importer, imported) -> [where]`` between scanctl's parts, from the sources' ``import``
    statements (all of them: module level, in functions, under ``TYPE_CHECKING``).

    ``from scanctl import x`` names the submodule ``scanctl.x`` when there is one and the facade
    (``scanctl``) otherwise; a relative import is resolved against the importing module."""
    packages = {n for n, p in modules() if p.name == "__init__.py"} | {"scanctl"}
    edges: dict[tuple[str, str], list[str]] = {}
    for name, text in sources.items():
        here = part(name)
        tree = ast.parse(text)
        for line, target in imported(tree, name, name in packages):
            targets = [target]
            if target == "scanctl":  # from scanctl import errors, load_job, ...
                node = next(n for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.lineno == line)
                targets = [f"scanctl.{a.name}" if REPO.joinpath("scanctl", a.name).exists()
                           or REPO.joinpath("scanctl", f"{a.name}.py").exists() else "scanctl"
                           for a in node.names]
            for t in targets:
                there = part(t)
                if there is not None and there != here and name != "scanctl":
                    edges.setdefault((here, there), []).append(f"{name}:{line} imports {t}")
    return edges


def cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` (``[a, b, ..., a]``), or ``None`` when it is acyclic (depth-first)."""
    state: dict[str, int] = {}  # 1: on the path, 2: done
    path: list[str] = []

    def visit(v: str) -> list[str] | None:
        state[v] = 1
        path.append(v)
        for w in sorted(graph.get(v, ())):
            if state.get(w) == 1:
                return path[path.index(w):] + [w]
            if w not in state and (found := visit(w)):
                return found
        path.pop()
        state[v] = 2
        return None

    for v in sorted(graph):
        if v not in state and (found := visit(v)):
            return found
    return None


def layer_problems(sources: dict[str, str], table: dict[str, set[str]]) -> list[str]:
    """What breaks the plan: an import the table does not allow (with where it is), a part the
    table does not know, the facade imported from inside, an allowed import nothing uses, a
    cycle in the table or in the imports."""
    edges = part_edges(sources)
    problems = [f"{w}: {a} may not import {b}" for (a, b), where in sorted(edges.items())
                if b not in table.get(a, set()) for w in where]
    problems += [f"{a}: a part of scanctl the table does not know" for a in
                 sorted({a for a, _ in edges} | {b for _, b in edges}) if a not in table and a != "scanctl"]
    problems += [f"{a} -> {b}: allowed, but nothing imports it (drop it from the table)"
                 for a, allowed in sorted(table.items()) for b in sorted(allowed) if (a, b) not in edges]
    for graph, what in ((table, "the table"), (_graph(edges), "the imports")):
        if (c := cycle(graph)) is not None:
            problems.append(f"a cycle in {what}: {' -> '.join(c)}")
    return problems


def _graph(edges) -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for a, b in edges:
        graph.setdefault(a, set()).add(b)
    return graph


def test_scanctl_parts_import_one_way_as_the_table_says():
    problems = layer_problems(scanctl_sources(), LAYERS)
    assert not problems, "imports against scanctl's layers:\n" + "\n".join(problems)
    parts = {p.stem if p.is_file() else p.name for p in (REPO / "scanctl").iterdir()
             if (p.suffix == ".py" and p.stem != "__init__") or (p / "__init__.py").is_file()}
    assert parts == set(LAYERS), f"the table's parts are not scanctl's: {sorted(parts ^ set(LAYERS))}"


BACK_DOORS = {
    "module level": "from scanctl.runtime.loop import ControlLoop\n",
    "in a function": "def loop_settings(raw):\n    from scanctl.runtime import loop\n    return loop\n",
    "TYPE_CHECKING": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                     "    from scanctl.service.daemon import Daemon\n",
    "relative": "from ..feedback.laws import AxisController\n",
    "the facade": "from scanctl import ControlLoop\n",
}


@pytest.mark.parametrize("how", sorted(BACK_DOORS))
def test_the_layer_check_catches_a_back_door(how):
    """A config module that imports upwards (the back door the scanner once had, in every form an
    import can take) fails the check, naming the module, the line and what it may not import."""
    sources = scanctl_sources()
    sources["scanctl.config.scanner"] += "\n" + BACK_DOORS[how]
    problems = layer_problems(sources, LAYERS)
    assert problems and all("scanctl.config.scanner:" in p or "a cycle in" in p for p in problems), problems
    assert any(re.search(r"config may not import (runtime|service|feedback|scanctl)$", p) for p in problems)
    if how != "the facade":  # the facade is refused by name; the others close a cycle
        assert any(p.startswith("a cycle in the imports:") and "config" in p for p in problems), problems


def test_the_layer_check_catches_a_cyclic_table_and_an_unused_entry():
    table = {k: set(v) for k, v in LAYERS.items()}
    table["config"] = {"runtime"}  # would allow the back door
    problems = layer_problems(scanctl_sources(), table)
    assert "config -> runtime: allowed, but nothing imports it (drop it from the table)" in problems
    assert any(p.startswith("a cycle in the table:") for p in problems), problems
    assert cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert cycle({"a": {"b"}, "b": set()}) is None


def test_every_module_declares_its_public_names():
    missing, dangling = [], []
    for name, path in modules():
        if path.name == "__main__.py":
            continue
        mod = importlib.import_module(name)
        if not hasattr(mod, "__all__"):
            missing.append(name)
            continue
        dangling += [f"{name}.{n}" for n in mod.__all__ if not hasattr(mod, n)]
    assert not missing, f"modules without __all__: {missing}"
    assert not dangling, f"names in __all__ that do not exist: {dangling}"


def test_import_scanctl_stays_light():
    code = ("import sys, scanctl, plant_sim, drivers; "
            "heavy = [m for m in ('zenoh', 'rerun', 'skfem', 'scipy') if m in sys.modules]; "
            "print(heavy); scanctl.load_job; "
            "print(set(dir(scanctl)) >= set(scanctl.__all__) - {'__version__'})")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stdout.split() == ["[]", "True"], r.stdout
    with pytest.raises(AttributeError, match="no attribute 'nonsense'"):
        import scanctl

        scanctl.nonsense  # noqa: B018



def test_catching_a_scanctl_error_loads_no_service():
    """A script that only wants to catch scanctl's errors pays for neither Zenoh nor the job store
    (nor numpy, nor YAML: the errors are a module of their own); the classes are the ones the
    service raises."""
    code = ("import sys, scanctl.errors as e; "
            "print([m for m in ('zenoh', 'sqlite3', 'rerun', 'scipy', 'numpy', 'yaml') "
            "if m in sys.modules]); "
            "import scanctl.service.client as c; print(c.NoReply is e.NoReply)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stdout.split() == ["[]", "True"], r.stdout

_SECTION = re.compile(r"^\s*Parameters\s*\n\s*-{3,}\s*\n(?P<body>.*?)(?:\n\s*\n\s*\w[\w ]*\n\s*-{3,}|\Z)",
                      re.S | re.M)
_PARAM = re.compile(r"^(?P<indent>\s*)(?P<names>\*{0,2}[A-Za-z_][\w, *]*?)\s*:", re.M)


def documented_parameters(doc: str) -> list[str] | None:
    """The names a numpydoc ``Parameters`` section documents (``None``: no such section)."""
    m = _SECTION.search(doc)
    if m is None:
        return None
    body = m.group("body")
    indents = [len(p.group("indent")) for p in _PARAM.finditer(body)]
    if not indents:
        return []
    base = min(indents)
    names = []
    for p in _PARAM.finditer(body):
        if len(p.group("indent")) == base:
            names += [n.strip().lstrip("*") for n in p.group("names").split(",")]
    return names


def public_callables():
    for name, path in modules():
        if path.name == "__main__.py":
            continue
        mod = importlib.import_module(name)
        for attr in getattr(mod, "__all__", ()):
            obj = getattr(mod, attr)
            if getattr(obj, "__module__", None) != name:
                continue  # documented where it is defined
            if inspect.isclass(obj):
                yield f"{name}.{attr}", obj, obj.__init__ if "__init__" in vars(obj) else None
                for meth_name, meth in vars(obj).items():
                    if inspect.isfunction(meth) and not meth_name.startswith("_"):
                        yield f"{name}.{attr}.{meth_name}", meth, meth
            elif inspect.isfunction(obj):
                yield f"{name}.{attr}", obj, obj


def test_docstring_parameters_match_signatures():
    wrong = []
    for qual, obj, func in public_callables():
        doc = inspect.getdoc(obj) or ""
        names = documented_parameters(doc)
        if names is None or func is None:
            continue
        params = [p for p in inspect.signature(func).parameters.values() if p.name not in ("self", "cls")]
        named = {p.name for p in params if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)}
        # every named parameter documented, nothing documented that is not taken (*args and
        # **kwargs may be documented or not)
        if not named <= set(names) <= {p.name for p in params}:
            wrong.append(f"{qual}: documents {sorted(names)}, takes {sorted(p.name for p in params)}")
    assert not wrong, "docstrings that do not match their signatures:\n" + "\n".join(wrong)


def test_the_docstring_checker_catches_a_stale_parameter():
    doc = """Do it.

    Parameters
    ----------
    driver : the backend.
    mode : uncompensated | feedforward
        (a parameter the function no longer takes)

    Returns
    -------
    x : float
    """
    assert documented_parameters(doc) == ["driver", "mode"]


def test_the_public_api_has_docstrings():
    import scanctl

    undocumented = [n for n in scanctl.__all__ if n != "__version__"
                    and callable(getattr(scanctl, n)) and not inspect.getdoc(getattr(scanctl, n))]
    assert not undocumented, undocumented


# ----- public contracts: the README tour's --json keys (extend freely, never drop one) ---------

TOUR_KEYS = {
    "model build": {"axis", "b", "build_s", "c", "cached", "config_hash", "coupling_db", "dofs", "f_hz",
                    "model_path", "static_gain_m_per_v", "static_gain_modal_m_per_v", "zeta"},
    "model frf": {"f_hz", "model", "x_to_x", "x_to_y"},
    "plan": {"active_samples", "approach_s", "duration_s", "job_hash", "limits", "lines", "model_hash",
             "peak_ratio", "plan_s", "planner", "rate_hz", "samples", "slew_peak_v_per_s", "table_path",
             "transition_s", "transition_s_requested", "u_peak_v", "u_unc_peak_v", "warnings"},
    "run": {"clamps", "clock", "elapsed_s", "error", "final_command_v", "job_hash", "lateness_us",
            "loop_check", "max_error_m", "mode", "overruns", "plan_s", "rate_hz", "reason", "result_path",
            "rms_error_m", "sched", "state", "ticks", "ticks_per_s", "ticks_planned", "u_fb_rms_v",
            "u_ff_rms_v", "u_peak_v"},
    "tune": {"controller", "ki_g0_rad_s", "kp_g0", "rate_hz", "s_band_mean", "s_low_mean", "s_max",
             "spectral_radius"},
}


def scanctl_json(*args: str, cwd: Path, python: str = sys.executable) -> dict:
    r = subprocess.run([python, "-m", "scanctl.cli", *args, "--json"], cwd=cwd, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout)


def tune_json(generic_design, nominal_model, monkeypatch, capsys) -> dict:
    """``scanctl tune --json`` (the tour's: SIL scanner, 50 kHz, velocity) in process, its search
    the session's one (tests/conftest.py ``generic_design``: the same model, rate and bounds,
    checked here); the rest of the command, its JSON included, runs as it is."""
    import scanctl.cli.tune as tune

    def shared(model, Ts, damping, ms_max):
        assert (Ts, damping, ms_max) == (2e-5, "velocity", 2.0)
        assert np.array_equal(model.f_hz, nominal_model.f_hz) and np.array_equal(model.b, nominal_model.b)
        return generic_design

    monkeypatch.setattr(tune, "design_gains", shared)
    from scanctl.cli import main

    capsys.readouterr()
    assert main(["tune", "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_the_tour_keeps_its_json_keys(tmp_path, model_cache, generic_design, nominal_model, monkeypatch,
                                      capsys):
    """The tour's commands on the cheapest input that runs their whole code path: a 2-line job
    for ``plan`` and ``run``; ``tune`` with the session's generic design. The keys must all be
    there, and their values those of a sane run of that input."""
    import yaml

    c = REPO / "configs"
    job = yaml.safe_load((c / "jobs" / "paper-raster.yaml").read_text())
    job["scan"]["lines"] = 2
    (tmp_path / "short.yaml").write_text(yaml.safe_dump(job))
    got = {
        "model build": scanctl_json("model", "build", str(c / "tube-nominal.yaml"), "-q", cwd=tmp_path),
        "model frf": scanctl_json("model", "frf", str(c / "tube-test.yaml"), cwd=tmp_path),
        "plan": scanctl_json("plan", str(tmp_path / "short.yaml"), "-o", str(tmp_path / "t.npz"),
                             cwd=tmp_path),
        "run": scanctl_json("run", str(tmp_path / "short.yaml"), "--backend", "sim", "-q", "--results",
                            str(tmp_path / "r"), cwd=tmp_path),
        "tune": tune_json(generic_design, nominal_model, monkeypatch, capsys),
    }
    for cmd, keys in TOUR_KEYS.items():
        assert keys <= set(got[cmd]), f"scanctl {cmd} --json lost {sorted(keys - set(got[cmd]))}"
    build, plan, run, tune = got["model build"], got["plan"], got["run"], got["tune"]
    assert Path(build["model_path"]).is_file() and build["f_hz"][0] > 0
    assert plan["lines"] == 2 and Path(plan["table_path"]).is_file()
    assert plan["samples"] == run["ticks_planned"] == run["ticks"] and plan["job_hash"] == run["job_hash"]
    assert run["state"] == "stopped" and run["reason"] == "done" and run["final_command_v"] == [0.0, 0.0]
    assert max(run["u_peak_v"].values()) <= plan["limits"]["limit_v"]
    assert run["loop_check"]["spectral_radius"] < 1
    assert 0 < run["rms_error_m"]["x"] < run["max_error_m"]["x"] < 1e-6  # a tracked 2dof scan
    assert tune["rate_hz"] == 50000 and tune["spectral_radius"] < 1 and tune["s_max"] <= 2.05
    assert tune["controller"]["damping"] == "velocity"
    assert tune["kp_g0"] == pytest.approx(generic_design.settings.kp * nominal_model.static_gain()[0, 0])


# ----- an installed wheel works from anywhere --------------------------------------------------

@pytest.mark.slow
def test_a_built_wheel_installs_and_runs_from_any_folder(tmp_path, model_cache):
    """``pip install`` of the wheel (not editable) into a fresh venv, then ``scanctl plan`` and
    ``scanctl run --backend sim`` on the shipped defaults from an empty folder.

    The fresh venv sees the dependencies of the test venv through a ``.pth`` line (no download),
    but not its editable scanctl: a ``.pth`` path line adds a folder to ``sys.path`` without
    running the ``.pth`` files in it, so the editable finder never loads.
    """
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps",
                    "-w", str(wheels), str(REPO)], check=True, capture_output=True, timeout=300)
    (wheel,) = wheels.glob("scanctl-*.whl")
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    py = str(env_dir / "bin" / "python")
    site = subprocess.run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    deps = [p for p in sys.path if p.endswith("site-packages")]
    Path(site, "test-deps.pth").write_text("\n".join(deps) + "\n")
    subprocess.run([py, "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)], check=True,
                   capture_output=True, timeout=300)
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {**os.environ, "PYTHONPATH": ""}
    where = subprocess.run([py, "-c", "import scanctl, plant_sim.files as f; "
                            "print(scanctl.__file__); print(f.shipped_configs())"],
                           cwd=work, capture_output=True, text=True, check=True, env=env).stdout.split()
    assert where[0].startswith(str(env_dir)) and where[1].startswith(str(env_dir)), where
    scanctl_bin = str(env_dir / "bin" / "scanctl")
    r = subprocess.run([scanctl_bin, "plan", "--json"], cwd=work, capture_output=True, text=True, env=env,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout)["lines"] == 16 and (work / "paper-raster.npz").is_file()
    r = subprocess.run([scanctl_bin, "run", "--backend", "sim", "--json", "-q"], cwd=work,
                       capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    m = json.loads(r.stdout)
    assert m["reason"] == "done" and (work / m["result_path"] / "run.npz").is_file()


def test_the_wheel_lists_every_package_and_ships_every_job_file():
    """The wheel holds the packages pyproject.toml lists (not a discovery), so a new subpackage
    left out of the list installs without its modules; every file of configs/jobs (a path job's
    CSV too) must match the package data the wheel carries. Cheap: read from the files."""
    import fnmatch
    import tomllib

    cfg = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    found = {str(p.parent.relative_to(REPO)).replace("/", ".")
             for top in ("plant_sim", "drivers", "scanctl") for p in (REPO / top).rglob("__init__.py")}
    assert found - set(cfg["packages"]) == set(), "packages not in pyproject.toml"
    globs = cfg["package-data"]["plant_sim.configs.jobs"]
    missed = [p.name for p in (REPO / "configs" / "jobs").iterdir()
              if p.is_file() and not any(fnmatch.fnmatch(p.name, g) for g in globs)]
    assert not missed, f"job files the wheel would not carry: {missed}"
