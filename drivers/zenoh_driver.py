"""The Zenoh SIL driver: the plant is another process, reached as an instrument would be.

Lockstep, one exchange per tick: ``write(n, u)`` publishes the command of tick ``n``; the plant
applies it for one period and publishes the measurement of tick ``n + 1``, which ``read(n + 1)``
waits for in a blocking ``recv`` (as cheap as a wait in zenoh-python gets: no Python callback,
no thread hand-off). ``recv`` has no timeout, so the two things that must end a wait put a
wake-up, session-local, on the driver's own measurement key: the liveliness callback when the
plant's token disappears (:class:`DriverFault`), and a watchdog thread when a reply is later
than ``reply_timeout_s`` (:class:`DriverTimeout`). Every wait is bounded; nothing hangs.

Realtime: ``write`` publishes, ``read`` takes the latest measurement of the free-running plant
from a ring buffer, without waiting, and sets :attr:`sample_time_s` to the time it was sampled:
``t0 + tick Ts`` on the plant's clock (``t0`` from the reset reply), which is this process's
``perf_counter`` when the plant runs on this machine (same boot id: one CLOCK_MONOTONIC). For a
plant on another machine the offset between the two clocks is estimated at open from status
queries (the one with the shortest round trip; error at most half of it) and added.

Shared memory (``backend.link``): on ``auto`` (the default) or ``shm`` the driver makes a segment
and names it in the reset; a plant that maps it (the same machine, user and /dev/shm) answers
with the segment's nonce, and from then on the per tick goes through it (:mod:`drivers.shm_link`)
— the same tick checks, the same numbers — while liveliness, reset and status stay on Zenoh.
``auto`` falls back to Zenoh when the plant cannot map it; ``shm`` is then a fault.

At close, a realtime driver asks the plant for its own timing (lateness, overruns) and keeps it
in :attr:`plant_timing` for the run's metrics.

A killed plant's token disappears within milliseconds (its link closes); a frozen one's after
the plant's lease (``transport/link/tx/lease``, 1000 ms for the plants here). Wire format and
key expressions: :mod:`plant_sim.sil.wire`; settings: :mod:`plant_sim.sil.link`.
"""

from __future__ import annotations

import atexit
import json
import math
import threading
import time
import weakref

import numpy as np

from drivers.base import Channel, ChannelInfo, Driver, DriverFault, DriverTimeout
from drivers.shm_link import ShmLink
from plant_sim.schema import ConfigError, choice
from plant_sim.sil.link import ZenohSettings
from plant_sim.sil.session import open_session, session_config
from plant_sim.sil.shm import shm_available
from plant_sim.sil.timing import boot_id
from plant_sim.sil.wire import (
    CLOCKS,
    COMMAND,
    KIND_COMMAND,
    KIND_MEASUREMENT,
    MAGIC,
    MEASUREMENT,
    VERSION,
    Status,
    WireError,
    decode_reply,
    encode_ctl,
    encode_error,
    plant_keys,
    status_name,
)

__all__ = ["ZenohDriver"]

_pack = COMMAND.pack
_unpack = MEASUREMENT.unpack
_MEAS_SIZE = MEASUREMENT.size
_open_drivers: weakref.WeakSet = weakref.WeakSet()


@atexit.register
def _close_all() -> None:  # a session left open can hang the interpreter's exit
    for d in list(_open_drivers):
        d.close()



class NoPlant(DriverTimeout):
    """No plant answered at the endpoint before the connect timeout: nothing ran (a service
    that did not answer: the command lines exit 3)."""


REALTIME_SLACK_S = 2.0  # realtime: plant time drawn ahead for the time between its reset and the run
REALTIME_SLACK_TICKS = 1 << 20  # ... at most (16 MB of noise)


