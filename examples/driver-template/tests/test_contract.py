"""The driver contract on this package's kind: `scanctl driver check mycard` must pass."""

import json
import subprocess
import sys


def test_driver_check_passes():
    r = subprocess.run([sys.executable, "-m", "scanctl.cli", "driver", "check", "mycard", "--json", "-q"],
                       capture_output=True, text=True, timeout=300)
    out = json.loads(r.stdout)
    assert r.returncode == 0, out["failed"]
    assert {x["rule"] for x in out["rules"] if x["status"] == "pass"} >= {"clamp", "stop_end", "watchdog"}
