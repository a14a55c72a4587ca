"""The service survives what a lab does to it, as real processes on 127.0.0.1: a job too big for
its memory, a second daemon on a name or a results folder, a results disk that fills mid-run, a
stderr nobody reads, a clean restart with jobs waiting; and the cost model against measured peaks.
"""

from __future__ import annotations

import errno
import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import test_daemon
import yaml
from test_daemon import (
    CONFIGS,
    JOB,
    DaemonProcess,
    PortTaken,
    alive,
    descendants,
    end,
    long_job,
    on_a_free_port,
    scanctl,
    scanner_file,
    until,
    wait_for,
)

from plant_sim.schema import ConfigError
from scanctl.service.client import Client

ROOT = Path(__file__).resolve().parents[1]
daemon, client = test_daemon.daemon, test_daemon.client  # the fixtures: every process ended


def job_with(**control) -> dict:
    j = json.loads(json.dumps(JOB))
    j["control"].update(control)
    return j


def started(results: Path, *extra: str, **kw) -> DaemonProcess:
    return on_a_free_port(lambda port: DaemonProcess(results, *extra, port=port, **kw))


# ----- admission by resources ------------------------------------------------------------------


def test_a_job_over_its_memory_limit_is_refused_at_submit_and_the_daemon_keeps_serving(daemon, client,
                                                                                      tmp_path):
    # 1 GB: the 4-line job at 50 kHz needs ≈ 0.1 GB, at 1e9 Hz ≈ 7 GB (8e6 samples x ~0.9 kB)
    sc = scanner_file(tmp_path, limits={"memory_bytes": 1.0e9})
    d = daemon("--scanner", str(sc))
    c = client(d)
    ok, body = c.submit(job_with(rate_hz=1.0e9))
    assert not ok and body["field"] == "control.rate_hz", body
    assert "this job needs ≈" in body["error"] and "(limit 1 GB" in body["error"], body
    ok, listing = c.status()
    assert ok and listing["jobs"] == []  # refused, not queued
    ok, small = c.submit(JOB)
    assert ok, small
    assert wait_for(c, small["job_id"])["state"] == "done"
    # the command line says it with exit code 2
    jf = tmp_path / "big.yaml"
    jf.write_text(yaml.safe_dump(job_with(rate_hz=1.0e9)))
    out = scanctl("submit", str(jf), "--connect", d.endpoint)
    assert out.returncode == 2 and "error: control.rate_hz: this job needs" in out.stderr, out.stderr


def test_scanctl_run_refuses_a_job_beyond_the_machines_memory_before_planning(tmp_path):
    jf = tmp_path / "big.yaml"
    big = job_with(rate_hz=1.0e9)  # 16 lines: 4.3e7 samples, ≈ 37 GB
    big["scan"]["lines"] = 16
    jf.write_text(yaml.safe_dump(big))
    t0 = time.monotonic()
    out = scanctl("run", str(jf), "--backend", "sim", "--results", str(tmp_path / "r"), timeout=60)
    assert out.returncode == 2, out.stderr
    assert out.stderr.startswith("error: control.rate_hz: this job needs ≈") and "Traceback" not in out.stderr
    assert time.monotonic() - t0 < 30  # refused before planning (which would take minutes, or die)


def test_the_estimate_bounds_the_measured_peak_over_job_sizes(nominal_model, test_model):
    """The cost model against the peak memory of real plans and runs in fresh processes.

    Measured by ``bench/admission.py`` (ru_maxrss above the process's start-up): the estimate is
    never below the peak, and the peak at least ``(estimate - base) / MARGIN**2``. Sizes: 6e5
    samples planned, 2e5 planned and run (~30 s: a smaller run is dominated by the base and
    would not see a wrong slope; the bench checks 2e5-2e6). The models are in the session's
    cache first (the fixtures): an FE build in the measuring process would raise its start-up
    peak above what the job adds.
    """
    sys.path.insert(0, str(ROOT / "bench"))
    from admission import measure

    from scanctl.runtime.admission import MARGIN, PLAN_BASE_BYTES, RUN_BASE_BYTES

    for lines, kind in ((6000, "plan"), (2000, "run")):
        r = measure(lines, kind, timeout=120)
        assert abs(r["estimated_samples"] - r["samples"]) <= 0.02 * r["samples"], r
        est, base, got = ((r["estimate_plan_bytes"], PLAN_BASE_BYTES, r["plan_bytes"]) if kind == "plan"
                          else (r["estimate_run_bytes"], RUN_BASE_BYTES, r["run_bytes"]))
        assert got <= est, r
        assert got >= (est - base) / MARGIN**2, r
        if kind == "run":
            assert r["disk_bytes"] <= r["estimate_disk_bytes"], r


