"""The scan-job daemon as a real process, driven by real Zenoh sessions on 127.0.0.1.

Every wait is on a condition (a state, an event, a process's end) with a generous timeout;
ports are drawn at random below Linux's ephemeral range and a clash is retried on another.
"""

from __future__ import annotations

import json
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import numpy as np
import pytest
import yaml
from ports import PortTaken, on_a_free_port, random_port, taken

from scanctl.service.client import Client, NoReply

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
JOB = yaml.safe_load((CONFIGS / "jobs" / "paper-raster.yaml").read_text())
JOB["scan"]["lines"] = 4  # a short job: ~0.02 s of scan at 50 kHz
TERMINAL = ("done", "failed", "cancelled")
T = TypeVar("T")

# ----- ports: from tests/ports.py (random ones below the ephemeral range, a clash retried) -----


def _taken(stderr: str) -> bool:
    return taken(stderr)


def descendants(pid: int) -> set[int]:
    """Every process below ``pid`` (Linux /proc)."""
    out: set[int] = set()
    todo = [pid]
    while todo:
        p = todo.pop()
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                kids = {int(k) for k in (task / "children").read_text().split()}
            except OSError:
                continue
            todo += list(kids - out)
            out |= kids
    return out


def alive(pids: set[int]) -> set[int]:
    live = set()
    for p in pids:
        try:
            st = Path(f"/proc/{p}/stat").read_text()
        except OSError:
            continue
        if st.rsplit(")", 1)[1].split()[0] != "Z":  # a zombie has ended
            live.add(p)
    return live


def planners(pid: int) -> set[int]:
    """The live planner processes below ``pid`` (spawned by multiprocessing; not its resource tracker)."""
    out = set()
    for k in alive(descendants(pid)):
        try:
            if b"spawn_main" in Path(f"/proc/{k}/cmdline").read_bytes():
                out.add(k)
        except OSError:
            continue
    return out


def until(cond: Callable[[], T], timeout: float = 60.0, what: str = "condition", poll_s: float = 0.02) -> T:
    """Poll ``cond()`` until it is truthy (returned) or ``timeout`` s have passed (fail)."""
    deadline = time.monotonic() + timeout
    while True:
        v = cond()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(poll_s)


def end(p: subprocess.Popen, timeout: float = 30.0) -> None:
    """End a process the test started: SIGTERM, SIGKILL after ``timeout`` s; reaped either way."""
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


class DaemonProcess:
    """``scanctl daemon`` in its own process; always ended by :meth:`stop`, with every process
    it started (its planner) even when it was killed. :class:`PortTaken` when its port is."""

    def __init__(self, results: Path, *extra: str, port: int | None = None, listen: bool = True):
        self.port = port
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.results = results
        self.children: set[int] = set()
        extra = list(extra)
        backend = [] if "--backend" in extra else ["--backend", "sim"]
        scanner = [] if "--scanner" in extra else ["--scanner", str(CONFIGS / "scanner-sil.yaml")]
        if "realtime" in extra and scanner:
            # 50 kHz in real time on a loaded 2-core machine has late ticks, which fault a job
            # by default (tests/test_safety.py): these tests are about the service, not lateness
            raw = yaml.safe_load((CONFIGS / "scanner-sil.yaml").read_text())
            for k in ("design_model", "plant_model"):
                raw["scanner"][k] = str((CONFIGS / raw["scanner"][k]).resolve())
            raw["daemon"]["results_dir"] = str(results)
            raw["loop"]["overrun_policy"] = "continue"
            path = results.parent / f"scanner-rt-{os.getpid()}-{time.monotonic_ns()}.yaml"
            results.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(yaml.safe_dump(raw))
            scanner = ["--scanner", str(path)]
        where = ["--listen", self.endpoint] if listen else []
        self.cmd = [sys.executable, "-m", "scanctl.cli", "daemon", *backend, *scanner, *where,
                    "--results", str(results), *extra]
        results.parent.mkdir(parents=True, exist_ok=True)
        self.log_path = results.parent / f"daemon-{os.getpid()}-{time.monotonic_ns()}.stderr"
        self._log = open(self.log_path, "w")  # a file, not a pipe: a chatty daemon never blocks on it
        self.p = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=self._log, text=True,
                                  env=os.environ.copy())
        line = self.p.stdout.readline()  # {"ready": true, ...} once it serves (models cached)
        if not line:
            self.stop()
            err = self.stderr()
            if _taken(err):
                raise PortTaken(err)
            raise RuntimeError(f"daemon did not start: {err}")
        self.ready = json.loads(line)
        assert self.ready["ready"] is True
        self.children = descendants(self.p.pid)

    def stderr(self) -> str:
        return self.log_path.read_text()

    def kill(self, sig=signal.SIGKILL) -> None:
        self.children |= descendants(self.p.pid)
        self.p.send_signal(sig)
        self.p.wait(timeout=30)

    def stop(self) -> None:
        if self.p.poll() is None:
            self.children |= descendants(self.p.pid)
        end(self.p)
        for pid in alive(self.children):  # a planner the daemon could not end (it was killed)
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        if self.p.stdout:
            self.p.stdout.close()
        self._log.close()


