"""The scan-job daemon as a real process, driven by real Zenoh sessions on 127.0.0.1."""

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
from pathlib import Path

import numpy as np
import pytest
import yaml

from scanctl.service.client import Client, NoReply

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
JOB = yaml.safe_load((CONFIGS / "jobs" / "paper-raster.yaml").read_text())
JOB["scan"]["lines"] = 4  # a short job: ~0.02 s of scan at 50 kHz
TERMINAL = ("done", "failed", "cancelled")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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


class DaemonProcess:
    """``scanctl daemon`` in its own process; always ended by :meth:`stop`, with every process
    it started (its planner) even when it was killed."""

    def __init__(self, results: Path, *extra: str, port: int | None = None):
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.results = results
        extra = list(extra)
        backend = [] if "--backend" in extra else ["--backend", "sim"]
        scanner = [] if "--scanner" in extra else ["--scanner", str(CONFIGS / "scanner-sil.yaml")]
        self.cmd = [sys.executable, "-m", "scanctl.cli", "daemon", *backend, *scanner,
                    "--listen", self.endpoint, "--results", str(results), *extra]
        self.p = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                  env=os.environ.copy())
        line = self.p.stdout.readline()  # {"ready": true, ...} once it serves (models cached)
        if not line:
            err = self.p.stderr.read()
            self.stop()
            raise RuntimeError(f"daemon did not start: {err}")
        assert json.loads(line)["ready"] is True

    def kill(self, sig=signal.SIGKILL) -> None:
        self.children = descendants(self.p.pid)
        self.p.send_signal(sig)
        self.p.wait(timeout=30)

    def stop(self) -> None:
        for pid in alive(getattr(self, "children", set())):  # a test failed before they ended
            os.kill(pid, signal.SIGKILL)
        if self.p.poll() is None:
            self.p.terminate()
            try:
                self.p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait()
        for f in (self.p.stdout, self.p.stderr):
            if f:
                f.close()


@pytest.fixture
def daemon(tmp_path, model_cache):
    procs = []

    def start(*extra, results=None, port=None):
        d = DaemonProcess(results or tmp_path / "results", *extra, port=port)
        procs.append(d)
        return d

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
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ok, body = c.status(jid)
        assert ok, body
        if body["state"] in states:
            return body
        time.sleep(0.05)
    raise AssertionError(f"job {jid} never reached {states}: {body}")


def test_submit_runs_to_done_with_results(daemon, client):
    d = daemon()
    c = client(d)
    events = []
    sub = c.session.declare_subscriber("scanctl/tube0/events",
                                       lambda s: events.append(json.loads(s.payload.to_bytes())))
    ok, body = c.submit(JOB)
    assert ok and body["state"] == "queued"
    jid = body["job_id"]
    rec = wait_for(c, jid)
    assert rec["state"] == "done", rec
    m = rec["metrics"]
    assert m["ticks"] == m["ticks_planned"] > 0
    assert m["rms_error_m"]["y"] < 200e-9  # the SIL test tube under 2DOF: ~50 nm (README table)
    res = Path(rec["result"])
    assert {"table.npz", "run.npz", "metrics.json", "run.rrd"} <= {p.name for p in res.iterdir()}
    assert json.loads((res / "metrics.json").read_text())["ticks"] == m["ticks"]
    time.sleep(0.2)
    sub.undeclare()
    states = [e["state"] for e in events if e["job_id"] == jid]
    # every state change is published, in order
    order = [s for i, s in enumerate(states) if i == 0 or s != states[i - 1]]
    assert order == ["queued", "planning", "running", "done"], states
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


def long_job(lines=400):
    j = json.loads(json.dumps(JOB))
    j["scan"]["lines"] = lines  # 0.8 s of scan in real time
    return j


