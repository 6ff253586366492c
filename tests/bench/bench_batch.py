"""Cohort throughput (on demand): 8 small phantoms, one after another vs 2 workers.

    python tests/bench/bench_batch.py [--subjects 8] [--pixel-mm 3.0] [--executor local|dask] [--markdown]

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
SUBJECTS, PIXEL_MM = 8, 3.0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--subjects", type=int, default=SUBJECTS)
    ap.add_argument("--pixel-mm", type=float, default=PIXEL_MM)
    ap.add_argument("--executor", choices=["local", "dask"], default="local")
    ap.add_argument("--markdown", action="store_true", help="also print the tables in Markdown (docs/validation.md)")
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
    batches = {}
    for jobs in (1, 2):
        doc = {"base": "base.yaml", "output": f"runs/jobs{jobs}", "subjects": subjects,
               "executor": {"kind": a.executor, "jobs": jobs}}  # fmt: skip
        (root / f"jobs{jobs}.yaml").write_text(yaml.safe_dump(doc))
        os.environ["HEADMODEL_CACHE"] = str(root / f"cache{jobs}")
        t0 = time.perf_counter()
        rows = run_batch(root / f"jobs{jobs}.yaml", echo=lambda _m: None)
        walls[jobs] = time.perf_counter() - t0
        ok = sum(r["status"] == "ok" for r in rows)
        mean_s = sum(r["wall_s"] for r in rows) / len(rows)
        batches[jobs] = {"wall_s": walls[jobs], "subjects": len(rows), "ok": ok, "mean_subject_s": mean_s}
        print(f"jobs={jobs}: {walls[jobs]:.1f} s for {len(rows)} subjects ({ok} ok), "
              f"mean subject {mean_s:.1f} s", flush=True)  # fmt: skip
    print(f"ratio 2 workers / serial: {walls[2] / walls[1]:.2f} (target <= 0.6)")
    if a.markdown:
        print("\n" + markdown(batches, a))


def markdown(result: dict[int, dict], args: argparse.Namespace) -> str:
    """The bench's table for docs/validation.md: the batch one after another against two workers and
    their ratio, headed by the command, machine, day and commit.

    ``result`` maps the jobs (1, 2) to the batch's ``wall_s``, ``subjects``, ``ok`` and ``mean_subject_s``.
    """
    from stages.report.markdown import markdown_table

    command = "python tests/bench/bench_batch.py"
    if args.subjects != SUBJECTS:
        command += f" --subjects {args.subjects}"
    if args.pixel_mm != PIXEL_MM:
        command += f" --pixel-mm {args.pixel_mm:g}"
    if args.executor != "local":
        command += f" --executor {args.executor}"
    one, two = result[1], result[2]
    ratio = two["wall_s"] / one["wall_s"]
    header = ("subjects (ok: one after another / two workers)", "one after another (s)", "two workers (s)",
              "mean subject (s, one after another / two workers)", "ratio (target ≤ 0.6)")  # fmt: skip
    row = (f"{one['subjects']} ({one['ok']} / {two['ok']})", one["wall_s"], two["wall_s"],
           f"{one['mean_subject_s']:.1f} / {two['mean_subject_s']:.1f}", f"{ratio:.2f}: {'met' if ratio <= 0.6 else 'not met'}")  # fmt: skip
    return markdown_table(header, [row], command=command, digits=1)


if __name__ == "__main__":
    main()