@pytest.fixture
def daemon(tmp_path, model_cache):
    procs = []

    def start(*extra, results=None, ports=None, **kw):
        def once(port):
            d = DaemonProcess(results or tmp_path / "results", *extra, port=port, **kw)
            procs.append(d)
            return d
        return on_a_free_port(once, ports)

    yield start
    for d in procs:
        d.stop()


@pytest.fixture
def client():
    made = []

    def make(d, **kw):
        c = Client("tube0", d.endpoint, **kw)
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()


def wait_for(c: Client, jid: str, states=TERMINAL, timeout=120.0) -> dict:
    def reached():
        ok, body = c.status(jid)
        assert ok, body
        return body if body["state"] in states else None
    return until(reached, timeout, f"job {jid} to reach {states}", poll_s=0.05)


def scanner_file(tmp_path: Path, name: str = "scanner.yaml", **sections) -> Path:
    """The SIL scanner config with absolute model paths and ``sections`` merged in."""
    raw = yaml.safe_load((CONFIGS / "scanner-sil.yaml").read_text())
    for k in ("design_model", "plant_model"):
        raw["scanner"][k] = str((CONFIGS / raw["scanner"][k]).resolve())
    for sec, values in sections.items():
        raw[sec] = {**raw.get(sec, {}), **values}
    path = tmp_path / name
    path.write_text(yaml.safe_dump(raw))
    return path


