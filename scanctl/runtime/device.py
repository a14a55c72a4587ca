"""The loop on the device: a driver kind (``device``) for controllers that run the fixed-period
loop themselves (FPGA / RT targets), and the emulated device's firmware.

The host does not tick. :class:`DeviceLoop` (the same interface as
:class:`scanctl.runtime.loop.ControlLoop`: ``arm``/``run``/``cancel``/``interrupt``, ``rec``)
compiles the run into a *program* (:mod:`plant_sim.sil.device`: the feedforward table, the
reference, each axis's discrete controller as state-space coefficients from
:func:`scanctl.feedback.laws.controller_ss`, the range, the ramp), uploads it, starts it, copies
the recording into ``rec`` while the device runs (so the telemetry that reads ``rec`` shows it
live) and takes the outcome from the device.

The emulated device (:func:`firmware`) runs the project's own loop — ``ControlLoop`` over the
in-process plant, whatever tick the loop compiles — at its own clock next to the plant. It
refuses a program whose coefficients are not those its ``controller_source`` gives (it runs
the project's tick, not arbitrary coefficients), so in lockstep its results equal the host
loop's to the bit.

The supervisor (the envelope and sensor-range checks of every tick) runs on the device: its
parameters travel in the program (:func:`supervisor_params`), the device's loop checks every
tick and stops at the tick a rule fires, as a host loop does; the outcome names the stop. The
loop's realtime settings (overrun policy, pacing, scheduling) travel with it too
(:func:`loop_params`): the device's loop runs with the scanner's, not its own defaults.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import threading
import time
from dataclasses import dataclass, replace

import numpy as np

from drivers.base import Driver, DriverFault, DriverTimeout
from drivers.registry import DriverContext, DriverKind
from drivers.sim import SimDriver
from plant_sim.schema import ConfigError, one_of, setting
from plant_sim.sil.device import PROGRAM_VERSION, REC_KEYS, Device, LoopParams, Program, encode
from plant_sim.sil.device_serve import device_key, unpack
from plant_sim.sil.session import open_session, session_config
from scanctl.config.controller import ControllerSettings, parse_controller
from scanctl.config.loop import LoopSettings
from scanctl.feedback.envelope import Envelope
from scanctl.feedback.laws import controller_ss
from scanctl.runtime.backends import _zenoh_lose, _zenoh_output_v, zenoh_driver
from scanctl.runtime.loop import ControlLoop, Recording, RunOutcome, State
from scanctl.runtime.supervisor import Supervisor

POLL_S = 5e-3  # how often the host reads the device's recording and status (the live views)

__all__ = ["compile_program", "supervisor_params", "loop_params", "firmware", "DeviceLoop", "DeviceDriver",
           "DeviceSettings", "DEVICE"]


def compile_program(Ts: float, u_ff: np.ndarray, w_ref: np.ndarray, feedback: bool,
                    controller: ControllerSettings, settings: LoopSettings, axes: tuple[bool, bool],
                    limit_v: float, seed: int, supervisor: Supervisor | None = None) -> dict:
    """The raw program of one run (see :mod:`plant_sim.sil.device` for the format): the tables,
    the controller's coefficients, the supervisor's parameters and the loop's realtime settings."""
    n_ramp = max(1, int(round(settings.ramp_s / Ts)))
    ctrl = {}
    if feedback:
        A, B, C, D = controller_ss(controller, Ts)
        ss = {"A": A, "B": B, "C": C, "D": float(D), "antiwindup": controller.antiwindup}
        ctrl = {"x": ss, "y": ss}
    return {"version": PROGRAM_VERSION, "Ts": float(Ts), "u_ff": np.ascontiguousarray(u_ff, float),
            "w_ref": np.ascontiguousarray(w_ref, float), "feedback": bool(feedback), "axes": list(axes),
            "controller": ctrl, "controller_source": _source_of(controller, feedback),
            "limit_v": float(limit_v), "n_ramp": n_ramp, "seed": int(seed), "clock": settings.clock,
            "supervisor": supervisor_params(supervisor), "loop": loop_params(settings)}


def supervisor_params(sup: Supervisor | None) -> dict | None:
    """The program's ``supervisor``: what :class:`Supervisor` is made from (the device makes the
    same one, so it checks every tick as the host loop would)."""
    if sup is None:
        return None
    env = sup.env
    return {"full_scale_m": None if sup.full_scale_m is None else [float(v) for v in sup.full_scale_m],
            "limit_v": sup.limit_v,
            "envelope": None if env is None else {
                "peak_t": np.ascontiguousarray(env.peak_t, float),
                "band_t": np.ascontiguousarray(env.band_t, float),
                "noise_peak_v": [float(v) for v in env.noise_peak_v],
                "noise_band_rms_v": [float(v) for v in env.noise_band_rms_v],
                "band_hz": float(env.band_hz), "window_s": float(env.window_s)}}


