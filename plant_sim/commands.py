"""``model build`` and ``model frf``: shared by the ``scanctl`` and ``plant-sim`` CLIs."""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np

from plant_sim.cache import build_cached, model_from
from plant_sim.fe.tube_config import load_tube_config
from plant_sim.modal import ModalModel
from plant_sim.progress import log_to_stderr

__all__ = ["coupling_db", "model_summary", "print_summary", "cmd_build", "frf_grid", "frf_table", "cmd_frf",
           "add_model_commands", "run_cli"]


def coupling_db(gain: np.ndarray) -> float:
    """``20 log10(|w_y/u_x| / |w_x/u_x|)``, floored at -400 dB for a perfectly symmetric tube."""
    ratio = abs(gain[1, 0]) / abs(gain[0, 0])
    return float(20 * np.log10(max(ratio, 1e-20)))


def model_summary(model: ModalModel, path: Path, cached: bool) -> dict[str, Any]:
    g_fe, g_mod = model.static_gain_fe, model.modal_static_gain()
    return {
        "f_hz": model.f_hz.tolist(),
        "axis": list(model.axis),
        "b": model.b.tolist(),
        "c": model.c.tolist(),
        "zeta": model.zeta.tolist(),
        "static_gain_m_per_v": {"x": float(g_fe[0, 0]), "y": float(g_fe[1, 1])},
        "static_gain_modal_m_per_v": {"x": float(g_mod[0, 0]), "y": float(g_mod[1, 1])},
        "coupling_db": {"static": coupling_db(g_fe), "static_modal": coupling_db(g_mod)},
        "dofs": model.meta.get("dofs"),
        "build_s": model.meta.get("build_s"),
        "config_hash": model.meta.get("config_hash"),
        "cached": cached,
        "model_path": str(path),
    }


def print_summary(s: dict[str, Any]) -> None:
    print(f"model {s['model_path']}  ({'cache hit' if s['cached'] else 'built'}, "
          f"{s['dofs']} DOFs, {s['build_s']:.1f} s to build)")
    print("  mode      f [Hz]  axis       b_x        b_y        c_x        c_y")
    for k, (f, a) in enumerate(zip(s["f_hz"], s["axis"], strict=True)):
        bx, by = s["b"][k]
        cx, cy = s["c"][0][k], s["c"][1][k]
        print(f"  {k + 1:4d} {f:11.1f}  {a:>4}  {bx:+.3e} {by:+.3e} {cx:+.3e} {cy:+.3e}")
    g, gm = s["static_gain_m_per_v"], s["static_gain_modal_m_per_v"]
    print(f"  static gain (full FE):   x {g['x'] * 1e6:.5f} µm/V   y {g['y'] * 1e6:.5f} µm/V")
    print(f"  static gain ({len(s['f_hz'])} modes):  x {gm['x'] * 1e6:.5f} µm/V   "
          f"y {gm['y'] * 1e6:.5f} µm/V  ({100 * gm['x'] / g['x']:.1f} % of FE)")
    print(f"  x->y coupling, static:   {s['coupling_db']['static']:.1f} dB")


def cmd_build(args: argparse.Namespace) -> int:
    cfg = load_tube_config(args.config)
    model, path, hit = build_cached(cfg)
    if args.output:
        out = Path(args.output)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(f".{out.name}.tmp")
        shutil.copyfile(path, tmp)
        tmp.replace(out)
        path = out
    s = model_summary(model, path, hit)
    if args.json:
        print(json.dumps(s))
    else:
        print_summary(s)
    return 0


def frf_grid(model: ModalModel, fmin: float, fmax: float, points: int) -> np.ndarray:
    """A log grid of ``points`` from ``fmin`` to ``fmax``, plus every resonance resolved.

    Around each mode ``f_k`` in range, 241 points over ``f_k (1 ± 6 ζ_k)`` (0.05 ζ apart: a peak
    of ``1/(2ζ)`` is missed by at most 0.03 %, a split pair inside the band included) and the
    damped peak ``f_k sqrt(1 - 2ζ_k²)`` itself; sorted, duplicates dropped.
    """
    parts = [np.geomspace(fmin, fmax, points)]
    x = np.linspace(-6.0, 6.0, 241)
    for fk, z in zip(model.f_hz, model.zeta, strict=True):
        zk = max(float(z), 1e-4)
        parts.append(fk * (1.0 + zk * x))
        parts.append(np.array([fk * np.sqrt(max(1.0 - 2.0 * zk * zk, 0.0))]))
    f = np.unique(np.concatenate(parts))
    return f[(f >= fmin) & (f <= fmax)]


