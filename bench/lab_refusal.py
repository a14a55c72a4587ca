"""What a refused client gets from a secured lab's router; prints one JSON object.

A ``scanctl lab init`` router (mutual TLS, default-deny access control) and a stand-in daemon of
scanner ``a`` (a trivial queryable on ``scanctl/a/**`` with ``daemon-a``'s certificate): 50 gets
each of a query the router allows (alice's submit on ``a``), two it refuses (bob the observer's
submit on ``a``; alice's submit on ``b``, which she may not drive) and one nobody serves
(``scanctl/b/info``): the replies they got and how long the get took.
"""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from plant_sim.sil.session import session_config  # noqa: E402
from scanctl.service.lab import init_lab, plan_lab  # noqa: E402


def client(config: str) -> zenoh.Session:
    cfg = session_config(config_file=config)
    cfg.insert_json5("mode", '"client"')
    return zenoh.open(cfg)


def gets(s: zenoh.Session, key: str, n: int = 50) -> dict:
    times, replies = [], 0
    for _ in range(n):
        t0 = time.perf_counter()
        replies += sum(1 for r in s.get(key, timeout=5.0) if r.ok is not None)
        times.append(time.perf_counter() - t0)
    a = np.asarray(times) * 1e3
    return {"key": key, "replies": replies, "gets": n, "p50_ms": float(np.median(a)),
            "max_ms": float(a.max())}


def main() -> None:
    tmp = Path(tempfile.mkdtemp(prefix="lab-refusal-"))
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        ep = f"tls/127.0.0.1:{sk.getsockname()[1]}"
    files = init_lab(tmp, plan_lab("a,b", "alice:operator=a,bob:observer", router=ep))["files"]
    cmd = [sys.executable, "-m", "scanctl.cli", "router", "--zenoh-config", files["router"]]
    router = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    sessions = []
    try:
        assert json.loads(router.stdout.readline())["ready"]
        sessions = [client(files[k]) for k in ("daemon-a", "alice", "bob")]
        daemon, alice, bob = sessions
        daemon.declare_queryable("scanctl/a/**", lambda q: q.reply(q.key_expr, b"{}"))
        time.sleep(0.5)
        out = {"allowed": gets(alice, "scanctl/a/as/alice/jobs/submit"),
               "refused_observer": gets(bob, "scanctl/a/as/bob/jobs/submit"),
               "refused_other_scanner": gets(alice, "scanctl/b/as/alice/jobs/submit"),
               "nobody_serves": gets(alice, "scanctl/b/info")}
        print(json.dumps(out))
    finally:
        for s in sessions:
            s.close()
        router.terminate()
        router.wait(timeout=20)
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