# ----- one daemon per name, one per results folder -----------------------------------------------


def test_a_second_daemon_on_the_same_results_folder_refuses_to_start(daemon, client, tmp_path):
    results = tmp_path / "results"
    d = daemon("--clock", "realtime", results=results)
    c = client(d)
    ok, a = c.submit(long_job(400))
    assert ok
    until(lambda: c.status(a["job_id"])[1]["state"] == "running", 60, "the job running")
    with pytest.raises(RuntimeError) as e:
        started(results).stop()  # (stopped, should it start after all)
    msg = str(e.value)
    assert "daemon.results_dir" in msg and f"pid {d.p.pid}" in msg, msg
    rec = wait_for(c, a["job_id"])
    assert rec["state"] == "done", rec  # the first daemon's job was not touched
    ok, hist = c.status(a["job_id"])
    assert ok and hist["state"] == "done"


def test_a_second_daemon_with_the_same_name_behind_a_router_refuses_to_start(tmp_path):
    from test_router import RouterProcess

    router = on_a_free_port(lambda port: RouterProcess(port, tmp_path))
    first = None
    try:
        first = DaemonProcess(tmp_path / "a", "--connect", router.endpoint, listen=False)
        with pytest.raises(RuntimeError) as e:
            second = DaemonProcess(tmp_path / "b", "--connect", router.endpoint, listen=False)
            second.stop()
        msg = str(e.value)
        assert "scanner.name" in msg and "tube0" in msg and f"pid {first.p.pid}" in msg, msg
        with Client("tube0", router.endpoint) as c:  # the first one still serves every job
            ok, body = c.submit(JOB)
            assert ok and wait_for(c, body["job_id"])["state"] == "done"
    finally:
        if first is not None:
            first.stop()
        router.stop()


# ----- no scan lost to a full disk ---------------------------------------------------------------


@pytest.fixture
def small_disk(tmp_path):
    """A 24 MB tmpfs (root only; skipped elsewhere), unmounted after the test."""
    where = tmp_path / "disk"
    where.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=24m", "tmpfs", str(where)], capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.decode().strip()}")
    yield where
    subprocess.run(["umount", "-l", str(where)], check=False)


def fill(folder: Path) -> int:
    """Write into ``folder`` until the disk is full; bytes written."""
    n = 0
    with open(folder / "filler", "wb") as fh:
        block = b"\0" * (1 << 16)
        try:
            while True:
                n += fh.write(block)
                fh.flush()
        except OSError as exc:
            assert exc.errno == errno.ENOSPC
    return n


def test_a_results_disk_that_fills_mid_run_keeps_the_scan(daemon, client, tmp_path, small_disk):
    results = small_disk / "results"
    sc = scanner_file(tmp_path, daemon={"rrd": False},
                      loop={"clock": "realtime", "overrun_policy": "continue"})
    d = daemon("--scanner", str(sc), results=results)
    c = client(d)
    ok, a = c.submit(long_job(600))  # 6e4 samples: ≈ 12 MB of results, estimated ≈ 16 MB
    assert ok, a
    until(lambda: c.status(a["job_id"])[1].get("progress", 0) >= 0.2, 60, "the job running")
    filled = fill(small_disk)  # another writer takes every byte left while the job runs
    assert filled > 0
    rec = wait_for(c, a["job_id"])
    (small_disk / "filler").unlink()
    assert rec["state"] == "done", rec  # its results' space was held before the first tick
    with np.load(Path(rec["result"]) / "run.npz") as z:
        assert z["t"].size == rec["metrics"]["ticks"] + rec["metrics"]["ramp_ticks"]


def test_a_disk_full_before_the_run_refuses_the_job_before_any_voltage(daemon, client, tmp_path, small_disk):
    results = small_disk / "results"
    sc = scanner_file(tmp_path, daemon={"rrd": False})
    d = daemon("--scanner", str(sc), results=results)
    c = client(d)
    fill(small_disk)
    ok, body = c.submit(long_job(600))
    assert not ok and body["field"] == "scan.lines" and "of disk" in body["error"], body