def frf_table(model: ModalModel, fmin: float, fmax: float, points: int) -> dict[str, Any]:
    f = frf_grid(model, fmin, fmax, points)
    H = model.frf(f)
    out: dict[str, Any] = {"f_hz": f.tolist()}
    for name, (i, j) in {"x_to_x": (0, 0), "x_to_y": (1, 0)}.items():
        h = H[:, i, j]
        out[name] = {"mag_m_per_v": np.abs(h).tolist(),
                     "phase_deg": np.degrees(np.unwrap(np.angle(h))).tolist()}
    return out


def cmd_frf(args: argparse.Namespace) -> int:
    model = model_from(args.model)
    tab = frf_table(model, args.fmin, args.fmax, args.points)
    if args.csv:
        with open(args.csv, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["f_hz", "x_to_x_mag_m_per_v", "x_to_x_phase_deg",
                        "x_to_y_mag_m_per_v", "x_to_y_phase_deg"])
            w.writerows(zip(tab["f_hz"], tab["x_to_x"]["mag_m_per_v"], tab["x_to_x"]["phase_deg"],
                            tab["x_to_y"]["mag_m_per_v"], tab["x_to_y"]["phase_deg"], strict=True))
    if args.json:
        tab["model"] = str(args.model)
        print(json.dumps(tab))
        return 0
    mag = np.array(tab["x_to_x"]["mag_m_per_v"])
    cpl = np.array(tab["x_to_y"]["mag_m_per_v"])
    k = int(np.argmax(mag))
    print(f"FRF of {args.model}: {len(tab['f_hz'])} points ({args.points} log-spaced, the rest around the "
          f"resonances), {args.fmin:g} Hz to {args.fmax:g} Hz")
    print(f"  u_x->w_x at {tab['f_hz'][0]:.0f} Hz: {mag[0] * 1e6:.4f} µm/V;  "
          f"peak {mag[k] * 1e6:.2f} µm/V at {tab['f_hz'][k]:.1f} Hz")
    print(f"  u_x->w_y / u_x->w_x at {tab['f_hz'][0]:.0f} Hz: "
          f"{20 * np.log10(max(cpl[0] / mag[0], 1e-20)):.1f} dB")
    if args.csv:
        print(f"  table written to {args.csv}")
    return 0


def add_model_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("model", help="build and inspect FE-modal models of a tube")
    msub = p.add_subparsers(dest="model_cmd", required=True)
    b = msub.add_parser("build", help="build (or take from the cache) the modal model of a tube config")
    b.add_argument("config", help="tube config YAML")
    b.add_argument("-o", "--output", help="also write the model .npz here")
    b.add_argument("--json", action="store_true", help="print one JSON object")
    b.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    b.set_defaults(func=cmd_build)
    f = msub.add_parser("frf", help="frequency responses u_x->w_x and u_x->w_y (paper Fig. 4)")
    f.add_argument("model", help="model .npz or tube config .yaml")
    f.add_argument("--fmin", type=float, default=10.0)
    f.add_argument("--fmax", type=float, default=20000.0)
    f.add_argument("--points", type=int, default=400)
    f.add_argument("--csv", help="write the table as CSV here")
    f.add_argument("--json", action="store_true", help="print one JSON object")
    f.set_defaults(func=cmd_frf)


def run_cli(parser: argparse.ArgumentParser, argv: list[str] | None) -> int:
    """Parse, dispatch, and turn a config error into one clear line and exit code 2."""
    from plant_sim.schema import ConfigError, ServiceError

    args = parser.parse_args(argv)
    log_to_stderr(quiet=getattr(args, "quiet", False))
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        if getattr(args, "json", False):
            print(json.dumps({"error": exc.reason, "field": exc.field}))
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except ServiceError as exc:  # e.g. no daemon answered: one line, not a traceback
        if getattr(args, "json", False):
            print(json.dumps({"error": str(exc), "field": None}))
        print(f"error: {exc}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:  # Ctrl-C outside a loop (which ramps and reports by itself)
        if getattr(args, "json", False):
            print(json.dumps({"error": "interrupted (Ctrl-C)", "field": None, "reason": "interrupted"}))
        print("interrupted (Ctrl-C)", file=sys.stderr)
        return 1
    except MemoryError:  # a check let through more than the machine holds: one line, not a traceback
        what = getattr(args, "cmd", None) or "memory"
        print(f"error: {what}: out of memory: ask less of it (fewer lines, a lower rate, a coarser mesh)",
              file=sys.stderr)
        return 2
