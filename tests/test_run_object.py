"""The Run (scanctl.runtime.run.Run): its hooks' order and counts, a cancel through them, and
one recording whichever caller (``scanctl run``, the daemon) plays a job through it."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

from scanctl.config.controller import parse_controller
from scanctl.config.job import parse_job
from scanctl.config.scanner import load_scanner
from scanctl.runtime.run import Run, RunCancelled, RunHooks, plan_job, setup, sim_driver

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
# the 50 kHz gains configs/scanner-sil.yaml shipped before gains: auto (tests/test_auto_gains.py's)
FIXED_50K = parse_controller({
    "kp": 84242.7, "ki": 2.02533e+10, "damping": "velocity",
    "velocity": {"gain": 1484.1, "cutoff_hz": 3022.37, "zeta": 0.0468044},
    "notch": {"freq_hz": 10156.3, "zeta_zero": 0.016365, "zeta_pole": 1.3049}})
RASTER = yaml.safe_load((CONFIGS / "jobs" / "paper-raster.yaml").read_text())


def short_job(frames: int = 1, mode: str = "feedforward", lines: int = 2):
    """The paper raster cut to ``lines`` lines (2 ms each at 50 kHz): 100s of ticks, not 40 000."""
    raw = json.loads(json.dumps(RASTER))
    raw["scan"].update(lines=lines, frames=frames)
    raw["control"]["mode"] = mode
    return parse_job(raw)


@pytest.fixture(scope="module")
def sil(test_model, nominal_model):
    return load_scanner(CONFIGS / "scanner-sil.yaml")


class Telemetry:
    """A telemetry stand-in that writes what it is told into the shared event list."""

    def __init__(self, events: list):
        self.events = events

    def start(self, loop, table=None, offset_s=None):
        self.events.append(("tel.start", offset_s))

    def stop(self):
        self.events.append(("tel.stop",))

    def log_frames(self, rows):
        self.events.append(("tel.frames", len(rows)))


def recorded_hooks(events: list, cancel_at: float | None = None) -> RunHooks:
    """Hooks that log every call; ``cancel()`` says yes once progress passes ``cancel_at`` of the job."""
    seen = {"frac": 0.0}

    def progress(n, N):
        events.append(("progress", n, N))
        seen["frac"] = n / N

    def cancel():
        events.append(("cancel",))
        return cancel_at is not None and seen["frac"] >= cancel_at

    return RunHooks(progress=progress, on_loop=lambda loop: events.append(("loop", loop)),
                    on_frame=lambda row: events.append(("frame", row["frame"])), telemetry=Telemetry(events),
                    cancel=cancel)


def test_hooks_are_called_in_the_documented_order_and_counts(sil):
    """Per frame: cancel → on_loop → telemetry start → progress (every 5 % of the frame, the job's
    ticks counted over all frames, cancel asked at each) → telemetry stop → on_frame; then the
    telemetry gets the frames' rows once."""
    frames = 3
    events: list = []
    m = Run(setup(short_job(frames), sil), sim_driver, hooks=recorded_hooks(events)).run()
    assert [r["reason"] for r in m["frames"]] == ["done"] * frames
    kinds = [e[0] for e in events]
    assert kinds[-1] == "tel.frames" and events[-1][1] == frames and kinds.count("tel.frames") == 1
    per_frame, offsets = [], []
    i = 0
    for k in range(frames):
        assert kinds[i:i + 3] == ["cancel", "loop", "tel.start"], (k, kinds[i:i + 3])
        offsets.append(events[i + 2][1])
        j = kinds.index("tel.stop", i)
        body = kinds[i + 3:j]
        assert body == ["progress", "cancel"] * (len(body) // 2)  # cancel asked at every progress step
        per_frame.append([e for e in events[i + 3:j] if e[0] == "progress"])
        assert kinds[j + 1] == "frame" and events[j + 1][1] == k + 1
        i = j + 2
    assert kinds[i] == "tel.frames"
    assert offsets[0] is None and 0 < offsets[1] < offsets[2]  # later frames follow on the time line
    N = m["ticks_planned"]
    counts = {len(p) for p in per_frame}
    # the loop reports every N // 20 ticks: 20 reports a frame (±1 for where it starts and ends)
    assert len(counts) == 1 and 19 <= counts.pop() <= 21
    ns = [e[1] for p in per_frame for e in p]
    assert all(e[2] == frames * N for p in per_frame for e in p)  # the job's ticks
    assert ns == sorted(ns) and ns[-1] < frames * N and per_frame[1][0][1] >= N  # frame 2 counts on


def test_a_cancel_through_the_hooks_stops_the_frame_ramped_and_ends_the_job(sil, tmp_path):
    """cancel() turning true half way through frame 1 of 2: frame 1 stops ``cancelled`` at the next
    progress step, ramps to 0 V, frame 2 never starts, the results are written."""
    events: list = []
    out = tmp_path / "r"
    m = Run(setup(short_job(2), sil), sim_driver, out, recorded_hooks(events, cancel_at=0.25)).run()
    N = m["ticks_planned"]
    assert m["reason"] == "cancelled" and m["state"] == "stopped" and m["exit_code"] == 1
    assert len(m["frames"]) == 1 and m["frames"][0]["reason"] == "cancelled"
    # stopped within one progress step (N // 20 ticks) of the request at a quarter of the job (2 frames)
    assert N // 2 <= m["ticks"] <= N // 2 + N // 20 + 1, (m["ticks"], N)
    assert m["ramp_ticks"] > 0 and m["final_command_v"] == [0.0, 0.0]
    with np.load(out / "run.npz") as z:
        assert z["t"].size == m["ticks"] + m["ramp_ticks"] and np.all(z["u"][-1] == 0.0)
    assert [e[0] for e in events].count("loop") == 1


def test_a_cancel_before_a_frame_raises_and_leaves_no_voltage_nor_folder(sil, tmp_path):
    """cancel() true before the first frame: RunCancelled, no driver opened, no results folder;
    an on_loop that refuses the armed loop closes its driver (it never wrote a volt)."""
    opened: list = []

    def factory(s, Ts):
        d = sim_driver(s, Ts)
        opened.append(d)
        return d

    out = tmp_path / "r"
    with pytest.raises(RunCancelled):
        Run(setup(short_job(), sil), factory, out, RunHooks(cancel=lambda: True)).run()
    assert not opened and not out.exists()

    def refuse(loop):
        raise RunCancelled

    closed: list = []

    def closing(s, Ts):
        d = factory(s, Ts)
        real = d.close
        d.close = lambda: (closed.append(True), real())
        return d

    with pytest.raises(RunCancelled):
        Run(setup(short_job(), sil), closing, out, RunHooks(on_loop=refuse)).run()
    assert len(opened) == 1 and closed and not out.exists()


def test_the_three_steps_are_the_whole_run(sil, tmp_path):
    """prepare → frames → record by hand gives the numbers of run() to the bit (2dof with the
    fixed gains this scanner shipped before its auto design: no design to wait for)."""
    s = setup(short_job(2, mode="2dof"), replace(sil, controller=FIXED_50K))
    table, plan_s = plan_job(s)
    whole = Run(s).run(table, plan_s)
    r = Run(s)
    p = r.prepare(table, plan_s)
    assert p.feedback and p.table is table
    played = r.frames()
    assert len(played.rows) == 2
    steps = r.record()
    for key in ("rms_error_m", "max_error_m", "u_peak_v", "u_ff_rms_v", "u_fb_rms_v", "frames", "ticks"):
        assert steps[key] == whole[key], key


def test_the_cli_and_the_daemon_record_the_same_run(sil, tmp_path):
    """One 2-frame job through ``scanctl run`` (a subprocess) and through the daemon (its own
    process, over Zenoh on loopback): the recordings are equal array for array, the frames'
    numbers to the bit (both are one Run; only their hooks differ)."""
    from ports import on_a_free_port
    from test_daemon import DaemonProcess, wait_for

    from scanctl.service.client import Client

    job = short_job(2)
    path = tmp_path / "job.yaml"
    path.write_text(yaml.safe_dump(job.to_dict()))
    r = subprocess.run([sys.executable, "-m", "scanctl.cli", "run", str(path), "--scanner",
                        str(CONFIGS / "scanner-sil.yaml"), "--backend", "sim", "--json", "-q", "--results",
                        str(tmp_path / "cli")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    cli = json.loads(r.stdout)
    d = on_a_free_port(lambda port: DaemonProcess(tmp_path / "results", port=port))
    c = Client("tube0", d.endpoint)
    try:
        ok, body = c.submit(job.to_dict())
        assert ok, body
        rec = wait_for(c, body["job_id"], timeout=300)
    finally:
        c.close()
        d.stop()
    assert rec["state"] == "done", rec
    assert rec["metrics"]["frames"] == cli["frames"]
    with np.load(tmp_path / "cli" / "run.npz") as a, np.load(Path(rec["result"]) / "run.npz") as b:
        assert sorted(a.files) == sorted(b.files)
        for k in a.files:
            if k != "meta":
                assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k], equal_nan=True), k
        assert json.loads(str(a["meta"]))["job_hash"] == json.loads(str(b["meta"]))["job_hash"]


@pytest.mark.parametrize("name", ["spiral", "lissajous", "cycloid", "rosette"])
def test_a_pattern_job_is_admitted_like_a_raster(name):
    """``scanctl run`` and the daemon check a job's cost before planning: a pattern (no lines, no
    fast axis) is admitted, and one too big for the limit is refused naming its rate."""
    from plant_sim.schema import ConfigError
    from scanctl.config.job import load_job
    from scanctl.runtime.admission import LimitSettings, check_cost, estimate

    job = load_job(CONFIGS / "jobs" / f"{name}.yaml")
    cost = estimate(job)
    check_cost(job, cost, LimitSettings(), None)  # the machine's limits: a 0.1 s frame is small
    with pytest.raises(ConfigError) as exc:
        check_cost(job, cost, LimitSettings(memory_bytes=cost.run_bytes / 2), None)
    assert exc.value.field == "control.rate_hz"
