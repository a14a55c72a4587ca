"""A secured lab as real processes on 127.0.0.1: ``scanctl lab init``'s certificates and configs,
``scanctl router`` on ``tls/`` with client certificates and default-deny access control, two SIL
plants on ``tls/`` that let only their daemon in, two daemons serving through the router, and
clients with the operator's, the observer's, no, a foreign CA's, or no TLS at all.

The lab is started once for the module; each test leaves it whole. Every job is the paper raster
cut to a few lines, feedforward only (these tests are about who may do what, not the loop).
"""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import yaml
import zenoh
from test_daemon import (
    CONFIGS,
    JOB,
    DaemonProcess,
    PortTaken,
    _taken,
    end,
    on_a_free_port,
    scanctl,
    until,
)
from test_router import wait_done as done

from plant_sim.sil.session import session_config
from plant_sim.sil.wire import encode_command
from scanctl.service.client import Client, NoReply, NotPermitted
from scanctl.service.lab import init_lab, plan_lab
from scanctl.service.pki import issue, new_authority

SCANNERS = ("a", "b")
USERS = "alice:operator=a,carol:operator,bob:observer"


def job(lines: int = 4) -> dict:
    j = json.loads(json.dumps(JOB))
    j["scan"]["lines"] = lines
    j["control"]["mode"] = "feedforward"
    return j


class Proc:
    """A process of the lab with its stderr in a file; ``ready`` when a line of it says so."""

    def __init__(self, cmd: list[str], log: Path, stdout_ready: bool = False):
        self.log_path = log
        self._log = open(log, "w")
        self.p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self._log, text=True)
        if stdout_ready:
            line = self.p.stdout.readline()
            if not line:
                self._fail()
            self.ready = json.loads(line)
        self.cmd = cmd

    def wait_ready(self, text: str) -> Proc:
        """Until its stderr says ``text`` (it failed to start: :class:`PortTaken` or an error)."""
        until(lambda: text in self.stderr() or (self.p.poll() is not None and self._fail()), 60,
              f"{self.cmd[2:4]} to be ready", poll_s=0.1)
        return self

    def _fail(self):
        err = self.stderr()
        self.stop()
        raise PortTaken(err) if _taken(err) else RuntimeError(f"did not start: {err}")

    def stderr(self) -> str:
        return self.log_path.read_text()

    def stop(self) -> None:
        end(self.p)
        self.p.stdout.close()
        self._log.close()


def _pin_zenoh_link(scanner: Path) -> None:
    raw = yaml.safe_load(scanner.read_text())
    raw["backend"]["link"] = "zenoh"
    scanner.write_text(yaml.safe_dump(raw, sort_keys=False))


