"""Cohort throughput (on demand): 8 small phantoms, one after another vs 2 workers.

    python tests/bench/bench_batch.py [--subjects 8] [--pixel-mm 3.0] [--executor local|dask]

Eight phantom variants/seeds on a coarse grid (3 mm voxels, one sample per voxel), the CT route with
renders off, each batch with its own empty stage cache (so every subject is computed): first with
``jobs: 1`` (the serial baseline, measured in the same run), then with ``jobs: 2``. Prints both wall
times and their ratio (target ≤ 0.6).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from pipeline.batch import run_batch

VARIANTS = ("normal", "prognathic", "retrognathic", "asymmetric", "scaled-up", "scaled-down", "thick-soft-tissue",
            "rotated")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--subjects", type=int, default=8)
    ap.add_argument("--pixel-mm", type=float, default=3.0)
    ap.add_argument("--executor", choices=["local", "dask"], default="local")
    a = ap.parse_args()
    from sample_volumes.phantom import make_phantom, write_phantom
    from sample_volumes.presets import preset_params

    root = Path(tempfile.mkdtemp(prefix="bench-batch-"))
    subjects = []
    for i in range(a.subjects):
        v = VARIANTS[i % len(VARIANTS)]
        sid = f"{v}-{i}"
        ph = make_phantom(preset_params(v, seed=i, pixel_mm=a.pixel_mm, slice_mm=a.pixel_mm, supersample=1))
        write_phantom(ph, root / "data" / sid, nrrd=False, truth=False, modalities=False)
        subjects.append({"id": sid, "inputs": {"ct": f"data/{sid}/ct"}})
    (root / "base.yaml").write_text(yaml.safe_dump({"stages": {"render_model": {"enabled": False}}}))
    walls = {}
    for jobs in (1, 2):
        doc = {"base": "base.yaml", "output": f"runs/jobs{jobs}", "subjects": subjects,
               "executor": {"kind": a.executor, "jobs": jobs}}  # fmt: skip
        (root / f"jobs{jobs}.yaml").write_text(yaml.safe_dump(doc))
        os.environ["HEADMODEL_CACHE"] = str(root / f"cache{jobs}")
        t0 = time.perf_counter()
        rows = run_batch(root / f"jobs{jobs}.yaml", echo=lambda _m: None)
        walls[jobs] = time.perf_counter() - t0
        ok = sum(r["status"] == "ok" for r in rows)
        print(f"jobs={jobs}: {walls[jobs]:.1f} s for {len(rows)} subjects ({ok} ok), "
              f"mean subject {sum(r['wall_s'] for r in rows) / len(rows):.1f} s", flush=True)  # fmt: skip
    print(f"ratio 2 workers / serial: {walls[2] / walls[1]:.2f} (target <= 0.6)")


if __name__ == "__main__":
    main()
