"""``scanctl tune``: design gains for a scanner from its design model, to see and to store.

With ``--job``, the controller that job runs with ``gains: auto`` — the one gain design every run
uses (:func:`scanctl.feedback.auto.job_controller`: PI + resonators + shaping terms by sequential
LPs, a second or so, cached). ``--method search`` opts in to the PI + velocity + notch gains of
:func:`scanctl.feedback.robust_tuning.search_gains` instead (differential evolution, minutes).
Both are robust to a frequency error of ``±--uncertainty`` and never look at the plant model.
Without ``--job`` there is no job to design for: :func:`scanctl.feedback.tuning.generic_gains`
shapes ``|S|`` over generic bands. The printed YAML is a ``controller`` section of fixed gains.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

from plant_sim.schema import ConfigError, to_builtins
from scanctl.config.scanner import default_configs_dir, load_scanner
from scanctl.feedback.tuning import design_gains  # generic_gains, by the name tests patch here

log = logging.getLogger(__name__)

__all__ = ["add_tune_command"]


# what ``scanctl tune`` prints of a controller, in this order, with these comments (the blocks the
# damping law and the notch do not use are left out); the values are the settings' builtins
_SHOWN = {"kp": "          # V/m", "ki": "      # V/(m s)", "damping": ""}
_BLOCKS = {"velocity": {"gain": "        # V s/m", "cutoff_hz": "", "zeta": ""},
           "ppf": {"gain": "        # V/m", "freq_hz": "", "zeta": ""},
           "notch": {"freq_hz": "", "zeta_zero": "", "zeta_pole": ""}}
_NOTCH_COMMENT = "                  # band-stop on the damping path"
_TERM_KEYS = {"freq_hz": ".9g", "zeta": ".6g", "gain": ".9g", "phase_deg": ".9g"}
_JSON_KEYS = ("kp", "ki", "damping", "velocity", "ppf", "notch", "terms")


def _yaml_value(v, spec: str = ".6g") -> str:
    return format(v, spec) if isinstance(v, int | float) and not isinstance(v, bool) else str(v)


def controller_yaml(d) -> str:
    """The designed controller as a scanner file's ``controller`` section, for people (6
    significant digits, the terms' frequencies, gains and phases 9)."""
    b = to_builtins(d.settings)
    lines = ["controller:", *(f"  {k}: {_yaml_value(b[k])}{c}" for k, c in _SHOWN.items())]
    blocks = [b["damping"]] if b["damping"] in ("velocity", "ppf") else []
    if b["notch"]["freq_hz"] > 0 and b["damping"] != "none":
        blocks.append("notch")
    for name in blocks:
        lines.append(f"  {name}:" + (_NOTCH_COMMENT if name == "notch" else ""))
        lines += [f"    {k}: {_yaml_value(b[name][k])}{c}" for k, c in _BLOCKS[name].items()]
    if b["terms"]:
        lines += ["  terms:                  # c/(s - p) + conj: resonators (zeta 0) and shaping terms"]
        lines += ["    - {" + ", ".join(f"{k}: {_yaml_value(t[k], f)}" for k, f in _TERM_KEYS.items()) + "}"
                  for t in b["terms"]]
    return "\n".join(lines)


def settings_json(s) -> dict:
    """The controller's gains and blocks for ``--json`` (:func:`~plant_sim.schema.to_builtins`)."""
    b = to_builtins(s)
    return {k: b[k] for k in _JSON_KEYS}