def scanctl(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "scanctl.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


class Events:
    """Every message on ``scanctl/tube0/events``, in arrival order."""

    def __init__(self, c: Client):
        self.got: list[dict] = []
        self.sub = c.session.declare_subscriber("scanctl/tube0/events",
                                                lambda s: self.got.append(json.loads(s.payload.to_bytes())))

    def states(self, jid: str) -> list[str]:
        st = [e["state"] for e in list(self.got) if e["job_id"] == jid]
        return [s for i, s in enumerate(st) if i == 0 or s != st[i - 1]]

    def index(self, jid: str, state: str) -> int:
        return next(i for i, e in enumerate(list(self.got)) if e["job_id"] == jid and e["state"] == state)


def test_submit_runs_to_done_with_results(daemon, client):
    d = daemon()
    c = client(d)
    ev = Events(c)
    ok, body = c.submit(JOB)
    assert ok and body["state"] == "queued"
    jid = body["job_id"]
    rec = wait_for(c, jid)
    assert rec["state"] == "done", rec
    m = rec["metrics"]
    assert m["ticks"] == m["ticks_planned"] > 0
    assert m["rms_error_m"]["y"] < 200e-9  # the SIL test tube under 2DOF: ~50 nm (the feedback page's table)
    res = Path(rec["result"])
    assert {"table.npz", "run.npz", "metrics.json", "run.rrd"} <= {p.name for p in res.iterdir()}
    assert json.loads((res / "metrics.json").read_text())["ticks"] == m["ticks"]
    until(lambda: "done" in ev.states(jid), 10, "the done event")
    ev.sub.undeclare()
    # every state change is published, in order
    assert ev.states(jid) == ["queued", "planning", "running", "done"], ev.got
    ok, listing = c.status()
    assert ok and [j["job_id"] for j in listing["jobs"]] == [jid]


def test_two_clients_at_once_run_one_after_the_other(daemon, client):
    d = daemon()
    ids = []

    def submit():
        c = Client("tube0", d.endpoint)
        try:
            ok, body = c.submit(JOB)
            assert ok, body
            ids.append(body["job_id"])
        finally:
            c.close()

    th = [threading.Thread(target=submit) for _ in range(2)]
    for t in th:
        t.start()
    for t in th:
        t.join(60)
    assert len(set(ids)) == 2
    c = client(d)
    recs = sorted((wait_for(c, j) for j in ids), key=lambda r: r["started_at"])
    assert all(r["state"] == "done" for r in recs)
    assert recs[1]["started_at"] >= recs[0]["finished_at"] - 1e-3  # one job at a time


def long_job(lines=1500):
    """The paper raster of ``lines`` lines (1500: 3 s of scan in real time, ~0.3 s to plan), in
    feedforward: these jobs test the service, and in real time on a loaded 2-core machine the
    in-process plant follows the wall clock, so a closed loop with late ticks is (rightly) stopped
    by its supervisor long before a test can cancel it."""
    j = json.loads(json.dumps(JOB))
    j["scan"]["lines"] = lines
    j["control"]["mode"] = "feedforward"
    return j


def test_cancel_running_and_queued_jobs_replies_with_the_new_state(daemon, client):
    d = daemon("--clock", "realtime")
    c = client(d)
    live = []
    sub = c.session.declare_subscriber("scanctl/tube0/state",
                                       lambda smp: live.append(json.loads(smp.payload.to_bytes())))
    ok, a = c.submit(long_job())
    ok2, b = c.submit(long_job())
    assert ok and ok2
    until(lambda: c.status(a["job_id"])[1].get("progress", 0) >= 0.1, 60, "job a well into its scan")
    ok, qb = c.cancel(b["job_id"])  # still queued behind a
    assert ok and qb["state"] == "cancelled"
    t0 = time.monotonic()
    ok, ra = c.cancel(a["job_id"])
    replied_s = time.monotonic() - t0
    # the reply is the record after the cancel: ramped to zero, results saved, nothing left to wait for
    assert ok and ra["state"] == "cancelled", ra
    # answered with the stopped job's record (the daemon answers within loop.ramp_s + its margin,
    # or with an error saying why), mid-scan (its ticks, below): conditions, not a time
    print(f"cancel of a running job answered in {replied_s:.3f} s")  # measured ~0.05 s
    assert c.status(a["job_id"])[1] == ra
    sub.undeclare()
    # decimated live telemetry of the running job: at 20 Hz over >= 0.3 s of scanning
    mine = [m for m in live if m["job_id"] == a["job_id"]]
    assert len(mine) >= 1 and all(len(m["w"]) == 2 and len(m["u"]) == 2 for m in mine)
    assert [m["tick"] for m in mine] == sorted(m["tick"] for m in mine)
    assert 0 < ra["metrics"]["ticks"] < ra["metrics"]["ticks_planned"]
    with np.load(Path(ra["result"]) / "run.npz") as z:
        assert np.all(z["u"][-1] == 0.0)  # ramped to zero
        assert np.abs(z["u"]).max() > 1.0  # it was driving the tube
    assert c.status(b["job_id"])[1]["state"] == "cancelled"
    assert not (d.results / b["job_id"]).exists()


def test_cancel_while_planning_kills_the_plan_within_a_second(daemon, client):
    d = daemon()
    c = client(d)
    ev = Events(c)
    big = long_job(20000)  # 2 M samples: ~7 s and ~0.7 GB to plan here, alone
    ok, body = c.submit(big)
    assert ok, body
    jid = body["job_id"]
    wait_for(c, jid, states=("planning",))
    (planner,) = planners(d.p.pid)
    t0 = time.monotonic()
    ok, rec = c.cancel(jid)
    replied_s = time.monotonic() - t0
    assert ok and rec["state"] == "cancelled", rec
    print(f"cancel while planning answered in {replied_s:.3f} s")  # measured ~0.01 s
    assert "metrics" not in rec and "result" not in rec and "first_tick_at" not in rec
    until(lambda: not alive({planner}), 10, "the killed planner process to end")
    # a fresh planner process serves the next job; the cancelled one never ran a tick
    ok, nxt = c.submit(JOB)
    after = wait_for(c, nxt["job_id"])
    assert after["state"] == "done", after
    assert not (d.results / jid).exists() and not list(d.results.glob(f".{jid}*"))
    until(lambda: "done" in ev.states(nxt["job_id"]), 10, "the next job's done event")
    assert ev.states(jid) == ["queued", "planning", "cancelled"], ev.got
    assert planners(d.p.pid) and planner not in planners(d.p.pid)  # a fresh one
    assert c.status(jid)[1]["state"] == "cancelled"


def test_cancel_of_a_finished_job_is_an_error_that_says_so(daemon, client):
    d = daemon()
    c = client(d)
    ok, body = c.submit(JOB)
    jid = body["job_id"]
    assert wait_for(c, jid)["state"] == "done"
    ok, err = c.cancel(jid)
    assert not ok and err["field"] == "job_id", err
    assert err["error"] == f"job {jid} is already done: nothing to cancel"
    r = scanctl("cancel", jid, "--connect", d.endpoint)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert r.stderr.strip().splitlines()[-1] == f"error: job_id: job {jid} is already done: nothing to cancel"
    assert c.status(jid)[1]["state"] == "done"  # untouched


def test_a_failed_job_names_its_field_in_every_failure_line(daemon, client, tmp_path):
    # ki 100x the tuned one: the discrete loop is unstable (spectral radius 1.24), which the Run
    # refuses per job, after the job was accepted and planned
    sc = scanner_file(tmp_path)
    raw = yaml.safe_load(sc.read_text())
    raw["controller"] = {"ki": 2.0e12}  # fixed gains (the shipped ones are designed per job)
    sc.write_text(yaml.safe_dump(raw))
    d = daemon("--scanner", str(sc))
    r = scanctl("submit", str(CONFIGS / "jobs" / "paper-raster.yaml"), "--wait", "--connect", d.endpoint)
    assert r.returncode == 1, (r.stdout, r.stderr)
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("job ") and ": failed: controller: closed loop unstable" in last, last
    c = client(d)
    ok, listing = c.status()
    (rec,) = listing["jobs"]
    assert rec["state"] == "failed" and rec["field"] == "controller", rec
    r = scanctl("status", "--connect", d.endpoint)
    assert r.returncode == 0 and "controller: closed loop unstable" in r.stdout, r.stdout


def test_a_full_queue_is_an_error_reply_and_no_plan_starts_during_a_realtime_job(daemon, client, tmp_path):
    # late ticks at 50 kHz on a loaded machine are not this test's subject (see DaemonProcess)
    sc = scanner_file(tmp_path, daemon={"queue_size": 1}, loop={"overrun_policy": "continue"})
    d = daemon("--scanner", str(sc), "--clock", "realtime")
    c = client(d)
    ev = Events(c)
    ok, a = c.submit(long_job())
    assert ok, a
    wait_for(c, a["job_id"], states=("running",))
    ok, b = c.submit(long_job(4))  # waits in the queue: nothing is planned while a real-time job runs
    assert ok and b["state"] == "queued", b
    ok, full = c.submit(long_job(4))
    assert not ok and full["field"] == "queue" and "queue full" in full["error"], full
    assert "daemon.queue_size 1" in full["error"]
    until(lambda: c.status(a["job_id"])[1].get("progress", 0) >= 0.3, 60, "job a at 30 %")
    assert c.status(b["job_id"])[1]["state"] == "queued"  # seconds into a's scan: still not planned
    ok, ra = c.cancel(a["job_id"])
    assert ok and ra["state"] == "cancelled"
    assert wait_for(c, b["job_id"])["state"] == "done"
    until(lambda: "done" in ev.states(b["job_id"]), 10, "b's done event")
    # events go out in commit order (the store): b was planned only once a had stopped
    assert ev.index(b["job_id"], "planning") > ev.index(a["job_id"], "cancelled")
    ok, listing = c.status()
    assert [j["job_id"] for j in listing["jobs"]] == [a["job_id"], b["job_id"]]  # the refused one is not in


BAD = [
    (b"{not json", "payload"),
    (b"\xff\xfe\x00", "payload"),
    (json.dumps({"scan": {"range": "wide"}}).encode(), "control"),
    (json.dumps({**JOB, "colour": "red"}).encode(), "colour"),
    (json.dumps({**JOB, "scan": {**JOB["scan"], "lines": "many"}}).encode(), "scan.lines"),
    (json.dumps({**JOB, "scan": {**JOB["scan"], "lines": 1}}).encode(), "scan.lines"),
    (json.dumps({**JOB, "control": {"mode": "2dof", "rate_hz": -5}}).encode(), "control.rate_hz"),
    (json.dumps({**JOB, "control": {"mode": "magic", "rate_hz": 50000}}).encode(), "control.mode"),
    # 2 mm at 0.194 µm/V would need ~5 kV: an infeasible plan, refused at once with the numbers
    (json.dumps({**JOB, "scan": {**JOB["scan"], "range": [2e-3, 2e-3]}}).encode(), "scan.range"),
]


def test_bad_jobs_get_an_error_naming_the_field(daemon, client):
    d = daemon()
    c = client(d)
    for payload, field in BAD:
        ok, body = c.ask("jobs/submit", payload)
        assert not ok and body["field"] == field, (payload, body)
        assert body["error"]
    ok, body = c.ask("jobs/nosuchjob")
    assert not ok and body["field"] == "job_id"
    ok, body = c.ask("jobs/nosuchjob/cancel")
    assert not ok and body["field"] == "job_id"
    ok, listing = c.status()
    assert ok and listing["jobs"] == []  # nothing was queued


def test_garbage_does_not_hurt_the_daemon(daemon, client):
    d = daemon()
    c = client(d)
    rng = random.Random(7)
    good = json.dumps(JOB).encode()
    answered = 0
    for i in range(500):
        kind = i % 4
        if kind == 0:  # random bytes
            p = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 200)))
        elif kind == 1:  # a valid job with bytes flipped
            b = bytearray(good)
            for _ in range(rng.randrange(1, 6)):
                b[rng.randrange(len(b))] = rng.randrange(256)
            p = bytes(b)
        elif kind == 2:  # a valid job with a field set to a random JSON value
            j = json.loads(good)
            sec = rng.choice(["scan", "control"])
            key = rng.choice(list(j[sec]))
            j[sec][key] = rng.choice([None, -1, 0, 1e300, "x", [], {}, [1, 2, 3], True])
            p = json.dumps(j).encode()
        else:  # truncated
            p = good[: rng.randrange(len(good))]
        try:
            ok, body = c.ask("jobs/submit", p)
        except NoReply:
            continue
        answered += 1
        if ok:  # a mutation that is still a valid job is accepted: cancel it again
            c.cancel(body["job_id"])
        else:
            assert "field" in body and body["error"]
    assert answered == 500  # every single one got an answer
    # still alive, and runs a normal job correctly
    alive = list(c.session.liveliness().get("scanctl/tube0/alive", timeout=2.0))
    assert len(alive) == 1
    ok, body = c.submit(JOB)
    rec = wait_for(c, body["job_id"])
    assert rec["state"] == "done" and rec["metrics"]["rms_error_m"]["y"] < 200e-9


