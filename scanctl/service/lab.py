"""``scanctl lab init``: a lab network that lets no one in — mutual TLS on every link, access control
that denies by default, and roles by certificate common name.

``scanctl lab init DIR --scanners a,b --users alice:operator=a,bob:observer`` writes into ``DIR``:

- ``ca.crt`` and ``ca.key`` (the lab's CA; keep ``ca.key`` off the lab network), and a key and
  certificate per member (:mod:`scanctl.service.pki`): ``router``, ``daemon-<s>`` and
  ``plant-<s>`` per scanner, ``<user>`` per user;
- ``router.json5`` (``scanctl router --zenoh-config``): listens on ``--router`` over ``tls/``,
  requires a client certificate of this CA (``enable_mtls``) and applies the access control below;
- ``daemon-<s>.json5`` (``scanctl daemon --zenoh-config``): connects to the router with
  ``daemon-<s>``'s certificate and listens nowhere; ``driver-<s>.json5`` (the scanner's
  ``backend.zenoh_config``): the daemon's link to its plant, with the same certificate;
  ``plant-<s>.json5`` (``plant-sim serve --zenoh-config``): the plant listens over ``tls/`` and
  lets only ``daemon-<s>`` in; ``scanner-<s>.yaml``: the ``--scanner`` base file with the lab's
  names, endpoints and files filled in;
- ``<user>.json5`` (``scanctl submit|status|cancel|scanners|watch --zenoh-config``): connects to
  the router with ``<user>``'s certificate.

Roles (enforced by the router; every message no rule allows is dropped):

- ``observer``: ``scanctl scanners``, ``status`` and ``watch`` on every scanner (queries of
  ``scanctl/*/info``, ``scanctl/*/jobs``, ``scanctl/*/jobs/<id>``; liveliness of
  ``scanctl/*/alive``; subscriptions to ``scanctl/*/events`` and ``scanctl/*/state``);
- ``operator`` (``alice:operator=a+b``; ``alice:operator`` drives every scanner): as observer,
  and submit and cancel on the scanners named, under its own name only:
  ``scanctl/<s>/as/<user>/jobs/submit`` and ``scanctl/<s>/as/<user>/jobs/<id>/cancel``;
- ``daemon`` (``daemon-<s>``): everything on ``scanctl/<s>/**`` and its plant's
  ``scanctl/plant/<s>/**``; the only member that may declare queryables, reply or publish there;
- ``plant`` (``plant-<s>``): its own ``scanctl/plant/<s>/**`` only.

Every user is denied the plain ``scanctl/<s>/jobs/submit`` and any publication, reply or
queryable under ``scanctl/**`` (a deny rule wins over any allow). Zenoh checks that a message's
key expression is *included* in a rule's, so a wildcard query (``scanctl/a/as/*/jobs/submit``)
is refused too.

**Who did what.** A Zenoh query shows its queryable no authenticated identity: ``Query.source_info``
is ``None`` unless the querier sets it, and then holds the querier's Zenoh id, which a session
chooses itself (config ``id``); an attachment is whatever the client wrote. What is authenticated
is the key: the router lets ``alice``'s certificate query ``scanctl/a/as/alice/...`` and no one
else's, so a daemon that can only be reached through that router (it listens nowhere and
connects over ``tls/`` with a lab certificate: :func:`attributes_identity`) records the name in
the key as who submitted or cancelled the job.

**Refusals.** A query the router refuses is dropped: the client gets no reply, at once,
exactly as when no daemon serves that key. The client tells the two apart only from its own
config file (its role and scanners, in the file's ``metadata``): :func:`refusal` words it.
"""

from __future__ import annotations

import ipaddress
import json
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from plant_sim.schema import ConfigError
from plant_sim.sil.link import parse_endpoint
from scanctl.service.acl import Member, plant_acl, router_acl

__all__ = ["ROLES", "USER_ROLES", "Member", "LabPlan", "parse_scanners", "parse_users", "plan_lab",
           "init_lab", "router_acl", "plant_acl", "lab_identity", "attributes_identity", "refusal",
           "exposure", "identity_key", "file_endpoints"]