class SecureLab:
    """``scanctl lab init`` on ports ``port`` (router), ``port + 1``, ``port + 2`` (plants), then
    every process; :meth:`close` ends them all."""

    def __init__(self, root: Path, port: int):
        self.root = root / f"lab-{port}"
        self.router_ep = f"tls/127.0.0.1:{port}"
        self.plant_ep = {s: f"tls/127.0.0.1:{port + 1 + i}" for i, s in enumerate(SCANNERS)}
        plan = plan_lab(",".join(SCANNERS), USERS, router=self.router_ep,
                        plants=",".join(f"{s}={e}" for s, e in self.plant_ep.items()))
        self.files = init_lab(self.root, plan, base_scanner=CONFIGS / "scanner-sil.yaml")["files"]
        for s in SCANNERS:  # per tick over TLS (the link the lab's remote plants use): a 400-line job
            _pin_zenoh_link(Path(self.files[f"scanner-{s}"]))  # takes seconds, not a shm link's 0.2 s
        self.procs: list = []
        py = sys.executable
        try:
            router = [py, "-m", "scanctl.cli", "router", "--zenoh-config", self.files["router"]]
            self.router = self._add(Proc(router, self.root / "router.stderr", stdout_ready=True))
            plants = [self._add(Proc(self._plant_cmd(s), self.root / f"plant-{s}.stderr")) for s in SCANNERS]
            self.daemons: dict[str, DaemonProcess] = {}
            failed: list[BaseException] = []

            def start(s: str) -> None:  # the daemons start at once (each blocks until it serves)
                try:
                    self.daemons[s] = self._add(self._daemon(s))
                except BaseException as exc:  # noqa: BLE001 - raised below, once every start has ended
                    failed.append(exc)

            threads = [threading.Thread(target=start, args=(s,)) for s in SCANNERS]
            for th in threads:
                th.start()
            for th in threads:
                th.join()
            for pl in plants:
                pl.wait_ready("ready:")
            if failed:
                raise failed[0]
        except BaseException:
            self.close()
            raise

    def _plant_cmd(self, s: str) -> list[str]:
        return [sys.executable, "-m", "plant_sim.sil.serve_cmd", "--scanner", self.files[f"scanner-{s}"],
                "--listen", self.plant_ep[s], "--zenoh-config", self.files[f"plant-{s}"]]

    def _daemon(self, s: str) -> DaemonProcess:
        args = ["--backend", "zenoh", "--scanner", self.files[f"scanner-{s}"],
                "--zenoh-config", self.files[f"daemon-{s}"]]
        return DaemonProcess(self.root / f"results-{s}", *args, listen=False)

    def _add(self, p):
        self.procs.append(p)
        return p

    def client(self, scanner: str, user: str | None, **kw) -> Client:
        cfg = self.files[user] if user in self.files else user
        return Client(scanner, self.router_ep, zenoh_config=cfg, timeout_s=kw.pop("timeout_s", 10.0), **kw)

    def store(self, scanner: str) -> list[tuple]:
        db = sqlite3.connect(f"file:{self.root / f'results-{scanner}' / 'jobs.db'}?mode=ro", uri=True)
        try:
            return db.execute("SELECT job_id, state, submitted_by, cancelled_by FROM jobs "
                              "ORDER BY seq").fetchall()
        finally:
            db.close()

    def close(self) -> None:
        for p in reversed(self.procs):
            p.stop()


@pytest.fixture(scope="module")
def lab(tmp_path_factory, nominal_model, test_model):
    root = tmp_path_factory.mktemp("secure-lab")
    lab = on_a_free_port(lambda port: SecureLab(root, port))
    try:
        yield lab
    finally:
        lab.close()


@pytest.fixture
def users(lab):
    made: list[Client] = []

    def make(scanner: str, user: str | None, **kw) -> Client:
        c = lab.client(scanner, user, **kw)
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()


def test_operators_submit_and_cancel_on_their_scanners_and_the_store_names_who(lab, users):
    alice, carol = users("a", "alice"), users("b", "carol")
    ok, ack = alice.submit(job())
    assert ok, ack
    rec = done(alice, ack["job_id"])
    assert rec["state"] == "done" and rec["submitted_by"] == "alice", rec
    # carol (operator of both) submits a long job on b and cancels it while it runs
    ok, long_ack = carol.submit(job(lines=400))  # ~2 s of scan in lockstep over TLS: cancelled first
    assert ok, long_ack
    until(lambda: carol.status(long_ack["job_id"])[1]["state"] == "running", 60, "carol's job to run")
    ok, stopped = carol.cancel(long_ack["job_id"])
    assert ok and stopped["state"] == "cancelled", stopped
    assert stopped["submitted_by"] == "carol" and stopped["cancelled_by"] == "carol"
    # and carol cancels one of alice's jobs on a, queued behind a long one of hers
    ok, first = alice.submit(job(lines=400))
    ok2, queued = alice.submit(job())
    assert ok and ok2
    ok, body = users("a", "carol").cancel(queued["job_id"])
    assert ok and body["state"] == "cancelled" and body["cancelled_by"] == "carol", body
    ok, body = alice.cancel(first["job_id"])
    assert ok and body["cancelled_by"] == "alice", body
    # the job store's rows name who submitted and who cancelled, for two users
    rows_a = {r[0]: r[1:] for r in lab.store("a")}
    assert rows_a[ack["job_id"]] == ("done", "alice", None)
    assert rows_a[queued["job_id"]] == ("cancelled", "alice", "carol")
    assert rows_a[first["job_id"]][1:] == ("alice", "alice")
    assert {r[0]: r[1:] for r in lab.store("b")}[long_ack["job_id"]] == ("cancelled", "carol", "carol")
    # and `scanctl status` shows it to anyone who may look (bob, an observer)
    out = scanctl("status", "--scanner-name", "a", "--connect", lab.router_ep, "--zenoh-config",
                  lab.files["bob"], timeout=60)
    assert out.returncode == 0, out.stderr
    line = next(ln for ln in out.stdout.splitlines() if ln.startswith(queued["job_id"]))
    assert "by alice" in line and "cancel asked by carol" in line, out.stdout