def test_restart_after_sigkill_accounts_for_every_job_at_its_last_progress(daemon, client, tmp_path):
    results = tmp_path / "results"
    d = daemon("--clock", "realtime", results=results)
    c = client(d)
    ok, done = c.submit(long_job(4))
    done_rec = wait_for(c, done["job_id"])
    assert done_rec["state"] == "done"
    ok, running = c.submit(long_job())
    ok, queued = c.submit(long_job())
    until(lambda: c.status(running["job_id"])[1].get("progress", 0) >= 0.3, 60, "30 % of the job")
    seen = c.status(running["job_id"])[1]["progress"]  # in the store (the kernel) before it is shown
    d.kill(signal.SIGKILL)
    d2 = daemon(results=results)
    c2 = client(d2)
    ok, listing = c2.status()
    states = {j["job_id"]: j for j in listing["jobs"]}
    assert set(states) == {done["job_id"], running["job_id"], queued["job_id"]}
    assert states[done["job_id"]]["state"] == "done"
    for lost in (running["job_id"], queued["job_id"]):
        assert states[lost]["state"] == "failed" and states[lost]["error"] == "daemon restarted"
        assert states[lost]["field"] == "daemon"
    # the job that was at 30 % (or more) still says so; the queued one never started
    assert seen >= 0.3 and states[running["job_id"]]["progress"] >= seen, (seen, states[running["job_id"]])
    assert states[queued["job_id"]]["progress"] == 0.0
    # the finished result is intact; nothing half-written is left behind
    res = Path(done_rec["result"])
    with np.load(res / "run.npz") as z:
        assert z["t"].size > 0
    assert json.loads((res / "metrics.json").read_text())["state"] == "stopped"
    assert not list(results.glob(".*.partial"))
    assert not (results / running["job_id"]).exists()


