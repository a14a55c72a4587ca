"""A controller that runs the fixed-period loop itself (an FPGA or RT target), emulated.

The host compiles a *program* (:func:`validate` says what one holds), uploads it, starts it and
reads the recording back, in chunks while it runs (for live views); the device runs the loop at
its own clock next to the plant, so only tables and telemetry cross the network.

Program, version 2 (SI units; arrays float64, C order; a version 1 program is version 2 without
``supervisor`` and ``loop``, and runs as it always did)::

    version          2 (or 1)
    Ts               the period, s (> 0)
    u_ff, w_ref      (N, 2): the feedforward voltage (commanded V) and the reference (m) per tick
    feedback         true: close the loop of each axis in ``axes``
    axes             [x, y] booleans: the axes whose loop is closed
    controller       {x: {A, B, C, D, antiwindup}, y: {...}}: each axis's discrete controller
                     x+ = A x + B e, y = C x + D e (state 0 the integrator, B[0] = ki Ts; the output
                     computed at a tick is applied at the next), anti-windup holds the integrator
                     while the output saturates in the error's direction
    controller_source  the controller settings the coefficients were computed from (the emulated
                     device runs the project's own tick, and checks the coefficients are its own)
    limit_v          the command range ±limit_v (V) the device clamps at
    n_ramp           ticks of the linear ramp to 0 V at every stop (>= 1)
    seed             sensor noise seed of the emulated plant
    clock            lockstep | realtime: the device's clock (default lockstep)
    supervisor       (optional) the supervisor's parameters, checked by the device at every tick:
                     {full_scale_m: [x, y] | null (no over-range check), limit_v (V, for the
                     message), envelope: null (no feedback) | {peak_t, band_t: (T, 2) arrays,
                     noise_peak_v, noise_band_rms_v: [x, y], band_hz, window_s}}; a rule that
                     fires stops the loop at that tick (ramped), and the outcome's
                     ``supervisor`` names it (rule, axis, tick, message)
    loop             (optional) the device loop's realtime settings (:class:`LoopParams`, each
                     key optional): overrun_policy, max_overruns, max_consecutive_overruns,
                     spin_s, max_sample_age_s, cpu, fifo_priority

Arrays nested in a mapping field travel as ``.npz`` entries named by their dotted path
(``supervisor.envelope.peak_t``).

:class:`Device` is the device's side (upload, start, status, recording, cancel), with the loop
itself given as ``firmware``. A bad program is refused at upload with a :class:`ConfigError`
naming ``program.<field>``.
"""

from __future__ import annotations

import io
import json
import math
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from plant_sim.schema import (
    ConfigError,
    ServiceError,
    check_keys,
    mapping,
    number,
    one_of,
    optional,
    parse_section,
    real,
    setting,
    vector,
    whole,
)

__all__ = ["PROGRAM_VERSION", "Program", "LoopParams", "validate", "encode", "decode", "Device",
           "DeviceError", "StopRequest"]

PROGRAM_VERSION = 2
VERSIONS = (1, 2)  # what this device reads
REC_KEYS = ("t", "w_ref", "w", "u_ff", "u_fb", "u", "lateness")  # the recording's channels
CLOCKS = ("lockstep", "realtime")
_AXES = ("x", "y")


@dataclass(frozen=True)
class LoopParams:
    """The program's ``loop``: the device loop's realtime settings (those of the scanner's
    ``loop`` section that apply on the device; the defaults are that section's)."""

    overrun_policy: str = setting("fault", one_of("continue", "fault"),
                                  "what ticks later than one period do: fault (and ramp), or continue")
    max_overruns: int = setting(100, whole(lo=0), "with policy fault: fault past this many late ticks")
    max_consecutive_overruns: int = setting(3, whole(lo=0),
                                            "with policy fault: fault past this many late ticks in a row")
    spin_s: float = setting(200e-6, real(0.0, 0.1), "sleep until this long before a deadline, then spin, s")
    max_sample_age_s: float | None = setting(None, optional(real(0.0, 1.0, lo_open=True)),
                                             "fault when a measurement is older than this, s; "
                                             "null: two periods")
    cpu: int | None = setting(None, optional(whole(lo=0)), "pin the loop thread to this CPU when permitted")
    fifo_priority: int | None = setting(None, optional(whole(1, 99)), "SCHED_FIFO priority when permitted")


