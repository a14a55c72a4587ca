"""One serialiser, :func:`plant_sim.schema.to_builtins`, for every declared section: the job's
``to_dict`` (and so its hash), ``scanctl tune``'s YAML and ``--json`` of a controller give what
the hand-written serialisers they replaced gave, byte for byte, on every shipped config (the old
ones are kept below, verbatim, as the reference)."""

from __future__ import annotations

import json
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np
import pytest
import yaml
from test_job import CONFIGS

from plant_sim.schema import to_builtins
from scanctl.cli.tune import controller_yaml, settings_json
from scanctl.config.controller import Term, parse_controller
from scanctl.config.job import PATTERN_SECTIONS, RASTER_ONLY, Job, load_job, parse_job
from scanctl.config.scanner import load_scanner

# ----- the serialisers as they were ----------------------------------------------------------


def old_job_dict(job: Job) -> dict:
    d = {f.name: dict(vars(getattr(job, f.name))) for f in fields(job) if getattr(job, f.name) is not None}
    scan = d["scan"]
    scan["range"], scan["center"] = list(job.scan.range), list(job.scan.center)
    for k in ("approach_s", "path", *RASTER_ONLY):
        if scan[k] is None:
            del scan[k]
    for name in PATTERN_SECTIONS:
        if name in d:
            d[name] = {k: v for k, v in d[name].items() if v is not None}
    return d


def old_controller_yaml(d) -> str:
    s = d.settings
    lines = ["controller:", f"  kp: {s.kp:.6g}          # V/m", f"  ki: {s.ki:.6g}      # V/(m s)",
             f"  damping: {s.damping}"]
    if s.damping == "velocity":
        v = s.velocity
        lines += ["  velocity:", f"    gain: {v.gain:.6g}        # V s/m",
                  f"    cutoff_hz: {v.cutoff_hz:.6g}", f"    zeta: {v.zeta:.6g}"]
    elif s.damping == "ppf":
        p = s.ppf
        lines += ["  ppf:", f"    gain: {p.gain:.6g}        # V/m", f"    freq_hz: {p.freq_hz:.6g}",
                  f"    zeta: {p.zeta:.6g}"]
    n = s.notch
    if n.freq_hz > 0 and s.damping != "none":
        lines += ["  notch:                  # band-stop on the damping path",
                  f"    freq_hz: {n.freq_hz:.6g}", f"    zeta_zero: {n.zeta_zero:.6g}",
                  f"    zeta_pole: {n.zeta_pole:.6g}"]
    if s.terms:
        lines += ["  terms:                  # c/(s - p) + conj: resonators (zeta 0) and shaping terms"]
        lines += [f"    - {{freq_hz: {t.freq_hz:.9g}, zeta: {t.zeta:.6g}, gain: {t.gain:.9g}, "
                  f"phase_deg: {t.phase_deg:.9g}}}" for t in s.terms]
    return "\n".join(lines)


def old_settings_json(s) -> dict:
    return {"kp": s.kp, "ki": s.ki, "damping": s.damping, "velocity": vars(s.velocity),
            "ppf": vars(s.ppf), "notch": vars(s.notch), "terms": [vars(t) for t in s.terms]}


# ----- the cases: every shipped job and scanner, and the controllers a design gives -----------

JOBS = sorted((CONFIGS / "jobs").glob("*.yaml"))
SCANNERS = sorted(CONFIGS.glob("scanner-*.yaml"))


@dataclass
class Design:  # what controller_yaml reads of a design
    settings: object


def controllers():
    out = {p.name: load_scanner(p).controller for p in SCANNERS}
    base = out["scanner-oracle.yaml"]
    # what a design hands over: numpy floats, every damping law, terms (resonators and shaping)
    terms = (Term(250.0, 3.0e4), Term(np.float64(1234.56789012), np.float64(7.123456789), 0.02, -37.5))
    out["designed"] = replace(base, kp=np.float64(base.kp) * (1 + 1e-9), terms=terms)
    out["ppf"] = parse_controller({"kp": 1e-3, "ki": 40.0, "damping": "ppf", "ppf": {"gain": 2e4}})
    out["none"] = parse_controller({"kp": 1e-3, "damping": "none", "notch": {"freq_hz": 14e3}})
    out["defaults"] = parse_controller(None)
    return out


CONTROLLERS = controllers()


@pytest.mark.parametrize("path", JOBS, ids=lambda p: p.name)
def test_a_job_serialises_as_it_did(path):
    job = load_job(path)
    new, old = job.to_dict(), old_job_dict(job)
    assert json.dumps(new) == json.dumps(old)  # same keys, order, values and number types
    assert yaml.safe_dump(new) == yaml.safe_dump(old)
    assert parse_job(new) == job  # and it still parses back into the same job


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_a_controller_prints_as_it_did(name):
    s = CONTROLLERS[name]
    assert controller_yaml(Design(s)) == old_controller_yaml(Design(s))
    assert json.dumps(settings_json(s)) == json.dumps(old_settings_json(s))


def test_the_cases_cover_every_branch_of_the_printout():
    printed = "\n".join(controller_yaml(Design(s)) for s in CONTROLLERS.values())
    for block in ("velocity:", "ppf:", "notch:", "terms:", "damping: none"):
        assert block in printed, block


def test_to_builtins_of_what_the_configs_hold():
    got = to_builtins({"a": (1, 2.5), "p": Path("/x/y"), "n": np.arange(3), "s": np.float32(0.5),
                       "i": np.int64(7), "t": Term(1.0, 2.0), "none": None, "b": True})
    assert got == {"a": [1, 2.5], "p": "/x/y", "n": [0, 1, 2], "s": 0.5, "i": 7,
                   "t": {"freq_hz": 1.0, "gain": 2.0, "zeta": 0.0, "phase_deg": 0.0}, "none": None, "b": True}
    assert json.loads(json.dumps(got)) == got and type(got["i"]) is int
    with pytest.raises(TypeError, match="no JSON form for object"):
        to_builtins(object())
