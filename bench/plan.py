"""Planner benchmark: prints one JSON object.

1. Seconds to plan the paper raster (configs/jobs/paper-raster.yaml) with 512 lines at 50 kHz
   (design model already loaded; median of a few runs) and samples per second.
2. One rest-to-rest x step of the same 3-mode subsystem, duration and sample grid, planned
   by python-control's ``control.flatsys`` (``LinearFlatSystem`` + ``point_to_point``, the
   library a user would otherwise reach for; ``pip install control``) and by this planner.

Targets: <= 0.5 s for the 512-line job; >= 10x faster than python-control on the step.
Run: ``SCANCTL_CACHE=... python bench/plan.py``.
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

from plant_sim.zoh import simulate  # noqa: E402
from scanctl.config.job import load_job, parse_job  # noqa: E402
from scanctl.config.scanner import load_scanner  # noqa: E402
from scanctl.planning.flatness import axis_subsystem  # noqa: E402
from scanctl.planning.planner import axis_plan, plan, step_voltage  # noqa: E402
from scanctl.planning.smoothstep import make_step  # noqa: E402

TIME_UNIT_S = 1e-3


def best(fn, repeat: int) -> tuple[float, object]:
    """Median wall time of ``repeat`` calls and the last result."""
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def python_control_step(sub, delta_u: float, T: float, t_eval: np.ndarray) -> np.ndarray:
    """u(t) of the rest-to-rest step 0 -> delta_u with control.flatsys on the same subsystem."""
    import control
    from control import flatsys

    m = sub.m
    ts = TIME_UNIT_S  # reachable_form fails in seconds (ω up to 1e5 rad/s): plan in ms
    A = np.zeros((2 * m, 2 * m))
    B = np.zeros((2 * m, 1))
    C = np.zeros((1, 2 * m))
    w, b = sub.omega * ts, sub.b * ts**2  # x'' + 2ζω x' + ω² x = b u in the time unit ts
    for k in range(m):
        A[2 * k, 2 * k + 1] = 1.0
        A[2 * k + 1, 2 * k] = -w[k] ** 2
        A[2 * k + 1, 2 * k + 1] = -2 * sub.zeta[k] * w[k]
        B[2 * k + 1, 0] = b[k]
        C[0, 2 * k] = sub.c[k]
    fs = flatsys.LinearFlatSystem(control.ss(A, B, C, 0))
    xf = np.zeros(2 * m)
    xf[0::2] = b / w**2 * delta_u
    # the flat output needs 2m derivatives at each end: 2*(2m+1) coefficients pin them
    basis = flatsys.BezierFamily(2 * (2 * m + 1), T / ts)
    traj = flatsys.point_to_point(fs, [0.0, T / ts], np.zeros(2 * m), 0.0, xf, delta_u, basis=basis)
    _, u = traj.eval(t_eval / ts)
    return np.asarray(u).reshape(-1)


def main() -> None:
    scanner = load_scanner(ROOT / "configs" / "scanner-sil.yaml")
    t0 = time.perf_counter()
    model = scanner.design_model()
    load_s = time.perf_counter() - t0
    base = load_job(ROOT / "configs" / "jobs" / "paper-raster.yaml")
    d = base.to_dict()
    d["scan"]["lines"] = 512
    job = parse_job(d)
    plan(job, scanner, model)  # warm-up (imports, first-touch)
    plan_s, tab = best(lambda: plan(job, scanner, model), 5)

    # one rest-to-rest x step of the paper raster, on the table's grid (u at t_n + Ts/2)
    m = job.planner.modes
    T = job.scan.transition_s
    rate = job.control.rate_hz
    Ts = 1.0 / rate
    n = int(round(T * rate)) + 1
    t = np.arange(n) * Ts
    t_eval = np.minimum(t + 0.5 * Ts, T)
    dx = job.scan.range[0] / (base.scan.lines - 1)

    def ours() -> np.ndarray:
        sub = axis_subsystem(model, "x", m, damped=True)
        ap = axis_plan(sub, residual=False)
        return step_voltage(ap, make_step(job.planner.step, job.planner.sigma, m), dx, T, t, 0.5 * Ts)

    sub = axis_subsystem(model, "x", m, damped=True)
    du = dx / sub.static_gain_full
    ours_s, u_ours = best(ours, 50)
    pc_s, u_pc = best(lambda: python_control_step(sub, du, T, t_eval), 10)

    # both must be rest-to-rest on the 3-mode subsystem: residual after the step (ZOH sim)
    from plant_sim.modal import ModalModel

    idx = sub.modes
    m3 = ModalModel(model.omega_rad_s[idx], model.b[idx], model.c[:, idx], model.zeta[idx],
                    tuple(model.axis[i] for i in idx))
    tail = np.full(int(0.01 * rate), du)

    def residual(u: np.ndarray) -> float:
        w = simulate(m3, np.column_stack([np.r_[u, tail], np.zeros(u.size + tail.size)]), Ts)[:, 0]
        return float(np.abs(w[u.size:] - m3.static_gain()[0, 0] * du).max() / dx)

    out = {
        "raster": {
            "lines": job.scan.lines,
            "rate_hz": rate,
            "samples": tab.samples,
            "duration_s": tab.duration_s,
            "plan_s": plan_s,
            "samples_per_s": tab.samples / plan_s,
            "target_s": 0.5,
            "model_load_s": load_s,
        },
        "x_step": {
            "modes": m,
            "transition_s": T,
            "grid_samples": n,
            "step_m": dx,
            "ours_s": ours_s,
            "python_control_s": pc_s,
            "speedup": pc_s / ours_s,
            "target_speedup": 10.0,
            "ours_step": f"{job.planner.step} (sigma {job.planner.sigma})",
            "python_control_basis": f"BezierFamily({2 * (2 * m + 1)})",
            "u_peak_v": {"ours": float(np.abs(u_ours).max()), "python_control": float(np.abs(u_pc).max())},
            "residual_over_step": {"ours": residual(u_ours), "python_control": residual(u_pc)},
            "python_control_version": __import__("control").__version__,
        },
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
