"""Scan jobs and scanner configs: parsing, defaults, hashing and every bad case."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest

from plant_sim.schema import ConfigError
from scanctl.config.job import Job, load_job, parse_job
from scanctl.config.scanner import load_scanner, parse_scanner

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
PAPER = CONFIGS / "jobs" / "paper-raster.yaml"

GOOD = {
    "scan": {"range": [20e-6, 20e-6], "center": [0.0, 0.0], "lines": 16, "fast_axis_hz": 250,
             "transition_s": 0.5e-3},
    "control": {"mode": "2dof", "rate_hz": 50000},
    "planner": {"modes": 3, "sigma": 1.0},
}


def with_(path: str, value):
    """GOOD with the dotted ``path`` set to ``value`` (``...`` deletes the key)."""
    raw = copy.deepcopy(GOOD)
    *head, last = path.split(".")
    node = raw
    for k in head:
        node = node[k]
    if value is ...:
        del node[last]
    else:
        node[last] = value
    return raw


def test_paper_job_file():
    job = load_job(PAPER)
    assert job.scan.range == (20e-6, 20e-6)
    assert job.scan.lines == 16 and job.scan.fast_axis_hz == 250
    assert job.scan.line_s == pytest.approx(2e-3)  # an x step every 2 ms (paper §4.2)
    assert job.scan.transition_s == 0.5e-3
    assert job.control == type(job.control)("2dof", 50000.0)
    assert job.planner.modes == 3


def test_defaults_and_round_trip():
    raw = with_("planner", ...)
    raw["scan"].pop("center")
    job = parse_job(raw)
    assert job.scan.center == (0.0, 0.0)
    assert (job.planner.modes, job.planner.sigma, job.planner.step) == (3, 1.0, "gevrey")
    assert job.planner.damped == "auto" and job.planner.residual is True
    assert parse_job(job.to_dict()) == job
    assert parse_job(json.loads(json.dumps(job.to_dict()))) == job  # a JSON message


def test_hash_is_canonical_and_sensitive():
    a = parse_job(GOOD)
    h = a.hash()
    assert len(h) == 16 and int(h, 16) >= 0
    reordered = {"control": GOOD["control"], "planner": GOOD["planner"], "scan": GOOD["scan"]}
    assert parse_job(reordered).hash() == h
    assert parse_job(with_("scan.lines", 17)).hash() != h
    assert parse_job(with_("control.rate_hz", 50000.0)).hash() == h  # same value, same job


def test_yaml_and_json_give_the_same_job(tmp_path):
    p = tmp_path / "job.json"
    p.write_text(json.dumps(GOOD))
    y = tmp_path / "job.yaml"
    y.write_text("scan:\n  range: [20.0e-6, 20.0e-6]\n  center: [0, 0]\n  lines: 16\n"
                 "  fast_axis_hz: 250\n  transition_s: 0.5e-3\ncontrol: {mode: 2dof, rate_hz: 50000}\n"
                 "planner: {modes: 3, sigma: 1.0}\n")
    assert load_job(p) == load_job(y) == parse_job(GOOD)


BAD = [
    # unknown keys
    (with_("scan.speed", 1), "scan.speed", "unknown key"),
    (with_("planer", {}), "planer", "unknown key"),
    (with_("control.kp", 1.0), "control.kp", "unknown key"),
    (with_("planner.order", 3), "planner.order", "unknown key"),
    # missing keys
    (with_("scan.lines", ...), "scan.lines", "required"),
    (with_("control", ...), "control", "required"),
    (with_("control.rate_hz", ...), "control.rate_hz", "required"),
    # wrong types
    ("not a mapping", "job", "mapping"),
    (with_("scan", [1, 2]), "scan", "mapping"),
    (with_("scan.range", "20 µm"), "scan.range", "list of 2"),
    (with_("scan.range", [1e-6, 2e-6, 3e-6]), "scan.range", "list of 2"),
    (with_("scan.range", [1e-6, "big"]), "scan.range[1]", "number"),
    (with_("scan.center", [0.0]), "scan.center", "list of 2"),
    (with_("scan.lines", 2.5), "scan.lines", "integer"),
    (with_("scan.lines", "16"), "scan.lines", "integer"),
    (with_("scan.fast_axis_hz", "fast"), "scan.fast_axis_hz", "number"),
    (with_("control.rate_hz", True), "control.rate_hz", "number"),
    (with_("control.mode", 3), "control.mode", "must be one of"),
    (with_("planner.sigma", "1"), "planner.sigma", "number"),
    (with_("planner.modes", 2.5), "planner.modes", "integer"),
    (with_("planner.damped", "maybe"), "planner.damped", "true, false or auto"),
    (with_("planner.residual", "yes"), "planner.residual", "true or false"),
    (with_("planner.step", "cubic"), "planner.step", "must be one of"),
    # zero / negative rates and sizes
    (with_("scan.fast_axis_hz", 0), "scan.fast_axis_hz", "> 0"),
    (with_("scan.fast_axis_hz", -250), "scan.fast_axis_hz", "> 0"),
    (with_("control.rate_hz", 0), "control.rate_hz", "> 0"),
    (with_("control.rate_hz", -50000), "control.rate_hz", "> 0"),
    (with_("scan.range", [0.0, 20e-6]), "scan.range[0]", "> 0"),
    (with_("scan.range", [20e-6, -1e-6]), "scan.range[1]", "> 0"),
    (with_("scan.transition_s", 0), "scan.transition_s", "> 0"),
    (with_("scan.transition_s", -1e-3), "scan.transition_s", "> 0"),
    (with_("scan.approach_s", 0.0), "scan.approach_s", "> 0"),
    (with_("planner.sigma", 0), "planner.sigma", "> 0"),
    (with_("planner.modes", 0), "planner.modes", ">= 1"),
    (with_("control.rate_hz", float("inf")), "control.rate_hz", "finite"),
    # lines < 2
    (with_("scan.lines", 1), "scan.lines", ">= 2"),
    (with_("scan.lines", 0), "scan.lines", ">= 2"),
    # a transition not shorter than a line (1/(2·250 Hz) = 2 ms)
    (with_("scan.transition_s", 2e-3), "scan.transition_s", "not shorter than a line"),
    (with_("scan.transition_s", 3e-3), "scan.transition_s", "not shorter than a line"),
    # unknown control mode
    (with_("control.mode", "pid"), "control.mode", "uncompensated, feedforward, feedback, 2dof"),
    # too coarse or too long
    (with_("control.rate_hz", 1000), "control.rate_hz", "samples per line"),
    (with_("scan.lines", 10**6), "scan.lines", "samples"),
]


@pytest.mark.parametrize("raw, field, reason", BAD, ids=[f"{b[1]}:{b[2]}" for b in BAD])
def test_bad_jobs_name_the_field_and_reason(raw, field, reason):
    with pytest.raises(ConfigError) as exc:
        parse_job(raw)
    assert exc.value.field == field
    assert reason in exc.value.reason
    assert str(exc.value).startswith(f"{field}: ")


def test_job_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="cannot read job file"):
        load_job(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("scan: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_job(bad)


def test_job_is_frozen():
    job = parse_job(GOOD)
    assert isinstance(job, Job)
    with pytest.raises(AttributeError):
        job.scan = None  # type: ignore[misc]


# --- scanner configs --------------------------------------------------------------------

def test_shipped_scanner_configs():
    sil = load_scanner(CONFIGS / "scanner-sil.yaml")
    nom = load_scanner(CONFIGS / "scanner-nominal.yaml")
    assert sil.design_model_path == (CONFIGS / "tube-nominal.yaml").resolve()
    assert sil.plant_model_path == (CONFIGS / "tube-test.yaml").resolve()
    assert nom.design_model_path == nom.plant_model_path == (CONFIGS / "tube-nominal.yaml").resolve()
    for sc in (sil, nom):
        assert sc.path.is_absolute() and sc.limit_v > 0 and sc.slew_v_per_s > 0
        # the paper raster needs ~52 V at the 20 µm edge (10 µm / 0.194 µm/V): limits leave room
        assert sc.limit_v >= 100
        assert set(sc.sections) == {"controller", "sensor", "dac", "loop", "backend", "daemon", "limits"}
        # the runtime sections are complete and valid (parsed when the scanner is loaded)

        assert sc.controller.damping == "velocity"
        assert sc.sensor.noise_m > 0
        assert sc.dac.bits > 0
        assert sc.loop.clock == "lockstep"


def scanner_raw(tmp_path: Path) -> dict:
    (tmp_path / "m.yaml").write_text("tube: {}\n")  # only has to exist for the scanner config
    return {"scanner": {"name": "t", "design_model": "m.yaml", "plant_model": "m.yaml"},
            "amplifier": {"limit_v": 100.0, "slew_v_per_s": 1e6},
            "controller": {"kp": 1.0}}


def test_scanner_resolves_paths_and_keeps_raw_sections(tmp_path):
    sc = parse_scanner(scanner_raw(tmp_path), tmp_path / "scanner.yaml")
    assert sc.design_model_path == (tmp_path / "m.yaml").resolve()
    assert sc.sections["controller"] == {"kp": 1.0} and sc.sections["daemon"] == {}


BAD_SCANNER = [
    (lambda r: r.update(extra={}), "extra", "unknown key"),
    (lambda r: r["amplifier"].update(gain=2), "amplifier.gain", "unknown key"),
    (lambda r: r["scanner"].update(model="x"), "scanner.model", "unknown key"),
    (lambda r: r.pop("amplifier"), "amplifier", "required"),
    (lambda r: r["amplifier"].update(limit_v=0), "amplifier.limit_v", "> 0"),
    (lambda r: r["amplifier"].update(slew_v_per_s="fast"), "amplifier.slew_v_per_s", "number"),
    # every section is checked when the scanner is loaded, not when a job first uses it
    (lambda r: r.update(loop={"clock": "fast"}), "loop.clock", "must be one of"),
    (lambda r: r.update(loop={"ramp_s": 2.0}), "loop.ramp_s", "<= 1"),
    (lambda r: r.update(sensor={"adc_bits": 40}), "sensor.adc_bits", "<= 32"),
    (lambda r: r.update(dac={"amp_gain": 0}), "dac.amp_gain", "> 0"),
    (lambda r: r.update(controller={"notch": {"freq_hz": 9e3, "zeta_zero": 1.0, "zeta_pole": 0.5}}),
     "controller.notch.zeta_pole", "must exceed zeta_zero"),
    (lambda r: r.update(controller={"velocity": {"gain": -1}}), "controller.velocity.gain", ">= 0"),
    (lambda r: r.update(backend={"lease_ms": 5}), "backend.lease_ms", ">= 100"),
    (lambda r: r.update(backend={"name": "a/b"}), "backend.name", "plant name"),
    (lambda r: r.update(daemon={"queue_size": 0}), "daemon.queue_size", ">= 1"),
    (lambda r: r.update(daemon={"listen": 7447}), "daemon.listen", "endpoints"),
    (lambda r: r.update(daemon={"colour": "red"}), "daemon.colour", "unknown key"),
    (lambda r: r["scanner"].update(design_model="nope.yaml"), "scanner.design_model", "not found"),
    (lambda r: r["scanner"].update(plant_model="m.txt"), "scanner.plant_model", ".npz"),
    (lambda r: r["scanner"].update(name=""), "scanner.name", "non-empty"),
    (lambda r: r.update(controller=[1]), "controller", "mapping"),
]


@pytest.mark.parametrize("edit, field, reason", BAD_SCANNER, ids=[f"{b[1]}:{b[2]}" for b in BAD_SCANNER])
def test_bad_scanner_configs(tmp_path, edit, field, reason):
    raw = scanner_raw(tmp_path)
    edit(raw)
    with pytest.raises(ConfigError) as exc:
        parse_scanner(raw, tmp_path / "scanner.yaml")
    assert exc.value.field == field and reason in exc.value.reason
