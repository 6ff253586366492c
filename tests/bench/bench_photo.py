"""Photo route figures (on demand): profile landmarks, and the fitting choices side by side.

    python tests/bench/bench_photo.py [--variants prognathic scaled-up asymmetric thick-soft-tissue] [--markdown]

For each phantom variant: the frontal and profile photos of ``headmodel phantom`` (perspective
renders at 1 m, 85 mm lens) with the exact 63 frontal points; the profile landmarks traced by
curvature (error against the truth, mm at the midline); then the template fitted with each skin
method (linear, rbf) and each skull method (depths with the T-Table, depths with the template's own
depths, the paper's rough scaling), scaled by the camera, and once by the population
interpupillary distance instead (no camera). Surfaces: mean / p95 symmetric distance to the exact
surfaces above z = -100 mm (as tests/test_photo.py), the skull parts pooled.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

VARIANTS = ["prognathic", "scaled-up", "asymmetric", "thick-soft-tissue"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--variants", nargs="+", default=VARIANTS)
    ap.add_argument("--markdown", action="store_true", help="also print the tables in Markdown (docs/validation.md)")
    a = ap.parse_args()
    import json

    from pipeline.data import SKULL_PART_NAMES, InputPath
    from sample_volumes.anatomy import build_anatomy
    from sample_volumes.phantom import write_photos
    from sample_volumes.presets import preset_params
    from sample_volumes.surfaces import exact_surface
    from sample_volumes.truth_landmarks import phantom_landmarks
    from stages.io.photo_files import (
        PhotoScale,
        ReadFrontalParams,
        ReadProfileParams,
        read_frontal_photo,
        read_profile_photo,
    )
    from stages.mesh.distance import point_to_surface_mm
    from stages.photo.fit import PhotoFitParams, fit_photo_model
    from stages.report.targets import CEPH

    def dist(m, t) -> np.ndarray:
        z = CEPH.compare_above_z_mm
        ka, kb = m.vertices_mm[:, 2] > z, t.vertices_mm[:, 2] > z
        return np.concatenate([point_to_surface_mm(m.vertices_mm[ka], t), point_to_surface_mm(t.vertices_mm[kb], m)])

    parts = SKULL_PART_NAMES
    result: dict[str, dict] = {}
    for variant in a.variants:
        t0 = time.perf_counter()
        an = build_anatomy(preset_params(variant).anatomy_shape())
        lms, _ = phantom_landmarks(an)
        truth = {p: exact_surface(an.parts[p], p, step_mm=1.5) for p in ("skin", *parts)}
        tmp = Path(tempfile.mkdtemp())
        write_photos(SimpleNamespace(anatomy=an), tmp, lms, exact_surface(an.parts["skin"], "skin", step_mm=1.0))
        ph = tmp / "photos"
        side = json.loads((ph / "profile.json").read_text())
        run = {}
        fits = {}
        eyes_y = np.mean([lms[n].position_mm[1] for n in ("En_R", "En_L", "Ex_R", "Ex_L")])
        fscale = PhotoScale(camera_distance_mm=eyes_y + 1000.0, focal_length_mm=85.0)
        pscale = PhotoScale(camera_distance_mm=1000.0, focal_length_mm=85.0)
        frontal = read_frontal_photo(
            InputPath(ph / "frontal.png", "file"),
            InputPath(ph / "frontal_points.csv", "file"),
            params=ReadFrontalParams(scale=fscale),
        )
        frontal_pop = read_frontal_photo(
            InputPath(ph / "frontal.png", "file"),
            InputPath(ph / "frontal_points.csv", "file"),
            params=ReadFrontalParams(),
        )
        profile = read_profile_photo(InputPath(ph / "profile.png", "file"), params=ReadProfileParams(scale=pscale))
        profile_free = read_profile_photo(InputPath(ph / "profile.png", "file"), params=ReadProfileParams())
        px_mm = 1000.0 / side["camera"]["focal_px"]
        err = {
            n: round(float(np.hypot(*np.subtract(profile.points.points_px[n], side["points_px"][n])) * px_mm), 2)
            for n in side["points_px"]
            if n in profile.points.points_px
        }
        print(f"\n{variant}: profile landmark error (mm) {err}")
        combos = [
            ("linear", "depths", "t-table", frontal, profile),
            ("rbf", "depths", "t-table", frontal, profile),
            ("linear", "depths", "template", frontal, profile),
            ("linear", "scaling", "t-table", frontal, profile),
            ("linear", "depths", "t-table", frontal_pop, profile_free),
        ]
        for skin_m, skull_m, table, fr, pr in combos:
            params = PhotoFitParams(skin_method=skin_m, skull_method=skull_m, depth_table=table)
            surfaces, _, rep = fit_photo_model(fr, pr, params=params)
            ds = dist(surfaces["skin"], truth["skin"])
            dk = np.concatenate([dist(surfaces[p], truth[p]) for p in parts])
            scale = "camera" if fr.camera else "population IPD"
            key = f"skin {skin_m:6s} skull {skull_m:7s} {table if skull_m == 'depths' else '':8s} scale {scale}"
            run[key] = (ds.mean(), np.percentile(ds, 95), dk.mean(), np.percentile(dk, 95), rep["fusion"]["scale"])
            fits[(skin_m, skull_m, table, scale)] = tuple(float(v) for v in run[key][:4])
        for k, (sm, sp, km, kp, sc) in run.items():
            print(f"  {k}: skin {sm:.2f} / {sp:.2f} mm, skull {km:.2f} / {kp:.2f} mm (mean / p95), scale {sc}")
        print(f"  ({time.perf_counter() - t0:.0f} s)")
        result[variant] = {"profile_mm": err, "fits": fits}
    if a.markdown:
        print("\n" + markdown(result, a))


#: the fitted-model table's columns as docs/validation.md shows them: heading, the fit (skin method,
#: skull method, depth table, scale) and the surface whose mean / p95 it gives
FIT_COLUMNS = (
    ("skin `linear`", ("linear", "depths", "t-table", "camera"), "skin"),
    ("skin `rbf`", ("rbf", "depths", "t-table", "camera"), "skin"),
    ("skull `depths` T-Table", ("linear", "depths", "t-table", "camera"), "skull"),
    ("skull `depths` template", ("linear", "depths", "template", "camera"), "skull"),
    ("skull `scaling`", ("linear", "scaling", "t-table", "camera"), "skull"),
)
POPULATION_FIT = ("linear", "depths", "t-table", "population IPD")


def markdown(result: dict[str, dict], args: argparse.Namespace) -> str:
    """The bench's tables for docs/validation.md: each variant's profile landmark errors, then its
    fitted model per skin and skull method (mean / p95 mm), headed by the command, machine, day and commit.

    ``result`` maps each variant to ``profile_mm`` (landmark -> mm) and ``fits`` ((skin method,
    skull method, depth table, scale) -> (skin mean, skin p95, skull mean, skull p95), mm).
    """
    from stages.report.markdown import markdown_table
    from stages.report.targets import CEPH

    command = "python tests/bench/bench_photo.py"
    if args.variants != VARIANTS:
        command += " --variants " + " ".join(args.variants)
    names = list(dict.fromkeys(n for r in result.values() for n in r["profile_mm"]))
    rows = [(v, *(r["profile_mm"].get(n) for n in names)) for v, r in result.items()]
    text = markdown_table(("variant", *names), rows, command=command, digits=2)
    text += "\nThe profile landmarks traced on the profile photo, error against the truth (mm at the midline).\n"

    def cell(fits: dict, fit: tuple, i: int, j: int) -> str | None:
        return f"{fits[fit][i]:.2f} / {fits[fit][j]:.2f}" if fit in fits else None

    rows = []
    for v, r in result.items():
        cells = [cell(r["fits"], fit, *((0, 1) if part == "skin" else (2, 3))) for _h, fit, part in FIT_COLUMNS]
        rows.append((v, *cells, cell(r["fits"], POPULATION_FIT, 0, 2)))
    header = ("variant", *(h for h, _f, _p in FIT_COLUMNS), "population IPD scale (skin / skull mean)")
    text += (f"\nThe fitted model against the exact surfaces above z = {CEPH.compare_above_z_mm:g} mm, mean / p95 mm "
             "(skull parts pooled):\n\n")  # fmt: skip
    return text + markdown_table(header, rows)


if __name__ == "__main__":
    main()
