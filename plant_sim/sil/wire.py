"""The SIL wire format: what a driver and a plant process say to each other over Zenoh.

Owned by ``drivers``; :mod:`plant_sim.sil.server` speaks it. Key expressions (``<name>`` is the
plant's name, e.g. ``tube0``; one key chunk of letters, digits, ``_`` and ``-``):

``scanctl/plant/<name>/cmd``
    driver → plant: one command per tick (binary, below).
``scanctl/plant/<name>/meas``
    plant → driver: one measurement or error reply per command (lockstep), or one measurement
    per integration period (realtime).
``scanctl/plant/<name>/ctl``
    queryable, JSON request → JSON reply: ``{"op": "reset", "Ts", "seed", "ticks", "clock", "shm"}``
    (all but ``op`` optional) and ``{"op": "status"}``; a refused request gets an error reply
    ``{"error", "field"}``. ``shm`` names a shared-memory segment the driver made for the per-tick
    exchange (:mod:`plant_sim.sil.shm`); the reply says whether the plant took it (``link``).
``scanctl/plant/<name>/alive``
    liveliness token while the plant serves.
``scanctl/plant/<name>/ping`` → ``.../pong``
    raw echo of any payload (the transport baseline of ``bench/sil.py``).

Binary messages are little endian, a 16-byte header then the body::

    header   magic b"SC" | version u8 | kind u8 | epoch u32 | tick i64
    command  kind "C": ux f64 | uy f64       32 bytes, volts; tick = the tick u acts for
    measure  kind "M": wx f64 | wy f64       32 bytes, metres; tick = the tick it was sampled at
    error    kind "E": code u16 | text       18 bytes + up to 240 bytes of UTF-8

``epoch`` names one reset of the plant: a plant refuses commands of any other epoch, and a
driver ignores replies of any other, so two clients can never drive each other's job.
"""

from __future__ import annotations

import json
import math
import re
import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, NamedTuple

from plant_sim.schema import ConfigError, choice, integer, mapping, number

__all__ = ["PREFIX", "NAME_PATTERN", "MAGIC", "VERSION", "HEADER", "COMMAND", "MEASUREMENT", "ERROR_HEAD",
           "MAX_TEXT", "NO_TICK", "CLOCKS", "Status", "WireError", "Reply", "PlantKeys", "plant_keys",
           "encode_command", "encode_measurement", "encode_error", "decode_command", "decode_reply",
           "status_name", "CTL_OPS", "encode_ctl", "decode_ctl", "ctl_error"]

PREFIX = "scanctl/plant"
MAGIC = b"SC"
VERSION = 1
KIND_COMMAND, KIND_MEASUREMENT, KIND_ERROR = ord("C"), ord("M"), ord("E")
HEADER = struct.Struct("<2sBBIq")
COMMAND = struct.Struct("<2sBBIqdd")
MEASUREMENT = COMMAND  # same layout, kind "M"
ERROR_HEAD = struct.Struct("<2sBBIqH")
MAX_TEXT = 240
NO_TICK = -1  # tick of a reply to a message whose tick could not be read
CLOCKS = ("lockstep", "realtime")
NAME_PATTERN = r"[A-Za-z0-9_-]{1,64}"  # a plant name: one key chunk, no wildcards
_NAME = re.compile(NAME_PATTERN)


class Status(IntEnum):
    """Codes of error replies (``0`` is a measurement)."""

    OK = 0
    BAD_LENGTH = 1  # wrong number of bytes
    BAD_MAGIC = 2  # not a scanctl message (garbage)
    BAD_VERSION = 3
    BAD_KIND = 4  # not a command
    NON_FINITE = 5  # NaN or inf voltage
    OUT_OF_RANGE = 6  # voltage beyond the plant's ±limit
    NOT_RESET = 7  # no reset yet: no epoch to command
    WRONG_EPOCH = 8  # a command for another reset of the plant
    DUPLICATE_TICK = 9  # the tick just applied, again
    STALE_TICK = 10  # an older tick
    SKIPPED_TICK = 11  # a later tick than the plant is at
    WATCHDOG = 12  # realtime: commands stopped, outputs driven to zero
    # never sent by a plant: a driver's wake-ups to itself, put session-local on its meas key
    DRIVER_LOST = 100  # the plant's liveliness token disappeared
    DRIVER_TIMEOUT = 101  # no reply within the timeout