def cmd_tune_auto(args: argparse.Namespace, sc, model, job, table) -> int:
    """``tune --job`` with the ``gains: auto`` design (the scanner's ``controller.auto`` unless the
    flags say otherwise)."""
    from dataclasses import replace

    from scanctl.config.controller import ControllerSettings
    from scanctl.feedback.auto import job_controller
    from scanctl.planning.planner import model_hash

    auto = sc.controller.auto
    for flag, key in (("ms_max", "ms_max"), ("uncertainty", "uncertainty"),
                      ("gain_uncertainty", "gain_uncertainty"), ("stability_range", "stability_range")):
        if getattr(args, flag) is not None:
            auto = replace(auto, **{key: getattr(args, flag)})
    from scanctl.feedback.uncertainty import resolve_auto

    auto = resolve_auto(auto, model)  # what the scanner and the flags left open: the design model's set
    if auto.stability_range < auto.uncertainty:
        raise ConfigError("--stability-range", f"must be at least the uncertainty ({auto.uncertainty:g}), "
                          f"got {auto.stability_range:g}")
    Ts = 1.0 / job.control.rate_hz
    loop_model = model.with_input_gain(sc.amp_gain)  # the loop commands the DAC, before the amplifier
    mode = "feedback" if job.control.mode == "feedback" else "2dof"
    request = ControllerSettings(gains="auto", auto=auto, antiwindup=sc.controller.antiwindup)
    s, d = job_controller(request, loop_model, Ts, table, mode, model_hash(model), sc.amp_gain,
                           cache=not args.no_cache)
    G0 = float(loop_model.static_gain()[0, 0])
    fam = d.predicted["family"]
    if args.json:
        print(json.dumps({
            "controller": settings_json(s), "kp_g0": s.kp * G0, "ki_g0_rad_s": s.ki * G0,
            "method": "auto",
            "s_max": d.s_max, "spectral_radius": d.spectral_radius, "rate_hz": job.control.rate_hz,
            "job": str(args.job), "mode": mode, "ms_max": auto.ms_max, "uncertainty": auto.uncertainty,
            "gain_uncertainty": auto.gain_uncertainty, "stability_range": auto.stability_range,
            "predicted_ratio": {"x": fam["x"], "y": fam["y"]}, "predicted_error_fraction": d.predicted,
            "harmonics_hz": d.harmonics, "design_s": d.design_s, "cached": d.cached, "key": d.key,
        }))
        return 0
    c = d.predicted["coupling"]
    how = "from the cache" if d.cached else f"designed in {d.design_s:.2f} s"
    print(f"# the gains: auto design for {sc.path.name}, job {Path(args.job).name}, at "
          f"{job.control.rate_hz:g} Hz ({how}); from the design model only,\n# |S| <= {auto.ms_max:g} with "
          f"every mode frequency ±{100 * auto.uncertainty:g} % and the static gain "
          f"±{100 * auto.gain_uncertainty:g} % (max {d.s_max:.2f}), stable over "
          f"±{100 * auto.stability_range:g} %")
    print(f"# predicted: the loop leaves {100 * fam['x']:.0f} % (x) and {100 * fam['y']:.0f} % (y) of the "
          f"feedforward's error at worst on that family, and {100 * c['x']:.0f} % / {100 * c['y']:.0f} % of "
          f"what an x-y coupling carries over; resonators at {', '.join(f'{h:g}' for h in d.harmonics)} Hz")
    print(controller_yaml(d))
    return 0


def _check_job_flags(args: argparse.Namespace) -> float:
    """The ``--job`` flags checked (a ``ConfigError`` naming the flag); returns the uncertainty the
    search uses when none is given (0.02)."""
    unc = 0.02 if args.uncertainty is None else args.uncertainty
    for name, v, lo, hi in (("--uncertainty", unc, 0.0, 0.2),
                            ("--stability-range", args.stability_range, unc, 0.5)):
        if v is not None and not lo < v <= hi:
            raise ConfigError(name, f"must be in ({lo:g}, {hi:g}], got {v:g}")
    if args.gain_uncertainty is not None and not 0.0 <= args.gain_uncertainty <= 0.2:
        raise ConfigError("--gain-uncertainty", f"must be in [0, 0.2], got {args.gain_uncertainty:g}")
    if args.ms_max is not None and not 1.2 <= args.ms_max <= 10.0:
        raise ConfigError("--ms-max", f"must be in [1.2, 10], got {args.ms_max:g}")
    for name, v in (("--maxiter", args.maxiter), ("--workers", args.workers)):
        if v < 1:
            raise ConfigError(name, f"must be at least 1, got {v}")
    return unc


