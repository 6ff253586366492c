"""X-ray route figures (on demand): 3D cephalometry and template fitting, both methods side by side.

    python tests/bench/bench_xray.py [--variants prognathic scaled-up asymmetric] [--trials 5] [--markdown]

For each phantom variant: its exact landmarks are projected through the phantom's cephalostat
(``sample_volumes/ceph.py``; PA rotated 5°) with σ = 0.5 mm 2D noise; the 3D landmarks are
reconstructed by the paper's eqs. 3-5 and by least squares (RMS error against the truth), then
the template is fitted to them by TPS and by the paper's piecewise-linear method (skull parts
pooled and skin: mean / p95 surface distance to the exact surfaces above z = -100 mm; skin from
the landmarks only, without the traced profile or the photo, which the run adds).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

VARIANTS = ["prognathic", "scaled-up", "asymmetric"]
TRIALS = 5


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--variants", nargs="+", default=VARIANTS)
    ap.add_argument("--trials", type=int, default=TRIALS)
    from stages.ceph.fit import CephFitParams

    default_smoothing = CephFitParams().tps_smoothing  # the route's own (a fixed value here would measure another fit)
    ap.add_argument(
        "--smoothing", type=float, nargs="+", default=[default_smoothing], help="TPS smoothing values to compare"
    )
    ap.add_argument("--markdown", action="store_true", help="also print the tables in Markdown (docs/validation.md)")
    a = ap.parse_args()
    from pipeline.data import Mesh
    from sample_volumes.anatomy import build_anatomy
    from sample_volumes.ceph import PA_VISIBLE, CephGeometry, project_points
    from sample_volumes.presets import preset_params
    from sample_volumes.surfaces import exact_surface
    from sample_volumes.truth_landmarks import phantom_landmarks
    from stages.ceph.cephalometry import Observations, reconstruct
    from stages.ceph.fit import SkinTargets, correct_skin, fit_skull, follow_bone, symmetric_completion
    from stages.mesh.distance import point_to_surface_mm
    from stages.model.generic import load_generic
    from stages.report.targets import CEPH

    g = load_generic()
    tl = {p.name: (p.source, np.asarray(p.position_mm)) for p in g.landmarks.points}
    prior = {n: p for n, (_s, p) in tl.items()}

    def dist(m: Mesh, t: Mesh) -> np.ndarray:
        z = CEPH.compare_above_z_mm
        ka, kb = m.vertices_mm[:, 2] > z, t.vertices_mm[:, 2] > z
        return np.concatenate([point_to_surface_mm(m.vertices_mm[ka], t), point_to_surface_mm(t.vertices_mm[kb], m)])

    result: dict[str, dict] = {}
    for variant in a.variants:
        t0 = time.perf_counter()
        an = build_anatomy(preset_params(variant).anatomy_shape())
        lms, _ = phantom_landmarks(an)
        names, X = lms.names(), lms.as_array_mm()
        truth = {p: exact_surface(an.parts[p], p, step_mm=1.5) for p in ("skin", *g.surfaces) if p != "skin"}
        truth["skin"] = exact_surface(an.parts["skin"], "skin", step_mm=1.5)
        gl, gp = CephGeometry("lateral"), CephGeometry("pa", center_offset_mm=(0.0, -20.0), rotation_deg=5.0)
        rng = np.random.default_rng(0)
        rms: dict[str, list[float]] = {"paper": [], "least_squares": []}
        rms1: dict[str, list[float]] = {"paper": [], "least_squares": []}
        last = None
        for _ in range(a.trials):
            pl = project_points(gl, X) + rng.normal(0, 0.5 / gl.pixel_mm, X.shape[:1] + (2,))
            pp = project_points(gp, X) + rng.normal(0, 0.5 / gp.pixel_mm, X.shape[:1] + (2,))
            lat = Observations(gl.as_view(), {n: tuple(p) for n, p in zip(names, pl, strict=True)})
            pa = Observations(gp.as_view(), {n: tuple(p) for n, p in zip(names, pp, strict=True) if n in PA_VISIBLE})
            for method in rms:
                r = reconstruct(lat, pa, prior, method=method)
                two = np.array([len(r.views[n]) == 2 for n in names])
                e = np.array([r.points_mm[n] - x for n, x in zip(names, X, strict=True)])
                rms[method].append(float(np.sqrt((e[two] ** 2).sum(1).mean())))
                rms1[method].append(float(np.sqrt((e[~two] ** 2).sum(1).mean())))
                last = r if method == "least_squares" else last
        rms_mean = {m: float(np.mean(v)) for m, v in rms.items()}
        rms1_mean = {m: float(np.mean(v)) for m, v in rms1.items()}
        print(
            f"{variant}: 3D landmark RMS (mm), the {len(PA_VISIBLE)} seen on both views: paper "
            f"{rms_mean['paper']:.3f}, least squares {rms_mean['least_squares']:.3f}; the others "
            f"(lateral only, population depth): paper {rms1_mean['paper']:.3f}, "
            f"least squares {rms1_mean['least_squares']:.3f}"
        )
        meas = last.points_mm
        bony, _ = symmetric_completion({n: p for n, p in meas.items() if tl[n][0] != "skin"})
        soft = [n for n in meas if tl[n][0] == "skin"]
        fits = []
        for method, sm in [("tps", v) for v in a.smoothing] + [("piecewise", 0.0)]:
            sk = fit_skull(g.surfaces, tl, bony, method, smoothing=sm)
            d_skull = np.concatenate([dist(m, truth[p]) for p, m in sk.surfaces.items()])
            skin0 = Mesh(follow_bone(g.surfaces["skin"].vertices_mm, g.surfaces, sk.fields), g.surfaces["skin"].faces)
            at = follow_bone(np.array([tl[n][1] for n in soft]), g.surfaces, sk.fields)
            T = SkinTargets.empty().extend(np.array([meas[n] for n in soft]), at, True, "soft landmarks")
            skin, _, _ = correct_skin(skin0, T)
            d_skin = dist(skin, truth["skin"])
            fig = (float(d_skull.mean()), float(np.percentile(d_skull, 95)),
                   float(d_skin.mean()), float(np.percentile(d_skin, 95)))  # fmt: skip
            fits.append((method, sm, *fig))
            print(
                f"  {method:9s}{f' (smoothing {sm:g})' if method == 'tps' else ''}: skull {fig[0]:.2f} / {fig[1]:.2f} mm, "
                f"skin {fig[2]:.2f} / {fig[3]:.2f} mm (mean / p95)"
            )
        print(f"  ({time.perf_counter() - t0:.0f} s)")
        result[variant] = {"pa_points": len(PA_VISIBLE), "rms_two_views": rms_mean, "rms_lateral_only": rms1_mean,
                           "fits": fits}  # fmt: skip
    if a.markdown:
        print("\n" + markdown(result, a))


def markdown(result: dict[str, dict], args: argparse.Namespace) -> str:
    """The bench's tables for docs/validation.md: each variant's 3D landmark RMS error per reconstruction
    method, then its fitted skull and skin per fitting method (mean / p95 mm), headed by the command,
    machine, day and commit.

    ``result`` maps each variant to ``pa_points`` (how many landmarks both views see),
    ``rms_two_views`` and ``rms_lateral_only`` (method -> RMS mm over the trials) and ``fits``
    ((method, TPS smoothing, skull mean, skull p95, skin mean, skin p95) per fit, mm).
    """
    from stages.ceph.fit import CephFitParams
    from stages.report.markdown import markdown_table
    from stages.report.targets import CEPH

    command = "python tests/bench/bench_xray.py"
    if args.variants != VARIANTS:
        command += " --variants " + " ".join(args.variants)
    if args.trials != TRIALS:
        command += f" --trials {args.trials}"
    if args.smoothing != [CephFitParams().tps_smoothing]:
        command += " --smoothing " + " ".join(f"{v:g}" for v in args.smoothing)
    n_pa = next(iter(result.values()))["pa_points"] if result else 0
    header = ("variant", f"both views ({n_pa} points): paper", "both views: least squares",
              "lateral only: paper", "lateral only: least squares")  # fmt: skip
    rows = [(v, r["rms_two_views"]["paper"], r["rms_two_views"]["least_squares"], r["rms_lateral_only"]["paper"],
             r["rms_lateral_only"]["least_squares"]) for v, r in result.items()]  # fmt: skip
    text = markdown_table(header, rows, command=command, digits=2)
    trials = f"{args.trials} trial" + ("s" if args.trials != 1 else "")
    text += f"\n3D landmark RMS error (mm), mean over {trials}, σ = 0.5 mm at the film.\n"

    def name(method: str, sm: float) -> str:
        return f"TPS (smoothing {sm:g})" if method == "tps" else method

    fits = [name(m, sm) for m, sm, *_ in next(iter(result.values()))["fits"]] if result else []
    header = ("variant", *(f"{f} {part}" for f in fits for part in ("skull", "skin")))
    rows = []
    for v, r in result.items():
        cells = {name(m, sm): (f"{km:.2f} / {kp:.2f}", f"{sk:.2f} / {sp:.2f}") for m, sm, km, kp, sk, sp in r["fits"]}
        rows.append((v, *(c for f in fits for c in cells.get(f, (None, None)))))
    text += (f"\nThe template fitted to the last trial's least-squares landmarks against the exact surfaces above "
             f"z = {CEPH.compare_above_z_mm:g} mm, mean / p95 mm (skull parts pooled; skin from the soft "
             "landmarks only):\n\n")  # fmt: skip
    return text + markdown_table(header, rows)


if __name__ == "__main__":
    main()