def test_results_that_cannot_be_written_fault_the_run_and_keep_what_was(tmp_path, monkeypatch):
    """An injected ENOSPC for the big files of the results folder (``run.npz``, ``table.npz``):
    ``metrics.json`` is kept there, the two others go to the rescue folder, readable, and the
    run is faulted with the reason, what was kept and where the rest went."""
    import plant_sim.files
    import scanctl.runtime.record as record_mod
    from scanctl.config.job import parse_job
    from scanctl.config.scanner import load_scanner
    from scanctl.runtime.run import run_job, setup

    full = tmp_path / "r"
    real = plant_sim.files.save_npz

    def save_npz(path, arrays):
        if Path(path).parent == full:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, arrays)

    monkeypatch.setattr(plant_sim.files, "save_npz", save_npz)
    monkeypatch.setattr(record_mod, "save_npz", save_npz)
    import scanctl.planning.table as table_mod
    monkeypatch.setattr(table_mod, "save_npz", save_npz)
    monkeypatch.setenv("SCANCTL_RESCUE", str(tmp_path / "rescue"))
    s = setup(parse_job(job_with(mode="feedforward")), load_scanner(CONFIGS / "scanner-sil.yaml"))
    m = run_job(s, results_dir=full)
    assert m["state"] == "faulted" and m["error"].startswith("results: could not write run.npz"), m
    res = m["results"]
    assert res["kept"] == ["metrics.json"] and set(res["lost"]) == {"run.npz", "table.npz"}, res
    assert res["rescued_to"] == str(tmp_path / "rescue" / "r") and "saved to" in m["error"]
    with np.load(tmp_path / "rescue" / "r" / "run.npz") as z:
        assert z["t"].size == m["ticks"] + m["ramp_ticks"] and m["ticks"] == m["ticks_planned"]
    for where in (full, tmp_path / "rescue" / "r"):
        assert json.loads((where / "metrics.json").read_text())["state"] == "faulted"
    assert not (full / ".results-reserve").exists()


def test_a_full_job_store_is_a_service_error():
    from scanctl.service.daemon import StoreError, error_body

    body = error_body(StoreError("the job store x cannot take the job: database or disk is full"))
    assert body["service"] is True and body["field"] == "daemon.store"


# ----- signals and restarts ----------------------------------------------------------------------


def daemon_with_stderr(port: int, fd: int, results: Path) -> subprocess.Popen:
    """``scanctl daemon`` with stderr on ``fd``, once it serves (:class:`PortTaken` otherwise:
    its stderr cannot be read to tell, so a failed start is tried again on another port)."""
    cmd = [sys.executable, "-m", "scanctl.cli", "daemon", "--backend", "sim", "--scanner",
           str(CONFIGS / "scanner-sil.yaml"), "--listen", f"tcp/127.0.0.1:{port}", "--results", str(results)]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=fd, text=True)
    # a daemon blocked on its stderr never says ready: fail then, do not wait forever
    ready, _, _ = select.select([p.stdout], [], [], 180.0)
    if not ready:
        end(p, timeout=5)
        p.stdout.close()
        raise AssertionError("the daemon did not get ready within 180 s (blocked on its stderr?)")
    line = p.stdout.readline()
    if not line:
        end(p)
        p.stdout.close()
        raise PortTaken(f"daemon on {port} did not start")
    assert json.loads(line)["ready"] is True, line
    p.endpoint = f"tcp/127.0.0.1:{port}"
    return p


def test_a_daemon_whose_stderr_nobody_reads_stops_on_sigterm(tmp_path, model_cache):
    """stderr a pipe that is full (its reader stopped reading): every log line would block."""
    r, w = os.pipe()
    os.set_blocking(w, False)
    try:
        while True:
            os.write(w, b"x" * 4096)  # fill the pipe to the brim
    except BlockingIOError:
        pass
    os.set_blocking(w, True)
    p = on_a_free_port(lambda port: daemon_with_stderr(port, w, tmp_path / "r"))
    os.close(w)
    try:
        with Client("tube0", p.endpoint) as c:  # a job: log lines, all blocked
            ok, body = c.submit(JOB)
            assert ok
            wait_for(c, body["job_id"])
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=30) == 0
    finally:
        os.close(r)
        end(p, timeout=5)
        p.stdout.close()


def test_a_daemon_whose_stderr_reader_has_gone_stops_on_sigterm(tmp_path, model_cache):
    r, w = os.pipe()
    p = on_a_free_port(lambda port: daemon_with_stderr(port, w, tmp_path / "r"))
    os.close(w)
    os.close(r)  # the reader is gone: every write to stderr is a broken pipe
    try:
        with Client("tube0", p.endpoint) as c:  # a job: log lines, each a broken pipe
            ok, body = c.submit(JOB)
            assert ok
            wait_for(c, body["job_id"])
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=30) == 0
    finally:
        end(p, timeout=5)
        p.stdout.close()


