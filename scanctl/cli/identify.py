"""``scanctl identify``: measure the tube through the driver and write a modal model file.

``--hysteresis`` measures the tube's hysteresis and creep instead (a hold and a slow triangle,
:mod:`scanctl.identify.hysteresis`) and writes the scanner's design model carrying them: the
feedforward of every job on a scanner with that design model is played through their inverse.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any

import numpy as np

from drivers.base import DriverError
from drivers.zenoh_driver import NoPlant
from plant_sim.files import save_npz
from plant_sim.schema import ConfigError, integer, number
from scanctl.config.scanner import default_configs_dir, load_scanner
from scanctl.runtime.backends import BACKENDS, driver_factory
from scanctl.runtime.hooks import RunStopped

log = logging.getLogger(__name__)

__all__ = ["add_identify_command", "cmd_identify", "summary"]


def summary(ident: Any, path: Path) -> dict[str, Any]:
    """The ``--json`` object: the identified modes, gains and coupling, the fit, the costs."""
    m = ident.fit.model
    g = m.static_gain()
    return {
        "f_hz": m.f_hz.tolist(),
        "zeta": m.zeta.tolist(),
        "axis": list(m.axis),
        "static_gain_m_per_v": {"x": float(g[0, 0]), "y": float(g[1, 1])},
        "coupling_db": {"x_to_y": float(20 * np.log10(abs(g[1, 0]) / abs(g[0, 0]))),
                        "y_to_x": float(20 * np.log10(abs(g[0, 1]) / abs(g[1, 1])))},
        "fit_error": ident.fit.fit_error,
        "misfit": ident.fit.misfit,
        "verdict": ident.verdict.as_dict() if ident.verdict is not None else None,
        "uncertainty": m.meta.get("uncertainty"),
        "forced": bool(m.meta.get("forced", False)),
        "bins": int(ident.frf.f_hz.size),
        "resolution_hz": float(ident.frf.f_hz[0]),
        "amplitude_v": ident.experiment.amplitude_v,
        "plant_time_s": ident.plant_time_s,
        "wall_s": ident.wall_s,
        "model_path": str(path),
        "frf_path": str(frf_path(path)),
    }


REFUSED = 2  # the model does not fit the measurement: nothing is written (as bad input)


def refuse(ident: Any, as_json: bool) -> int:
    """A model that fails the gate (:mod:`scanctl.identify.validate`): what failed and what to do,
    nothing written; exit ``REFUSED``."""
    v = ident.verdict
    reason = "; ".join(v.reasons) + (f"; {v.remedy}" if v.remedy else "")
    if as_json:
        print(json.dumps({"error": reason, "field": "identify", "verdict": v.as_dict()}))
    print(f"error: identify: the model is refused, nothing written: {reason} (--force writes it, marked)",
          file=sys.stderr)
    return REFUSED


def stopped(exc: Exception, as_json: bool) -> int:
    """The experiment did not run to its end, nothing written: exit 3 when no plant answered, 5 when the
    supervisor stopped it (or the sensor over-ranged), else 1 (faulted, cancelled, interrupted:
    ramped to 0 V); the JSON ``{"error", "field": "backend"}`` (and ``reason``, a stopped run's)."""
    out = {"error": str(exc), "field": "backend"}
    if isinstance(exc, RunStopped):
        out["reason"] = exc.outcome.reason
    if as_json:
        print(json.dumps(out))
    print(f"error: backend: {exc}", file=sys.stderr)
    if isinstance(exc, NoPlant):
        return 3  # no plant answered: a service error
    return 5 if isinstance(exc, RunStopped) and exc.supervised else 1


def frf_path(model_path: Path) -> Path:
    """The measured FRF is stored beside the model: ``<model>.frf.npz``."""
    return model_path.with_name(model_path.stem + ".frf.npz")


def cmd_identify(args: argparse.Namespace) -> int:
    from scanctl.identify.experiment import identify

    out = Path(args.output)
    if out.suffix != ".npz":
        raise ConfigError("-o", f"the model file must end in .npz, got {out.name}")
    if out.is_dir():
        raise ConfigError("-o", f"{out} is a folder, give a file name")
    if args.rrd:
        from scanctl.cli.run import writable_file

        writable_file(args.rrd, "--rrd")
    rate = args.rate_hz if args.rate_hz is not None else (5000.0 if args.hysteresis else 50000.0)
    rate = number(rate, "--rate-hz", lo=1e3, hi=1e7)  # a tube's modes need kHz sampling
    periods = args.periods if args.periods is not None else (2 if args.hysteresis else 4)
    periods = integer(periods, "--periods", lo=1, hi=100)
    settle = integer(args.settle_periods, "--settle-periods", lo=0, hi=100)
    amplitude = None if args.amplitude is None else number(args.amplitude, "--amplitude", lo=1e-9, hi=1e4)
    if args.hysteresis:
        options = hysteresis_options(args, periods)
    scanner = load_scanner(args.scanner or default_configs_dir() / "scanner-sil.yaml")
    factory = driver_factory(args.backend, scanner.backend_kind, endpoint=args.plant_endpoint,
                             zenoh_config=args.zenoh_config)
    if args.hysteresis:
        return cmd_identify_hysteresis(args, scanner, factory, rate, options, out)
    try:
        ident = identify(scanner, scanner.design_model(), factory, rate_hz=rate, clock=args.clock,
                         fit_late=args.force, periods=periods, settle_periods=settle, amplitude_v=amplitude)
    except (DriverError, RunStopped) as exc:  # nothing is written
        return stopped(exc, args.json)
    if not ident.verdict.ok and not args.force:
        return refuse(ident, args.json)
    if args.force and not ident.verdict.ok:
        ident.fit.model.meta["forced"] = True
    frf = ident.frf
    # the FRF first, then the model: a model file is only there when everything is
    arrays = {"f_hz": frf.f_hz, "H_re": frf.H.real, "H_im": frf.H.imag, "coherence": frf.coherence,
              "fit_error": np.array(ident.fit.fit_error)}
    if frf.sigma is not None:
        arrays["sigma"] = frf.sigma  # the standard deviation of each entry of H (m/V)
    save_npz(frf_path(out), arrays)
    ident.fit.model.save(out)
    s = summary(ident, out)
    if args.rrd:
        from scanctl.identify.view import save_view

        s["rrd_path"] = str(save_view(args.rrd, frf, ident.fit))
    if args.json:
        print(json.dumps(s))
        return 0
    print(f"identified {len(s['f_hz'])} modes of the tube behind {scanner.name} in {s['plant_time_s']:.2f} s "
          f"of plant time ({s['wall_s']:.1f} s wall), misfit {s['misfit']:.2f} x the noise"
          + (" (FORCED: it failed the gate)" if s["forced"] else ""))
    for f, z, a in zip(s["f_hz"], s["zeta"], s["axis"], strict=True):
        print(f"  {f:10.2f} Hz  zeta {z:.5f}  {a}")
    g = s["static_gain_m_per_v"]
    print(f"  static gain x {g['x'] * 1e6:.5f} µm/V, y {g['y'] * 1e6:.5f} µm/V; coupling x->y "
          f"{s['coupling_db']['x_to_y']:.1f} dB, y->x {s['coupling_db']['y_to_x']:.1f} dB")
    print(f"  model {out} (FRF and coherence in {frf_path(out)})")
    return 0


def hysteresis_options(args: argparse.Namespace, periods: int) -> dict[str, Any]:
    """The checked options of ``--hysteresis`` (``--periods`` counts triangle periods)."""
    return {"operators": integer(args.operators, "--operators", lo=2, hi=64),
            "triangle_hz": number(args.triangle_hz, "--triangle-hz", lo=0.05, hi=5.0),
            "hold_s": number(args.hold_s, "--hold-s", lo=0.5, hi=600.0),
            "periods": periods}


def hysteresis_summary(fit: Any, path: Path) -> dict[str, Any]:
    """The ``--json`` object of ``--hysteresis``: the operators per axis, the fit, the costs."""
    h, c = fit.model.hysteresis, fit.model.creep
    return {
        "hysteresis": {"thresholds_v": h.thresholds_v.tolist(), "weights": h.weights.tolist(),
                       "width": {"x": fit.width[0], "y": fit.width[1]}},
        "creep": {"tau_s": c.tau_s.tolist(), "fraction": c.fraction.tolist(),
                  "total": {"x": float(c.fraction[0].sum()), "y": float(c.fraction[1].sum())}},
        "fit_error": {"x": fit.fit_error[0], "y": fit.fit_error[1]},
        "amplitude_v": fit.amplitude_v,
        "plant_time_s": fit.plant_time_s,
        "wall_s": fit.wall_s,
        "model_path": str(path),
    }


def cmd_identify_hysteresis(args: argparse.Namespace, scanner: Any, factory: Any, rate: float,
                            options: dict[str, Any], out: Path) -> int:
    """``scanctl identify --hysteresis``: measure, fit, write the design model carrying the result."""
    from scanctl.identify.hysteresis import identify_hysteresis

    try:
        fit = identify_hysteresis(scanner, scanner.design_model(), factory, rate_hz=rate, clock=args.clock,
                                  **options)
    except (DriverError, RunStopped) as exc:  # nothing is written
        return stopped(exc, args.json)
    fit.model.save(out)
    s = hysteresis_summary(fit, out)
    if args.json:
        print(json.dumps(s))
        return 0
    print(f"identified the hysteresis and creep of the tube behind {scanner.name} in "
          f"{s['plant_time_s']:.1f} s of plant time ({s['wall_s']:.1f} s wall), ±{fit.amplitude_v:g} V")
    for a, ax in enumerate("xy"):
        print(f"  {ax}: loop width {100 * fit.width[a]:.2f} % of the range, creep "
              f"{100 * s['creep']['total'][ax]:.2f} %, fit error {100 * fit.fit_error[a]:.3f} %")
    print(f"  design model with them: {out} (use it as scanner.design_model)")
    return 0


def add_identify_command(sub: argparse._SubParsersAction) -> None:
    """The ``identify`` subcommand."""
    p = sub.add_parser("identify", help="measure the tube through the driver and fit a modal model")
    p.add_argument("--scanner", default=None, help="scanner YAML (default: the shipped scanner-sil.yaml)")
    p.add_argument("--backend", choices=sorted(BACKENDS), default=None,
                   help="zenoh: plant process (SIL); sim: in-process (default: the scanner's backend.kind)")
    p.add_argument("--plant-endpoint", help="zenoh: a plant already running at this endpoint")
    p.add_argument("--zenoh-config", help="zenoh: Zenoh json5 config (TLS, user/password, access control)")
    p.add_argument("-o", "--output", required=True, help="the model .npz to write")
    p.add_argument("--rate-hz", type=float, default=None,
                   help="sampling rate of the experiment (default 50 kHz; 5 kHz with --hysteresis)")
    p.add_argument("--periods", type=int, default=None,
                   help="multisine periods averaged per axis, default 4 (--hysteresis: triangle periods, "
                        "default 2)")
    p.add_argument("--settle-periods", type=int, default=2,
                   help="multisine periods dropped while the modes settle (default 2)")
    p.add_argument("--amplitude", type=float, default=None,
                   help="commanded volts per multisine bin (default: sized by the design model; at most "
                        "what the amplifier's range and slew allow)")
    p.add_argument("--force", action="store_true",
                   help="write a model that fails the gate (misfit above the noise, too wide intervals), "
                        "marked meta.forced")
    p.add_argument("--hysteresis", action="store_true",
                   help="measure hysteresis and creep (a hold and a slow full-range triangle per axis) and "
                        "write the design model carrying them")
    p.add_argument("--operators", type=int, default=12, help="--hysteresis: play operators per axis")
    p.add_argument("--triangle-hz", type=float, default=1.0, help="--hysteresis: triangle frequency")
    p.add_argument("--hold-s", type=float, default=10.0, help="--hysteresis: hold that shows the creep (s)")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--rrd", help="save a Rerun recording of the measured and fitted FRF here")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=cmd_identify)