def test_an_observer_looks_and_watches_but_may_not_submit_or_cancel(lab, users):
    bob, alice = users("a", "bob", timeout_s=2.0), users("a", "alice")
    got: list[dict] = []
    sub = bob.session.declare_subscriber("scanctl/*/events",
                                         lambda s: got.append(json.loads(s.payload.to_bytes())))
    ok, mine = alice.submit(job(lines=400))
    assert ok, mine
    until(lambda: any(e.get("job_id") == mine["job_id"] for e in got), 30, "bob to hear alice's job's events")
    assert [s["scanner"] for s in bob.scanners()] == list(SCANNERS)
    ok, listing = bob.status()
    assert ok and mine["job_id"] in [j["job_id"] for j in listing["jobs"]]
    n_jobs = len(listing["jobs"])
    with pytest.raises(NotPermitted, match="observer certificate 'bob' may not submit to scanner 'a'"):
        bob.submit(job())
    with pytest.raises(NotPermitted, match="may not cancel on scanner 'a'"):
        bob.cancel(mine["job_id"])
    # past the client: the plain key (names no one), alice's name, a wildcard: all dropped
    jid = mine["job_id"]
    for key in ("scanctl/a/jobs/submit", "scanctl/a/as/alice/jobs/submit", "scanctl/a/as/*/jobs/submit",
                f"scanctl/a/as/alice/jobs/{jid}/cancel", f"scanctl/a/jobs/{jid}/cancel"):
        assert list(bob.session.get(key, payload=json.dumps(job()).encode(), timeout=2.0)) == [], key
    out = scanctl("submit", "--scanner-name", "a", "--connect", lab.router_ep, "--zenoh-config",
                  lab.files["bob"], str(CONFIGS / "jobs" / "paper-raster.yaml"), "--timeout", "2", timeout=60)
    assert out.returncode == 3 and "not permitted" in out.stderr and "Traceback" not in out.stderr, out
    sub.undeclare()
    ok, listing = alice.status()
    assert len(listing["jobs"]) == n_jobs  # nothing of bob's got in
    st = alice.status(mine["job_id"])[1]
    assert st["state"] != "cancelled" and st.get("cancelled_by") is None, st  # bob's cancel never got in
    alice.cancel(mine["job_id"])


def test_an_operator_of_a_cannot_drive_b(lab, users):
    with pytest.raises(NotPermitted, match="operator certificate 'alice' may not submit to scanner 'b'"):
        users("b", "alice", timeout_s=2.0).submit(job())
    ok, listing = users("b", "alice").status()  # but may look
    assert ok and all(j.get("submitted_by") != "alice" for j in listing["jobs"])


