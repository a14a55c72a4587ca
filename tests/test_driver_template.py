"""The driver template (examples/driver-template) installs as a package of its own into a fresh
environment, is listed by `scanctl drivers`, passes `scanctl driver check`, and runs a job.

The fresh environment: a new venv without pip whose only link to the world is a .pth file adding
this project's site-packages (scanctl and its dependencies, as a lab's environment would have
them); the template is built and installed into it by pip, as a lab would (``--no-deps``: scanctl
is there already; ``--no-build-isolation``: no index needed). ~20 s: a wheel build, the check's
twelve rules and a two-line job, each in a new interpreter.
"""

from __future__ import annotations

import json
import site
import subprocess
import sys
import venv
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"


def test_the_template_installs_is_listed_passes_its_check_and_runs_a_job(tmp_path, nominal_model):
    env_dir = tmp_path / "fresh"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    py = env_dir / "bin" / "python"
    fresh_site = Path(subprocess.check_output([py, "-c", "import site; print(site.getsitepackages()[0])"],
                                              text=True).strip())
    # site.addsitedir: the project's own .pth files (an editable scanctl) are read too
    (fresh_site / "project.pth").write_text(
        "".join(f"import site; site.addsitedir({p!r})\n" for p in site.getsitepackages()))
    r = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "-q", "--no-deps",
                        "--no-build-isolation", str(REPO / "examples" / "driver-template")],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    # a new interpreter outside the checkout: it finds the template only as installed
    run = lambda *a: subprocess.run([py, "-m", "scanctl.cli", *a], capture_output=True,  # noqa: E731
                                    text=True, timeout=300, cwd=tmp_path)
    r = run("drivers", "--json")
    rows = {d["name"]: d for d in json.loads(r.stdout)["drivers"]}
    assert rows["mycard"]["package"] == "scanctl-driver-template", rows
    assert str(fresh_site) in subprocess.check_output(
        [py, "-c", "import mycard_driver; print(mycard_driver.__file__)"], text=True)

    raw = yaml.safe_load((CONFIGS / "scanner-sil.yaml").read_text())
    raw["scanner"]["design_model"] = str(CONFIGS / "tube-nominal.yaml")
    raw["scanner"]["plant_model"] = str(CONFIGS / "tube-test.yaml")
    raw["backend"] = {"kind": "mycard", "mycard": {"watchdog_s": 0.02}}
    sc = tmp_path / "lab.yaml"
    sc.write_text(yaml.safe_dump(raw))
    r = run("driver", "check", "mycard", "--scanner", str(sc), "--json", "-q")
    out = json.loads(r.stdout)
    assert r.returncode == 0 and out["passed"], out["failed"]
    assert {x["status"] for x in out["rules"]} == {"pass"}  # the fake card has every part of a real one

    job = yaml.safe_load((CONFIGS / "jobs" / "paper-raster.yaml").read_text())
    job["scan"]["lines"] = 2
    job["control"]["mode"] = "feedforward"
    jp = tmp_path / "job.yaml"
    jp.write_text(yaml.safe_dump(job))
    r = run("run", str(jp), "--scanner", str(sc), "--results", str(tmp_path / "res"), "--json", "-q")
    m = json.loads(r.stdout.strip().splitlines()[-1])
    assert r.returncode == 0, r.stderr
    assert m["state"] == "stopped" and m["reason"] == "done" and m["ticks"] == m["ticks_planned"]
    assert m["final_command_v"] == [0.0, 0.0]