ROLES = ("observer", "operator", "daemon", "plant")
USER_ROLES = ("observer", "operator")
METADATA = "scanctl_lab"  # the key of the lab's block in a Zenoh config's free-form ``metadata``
_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")
_RESERVED = ("router", "plant", "as")  # a scanner named plant would take the plants' keys


def _check_name(name: str, field_: str) -> str:
    if not _NAME.fullmatch(name):
        raise ConfigError(field_, f"{name!r} is not a name: 1-64 letters, digits, '_' or '-'")
    return name


@dataclass(frozen=True)
class LabPlan:
    """Everything ``lab init`` makes, before it writes a file."""

    scanners: tuple[str, ...]
    users: tuple[Member, ...]
    router: str
    plants: dict[str, str] = field(default_factory=dict)
    hosts: tuple[str, ...] = ()


def parse_scanners(text: str, field_: str = "--scanners") -> tuple[str, ...]:
    """``a,b`` → ``("a", "b")``; each one Zenoh key chunk, none reserved, no repeats."""
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    if not names:
        raise ConfigError(field_, "name at least one scanner, e.g. --scanners a,b")
    for n in names:
        _check_name(n, field_)
        if n in _RESERVED:
            raise ConfigError(field_, f"{n!r} is reserved (scanctl/{n}/... has another use)")
    if len(set(names)) != len(names):
        raise ConfigError(field_, f"a scanner is named twice: {text}")
    return names


def parse_users(text: str, scanners: Sequence[str], field_: str = "--users") -> tuple[Member, ...]:
    """``alice:operator=a+b,bob:observer`` → members; ``name:operator`` drives every scanner."""
    out: list[Member] = []
    for item in (s.strip() for s in text.split(",") if s.strip()):
        name, _, role = item.partition(":")
        role, _, which = role.partition("=")
        _check_name(name, field_)
        if name in _RESERVED or name.startswith(("daemon-", "plant-")):
            raise ConfigError(field_, f"user {name!r}: names router, plant, as, daemon-* and plant-* "
                              "are the lab's own")
        if role not in USER_ROLES:
            raise ConfigError(field_, f"user {name!r}: role must be one of {', '.join(USER_ROLES)}, "
                              f"got {role!r}")
        drive: tuple[str, ...] = ()
        if role == "operator":
            drive = tuple(scanners) if not which else tuple(s for s in which.split("+") if s)
            unknown = sorted(set(drive) - set(scanners))
            if unknown or not drive:
                raise ConfigError(field_, f"user {name!r}: operator of unknown scanner(s) "
                                  f"{', '.join(unknown) or '(none)'}; scanners: {', '.join(scanners)}")
        elif which:
            raise ConfigError(field_, f"user {name!r}: an observer drives no scanner (drop ={which})")
        out.append(Member(name, role, drive))
    if len({m.name for m in out}) != len(out):
        raise ConfigError(field_, f"a user is named twice: {text}")
    return tuple(out)


_TLS_ENDPOINT = re.compile(r"tls/(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.-]+):([0-9]{1,5})")


def _tls_endpoint(ep: str, field_: str) -> str:
    m = _TLS_ENDPOINT.fullmatch(ep)
    if m is None or not 0 < int(m.group(2)) < 65536:
        raise ConfigError(field_, f"{ep!r}: a lab endpoint is tls/HOST:PORT (mutual TLS), e.g. "
                          "tls/127.0.0.1:7447 or tls/[::1]:7447, with a port 1-65535")
    parse_endpoint(ep, field_)
    return ep


def _host_of(ep: str) -> str:
    addr = ep.split("/", 1)[1].split("#")[0].split("?")[0]
    host = addr.rsplit(":", 1)[0]
    return host.strip("[]")