class DeviceError(ServiceError):
    """The device refused an operation (no program, already running, ...)."""


@dataclass(frozen=True)
class Program:
    """A validated program (see the module's docstring for the fields)."""

    version: int
    Ts: float
    u_ff: np.ndarray
    w_ref: np.ndarray
    feedback: bool
    axes: tuple[bool, bool]
    controller: dict  # axis -> {"A", "B", "C", "D", "antiwindup"}
    controller_source: dict
    limit_v: float
    n_ramp: int
    seed: int
    clock: str = "lockstep"
    supervisor: dict | None = None  # {full_scale_m, limit_v, envelope}; None: no supervisor
    loop: LoopParams = LoopParams()

    @property
    def ticks(self) -> int:
        return int(self.u_ff.shape[0])


def _num(raw: Mapping, key: str, lo: float = -math.inf, lo_open: bool = False) -> float:
    v = raw.get(key)
    if isinstance(v, bool) or not isinstance(v, int | float | np.number) or not math.isfinite(v):
        raise ConfigError(f"program.{key}", f"must be a finite number, got {v!r}")
    if v < lo or (lo_open and v == lo):
        raise ConfigError(f"program.{key}", f"must be {'>' if lo_open else '>='} {lo:g}, got {v!r}")
    return float(v)


def _table(raw: Mapping, key: str, n: int | None) -> np.ndarray:
    a = raw.get(key)
    if not isinstance(a, np.ndarray) or a.ndim != 2 or a.shape[1] != 2 or a.dtype != np.float64:
        raise ConfigError(f"program.{key}",
                          f"must be an (N, 2) float64 array, got {getattr(a, 'shape', a)!r}")
    if n is not None and a.shape[0] != n:
        raise ConfigError(f"program.{key}", f"has {a.shape[0]} ticks, u_ff has {n}")
    if a.shape[0] < 1 or not np.isfinite(a).all():
        raise ConfigError(f"program.{key}", "must hold at least one tick, every value finite")
    return np.ascontiguousarray(a)


def _axis_ss(raw: Any, field: str) -> dict:
    if not isinstance(raw, Mapping):
        raise ConfigError(field, "must be a mapping {A, B, C, D, antiwindup}")
    A, B, C = (np.asarray(raw.get(k), dtype=float) for k in ("A", "B", "C"))
    n = A.shape[0] if A.ndim == 2 else -1
    if n < 1 or A.shape != (n, n) or B.shape != (n,) or C.shape != (n,):
        raise ConfigError(field, f"A must be (n, n), B and C (n,): got {A.shape}, {B.shape}, {C.shape}")
    D = raw.get("D")
    if not isinstance(D, int | float) or isinstance(D, bool) or not math.isfinite(D):
        raise ConfigError(f"{field}.D", f"must be a finite number, got {D!r}")
    if not (np.isfinite(A).all() and np.isfinite(B).all() and np.isfinite(C).all()):
        raise ConfigError(field, "every coefficient must be finite")
    if not isinstance(raw.get("antiwindup"), bool):
        raise ConfigError(f"{field}.antiwindup", f"must be true or false, got {raw.get('antiwindup')!r}")
    return {"A": A, "B": B, "C": C, "D": float(D), "antiwindup": raw["antiwindup"]}