def cmd_tune_job(args: argparse.Namespace, sc, model) -> int:
    from scanctl.config.job import load_job
    from scanctl.feedback.robust_tuning import search_gains
    from scanctl.planning.planner import plan

    unc = _check_job_flags(args)
    job = load_job(args.job)
    Ts = 1.0 / job.control.rate_hz
    table = plan(job, sc, model)
    if args.method == "auto":
        return cmd_tune_auto(args, sc, model, job, table)
    args.uncertainty = unc
    args.gain_uncertainty = 0.005 if args.gain_uncertainty is None else args.gain_uncertainty
    args.stability_range = 0.05 if args.stability_range is None else args.stability_range
    t0 = time.perf_counter()

    def progress(gen: int, best: float) -> None:
        log.info("generation %d/%d: best cost %.4f (%.0f s)", gen, args.maxiter, best,
                 time.perf_counter() - t0)

    loop_model = model.with_input_gain(sc.amp_gain)  # the loop commands the DAC, before the amplifier
    d = search_gains(loop_model, Ts, table.u_ff, table.w_ref, table.w_des, table.active,
                     args.damping, not args.no_notch, args.uncertainty, args.stability_range,
                     args.gain_uncertainty,
                     args.ms_max if args.ms_max is not None else 2.5, args.maxiter,
                     seed=args.seed, workers=args.workers, progress=progress,
                     start=None if args.fresh or sc.controller.is_auto else sc.controller)
    G0 = float(loop_model.static_gain()[0, 0])
    s = d.settings
    worst = d.ratios.max(axis=0)
    if args.json:
        print(json.dumps({
            "controller": settings_json(s), "kp_g0": s.kp * G0, "ki_g0_rad_s": s.ki * G0,
            "s_max": d.s_max, "cost": d.cost, "rate_hz": job.control.rate_hz, "job": str(args.job),
            "uncertainty": args.uncertainty, "gain_uncertainty": args.gain_uncertainty,
            "stability_range": args.stability_range,
            "predicted_ratio": {"x": float(worst[0]), "y": float(worst[1])},
            "generations": d.generations, "evaluations": d.evaluations, "seeded": d.seeded,
        }))
        return 0
    print(f"# gains for {sc.path.name}, job {Path(args.job).name}, at {job.control.rate_hz:g} Hz; "
          f"from the design model only,\n# robust to ±{100 * args.uncertainty:g} % on every mode "
          f"frequency and ±{100 * args.gain_uncertainty:g} % on the static gain "
          f"(stable over ±{100 * args.stability_range:g} %)")
    print(f"# predicted: the loop leaves {100 * worst[0]:.0f} % (x) and {100 * worst[1]:.0f} % (y) "
          f"of the feedforward's error at worst; |S| max {d.s_max:.2f}")
    if not d.seeded and not args.fresh:
        print("# (the scanner's present gains were outside the search box: searched from scratch)")
    print(controller_yaml(d))
    return 0


GENERIC_VERSION = 1  # of the generic design's cache entries: bump when design_gains changes


def terms_used(s) -> str:
    """The terms a controller section actually has, for people: ``P + I + velocity damping + notch``;
    a zero gain is no term (a design with ``kp: 0`` is I + damping, not PI)."""
    used = [name for name, on in (("P", s.kp > 0), ("I", s.ki > 0)) if on]
    if s.damping == "velocity" and s.velocity.gain > 0:
        used.append("velocity damping")
    elif s.damping == "ppf" and s.ppf.gain > 0:
        used.append("PPF damping")
    if s.notch.freq_hz > 0 and s.damping != "none":
        used.append("notch on the damping path")
    if s.terms:
        used.append(f"{len(s.terms)} resonator/shaping terms")
    out = " + ".join(used) or "no term at all"
    missing = [n for n, on in (("proportional (kp 0)", s.kp <= 0), ("integral (ki 0)", s.ki <= 0)) if on]
    return out + (f"; no {' and no '.join(missing)} term" if missing else "")


def _generic_design(sc, loop_model, model, args):
    """:func:`design_gains` for the scanner at ``--rate``, from ``$SCANCTL_CACHE/designs`` when it
    was designed before (the key: the design model's hash, rate, damping, |S| bound, amplifier
    gain); the minutes it takes otherwise show as a line on stderr every 10 s."""
    import hashlib
    import threading
    from types import SimpleNamespace

    from plant_sim.files import atomic_write
    from scanctl.config.controller import parse_controller
    from scanctl.feedback.auto import gains_dir
    from scanctl.planning.planner import model_hash

    ms_max = args.ms_max if args.ms_max is not None else 2.0
    blob = json.dumps({"model": model_hash(model), "rate_hz": args.rate, "damping": args.damping,
                       "ms_max": ms_max, "amp_gain": sc.amp_gain, "version": GENERIC_VERSION}, sort_keys=True)
    path = gains_dir() / f"generic-{hashlib.sha256(blob.encode()).hexdigest()[:16]}.json"
    if not args.no_cache and path.is_file():
        try:
            c = json.loads(path.read_text())
            d = SimpleNamespace(settings=parse_controller(c["controller"]), cached=True,
                                **{k: c[k] for k in ("s_max", "s_band", "s_low", "spectral_radius")})
            log.info("generic gains from the cache (%s)", path.name)
            return d
        except (OSError, ValueError, KeyError, TypeError, ConfigError) as exc:
            log.warning("design cache entry %s unreadable (%s): designing again", path, exc)
    done = threading.Event()
    t0 = time.perf_counter()

    def tick() -> None:
        while not done.wait(10.0):
            log.info("designing the gains at %g Hz (%s damping): %.0f s so far (minutes in all; cached "
                     "afterwards)", args.rate, args.damping, time.perf_counter() - t0)

    log.info("designing the gains at %g Hz on the design model (minutes; cached afterwards)", args.rate)
    threading.Thread(target=tick, name="tune-progress", daemon=True).start()
    try:
        d = design_gains(loop_model, 1.0 / args.rate, args.damping, ms_max=ms_max)
    finally:
        done.set()
    log.info("designed in %.0f s", time.perf_counter() - t0)
    if not args.no_cache:
        out = {"controller": settings_json(d.settings), "s_max": d.s_max, "s_band": d.s_band,
               "s_low": d.s_low, "spectral_radius": d.spectral_radius, "key": json.loads(blob)}
        atomic_write(path, lambda fh: fh.write(json.dumps(out, indent=1).encode()))
    d = SimpleNamespace(**vars(d), cached=False)
    return d


