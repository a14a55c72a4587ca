"""The SIL plant process: a modal plant served over Zenoh (``plant-sim serve``).

The tube runs exactly as the in-process plant does (:class:`plant_sim.chain.PlantChain`: DAC,
amplifier, exact ZOH, seeded sensor noise, ADC), behind the wire format of
:mod:`plant_sim.sil.wire`:

- **lockstep**: every command carries its tick; the plant applies it for exactly one period and
  answers with the measurement of the next tick. A duplicated, stale or skipped tick, a command
  of another epoch, a malformed, non-finite or out-of-range one is refused with an error reply
  and changes nothing.
- **realtime**: the plant free-runs on the wall clock. Each accepted command is held from the
  moment it arrived until the next one arrives, as a DAC latches it, and the tube integrates
  the exact ZOH over those real intervals (:class:`plant_sim.sil.hold.HonestHold`); the sensor
  is sampled at the period boundaries ``t0 + k Ts`` and the newest sample is published, stamped
  with its tick (its time is ``t0 + tick Ts``, ``t0`` in the reset reply, ``perf_counter`` /
  CLOCK_MONOTONIC). How late each sample went out, and how many boundaries passed unpublished
  (overruns), is in the status (``timing``). A watchdog drives the outputs to zero when commands
  stop for ``watchdog_s`` and says so (stderr, an error reply, the status).

Either clock runs its per-tick exchange over Zenoh, or, when the driver names a shared-memory
segment in its reset (a driver on the same machine), over that segment (:mod:`plant_sim.sil.shm`):
the same checks, the same arithmetic, the same watchdog.

:class:`PlantCore` is the protocol without Zenoh (one lock, bytes in, bytes out);
:class:`PlantServer` wires it to a session: command subscriber, measurement publisher, control
queryable, ping echo, and the liveliness token (declared last, so a driver that sees it finds
everything else already declared).
"""

from __future__ import annotations

import json
import logging
import math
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
from plant_sim.sil import shm_fast, shm_rt
from plant_sim.sil.device_serve import declare_device
from plant_sim.sil.hold import HonestHold
from plant_sim.sil.session import open_session, session_config
from plant_sim.sil.shm import H, attach_segment
from plant_sim.sil.shm_serve import serve_shm
from plant_sim.sil.timing import TimingStats, boot_id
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

__all__ = ["NOISE_CHUNK", "ServeOptions", "PlantCore", "PlantServer", "serve"]

log = logging.getLogger(__name__)
BOOT_ID = boot_id()