def _array(raw: Mapping, key: str, field: str) -> np.ndarray:
    a = raw.get(key)
    if not isinstance(a, np.ndarray) or a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 1 \
            or a.dtype != np.float64 or not (np.isfinite(a).all() and (a >= 0).all()):
        raise ConfigError(f"{field}.{key}", f"must be a (T, 2) float64 array, finite and >= 0, got "
                                            f"{getattr(a, 'shape', a)!r}")
    return np.ascontiguousarray(a)


def _envelope(raw: Any, field: str) -> dict | None:
    if raw is None:
        return None
    raw = mapping(raw, field)
    keys = {"peak_t", "band_t", "noise_peak_v", "noise_band_rms_v", "band_hz", "window_s"}
    check_keys(raw, field, keys, set())
    env = {k: _array(raw, k, field) for k in ("peak_t", "band_t")}
    if env["peak_t"].shape != env["band_t"].shape:
        raise ConfigError(f"{field}.band_t", f"has {env['band_t'].shape}, peak_t {env['peak_t'].shape}")
    for k in ("noise_peak_v", "noise_band_rms_v"):
        env[k] = vector(raw[k], f"{field}.{k}", 2)
        if min(env[k]) < 0:
            raise ConfigError(f"{field}.{k}", f"must be >= 0, got {raw[k]!r}")
    for k in ("band_hz", "window_s"):
        env[k] = number(raw[k], f"{field}.{k}", lo=0.0, lo_open=True)
    return env


def _supervisor(raw: Any, Ts: float) -> dict | None:
    """The program's ``supervisor`` (module docstring), checked; ``None``: the device runs none."""
    if raw is None:
        return None
    f = "program.supervisor"
    raw = mapping(raw, f)
    check_keys(raw, f, {"limit_v"}, {"full_scale_m", "envelope"})
    fs = raw.get("full_scale_m")
    if fs is not None:
        fs = vector(fs, f"{f}.full_scale_m", 2)
        if min(fs) <= 0:
            raise ConfigError(f"{f}.full_scale_m", f"must be > 0 on both axes, got {raw['full_scale_m']!r}")
    env = _envelope(raw.get("envelope"), f"{f}.envelope")
    if env is not None and 2.0 * env["band_hz"] * Ts >= 1.0:
        raise ConfigError(f"{f}.envelope.band_hz", f"must be below the Nyquist frequency {0.5 / Ts:g} Hz, "
                                                   f"got {env['band_hz']:g}")
    return {"full_scale_m": fs, "limit_v": number(raw["limit_v"], f"{f}.limit_v", lo=0.0), "envelope": env}


def validate(raw: Mapping[str, Any]) -> Program:
    """A :class:`Program` from its raw fields, every one checked (errors name ``program.<field>``)."""
    version = raw.get("version")
    if version not in VERSIONS or isinstance(version, bool):
        raise ConfigError("program.version", f"this device runs versions {', '.join(map(str, VERSIONS))}, "
                                             f"got {version!r}")
    for k in ("supervisor", "loop"):
        if version < 2 and k in raw:
            raise ConfigError(f"program.{k}", "needs a version 2 program (version 1 has no such field)")
    Ts = _num(raw, "Ts", 0.0, lo_open=True)
    u_ff = _table(raw, "u_ff", None)
    w_ref = _table(raw, "w_ref", u_ff.shape[0])
    fb, axes = raw.get("feedback"), raw.get("axes")
    if not isinstance(fb, bool):
        raise ConfigError("program.feedback", f"must be true or false, got {fb!r}")
    if not (isinstance(axes, list | tuple) and len(axes) == 2 and all(isinstance(a, bool) for a in axes)):
        raise ConfigError("program.axes", f"must be two booleans [x, y], got {axes!r}")
    ctrl = raw.get("controller") or {}
    if fb and not isinstance(ctrl, Mapping):
        raise ConfigError("program.controller", "must be a mapping {x: ..., y: ...}")
    controller = {a: _axis_ss(ctrl.get(a), f"program.controller.{a}") for a in _AXES} if fb else {}
    src = raw.get("controller_source") or {}
    if not isinstance(src, Mapping):
        raise ConfigError("program.controller_source", "must be a mapping")
    limit = _num(raw, "limit_v", 0.0, lo_open=True)
    if np.abs(u_ff).max() > limit:
        raise ConfigError("program.u_ff", f"reaches {np.abs(u_ff).max():g} V, beyond limit_v ±{limit:g} V")
    n_ramp = raw.get("n_ramp")
    if not isinstance(n_ramp, int) or isinstance(n_ramp, bool) or n_ramp < 1:
        raise ConfigError("program.n_ramp", f"must be a whole number >= 1, got {n_ramp!r}")
    seed = raw.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ConfigError("program.seed", f"must be a whole number >= 0, got {seed!r}")
    clock = raw.get("clock", "lockstep")
    if clock not in CLOCKS:
        raise ConfigError("program.clock", f"must be one of {', '.join(CLOCKS)}, got {clock!r}")
    sup = _supervisor(raw.get("supervisor"), Ts)
    loop = parse_section(LoopParams, raw.get("loop"), "program.loop")
    return Program(int(version), Ts, u_ff, w_ref, fb, (axes[0], axes[1]), controller, dict(src), limit,
                   n_ramp, seed, clock, sup, loop)


