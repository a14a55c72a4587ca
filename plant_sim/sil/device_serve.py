"""The emulated device on Zenoh: a queryable next to the plant process's own keys.

Key ``scanctl/plant/<name>/device``; a query's payload is the operation's name, a newline, and
its body: ``upload`` (body: a program, :func:`plant_sim.sil.device.encode`), ``start``,
``status``, ``chunk`` (body: JSON ``{"from": tick}``: the live recording since that tick and the
status: the one query the host makes while the program runs),
``recording`` (the whole recording and the outcome), ``cancel``, ``interrupt``. Replies are JSON,
or an ``.npz`` for ``chunk`` and ``recording``; a refusal is an error reply, JSON ``{"error",
"field"}``. Only tables go up and recordings come down: the loop itself never crosses the network.

The device's loop (its *firmware*) is found through the entry point group
``scanctl.device_firmware`` (the controller's own tick, which this package does not import);
loaded at the first query; without one installed, the device refuses every query.
"""

from __future__ import annotations

import io
import json
import logging
from importlib.metadata import entry_points

import numpy as np

from plant_sim.schema import ConfigError, ServiceError

from .device import Device

__all__ = ["device_key", "declare_device", "pack", "unpack"]

log = logging.getLogger(__name__)


def device_key(name: str) -> str:
    return f"scanctl/plant/{name}/device"


def pack(arrays: dict, header: dict) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, header=np.array(json.dumps(header)), **arrays)
    return buf.getvalue()


def unpack(data: bytes) -> tuple[dict, dict]:
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        return {k: z[k] for k in z.files if k != "header"}, json.loads(str(z["header"]))


def _handle(dev: Device, op: str, body: bytes) -> bytes:
    if op == "upload":
        return json.dumps(dev.upload(body)).encode()
    if op in ("start", "status", "cancel", "interrupt"):
        return json.dumps(getattr(dev, op)()).encode()
    if op == "chunk":
        status, n, arrays = dev.poll(int(json.loads(body or b"{}").get("from", 0)))
        return pack(arrays, {"n": n, "status": status})
    if op == "recording":
        r = dev.recording()
        return pack({k: v for k, v in r.items() if isinstance(v, np.ndarray)},
                    {"outcome": r["outcome"], "n_ramp": r["n_ramp"]})
    raise ConfigError("op", f"unknown device operation {op!r}")


def _load_device(model, opts) -> Device | None:
    found = [ep for ep in entry_points(group="scanctl.device_firmware") if ep.name == "sil"]
    if not found:
        return None
    firmware, accept = found[0].load()(model, opts.sensor, opts.dac)
    return Device(firmware, accept)


def declare_device(session, name: str, model, opts) -> list:
    """Declare the device's queryable on ``session``. Its firmware loads at the first query (a
    plant process that never serves a device does not pay for importing the controller)."""
    key = device_key(name)
    dev: list[Device | None] = []

    def on_query(query) -> None:
        raw = query.payload.to_bytes() if query.payload is not None else b""
        op, _, body = raw.partition(b"\n")
        try:
            if not dev:
                dev.append(_load_device(model, opts))
            if dev[0] is None:
                raise ServiceError("this plant process has no device firmware installed")
            query.reply(key, _handle(dev[0], op.decode("utf-8", "replace"), body))
        except (ConfigError, ServiceError) as exc:
            query.reply_err(json.dumps({"error": getattr(exc, "reason", str(exc)),
                                        "field": getattr(exc, "field", None)}))
        except Exception as exc:  # a bug must not take the plant down: said, and refused
            log.exception("device: %s", op)
            query.reply_err(json.dumps({"error": f"{type(exc).__name__}: {exc}", "field": None}))

    return [session.declare_queryable(key, on_query)]