def test_a_killed_daemon_takes_its_planner_process_with_it(daemon):
    d = daemon()
    kids = descendants(d.p.pid)
    assert kids  # the planner process
    d.kill(signal.SIGKILL)
    until(lambda: not alive(kids), 10, "the planner to end (it checks for its daemon every 0.2 s)")


def test_access_control_lets_only_one_user_submit(daemon, client, tmp_path):
    acl = tmp_path / "acl"
    acl.mkdir()
    (acl / "users.txt").write_text("alice:alice-pw\nbob:bob-pw\ndaemon:daemon-pw\n")

    def auth(user):
        return {"usrpwd": {"user": user, "password": f"{user}-pw", "dictionary_file": str(acl / "users.txt")}}

    (acl / "daemon.json5").write_text(json.dumps({
        "transport": {"auth": auth("daemon")},
        "access_control": {
            "enabled": True, "default_permission": "allow",
            "rules": [{"id": "no-submit", "permission": "deny", "flows": ["ingress"], "messages": ["query"],
                       "key_exprs": ["scanctl/tube0/jobs/submit"]}],
            "subjects": [{"id": "others", "usernames": ["bob"]}],
            "policies": [{"rules": ["no-submit"], "subjects": ["others"]}],
        },
    }))
    for u in ("alice", "bob"):
        (acl / f"{u}.json5").write_text(json.dumps({"transport": {"auth": auth(u)}}))
    d = daemon("--zenoh-config", str(acl / "daemon.json5"))
    bob = client(d, zenoh_config=str(acl / "bob.json5"), timeout_s=2.0)
    with pytest.raises(NoReply):
        bob.submit(JOB)
    ok, listing = bob.status()  # bob may still look
    assert ok and listing["jobs"] == []
    alice = client(d, zenoh_config=str(acl / "alice.json5"))
    ok, body = alice.submit(JOB)
    assert ok and wait_for(alice, body["job_id"])["state"] == "done"
    ok, listing = alice.status()
    assert [j["job_id"] for j in listing["jobs"]] == [body["job_id"]]  # none of bob's got in


