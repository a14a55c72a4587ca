"""The JSON Schema of jobs and scanner files (``scanctl schema``): generated from the declarations
the loaders check with, it accepts every shipped file and refuses every bad case the loaders refuse,
except the rules that join several fields (named below). Our small checker agrees with a full
JSON Schema implementation on all of them."""

from __future__ import annotations

import copy
import json
import subprocess
import sys

import jsonschema
import pytest
import yaml
from test_job import BAD, BAD_SCANNER, CONFIGS, scanner_raw

from plant_sim.schema import read_yaml, schema_errors
from scanctl.config.job import job_schema
from scanctl.config.scanner import parse_scanner, scanner_schema

# what only the loaders can check: rules over several fields, files on disk, and finiteness (JSON
# has no infinity; a YAML job's .inf is the parser's to refuse)
JOB_ONLY_PARSER = {"scan.transition_s:not shorter than a line", "control.rate_hz:samples per line",
                   "scan.lines:samples", "control.rate_hz:finite"}
SCANNER_ONLY_PARSER = {"controller.notch.zeta_pole:must exceed zeta_zero", "scanner.design_model:not found"}


def _full(schema):
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


def _agree(raw, schema) -> bool:
    """Whether ``raw`` conforms, asserting that our checker and jsonschema say the same."""
    ours = not schema_errors(raw, schema)
    assert ours == _full(schema).is_valid(raw), (raw, schema_errors(raw, schema))
    return ours


@pytest.mark.parametrize("path", sorted((CONFIGS / "jobs").glob("*.yaml")), ids=lambda p: p.name)
def test_every_shipped_job_conforms(path):
    assert _agree(read_yaml(path, "job"), job_schema())


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("scanner-*.yaml")), ids=lambda p: p.name)
def test_every_shipped_scanner_conforms(path):
    assert _agree(read_yaml(path, "scanner"), scanner_schema())


@pytest.mark.parametrize("raw, field, reason", BAD, ids=[f"{b[1]}:{b[2]}" for b in BAD])
def test_the_schema_refuses_the_bad_jobs(raw, field, reason):
    if f"{field}:{reason}" in JOB_ONLY_PARSER:
        assert _agree(raw, job_schema())  # the schema cannot see it: the loader must
        return
    assert not _agree(raw, job_schema())
    if field != "job":  # the error names the same field
        assert any(e.startswith(field.split("[")[0]) for e in schema_errors(raw, job_schema())), \
            schema_errors(raw, job_schema())


@pytest.mark.parametrize("edit, field, reason", BAD_SCANNER, ids=[f"{b[1]}:{b[2]}" for b in BAD_SCANNER])
def test_the_schema_refuses_the_bad_scanners(tmp_path, edit, field, reason):
    raw = copy.deepcopy(scanner_raw(tmp_path))
    edit(raw)
    assert _agree(raw, scanner_schema()) == (f"{field}:{reason}" in SCANNER_ONLY_PARSER)


def test_the_schema_carries_the_declared_defaults_and_meaning():
    scan = job_schema()["properties"]["scan"]
    assert scan["required"] == ["range"]  # the raster's own keys: required for the raster only
    assert scan["anyOf"][0]["required"] == ["lines", "fast_axis_hz", "transition_s"]
    assert scan["properties"]["range_mode"]["default"] == "image"
    assert "Hz" in scan["properties"]["fast_axis_hz"]["description"]
    auto = scanner_schema()["properties"]["controller"]["anyOf"][1]["anyOf"][0]["properties"]["auto"]
    unc = auto["anyOf"][0]["properties"]["uncertainty"]  # a number in (0, 0.2], or null: the model's
    assert unc["anyOf"] == [{"type": "number", "exclusiveMinimum": 0.0, "maximum": 0.2}, {"type": "null"}]


def test_scanctl_schema_prints_and_checks(tmp_path):
    r = subprocess.run([sys.executable, "-m", "scanctl.cli", "schema", "job", "--json"],
                       capture_output=True, text=True, check=True)
    assert json.loads(r.stdout) == job_schema()
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(BAD[0][0]))
    r = subprocess.run([sys.executable, "-m", "scanctl.cli", "schema", "job", "--check",
                        str(CONFIGS / "jobs" / "paper-raster.yaml"), str(bad), "--json"],
                       capture_output=True, text=True)
    out = json.loads(r.stdout)
    assert r.returncode == 2 and not out["valid"]
    assert out["errors"][str(bad)] == ["scan.speed: unknown key (allowed: approach_s, center, fast_axis_hz, "
                                       "frames, lines, path, pattern, range, range_mode, transition_s)"]
    assert out["errors"][str(CONFIGS / "jobs" / "paper-raster.yaml")] == []


def test_what_the_schema_allows_the_loader_takes(tmp_path):
    """``controller: auto``, the schema's short form of ``{gains: auto}``, loads as that."""
    raw = scanner_raw(tmp_path)
    raw["controller"] = "auto"
    assert _agree(raw, scanner_schema())
    sc = parse_scanner(raw, tmp_path / "scanner.yaml")
    assert sc.controller.is_auto and sc.sections["controller"] == {"gains": "auto"}