def test_queued_jobs_survive_a_clean_restart_and_run(daemon, client, tmp_path):
    results = tmp_path / "results"
    d = daemon("--clock", "realtime", results=results)
    c = client(d)
    ok, a = c.submit(long_job(1500))
    ids = [c.submit(JOB)[1]["job_id"] for _ in range(2)]
    until(lambda: c.status(a["job_id"])[1].get("progress", 0) >= 0.05, 60, "the first job scanning")
    d.kill(signal.SIGTERM)  # a clean stop: the running job ramps and is cancelled; the others wait
    assert d.p.returncode == 0
    d2 = daemon(results=results)
    c2 = client(d2)
    ok, first = c2.status(a["job_id"])
    assert first["state"] == "cancelled", first
    for jid in ids:
        rec = wait_for(c2, jid)
        assert rec["state"] == "done" and "stopped cleanly" in rec["note"], rec
    out = scanctl("status", "--connect", d2.endpoint)
    assert "queued again" in out.stdout, out.stdout


def test_jobs_lost_to_a_crash_say_what_they_were_doing(daemon, client, tmp_path):
    results = tmp_path / "results"
    d = daemon("--clock", "realtime", results=results)
    c = client(d)
    ok, a = c.submit(long_job(1500))
    ok, b = c.submit(JOB)
    until(lambda: c.status(a["job_id"])[1]["state"] == "running", 60, "the first job running")
    d.kill(signal.SIGKILL)
    d2 = daemon(results=results)
    c2 = client(d2)
    for jid, was in ((a["job_id"], "running"), (b["job_id"], "queued")):
        rec = c2.status(jid)[1]
        assert rec["state"] == "failed" and rec["error"] == "daemon restarted", rec
        assert rec["lost"].endswith(f"while this job was {was}"), rec


def test_a_missing_learning_model_file_is_refused_at_submit(daemon, client, tmp_path):
    d = daemon()
    c = client(d)
    j = job_with(mode="feedforward")
    j["scan"]["frames"] = 2
    j["learning"] = {"mode": "ilc", "model": str(tmp_path / "nowhere.npz")}
    ok, body = c.submit(j)
    assert not ok and body["field"] == "learning.model" and "no model file" in body["error"], body


def test_scanctl_daemon_says_where_its_results_go_and_the_default_is_no_package_folder(tmp_path):
    from scanctl.config.scanner import load_scanner

    sc = load_scanner(CONFIGS / "scanner-sil.yaml")
    pkg = Path(__import__("plant_sim").__file__).resolve().parent
    assert pkg not in sc.daemon.results_dir.parents and ROOT not in sc.daemon.results_dir.parents
    env = {**os.environ, "SCANCTL_DATA": str(tmp_path / "data")}
    out = subprocess.run([sys.executable, "-c", "from scanctl.config.scanner import load_scanner;"
                          f"print(load_scanner({str(CONFIGS / 'scanner-sil.yaml')!r}).daemon.results_dir)"],
                         capture_output=True, text=True, env=env, timeout=60)
    assert out.stdout.strip() == str((tmp_path / "data" / "tube0").resolve())


def test_a_results_folder_that_is_a_file_is_refused(tmp_path):
    from scanctl.runtime.admission import check_writable

    (tmp_path / "f").write_text("x")
    with pytest.raises(ConfigError) as e:
        check_writable(tmp_path / "f" / "r", "--results")
    assert e.value.field == "--results"



# ----- the rest of the list ----------------------------------------------------------------------