NOISE_CHUNK = 1 << 16  # realtime: ticks of sensor noise drawn at a time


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
    fifo_priority: int | None = None  # realtime: SCHED_FIFO priority of the thread serving the shm link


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
        self.line: HonestHold | None = None
        self.segment = None  # the shared-memory segment of the per-tick exchange, if any
        self.link = "zenoh"
        self.rt_serve = None  # realtime over shm, compiled: the loop's arrays (status reads them)
        self._clear_motion()
        if not self.realtime:  # the compiled shm path loaded (or compiled) now, not at the first command
            shm_fast.warm()
        if self.realtime:  # the compiled exact ZOH loaded (or compiled) now, not at the first wake
            self.line.run_to(self.line.t0 + 1.5 * self.chain.Ts)
            self.chain.tick = 0
            self.line.restart(self.t0)
            shm_rt.warm(self)  # and the compiled realtime shm loop

    def _clear_motion(self) -> None:
        """No command held, no tick seen, watchdog and overrun count cleared (start, reset)."""
        self.held = (0.0, 0.0)
        self.last_cmd_tick = NO_TICK
        self.last_cmd_time = time.monotonic()
        self.watchdog_tripped = False
        self.overruns = 0
        self.t0 = time.perf_counter()
        self.published = 0  # realtime: the newest tick whose sample went out (tick 0: the reset's)
        self.timing = TimingStats(self.chain.Ts, self.chain.noise_ticks)
        if self.realtime:
            if self.line is None or self.line.chain.Ts != self.chain.Ts or self.line.chain is not self.chain:
                self.line = HonestHold(self.chain, self.t0)
            else:
                self.line.restart(self.t0)

    # -- control --------------------------------------------------------------------------------

    def reset(self, Ts: float | None = None, seed: int | None = None, ticks: int | None = None,
              shm: str | None = None) -> dict:
        """Tube at rest, tick 0, a new epoch; optionally a new period, seed and noise length, and
        the shared-memory segment ``shm`` for the per-tick exchange (else Zenoh)."""
        ch = self.chain
        if Ts is not None and Ts != ch.Ts:
            ch.set_period(Ts)
        ch.reseed(ch.seed if seed is None else seed)
        if ticks is not None:
            ch.prepare(ticks)
        ch.reset()
        self.epoch = self._next_epoch
        self._next_epoch = (self._next_epoch + 1) & 0xFFFFFFFF
        out: dict[str, Any] = {}
        self._drop_segment()
        if shm is not None:
            try:
                self.segment = attach_segment(shm)
                self.link = "shm"
                out["nonce"] = self.segment.q[H.NONCE]
            except (OSError, ValueError) as exc:  # another machine, user or namespace: Zenoh it is
                out["shm_error"] = f"cannot map shm segment {shm!r}: {exc}"
        self._clear_motion()
        wx, wy = ch.sample()
        out.update({"epoch": self.epoch, "tick": 0, "w": [wx, wy], "t0": self.t0, "link": self.link,
                    "status": self.status()})
        return out

    def _drop_segment(self) -> None:
        seg, self.segment, self.link = self.segment, None, "zenoh"
        if seg is not None:
            seg.close()

    def status(self) -> dict[str, Any]:
        rt = self.rt_serve
        if rt is not None and rt.inside:  # the compiled realtime loop's counts, as they are now
            rt.sync()
        ch = self.chain
        return {
            "name": self.opts.name, "clock": self.opts.clock, "Ts": ch.Ts, "rate_hz": 1.0 / ch.Ts,
            "seed": ch.seed, "epoch": self.epoch, "tick": ch.tick, "limit_v": self.limit_v,
            "sensor": asdict(self.opts.sensor), "dac": asdict(self.opts.dac),
            "model": {"n_modes": self.model.n_modes, "f1_hz": float(self.model.f_hz[0])},
            "noise_ticks": ch.noise_ticks, "commands": self.commands, "errors": self.errors,
            "last_error": self.last_error, "held_v": list(self.held), "watchdog_s": self.opts.watchdog_s,
            "watchdog_tripped": self.watchdog_tripped, "overruns": self.overruns,
            "link": self.link, "boot_id": BOOT_ID, "clock_s": time.perf_counter(), "t0": self.t0,
            "timing": self.timing.summary() if self.realtime else None,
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
                out = self.reset(req.get("Ts"), req.get("seed"), req.get("ticks"), req.get("shm"))
                log.info(f"reset: epoch {out['epoch']}, Ts {self.chain.Ts:g} s, seed {self.chain.seed}, "
                         f"{self.chain.noise_ticks} noise ticks, per tick over {self.link}"
                         + (f" ({out['shm_error']})" if "shm_error" in out else ""))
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
        code, text, t, wx, wy = self.accept(epoch, tick, ux, uy)
        if code:
            return encode_error(code, text, epoch, t)
        return None if self.realtime else encode_measurement(epoch, t, wx, wy)

    def accept(self, epoch: int, tick: int, ux: float, uy: float, now: float | None = None
               ) -> tuple[int, str, int, float, float]:
        """Check and apply one command (either link) → ``(code, reason, tick, wx, wy)``.

        ``code`` 0: applied (lockstep: ``wx, wy`` is the measurement of ``tick``, the next one;
        realtime: latched from ``now``, its arrival — ``perf_counter()`` when not given — and
        nothing to answer); else refused with ``reason``, nothing changed.
        """
        if now is None:
            now = time.perf_counter()  # realtime: the arrival, before the lock is taken
        nan = math.nan
        if not (math.isfinite(ux) and math.isfinite(uy)):
            why = f"non-finite command ({ux}, {uy}) V at tick {tick}"
            return self._refuse_t(Status.NON_FINITE, why, tick)
        lim = self.limit_v
        if not (-lim <= ux <= lim and -lim <= uy <= lim):
            why = f"command ({ux:g}, {uy:g}) V at tick {tick} is beyond the plant's range ±{lim:g} V"
            return self._refuse_t(Status.OUT_OF_RANGE, why + ": not applied", tick)
        with self.lock:
            if self.epoch is None:
                return self._refuse_t(Status.NOT_RESET, "plant not reset: send a ctl reset first", tick)
            if epoch != self.epoch:
                why = (f"command of epoch {epoch}, the plant is at epoch {self.epoch} "
                       "(reset by another client?)")
                return self._refuse_t(Status.WRONG_EPOCH, why, tick)
            if self.realtime:
                if self.rt_serve is not None and self.rt_serve.inside:  # two writers of one time line
                    why = ("the time line is this epoch's shm link's (the compiled loop serves it): "
                           "a command from elsewhere is not applied")
                    return self._refuse_t(Status.WRONG_EPOCH, why, tick)
                return self._hold(tick, ux, uy, now)
            k = self.chain.tick
            if tick != k:
                if tick == k - 1:
                    code, why = Status.DUPLICATE_TICK, f"tick {tick} was already applied"
                elif tick < k:
                    code, why = Status.STALE_TICK, f"tick {tick} is stale"
                else:
                    code, why = Status.SKIPPED_TICK, f"tick {tick} would skip ticks {k}..{tick - 1}"
                return self._refuse_t(code, f"{why}; the plant is at tick {k}: not applied", tick)
            self.chain.advance(ux, uy)
            self.commands += 1
            wx, wy = self.chain.sample()
            return 0, "", k + 1, wx, wy
        return 0, "", tick, nan, nan  # pragma: no cover - unreachable

    def _hold(self, tick: int, ux: float, uy: float, now: float) -> tuple[int, str, int, float, float]:
        """Realtime: integrate to the arrival ``now`` with the command held so far, then latch this one."""
        if tick <= self.last_cmd_tick:
            code = Status.DUPLICATE_TICK if tick == self.last_cmd_tick else Status.STALE_TICK
            return self._refuse_t(code, f"tick {tick} is not after the last command's tick "
                                        f"{self.last_cmd_tick}: not applied", tick)
        self._integrate(now)
        self.line.hold(ux, uy)
        self.held = (ux, uy)
        self.last_cmd_tick = tick
        self.last_cmd_time = time.monotonic()
        self.commands += 1
        if self.watchdog_tripped:
            self.watchdog_tripped = False
            log.info(f"commands resumed at tick {tick}")
        return 0, "", tick, math.nan, math.nan

    def _refuse_t(self, code: Status, reason: str, tick: int) -> tuple[int, str, int, float, float]:
        self._refused(f"refused {code.name}: {reason}")
        return int(code), reason, tick, math.nan, math.nan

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

    def _integrate(self, t: float) -> None:
        """Realtime: the honest time line to ``perf_counter`` time ``t`` (noise drawn ahead as needed)."""
        ch, line = self.chain, self.line
        k = int((t - line.t0) / ch.Ts) + 2
        if k >= ch.noise_ticks:
            ch.extend_noise(max(k - ch.noise_ticks, NOISE_CHUNK))
        line.run_to(t)

    def poll(self, now: float) -> tuple[bytes | None, tuple[int, float, float, float] | None]:
        """Realtime, under the lock: watchdog, then integrate to ``now``.

        Returns ``(watchdog message or None, (tick, wx, wy, sample time) of a new boundary's
        sample or None)``; a returned sample counts as published (its lateness is taken now).
        """
        if self.epoch is None:
            return None, None
        ch, line = self.chain, self.line
        msg = None
        if (self.last_cmd_tick != NO_TICK and not self.watchdog_tripped
                and time.monotonic() - self.last_cmd_time > self.opts.watchdog_s):
            self._integrate(now)
            self.watchdog_tripped = True
            was, self.held = self.held, (0.0, 0.0)
            line.hold(0.0, 0.0)
            text = (f"watchdog: no command for {self.opts.watchdog_s:g} s, outputs driven to zero "
                    f"(were {was[0]:g}, {was[1]:g} V) at tick {ch.tick}")
            log.info(text)
            self.last_error = text
            msg = encode_error(Status.WATCHDOG, text, self.epoch, ch.tick)
        self._integrate(now)
        k = ch.tick
        if k <= self.published:
            return msg, None
        skipped = k - self.published - 1
        self.published = k
        t_k = line.boundary_time(k)
        self.timing.published(time.perf_counter() - t_k, skipped)
        self.overruns = self.timing.overruns
        wx, wy = line.sample()
        return msg, (k, wx, wy, t_k)

    def run_until_now(self) -> list[bytes]:
        """Realtime over Zenoh: integrate up to the wall clock; the messages to publish."""
        with self.lock:
            msg, got = self.poll(time.perf_counter())
        out = [] if msg is None else [msg]
        if got is not None:
            out.append(encode_measurement(self.epoch, got[0], got[1], got[2]))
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
        self._shm_stop = threading.Event()
        self._shm_thread: threading.Thread | None = None

    def _start_shm(self, seg) -> None:
        self._shm_stop = stop = threading.Event()
        core = self.core

        def run() -> None:
            if core.realtime and self.opts.fifo_priority is not None:
                _fifo(self.opts.fifo_priority)
            try:
                serve_shm(core, seg, stop)
            finally:
                with core.lock:
                    if core.segment is seg:  # the driver closed: back to Zenoh (and its watchdog)
                        core._drop_segment()
                        log.info("shm link closed by the driver")

        self._shm_thread = threading.Thread(target=run, name=f"plant-{self.opts.name}-shm", daemon=True)
        self._shm_thread.start()

    def _stop_shm(self) -> None:
        t, self._shm_thread = self._shm_thread, None
        if t is not None:
            self._shm_stop.set()
            t.join(timeout=2.0)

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
            raw = payload.to_bytes() if payload is not None else None
            if raw and b'"reset"' in raw:
                self._stop_shm()  # the old exchange ends before the plant is reset
            ok, body = self.core.control(raw)
            if ok:
                query.reply(k.ctl, body)
                if self.core.segment is not None and self._shm_thread is None:
                    self._start_shm(self.core.segment)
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
            if core.segment is not None:  # the shm thread keeps the time line
                sleep(0.01)
                continue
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
        self._stop_shm()
        if self.core.segment is not None:
            self.core._drop_segment()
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


def _fifo(priority: int) -> None:
    """SCHED_FIFO at ``priority`` for the calling thread (Linux: the policy is per thread), where
    permitted; refused, the thread runs on as it was, and says so."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        log.info(f"shm link served at SCHED_FIFO priority {priority}")
    except (AttributeError, OSError) as exc:
        log.warning(f"--fifo-priority {priority}: not permitted here ({exc}); the shm link runs as before")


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
