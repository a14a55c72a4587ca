"""A lab through one Zenoh router, as real processes on 127.0.0.1: ``scanctl router``, three SIL
daemons with different names serving through it (``--connect``, listening nowhere), clients
connected only to the router, discovery, a killed daemon and a killed router, and ``scanctl
watch`` recording two scanners' live samples.

The lab (router and daemons) is started once for the module; each test leaves it whole.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from ports import closed_port
from test_daemon import (
    JOB,
    TERMINAL,
    DaemonProcess,
    PortTaken,
    _taken,
    end,
    on_a_free_port,
    scanctl,
    scanner_file,
    until,
)

from scanctl.service.client import Client, NoReply, scanners

# names of different lengths, one the start of another: a daemon must answer its own keys only
# (names of one length hid a daemon that answered another scanner's jobs)
NAMES = ("lab-a", "lab-bb", "lab-a-c")
STATE_HZ = 40.0  # the daemons' live samples a second (daemon.state_hz)


def short_job(lines: int = 4) -> dict:
    """The paper raster cut to ``lines`` lines of 5 ms, feedforward only (no controller design:
    these tests are about the service, not the loop)."""
    job = json.loads(json.dumps(JOB))
    job["scan"]["lines"] = lines
    job["control"]["mode"] = "feedforward"
    return job


def short_realtime_job(lines: int = 150) -> dict:
    """~0.3 s of scanning at 50 kHz in real time per 150 ``lines`` of the paper raster: long enough
    to overlap. Its fast axis runs at 25 Hz instead of 250 (``lines`` / 10 lines, the same
    duration): in real time the plant follows the wall clock, and on a loaded machine a stall of a
    few ms holds the command while the paper raster's table moves 10 µm a ms; the catch-up is then
    a step that rings the tube past the sensor's ±50 µm (seen here: a job stopped over-ranged).
    At a tenth of the speed a stall moves the table a tenth as far; these tests are of the
    service, not of lateness."""
    job = short_job(max(2, lines // 10))
    job["scan"]["fast_axis_hz"] = 25.0
    return job


class RouterProcess:
    """``scanctl router`` on a loopback port; :class:`PortTaken` when the port is."""

    def __init__(self, port: int, log_dir: Path):
        self.port = port
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.log_path = log_dir / f"router-{port}-{time.monotonic_ns()}.stderr"
        self._log = open(self.log_path, "w")
        self.p = subprocess.Popen([sys.executable, "-m", "scanctl.cli", "router", "--listen", self.endpoint],
                                  stdout=subprocess.PIPE, stderr=self._log, text=True)
        line = self.p.stdout.readline()
        if not line:
            self.stop()
            err = self.log_path.read_text()
            if _taken(err):
                raise PortTaken(err)
            raise RuntimeError(f"router did not start: {err}")
        self.ready = json.loads(line)
        assert self.ready["ready"] is True and self.ready["listen"] == [self.endpoint]

    def kill(self) -> None:
        self.p.send_signal(signal.SIGKILL)
        self.p.wait(timeout=30)

    def stop(self) -> None:
        end(self.p)
        self.p.stdout.close()
        self._log.close()


class Lab:
    """One router, three daemons through it; every process is ended by :meth:`close`."""

    def __init__(self, root: Path):
        self.root = root
        self.router = on_a_free_port(lambda port: RouterProcess(port, root))
        self.routers = [self.router]
        self.lock = threading.Lock()
        self.files = {n: scanner_file(root, f"{n}.yaml", scanner={"name": n},
                                      loop={"clock": "realtime", "overrun_policy": "continue"},
                                      daemon={"state_hz": STATE_HZ, "results_dir": str(root / n)})
                      for n in NAMES}
        self.daemons: dict[str, DaemonProcess] = {}
        self.all: list[DaemonProcess] = []
        failed: list[BaseException] = []

        def start(n: str) -> None:
            try:
                self.start_daemon(n)
            except BaseException as exc:  # noqa: BLE001 - raised below, after every start has ended
                failed.append(exc)

        th = [threading.Thread(target=start, args=(n,)) for n in NAMES]  # the models are cached
        for t in th:
            t.start()
        for t in th:
            t.join()
        if failed:
            self.close()
            raise failed[0]

    def start_daemon(self, name: str) -> DaemonProcess:
        d = DaemonProcess(self.root / name, "--scanner", str(self.files[name]), "--connect",
                          self.router.endpoint, listen=False)
        assert d.ready["connect"] == [self.router.endpoint] and d.ready["listen"] == []
        with self.lock:
            self.daemons[name] = d
            self.all.append(d)
        return d

    def restart_router(self) -> None:
        self.router = RouterProcess(self.router.port, self.root)  # the same endpoint
        self.routers.append(self.router)

    def close(self) -> None:
        for d in self.all:
            d.stop()
        for r in self.routers:
            r.stop()


@pytest.fixture(scope="module")
def lab(tmp_path_factory, nominal_model, test_model):
    lab = Lab(tmp_path_factory.mktemp("lab"))
    try:
        yield lab
    finally:
        lab.close()


@pytest.fixture
def clients(lab):
    made: list[Client] = []

    def make(name: str, **kw) -> Client:
        c = Client(name, lab.router.endpoint, **kw)  # connected to the router only
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()


def wait_done(c: Client, jid: str, timeout: float = 120.0) -> dict:
    def reached():
        ok, body = c.status(jid)
        assert ok, body
        return body if body["state"] in TERMINAL else None
    return until(reached, timeout, f"job {jid} to finish", poll_s=0.05)


def listed(endpoint: str) -> list[str]:
    out = scanctl("scanners", "--connect", endpoint, "--json", timeout=60)
    assert out.returncode == 0, out.stderr
    return [s["scanner"] for s in json.loads(out.stdout)["scanners"]]


def test_three_scanners_listed_run_their_own_jobs_concurrently_and_a_killed_one_is_gone(lab, clients):
    assert listed(lab.router.endpoint) == sorted(NAMES)
    out = scanctl("scanners", "--connect", lab.router.endpoint, timeout=60)  # for people
    assert out.returncode == 0 and all(f"{n} " in out.stdout and "idle" in out.stdout for n in NAMES), out

    # two clients, each connected only to the router, submit to all three scanners at once
    one, two = {n: clients(n) for n in NAMES}, {n: clients(n) for n in NAMES}
    acks: dict[str, str] = {}

    def submit(who: dict[str, Client], name: str) -> None:
        ok, body = who[name].submit(short_realtime_job())
        assert ok, body
        acks[name] = body["job_id"]

    th = [threading.Thread(target=submit, args=(one if i % 2 else two, n)) for i, n in enumerate(NAMES)]
    for t in th:
        t.start()
    for t in th:
        t.join(60)
    assert set(acks) == set(NAMES)
    busy = until(lambda: [s for s in scanners(one[NAMES[0]].session) if s["state"] != "idle"], 30,
                 "a scanner to report its job")
    assert all(s["running"] in (acks[s["scanner"]], None) for s in busy)  # each its own job
    recs = {n: wait_done(two[n], acks[n]) for n in NAMES}
    for n, rec in recs.items():
        assert rec["state"] == "done", rec
        assert Path(rec["result"]).parent == lab.root / n  # ran on that scanner, results in its folder
        ok, other = one[NAMES[(NAMES.index(n) + 1) % 3]].status(acks[n])
        assert not ok and other["field"] == "job_id"  # no other scanner knows the job
    # concurrently: every pair of jobs was running at the same time
    spans = {n: (r["started_at"], r["finished_at"]) for n, r in recs.items()}
    for a in NAMES:
        for b in NAMES:
            if a < b:
                assert max(spans[a][0], spans[b][0]) < min(spans[a][1], spans[b][1]), spans

    # a daemon SIGKILLed leaves the list (its liveliness token goes in ~10 ms: the wait is a
    # condition, its timeout a margin for a loaded machine); its clients get a clear error
    victim = NAMES[1]
    lab.daemons[victim].kill(signal.SIGKILL)
    t_kill = time.monotonic()
    until(lambda: victim not in [s["scanner"] for s in scanners(one[NAMES[0]].session, 0.5)], 30,
          "the killed scanner to leave the list (liveliness token gone)")
    print(f"killed daemon left the list after {time.monotonic() - t_kill:.2f} s")
    assert listed(lab.router.endpoint) == [n for n in NAMES if n != victim]
    with pytest.raises(NoReply, match=f"scanner '{victim}' is not live"):
        one[victim].status(acks[victim])
    out = scanctl("status", acks[victim], "--scanner-name", victim, "--connect", lab.router.endpoint,
                  timeout=60)
    assert out.returncode == 3 and "is not live" in out.stderr and "Traceback" not in out.stderr, out
    # restarted, it reports its jobs from the store, to the clients it had
    lab.start_daemon(victim)
    until(lambda: victim in [s["scanner"] for s in scanners(one[NAMES[0]].session, 0.5)], 30,
          "the restarted scanner in the list")
    ok, rec = one[victim].status(acks[victim])
    assert ok and rec["state"] == "done" and rec["metrics"] == recs[victim]["metrics"]


def test_each_scanners_keys_are_answered_by_its_own_daemon_alone(lab, clients):
    """Every query under ``scanctl/<name>/jobs`` reaches every daemon the router knows; only the
    daemon of that name may answer it (one reply, asking all of them for every reply), and a job
    submitted to one scanner is in no other scanner's list."""
    import zenoh

    c = clients(NAMES[0])
    ok, body = c.submit(short_job(2))
    assert ok, body
    assert wait_done(c, body["job_id"])["state"] == "done"
    for n in NAMES:
        replies = list(c.session.get(f"scanctl/{n}/jobs", target=zenoh.QueryTarget.ALL,
                                     consolidation=zenoh.ConsolidationMode.NONE, timeout=10.0))
        assert len(replies) == 1 and replies[0].ok is not None, (n, len(replies))
        ids = [j["job_id"] for j in json.loads(replies[0].ok.payload.to_bytes())["jobs"]]
        assert (body["job_id"] in ids) is (n == NAMES[0]), (n, ids)


