"""The access control of a secured lab (``scanctl lab init``): default deny, a policy per
certificate common name (Zenoh's ``access_control``, read by a router or peer at start only).

Zenoh allows a message when some allow rule of the sender's subject names its kind and flow and a
key expression that *includes* the message's, and no deny rule of that subject does (a deny
wins); a message no rule names gets ``default_permission``, here ``deny``, in both flows. So a
user may ask only what its rules name, and never on a wider key (``scanctl/a/as/*/...``) than
they do. See :mod:`scanctl.service.lab` for the roles.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

__all__ = ["ALL_MESSAGES", "Member", "router_acl", "plant_acl"]

ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]


@dataclass(frozen=True)
class Member:
    """A user of the lab: certificate common name, role, the scanners it may drive."""

    name: str
    role: str
    scanners: tuple[str, ...] = ()


def _rule(rid: str, permission: str, flows: list[str], messages: list[str], keys: list[str]) -> dict:
    return {"id": rid, "permission": permission, "flows": flows, "messages": messages, "key_exprs": keys}


def _user_rules(m: Member) -> list[dict]:
    read_q = ["scanctl/*/info", "scanctl/*/jobs", "scanctl/*/jobs/*"]
    rules = [
        _rule(f"{m.name}-read", "allow", ["ingress"], ["query"], read_q),
        _rule(f"{m.name}-alive", "allow", ["ingress"], ["liveliness_query", "declare_liveliness_subscriber"],
              ["scanctl/*/alive"]),
        _rule(f"{m.name}-watch", "allow", ["ingress"], ["declare_subscriber"],
              ["scanctl/*/events", "scanctl/*/state"]),
        _rule(f"{m.name}-hear", "allow", ["egress"], ["reply"], read_q),
        _rule(f"{m.name}-hear-pub", "allow", ["egress"], ["put"], ["scanctl/*/events", "scanctl/*/state"]),
        _rule(f"{m.name}-hear-alive", "allow", ["egress"], ["liveliness_token"], ["scanctl/*/alive"]),
        # a deny wins over every allow: no plain submit (it names no one), nothing served or published
        _rule(f"{m.name}-never", "deny", ["ingress"], ["query"],
              ["scanctl/*/jobs/submit", "scanctl/plant/**"]),
        _rule(f"{m.name}-never-serve", "deny", ["ingress"],
              ["put", "delete", "reply", "declare_queryable", "liveliness_token"], ["scanctl/**"]),
    ]
    if m.role == "operator":
        own = [f"scanctl/{s}/as/{m.name}/jobs" for s in m.scanners]
        rules += [_rule(f"{m.name}-drive", "allow", ["ingress"], ["query"],
                        [k + tail for k in own for tail in ("/submit", "/*/cancel")]),
                  _rule(f"{m.name}-hear-drive", "allow", ["egress"], ["reply"], [k + "/**" for k in own])]
    return rules


def _daemon_rules(s: str) -> list[dict]:
    mine = [f"scanctl/{s}/**", f"scanctl/plant/{s}/**"]
    return [_rule(f"daemon-{s}-own", "allow", ["ingress", "egress"], ALL_MESSAGES, mine),
            # what the router may tell it of others: queries and subscriptions that reach its keys
            _rule(f"daemon-{s}-hear", "allow", ["egress"], ALL_MESSAGES, ["scanctl/**"])]


def _plant_rules(s: str) -> list[dict]:
    return [_rule(f"plant-{s}-own", "allow", ["ingress", "egress"], ALL_MESSAGES, [f"scanctl/plant/{s}/**"])]


def _acl(groups: list[tuple[str, list[dict]]]) -> dict[str, Any]:
    rules, subjects, policies = [], [], []
    for cn, rs in groups:
        rules += rs
        subjects.append({"id": cn, "cert_common_names": [cn]})
        policies.append({"id": f"{cn}-policy", "rules": [r["id"] for r in rs], "subjects": [cn]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def router_acl(scanners: Sequence[str], users: Sequence[Member]) -> dict[str, Any]:
    """The router's ``access_control``: default deny, a policy per certificate common name.

    Parameters
    ----------
    scanners : the scanner names (a daemon and a plant each).
    users : the users and their roles.
    """
    groups = [(f"daemon-{s}", _daemon_rules(s)) for s in scanners]
    groups += [(f"plant-{s}", _plant_rules(s)) for s in scanners]
    groups += [(m.name, _user_rules(m)) for m in users]
    return _acl(groups)


def plant_acl(scanner: str) -> dict[str, Any]:
    """A plant's own ``access_control``: only its daemon (``daemon-<s>``), on its keys."""
    return _acl([(f"daemon-{scanner}", [_rule(f"daemon-{scanner}-drives", "allow", ["ingress", "egress"],
                                              ALL_MESSAGES, [f"scanctl/plant/{scanner}/**"])])])