def _split(value: Any, path: str, arrays: dict) -> Any:
    """``value`` with its arrays moved to ``arrays`` under their dotted paths (JSON is left)."""
    if isinstance(value, np.ndarray):
        arrays[path] = value
        return None
    if isinstance(value, Mapping):
        out = {k: _split(v, f"{path}.{k}", arrays) for k, v in value.items()}
        return {k: v for k, v in out.items() if not isinstance(value[k], np.ndarray)}
    return list(value) if isinstance(value, tuple) else value


def encode(raw: Mapping[str, Any]) -> bytes:
    """A program as bytes: its arrays in an ``.npz`` (nested ones by dotted path), everything else
    as JSON in ``header``."""
    arrays, header = {}, {}
    for k, v in raw.items():
        if isinstance(v, np.ndarray):
            arrays[k] = v
        elif k == "controller":
            header[k] = {a: {kk: (vv.tolist() if isinstance(vv, np.ndarray) else vv) for kk, vv in ss.items()}
                         for a, ss in v.items()}
        else:
            header[k] = _split(v, k, arrays)
    buf = io.BytesIO()
    np.savez(buf, header=np.array(json.dumps(header)), **arrays)
    return buf.getvalue()


def decode(data: bytes) -> dict[str, Any]:
    """The raw fields of :func:`encode`'s bytes (not yet validated)."""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            raw = json.loads(str(z["header"]))
            for k in z.files:
                if k == "header":
                    continue
                *parents, leaf = k.split(".")
                d = raw
                for p in parents:
                    d = d.setdefault(p, {}) if isinstance(d, dict) else {}
                if isinstance(d, dict):
                    d[leaf] = z[k]
    except Exception as exc:
        raise ConfigError("program", f"not a program file ({type(exc).__name__}: {exc})") from None
    return raw


Firmware = Callable[[Program, threading.Event, Callable[[dict], None]], dict]


class StopRequest(threading.Event):
    """The host's stop request to the running program: set by ``cancel`` or ``interrupt``
    (``interrupt`` says which). A firmware that registers ``notify(fn)`` has ``fn(interrupt)``
    called at the request itself (no thread of its own polling the event while the loop runs)."""

    def __init__(self):
        super().__init__()
        self.interrupt = False
        self._fns: list[Callable[[bool], None]] = []
        self._lock = threading.Lock()

    def notify(self, fn: Callable[[bool], None]) -> None:
        """Call ``fn(interrupt)`` when the stop is requested (at once if it already was)."""
        with self._lock:
            self._fns.append(fn)
            now = self.is_set()
        if now:
            fn(self.interrupt)

    def request(self, interrupt: bool) -> None:
        with self._lock:
            self.interrupt = interrupt
            self.set()
            fns = list(self._fns)
        for fn in fns:
            fn(interrupt)

    def clear(self) -> None:
        with self._lock:
            super().clear()
            self.interrupt = False
            self._fns.clear()