def test_no_certificate_a_foreign_ca_and_plain_tcp_are_refused(lab, tmp_path):
    foreign = new_authority(tmp_path)
    key, crt = issue(foreign, "alice", tmp_path)  # alice's name, the wrong CA
    tls = {"root_ca_certificate": str(lab.root / "ca.crt")}
    foreign_tls = {**tls, "enable_mtls": True, "connect_private_key": str(key),
                   "connect_certificate": str(crt)}
    cases = {"no certificate": {"transport": {"link": {"tls": tls}}},
             "another CA": {"transport": {"link": {"tls": foreign_tls}}}}
    for name, cfg in cases.items():
        path = tmp_path / f"{name.replace(' ', '-')}.json5"
        path.write_text(json.dumps(cfg))
        with pytest.raises(NoReply, match="nothing answers"):
            Client("a", lab.router_ep, zenoh_config=str(path), timeout_s=2.0)
    with pytest.raises(NoReply, match="nothing answers"):  # plain tcp/ to the router's port
        Client("a", lab.router_ep.replace("tls/", "tcp/"), timeout_s=2.0)
    # a certificate of the lab's own CA that no policy names (a user taken out with --update):
    # it gets a TLS session and then nothing at all, by default deny
    from scanctl.service.pki import load_authority

    issue(load_authority(lab.root), "mallory", tmp_path)
    cfg = json.loads("\n".join(ln for ln in Path(lab.files["bob"]).read_text().splitlines()
                               if not ln.startswith("//")))
    cfg["transport"]["link"]["tls"].update(connect_private_key=str(tmp_path / "mallory.key"),
                                           connect_certificate=str(tmp_path / "mallory.crt"))
    cfg["metadata"] = {}
    (tmp_path / "mallory.json5").write_text(json.dumps(cfg))
    mallory = Client("a", lab.router_ep, zenoh_config=str(tmp_path / "mallory.json5"), timeout_s=2.0)
    try:
        assert mallory.scanners() == []  # not even the liveliness tokens
        with pytest.raises(NoReply):
            mallory.status()
    finally:
        mallory.close()


def _plant_status(s: zenoh.Session, name: str = "a") -> dict:
    replies = [r for r in s.get(f"scanctl/plant/{name}/ctl", payload=b'{"op": "status"}', timeout=5.0)
               if r.ok is not None]
    return json.loads(replies[0].ok.payload.to_bytes()) if replies else {}


def test_a_rogue_observer_cannot_command_a_plant_or_shadow_a_daemon(lab, users):
    # the daemon's own link to plant a (its certificate): the plant hears a command, and counts it
    daemon_link = zenoh.open(session_config(connect=[lab.plant_ep["a"]], config_file=lab.files["driver-a"]))
    rogue_cfg = lab.root / "rogue.json5"  # bob's certificate, as a peer straight to the plant
    cfg = json.loads("\n".join(ln for ln in (lab.root / "bob.json5").read_text().splitlines()
                               if not ln.startswith("//")))
    cfg["connect"]["endpoints"] = [lab.plant_ep["a"]]
    rogue_cfg.write_text(json.dumps(cfg))
    rogue_plant = zenoh.open(session_config(config_file=rogue_cfg))
    rogue = users("a", "bob")  # and bob's client of the router
    try:
        before = until(lambda: _plant_status(daemon_link), 10, "the plant's status")
        assert _plant_status(rogue_plant) == {}  # the plant answers bob nothing
        other = zenoh.open(session_config(connect=[lab.plant_ep["a"]], config_file=lab.files["driver-b"]))
        try:
            assert _plant_status(other) == {}  # nor daemon b: a plant hears its own daemon only
        finally:
            other.close()
        cmd = encode_command(12345, 0, 1.0, 1.0)  # a command of another epoch: refused and counted
        daemon_link.put("scanctl/plant/a/cmd", cmd)
        after = until(lambda: (st := _plant_status(daemon_link))["errors"] > before["errors"] and st, 10,
                      "the plant to count the daemon link's command")
        for s in (rogue_plant, rogue.session):
            for _ in range(5):
                s.put("scanctl/plant/a/cmd", cmd)
            assert list(s.get("scanctl/plant/a/ctl", payload=b'{"op": "reset"}', timeout=2.0)) == []
        # a queryable that would shadow daemon a's, a fake scanner's token, a forged event
        heard: list[str] = []
        shadows = [rogue.session.declare_queryable(k, lambda q: heard.append(str(q.key_expr)))
                   for k in ("scanctl/a/as/alice/jobs/submit", "scanctl/a/jobs/**", "scanctl/a/info")]
        token = rogue.session.liveliness().declare_token("scanctl/c/alive")
        alice = users("a", "alice")
        events: list[dict] = []
        sub = alice.session.declare_subscriber("scanctl/a/events",
                                               lambda s: events.append(json.loads(s.payload.to_bytes())))
        assert alice.info()[0]  # a round trip after it: the router has the subscription
        rogue.session.put("scanctl/a/events", json.dumps({"job_id": "forged", "state": "done"}))
        # a round trip of the rogue's (b's info: a query of a's would reach the rogue's own queryables
        # in its own session): the router has handled every declaration and the put before it
        assert [r for r in rogue.session.get("scanctl/b/info", timeout=5.0) if r.ok is not None]
        ok, ack = alice.submit(job())
        assert ok, ack
        rec = done(alice, ack["job_id"])
        assert rec["state"] == "done" and rec["submitted_by"] == "alice"
        assert ack["job_id"] in {r[0] for r in lab.store("a")}  # the real daemon took it
        assert [s["scanner"] for s in alice.scanners()] == list(SCANNERS)  # no scanner c
        assert heard == [] and all(e["job_id"] != "forged" for e in events)
        # the plant never received a rogue command: its count moved by the daemon's job only
        final = _plant_status(daemon_link)
        assert final["errors"] == after["errors"], (after, final)
        sub.undeclare()
        token.undeclare()
        for q in shadows:
            q.undeclare()
    finally:
        rogue_plant.close()
        daemon_link.close()


