"""Drivers as plug-ins and the driver contract (``scanctl drivers``, ``scanctl driver check``).

The check runs on both shipped backends (the in-process plant; a real plant process over Zenoh on
loopback) and on a fake card (tests/contract_card.py) that passes, then breaks each rule in turn:
each break must fail with the rule's name and the reason.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from plant_sim.schema import ConfigError
from scanctl.cli.main import main
from scanctl.runtime.backends import driver_factory

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def register(site: Path, name: str = "card", target: str = "contract_card:KIND",
             dist: str = "card-test") -> Path:
    """A distribution's metadata registering ``name`` under scanctl.drivers, on ``site``."""
    d = site / f"{dist.replace('-', '_')}-0.3.dist-info"
    d.mkdir(parents=True)
    (d / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 0.3\n")
    (d / "entry_points.txt").write_text(f"[scanctl.drivers]\n{name} = {target}\n")
    return site


@pytest.fixture
def card(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(register(tmp_path / "site")))
    return tmp_path


def scanner(tmp_path: Path, backend: dict, name: str = "sc") -> Path:
    raw = yaml.safe_load((CONFIGS / "scanner-sil.yaml").read_text())
    raw["scanner"]["design_model"] = str(CONFIGS / "tube-nominal.yaml")
    raw["scanner"]["plant_model"] = str(CONFIGS / "tube-test.yaml")
    raw["backend"] = backend
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(raw))
    return p


def run(capsys, *argv: str) -> tuple[int, dict]:
    code = main(list(argv) + ["--json"])
    out = capsys.readouterr().out.strip().splitlines()
    return code, json.loads(out[-1]) if out else {}


def test_shipped_kinds_and_a_plugin_are_listed_with_their_package(card, capsys):
    code, out = run(capsys, "drivers")
    assert code == 0
    rows = {r["name"]: r for r in out["drivers"]}
    assert rows["sim"]["package"] == rows["zenoh"]["package"] == "scanctl"
    assert rows["card"]["package"] == "card-test" and rows["card"]["version"] == "0.3"
    assert rows["card"]["summary"].startswith("a fake DAQ card")
    assert {s["name"] for s in rows["card"]["settings"]} == {"breaks", "watchdog_s"}


def test_an_unknown_kind_names_backend_kind_and_lists_the_installed(card, capsys):
    with pytest.raises(ConfigError) as e:
        driver_factory(None, "nocard")
    assert e.value.field == "backend.kind"
    assert all(k in e.value.reason for k in ("card", "device", "sim", "zenoh"))
    with pytest.raises(ConfigError) as e:
        driver_factory("nocard")
    assert e.value.field == "--backend"
    code, out = run(capsys, "driver", "check", "nocard")
    assert code == 2 and "nocard" in out["error"]


def test_a_plugins_section_is_checked_with_dotted_fields(card, capsys):
    for section, field in (({"watchdog_s": -1}, "backend.card.watchdog_s"),
                           ({"bogus": 1}, "backend.card.bogus"),
                           ({"breaks": "everything"}, "backend.card.breaks")):
        sc = scanner(card, {"kind": "card", "card": section})
        code, out = run(capsys, "driver", "check", "card", "--scanner", str(sc))
        assert code == 2 and out["field"] == field, out


def test_the_backend_section_keeps_its_zenoh_keys_and_refuses_a_bad_kind(tmp_path):
    from plant_sim.sil.link import parse_backend

    kind, s = parse_backend({"kind": "card", "name": "tube3", "card": {"watchdog_s": 0.5}})
    assert kind == "card" and s.name == "tube3" and s.sections == {"card": {"watchdog_s": 0.5}}
    with pytest.raises(ConfigError) as e:
        parse_backend({"kind": "Card!"})
    assert e.value.field == "backend.kind"
    with pytest.raises(ConfigError) as e:
        parse_backend({"endpiont": "tcp/127.0.0.1:7447"})  # a typo is still an unknown key
    assert e.value.field == "backend.endpiont"