class Device:
    """The device's side: ``upload`` (validated), ``start``, ``status``, ``recording``, ``cancel``.

    ``accept(program)`` (optional) refuses, at upload, a valid program this device cannot run.
    ``firmware(program, cancel, publish)`` runs one program to its end and returns its result
    (``outcome`` and the recorded arrays); ``publish(chunk)`` is how it streams the recording
    while it runs (the device keeps the chunks for :meth:`recording`).
    """

    def __init__(self, firmware: Firmware, accept: Callable[[Program], None] | None = None):
        self.firmware, self.accept = firmware, accept
        self.program: Program | None = None
        self.lock = threading.Lock()
        self.cancel_event = StopRequest()
        self.thread: threading.Thread | None = None
        self.result: dict | None = None
        self.live: dict[str, Any] = {"n": 0}
        self.error: str | None = None

    def upload(self, data: bytes) -> dict:
        program = validate(decode(data))
        if self.accept is not None:  # what this device's firmware can run (ConfigError if not)
            self.accept(program)
        with self.lock:
            if self.thread is not None and self.thread.is_alive():
                raise DeviceError("a program is running: cancel it first")
            self.program, self.result, self.error, self.live = program, None, None, {"n": 0}
        return {"ticks": program.ticks, "Ts": program.Ts, "version": program.version}

    def start(self) -> dict:
        with self.lock:
            if self.program is None:
                raise DeviceError("no program uploaded")
            if self.thread is not None and self.thread.is_alive():
                raise DeviceError("already running")
            self.cancel_event.clear()
            self.result, self.error, self.live = None, None, {"n": 0}
            self.thread = threading.Thread(target=self._run, args=(self.program,), daemon=True,
                                           name="device-loop")
            self.thread.start()
        return self.status()

    def _publish(self, live: dict) -> None:
        self.live = live

    def _run(self, program: Program) -> None:
        try:
            self.result = self.firmware(program, self.cancel_event, self._publish)
        except Exception as exc:  # the device faulted: its own loop has ramped (or never started)
            self.error = f"{type(exc).__name__}: {exc}"

    def status(self) -> dict:
        running = self.thread is not None and self.thread.is_alive()
        state = "running" if running else ("done" if self.result else ("faulted" if self.error else "idle"))
        out = {"state": state, "n": int(self.live.get("n", 0)), "error": self.error}
        if self.result is not None:
            out["outcome"] = self.result["outcome"]
        return out

    def recording(self) -> dict:
        if self.result is None:
            raise DeviceError(f"no recording: the device is {self.status()['state']}")
        return self.result

    def wait(self, timeout: float | None = None) -> None:
        if self.thread is not None:
            self.thread.join(timeout)

    def chunk(self, start: int) -> tuple[int, dict[str, np.ndarray]]:
        """The live recording from tick ``start`` to what the loop has recorded now."""
        live = self.live
        rec, n = live.get("rec"), int(live.get("n", 0))
        if rec is None or n <= start:
            return max(n, start), {}
        return n, {k: np.array(getattr(rec, k)[start:n]) for k in REC_KEYS}

    def poll(self, start: int) -> tuple[dict, int, dict[str, np.ndarray]]:
        """``status()`` and ``chunk(start)`` at once (what the host asks while the program runs)."""
        return (self.status(), *self.chunk(start))

    def cancel(self) -> dict:
        self.cancel_event.request(False)
        return self.status()

    def interrupt(self) -> dict:
        """Stop as Ctrl-C does (reason ``interrupted``), ramped."""
        self.cancel_event.request(True)
        return self.status()