def test_router_killed_and_restarted_daemons_and_clients_come_back_by_themselves(lab, clients):
    c = clients(NAMES[0])
    ok, before = c.submit(short_job())
    assert ok and wait_done(c, before["job_id"])["state"] == "done"
    lab.router.kill()
    with pytest.raises(NoReply):
        c.status(before["job_id"])  # nobody routes
    lab.restart_router()
    # the daemons and this client (the same session) find the new router on their own
    until(lambda: [s["scanner"] for s in scanners(c.session, 0.5)] == sorted(NAMES), 30,
          "every daemon back through the restarted router")
    ok, body = c.submit(short_job())
    assert ok, body
    assert wait_done(c, body["job_id"])["state"] == "done"
    ok, old = c.status(before["job_id"])
    assert ok and old["state"] == "done"


def rows_of(rrd: Path, entity: str) -> tuple[int, np.ndarray]:
    """(rows, wall times in s) of an entity's time series in a recording."""
    from rerun.chunk import RrdReader

    n, wall = 0, []
    for ch in RrdReader(rrd).stream():
        if ch.entity_path != entity or ch.is_static:
            continue
        n += ch.num_rows
        rb = ch.to_record_batch()
        wall.append(rb.column("wall").cast(pa.int64()).to_numpy() / 1e9)
    return n, np.sort(np.concatenate(wall)) if wall else np.array([])