def plan_lab(scanners: str, users: str, router: str = "tls/127.0.0.1:7447", plants: str | None = None,
             hosts: Sequence[str] = ()) -> LabPlan:
    """Check every input of ``lab init`` (:class:`ConfigError` naming the flag) before writing.

    Parameters
    ----------
    scanners : ``a,b``.
    users : ``alice:operator=a,bob:observer``.
    router : the router's ``tls/`` endpoint.
    plants : ``a=tls/HOST:PORT,...``; a scanner not named gets the router's host and port + 1, + 2, ...
    hosts : further host names or addresses for the router's and plants' certificates.
    """
    names = parse_scanners(scanners)
    members = parse_users(users, names)
    _tls_endpoint(router, "--router")
    given: dict[str, str] = {}
    for item in (s.strip() for s in (plants or "").split(",") if s.strip()):
        s, _, ep = item.partition("=")
        if s not in names:
            raise ConfigError("--plants", f"{s!r} is not one of the scanners ({', '.join(names)})")
        given[s] = _tls_endpoint(ep, "--plants")
    host, port = _host_of(router), int(router.rsplit(":", 1)[1])
    fmt = f"[{host}]" if ":" in host else host
    eps = {s: given.get(s, f"tls/{fmt}:{port + 1 + i}") for i, s in enumerate(names)}
    for e in eps.values():
        _tls_endpoint(e, "--plants")  # a default past port 65535
    if len(set(eps.values()) | {router}) != len(names) + 1:
        raise ConfigError("--plants", f"two of the router and plants share an endpoint: {router}, "
                          + ", ".join(f"{s}={e}" for s, e in eps.items()))
    extra = tuple(dict.fromkeys([*hosts, host, *(_host_of(e) for e in eps.values())]))
    return LabPlan(names, members, router, eps, extra)


# ----- config files ------------------------------------------------------------------------


def _tls(folder: Path, cn: str, listen: bool) -> dict[str, Any]:
    side = "listen" if listen else "connect"
    return {"root_ca_certificate": str(folder / "ca.crt"), "enable_mtls": True,
            "verify_name_on_connect": True, "close_link_on_expiration": True,
            f"{side}_private_key": str(folder / f"{cn}.key"),
            f"{side}_certificate": str(folder / f"{cn}.crt")}


def _config(folder: Path, cn: str, *, listen: Sequence[str] = (), connect: Sequence[str] = (),
            acl: dict | None = None, meta: dict | None = None) -> dict[str, Any]:
    cfg: dict[str, Any] = {
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "listen": {"endpoints": list(listen)}, "connect": {"endpoints": list(connect)},
        "transport": {"link": {"tls": _tls(folder, cn, listen=bool(listen))}},
        "metadata": {"name": cn, METADATA: meta or {}},
    }
    if acl is not None:
        cfg["access_control"] = acl
    return cfg


def _write_json5(path: Path, cfg: dict[str, Any], what: str) -> Path:
    path.write_text(f"// {what}\n// written by `scanctl lab init` (JSON is json5)\n"
                    f"{json.dumps(cfg, indent=2)}\n")
    return path


def _scanner_yaml(base: Path, out: Path, s: str, plant_ep: str, driver: Path, router: str) -> None:
    raw = yaml.safe_load(base.read_text()) or {}
    sc = raw.setdefault("scanner", {})
    for k in ("design_model", "plant_model"):
        if isinstance(sc.get(k), str) and not Path(sc[k]).is_absolute():
            sc[k] = str((base.parent / sc[k]).resolve())
    sc["name"] = s
    raw["backend"] = {**(raw.get("backend") or {}), "kind": "zenoh", "endpoint": plant_ep, "name": s,
                      "zenoh_config": str(driver)}
    daemon = {k: v for k, v in (raw.get("daemon") or {}).items() if k != "listen"}
    raw["daemon"] = {**daemon, "connect": [router], "results_dir": str(out.parent / f"results-{s}")}
    out.write_text(f"# scanner {s} of the lab (from {base}); written by `scanctl lab init`\n"
                   + yaml.safe_dump(raw, sort_keys=False))