def loop_params(s: LoopSettings) -> dict:
    """The program's ``loop``: the scanner's realtime settings that apply on the device."""
    return {f.name: getattr(s, f.name) for f in dataclasses.fields(LoopParams)}


def _supervisor_of(p: Program) -> Supervisor | None:
    """The device's supervisor: the host's, from the program's parameters."""
    sp = p.supervisor
    if sp is None:
        return None
    e = sp["envelope"]
    env = None if e is None else Envelope(e["peak_t"], e["band_t"], tuple(e["noise_peak_v"]),
                                          tuple(e["noise_band_rms_v"]), e["band_hz"], e["window_s"])
    return Supervisor(p.Ts, sp["full_scale_m"], env, sp["limit_v"])


def _settings_of(p: Program) -> LoopSettings:
    """The device loop's settings: the program's clock, ramp and realtime settings."""
    return LoopSettings(clock=p.clock, ramp_s=p.n_ramp * p.Ts, **dataclasses.asdict(p.loop))


def _source_of(c: ControllerSettings, feedback: bool) -> dict:
    """The controller settings as a mapping :func:`parse_controller` reads back to the same gains
    (the gains the loop runs: fixed; ``{}`` without feedback, where the loop runs no controller)."""
    if not feedback:
        return {}
    raw = dataclasses.asdict(c)
    raw.pop("auto")
    raw["gains"] = "fixed"
    return raw


def _source(p: Program) -> ControllerSettings:
    """The controller settings of the program's source, checked to give its coefficients exactly."""
    c = parse_controller(p.controller_source, "program.controller_source")
    if p.feedback:
        A, B, C, D = controller_ss(c, p.Ts)
        for axis, ss in p.controller.items():
            same = (np.array_equal(ss["A"], A) and np.array_equal(ss["B"], B) and np.array_equal(ss["C"], C)
                    and ss["D"] == D and ss["antiwindup"] == c.antiwindup)
            if not same:
                raise ConfigError(f"program.controller.{axis}", "the coefficients are not those of "
                                  "controller_source: this device runs the project's own tick")
    return c


def firmware(plant, sensor, dac):
    """The emulated device's loop over the in-process plant ``plant`` (a modal model) with the
    device's sensor and DAC: ``firmware(program, cancel, publish) -> result``."""
    def run(p: Program, cancel: threading.Event, publish) -> dict:
        c = _source(p)
        drv = SimDriver(plant, p.Ts, p.limit_v, replace(sensor, seed=p.seed), dac)
        loop = ControlLoop(drv, p.Ts, p.u_ff, p.w_ref, p.feedback, c, _settings_of(p),
                           supervisor=_supervisor_of(p), axes=p.axes)
        loop.arm()
        stop = _on_stop(cancel, loop)
        try:
            out = loop.run(lambda n, N: publish({"n": loop.rec.n, "rec": loop.rec}))
        finally:
            stop.set()
        publish({"n": loop.rec.n, "rec": loop.rec})
        o = {"state": out.state.value, "reason": out.reason, "ticks": out.ticks, "elapsed_s": out.elapsed_s,
             "overruns": out.overruns, "clamps": out.clamps, "error": out.error, "supervisor": out.supervisor,
             "sched": out.sched}
        return {"outcome": o, **loop.rec.trimmed(), "n_ramp": loop.n_ramp}
    return run


def _on_stop(cancel: threading.Event, loop: ControlLoop) -> threading.Event:
    """The host's cancel reaches the loop between ticks: at the request when ``cancel`` notifies
    (:class:`plant_sim.sil.device.StopRequest`), else polled every millisecond by a thread until
    the returned event is set."""
    def stop(interrupt: bool) -> None:
        loop.interrupt() if interrupt else loop.cancel()

    done = threading.Event()
    if hasattr(cancel, "notify"):
        cancel.notify(lambda interrupt: None if done.is_set() else stop(interrupt))
        return done

    def watch() -> None:
        while not done.wait(1e-3):
            if cancel.is_set():
                return stop(getattr(cancel, "interrupt", False))

    threading.Thread(target=watch, daemon=True).start()
    return done


def sil_firmware(plant, sensor, dac):
    """``(firmware, accept)`` of the emulated device (entry point ``scanctl.device_firmware: sil``,
    what the SIL plant process runs for its device)."""
    return firmware(plant, sensor, dac), _source