def test_cancel_running_and_queued_jobs(daemon, client):
    d = daemon("--clock", "realtime")
    c = client(d)
    live = []
    sub = c.session.declare_subscriber("scanctl/tube0/state",
                                       lambda smp: live.append(json.loads(smp.payload.to_bytes())))
    ok, a = c.submit(long_job())
    ok2, b = c.submit(long_job())
    assert ok and ok2
    deadline = time.monotonic() + 60
    while c.status(a["job_id"])[1].get("progress", 0) < 0.1:  # well into the scan
        assert time.monotonic() < deadline
        time.sleep(0.02)
    ok, qb = c.cancel(b["job_id"])  # still queued behind a
    assert ok and qb["state"] == "cancelled"
    ok, _ = c.cancel(a["job_id"])
    ra = wait_for(c, a["job_id"])
    assert ra["state"] == "cancelled"
    sub.undeclare()
    # decimated live telemetry of the running job: at 20 Hz over >= 0.08 s of scanning
    mine = [m for m in live if m["job_id"] == a["job_id"]]
    assert len(mine) >= 1 and all(len(m["w"]) == 2 and len(m["u"]) == 2 for m in mine)
    assert [m["tick"] for m in mine] == sorted(m["tick"] for m in mine)
    assert 0 < ra["metrics"]["ticks"] < ra["metrics"]["ticks_planned"]
    with np.load(Path(ra["result"]) / "run.npz") as z:
        assert np.all(z["u"][-1] == 0.0)  # ramped to zero
        assert np.abs(z["u"]).max() > 1.0  # it was driving the tube
    assert c.status(b["job_id"])[1]["state"] == "cancelled"
    assert not (d.results / b["job_id"]).exists()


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


def test_restart_after_sigkill_accounts_for_every_job(daemon, client, tmp_path):
    results = tmp_path / "results"
    d = daemon("--clock", "realtime", results=results)
    c = client(d)
    ok, done = c.submit(JOB)
    done_rec = wait_for(c, done["job_id"])
    assert done_rec["state"] == "done"
    ok, running = c.submit(long_job())
    ok, queued = c.submit(long_job())
    wait_for(c, running["job_id"], states=("running",))
    d.kill(signal.SIGKILL)
    d2 = daemon(results=results)
    c2 = client(d2)
    ok, listing = c2.status()
    states = {j["job_id"]: j for j in listing["jobs"]}
    assert set(states) == {done["job_id"], running["job_id"], queued["job_id"]}
    assert states[done["job_id"]]["state"] == "done"
    for lost in (running["job_id"], queued["job_id"]):
        assert states[lost]["state"] == "failed" and states[lost]["error"] == "daemon restarted"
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
    assert kids  # the planner process (and multiprocessing's resource tracker)
    d.kill(signal.SIGKILL)
    deadline = time.monotonic() + 5.0  # the planner checks for its daemon every 0.2 s
    while alive(kids) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not alive(kids)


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
    """``plant-sim serve`` on a loopback port; ready once its stderr says so (or its token shows)."""

    def __init__(self, scanner: Path, port: int):
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.p = subprocess.Popen([sys.executable, "-m", "plant_sim.sil.serve_cmd", "--scanner", str(scanner),
                                   "--listen", self.endpoint], stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL)

    def wait_ready(self, timeout=60.0) -> None:
        from scanctl.service.session import open_session

        s = open_session(connect=[self.endpoint])
        try:
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                if list(s.liveliness().get("scanctl/plant/tube0/alive", timeout=1.0)):
                    return
                assert self.p.poll() is None, "plant died at start"
                time.sleep(0.2)
            raise AssertionError("plant never showed its liveliness token")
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


def test_plant_killed_mid_job_fails_the_job_and_the_daemon_carries_on(daemon, client, tmp_path):
    plant_port = free_port()
    raw = yaml.safe_load((CONFIGS / "scanner-sil.yaml").read_text())
    for k in ("design_model", "plant_model"):
        raw["scanner"][k] = str((CONFIGS / raw["scanner"][k]).resolve())
    raw["backend"]["endpoint"] = f"tcp/127.0.0.1:{plant_port}"
    sc = tmp_path / "scanner-standing-plant.yaml"
    sc.write_text(yaml.safe_dump(raw))
    plants = [PlantProcess(sc, plant_port)]
    try:
        d = DaemonProcess(tmp_path / "results", "--backend", "zenoh", "--scanner", str(sc))
        try:
            c = client(d)
            plants[0].wait_ready()
            ok, body = c.submit(long_job(60))  # ~8 k ticks: seconds at the SIL's lockstep rate
            assert ok, body
            jid = body["job_id"]
            deadline = time.monotonic() + 60
            while c.status(jid)[1].get("progress", 0) < 0.05:
                assert time.monotonic() < deadline
                time.sleep(0.02)
            plants[0].stop(signal.SIGKILL)
            rec = wait_for(c, jid, timeout=30)
            assert rec["state"] == "failed" and "tube0" in rec["error"], rec
            # the daemon is still up, and once a plant is back it runs the next job
            assert len(list(c.session.liveliness().get("scanctl/tube0/alive", timeout=2.0))) == 1
            plants.append(PlantProcess(sc, plant_port))
            plants[1].wait_ready()
            ok, body = c.submit(JOB)
            nxt = wait_for(c, body["job_id"], timeout=120)
            assert nxt["state"] == "done", nxt
            assert nxt["metrics"]["rms_error_m"]["y"] < 200e-9
        finally:
            d.stop()
    finally:
        for p in plants:
            p.stop()