def _write_configs(folder: Path, plan: LabPlan, base_scanner: Path | None) -> dict[str, str]:
    files: dict[str, str] = {}
    acl = router_acl(plan.scanners, plan.users)
    files["router"] = str(_write_json5(folder / "router.json5", _config(
        folder, "router", listen=[plan.router], acl=acl, meta={"role": "router"}), "scanctl router"))
    for s in plan.scanners:
        d, p = f"daemon-{s}", f"plant-{s}"
        meta = {"role": "daemon", "scanner": s}
        files[d] = str(_write_json5(folder / f"{d}.json5",
                                    _config(folder, d, connect=[plan.router], meta=meta),
                                    f"scanctl daemon of scanner {s}"))
        driver = _write_json5(folder / f"driver-{s}.json5", _config(folder, d, meta=meta),
                              f"the link of scanner {s}'s daemon to its plant (backend.zenoh_config)")
        files[f"driver-{s}"] = str(driver)
        files[p] = str(_write_json5(folder / f"{p}.json5", _config(
            folder, p, listen=[plan.plants[s]], acl=plant_acl(s), meta={"role": "plant", "scanner": s}),
            f"plant-sim serve for scanner {s}"))
        if base_scanner is not None:
            out = folder / f"scanner-{s}.yaml"
            _scanner_yaml(base_scanner, out, s, plan.plants[s], driver, plan.router)
            files[f"scanner-{s}"] = str(out)
    for m in plan.users:
        meta = {"role": m.role, "user": m.name, "scanners": list(m.scanners)}
        files[m.name] = str(_write_json5(folder / f"{m.name}.json5", _config(
            folder, m.name, connect=[plan.router], meta=meta), f"{m.role} {m.name}'s clients"))
    return files


def init_lab(folder: str | Path, plan: LabPlan, base_scanner: str | Path | None = None,
             force: bool = False, update: bool = False) -> dict[str, Any]:
    """Write the lab's CA, certificates and configs into ``folder``; a summary of what it wrote.

    A folder that already holds a lab (``ca.key``) is left alone unless ``update`` or ``force``.
    ``update`` keeps its CA and every member certificate already there, issues the missing ones
    and rewrites every config from ``plan``: a user left out of ``plan`` keeps a certificate the
    router still accepts for TLS, but no policy names it any more, so default deny refuses its
    every message once the router is restarted with the new ``router.json5`` (Zenoh reads access
    control at start only). ``force`` makes a new CA, which locks out every member of the old one.

    Parameters
    ----------
    folder : the lab folder (created).
    plan : the checked inputs (:func:`plan_lab`).
    base_scanner : a scanner config to derive ``scanner-<s>.yaml`` from, or ``None``.
    force : replace a lab already there (a new CA).
    update : keep the CA and certificates of a lab already there; rewrite its configs.
    """
    from scanctl.service import pki

    folder = Path(folder).resolve()
    base = None if base_scanner is None else Path(base_scanner).resolve()
    if base is not None and not base.is_file():
        raise ConfigError("--scanner", f"file not found: {base}")
    have = (folder / "ca.key").exists()
    if have and not (force or update):
        raise ConfigError("DIR", f"{folder} already holds a lab (ca.key): pass --update to keep its CA and "
                          "rewrite its configs, or --force to make a new CA (every certificate of the old "
                          "one stops working)")
    folder.mkdir(parents=True, exist_ok=True)
    keep = have and update and not force
    ca = pki.load_authority(folder) if keep else pki.new_authority(folder)
    members = ["router", *(f"{r}-{s}" for s in plan.scanners for r in ("daemon", "plant")),
               *(m.name for m in plan.users)]
    issued = [cn for cn in members if not (keep and (folder / f"{cn}.crt").exists())]
    for cn in issued:
        pki.issue(ca, cn, folder, plan.hosts)
    files = _write_configs(folder, plan, base)
    return {"lab": str(folder), "ca": str(folder / "ca.crt"), "router": plan.router, "plants": plan.plants,
            "members": {m.name: {"role": m.role, "scanners": list(m.scanners)} for m in plan.users},
            "issued": issued, "files": files}


# ----- reading a lab config back: who am I, may the daemon attribute, exposure -----------------


def lab_identity(config_file: str | Path | None) -> dict[str, Any] | None:
    """The lab block (``metadata.scanctl_lab``) of a Zenoh json5 file: ``{"role", "user"?,
    "scanner"?, "scanners"?}``, or ``None`` (no file, or not a lab file)."""
    if not config_file:
        return None
    from plant_sim.sil.session import session_config

    meta = json.loads(session_config(config_file=config_file).get_json("metadata"))
    block = meta.get(METADATA) if isinstance(meta, dict) else None
    return block if isinstance(block, dict) and block.get("role") in (*ROLES, "router") else None


