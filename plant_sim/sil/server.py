"""The SIL plant process: a modal plant served over Zenoh (``plant-sim serve``).

The tube runs exactly as the in-process plant does (:class:`plant_sim.chain.PlantChain`: DAC,
amplifier, exact ZOH, seeded sensor noise, ADC), behind the wire format of
:mod:`plant_sim.sil.wire`:

- **lockstep**: every command carries its tick; the plant applies it for exactly one period and
  answers with the measurement of the next tick. A duplicated, stale or skipped tick, a command
  of another epoch, a malformed, non-finite or out-of-range one is refused with an error reply
  and changes nothing.
- **realtime**: the plant free-runs on the wall clock at its period, holding the last accepted
  command as a DAC would, and publishes one measurement per period. A watchdog drives the
  outputs to zero when commands stop for ``watchdog_s`` and says so (stderr, an error reply,
  the status).

:class:`PlantCore` is the protocol without Zenoh (one lock, bytes in, bytes out);
:class:`PlantServer` wires it to a session: command subscriber, measurement publisher, control
queryable, ping echo, and the liveliness token (declared last, so a driver that sees it finds
everything else already declared).
"""

from __future__ import annotations

import json
import logging
import os
import secrets
import signal
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from plant_sim.chain import DacSettings, PlantChain, SensorSettings
from plant_sim.modal import ModalModel
from plant_sim.progress import log_to_stderr
from plant_sim.schema import ConfigError
from plant_sim.sil.device_serve import declare_device
from plant_sim.sil.session import open_session, session_config
from plant_sim.sil.wire import (
    CLOCKS,
    NO_TICK,
    Status,
    WireError,
    ctl_error,
    decode_command,
    decode_ctl,
    encode_error,
    encode_measurement,
    plant_keys,
)

__all__ = ["NOISE_CHUNK", "MAX_CATCH_UP", "ServeOptions", "PlantCore", "PlantServer", "serve"]

log = logging.getLogger(__name__)

NOISE_CHUNK = 1 << 16  # realtime: ticks of sensor noise drawn at a time
MAX_CATCH_UP = 10_000  # realtime: at most this many periods integrated per wake-up


@dataclass(frozen=True)
class ServeOptions:
    """What ``plant-sim serve`` was asked for (SI units)."""

    name: str = "tube0"
    clock: str = "lockstep"
    Ts: float = 2e-5  # period until a reset sets another (s)
    limit_v: float = 150.0  # commands beyond ±limit_v are refused (V)
    sensor: SensorSettings = field(default_factory=SensorSettings)
    dac: DacSettings = field(default_factory=DacSettings)
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    zenoh_config: Path | None = None
    lease_ms: int | None = 1000
    watchdog_s: float = 0.1  # realtime: outputs to zero after this long without a command


