"""Benchmark of the daemon; prints one JSON object.

Submit-to-ack latency of 200 submissions (each cancelled again at once so the queue never
fills) against the round trip of a raw zenoh ``get`` to a trivial queryable in another
process, measured in the same run on the same loopback; and the time from a submit to the
job's first control tick. Then the same through a router (``scanctl router``; the daemon
``--connect``-ed to it, the trivial queryable and the client connected to it as Zenoh clients):
submit→ack through the router against a raw get through the router (key ``router``).
Last, a secured lab (``scanctl lab init``: mutual TLS on every link, default-deny access control,
the submit and cancel on the operator's own ``scanctl/<s>/as/<user>/...`` keys) beside the plain
``tcp/`` router, both up at once and measured alternately: submit→ack and a get of the daemon's
``info`` through each (key ``lab``).
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from scanctl.service.client import Client  # noqa: E402
from scanctl.service.session import open_session  # noqa: E402

TRIVIAL = """
import sys, time
sys.path.insert(0, {root!r})
from scanctl.service.session import open_session
s = open_session({where}={ep!r}, mode={mode!r})
q = s.declare_queryable("bench/echo", lambda q: q.reply("bench/echo", b"{{}}"))
print("ready", flush=True)
time.sleep(3600)
"""


def trivial(ep: str, behind_router: bool = False) -> subprocess.Popen:
    """The trivial queryable: listening on ``ep``, or a client of the router at ``ep``."""
    where, mode = ("connect", "client") if behind_router else ("listen", "peer")
    return subprocess.Popen([sys.executable, "-c", TRIVIAL.format(root=str(ROOT), ep=[ep], where=where,
                                                                  mode=mode)],
                            stdout=subprocess.PIPE, text=True)


def interleaved(raw, c: Client, job: dict, n: int = 200) -> tuple[list[float], list[float]]:
    """(raw get round trips, submit→ack times) of ``n`` alternating pairs (s)."""
    payload = json.dumps(job).encode()
    rtt, ack = [], []
    for _ in range(n):  # interleaved, so both see the same machine
        t0 = time.perf_counter()
        replies = list(raw.get("bench/echo", payload=payload, timeout=5.0))
        rtt.append(time.perf_counter() - t0)
        assert replies and replies[0].ok is not None
        t0 = time.perf_counter()
        ok, body = c.submit(job)
        ack.append(time.perf_counter() - t0)
        assert ok, body
        c.cancel(body["job_id"])
    return rtt, ack


def lab_vs_tcp(c_tcp: Client, c_tls: Client, job: dict, n: int = 200) -> dict:
    """Submit→ack and ``info`` round trips through the plain and the mutual-TLS router, alternately."""
    times: dict[str, list[float]] = {"ack_tcp": [], "ack_tls": [], "info_tcp": [], "info_tls": []}
    for _ in range(n):
        for tag, c in (("tcp", c_tcp), ("tls", c_tls)):
            t0 = time.perf_counter()
            ok, body = c.submit(job)
            times[f"ack_{tag}"].append(time.perf_counter() - t0)
            assert ok, body
            c.cancel(body["job_id"])
            t0 = time.perf_counter()
            ok, _ = c.info()
            times[f"info_{tag}"].append(time.perf_counter() - t0)
            assert ok
    out = {k: pct(v) for k, v in times.items()}
    out["submissions"] = n
    out["ack_ratio_p50_tls_over_tcp"] = float(np.median(times["ack_tls"]) / np.median(times["ack_tcp"]))
    out["info_ratio_p50_tls_over_tcp"] = float(np.median(times["info_tls"]) / np.median(times["info_tcp"]))
    return out


def start_lab(tmp: Path, start) -> tuple[str, str]:
    """A secured lab of one scanner ``tube0`` (router + daemon, sim backend); (router, operator config)."""
    from scanctl.service.lab import init_lab, plan_lab

    ep = f"tls/127.0.0.1:{free_port()}"
    files = init_lab(tmp / "lab", plan_lab("tube0", "op:operator", router=ep),
                     base_scanner=ROOT / "configs" / "scanner-sil.yaml")["files"]
    r = start([sys.executable, "-m", "scanctl.cli", "router", "--zenoh-config", files["router"]])
    assert json.loads(r.stdout.readline())["ready"]
    d = start([sys.executable, "-m", "scanctl.cli", "daemon", "--backend", "sim", "--scanner",
               files["scanner-tube0"], "--zenoh-config", files["daemon-tube0"],
               "--results", str(tmp / "results-lab")])
    assert json.loads(d.stdout.readline())["ready"]
    return ep, files["op"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pct(a) -> dict:
    a = np.asarray(a) * 1e3
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "unit": "ms"}


def main() -> None:
    os.environ.setdefault("SCANCTL_CACHE", str(Path.home() / ".cache" / "scanctl"))
    tmp = Path(tempfile.mkdtemp(prefix="daemon-bench-"))
    job = yaml.safe_load((ROOT / "configs" / "jobs" / "paper-raster.yaml").read_text())
    job["scan"]["lines"] = 4
    ep_d, ep_t = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    ep_r = f"tcp/127.0.0.1:{free_port()}"
    procs = []

    def start(cmd: list[str]) -> subprocess.Popen:
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        procs.append(p)
        return p

    d = start([sys.executable, "-m", "scanctl.cli", "daemon", "--backend", "sim", "--listen", ep_d,
               "--results", str(tmp / "results")])
    procs.append(t := trivial(ep_t))
    try:
        assert json.loads(d.stdout.readline())["ready"]
        assert t.stdout.readline().strip() == "ready"
        c = Client("tube0", ep_d)
        raw = open_session(connect=[ep_t])
        time.sleep(0.5)
        rtt, ack = interleaved(raw, c, job)
        time.sleep(1.0)
        first = []
        for _ in range(5):
            t_sub = time.time()
            ok, body = c.submit(job)
            while True:
                ok, rec = c.status(body["job_id"])
                if rec["state"] in ("done", "failed", "cancelled"):
                    break
                time.sleep(0.01)
            first.append(rec["first_tick_at"] - t_sub)
        c.close()
        raw.close()
        # the same through a router: everything connects to it, nothing to anything else
        r = start([sys.executable, "-m", "scanctl.cli", "router", "--listen", ep_r])
        assert json.loads(r.stdout.readline())["ready"]
        d2 = start([sys.executable, "-m", "scanctl.cli", "daemon", "--backend", "sim", "--connect", ep_r,
                    "--results", str(tmp / "results-router")])
        procs.append(t2 := trivial(ep_r, behind_router=True))
        assert json.loads(d2.stdout.readline())["ready"]
        assert t2.stdout.readline().strip() == "ready"
        c = Client("tube0", ep_r)
        raw = open_session(connect=[ep_r], mode="client")
        time.sleep(0.5)
        rtt_r, ack_r = interleaved(raw, c, job)
        raw.close()
        ep_l, op = start_lab(tmp, start)
        c_tls = Client("tube0", ep_l, zenoh_config=op)
        time.sleep(0.5)
        lab = lab_vs_tcp(c, c_tls, job)
        c_tls.close()
        c.close()
        out = {"submissions": len(ack), "submit_to_ack": pct(ack), "raw_get_round_trip": pct(rtt),
               "ratio_p50": float(np.median(ack) / np.median(rtt)),
               "submit_to_first_tick": pct(first), "target_ratio": 2.0,
               "router": {"submissions": len(ack_r), "submit_to_ack": pct(ack_r),
                          "raw_get_round_trip": pct(rtt_r),
                          "ratio_p50": float(np.median(ack_r) / np.median(rtt_r)), "target_ratio": 2.0},
               "lab": lab}
        print(json.dumps(out))
    finally:
        for p in procs:
            p.terminate()
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        shutil.rmtree(tmp, ignore_errors=True)  # the daemons' results and job stores of this run

if __name__ == "__main__":
    main()
