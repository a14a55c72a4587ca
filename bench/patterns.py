"""A family of spiral, Lissajous, cycloid and user-path jobs on the SIL scanner: planned, run with
feedforward alone and with 2dof, and the ones beyond the amplifier refused with the cause.

Prints one JSON object (progress on stderr): per job the samples, plan time, peak voltage, RMS and
max tracking error (m and % of the range) for feedforward and 2dof, and whether 2dof is no worse.

    python bench/patterns.py [--quick]
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from plant_sim.schema import ConfigError
from scanctl.config.job import load_job, parse_job
from scanctl.config.scanner import load_scanner
from scanctl.runtime.run import Run, plan_job, setup, sim_driver

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def job(pattern: str, size: tuple[float, float], rate: float, **section) -> dict:
    return {"scan": {"range": list(size), "pattern": pattern}, pattern: section,
            "control": {"mode": "2dof", "rate_hz": rate}}


FAMILY = {
    "spiral 10 µm 250 Hz 50 kHz": job("spiral", (10e-6, 10e-6), 50e3, frequency_hz=250, revolutions=12),
    "spiral linear 10 µm 250 Hz 100 kHz": job("spiral", (10e-6, 10e-6), 100e3, frequency_hz=250,
                                              revolutions=10, velocity="linear"),
    "spiral 20 µm 300 Hz 200 kHz": job("spiral", (20e-6, 20e-6), 200e3, frequency_hz=300, revolutions=12),
    "spiral 8 µm 100 Hz 20 kHz": job("spiral", (8e-6, 8e-6), 20e3, frequency_hz=100, revolutions=8),
    "lissajous 10 µm 260/250 Hz 50 kHz": job("lissajous", (10e-6, 10e-6), 50e3, fx_hz=260, fy_hz=250,
                                             frame_s=0.04),
    "lissajous 32 px in 50 ms 100 kHz": job("lissajous", (10e-6, 10e-6), 100e3, frame_s=0.05, resolution=32),
    "lissajous 5 µm 110/100 Hz 20 kHz": job("lissajous", (5e-6, 5e-6), 20e3, fx_hz=110, fy_hz=100),
    "cycloid 10 µm 250 Hz 50 kHz": job("cycloid", (10e-6, 10e-6), 50e3, frequency_hz=250, revolutions=10),
    "cycloid 15x10 µm 400 Hz 200 kHz": job("cycloid", (15e-6, 10e-6), 200e3, frequency_hz=400,
                                           revolutions=16),
    "user path: rosette": str(CONFIGS / "jobs" / "rosette.yaml"),
}
REFUSED = {
    "spiral 40 µm radius (range)": job("spiral", (10e-6, 10e-6), 50e3, frequency_hz=250, revolutions=8,
                                       radius_m=40e-6),
    "spiral 20 kHz turns (slew)": job("spiral", (10e-6, 10e-6), 200e3, frequency_hz=20e3, revolutions=8),
    "lissajous 3 kHz at 20 kHz (sampling)": job("lissajous", (10e-6, 10e-6), 20e3, fx_hz=3000, fy_hz=2900),
}


def _load(spec):
    return load_job(spec) if isinstance(spec, str) else parse_job(spec)


def run_one(name: str, spec, sc) -> dict:
    from dataclasses import replace

    out = {}
    base = _load(spec)
    rng = max(base.scan.range)
    for mode in ("feedforward", "2dof"):
        s = setup(replace(base, control=replace(base.control, mode=mode)), sc)
        tab, plan_s = plan_job(s)
        t0 = time.perf_counter()
        m = Run(s, sim_driver).run(tab, plan_s)
        out[mode] = {"rms_m": m["rms_error_m"], "max_m": m["max_error_m"],
                     "rms_percent_of_range": {k: 100 * v / rng for k, v in m["rms_error_m"].items()},
                     "saturated": m["saturated"], "run_s": time.perf_counter() - t0}
        out.update(samples=tab.samples, rate_hz=tab.rate_hz, plan_s=plan_s, u_peak_v=tab.meta["u_peak_v"],
                   tones_hz=tab.meta["tones_hz"], entry_s=tab.meta["transition_s"])
    out["2dof_no_worse"] = all(out["2dof"]["rms_m"][a] <= out["feedforward"]["rms_m"][a] for a in "xy")
    return out


def main() -> int:
    quick = "--quick" in sys.argv
    sc = load_scanner(CONFIGS / "scanner-sil.yaml")
    res, refused = {}, {}
    for k, (name, spec) in enumerate(FAMILY.items()):
        if quick and k % 3:
            continue
        print(f"[{k + 1}/{len(FAMILY)}] {name}", file=sys.stderr, flush=True)
        res[name] = run_one(name, spec, sc)
    for name, spec in REFUSED.items():
        try:
            s = setup(parse_job(spec), sc)
            plan_job(s)
            refused[name] = None
        except ConfigError as e:
            refused[name] = f"{e.field}: {e.reason}"
    print(json.dumps({"family": res, "refused": refused}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