class PlantCore:
    """The plant's side of the protocol: validate, apply, reply. No Zenoh, one lock.

    Parameters
    ----------
    model : the plant's modal model.
    opts : the serve options (clock, period, limits, converters).
    """

    def __init__(self, model: ModalModel, opts: ServeOptions):
        self.opts = opts
        self.model = model
        self.chain = PlantChain(model, opts.Ts, opts.limit_v, opts.sensor, opts.dac)
        self.limit_v = opts.limit_v
        self.realtime = opts.clock == "realtime"
        self.lock = threading.Lock()
        self.epoch: int | None = None
        self._next_epoch = secrets.randbits(32)  # a restarted plant never reuses a live epoch
        self.commands = 0
        self.errors = 0
        self.last_error: str | None = None
        self._last_said = 0.0
        self._quiet_errors = 0
        self._clear_motion()

    def _clear_motion(self) -> None:
        """No command held, no tick seen, watchdog and overrun count cleared (start, reset)."""
        self.held = (0.0, 0.0)
        self.last_cmd_tick = NO_TICK
        self.last_cmd_time = time.monotonic()
        self.watchdog_tripped = False
        self.overruns = 0
        self.t0 = time.perf_counter()

    # -- control --------------------------------------------------------------------------------

    def reset(self, Ts: float | None = None, seed: int | None = None, ticks: int | None = None) -> dict:
        """Tube at rest, tick 0, a new epoch; optionally a new period, seed and noise length."""
        ch = self.chain
        if Ts is not None and Ts != ch.Ts:
            ch.set_period(Ts)
        ch.reseed(ch.seed if seed is None else seed)
        if ticks is not None:
            ch.prepare(ticks)
        ch.reset()
        self.epoch = self._next_epoch
        self._next_epoch = (self._next_epoch + 1) & 0xFFFFFFFF
        self._clear_motion()
        wx, wy = ch.sample()
        return {"epoch": self.epoch, "tick": 0, "w": [wx, wy], "status": self.status()}

    def status(self) -> dict[str, Any]:
        ch = self.chain
        return {
            "name": self.opts.name, "clock": self.opts.clock, "Ts": ch.Ts, "rate_hz": 1.0 / ch.Ts,
            "seed": ch.seed, "epoch": self.epoch, "tick": ch.tick, "limit_v": self.limit_v,
            "sensor": asdict(self.opts.sensor), "dac": asdict(self.opts.dac),
            "model": {"n_modes": self.model.n_modes, "f1_hz": float(self.model.f_hz[0])},
            "noise_ticks": ch.noise_ticks, "commands": self.commands, "errors": self.errors,
            "last_error": self.last_error, "held_v": list(self.held), "watchdog_s": self.opts.watchdog_s,
            "watchdog_tripped": self.watchdog_tripped, "overruns": self.overruns,
        }

    def control(self, payload: bytes | None) -> tuple[bool, bytes]:
        """A control request → ``(ok, JSON reply)``; a refused one is ``(False, {error, field})``."""
        try:
            req = decode_ctl(payload)
            if req.get("clock", self.opts.clock) != self.opts.clock:
                raise ConfigError("ctl.clock", f"plant {self.opts.name!r} runs a {self.opts.clock} clock, "
                                               f"the request is for {req['clock']}")
        except ConfigError as exc:
            self._refused(f"control request refused: {exc}")
            return False, ctl_error(exc)
        with self.lock:
            if req["op"] == "reset":
                out = self.reset(req.get("Ts"), req.get("seed"), req.get("ticks"))
                log.info(f"reset: epoch {out['epoch']}, Ts {self.chain.Ts:g} s, seed {self.chain.seed}, "
                         f"{self.chain.noise_ticks} noise ticks")
            else:
                out = self.status()
        return True, json.dumps(out).encode()

    # -- commands -------------------------------------------------------------------------------

    def command(self, buf: bytes) -> bytes | None:
        """One command → its reply (lockstep: measurement or error; realtime: error or None)."""
        try:
            epoch, tick, ux, uy = decode_command(buf)
        except WireError as exc:
            return self._refuse(exc.code, exc.reason, exc.epoch, exc.tick)
        lim = self.limit_v
        if not (-lim <= ux <= lim and -lim <= uy <= lim):
            why = f"command ({ux:g}, {uy:g}) V at tick {tick} is beyond the plant's range ±{lim:g} V"
            return self._refuse(Status.OUT_OF_RANGE, why + ": not applied", epoch, tick)
        with self.lock:
            if self.epoch is None:
                return self._refuse(Status.NOT_RESET, "plant not reset: send a ctl reset first", epoch, tick)
            if epoch != self.epoch:
                why = (f"command of epoch {epoch}, the plant is at epoch {self.epoch} "
                       "(reset by another client?)")
                return self._refuse(Status.WRONG_EPOCH, why, epoch, tick)
            if self.realtime:
                return self._hold(epoch, tick, ux, uy)
            k = self.chain.tick
            if tick != k:
                if tick == k - 1:
                    code, why = Status.DUPLICATE_TICK, f"tick {tick} was already applied"
                elif tick < k:
                    code, why = Status.STALE_TICK, f"tick {tick} is stale"
                else:
                    code, why = Status.SKIPPED_TICK, f"tick {tick} would skip ticks {k}..{tick - 1}"
                return self._refuse(code, f"{why}; the plant is at tick {k}: not applied", epoch, tick)
            self.chain.advance(ux, uy)
            self.commands += 1
            wx, wy = self.chain.sample()
            return encode_measurement(epoch, k + 1, wx, wy)

    def _hold(self, epoch: int, tick: int, ux: float, uy: float) -> bytes | None:
        if tick <= self.last_cmd_tick:
            code = Status.DUPLICATE_TICK if tick == self.last_cmd_tick else Status.STALE_TICK
            return self._refuse(code, f"tick {tick} is not after the last command's tick "
                                      f"{self.last_cmd_tick}: not applied", epoch, tick)
        self.held = (ux, uy)
        self.last_cmd_tick = tick
        self.last_cmd_time = time.monotonic()
        self.commands += 1
        if self.watchdog_tripped:
            self.watchdog_tripped = False
            log.info(f"commands resumed at tick {tick}")
        return None

    def _refuse(self, code: Status, reason: str, epoch: int, tick: int) -> bytes:
        self._refused(f"refused {code.name}: {reason}")
        return encode_error(code, reason, epoch, tick)

    def _refused(self, msg: str) -> None:
        self.errors += 1
        self.last_error = msg
        now = time.monotonic()
        if now - self._last_said >= 1.0:  # at most one line a second, however fast the flood
            more = f" (+{self._quiet_errors} more)" if self._quiet_errors else ""
            log.info(msg + more)
            self._last_said, self._quiet_errors = now, 0
        else:
            self._quiet_errors += 1

    # -- realtime integration ---------------------------------------------------------------------

    def run_until_now(self) -> list[bytes]:
        """Realtime: integrate up to the wall clock with the held command; messages to publish."""
        out: list[bytes] = []
        with self.lock:
            if self.epoch is None:
                return out
            ch = self.chain
            now = time.monotonic()
            if (self.last_cmd_tick != NO_TICK and not self.watchdog_tripped
                    and now - self.last_cmd_time > self.opts.watchdog_s):
                self.watchdog_tripped = True
                was, self.held = self.held, (0.0, 0.0)
                msg = (f"watchdog: no command for {self.opts.watchdog_s:g} s, outputs driven to zero "
                       f"(were {was[0]:g}, {was[1]:g} V) at tick {ch.tick}")
                log.info(msg)
                self.last_error = msg
                out.append(encode_error(Status.WATCHDOG, msg, self.epoch, ch.tick))
            target = int((time.perf_counter() - self.t0) / ch.Ts)
            steps = target - ch.tick
            if steps <= 0:
                return out
            if steps > 1:
                self.overruns += steps - 1
            if steps > MAX_CATCH_UP:  # hopelessly behind: move the origin, do not spiral
                self.t0 += (steps - MAX_CATCH_UP) * ch.Ts
                steps = MAX_CATCH_UP
            if ch.tick + steps >= ch.noise_ticks:
                ch.extend_noise(max(steps, NOISE_CHUNK))
            ux, uy = self.held
            for _ in range(steps):
                ch.advance(ux, uy)
            wx, wy = ch.sample()
            out.append(encode_measurement(self.epoch, ch.tick, wx, wy))
        return out

    def next_deadline(self) -> float:
        """``perf_counter`` time of the next period boundary."""
        return self.t0 + (self.chain.tick + 1) * self.chain.Ts


