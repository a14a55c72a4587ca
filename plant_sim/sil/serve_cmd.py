"""``plant-sim serve``: the SIL plant process on Zenoh.

Settings come from the flags, or with ``--scanner`` from a scanner config (plant model,
amplifier range, ``sensor``, ``dac``, ``backend.name`` / ``lease_ms`` / ``zenoh_config``); a
flag given explicitly wins over the scanner config.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from plant_sim.chain import DacSettings, SensorSettings, parse_dac, parse_sensor
from plant_sim.schema import ConfigError, integer, mapping, number, read_yaml
from plant_sim.sil.link import ZenohSettings, parse_backend, parse_endpoint, zenoh_config_path
from plant_sim.sil.wire import CLOCKS, plant_keys

__all__ = ["options_from", "cmd_serve", "add_serve_command", "add_arguments", "main"]


def _scanner_defaults(path: str) -> dict:
    """The plant's part of a scanner config: plant model, range, sensor, DAC and backend.

    Only these sections are read (and checked); the controller's are ``scanctl``'s business.
    """
    raw = mapping(read_yaml(path, "scanner config"), "")
    base = Path(path).resolve().parent
    sc = mapping(raw.get("scanner", {}), "scanner")
    plant = sc.get("plant_model")
    if plant is None:
        raise ConfigError("scanner.plant_model", f"{path} names no plant model to serve")
    if not isinstance(plant, str) or not plant:
        raise ConfigError("scanner.plant_model", f"must be a file name, got {plant!r}")
    model = Path(plant) if Path(plant).is_absolute() else base / plant
    amp = mapping(raw.get("amplifier", {}), "amplifier")
    limit = number(amp.get("limit_v", 150.0), "amplifier.limit_v", lo=0.0, lo_open=True)
    _, backend = parse_backend(raw.get("backend"), base)
    dac = parse_dac(raw.get("dac"))
    # the amplifier's range is at the tube; the plant takes the commands in front of it
    return {"model": str(model.resolve()), "limit_v": limit / dac.amp_gain,
            "sensor": parse_sensor(raw.get("sensor")), "dac": dac,
            "name": backend.name, "lease_ms": backend.lease_ms, "zenoh_config": backend.zenoh_config}


def options_from(args: argparse.Namespace):
    """(model source, :class:`ServeOptions`) from the parsed flags."""
    from plant_sim.sil.server import ServeOptions

    base = _scanner_defaults(args.scanner) if args.scanner else {}
    zs = ZenohSettings()
    s0, d0 = base.get("sensor", SensorSettings()), base.get("dac", DacSettings())

    def pick(flag: str, default):
        value = getattr(args, flag)
        return default if value is None else value

    model = pick("model", base.get("model"))
    if model is None:
        raise ConfigError("--model", "give the plant model (.npz or tube .yaml), or --scanner")
    if not args.listen:
        raise ConfigError("--listen", "give at least one endpoint to listen on, e.g. tcp/127.0.0.1:7447")
    name = pick("name", base.get("name", zs.name))
    plant_keys(name)
    lease = pick("lease_ms", base.get("lease_ms", zs.lease_ms))
    lease = None if lease in (None, 0) else integer(lease, "--lease-ms", lo=100)
    zc = pick("zenoh_config", base.get("zenoh_config"))
    sensor = SensorSettings(
        noise_m=number(pick("noise_m", s0.noise_m), "--noise-m", lo=0.0),
        adc_bits=integer(pick("adc_bits", s0.adc_bits), "--adc-bits", lo=0, hi=32),
        adc_range_m=number(pick("adc_range_m", s0.adc_range_m), "--adc-range-m", lo=0.0, lo_open=True),
        seed=integer(pick("seed", s0.seed), "--seed", lo=0),
    )
    dac = DacSettings(bits=integer(pick("dac_bits", d0.bits), "--dac-bits", lo=0, hi=32),
                      amp_gain=number(pick("amp_gain", d0.amp_gain), "--amp-gain", lo=0.0, lo_open=True))
    rate = number(args.rate_hz, "--rate-hz", lo=1.0, hi=1e7)
    opts = ServeOptions(
        name=name, clock=args.clock, Ts=1.0 / rate,
        limit_v=number(pick("limit_v", base.get("limit_v", 150.0)), "--limit-v", lo=0.0, lo_open=True),
        sensor=sensor, dac=dac,
        listen=tuple(parse_endpoint(e, "--listen") for e in args.listen),
        connect=tuple(parse_endpoint(e, "--connect") for e in args.connect or ()),
        zenoh_config=None if zc is None else zenoh_config_path(zc, "--zenoh-config"),
        lease_ms=lease,
        watchdog_s=number(args.watchdog_s, "--watchdog-s", lo=1e-4, hi=60.0),
        fifo_priority=None if args.fifo_priority is None else integer(args.fifo_priority, "--fifo-priority",
                                                                       lo=1, hi=99),
    )
    return model, opts


def cmd_serve(args: argparse.Namespace) -> int:
    from plant_sim.sil.server import serve

    model_source, opts = options_from(args)
    path = Path(model_source)
    if path.suffix == ".npz":
        from plant_sim.modal import load_model  # no FE imports for a built model: a faster start

        model = load_model(path)
    else:
        from plant_sim.cache import model_from

        model = model_from(path)
    return serve(model, opts, exit_with_parent=args.exit_with_parent)


def add_serve_command(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="serve a simulated tube over Zenoh (the SIL plant process)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", help="plant model: .npz, or a tube config .yaml (built / cached)")
    p.add_argument("--scanner", help="take model, range, sensor, dac, backend settings from a scanner config")
    p.add_argument("--listen", action="append", help="endpoint to listen on, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--connect", action="append", help="also connect to this endpoint (repeatable)")
    p.add_argument("--name", help="plant name: keys scanctl/plant/<name>/... (default tube0)")
    p.add_argument("--clock", choices=CLOCKS, default="lockstep")
    p.add_argument("--zenoh-config", help="Zenoh json5 config file (TLS, user/password, access control)")
    p.add_argument("--rate-hz", type=float, default=50000.0,
                   help="integration rate until a driver's reset sets the period (default 50000)")
    p.add_argument("--limit-v", type=float, help="amplifier range ±V; commands beyond it are refused (150)")
    p.add_argument("--seed", type=int, help="sensor noise seed until a reset sets one (0)")
    p.add_argument("--noise-m", type=float, help="RMS sensor noise, m (0)")
    p.add_argument("--adc-bits", type=int, help="ADC bits, 0: no quantisation (0)")
    p.add_argument("--adc-range-m", type=float, help="ADC full scale ±m (50e-6)")
    p.add_argument("--dac-bits", type=int, help="DAC bits over ±limit, 0: no quantisation (0)")
    p.add_argument("--amp-gain", type=float, help="tube volts per commanded volt (1)")
    p.add_argument("--lease-ms", type=int, help="Zenoh link lease, ms; 0 keeps the config file's (1000)")
    p.add_argument("--watchdog-s", type=float, default=0.1,
                   help="realtime: outputs to zero after this long without a command (0.1)")
    p.add_argument("--fifo-priority", type=int,
                   help="realtime: SCHED_FIFO priority (1-99) of the shm link's thread, where permitted")
    p.add_argument("--exit-with-parent", action="store_true", help="exit when the parent process is gone")
    p.set_defaults(func=cmd_serve)


def main(argv: list[str] | None = None) -> int:
    """``python -m plant_sim.sil.serve_cmd``: ``plant-sim serve`` without the model-building imports."""
    import sys

    p = argparse.ArgumentParser(prog="plant-sim serve", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        return cmd_serve(args)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
