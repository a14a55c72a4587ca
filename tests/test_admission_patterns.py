"""The cost check before a run or a submission works for pattern jobs too (spiral, Lissajous,
cycloid, a user's path): they have no lines and no fast axis, so the field a refusal names is
the rate's (or the frames', for a job of several frames), never a crash."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from plant_sim.schema import ConfigError
from scanctl.config.job import load_job
from scanctl.config.limits import LimitSettings
from scanctl.runtime.admission import check_cost, estimate

JOBS = Path(__file__).resolve().parents[1] / "configs" / "jobs"
PATTERNS = ("spiral.yaml", "lissajous.yaml", "cycloid.yaml", "rosette.yaml")


@pytest.mark.parametrize("name", PATTERNS)
def test_a_pattern_job_within_its_limits_passes(name):
    job = load_job(JOBS / name)
    check_cost(job, estimate(job), LimitSettings(), None)  # the machine's memory: these are small


@pytest.mark.parametrize("name", PATTERNS)
def test_a_pattern_job_over_its_memory_limit_is_refused_naming_the_rate(name):
    job = load_job(JOBS / name)
    with pytest.raises(ConfigError) as exc:  # 1 MB, the least limits.memory_bytes takes
        check_cost(job, estimate(job), LimitSettings(memory_bytes=1e6), None)
    assert exc.value.field == "control.rate_hz"
    assert "this job needs" in exc.value.reason


def test_a_pattern_job_of_many_frames_is_refused_naming_the_frames(tmp_path):
    raw = yaml.safe_load((JOBS / "lissajous.yaml").read_text())
    raw["scan"]["frames"] = 3
    (tmp_path / "job.yaml").write_text(yaml.safe_dump(raw))
    job = load_job(tmp_path / "job.yaml")
    with pytest.raises(ConfigError) as exc:
        check_cost(job, estimate(job), LimitSettings(memory_bytes=1e6), None)
    assert exc.value.field == "scan.frames"