class PlantServer:
    """A :class:`PlantCore` on a Zenoh session; :meth:`close` undeclares everything."""

    def __init__(self, model: ModalModel, opts: ServeOptions):
        if opts.clock not in CLOCKS:
            raise ConfigError("clock", f"must be one of {', '.join(CLOCKS)}, got {opts.clock!r}")
        self.opts = opts
        self.keys = plant_keys(opts.name)
        self.core = PlantCore(model, opts)
        self.session = None
        self._entities: list = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        import zenoh

        o, k = self.opts, self.keys
        cfg = session_config(listen=list(o.listen) or None, connect=o.connect, config_file=o.zenoh_config,
                             lease_ms=o.lease_ms)
        self.session = s = open_session(cfg, ", ".join(o.listen) or "the configured endpoints", "listen")
        qos = dict(priority=zenoh.Priority.REAL_TIME, express=True,
                   congestion_control=zenoh.CongestionControl.BLOCK)
        meas = s.declare_publisher(k.meas, **qos)
        pong = s.declare_publisher(k.pong, **qos)
        put, pong_put, handle = meas.put, pong.put, self.core.command

        def on_cmd(sample) -> None:
            reply = handle(sample.payload.to_bytes())
            if reply is not None:
                put(reply)

        def on_ping(sample) -> None:
            pong_put(sample.payload)

        def on_ctl(query) -> None:
            payload = query.payload
            ok, body = self.core.control(payload.to_bytes() if payload is not None else None)
            if ok:
                query.reply(k.ctl, body)
            else:
                query.reply_err(body)

        self._meas_put = put
        self._entities = [meas, pong, s.declare_subscriber(k.cmd, on_cmd),
                          s.declare_subscriber(k.ping, on_ping), s.declare_queryable(k.ctl, on_ctl)]
        if self.core.realtime:
            self._thread = threading.Thread(target=self._realtime, name=f"plant-{o.name}", daemon=True)
            self._thread.start()
        self._entities += declare_device(s, o.name, self.core.model, o)  # the emulated device, if any
        self._entities.append(s.liveliness().declare_token(k.alive))  # last: everything else is up

    def _realtime(self) -> None:
        core, put, stop = self.core, self._meas_put, self._stop
        perf, sleep = time.perf_counter, time.sleep
        while not stop.is_set():
            for msg in core.run_until_now():
                put(msg)
            if core.epoch is None:
                sleep(0.01)
                continue
            # sleep, never spin: a spinning thread holds the GIL the command callback needs; the
            # plant integrates to the wall clock anyway, so a late wake-up costs no accuracy
            wait = core.next_deadline() - perf()
            if wait > 0:
                sleep(wait)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        for e in reversed(self._entities):  # the token first: drivers learn at once
            try:
                e.undeclare()
            except Exception:  # noqa: BLE001 - closing anyway
                pass
        self._entities = []
        if self.session is not None:
            self.session.close()
            self.session = None


def serve(model: ModalModel, opts: ServeOptions, exit_with_parent: bool = False) -> int:
    """Serve until SIGTERM / SIGINT (or, with ``exit_with_parent``, until the parent is gone)."""
    log_to_stderr(fmt=f"plant-sim[{opts.name}]: %(message)s")

    stop = threading.Event()
    got: list[str] = []

    def on_signal(signum, _frame) -> None:
        got.append(signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    parent = os.getppid() if exit_with_parent else None
    server = PlantServer(model, opts)
    server.start()  # the session opens here, in this process: never before a fork
    try:
        k = server.keys
        log.info(f"ready: {opts.clock} plant {opts.name!r} ({model.n_modes} modes, first at "
            f"{model.f_hz[0]:.1f} Hz, Ts {opts.Ts:g} s, ±{opts.limit_v:g} V) on "
            f"{', '.join(opts.listen) or '-'}; keys {k.cmd} {k.meas} {k.ctl}, liveliness {k.alive}")
        while not stop.wait(0.2):
            if parent is not None and os.getppid() != parent:
                got.append("parent exited")
                break
    finally:
        server.close()
        c = server.core
        log.info(f"stopped ({', '.join(got) or 'closed'}): {c.commands} commands, {c.errors} refused")
    return 0