class ZenohDriver(Driver):
    """A plant process on Zenoh behind the driver interface.

    Parameters
    ----------
    settings : endpoint, plant name, config file, timeouts, lease.
    Ts : the period (s), sent to the plant at every reset.
    limit_v : output range ±limit_v (V); the plant refuses anything beyond its own.
    seed : sensor noise seed, sent to the plant at every reset.
    clock : ``lockstep`` or ``realtime``; must be the plant's.
    amp_gain, adc_range_m : channel metadata (the plant applies its own).
    launcher : an :class:`drivers.zenoh_embedded.EmbeddedPlant` to start at :meth:`open` and end
        at :meth:`close` (the embedded default); its endpoint replaces ``settings.endpoint``.
    """

    def __init__(self, settings: ZenohSettings, Ts: float, limit_v: float, *, seed: int = 0,
                 clock: str = "lockstep", amp_gain: float = 1.0, adc_range_m: float = 50e-6,
                 launcher=None):
        super().__init__(limit_v)
        if settings.endpoint is None and launcher is None:
            raise ConfigError("backend.endpoint", "no plant endpoint and no embedded plant to start")
        self.settings = settings
        self.keys = plant_keys(settings.name)
        self.Ts = float(Ts)
        self.seed = int(seed)
        self.clock = choice(clock, "loop.clock", CLOCKS)
        self.launcher = launcher
        self.endpoint = settings.endpoint
        self.info = ChannelInfo(
            outputs=(Channel("u_x", "V", limit_v, amp_gain), Channel("u_y", "V", limit_v, amp_gain)),
            inputs=(Channel("w_x", "m", adc_range_m), Channel("w_y", "m", adc_range_m)),
        )
        self.epoch = 0
        self.plant_status: dict = {}
        self._ticks: int | None = None
        self._session = None
        self._entities: list = []
        self._alive = threading.Event()
        self._lost: str | None = None
        self._have_tick = -1
        self._have = (math.nan, math.nan)
        self._waiting: int | None = None  # lockstep: the tick a read waits for, and since when
        self._wait_t0 = 0.0
        self._stop = threading.Event()
        self._watchdog: threading.Thread | None = None
        self._latest_t = 0.0  # realtime: monotonic time of the latest measurement
        self._rt_error: str | None = None
        self.sample_time_s: float | None = None  # realtime: perf_counter time of the last read's sample
        self.link = "zenoh"  # the per-tick exchange in use: zenoh | shm
        self.shm: ShmLink | None = None
        self.plant_timing: dict | None = None  # realtime: the plant's own lateness and overruns
        self._t0 = 0.0  # realtime: the plant's tick-0 time, on our clock
        self.clock_offset_s = 0.0  # our perf_counter minus the plant's (0 on one machine)

    @property
    def where(self) -> str:
        return f"plant {self.settings.name!r} at {self.endpoint}"

    def prepare(self, ticks: int) -> None:
        """The job length: the plant draws its sensor noise for ``ticks`` ticks at the reset."""
        self._ticks = int(ticks)

    # -- lifecycle ------------------------------------------------------------------------------

    def open(self) -> None:
        import zenoh

        s, k = self.settings, self.keys
        self._stop.clear()
        self._alive.clear()
        self._lost = self._rt_error = None
        try:
            if self.launcher is not None:
                self.endpoint = self.launcher.start()  # before our session: never fork with one open
            cfg = session_config(connect=[self.endpoint], config_file=s.zenoh_config, lease_ms=s.lease_ms)
            self._session = session = open_session(cfg, self.endpoint)
            _open_drivers.add(self)
            qos = dict(priority=zenoh.Priority.REAL_TIME, express=True,
                       congestion_control=zenoh.CongestionControl.BLOCK)
            pub = session.declare_publisher(k.cmd, **qos)
            if self.clock == "lockstep":
                meas = session.declare_subscriber(k.meas)  # FIFO: every reply, in order
                self._recv = meas.recv
            else:
                meas = session.declare_subscriber(k.meas, zenoh.handlers.RingChannel(64))  # the latest
                self._try_recv = meas.try_recv
            self._entities = [pub, meas,
                              session.liveliness().declare_subscriber(k.alive, self._on_alive, history=True)]
            self._put = pub.put
            self._local = zenoh.Locality.SESSION_LOCAL
            self._wait_alive()
            self._reset()
            if self.clock == "realtime":
                if self.shm is not None:
                    self.shm.ping(4)  # the plant's shm thread may still be starting: not a round trip
                self.round_trip_s = (self.shm.ping() if self.shm is not None
                                     else self._measure_round_trip(session, qos))
                # a realtime tick reads what the plant measured after the last command: its data
                # are a round trip old, and the loop check assumes at most a period
                self.min_period_s = float(np.percentile(self.round_trip_s, 90))
            if self.clock == "lockstep":
                self._watchdog = threading.Thread(target=self._watch, daemon=True, name=f"driver-{s.name}")
                self._watchdog.start()
        except BaseException:
            self.close()
            raise
        super().open()

    def _measure_round_trip(self, session, qos: dict, n: int = 40) -> np.ndarray:
        """Round trips (s) of ``n`` raw pings to the plant's echo (``ping`` → ``pong``), as the
        commands and measurements travel; a plant that does not echo within the reply timeout
        is a :class:`DriverTimeout`."""
        k = self.keys
        got = threading.Event()
        pub = session.declare_publisher(k.ping, **qos)
        sub = session.declare_subscriber(k.pong, lambda _sample: got.set())
        try:
            out = np.empty(n)
            payload = bytes(32)
            perf = time.perf_counter
            for i in range(n):
                got.clear()
                t0 = perf()
                pub.put(payload)
                if not got.wait(self.settings.reply_timeout_s):
                    raise DriverTimeout(f"{self.where}: no echo of ping {i} within "
                                        f"{self.settings.reply_timeout_s:g} s")
                out[i] = perf() - t0
            return out
        finally:
            for e in (sub, pub):
                try:
                    e.undeclare()
                except Exception:  # noqa: BLE001
                    pass

    def _wake(self, code: Status, tick: int, text: str) -> None:
        """End a blocking ``recv``: a message to ourselves on our measurement key."""
        session = self._session
        if session is not None:
            try:
                session.put(self.keys.meas, encode_error(code, text, self.epoch, tick),
                            allowed_destination=self._local)
            except Exception:  # noqa: BLE001 - closing; nobody waits any more
                pass

    def _on_alive(self, sample) -> None:
        import zenoh

        if sample.kind == zenoh.SampleKind.PUT:
            self._alive.set()
        elif self._alive.is_set() and self._lost is None:
            self._lost = (f"{self.where} lost: its liveliness token {self.keys.alive} disappeared "
                          f"(process killed, or frozen past its lease)")
            self._wake(Status.DRIVER_LOST, -1, self._lost)

    def _watch(self) -> None:
        """Wake a read that waits longer than the reply timeout (checked every ~timeout/5)."""
        timeout = self.settings.reply_timeout_s
        poll = min(max(timeout / 5, 0.005), 0.1)
        woken = None
        while not self._stop.wait(poll):
            tick = self._waiting
            if tick is not None and tick != woken and time.monotonic() - self._wait_t0 > timeout:
                woken = tick
                self._wake(Status.DRIVER_TIMEOUT, tick, "reply timeout")

    def _wait_alive(self) -> None:
        deadline = time.monotonic() + self.settings.connect_timeout_s
        while not self._alive.wait(0.02):
            if self.launcher is not None and self.launcher.poll() is not None:
                raise DriverFault(f"{self.where} exited before serving: {self.launcher.tail()}")
            if time.monotonic() > deadline:
                raise NoPlant(f"no {self.where}: its liveliness token {self.keys.alive} did not appear "
                              f"within {self.settings.connect_timeout_s:g} s")

    def _reset(self) -> None:
        fields = {"Ts": self.Ts, "seed": self.seed, "clock": self.clock}
        if self._ticks is not None:
            # a realtime plant's ticks run from its reset, not from the loop's first: the noise of
            # the time in between (opening, arming) drawn as well, so that the plant never stops
            # mid-run to draw more (a millisecond out of its compiled loop)
            slack = min(int(REALTIME_SLACK_S / self.Ts), REALTIME_SLACK_TICKS)
            fields["ticks"] = self._ticks + (slack if self.clock == "realtime" else 0)
        want = getattr(self.settings, "link", "auto")
        if self.shm is not None:
            self.shm.close()
            self.shm = None
        if want != "zenoh" and shm_available():
            self.shm = ShmLink(self.where, self.settings.reply_timeout_s, self._why_lost)
            fields["shm"] = self.shm.name
        try:
            rep = self.control("reset", **fields)
            self.epoch = int(rep["epoch"])
            self.plant_status = rep["status"]
            self._take_link(rep, want)
        except BaseException:
            if self.shm is not None:
                self.shm.close()
                self.shm = None
            raise
        wx, wy = rep["w"]
        self._have_tick, self._have = 0, (float(wx), float(wy))
        self._latest_t = time.monotonic()
        if self.clock == "realtime":
            self._sync_clock(rep)
        lim = float(self.plant_status.get("limit_v", math.inf))
        if lim < self.limit_v:
            raise DriverFault(f"{self.where} refuses voltages beyond ±{lim:g} V, the scanner's range is "
                              f"±{self.limit_v:g} V (the wrong plant, or started with another --limit-v)")

    def _take_link(self, rep: dict, want: str) -> None:
        """Per tick over shm if the plant mapped our segment (its nonce proves it), else Zenoh."""
        link = self.shm
        if link is not None and rep.get("link") == "shm" and rep.get("nonce") == link.nonce:
            link.started(self.epoch, None)
            self.link = "shm"
            self.read = self._read_shm_lockstep if self.clock == "lockstep" else self._read_shm_latest
            self._write = link.write
            return
        why = rep.get("shm_error") or ("shared memory is not available here" if link is None else
                                       "the plant did not take the shared-memory segment")
        if link is not None:
            link.close()
            self.shm = None
        if want == "shm":
            raise DriverFault(f"{self.where}: backend.link is shm, but {why} (another machine, user or "
                              f"/dev/shm?); use link auto or zenoh")
        self.link = "zenoh"
        self.__dict__.pop("read", None)
        self.__dict__.pop("_write", None)

    def _sync_clock(self, rep: dict) -> None:
        """The plant's tick-0 time on our clock (same machine: the same clock, else estimated)."""
        if self.plant_status.get("boot_id") is None or self.plant_status.get("boot_id") != boot_id():
            best = math.inf
            for _ in range(5):
                t1 = time.perf_counter()
                st = self.control("status")
                t2 = time.perf_counter()
                if t2 - t1 < best:
                    best = t2 - t1
                    self.clock_offset_s = (t1 + t2) / 2 - float(st["clock_s"])
        else:
            self.clock_offset_s = 0.0
        self._t0 = float(rep["t0"]) + self.clock_offset_s
        self.sample_time_s = self._t0
        self.sample_clock_t0_s = self._t0 if self.clock == "realtime" else None
        if self.shm is not None:
            self.shm.started(self.epoch, self._t0)

    def _why_lost(self) -> str | None:
        if self._lost is not None:
            return self._lost
        if self.launcher is not None and self.launcher.poll() is not None:
            return f"{self.where} exited (code {self.launcher.poll()}): {self.launcher.tail()}"
        return None

    def _read_shm_lockstep(self, tick: int) -> tuple[float, float]:
        if self._lost is not None:
            raise DriverFault(self._lost)
        if tick == self._have_tick:
            return self._have
        wx, wy = self.shm.read_lockstep(tick)
        self._have_tick, self._have = tick, (wx, wy)
        return wx, wy

    def _read_shm_latest(self, tick: int) -> tuple[float, float]:
        if self._lost is not None:
            raise DriverFault(self._lost)
        link = self.shm
        self._have = link.read_latest(tick, self._have)
        self.sample_time_s = link.sample_time_s
        return self._have

    def control(self, op: str, **fields) -> dict:
        """One control query (``reset`` or ``status``) → the plant's JSON reply."""
        if self._session is None:
            raise DriverFault(f"{self.where}: control query {op!r} on a closed driver")
        timeout = max(self.settings.connect_timeout_s, self.settings.reply_timeout_s)
        replies = self._session.get(self.keys.ctl, payload=encode_ctl(op, **fields), timeout=timeout)
        for reply in replies:
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
            err = reply.err.payload.to_bytes().decode("utf-8", "replace")
            raise DriverFault(f"{self.where} refused {op}: {err}")
        raise DriverTimeout(f"{self.where} did not answer the {op} query on {self.keys.ctl} within "
                            f"{timeout:g} s (gone, or denied by access control)")

    def close(self) -> None:
        """Undeclare, close the session, end an embedded plant. Never raises, safe to repeat."""
        self._stop.set()
        if self.clock == "realtime" and self._session is not None and self._lost is None \
                and self.plant_status:
            try:
                self.plant_timing = self.control("status").get("timing")
            except Exception:  # noqa: BLE001 - closing anyway; the metrics say null
                self.plant_timing = None
        if self.shm is not None:
            self.shm.close()  # the plant's shm thread ends; its own watchdog holds on Zenoh
            self.shm = None
        if self._watchdog is not None:
            self._watchdog.join(timeout=1.0)
            self._watchdog = None
        ents, self._entities = self._entities, []
        for e in reversed(ents):
            try:
                e.undeclare()
            except Exception:  # noqa: BLE001 - the session may already be gone
                pass
        session, self._session = self._session, None
        if session is not None:
            try:
                session.close()
            except Exception:  # noqa: BLE001
                pass
        _open_drivers.discard(self)
        if self.launcher is not None:
            self.launcher.stop()
        super().close()

    # -- per tick -------------------------------------------------------------------------------

    def read(self, tick: int) -> tuple[float, float]:
        """Measured (w_x, w_y) in m at ``tick`` (lockstep: waits for the plant's reply)."""
        if self._lost is not None:
            raise DriverFault(self._lost)
        if tick == self._have_tick:
            return self._have
        if self.clock == "realtime":
            return self._read_latest(tick)
        recv, epoch = self._recv, self.epoch
        self._wait_t0 = time.monotonic()
        self._waiting = tick
        try:
            while True:
                buf = recv().payload.to_bytes()
                if len(buf) == _MEAS_SIZE and buf[3] == KIND_MEASUREMENT:  # the common case, inline
                    _, _, _, e, t, wx, wy = _unpack(buf)
                    if e == epoch:
                        if t == tick:
                            self._have_tick, self._have = tick, (wx, wy)
                            return wx, wy
                        if t > tick:
                            raise DriverFault(f"{self.where} answered tick {t}, the loop is at tick {tick}")
                    continue  # another epoch's, or an old one
                self._refused(buf, tick, epoch)
        finally:
            self._waiting = None

    def _refused(self, buf: bytes, tick: int, epoch: int) -> None:
        """An error reply or a wake-up while waiting for ``tick``: raise, or return to wait on."""
        try:
            r = decode_reply(buf)
        except WireError as exc:
            raise DriverFault(f"{self.where}: bad reply: {exc}") from None
        if r.epoch != epoch:
            return
        if r.code == Status.DRIVER_LOST:
            raise DriverFault(self._lost)
        if r.code == Status.DRIVER_TIMEOUT:
            waited = time.monotonic() - self._wait_t0
            if r.tick == tick and waited >= self.settings.reply_timeout_s:
                raise DriverTimeout(f"{self.where}: no measurement of tick {tick} within "
                                    f"{self.settings.reply_timeout_s:g} s (plant frozen or overloaded, "
                                    f"or the message was lost)")
            return  # a wake-up for an earlier wait, late
        raise DriverFault(f"{self.where} refused the command of tick {r.tick} "
                          f"({status_name(r.code)}): {r.text}")

    def _read_latest(self, tick: int) -> tuple[float, float]:
        """Realtime: drain the ring buffer, keep the newest measurement of our epoch."""
        try_recv, epoch = self._try_recv, self.epoch
        sample = try_recv()
        while sample is not None:
            try:
                r = decode_reply(sample.payload.to_bytes())
            except WireError:
                r = None
            if r is not None and r.epoch == epoch:
                if r.code in (Status.DRIVER_LOST, Status.DRIVER_TIMEOUT):
                    pass
                elif r.code:
                    self._rt_error = f"{self.where} reports {status_name(r.code)} at tick {r.tick}: {r.text}"
                else:
                    self._have = (r.wx, r.wy)
                    self._latest_t = time.monotonic()
                    self.sample_time_s = self._t0 + r.tick * self.Ts
            sample = try_recv()
        if self._rt_error is not None:
            raise DriverFault(self._rt_error)
        age = time.monotonic() - self._latest_t
        if age > self.settings.reply_timeout_s:
            raise DriverTimeout(f"{self.where}: no measurement for {age:.3f} s at tick {tick} "
                                f"(timeout {self.settings.reply_timeout_s:g} s)")
        return self._have

    def _write(self, tick: int, ux: float, uy: float) -> None:
        # published even when the plant is lost: the zero command after a fault must go out
        try:
            self._put(_pack(MAGIC, VERSION, KIND_COMMAND, self.epoch, tick, ux, uy))
        except Exception as exc:  # zenoh's own error: the session is gone
            raise DriverFault(f"{self.where}: cannot send the command of tick {tick}: {exc}") from None
