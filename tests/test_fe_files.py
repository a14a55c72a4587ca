"""Model files, the cache, config validation and the model CLI."""

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

import plant_sim.cache as cache
from plant_sim.fe.tube_config import load_tube_config, parse_tube_config
from plant_sim.modal import load_model
from plant_sim.schema import ConfigError

CONFIGS = Path(__file__).resolve().parents[1] / "configs"

GOOD = yaml.safe_load((CONFIGS / "tube-nominal.yaml").read_text())


def bad(path: str, value):
    raw = json.loads(json.dumps(GOOD))
    keys = path.split(".")
    d = raw
    for k in keys[:-1]:
        d = d[k]
    if value is KeyError:
        del d[keys[-1]]
    else:
        d[keys[-1]] = value
    return raw


@pytest.mark.parametrize(
    "raw, field, words",
    [
        (bad("tube.colour", "red"), "tube.colour", "unknown key"),
        (bad("extra", 1), "extra", "unknown key"),
        (bad("tube.length", KeyError), "tube.length", "required"),
        (bad("tube.length", -0.05), "tube.length", "> 0"),
        (bad("tube.outer_diameter", 0.0), "tube.outer_diameter", "> 0"),
        (bad("tube.wall", 0.004), "tube.wall", "less than the outer radius"),
        (bad("tube.eccentricity", [0.0007, 0.0]), "tube.eccentricity", "smaller than the wall"),
        (bad("tube.eccentricity", [0.0]), "tube.eccentricity", "list of 2"),
        (bad("tube.material", "unobtainium"), "tube.material", "unknown material"),
        (bad("tube.length", "long"), "tube.length", "must be a number"),
        (bad("holder.mass", -1.0), "holder.mass", ">= 0"),
        (bad("holder.sample_mass", "heavy"), "holder.sample_mass", "number"),
        (bad("mesh.n_theta", 18), "mesh.n_theta", "multiple of 4"),
        (bad("mesh.n_z", 1.5), "mesh.n_z", "integer"),
        # each count within its bounds, together far past any machine's memory
        (bad("mesh", {"n_theta": 256, "n_z": 400, "n_r": 8}), "mesh", "819200 elements"),
        (bad("modes", 0), "modes", ">= 1"),
        (bad("damping", float("nan")), "damping", "finite"),
    ],
)
def test_bad_config_names_field(raw, field, words):
    with pytest.raises(ConfigError) as ei:
        parse_tube_config(raw)
    assert ei.value.field == field
    assert words in ei.value.reason