class WireError(ValueError):
    """A message that does not decode; carries what a reply to it should echo."""

    def __init__(self, code: Status, reason: str, epoch: int = 0, tick: int = NO_TICK):
        self.code, self.reason, self.epoch, self.tick = code, reason, epoch, tick
        super().__init__(f"{code.name}: {reason}")


class Reply(NamedTuple):
    """A decoded plant reply: a measurement (``code == 0``) or an error."""

    epoch: int
    tick: int
    wx: float = math.nan
    wy: float = math.nan
    code: int = Status.OK
    text: str = ""


@dataclass(frozen=True)
class PlantKeys:
    """The key expressions of one plant."""

    name: str
    cmd: str
    meas: str
    ctl: str
    alive: str
    ping: str
    pong: str


def plant_keys(name: str) -> PlantKeys:
    """Key expressions of plant ``name`` (checked: one key chunk, no wildcards)."""
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ConfigError("backend.name", f"a plant name is 1-64 letters, digits, '_' or '-', got {name!r}")
    base = f"{PREFIX}/{name}"
    return PlantKeys(name, f"{base}/cmd", f"{base}/meas", f"{base}/ctl", f"{base}/alive",
                     f"{base}/ping", f"{base}/pong")


# -- binary messages ---------------------------------------------------------------------------

_pack_cmd = COMMAND.pack


def encode_command(epoch: int, tick: int, ux: float, uy: float) -> bytes:
    """A command: hold ``(ux, uy)`` V for the period of ``tick``."""
    return _pack_cmd(MAGIC, VERSION, KIND_COMMAND, epoch, tick, ux, uy)


def encode_measurement(epoch: int, tick: int, wx: float, wy: float) -> bytes:
    """A measurement ``(wx, wy)`` m sampled at ``tick``."""
    return _pack_cmd(MAGIC, VERSION, KIND_MEASUREMENT, epoch, tick, wx, wy)


def encode_error(code: Status, text: str, epoch: int = 0, tick: int = NO_TICK) -> bytes:
    """An error reply echoing the ``epoch`` and ``tick`` of the refused message."""
    raw = text.encode("utf-8")[:MAX_TEXT].decode("utf-8", "ignore").encode("utf-8")  # whole characters
    return ERROR_HEAD.pack(MAGIC, VERSION, KIND_ERROR, epoch & 0xFFFFFFFF, tick, int(code)) + raw


def _peek(buf: bytes) -> tuple[int, int]:
    """Epoch and tick of a message with a readable header, else ``(0, NO_TICK)``."""
    if len(buf) >= HEADER.size and buf[:2] == MAGIC:
        _, _, _, epoch, tick = HEADER.unpack_from(buf)
        return epoch, tick
    return 0, NO_TICK


def decode_command(buf: bytes) -> tuple[int, int, float, float]:
    """``(epoch, tick, ux, uy)`` of a command; :class:`WireError` if it is malformed."""
    if len(buf) != COMMAND.size:
        epoch, tick = _peek(buf)
        raise WireError(Status.BAD_LENGTH, f"a command is {COMMAND.size} bytes, got {len(buf)}", epoch, tick)
    magic, version, kind, epoch, tick, ux, uy = COMMAND.unpack(buf)
    if magic != MAGIC:
        raise WireError(Status.BAD_MAGIC, f"not a scanctl message (magic {magic!r}, expected {MAGIC!r})")
    if version != VERSION:
        raise WireError(Status.BAD_VERSION, f"wire version {version}, this plant speaks {VERSION}",
                        epoch, tick)
    if kind != KIND_COMMAND:
        raise WireError(Status.BAD_KIND, f"message kind {kind!r} on the command key (expected 'C')",
                        epoch, tick)
    if not (math.isfinite(ux) and math.isfinite(uy)):
        raise WireError(Status.NON_FINITE, f"non-finite command ({ux}, {uy}) V at tick {tick}", epoch, tick)
    return epoch, tick, ux, uy


