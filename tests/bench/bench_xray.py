"""X-ray route figures (on demand): 3D cephalometry and template fitting, both methods side by side.

    python tests/bench/bench_xray.py [--variants prognathic scaled-up asymmetric] [--trials 5]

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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--variants", nargs="+", default=["prognathic", "scaled-up", "asymmetric"])
    ap.add_argument("--trials", type=int, default=5)
    from stages.ceph.fit import CephFitParams

    default_smoothing = CephFitParams().tps_smoothing  # the route's own (a fixed value here would measure another fit)
    ap.add_argument(
        "--smoothing", type=float, nargs="+", default=[default_smoothing], help="TPS smoothing values to compare"
    )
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
        print(
            f"{variant}: 3D landmark RMS (mm), the {len(PA_VISIBLE)} seen on both views: paper "
            f"{np.mean(rms['paper']):.3f}, least squares {np.mean(rms['least_squares']):.3f}; the others "
            f"(lateral only, population depth): paper {np.mean(rms1['paper']):.3f}, "
            f"least squares {np.mean(rms1['least_squares']):.3f}"
        )
        meas = last.points_mm
        bony, _ = symmetric_completion({n: p for n, p in meas.items() if tl[n][0] != "skin"})
        soft = [n for n in meas if tl[n][0] == "skin"]
        for method, sm in [("tps", v) for v in a.smoothing] + [("piecewise", 0.0)]:
            sk = fit_skull(g.surfaces, tl, bony, method, smoothing=sm)
            d_skull = np.concatenate([dist(m, truth[p]) for p, m in sk.surfaces.items()])
            skin0 = Mesh(follow_bone(g.surfaces["skin"].vertices_mm, g.surfaces, sk.fields), g.surfaces["skin"].faces)
            at = follow_bone(np.array([tl[n][1] for n in soft]), g.surfaces, sk.fields)
            T = SkinTargets.empty().extend(np.array([meas[n] for n in soft]), at, True, "soft landmarks")
            skin, _, _ = correct_skin(skin0, T)
            d_skin = dist(skin, truth["skin"])
            print(
                f"  {method:9s}{f' (smoothing {sm:g})' if method == 'tps' else ''}: skull {d_skull.mean():.2f} / {np.percentile(d_skull, 95):.2f} mm, "
                f"skin {d_skin.mean():.2f} / {np.percentile(d_skin, 95):.2f} mm (mean / p95)"
            )
        print(f"  ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