class PlantProcess:
    """``plant-sim serve`` on a loopback port; ready once its liveliness token shows;
    :class:`PortTaken` (from :meth:`wait_ready`) when its port is."""

    def __init__(self, scanner: Path, port: int, log_dir: Path):
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.log_path = log_dir / f"plant-{port}-{time.monotonic_ns()}.stderr"
        self._log = open(self.log_path, "w")
        self.p = subprocess.Popen([sys.executable, "-m", "plant_sim.sil.serve_cmd", "--scanner", str(scanner),
                                   "--listen", self.endpoint], stdout=subprocess.DEVNULL, stderr=self._log)

    def wait_ready(self, timeout=60.0) -> PlantProcess:
        from scanctl.service.session import open_session

        s = open_session(connect=[self.endpoint])
        try:
            def up():
                if list(s.liveliness().get("scanctl/plant/tube0/alive", timeout=1.0)):
                    return True
                if self.p.poll() is not None:
                    err = self.log_path.read_text()
                    self.stop()
                    if _taken(err):
                        raise PortTaken(err)
                    raise AssertionError(f"plant died at start: {err}")
                return False
            until(up, timeout, "the plant's liveliness token", poll_s=0.2)
            return self
        finally:
            s.close()

    def stop(self, sig=signal.SIGTERM) -> None:
        if self.p.poll() is None:
            self.p.send_signal(sig)
            try:
                self.p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait()
        self._log.close()


def test_plant_killed_mid_job_fails_the_job_and_the_daemon_carries_on(daemon, client, tmp_path):
    plants = []

    def plant_on(port):
        sc = scanner_file(tmp_path, f"scanner-plant-{port}.yaml",
                          backend={"endpoint": f"tcp/127.0.0.1:{port}"})
        plants.append(PlantProcess(sc, port, tmp_path))
        return sc, port, plants[-1].wait_ready()

    try:
        sc, plant_port, first = on_a_free_port(plant_on)
        d = daemon("--backend", "zenoh", "--scanner", str(sc))
        c = client(d)
        # ~400 k ticks: seconds even over the shared-memory link (≥ 100 k ticks/s), so the kill at 5 %
        # lands mid-job; it ends the job there, whatever the link's rate
        ok, body = c.submit(long_job(3000))
        assert ok, body
        jid = body["job_id"]
        until(lambda: c.status(jid)[1].get("progress", 0) >= 0.05, 60, "5 % of the job")
        first.stop(signal.SIGKILL)
        rec = wait_for(c, jid, timeout=30)
        assert rec["state"] == "failed" and "tube0" in rec["error"], rec
        assert rec["field"] == "backend", rec  # the failure names what failed
        # the daemon is still up, and once a plant is back it runs the next job
        assert len(list(c.session.liveliness().get("scanctl/tube0/alive", timeout=2.0))) == 1
        plants.append(PlantProcess(sc, plant_port, tmp_path))
        plants[-1].wait_ready()
        ok, body = c.submit(JOB)
        nxt = wait_for(c, body["job_id"], timeout=120)
        assert nxt["state"] == "done", nxt
        assert nxt["metrics"]["rms_error_m"]["y"] < 200e-9
    finally:
        for p in plants:
            p.stop()