def test_the_fake_card_keeps_every_rule(card, capsys):
    sc = scanner(card, {"kind": "card"})
    code, out = run(capsys, "driver", "check", "card", "--scanner", str(sc))
    assert code == 0, out
    status = {r["rule"]: r["status"] for r in out["rules"]}
    assert set(status.values()) == {"pass"}, status  # it stamps, has a watchdog, a period, a plug


# each break: the rules it must fail (a stop rule's break shows in every stop it spoils)
BROKEN = {
    "channels": ["channels"],
    "clamp": ["clamp"],
    "slew": ["slew"],
    "non_finite": ["non_finite", "stop_fault"],  # the fault never comes: the loop runs on
    "stops": ["clamp", "stop_end", "stop_cancel", "stop_fault", "stop_interrupt"],  # last_command kept stale
    "fault_class": ["non_finite", "stop_fault"],
    "sigint": ["stop_interrupt"],
    "watchdog": ["watchdog"],
    "min_period": ["min_period"],
    "stale": ["stale"],
    "errors": ["errors"],
}


@pytest.mark.parametrize("breaks", sorted(BROKEN))
def test_each_broken_rule_fails_naming_the_rule(card, capsys, breaks):
    sc = scanner(card, {"kind": "card", "card": {"breaks": breaks}})
    code, out = run(capsys, "driver", "check", "card", "--scanner", str(sc))
    assert code == 1
    assert sorted(out["failed"]) == sorted(BROKEN[breaks]), out
    for r in out["rules"]:
        if r["status"] == "fail":
            assert r["message"], r
    # the people's output names the rule and why
    main(["driver", "check", "card", "--scanner", str(sc), "--rule", BROKEN[breaks][0]])
    text = capsys.readouterr().out
    assert f"FAIL {BROKEN[breaks][0]}" in text and "FAILED" in text


def test_the_in_process_plant_keeps_the_contract(tmp_path, capsys, test_model, nominal_model):
    code, out = run(capsys, "driver", "check", "sim", "--scanner", str(scanner(tmp_path, {"kind": "sim"})))
    assert code == 0, out
    skipped = {r["rule"]: r["message"] for r in out["rules"] if r["status"] == "skip"}
    # an in-process plant advances only when written: no watchdog, no real-time period; it does
    # not stamp its samples (until the compiled tick's driver does: then the rule runs)
    assert {"watchdog", "min_period"} <= set(skipped) <= {"watchdog", "min_period", "stale"}
    assert all(skipped.values())


def test_a_plant_process_over_zenoh_keeps_the_contract(tmp_path, capsys, test_model, nominal_model):
    """Real plant processes on loopback: a standing lockstep one (started once, every lockstep rule
    against it), and the embedded default for what needs the real-time plant (its watchdog, its
    measured period) and a plant killed mid-run (errors). ~15 s: every rule opens a fresh driver,
    and an embedded plant costs a process start."""
    from test_sil import plant

    embedded = scanner(tmp_path, {"kind": "zenoh"}, "embedded")
    lockstep_rules = ["channels", "clamp", "slew", "non_finite", "stop_end", "stop_cancel", "stop_fault",
                      "stop_interrupt", "stale"]
    with plant(embedded, "tube0") as (_, endpoint):
        standing = scanner(tmp_path, {"kind": "zenoh", "endpoint": endpoint}, "standing")
        code, out = run(capsys, "driver", "check", "zenoh", "--scanner", str(standing),
                        *[a for r in lockstep_rules for a in ("--rule", r)])
    assert code == 0, out
    code, out2 = run(capsys, "driver", "check", "zenoh", "--scanner", str(embedded),
                     "--rule", "watchdog", "--rule", "min_period", "--rule", "errors")
    assert code == 0, [r for r in out2["rules"] if r["status"] == "fail"]
    status = {r["rule"]: r["status"] for r in out["rules"] + out2["rules"]}
    assert all(status[r] == "pass" for r in ("watchdog", "min_period", "errors", "stop_interrupt")), status
