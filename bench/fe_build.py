"""Benchmark: build the nominal FE-modal model; compare the eigen-solve with bare eigsh.

Prints one JSON object. The baseline is scipy's own shift-invert (``eigsh(A, M=M, sigma=0)``
on the uncondensed saddle system, letting scipy factorise ``A - sigma M`` itself), run in
the same process on the same matrices, so the ratio holds on a shared, noisy machine.
"""

from __future__ import annotations

import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from plant_sim import cache  # noqa: E402
from plant_sim.fe.fem import eigenmodes, reduce_system, saddle  # noqa: E402
from plant_sim.fe.tube_config import load_tube_config  # noqa: E402


def peak_rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def main() -> None:
    os.environ["SCANCTL_CACHE"] = tempfile.mkdtemp(prefix="fe-bench-")
    cfg = load_tube_config(ROOT / "configs" / "tube-nominal.yaml")
    t0 = time.perf_counter()
    model, _, hit = cache.build_cached(cfg)
    total = time.perf_counter() - t0
    rss_build = peak_rss_gib()
    t0 = time.perf_counter()
    _, _, hit2 = cache.build_cached(cfg)
    t_hit = time.perf_counter() - t0

    r = reduce_system(cfg)
    k = cfg.modes
    t0 = time.perf_counter()
    lu = spla.splu(saddle(r))
    kii = spla.splu(r.Kii)
    lam, _ = eigenmodes(r, lu, k, kii)
    t_ours = time.perf_counter() - t0

    A = saddle(r)
    n_i = r.Kii.shape[0]
    Mfull = sp.block_diag([r.Ms, sp.csc_matrix((n_i, n_i))], format="csc")
    t0 = time.perf_counter()
    lam_b = spla.eigsh(A, k=k, M=Mfull, sigma=0.0, which="LM", return_eigenvectors=False)
    t_bare = time.perf_counter() - t0
    lam_b = np.sort(lam_b)
    print(json.dumps({
        "dofs": model.meta["dofs"],
        "dofs_constrained": model.meta["dofs_constrained"],
        "assembly_s": model.meta["assembly_s"],
        "eigen_s": model.meta["eigen_s"],
        "total_s": total,
        "cache_hit_s": t_hit,
        "cache_hit": bool(hit2 and not hit),
        "peak_rss_gib": rss_build,
        "peak_rss_gib_with_baseline": peak_rss_gib(),
        "eigen_factor_and_solve_s": t_ours,
        "baseline_bare_eigsh_s": t_bare,
        "ratio_bare_over_ours": t_bare / t_ours,
        "baseline_max_rel_eig_diff": float(np.max(np.abs(lam_b / lam - 1))),
        "f1_hz": float(model.f_hz[0]),
    }))


if __name__ == "__main__":
    main()