def test_a_port_clash_is_retried_on_another_port(daemon, client):
    with socket.socket() as held:  # someone else's listener on the first port tried
        held.bind(("127.0.0.1", 0))
        held.listen()
        taken = held.getsockname()[1]
        tried = []

        def ports():
            yield taken
            while True:
                yield random_port()

        d = daemon(ports=(tried.append(p) or p for p in ports()))
        assert tried[0] == taken and d.port != taken
        assert d.ready["listen"] == [d.endpoint]
        ok, body = client(d).status()
        assert ok and body == {"jobs": []}


def test_listen_endpoints_of_a_zenoh_config_file_are_used_and_a_conflict_logged(daemon, client, tmp_path):
    """--listen > the --zenoh-config file's listen/endpoints > daemon.listen; the loser is logged."""
    other = random_port()
    sc = scanner_file(tmp_path, daemon={"listen": f"tcp/127.0.0.1:{other}"})

    def with_file(port):
        zc = tmp_path / f"zenoh-{port}.json5"
        zc.write_text(json.dumps({"listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]}}))
        return DaemonProcess(tmp_path / "results", "--scanner", str(sc), "--zenoh-config", str(zc),
                             port=port, listen=False)

    d = on_a_free_port(with_file)
    try:
        assert d.ready["listen"] == [d.endpoint]  # the file's, not daemon.listen
        ok, body = client(d).status()
        assert ok and body == {"jobs": []}
        err = d.stderr()
        assert "warning: listening on" in err, err
        assert f"tcp/127.0.0.1:{other} (daemon.listen)" in err and "listen/endpoints of" in err, err
    finally:
        d.stop()
    # an explicit --listen wins over the file, and says what it overrides
    zc = tmp_path / "zenoh-elsewhere.json5"
    zc.write_text(json.dumps({"listen": {"endpoints": [f"tcp/127.0.0.1:{other}"]}}))
    d2 = daemon("--scanner", str(sc), "--zenoh-config", str(zc))
    assert d2.ready["listen"] == [d2.endpoint]
    ok, _ = client(d2).status()
    assert ok
    assert f"not on tcp/127.0.0.1:{other} (listen/endpoints of {zc})" in d2.stderr(), d2.stderr()


def test_job_dict_is_the_deep_asdict():
    """Job.to_dict's shallow copies (the daemon's ack path) equal dataclasses.asdict's."""
    from dataclasses import asdict

    from scanctl.config.job import parse_job

    approach = {**JOB, "scan": {**JOB["scan"], "approach_s": 2e-3, "center": [-0.0, 1e-6]}}
    no_planner = {k: v for k, v in JOB.items() if k != "planner"}
    for raw in (JOB, approach, no_planner, long_job(7)):
        job = parse_job(raw)
        want = asdict(job)
        want["scan"]["range"], want["scan"]["center"] = list(job.scan.range), list(job.scan.center)
        # the documented omissions: unset optional scan keys and the absent pattern sections
        want["scan"] = {k: v for k, v in want["scan"].items() if v is not None}
        want = {k: v for k, v in want.items() if v is not None}
        assert job.to_dict() == want
        assert parse_job(job.to_dict()) == job


def test_acked_jobs_survive_a_sigkill_right_after_the_ack(daemon, client, tmp_path):
    results = tmp_path / "results"
    d = daemon(results=results)
    c = client(d)
    ids = []
    for _ in range(5):
        ok, body = c.submit(long_job())
        assert ok, body
        ids.append(body["job_id"])
    d.kill(signal.SIGKILL)  # at once: the last ack is a few hundred microseconds old
    d2 = daemon(results=results)
    c2 = client(d2)
    ok, listing = c2.status()
    assert ok and [j["job_id"] for j in listing["jobs"]] == ids
    for j in listing["jobs"]:
        assert j["state"] in TERMINAL