def test_bad_yaml_and_missing_file(tmp_path):
    p = tmp_path / "broken.yaml"
    p.write_text("tube: {length: 0.05\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_tube_config(p)
    with pytest.raises(ConfigError, match="cannot read"):
        load_tube_config(tmp_path / "absent.yaml")


def test_materials_file_beside_config_wins(tmp_path):
    shutil.copy(CONFIGS / "tube-nominal.yaml", tmp_path / "t.yaml")
    (tmp_path / "materials.yaml").write_text("PZT-5H: {density: 7500}\n")
    with pytest.raises(ConfigError) as ei:
        load_tube_config(tmp_path / "t.yaml")
    assert ei.value.field == "materials.PZT-5H.c11"


def test_model_round_trip(nominal_model, tmp_path):
    p = nominal_model.save(tmp_path / "m.npz")
    m = load_model(p)
    for k in ("omega_rad_s", "b", "c", "zeta", "static_gain_fe"):
        np.testing.assert_array_equal(getattr(m, k), getattr(nominal_model, k))
    assert m.axis == nominal_model.axis
    assert m.meta == json.loads(json.dumps(nominal_model.meta))
    with np.load(p) as z:
        assert {"omega_rad_s", "b", "c", "zeta"} <= set(z.files)
        assert z["b"].shape == (m.n_modes, 2) and z["c"].shape == (2, m.n_modes)


def test_cache_hit_returns_same_model_without_building(nominal_model, monkeypatch):
    cfg = load_tube_config(CONFIGS / "tube-nominal.yaml")

    def no_build(*a, **k):
        raise AssertionError("cache miss: the model was rebuilt")

    monkeypatch.setattr(cache, "build_model", no_build)
    m, path, hit = cache.build_cached(cfg)
    assert hit and path.exists()
    np.testing.assert_array_equal(m.omega_rad_s, nominal_model.omega_rad_s)
    # a different config is a different entry
    other = parse_tube_config(bad("damping", 0.01))
    assert cache.config_hash(other) != cache.config_hash(cfg)


def test_corrupt_cache_entry_is_rebuilt(model_cache, monkeypatch):
    raw = bad("modes", 2)
    raw["mesh"] = {"n_theta": 8, "n_z": 4}
    cfg = parse_tube_config(raw)
    _, path, hit = cache.build_cached(cfg)
    assert not hit
    path.write_bytes(b"not a zip file")
    m, path2, hit2 = cache.build_cached(cfg)
    assert not hit2 and path2 == path and m.n_modes == 2
    assert load_model(path).n_modes == 2


def test_two_builders_of_one_new_entry_build_it_once(model_cache, monkeypatch):
    """Two threads (each its own open file, so their ``flock`` locks exclude each other as two
    processes' do) miss the same new entry at once: one builds it (slowed down, so both are
    inside the miss together), the other waits on the entry's lock and loads what was built."""
    import threading

    raw = bad("modes", 3)
    raw["mesh"] = {"n_theta": 8, "n_z": 4}
    cfg = parse_tube_config(raw)
    real, builds = cache.build_model, []

    def slow_build(c):
        builds.append(threading.get_ident())
        time.sleep(0.5)
        return real(c)

    monkeypatch.setattr(cache, "build_model", slow_build)
    got: list = []
    threads = [threading.Thread(target=lambda: got.append(cache.build_cached(cfg))) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert len(got) == 2 and len(builds) == 1
    assert sorted(hit for _, _, hit in got) == [False, True]
    np.testing.assert_array_equal(got[0][0].omega_rad_s, got[1][0].omega_rad_s)


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda d: d.pop("b"), "b"),
        (lambda d: d.update(b=np.zeros((3, 2))), "b"),
        (lambda d: d.update(omega_rad_s=np.array([1.0, np.nan] + [1.0] * 10)), "omega_rad_s"),
        (lambda d: d.update(zeta=-d["zeta"]), "zeta"),
        (lambda d: d.update(axis=np.array(["q"] * 12)), "axis"),
    ],
)
def test_bad_model_file_names_array(nominal_model, tmp_path, mutate, field):
    p = nominal_model.save(tmp_path / "m.npz")
    with np.load(p) as z:
        d = {k: z[k] for k in z.files}
    mutate(d)
    np.savez(p, **d)
    with pytest.raises(ConfigError) as ei:
        load_model(p)
    assert ei.value.field.endswith(field)


def test_truncated_model_file(nominal_model, tmp_path):
    p = nominal_model.save(tmp_path / "m.npz")
    p.write_bytes(p.read_bytes()[:100])
    with pytest.raises(ConfigError, match="not a .*npz model file"):
        load_model(p)


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "scanctl.cli", *args],
                          capture_output=True, text=True, timeout=120)


def test_cli_build_json_and_human(nominal_model, tmp_path):
    out = tmp_path / "nominal.npz"
    r = run_cli("model", "build", str(CONFIGS / "tube-nominal.yaml"), "-o", str(out), "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    for key in ("f_hz", "axis", "static_gain_m_per_v", "coupling_db", "dofs", "build_s", "model_path"):
        assert key in s
    assert s["f_hz"] == sorted(s["f_hz"]) and s["cached"] is True
    assert s["static_gain_m_per_v"]["x"] == pytest.approx(nominal_model.static_gain_fe[0, 0])
    assert Path(s["model_path"]) == out and load_model(out).n_modes == len(s["f_hz"])
    r = run_cli("model", "build", str(CONFIGS / "tube-nominal.yaml"))
    assert r.returncode == 0 and "µm/V" in r.stdout and "coupling" in r.stdout


def test_cli_bad_config_exit_code(tmp_path):
    p = tmp_path / "t.yaml"
    p.write_text(yaml.safe_dump(bad("tube.wall", -1.0)))
    r = run_cli("model", "build", str(p), "--json")
    assert r.returncode == 2
    assert json.loads(r.stdout) == {"error": "must be > 0, got -1", "field": "tube.wall"}
    assert "tube.wall" in r.stderr


def test_cli_frf(nominal_model, tmp_path):
    p = nominal_model.save(tmp_path / "m.npz")
    csv = tmp_path / "frf.csv"
    r = run_cli("model", "frf", str(p), "--json", "--csv", str(csv))
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    f = np.array(d["f_hz"])
    assert f[0] == pytest.approx(10.0) and f[-1] == pytest.approx(20000.0)
    mag = np.array(d["x_to_x"]["mag_m_per_v"])
    # the resonance peak sits at the first bending mode, its height ~ G0 / (2 zeta)
    assert f[np.argmax(mag)] == pytest.approx(nominal_model.f_hz[0], rel=0.02)
    assert mag[0] == pytest.approx(nominal_model.static_gain()[0, 0], rel=1e-3)
    assert len(csv.read_text().splitlines()) == len(f) + 1
