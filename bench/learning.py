"""Learning benchmark: the cost of one table update between frames; prints one JSON object.

For the paper raster (configs/jobs/paper-raster.yaml, 16 lines) and the same raster with 512
lines (≈ 51 k samples) at 50 kHz, 2dof on the SIL scanner (design model = learning model):

- ``update_s``: median wall time of one :meth:`FrameLearner.observe` (the law's zero-padded FFT
  update ``δr' = Q (δr + γ e)``, ``δu' = P_l⁻¹ δr'``, plus the amplifier's range and slew check)
  on a measured frame; targets ≤ 50 ms (paper raster) and ≤ 0.5 s (512 lines);
- ``law_s``: building the law once per job (Q from the ±uncertainty family, ``P_l⁻¹``);
- ``frame_s``: one frame run in process (sim backend, lockstep) in the same run, the baseline:
  ``update_over_frame`` is what learning adds to each frame.

Run: ``SCANCTL_CACHE=... python bench/learning.py``.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from scanctl.config.job import load_job, parse_job  # noqa: E402
from scanctl.config.scanner import load_scanner  # noqa: E402
from scanctl.runtime.run import Run, frame_learner, mode_tables, plan_job, setup  # noqa: E402


def median_s(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def case(scanner, lines: int, target_s: float) -> dict:
    d = load_job(ROOT / "configs" / "jobs" / "paper-raster.yaml").to_dict()
    d["scan"]["lines"] = lines
    d["learning"] = {"mode": "ilc"}
    s = setup(parse_job(d), scanner)
    table, _ = plan_job(s)
    t0 = time.perf_counter()
    m = Run(s).run(table)  # one frame, in process: the baseline (and the controller that runs)
    frame_s = time.perf_counter() - t0
    from scanctl.feedback.design import controller_for
    from scanctl.planning.planner import model_hash

    Ts = 1.0 / s.job.control.rate_hz
    ctrl, _ = controller_for(s.controller, s.design.with_input_gain(s.dac.amp_gain), Ts, table, "2dof",
                             model_hash(s.design), s.dac.amp_gain)
    u0, r0, _ = mode_tables(table, "2dof")
    t0 = time.perf_counter()
    learner = frame_learner(s, table, u0, r0, ctrl)
    law_s = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    w = r0 + 1e-9 * rng.standard_normal(r0.shape)  # a measured frame: the reference plus 1 nm of error
    k = [0]

    def update() -> None:
        k[0] += 1
        learner.observe(k[0], w, 1.0)  # equal scores: never a growth, always an update

    update()  # warm-up
    upd_s = median_s(update, 7)
    return {"lines": lines, "samples": table.samples, "padded_samples": learner.law.m, "update_s": upd_s,
            "target_s": target_s, "law_s": law_s, "frame_s": frame_s, "update_over_frame": upd_s / frame_s,
            "frame_rms_m": m["rms_error_m"]}


def main() -> None:
    scanner = load_scanner(ROOT / "configs" / "scanner-sil.yaml")
    out = {"paper_raster": case(scanner, 16, 0.05), "raster_512_lines": case(scanner, 512, 0.5)}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
