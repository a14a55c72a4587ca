"""``scanctl run`` as a user runs it: JSON contract, results on disk, Rerun recording, Ctrl-C."""

import json
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import yaml

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
JOB = yaml.safe_load((CONFIGS / "jobs" / "paper-raster.yaml").read_text())


def scanctl(*args, **kw):
    return [sys.executable, "-m", "scanctl.cli", *args]


def test_run_json_results_and_recording(tmp_path, model_cache):
    rrd = tmp_path / "run.rrd"
    out = tmp_path / "res"
    r = subprocess.run(scanctl("run", str(CONFIGS / "jobs" / "paper-raster.yaml"), "--backend", "sim",
                               "--scanner", str(CONFIGS / "scanner-sil.yaml"), "--rrd", str(rrd),
                               "--results", str(out), "--json"),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    for key in ("rms_error_m", "max_error_m", "ticks", "ticks_per_s", "overruns", "lateness_us",
                "u_ff_rms_v", "u_fb_rms_v", "result_path"):
        assert key in m, key
    assert set(m["lateness_us"]) >= {"p50", "p99", "max"}
    assert m["ticks"] == m["ticks_planned"] > 0
    # results: every channel of every tick, and the same metrics as printed
    with np.load(out / "run.npz") as z:
        for k in ("t", "w_ref", "w", "u_ff", "u_fb", "u", "lateness"):
            assert k in z.files
        n = z["t"].size
        assert n == m["ticks"] + round(2e-3 * m["rate_hz"])  # the job, then the 2 ms ramp
    assert json.loads((out / "metrics.json").read_text())["rms_error_m"] == m["rms_error_m"]
    assert (out / "table.npz").exists()
    # the recording holds one row per recorded tick on every time series
    from rerun.chunk import RrdReader

    rows = Counter()
    for ch in RrdReader(rrd).stream():
        rows[ch.entity_path] += ch.num_rows
    for ax in ("x", "y"):
        for group in ("position", "error", "voltage"):
            assert rows[f"/{ax}/{group}"] == n + 1, (ax, group)  # + the static series names
    assert rows["/timing/lateness_us"] == n
    assert rows["/raster/measured"] == 1 and rows["/raster/reference"] == 1
    assert rows["/frf/design/x_to_x"] == 1 and rows["/frf/plant/x_to_y"] == 1


def test_ctrl_c_ramps_to_zero(tmp_path, model_cache):
    job = json.loads(json.dumps(JOB))
    # ~4 s of scanning in real time (2048 lines of 2 ms) at 10 kHz, where a loaded 2-core machine
    # keeps the period; the first progress line comes after 0.5 s, the Ctrl-C right after it
    job["scan"]["lines"] = 2048
    job["control"].update(mode="feedforward", rate_hz=10000)
    jp = tmp_path / "long.yaml"
    jp.write_text(yaml.safe_dump(job))
    sc = yaml.safe_load((CONFIGS / "scanner-sil.yaml").read_text())
    for k in ("design_model", "plant_model"):
        sc["scanner"][k] = str((CONFIGS / sc["scanner"][k]).resolve())
    sc["loop"]["overrun_policy"] = "continue"  # a late tick on a loaded machine is not this test's
    (tmp_path / "scanner.yaml").write_text(yaml.safe_dump(sc))
    p = subprocess.Popen(scanctl("run", str(jp), "--backend", "sim", "--clock", "realtime",
                                 "--scanner", str(tmp_path / "scanner.yaml"),
                                 "--results", str(tmp_path / "res"), "--json"),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        line = ""
        while "running:" not in line and time.monotonic() < deadline:
            line = p.stderr.readline()
            assert line or p.poll() is None, "scanctl run ended before it ran"
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 1, err
    m = json.loads(out)
    assert m["reason"] == "interrupted" and m["state"] == "stopped"
    assert 0 < m["ticks"] < m["ticks_planned"]
    assert m["final_command_v"] == [0.0, 0.0]
    with np.load(tmp_path / "res" / "run.npz") as z:
        assert np.all(z["u"][-1] == 0.0)


@pytest.mark.parametrize("url", ["notaurl", "rerun+http://127.0.0.1:99999/proxy"])
def test_a_viewer_url_rerun_cannot_use_is_bad_input_before_the_run(tmp_path, model_cache, url):
    """No scheme, a port out of range: exit 2, the flag named with rerun's reason, nothing run."""
    out = tmp_path / "res"
    r = subprocess.run(scanctl("run", str(CONFIGS / "jobs" / "paper-raster.yaml"), "--backend", "sim",
                               "--viewer", url, "--results", str(out), "--json", "-q"),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    err = json.loads(r.stdout)
    assert err["field"] == "--viewer" and url in err["error"] and "invalid endpoint" in err["error"]
    assert "Traceback" not in r.stderr and not out.exists()


def test_an_unreachable_viewer_does_not_cost_the_results(tmp_path, model_cache):
    import socket

    with socket.socket() as s:  # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "res"
    r = subprocess.run(scanctl("run", str(CONFIGS / "jobs" / "paper-raster.yaml"), "--backend", "sim",
                               "--viewer", f"rerun+http://127.0.0.1:{port}/proxy", "--results", str(out),
                               "--json", "-q"),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "telemetry not delivered" in r.stderr
    assert json.loads(r.stdout)["state"] == "stopped"
    assert (out / "run.npz").exists() and (out / "metrics.json").exists()
