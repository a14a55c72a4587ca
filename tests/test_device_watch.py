"""Live telemetry from the device: a job on the ``device`` backend (the loop in the plant process,
over plain Zenoh) run by a daemon in real time streams to a running ``scanctl watch`` while the
device runs — real processes on loopback (daemon, its plant process, the watch)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import numpy as np
import pyarrow as pa
import test_daemon
from test_daemon import end, scanner_file, until
from test_router import short_realtime_job, wait_done

STATE_HZ = 50.0  # the daemon's live samples a second
daemon, client = test_daemon.daemon, test_daemon.client  # the daemon's fixtures


def job_times(rrd, entity: str) -> np.ndarray:
    """The job time (s, the ``time`` timeline) of every sample of ``entity`` in a recording."""
    from rerun.chunk import RrdReader

    t = [ch.to_record_batch().column("time").cast(pa.int64()).to_numpy() / 1e9
         for ch in RrdReader(rrd).stream() if ch.entity_path == entity and not ch.is_static]
    return np.sort(np.concatenate(t)) if t else np.array([])


def test_a_device_job_streams_to_scanctl_watch_while_the_device_runs(daemon, client, tmp_path):
    sc = scanner_file(tmp_path, loop={"overrun_policy": "continue"}, daemon={"state_hz": STATE_HZ},
                      backend={"kind": "device", "device": {"target": "zenoh"}})
    d = daemon("--scanner", str(sc), "--backend", "device", "--clock", "realtime")
    rrd = tmp_path / "device.rrd"
    log = open(tmp_path / "watch.stderr", "w+")
    w = subprocess.Popen([sys.executable, "-m", "scanctl.cli", "watch", "--connect", d.endpoint,
                          "--scanner-name", "tube0", "--rrd", str(rrd), "--json"],
                         stdout=subprocess.PIPE, stderr=log, text=True)
    try:
        until(lambda: "watching" in (tmp_path / "watch.stderr").read_text() or w.poll() is not None, 60,
              "the watch to subscribe")
        assert w.poll() is None, (tmp_path / "watch.stderr").read_text()
        c = client(d)
        job = short_realtime_job(150)  # ~0.3 s of scanning in real time on the device
        ok, body = c.submit(job)
        assert ok, body
        rec = wait_done(c, body["job_id"])
        assert rec["state"] == "done", rec
        w.send_signal(signal.SIGTERM)
        out, _ = w.communicate(timeout=60)
    finally:
        end(w)
        log.close()
    assert w.returncode == 0, (tmp_path / "watch.stderr").read_text()
    seen = json.loads(out)["scanners"]["tube0"]
    t = job_times(rrd, "/tube0/x/position")
    assert t.size == seen["samples"] > 0
    # a sample carries the last tick the host had of the device's recording; one taken before the
    # device's last tick of the job (t < ticks * Ts) was taken while the device ran. A device that
    # gave its recording only at the end would show none: the daemon samples every 1/STATE_HZ
    # (20 ms) and the recording streams every 5 ms, so a 0.3 s run shows ~15 distinct ones
    # (at least 3 asked: a loaded machine may delay a few of them)
    t_end = rec["metrics"]["ticks"] / job["control"]["rate_hz"]
    during = np.unique(t[t < t_end])
    assert during.size >= 3, (during, t_end, t)