def identity_key(prefix: str, who: dict[str, Any] | None, key: str) -> str:
    """The key a client asks on: ``<prefix>/as/<user>/<key>`` for a lab user's submit and cancel
    (the router proves the name), ``<prefix>/<key>`` otherwise."""
    if who and who.get("user") and (key == "jobs/submit" or key.endswith("/cancel")):
        return f"{prefix}/as/{who['user']}/{key}"
    return f"{prefix}/{key}"


def file_endpoints(config_file: str | Path | None, which: str) -> list[str]:
    """The ``<which>/endpoints`` (``listen`` or ``connect``) a Zenoh json5 file names (``[]``: none)."""
    from plant_sim.sil.session import session_config

    if not config_file:
        return []
    value = json.loads(session_config(config_file=config_file).get_json(f"{which}/endpoints"))
    return [str(e) for e in value] if isinstance(value, list) else []


def attributes_identity(config_file: str | Path | None, scanner: str, listen: Sequence[str],
                        connect: Sequence[str]) -> tuple[bool, str]:
    """Whether a daemon may take the name in ``scanctl/<s>/as/<user>/...`` as proven, and why.

    Only when its config is the lab's for this scanner, it listens nowhere (no one reaches it
    but through the router) and every endpoint it connects to is ``tls/`` with a client
    certificate: then the router's access control is the only way in, and it lets each user
    ask under its own name only.
    """
    who = lab_identity(config_file)
    connect = [*connect, *file_endpoints(config_file, "connect")]
    if not who or who.get("role") != "daemon":
        return False, "its --zenoh-config is not a lab daemon's (scanctl lab init)"
    if who.get("scanner") != scanner:
        return False, f"its --zenoh-config is daemon-{who.get('scanner')}'s, not daemon-{scanner}'s"
    if listen:
        return False, f"it listens on {', '.join(listen)}: clients could reach it past the router"
    if not connect or not all(e.startswith("tls/") for e in connect):
        return False, f"it connects to {', '.join(connect) or 'nothing'}, not only over tls/"
    return True, "reached only through the router over mutual TLS"


def refusal(who: dict[str, Any] | None, scanner: str, key: str) -> str | None:
    """What a lab client's own config says about a query that got no reply: ``"<role> certificate
    '<user>' may not submit to scanner 'b'"``, or ``None`` when its role allows the query."""
    if not who or who.get("role") not in USER_ROLES:
        return None
    act = "submit to" if key == "jobs/submit" else "cancel on" if key.endswith("/cancel") else None
    if act is None:
        return None
    if who["role"] == "observer" or scanner not in (who.get("scanners") or []):
        drives = ", ".join(who.get("scanners") or []) or "none"
        return (f"{who['role']} certificate '{who.get('user')}' may not {act} scanner '{scanner}' "
                f"(it drives: {drives})")
    return None


def _loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def exposure(endpoints: Sequence[str], config_file: str | Path | None) -> list[str]:
    """Why listening on ``endpoints`` lets others in: each non-loopback endpoint that is not
    ``tls/``, or is ``tls/`` without client certificates (``enable_mtls``); ``[]`` when none."""
    mtls = False
    if config_file:
        from plant_sim.sil.session import session_config

        tls = json.loads(session_config(config_file=config_file).get_json("transport/link/tls"))
        mtls = bool(tls.get("enable_mtls")) if isinstance(tls, dict) else False
    out = []
    for ep in endpoints:
        parse_endpoint(ep, "endpoint")  # <protocol>/<address> before its host is read
        if _loopback(_host_of(ep)):
            continue
        if not ep.startswith(("tls/", "quic/")):
            out.append(f"{ep} is reachable from the network without TLS: anyone there may submit, cancel, "
                       "or pose as a daemon")
        elif not mtls:
            out.append(f"{ep} is TLS without client certificates (transport.link.tls.enable_mtls): anyone "
                       "who reaches it gets in")
    return out
