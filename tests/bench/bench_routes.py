"""Scan-route figures and the four routes side by side (on demand).

    python tests/bench/bench_routes.py [--variants prognathic asymmetric ...] [--routes-on prognathic] [--markdown]

For each variant (none is the template, the normal head): the phantom of ``headmodel phantom``
(CT at 1.6 × 1.6 × 2 mm, its DRR cephalograms at 0.5 mm film pixels with the exact landmark files,
rendered photos with their 63 points and the camera — the marked points with annotators' noise: σ 1 px
(0.5 mm) on the cephalometric landmarks, 2 px (~0.7 mm) on the photo points — and the simulated
surface scan: σ 0.3 mm
noise, holes, neck cut, vertex colours, an arbitrary pose per variant, written in metres for every
other variant). Runs ``run_scan.yaml`` (scan + cephalograms) and the scan alone, and prints, in the
scan's frame: the mean distance of the scan to the model's skin, skin / skull mean and p95 against
the exact surfaces, landmark mean (soft, bony), and wall time.

Then on one variant all four routes of Table 1 from ``run_all.yaml`` (forcing each route): the
table of skin, skull and landmark error per route, which must order as Table 1 does. Each route's
model is compared in the frame it declares, with the truth mapped into it: CT the scanner's (the
phantom's head pose in it), scan + cephalograms the scanner's (the scan's pose), cephalograms + photo
the Frankfort frame of the films' porions and orbitales (so the truth's own Frankfort frame), photos
the camera's head frame (the phantom's).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # run as a script: the repository's tests package

from pipeline.config import load_run_file
from pipeline.runner import StageCache, execute
from stages.ceph.cephalometry import frankfort_frame
from stages.io.meshes import read_mesh
from stages.mesh.distance import point_to_surface_mm
from tests.route_truth import SKULL_PARTS, model_figures

POSES = {  # (pose_deg, shift_mm, units) per variant: arbitrary, different each
    "prognathic": ((-25.0, 40.0, 160.0), (-300.0, 50.0, 1200.0), "m"),
    "retrognathic": ((10.0, -20.0, 35.0), (120.0, -40.0, 900.0), "mm"),
    "asymmetric": ((80.0, 5.0, -30.0), (0.0, 0.0, 600.0), "m"),
    "scaled-up": ((-5.0, 170.0, 10.0), (40.0, 400.0, -700.0), "mm"),
    "scaled-down": ((0.0, 0.0, 90.0), (10.0, 10.0, 10.0), "m"),
    "thick-soft-tissue": ((30.0, 30.0, 30.0), (-500.0, 200.0, 800.0), "mm"),
}


def make_case(variant: str, root: Path) -> tuple[Path, dict]:
    from sample_volumes.phantom import make_phantom, write_phantom
    from sample_volumes.presets import preset_params
    from sample_volumes.scan import ScanParams, simulate_scan, write_scan
    from sample_volumes.surfaces import exact_surface

    out = root / variant
    ph = make_phantom(preset_params(variant, pixel_mm=1.6, slice_mm=2.0))
    write_phantom(ph, out)
    pose_deg, shift, units = POSES[variant]
    an = ph.anatomy
    skin = exact_surface(an.parts["skin"], "skin", step_mm=1.0)
    scan, pose = simulate_scan(skin, an, ScanParams(seed=7, pose_deg=pose_deg, pose_shift_mm=shift, units=units))
    write_scan(out / "scan" / "scan.ply", scan, pose)
    # annotators' noise on the marked points (the exact ones would favour the routes that use them)
    from sample_volumes.phantom import ANNOTATOR_SIGMA_PX, jitter_marks

    for i, f in enumerate(("ceph/lateral_landmarks.csv", "ceph/pa_landmarks.csv")):
        jitter_marks(out / f, out / f, ANNOTATOR_SIGMA_PX["ceph"], seed=11 + i)
    f = out / "photos" / "frontal_points.csv"
    jitter_marks(f, f, ANNOTATOR_SIGMA_PX["photo"], seed=13)
    truth = {p: exact_surface(an.parts[p], p, step_mm=1.0) for p in ("skin", *SKULL_PARTS)}
    from sample_volumes.truth_landmarks import phantom_landmarks

    head, _ = phantom_landmarks(an)
    return out, {
        "truth": truth,
        "landmarks": {p.name: np.asarray(p.position_mm) for p in head.points},
        "pose": pose,
        "head_rotation": ph.params.head_rotation(),
    }


def run(folder: Path, yaml_name: str, overrides: list[str], cache: Path) -> tuple[Path, float]:
    cfg = load_run_file(folder / yaml_name, overrides)
    t0 = time.perf_counter()
    res = execute(cfg, cache=StageCache(cache))
    return res.output, time.perf_counter() - t0


VARIANTS = ["prognathic", "retrognathic", "asymmetric", "scaled-up"]
ROUTES_ON = "prognathic"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--variants", nargs="+", default=VARIANTS)
    ap.add_argument("--routes-on", default=ROUTES_ON)
    ap.add_argument("--markdown", action="store_true", help="also print the tables in Markdown (docs/validation.md)")
    a = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="bench-routes-"))
    cache = root / "cache"
    rows = []
    cases = {}
    for variant in a.variants:
        t0 = time.perf_counter()
        folder, info = make_case(variant, root)
        cases[variant] = (folder, info)
        print(f"\n{variant}: phantom + modalities in {time.perf_counter() - t0:.0f} s", flush=True)
        R, t = np.array(info["pose"]["R_head_to_scanner"]), np.array(info["pose"]["t_mm"])
        unit = 1000.0 if info["pose"]["units"] == "m" else 1.0
        scan = read_mesh(folder / "scan" / "scan.ply")
        for label, overrides in (
            ("scan+ceph", [f"output={root}/runs/{variant}-scan-ceph"]),
            ("scan only", [f"output={root}/runs/{variant}-scan", "inputs.cephalograms.lateral=null",
                           "inputs.cephalograms.pa=null"]),
        ):  # fmt: skip
            out, wall = run(folder, "run_scan.yaml", overrides, cache)
            fig = model_figures(out / "model", info["truth"], info["landmarks"], R, t)
            d = point_to_surface_mm(scan.vertices_mm * unit, read_mesh(out / "model" / "skin.vtp"))
            fig.update(scan_to_skin_mm=round(float(d.mean()), 3), wall_s=round(wall, 1))
            rows.append((variant, label, fig))
            print(f"  {label:<10} {json.dumps(fig)}", flush=True)
    print("\nScan routes (mm; scan's frame):")
    print(f"{'variant':<18}{'route':<11}{'scan->skin':>11}{'skin':>7}{'skull':>7}{'p95':>7}{'mand.':>7}"
          f"{'lmk':>7}{'soft':>7}{'bony':>7}{'s':>6}")  # fmt: skip
    for v, label, f in rows:
        print(f"{v:<18}{label:<11}{f['scan_to_skin_mm']:>11.2f}{f['skin_mean_mm']:>7.2f}{f['skull_mean_mm']:>7.2f}"
              f"{f['skull_p95_mm']:>7.2f}{f['mandible_mean_mm']:>7.2f}{f['landmark_mean_mm']:>7.2f}"
              f"{f['landmark_soft_mean_mm']:>7.2f}{f['landmark_bony_mean_mm']:>7.2f}{f['wall_s']:>6.0f}")  # fmt: skip

    # the four routes on one phantom
    v = a.routes_on
    folder, info = cases.get(v) or make_case(v, root)
    print(f"\nThe four routes on the {v} phantom (run_all.yaml, each route forced):")
    table = []
    for route in ("ct", "scan_ceph", "ceph_photo", "photos"):
        out, wall = run(folder, "run_all.yaml", [f"route={route}", f"output={root}/runs/{v}-{route}"], cache)
        meta = json.loads((out / "model" / "model.json").read_text())
        if route == "scan_ceph":  # the scan's frame
            R, t = np.array(info["pose"]["R_head_to_scanner"]), np.array(info["pose"]["t_mm"])
        elif route == "ct":  # the CT's (scanner LPS) frame: the head's pose in it
            R, t = np.asarray(info["head_rotation"]), np.zeros(3)
        elif route == "ceph_photo":  # the Frankfort frame the films' Po and Or define: the truth's own
            # (the phantom's design frame is not its landmarks' Frankfort plane: on prognathic Or sits
            # 0.8 mm above the porions' plane, a 0.6 deg pitch that is a convention, not an error)
            R, o, _how = frankfort_frame(info["landmarks"])
            t = -R @ o
        else:  # photos: the camera's head frame (the phantom's)
            R, t = np.eye(3), np.zeros(3)
        fig = model_figures(out / "model", info["truth"], info["landmarks"], R, t)
        table.append((route, meta["accuracy_class"], fig, wall))
    print(
        f"{'route':<12}{'class':<13}{'skin':>7}{'p95':>7}{'skull':>7}{'p95':>7}{'lmk':>7}{'soft':>7}{'bony':>7}{'s':>6}"
    )
    for route, cls, f, wall in table:
        print(f"{route:<12}{cls:<13}{f['skin_mean_mm']:>7.2f}{f['skin_p95_mm']:>7.2f}{f['skull_mean_mm']:>7.2f}"
              f"{f['skull_p95_mm']:>7.2f}{f['landmark_mean_mm']:>7.2f}{f['landmark_soft_mean_mm']:>7.2f}"
              f"{f['landmark_bony_mean_mm']:>7.2f}{wall:>6.0f}")  # fmt: skip
    order = []
    for key in ("skin_mean_mm", "skin_p95_mm", "skull_mean_mm", "skull_p95_mm", "landmark_mean_mm"):
        col = [f[key] for _r, _c, f, _w in table]
        ends = col[0] == min(col) and col[-1] == max(col)
        order.append((key, ends, col == sorted(col)))
        print(f"{key:<18} CT best, photos worst: {'yes' if ends else 'NO'}; "
              f"the four in Table 1's order: {'yes' if col == sorted(col) else 'no'}")  # fmt: skip
    if a.markdown:
        print("\n" + markdown({"scan": rows, "routes_on": v, "routes": table, "order": order}, a))


def markdown(result: dict, args: argparse.Namespace) -> str:
    """The bench's tables for docs/validation.md: the scan routes per variant, the four routes on one
    phantom, and whether they order as Table 1 does, headed by the command, machine, day and commit.

    ``result`` holds ``scan`` ((variant, route label, figures) per run), ``routes_on`` (the variant
    of the four routes), ``routes`` ((route, accuracy class, figures, wall s) per route) and
    ``order`` ((figure, CT best and photos worst, the four in Table 1's order) per figure); the
    figures are :func:`tests.route_truth.model_figures`' (mm) with ``scan_to_skin_mm`` and
    ``wall_s`` for the scan runs.
    """
    from stages.report.markdown import markdown_table

    command = "python tests/bench/bench_routes.py"
    if args.variants != VARIANTS:
        command += " --variants " + " ".join(args.variants)
    if args.routes_on != ROUTES_ON:
        command += f" --routes-on {args.routes_on}"

    def pair(f: dict, a: str, b: str) -> str:
        return f"{f[a]:.2f} / {f[b]:.2f}"

    def landmarks(f: dict) -> str:
        return f"{f['landmark_mean_mm']:.2f} ({f['landmark_soft_mean_mm']:.2f}, {f['landmark_bony_mean_mm']:.2f})"

    rows, last = [], None
    for v, label, f in result["scan"]:
        rows.append(("" if v == last else v, label, f["scan_to_skin_mm"], f["skin_mean_mm"],
                     pair(f, "skull_mean_mm", "skull_p95_mm"), f["mandible_mean_mm"], landmarks(f),
                     f"{f['wall_s']:.0f}"))  # fmt: skip
        last = v
    header = ("variant", "route", "scan → skin", "skin", "skull mean / p95", "mandible", "landmarks (soft, bony)",
              "run (s)")  # fmt: skip
    text = markdown_table(header, rows, command=command, digits=2)
    text += "\nThe scan routes, mm, in the scan's frame.\n"
    rows = [(f"`{route}`", cls, pair(f, "skin_mean_mm", "skin_p95_mm"), pair(f, "skull_mean_mm", "skull_p95_mm"),
             landmarks(f), f"{wall:.0f}") for route, cls, f, wall in result["routes"]]  # fmt: skip
    text += f"\nThe four routes on the {result['routes_on']} phantom (`run_all.yaml`, each route forced), mm:\n\n"
    header = ("route", "class", "skin mean / p95", "skull mean / p95", "landmarks (soft, bony)", "run (s)")
    text += markdown_table(header, rows)
    text += "\n" + markdown_table(("figure", "CT best, photos worst", "the four in Table 1's order"),
                                   [(f"`{k}`", ends, ordered) for k, ends, ordered in result["order"]])  # fmt: skip
    return text


if __name__ == "__main__":
    main()