def test_a_daemon_or_router_refuses_to_listen_on_the_network_without_tls(tmp_path):
    ep = "tcp/192.0.2.1:7447"
    daemon = ["daemon", "--listen", ep, "--backend", "sim", "--results", str(tmp_path / "r")]
    for cmd in (["router", "--listen", ep], daemon):
        # refused before anything listens; 192.0.2.1 (TEST-NET-1) is no address of this machine, so
        # even with the check broken nothing binds: the process fails to listen instead
        out = scanctl(*cmd, timeout=60)
        assert out.returncode == 2 and "--listen" in out.stderr and "--insecure" in out.stderr, out


# ----- without processes: the inputs, the attribution rule, the store migration ------------------


def test_lab_init_names_the_flag_of_a_bad_input(tmp_path):
    from plant_sim.schema import ConfigError

    bad = {"--users": dict(users="alice:admin"), "--router": dict(router="tcp/127.0.0.1:7447"),
           "--scanners": dict(scanners="a,plant")}
    for flag, kw in bad.items():
        args = {"scanners": "a,b", "users": USERS, **kw}
        with pytest.raises(ConfigError) as e:
            plan_lab(**args)
        assert e.value.field == flag, (flag, e.value)
    with pytest.raises(ConfigError, match="unknown scanner"):
        plan_lab("a,b", "alice:operator=c")
    for router in ("tls/localhost", "tls/localhost:port", "tls/127.0.0.1:65535"):  # the last: no port for b
        with pytest.raises(ConfigError, match="tls/HOST:PORT"):
            plan_lab("a,b", USERS, router=router)
    plan = plan_lab("a", "bob:observer")
    init_lab(tmp_path, plan)
    with pytest.raises(ConfigError, match="already holds a lab"):  # a new CA would lock everyone out
        init_lab(tmp_path, plan)
    ca = (tmp_path / "ca.crt").read_bytes()
    bob_crt = (tmp_path / "bob.crt").read_bytes()
    out = init_lab(tmp_path, plan_lab("a", "bob:observer,dave:operator"), update=True)
    assert out["issued"] == ["dave"]  # the CA and every certificate there are kept
    assert (tmp_path / "ca.crt").read_bytes() == ca and (tmp_path / "bob.crt").read_bytes() == bob_crt
    init_lab(tmp_path, plan_lab("a", "dave:operator"), update=True)  # bob taken out
    acl = json.loads("\n".join(ln for ln in (tmp_path / "router.json5").read_text().splitlines()
                               if not ln.startswith("//")))["access_control"]
    names = {cn for s in acl["subjects"] for cn in s["cert_common_names"]}
    assert names == {"daemon-a", "plant-a", "dave"} and acl["default_permission"] == "deny"
    out = scanctl("lab", "init", str(tmp_path / "x"), "--scanners", "a", "--users", "bob:root", timeout=60)
    assert out.returncode == 2 and "--users" in out.stderr and "Traceback" not in out.stderr, out