def test_tune_without_a_job_caches_its_design_and_says_which_terms_it_uses(tmp_path, monkeypatch, capsys):
    """The generic design (minutes of Nelder-Mead) stood in for by a fast one with ``kp = 0``: the
    first call designs (and says so on stderr), the second comes from the cache, and the output
    names the terms used, not a PI."""
    import argparse
    import logging

    import scanctl.cli.tune as tune
    from scanctl.config.controller import ControllerSettings, Velocity
    from scanctl.feedback.tuning import Design

    calls = []

    def quick(model, Ts, damping, ms_max):
        calls.append(Ts)
        s = ControllerSettings(kp=0.0, ki=2.0e9, damping="velocity",
                               velocity=Velocity(gain=1500.0, cutoff_hz=3000.0, zeta=0.05))
        return Design(s, 1.9, 0.3, 0.01, 0.999)

    monkeypatch.setattr(tune, "design_gains", quick)
    args = argparse.Namespace(scanner=str(CONFIGS / "scanner-sil.yaml"), job=None, rate=43210.0,
                              damping="velocity", ms_max=None, no_cache=False, json=False)
    logging.getLogger("scanctl").setLevel(logging.INFO)
    assert tune.cmd_tune(args) == 0
    first = capsys.readouterr().out
    assert tune.cmd_tune(args) == 0
    second = capsys.readouterr().out
    assert len(calls) == 1  # the second one from the cache
    assert "(from the cache)" in second and "(from the cache)" not in first
    assert "# uses: I + velocity damping; no proportional (kp 0) term" in second, second
    args.json = True
    assert tune.cmd_tune(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["cached"] is True and out["terms_used"].startswith("I + velocity damping")


def test_cancel_and_status_of_an_empty_job_id_are_clear_errors():
    for cmd in (("cancel", ""), ("status", " x")):
        out = scanctl(*cmd, "--connect", "tcp/127.0.0.1:1", "--timeout", "1", timeout=60)
        assert out.returncode == 2 and out.stderr.startswith("error: job_id: "), out.stderr
        assert "Traceback" not in out.stderr


def test_a_job_file_that_is_not_utf8_is_a_clear_error(tmp_path):
    jf = tmp_path / "job.yaml"
    jf.write_bytes(b"scan:\n  lines: 4\n\xff\xfe\x00garbage\n")
    out = scanctl("run", str(jf), "--backend", "sim", "--results", str(tmp_path / "r"), timeout=60)
    assert out.returncode == 2 and "not UTF-8" in out.stderr and "Traceback" not in out.stderr, out.stderr


def test_run_with_no_plant_at_the_endpoint_exits_3(tmp_path):
    sc = scanner_file(tmp_path, backend={"connect_timeout_s": 1.0})
    jf = tmp_path / "job.yaml"
    jf.write_text(yaml.safe_dump(JOB))
    out = scanctl("run", str(jf), "--scanner", str(sc), "--plant-endpoint", "tcp/127.0.0.1:9",
                  "--results", str(tmp_path / "r"), timeout=120)
    assert out.returncode == 3 and "error: backend: no plant" in out.stderr, out.stderr


def test_ctrl_c_while_submit_waits_says_the_job_goes_on(daemon, tmp_path):
    d = daemon("--clock", "realtime")
    jf = tmp_path / "job.json"
    jf.write_text(json.dumps(long_job(1500)))
    p = subprocess.Popen([sys.executable, "-m", "scanctl.cli", "submit", str(jf), "--wait", "--connect",
                          d.endpoint], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = p.stderr.readline()  # "<id>: queued 0 %": it waits
        assert ": " in line, line
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=30)
        assert p.returncode == 1 and "goes on at the daemon" in err and "Traceback" not in err, err
    finally:
        end(p)


def embedded_plants(pid: int) -> list[int]:
    """The plant processes ``pid`` started (``plant_sim.sil.serve_cmd``)."""
    out = []
    for k in alive(descendants(pid)):
        try:
            if b"plant_sim.sil.serve_cmd" in Path(f"/proc/{k}/cmdline").read_bytes():
                out.append(k)
        except OSError:
            pass
    return out


def test_a_frozen_embedded_plant_ends_the_run_at_its_reply_timeout(tmp_path, model_cache):
    """SIGSTOP of the plant ``scanctl run`` started itself: the run faults at the 0.5 s reply
    timeout and ends the frozen plant: continued, it takes its SIGTERM (a plant still there 2 s
    after it is killed, and the run says so on stderr: without the SIGCONT that is every frozen
    plant)."""
    from test_sil import Proc, scanctl_run, write_job, write_scanner

    name = f"frz{os.getpid()}"
    job, sc = write_job(tmp_path, 96), write_scanner(tmp_path, reply_timeout_s=0.5, name=name)
    run = Proc(scanctl_run(job, sc, tmp_path / "r"))
    try:
        run.wait_for("running:", timeout=300)  # the first test of a session builds the models
        (pid,) = until(lambda: embedded_plants(run.pid), 10, "the embedded plant")
        os.kill(pid, signal.SIGSTOP)
        rc, out = run.finish(timeout=30)
    finally:
        run.kill()
    m = json.loads(out)
    assert rc == 1 and m["state"] == "faulted" and "within 0.5 s" in m["error"], m["error"]
    assert not any("of SIGTERM: killed" in ln for ln in run.err), "".join(run.err)
    assert pid not in alive({pid})


def test_ctrl_c_in_model_build_is_one_line_and_exit_1(tmp_path):
    env = {**os.environ, "SCANCTL_CACHE": str(tmp_path / "cache")}  # a real build, not the cache
    cmd = [sys.executable, "-m", "scanctl.cli", "model", "build", str(CONFIGS / "tube-nominal.yaml")]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        first = p.stderr.readline()  # "mesh: … elements": it is building
        assert "mesh" in first, first
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=60)
        assert p.returncode == 1 and "interrupted" in err and "Traceback" not in err, err
    finally:
        end(p)