class RemoteDevice:
    """The emulated device in a plant process, over Zenoh (:mod:`plant_sim.sil.device_serve`):
    the interface of :class:`plant_sim.sil.device.Device`."""

    def __init__(self, session, name: str, timeout_s: float):
        self.session, self.key, self.timeout_s = session, device_key(name), timeout_s

    def _query(self, op: str, body: bytes = b"") -> bytes:
        for reply in self.session.get(self.key, payload=op.encode() + b"\n" + body, timeout=self.timeout_s):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            err = json.loads(reply.err.payload.to_bytes())
            if err.get("field"):
                raise ConfigError(err["field"], err["error"])
            raise DriverFault(f"device refused {op}: {err['error']}")
        raise DriverTimeout(f"no device answered {op} on {self.key} within {self.timeout_s:g} s")

    def upload(self, data: bytes) -> dict:
        return json.loads(self._query("upload", data))

    def start(self) -> dict:
        return json.loads(self._query("start"))

    def status(self) -> dict:
        return json.loads(self._query("status"))

    def cancel(self) -> dict:
        return json.loads(self._query("cancel"))

    def interrupt(self) -> dict:
        return json.loads(self._query("interrupt"))

    def chunk(self, start: int) -> tuple[int, dict]:
        return self.poll(start)[1:]

    def poll(self, start: int) -> tuple[dict, int, dict]:
        """The status and the recording since ``start``, in one query."""
        arrays, header = unpack(self._query("chunk", json.dumps({"from": start}).encode()))
        return header["status"], header["n"], arrays

    def recording(self) -> dict:
        arrays, header = unpack(self._query("recording"))
        return {**arrays, **header}

    def wait(self, timeout: float) -> None:
        time.sleep(timeout)


class DeviceLoop:
    """A run on a device that ticks by itself: ControlLoop's interface, the loop elsewhere.

    Parameters are :class:`ControlLoop`'s. The ``supervisor``'s parameters go into the program:
    the device checks every tick and stops at the tick a rule fires (ramped); the run ends
    faulted with the supervisor's stop (``RunOutcome.supervisor``), as a host loop's does.
    """

    def __init__(self, driver: DeviceDriver, Ts: float, u_ff: np.ndarray, w_ref: np.ndarray,
                 feedback: bool, controller: ControllerSettings, settings: LoopSettings,
                 supervisor: Supervisor | None = None, axes: tuple[bool, bool] = (True, True)):
        self.driver, self.Ts, self.settings = driver, float(Ts), settings
        self.program = compile_program(Ts, u_ff, w_ref, feedback, controller, settings, axes,
                                       driver.limit_v, driver.seed, supervisor)
        self.supervisor = supervisor
        self.state = State.CONFIGURED
        self.rec: Recording | None = None
        self.interrupted = False
        self.cancel_event = threading.Event()

    def arm(self) -> None:
        if self.state is not State.CONFIGURED:
            raise RuntimeError(f"arm() in state {self.state.value}")
        N = self.program["u_ff"].shape[0]
        self.n_ramp = self.program["n_ramp"]
        self.rec = Recording.allocate(N + self.n_ramp + 1)
        getattr(self.driver, "open_program", self.driver.open)()
        self.driver.device.upload(encode(self.program))  # validated there: a bad one names its field
        self.state = State.ARMED

    def cancel(self) -> None:
        self.cancel_event.set()
        self.driver.device.cancel()

    def interrupt(self) -> None:
        self.interrupted = True
        self.cancel_event.set()
        self.driver.device.interrupt()

    def _copy(self, n: int, arrays: dict) -> None:
        """Append the device's recording from ``rec.n`` to tick ``n``."""
        a = self.rec.n
        if not arrays or n <= a:
            return
        for k in REC_KEYS:
            getattr(self.rec, k)[a:n] = arrays[k][: n - a]
        self.rec.n = n

    def run(self, progress=None) -> RunOutcome:
        if self.state is not State.ARMED:
            raise RuntimeError(f"run() in state {self.state.value}")
        dev, N = self.driver.device, self.program["u_ff"].shape[0]
        old = None
        if threading.current_thread() is threading.main_thread():  # Ctrl-C: the device's interrupt
            old = signal.signal(signal.SIGINT, lambda *a: self.interrupt())
        self.state = State.RUNNING
        try:
            st = dev.start()
            while st["state"] == "running":  # the recording streams in while the device runs
                dev.wait(POLL_S)
                st, n, arrays = dev.poll(self.rec.n)
                self._copy(n, arrays)
                if progress is not None:
                    progress(min(self.rec.n, N), N)
            if st["state"] != "done":
                raise DriverFault(f"device: {st['error'] or st['state']}")
            r = dev.recording()
        except BaseException:
            self.driver.close()
            raise
        finally:
            if old is not None:
                signal.signal(signal.SIGINT, old)
        self._copy(len(r["t"]), {k: r[k][self.rec.n:] for k in REC_KEYS})
        o = r["outcome"]
        self.driver.last_command = tuple(float(v) for v in r["u"][-1]) if len(r["u"]) else (0.0, 0.0)
        self.driver.clamps = o["clamps"]
        self.driver.close()
        self.state = State(o["state"])
        return RunOutcome(self.state, o["reason"], o["ticks"], o["elapsed_s"], o["overruns"], o["clamps"],
                          o["error"], sched=o.get("sched") or {}, supervisor=o.get("supervisor"))