def test_a_daemon_attributes_jobs_only_when_the_router_is_the_only_way_in(tmp_path):
    from scanctl.service.attribution import parse_attributed
    from scanctl.service.lab import attributes_identity

    files = init_lab(tmp_path, plan_lab("a,b", "alice:operator"))["files"]
    router = ["tls/127.0.0.1:7447"]
    assert attributes_identity(files["daemon-a"], "a", [], router)[0]
    assert not attributes_identity(files["daemon-b"], "a", [], router)[0]  # another scanner's certificate
    assert not attributes_identity(files["daemon-a"], "a", ["tcp/127.0.0.1:7447"], [])[0]  # reached directly
    assert not attributes_identity(files["alice"], "a", [], router)[0]  # not a daemon's config
    assert not attributes_identity(None, "a", [], router)[0]
    assert parse_attributed("scanctl/a", "scanctl/a/as/alice/jobs/submit") == ("alice", ["submit"])
    assert parse_attributed("scanctl/a", "scanctl/a/as/al-1/jobs/0a1b/cancel") == ("al-1", ["0a1b", "cancel"])
    from plant_sim.schema import ConfigError

    for key in ("scanctl/a/as/*/jobs/submit", "scanctl/a/as/$*/jobs/submit", "scanctl/a/as/alice/jobs/x",
                "scanctl/b/as/alice/jobs/submit", "scanctl/a/as/alice/jobs/**/cancel"):
        with pytest.raises(ConfigError):
            parse_attributed("scanctl/a", key)


def test_an_old_job_store_gains_the_identity_columns_and_keeps_its_rows(tmp_path):
    from scanctl.service.store import _SCHEMA, Store

    path = tmp_path / "jobs.db"
    db = sqlite3.connect(path)  # a store as it was made before the identity columns
    old = _SCHEMA.replace(",\n    submitted_by TEXT,\n    cancelled_by TEXT", "")  # should they join it
    assert "submitted_by" not in old
    db.executescript(old)
    db.execute("INSERT INTO jobs (job_id, scanner, state) VALUES ('old', 'a', 'done')")
    db.commit()
    db.close()
    store = Store(path, scanner="a")
    try:
        assert store.load()["old"] == {"job_id": "old", "state": "done"}  # nobody recorded: no name
        store.append({"job_id": "new", "state": "queued", "submitted_by": "alice"})
        store.append({"job_id": "new", "cancelled_by": "carol"})
        assert store.query("SELECT job_id, submitted_by, cancelled_by FROM jobs ORDER BY seq") == [
            ("old", None, None), ("new", "alice", "carol")]
    finally:
        store.close()
    Store(path, scanner="a").close()  # opened again: the columns are there already, nothing to add


def test_listening_on_the_network_needs_tls_with_client_certificates(tmp_path, capsys):
    from plant_sim.schema import ConfigError
    from scanctl.cli.lab import check_exposure
    from scanctl.service.lab import exposure

    files = init_lab(tmp_path, plan_lab("a", "bob:observer"))["files"]
    plain_tls = tmp_path / "tls-only.json5"
    tls = {"root_ca_certificate": str(tmp_path / "ca.crt")}  # TLS, no client certificates
    plain_tls.write_text(json.dumps({"transport": {"link": {"tls": tls}}}))
    assert exposure(["tcp/127.0.0.1:7447", "tls/localhost:7447", "tcp/[::1]:7447"], None) == []
    assert len(exposure(["tcp/0.0.0.0:7447", "tcp/[::]:7447", "udp/lab-router:7447"], None)) == 3
    assert "enable_mtls" in exposure(["tls/0.0.0.0:7447"], plain_tls)[0]
    assert exposure(["tls/0.0.0.0:7447"], files["router"]) == []  # the lab's router: mutual TLS
    with pytest.raises(ConfigError, match="--insecure"):
        check_exposure(["tcp/0.0.0.0:7447"], None, insecure=False, field="--listen")
    check_exposure(["tcp/0.0.0.0:7447"], None, insecure=True, field="--listen")
    assert "WARNING: INSECURE: tcp/0.0.0.0:7447" in capsys.readouterr().err
