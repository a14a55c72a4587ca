"""``scanctl tune``: design PI + damping gains for a scanner from its design model."""

from __future__ import annotations

import argparse
import json

from .scanner import default_configs_dir, load_scanner
from .tuning import design_gains


def controller_yaml(d) -> str:
    s = d.settings
    lines = ["controller:", f"  kp: {s.kp:.6g}          # V/m", f"  ki: {s.ki:.6g}      # V/(m s)",
             f"  damping: {s.damping}"]
    if s.damping == "velocity":
        v = s.velocity
        lines += ["  velocity:", f"    gain: {v.gain:.6g}        # V s/m",
                  f"    cutoff_hz: {v.cutoff_hz:.6g}", f"    zeta: {v.zeta:.6g}"]
    elif s.damping == "ppf":
        p = s.ppf
        lines += ["  ppf:", f"    gain: {p.gain:.6g}        # V/m", f"    freq_hz: {p.freq_hz:.6g}",
                  f"    zeta: {p.zeta:.6g}"]
    return "\n".join(lines)


def cmd_tune(args: argparse.Namespace) -> int:
    sc = load_scanner(args.scanner)
    model = sc.design_model()
    d = design_gains(model, 1.0 / args.rate, args.damping, ms_max=args.ms_max)
    G0 = float(model.static_gain()[0, 0])
    if args.json:
        s = d.settings
        print(json.dumps({
            "controller": {"kp": s.kp, "ki": s.ki, "damping": s.damping,
                           "velocity": vars(s.velocity), "ppf": vars(s.ppf)},
            "kp_g0": s.kp * G0, "ki_g0_rad_s": s.ki * G0, "s_max": d.s_max,
            "s_band_mean": d.s_band, "s_low_mean": d.s_low, "spectral_radius": d.spectral_radius,
            "rate_hz": args.rate,
        }))
        return 0
    print(f"# gains for {sc.path.name} at {args.rate:g} Hz, designed on its design model only")
    print(f"# |S| max {d.s_max:.2f}; mean |S| around the first mode {d.s_band:.3f}, "
          f"below 100 Hz {d.s_low:.3f}; spectral radius {d.spectral_radius:.6f}")
    print(controller_yaml(d))
    return 0


def add_tune_command(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("tune", help="design PI + damping gains from the scanner's design model")
    p.add_argument("--scanner", default=str(default_configs_dir() / "scanner-sil.yaml"))
    p.add_argument("--rate", type=float, default=50000.0, help="control rate, Hz")
    p.add_argument("--damping", choices=("velocity", "ppf", "none"), default="velocity")
    p.add_argument("--ms-max", type=float, default=2.0, help="maximum sensitivity |S|_inf allowed")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_tune)