def test_watch_records_two_concurrent_jobs_at_the_daemons_state_rate(lab, clients, tmp_path):
    rrd = tmp_path / "lab.rrd"
    log = open(tmp_path / "watch.stderr", "w+")
    w = subprocess.Popen([sys.executable, "-m", "scanctl.cli", "watch", "--connect", lab.router.endpoint,
                          "--rrd", str(rrd), "--json"], stdout=subprocess.PIPE, stderr=log, text=True)
    try:
        until(lambda: "watching" in (tmp_path / "watch.stderr").read_text() or w.poll() is not None, 60,
              "the watch to subscribe")
        assert w.poll() is None, (tmp_path / "watch.stderr").read_text()
        two = NAMES[0], NAMES[2]
        cs = {n: clients(n) for n in two}
        jobs = {}
        for n in two:
            ok, body = cs[n].submit(short_realtime_job(500))  # ~1 s each, at the same time
            assert ok, body
            jobs[n] = body["job_id"]
        recs = {n: wait_done(cs[n], jobs[n]) for n in two}
        assert all(r["state"] == "done" for r in recs.values()), recs
        time.sleep(0.5)  # the last samples on their way
        w.send_signal(signal.SIGTERM)
        out, _ = w.communicate(timeout=60)
    finally:
        end(w)  # (only if a check above failed first)
        log.close()
    assert w.returncode == 0, (tmp_path / "watch.stderr").read_text()
    summary = json.loads(out)
    for n in two:
        n_rows, wall = rows_of(rrd, f"/{n}/x/position")
        assert n_rows == summary["scanners"][n]["samples"] > 0  # every sample it heard is in the file
        for group in ("error", "voltage"):
            assert rows_of(rrd, f"/{n}/y/{group}")[0] == n_rows
        # at the daemon's state_hz: never faster (a lower bound no load can break), and as many as
        # the job's own running time allows (a count against durations of the same run): the loop
        # ticked for ticks / ticks_per_s; the daemon streams from just before its first tick
        # (first_tick_at) until the job's results are saved (finished_at)
        m = recs[n]["metrics"]
        ticking_s = m["ticks"] / m["ticks_per_s"]
        streaming_s = recs[n]["finished_at"] - recs[n]["first_tick_at"]
        assert np.median(np.diff(wall)) > 0.9 / STATE_HZ, np.median(np.diff(wall))
        assert 0.5 * ticking_s * STATE_HZ < n_rows <= streaming_s * STATE_HZ + 2, (n_rows, ticking_s)
        assert recs[n]["first_tick_at"] - 0.1 < wall[0] and wall[-1] < recs[n]["finished_at"] + 0.1
        assert summary["scanners"][n]["events"] >= 3  # planning, running, done at least
    assert NAMES[1] not in summary["scanners"]  # idle: no samples, no events


