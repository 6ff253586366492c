"""Surgery benchmark (on demand): tet meshers, one FEM solve, the mass-spring solve, against baselines.

    python tests/bench/bench_surgery.py --model runs/surgery_setback/model [--tetwild] [--markdown]

Prints wall times and ratios measured in the same run: the default voxel mesh (refined near the
osteotomy) against the unrefined one and, with --tetwild (~100 s), against fTetWild, Jacobi-preconditioned CG against plain CG on the same system, K by node blocks
against the textbook COO assembly, and (with --corotational) the corotational FEM with and without
Anderson acceleration.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

SETBACK_MM = 6.0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True)
    ap.add_argument("--setback-mm", type=float, default=SETBACK_MM)
    ap.add_argument("--tetwild", action="store_true", help="also time fTetWild (slow)")
    ap.add_argument(
        "--corotational",
        action="store_true",
        help="also time the corotational FEM, with and without Anderson acceleration (~45 s)",
    )
    ap.add_argument("--markdown", action="store_true", help="also print the tables in Markdown (docs/validation.md)")
    a = ap.parse_args()
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    from stages.io.model_files import read_model
    from stages.physics.fem import stiffness_matrix
    from stages.simulate.surgery import (
        FemParams,
        MeshParams,
        SurgeryParams,
        fem_boundary,
        solve_fem,
        solve_mass_spring,
        tissue_mesh,
    )
    from stages.simulate.surgery_plan import resolve_plan, segment_labels

    model = read_model(a.model)
    labels = segment_labels(model)
    plan = resolve_plan(model, {"setback_mm": a.setback_mm})
    t = time.perf_counter()
    tm = tissue_mesh(model, MeshParams(), plan)
    t_ref = time.perf_counter() - t
    t = time.perf_counter()
    tm0 = tissue_mesh(model, MeshParams(refine_osteotomy_mm=0.0))
    t_vox = time.perf_counter() - t
    print(f"voxel mesh 4 mm, refined near the osteotomy (the default): {len(tm.tets)} tets in {t_ref:.2f} s; "
          f"unrefined: {len(tm0.tets)} tets in {t_vox:.2f} s ({t_ref / t_vox:.1f}x)")  # fmt: skip
    # (what, wall s, tets, against the baseline) per measurement, for --markdown
    rows: list[tuple] = [
        ("voxel tet mesh 4 mm, refined near the osteotomy (the default)", t_ref, len(tm.tets),
         f"{t_ref / t_vox:.1f} × the unrefined mesh's time"),
        ("voxel tet mesh 4 mm, unrefined", t_vox, len(tm0.tets), None),
    ]  # fmt: skip
    if a.tetwild:
        t = time.perf_counter()
        tw = tissue_mesh(model, MeshParams(mesher="tetwild"))
        t_tw = time.perf_counter() - t
        print(
            f"tetwild mesh: {len(tw.tets)} tets in {t_tw:.1f} s  (the default voxel mesh is {t_tw / t_ref:.0f}x faster)"
        )
        rows.append(("fTetWild", t_tw, len(tw.tets), f"the default voxel mesh {t_tw / t_ref:.0f} × faster"))
    t = time.perf_counter()
    _, info = solve_fem(model, tm, plan, labels, FemParams())
    t_fem = time.perf_counter() - t
    t = time.perf_counter()
    _, info0 = solve_fem(model, tm0, plan, labels, FemParams())
    t_fem0 = time.perf_counter() - t
    print(f"FEM solve, default mesh: {t_fem:.2f} s, release widened {info['release_widened_mm']} mm "
          f"({info['linear_solve']}); unrefined: {t_fem0:.2f} s, widened {info0['release_widened_mm']} mm")  # fmt: skip
    rows += [
        (f"one FEM solve, {a.setback_mm:g} mm setback, the default mesh", t_fem, len(tm.tets),
         f"release widened {info['release_widened_mm']} mm; {_solve(info['linear_solve'])}"),
        (f"one FEM solve, {a.setback_mm:g} mm setback, the unrefined mesh", t_fem0, len(tm0.tets),
         f"release widened {info0['release_widened_mm']} mm"),
    ]  # fmt: skip
    # baselines on the unrefined mesh (no hanging nodes): CG without the Jacobi preconditioner
    bc = fem_boundary(model, tm0, plan, labels, FemParams())
    tm_ref, tm = tm, tm0
    K = stiffness_matrix(tm.nodes_mm, tm.tets, 0.003, 0.45)
    n = len(tm.nodes_mm)
    fd = np.zeros(3 * n, bool)
    fd[(3 * bc.fixed[:, None] + np.arange(3)).ravel()] = True
    u = np.zeros((n, 3))
    u[bc.fixed] = bc.u_fixed_mm
    A = K[~fd][:, ~fd].tocsr()
    b = -K[~fd][:, fd] @ u.reshape(-1)[fd]
    t = time.perf_counter()
    spla.cg(A, b, rtol=1e-8, maxiter=20000)
    t0 = time.perf_counter() - t
    t = time.perf_counter()
    spla.cg(A, b, rtol=1e-8, M=sp.diags(1.0 / A.diagonal()))
    tj = time.perf_counter() - t
    print(f"CG on the same system: Jacobi {tj:.2f} s, no preconditioner {t0:.2f} s ({t0 / tj:.1f}x)")
    rows += [("CG, Jacobi-preconditioned (the unrefined mesh's system)", tj, len(tm.tets),
              f"{t0 / tj:.1f} × faster than without"),
             ("CG, no preconditioner (the same system)", t0, len(tm.tets), None)]  # fmt: skip
    # baseline: K as a COO of every tet's 144 entries (the textbook assembly)
    from stages.physics import fem

    t = time.perf_counter()
    g, vol = fem.shape_gradients(tm.nodes_mm, tm.tets)
    Ke = fem._element_matrices(g, vol, *fem.lame(0.003, 0.45))
    dofs = (3 * tm.tets[:, :, None] + np.arange(3)).reshape(-1, 12).astype(np.int32)
    K_coo = sp.csr_matrix((Ke.ravel(), (np.repeat(dofs, 12, axis=1).ravel(), np.tile(dofs, (1, 12)).ravel())), K.shape)
    t_coo = time.perf_counter() - t
    t = time.perf_counter()
    K = stiffness_matrix(tm.nodes_mm, tm.tets, 0.003, 0.45)
    t_blocks = time.perf_counter() - t
    print(f"K by node blocks {t_blocks:.2f} s, as a COO of 144 entries per tet {t_coo:.2f} s "
          f"({t_coo / t_blocks:.1f}x; same matrix to {abs(K - K_coo).max() / abs(K).max():.1e})")  # fmt: skip
    rows += [("K by node blocks (the unrefined mesh)", t_blocks, len(tm.tets),
              f"{t_coo / t_blocks:.1f} × faster than the COO; the same matrix to "
              f"{abs(K - K_coo).max() / abs(K).max():.1e}"),
             ("K as a COO of 144 entries per tet", t_coo, len(tm.tets), None)]  # fmt: skip
    if a.corotational:
        for acc in (True, False):
            t = time.perf_counter()
            r = fem.solve_corotational(tm.nodes_mm, tm.tets, 0.003, 0.45, bc.fixed, bc.u_fixed_mm, accelerate=acc)
            t_co = time.perf_counter() - t
            print(f"corotational (unrefined mesh), {'Anderson-accelerated' if acc else 'plain'}: "
                  f"{t_co:.1f} s, {r.iterations} iterations")  # fmt: skip
            rows.append((f"corotational FEM, the unrefined mesh, {'Anderson-accelerated' if acc else 'plain'}", t_co,
                         len(tm.tets), f"{r.iterations} iterations"))  # fmt: skip
        bc_ref = fem_boundary(model, tm_ref, plan, labels, FemParams(), info["release_widened_mm"])
        t = time.perf_counter()
        r = fem.solve_corotational(
            tm_ref.nodes_mm, tm_ref.tets, 0.003, 0.45, bc_ref.fixed, bc_ref.u_fixed_mm, hanging=tm_ref.hanging
        )
        t_co = time.perf_counter() - t
        print(f"corotational (default mesh): {t_co:.1f} s, {r.iterations} iterations")
        rows.append(("corotational FEM, the default mesh", t_co, len(tm_ref.tets), f"{r.iterations} iterations"))
    t = time.perf_counter()
    _, ms = solve_mass_spring(model, plan, labels, SurgeryParams().physics)
    t_ms = time.perf_counter() - t
    print(f"mass-spring solve: {t_ms:.2f} s ({ms['solver']})")
    rows.append(("mass-spring solve", t_ms, None, _solve(ms["solver"])))
    if a.markdown:
        print("\n" + markdown(rows, a))


def _solve(stats: dict) -> str:
    """A solver's statistics (``to_dict()`` of the FEM's or the mass-spring's) in words."""
    if "newton_iterations" in stats:
        words = f"{stats['newton_iterations']} Newton iterations, {stats['cg_iterations']} CG iterations"
        return words + ("" if stats.get("converged", True) else ", not converged")
    return f"{stats['solver']} solve, {stats['iterations']} iterations"


def markdown(result: list[tuple], args: argparse.Namespace) -> str:
    """The bench's table for docs/validation.md: each mesher and solver's wall time against its baseline
    in the same run, headed by the command, machine, day and commit (``--model`` as a placeholder).

    ``result`` is one (what, wall s, tets or None, the figure against the baseline or None) per measurement.
    """
    from stages.report.markdown import markdown_table

    command = "python tests/bench/bench_surgery.py --model MODEL"
    if args.setback_mm != SETBACK_MM:
        command += f" --setback-mm {args.setback_mm:g}"
    command += (" --tetwild" if args.tetwild else "") + (" --corotational" if args.corotational else "")
    return markdown_table(("", "wall (s)", "tets", "against the baseline"), result, command=command, digits=2)


if __name__ == "__main__":
    main()