# ----- the journal: in the kernel before the ack, fsynced by its commit thread ---------------


class SlowDisk:
    """``os.fsync`` stand-in: records which thread synced how many bytes; can be held shut."""

    def __init__(self, delay_s=0.0):
        self.calls: list[tuple[str, int]] = []
        self.gate = threading.Event()
        self.gate.set()
        self.delay_s = delay_s
        self.real = os.fsync

    def __call__(self, fd):
        self.gate.wait(10)
        time.sleep(self.delay_s)
        size = os.fstat(fd).st_size
        self.real(fd)
        self.calls.append((threading.current_thread().name, size))


def test_journal_line_is_in_the_kernel_at_once_and_fsynced_by_the_commit_thread(tmp_path, monkeypatch):
    from scanctl.service.journal import Journal

    disk = SlowDisk()
    monkeypatch.setattr(os, "fsync", disk)
    path = tmp_path / "journal.jsonl"
    j = Journal(path)
    try:
        disk.gate.clear()  # the disk hangs: appends must not wait for it
        done = []
        t0 = time.monotonic()
        for i in range(10):
            j.append({"job_id": f"j{i}", "state": "queued"}, sync=False, then=lambda i=i: done.append(i))
        assert time.monotonic() - t0 < 1.0
        assert list(Journal.replay(path)) == [f"j{i}" for i in range(10)]  # readable: in the kernel
        assert done == []  # nothing is announced before its line is durable
        disk.gate.set()
        deadline = time.monotonic() + 10
        while not (disk.calls and disk.calls[-1][1] == path.stat().st_size):  # nobody asks for a sync
            assert time.monotonic() < deadline, disk.calls
            time.sleep(0.005)
        assert {name for name, _ in disk.calls} == {"journal-sync"}
        assert len(disk.calls) <= 2  # one fsync covers every line appended while the disk hung
        j.wait()
        assert done == list(range(10))  # in line order
        n = j.append({"job_id": "x", "state": "done"})  # sync=True: durable when it returns
        assert j.synced >= n and disk.calls[-1][1] == path.stat().st_size
    finally:
        disk.gate.set()
        j.close()


def test_journal_close_syncs_every_line(tmp_path, monkeypatch):
    from scanctl.service.journal import Journal

    disk = SlowDisk(delay_s=0.02)
    monkeypatch.setattr(os, "fsync", disk)
    path = tmp_path / "journal.jsonl"
    j = Journal(path)
    for i in range(20):
        j.append({"job_id": f"j{i}", "state": "queued"}, sync=False)
        time.sleep(0.003)
    j.close()  # the daemon's shutdown
    assert disk.calls and disk.calls[-1][1] == path.stat().st_size
    with pytest.raises(ValueError):
        j.append({"job_id": "late", "state": "queued"})


def test_journal_after_a_torn_line_keeps_the_next_entry(tmp_path):
    from scanctl.service.journal import Journal

    path = tmp_path / "journal.jsonl"
    path.write_text('{"job_id": "a", "state": "done"}\n{"job_id": "b", "sta')  # killed mid-write
    j = Journal(path)
    j.append({"job_id": "c", "state": "failed"})
    j.close()
    assert Journal.replay(path) == {"a": {"job_id": "a", "state": "done"},
                                    "c": {"job_id": "c", "state": "failed"}}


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
        if want["scan"]["approach_s"] is None:
            del want["scan"]["approach_s"]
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
