"""Wall time of ``scanctl commission`` on the in-process plant (the SIL test tube from the FE
nominal design model), in this process: one JSON object.

    .venv/bin/python bench/commission.py          # goal: wall <= 60 s, plant time <= 10 s
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import yaml

from scanctl.config.scanner import default_configs_dir, load_scanner
from scanctl.identify.commission import commission
from scanctl.runtime.run import sim_driver


def main() -> None:
    configs = default_configs_dir()
    with tempfile.TemporaryDirectory() as d:
        raw = yaml.safe_load((configs / "scanner-sil.yaml").read_text())
        raw["scanner"].update(design_model=str(configs / "tube-nominal.yaml"),
                              plant_model=str(configs / "tube-test.yaml"))
        (Path(d) / "sc.yaml").write_text(yaml.safe_dump(raw))
        sc = load_scanner(Path(d) / "sc.yaml")
        sc.design_model()  # the FE builds are not commissioning's (cached after the first run)
        t0 = time.perf_counter()
        res = commission(sc, sim_driver, Path(d) / "out", [configs / "jobs" / "paper-raster.yaml"])
        wall = time.perf_counter() - t0
        print(json.dumps({"ok": res.ok, "wall_s": wall, "plant_time_s": res.plant_time_s,
                          "identify_wall_s": res.ident.wall_s, "misfit": res.ident.fit.misfit,
                          "modes": int(res.ident.fit.model.n_modes)}))


if __name__ == "__main__":
    main()