@dataclass(frozen=True)
class DeviceSettings:
    """The ``backend.device`` section."""

    target: str = setting("sil", one_of("sil", "zenoh"),
                          "sil: the device emulated in this process; zenoh: in the plant process "
                          "(the zenoh keys of backend: embedded, or at backend.endpoint)")


class DeviceDriver(Driver):
    """The device: a program runs on it (:class:`DeviceLoop`); ``read``/``write`` are its direct
    mode (the host ticks, as a device's manual mode does), where ``driver check`` holds it to the
    contract."""

    loop_class = DeviceLoop

    def __init__(self, ctx: DriverContext):
        super().__init__(ctx.limit_v)
        s = ctx.setup
        self.seed = ctx.seed
        self.target = (ctx.settings or DeviceSettings()).target
        self.session = None
        self.lost = False
        if self.target == "zenoh":
            self.direct = zenoh_driver(s, ctx.Ts)
            self.device = None
        else:
            from plant_sim.cache import model_from

            if s.scanner.plant_model_path is None:
                raise ConfigError("scanner.plant_model", "the emulated device needs a plant model")
            plant = model_from(s.scanner.plant_model_path)
            self.device = Device(firmware(plant, s.sensor, s.dac), accept=_source)
            self.direct = SimDriver(plant, ctx.Ts, ctx.limit_v, s.sensor, s.dac)
        self.info = self.direct.info
        self.min_period_s = None

    def prepare(self, ticks: int) -> None:
        self.direct.prepare(ticks)

    def open(self) -> None:
        """Open the direct mode (the host ticks: ``read``/``write``) and the link to the device."""
        self.direct.open()
        self.min_period_s = self.direct.min_period_s
        if self.target == "zenoh":
            self._connect(self.direct.endpoint)
        super().open()

    def open_program(self) -> None:
        """Open for a program (:class:`DeviceLoop`): the link to the device alone. The direct
        mode's plant stays idle (reset, a realtime plant process would run its own time line
        next to the device's loop, sampling it every period for nobody)."""
        if self.target == "zenoh":
            d = self.direct
            try:
                if d.launcher is not None:
                    d.endpoint = d.launcher.start()
                self._connect(d.endpoint)
                self._wait_device(d.settings.connect_timeout_s)
            except BaseException:
                self.close()
                raise
        super().open()

    def _connect(self, endpoint: str) -> None:
        d = self.direct
        cfg = session_config(connect=[endpoint], config_file=d.settings.zenoh_config,
                             lease_ms=d.settings.lease_ms)
        self.session = open_session(cfg, endpoint)
        self.device = RemoteDevice(self.session, d.settings.name, d.settings.connect_timeout_s)

    def _wait_device(self, timeout_s: float) -> None:
        """Until the device answers (a fresh session may not reach its queryable at once)."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self.device.status()
                return
            except DriverTimeout:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.02)

    def close(self) -> None:
        if self.session is not None:
            self.session.close()
            self.session = None
        self.direct.close()
        super().close()

    def read(self, tick: int) -> tuple[float, float]:
        if self.lost:
            raise DriverFault("device: the link to the device is lost")
        return self.direct.read(tick)

    def _write(self, tick: int, ux: float, uy: float) -> None:
        if self.lost:
            raise DriverFault("device: the link to the device is lost")
        self.direct._write(tick, ux, uy)


def _lose(drv: DeviceDriver) -> None:
    """driver check's hook: the device goes away (the plant process killed; in process: the link)."""
    if drv.target == "zenoh":
        _zenoh_lose(drv.direct)
    else:
        drv.lost = True


DEVICE = DriverKind(DeviceDriver, "a controller that runs the loop itself (emulated next to the plant model)",
                    DeviceSettings, output_v=lambda d: _zenoh_output_v(d.direct),
                    watchdog_s=lambda d: d.direct.control("status").get("watchdog_s") if d.target == "zenoh"
                    else None, lose=_lose)