def test_daemon_refuses_listen_and_connect_together(lab, tmp_path):
    out = scanctl("daemon", "--backend", "sim", "--scanner", str(lab.files[NAMES[0]]), "--listen",
                  f"tcp/127.0.0.1:{closed_port()}", "--connect", lab.router.endpoint,
                  "--results", str(tmp_path / "r"),
                  timeout=60)
    assert out.returncode == 2 and "listen" in out.stderr and "Traceback" not in out.stderr, out.stderr
    assert not (tmp_path / "r").exists()  # refused before anything was made


def test_bad_router_flags_and_settings_are_clear_errors(lab, tmp_path):
    from plant_sim.schema import ConfigError
    from scanctl.config.daemon import parse_daemon

    assert parse_daemon({"connect": "tcp/127.0.0.1:7447"}, tmp_path).connect == ("tcp/127.0.0.1:7447",)
    assert parse_daemon(None, tmp_path).connect == ()  # a daemon listens itself unless told
    with pytest.raises(ConfigError) as e:
        parse_daemon({"connect": [7447]}, tmp_path)
    assert e.value.field == "daemon.connect"
    out = scanctl("watch", "--connect", lab.router.endpoint, timeout=60)  # nowhere to record to
    assert out.returncode == 2 and "--rrd" in out.stderr and "Traceback" not in out.stderr, out.stderr
    out = scanctl("scanners", "--connect", "127.0.0.1:7447", timeout=60)  # no tcp/
    assert out.returncode == 2 and "endpoint" in out.stderr and "Traceback" not in out.stderr, out.stderr
