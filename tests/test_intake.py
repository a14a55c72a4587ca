"""The daemon's job intake: a message is checked against the published job schema (``scanctl schema
job``) before anything else, and the reply names the schema's field and reason, in the reply's
usual ``{"error", "field"}``; what the schema cannot see (rules across fields) the parser refuses
after it. Over a real daemon process and a real Zenoh session (tests/test_daemon.py's)."""

from __future__ import annotations

import json

import pytest
from test_daemon import JOB, client, daemon  # noqa: F401 - the fixtures
from test_job import BAD
from test_schema import JOB_ONLY_PARSER

from plant_sim.schema import ConfigError, check_schema, schema_problems
from scanctl.config.job import job_schema, parse_job


def expected(raw) -> dict:
    """The reply a bad job should get: the schema's first problem, else the parser's error."""
    problems = schema_problems(raw, job_schema())
    if problems:
        field, reason = problems[0]
        return {"error": reason, "field": field or "job"}
    with pytest.raises(ConfigError) as exc:
        parse_job(raw)
    return {"error": exc.value.reason, "field": exc.value.field}


def test_check_schema_names_the_first_field_and_the_reason():
    bad = {**JOB, "scan": {**JOB["scan"], "lines": "many"}}
    with pytest.raises(ConfigError) as exc:
        check_schema(bad, job_schema(), "job")
    # the schema's words, not the parser's ("must be an integer"): the schema spoke first
    assert (exc.value.field, exc.value.reason) == ("scan.lines", "must be of type integer, got str 'many'")
    with pytest.raises(ConfigError, match=r"^job: must be of type object, got list"):
        check_schema([1], job_schema(), "job")
    check_schema(JOB, job_schema(), "job")  # a good job passes


def test_the_daemon_refuses_bad_jobs_by_the_schema_first(daemon, client):  # noqa: F811
    """Every bad job of tests/test_job.py, sent as a message: the reply is the schema's first
    problem where the schema sees one (all but the rules across fields), else the parser's."""
    c = client(daemon())
    by_parser = 0
    for raw, field, reason in BAD:
        ok, body = c.ask("jobs/submit", json.dumps(raw).encode())
        want = expected(raw)
        assert not ok and {k: body.get(k) for k in want} == want, (raw, body)
        assert body["field"].split("[")[0].startswith(field.split("[")[0]) or field == "job", (field, body)
        by_parser += not schema_problems(raw, job_schema())
        assert bool(schema_problems(raw, job_schema())) != (f"{field}:{reason}" in JOB_ONLY_PARSER)
    assert by_parser < len(BAD) / 4  # the schema refuses most; the rules across fields are the parser's
    ok, listing = c.status()
    assert ok and listing["jobs"] == []  # nothing was queued


@pytest.mark.parametrize("name", ["spiral", "lissajous", "cycloid", "rosette", "paper-raster"])
def test_a_job_over_its_limits_is_refused_naming_a_field(name):
    """Every shipped kind of job (patterns and a path have no lines) over a 1 MB memory limit is
    refused with the field that makes it big, before it is planned."""
    from test_job import CONFIGS

    from scanctl.config.job import load_job
    from scanctl.config.limits import LimitSettings
    from scanctl.runtime.admission import check_cost, estimate

    job = load_job(CONFIGS / "jobs" / f"{name}.yaml")
    with pytest.raises(ConfigError, match="this job needs") as exc:
        check_cost(job, estimate(job), LimitSettings(memory_bytes=1e6), None)
    assert exc.value.field in ("control.rate_hz", "scan.lines", "scan.frames")