def decode_reply(buf: bytes) -> Reply:
    """A plant's measurement or error reply; :class:`WireError` if it is malformed."""
    n = len(buf)
    if n < HEADER.size or buf[:2] != MAGIC:
        raise WireError(Status.BAD_MAGIC, f"not a scanctl reply ({n} bytes)")
    _, version, kind, epoch, tick = HEADER.unpack_from(buf)
    if version != VERSION:
        raise WireError(Status.BAD_VERSION, f"wire version {version}, this driver speaks {VERSION}")
    if kind == KIND_MEASUREMENT:
        if n != MEASUREMENT.size:
            raise WireError(Status.BAD_LENGTH, f"a measurement is {MEASUREMENT.size} bytes, got {n}")
        _, _, _, _, _, wx, wy = MEASUREMENT.unpack(buf)
        return Reply(epoch, tick, wx, wy)
    if kind == KIND_ERROR:
        if n < ERROR_HEAD.size:
            raise WireError(Status.BAD_LENGTH, f"an error reply is at least {ERROR_HEAD.size} bytes, got {n}")
        code = ERROR_HEAD.unpack_from(buf)[5]
        text = bytes(buf[ERROR_HEAD.size:]).decode("utf-8", "replace")
        return Reply(epoch, tick, code=code or -1, text=text)
    raise WireError(Status.BAD_KIND, f"reply kind {kind!r} (expected 'M' or 'E')")


def status_name(code: int) -> str:
    try:
        return Status(code).name
    except ValueError:
        return f"code {code}"


# -- control queries (JSON) --------------------------------------------------------------------

CTL_OPS = ("reset", "status")


def encode_ctl(op: str, **fields: Any) -> bytes:
    return json.dumps({"op": op, **fields}).encode()


def decode_ctl(buf: bytes | None) -> dict[str, Any]:
    """A validated control request; :class:`ConfigError` naming the field if it is not."""
    if not buf:
        raise ConfigError("ctl", 'empty request (expected JSON like {"op": "status"})')
    try:
        raw = json.loads(bytes(buf).decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise ConfigError("ctl", f"not a JSON request: {exc}") from exc
    raw = mapping(raw, "ctl")
    op = choice(raw.get("op"), "ctl.op", CTL_OPS)
    allowed = {"op"} if op == "status" else {"op", "Ts", "seed", "ticks", "clock", "shm"}
    for key in raw:
        if key not in allowed:
            raise ConfigError(f"ctl.{key}",
                              f"unknown key for op {op!r} (allowed: {', '.join(sorted(allowed))})")
    out: dict[str, Any] = {"op": op}
    if "Ts" in raw:
        out["Ts"] = number(raw["Ts"], "ctl.Ts", lo=1e-7, hi=1.0)
    if "seed" in raw:
        out["seed"] = integer(raw["seed"], "ctl.seed", lo=0, hi=2**63 - 1)
    if "ticks" in raw:
        out["ticks"] = integer(raw["ticks"], "ctl.ticks", lo=0, hi=100_000_000)
    if "clock" in raw:
        out["clock"] = choice(raw["clock"], "ctl.clock", CLOCKS)
    if "shm" in raw:
        if not isinstance(raw["shm"], str) or not re.fullmatch(r"scanctl-[A-Za-z0-9_-]{1,64}", raw["shm"]):
            raise ConfigError("ctl.shm", f"must be a scanctl shm segment name, got {raw['shm']!r}")
        out["shm"] = raw["shm"]
    return out


def ctl_error(exc: ConfigError) -> bytes:
    return json.dumps({"error": exc.reason, "field": exc.field}).encode()