def cmd_tune(args: argparse.Namespace) -> int:
    sc = load_scanner(args.scanner)
    model = sc.design_model()
    if args.job is not None:
        return cmd_tune_job(args, sc, model)
    loop_model = model.with_input_gain(sc.amp_gain)
    d = _generic_design(sc, loop_model, model, args)
    G0 = float(loop_model.static_gain()[0, 0])
    if args.json:
        s = d.settings
        print(json.dumps({
            "controller": settings_json(s),
            "kp_g0": s.kp * G0, "ki_g0_rad_s": s.ki * G0, "s_max": d.s_max,
            "s_band_mean": d.s_band, "s_low_mean": d.s_low, "spectral_radius": d.spectral_radius,
            "rate_hz": args.rate, "terms_used": terms_used(s), "cached": d.cached,
        }))
        return 0
    print(f"# gains for {sc.path.name} at {args.rate:g} Hz, designed on its design model only"
          f"{' (from the cache)' if d.cached else ''}")
    print(f"# uses: {terms_used(d.settings)}")
    print(f"# |S| max {d.s_max:.2f}; mean |S| around the first mode {d.s_band:.3f}, "
          f"below 100 Hz {d.s_low:.3f}; spectral radius {d.spectral_radius:.6f}")
    print(controller_yaml(d))
    return 0


def add_tune_command(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("tune", help="design gains from the scanner's design model (with --job: the job's)")
    p.add_argument("--scanner", default=str(default_configs_dir() / "scanner-sil.yaml"))
    p.add_argument("--rate", type=float, default=50000.0,
                   help="control rate, Hz (with --job: the job's rate)")
    p.add_argument("--damping", choices=("velocity", "ppf", "none"), default="velocity")
    p.add_argument("--ms-max", type=float, default=None,
                   help="maximum sensitivity |S|_inf allowed (default 2; 2.5 with --job)")
    p.add_argument("--job", default=None,
                   help="design for this job's planned tables, robust to --uncertainty")
    p.add_argument("--method", choices=("auto", "search"), default="auto",
                   help="with --job: auto (the default): the gains: auto design every run uses (seconds, "
                        "cached); search: opt in to PI + velocity + notch by differential evolution "
                        "(minutes)")
    p.add_argument("--uncertainty", type=float, default=None,
                   help="with --job: relative mode-frequency error designed for (default: the scanner's "
                        "controller.auto, else 0.02)")
    p.add_argument("--gain-uncertainty", type=float, default=None,
                   help="with --job: relative static-gain error designed for (default 0.005)")
    p.add_argument("--stability-range", type=float, default=None,
                   help="with --job: stay stable for frequency errors up to this (default 0.05)")
    p.add_argument("--no-cache", action="store_true",
                   help="without --job, or with --job --method auto: design afresh, and store nothing")
    p.add_argument("--no-notch", action="store_true",
                   help="with --method search: no notch on the damping path")
    p.add_argument("--maxiter", type=int, default=60, help="with --method search: generations of the search")
    p.add_argument("--seed", type=int, default=2, help="with --method search: seed of the search")
    p.add_argument("--workers", type=int, default=1, help="with --method search: processes for the search")
    p.add_argument("--fresh", action="store_true",
                   help="with --method search: do not start the search from the scanner's present gains")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_tune)
