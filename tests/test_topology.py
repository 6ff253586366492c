"""Mesh topology checks against analytic shapes (cubes, spheres) with known answers."""

from __future__ import annotations

import numpy as np

from pipeline.data import Mesh
from stages.mesh.topology import compact, flip_faces, keep_large_pieces, mesh_report

CUBE_V = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
# 12 outward, counter-clockwise triangles of the unit cube (vertex i = 4x + 2y + z)
CUBE_F = np.array(
    [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
     [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]
)  # fmt: skip


def cube(offset=(0, 0, 0)) -> Mesh:
    return Mesh(CUBE_V + offset, CUBE_F, name="cube")


def test_closed_cube() -> None:
    r = mesh_report(cube())
    assert r.closed and r.manifold and r.outward and r.ok
    assert r.n_components == 1 and r.boundary_edges == 0
    assert np.isclose(r.volume_mm3, 1.0) and np.isclose(r.area_mm2, 6.0)


def test_open_cube_has_boundary_edges() -> None:
    m = Mesh(CUBE_V, CUBE_F[2:], name="open")
    r = mesh_report(m)
    assert not r.closed and r.boundary_edges == 4 and not r.ok


def test_flipped_cube_points_inward() -> None:
    r = mesh_report(flip_faces(cube()))
    assert r.closed and not r.outward and np.isclose(r.volume_mm3, -1.0)


def test_inconsistent_orientation_is_detected() -> None:
    f = CUBE_F.copy()
    f[0] = f[0][::-1]
    r = mesh_report(Mesh(CUBE_V, f))
    assert r.misoriented_edges > 0 and not r.ok


def _welded(a: Mesh, b: Mesh) -> Mesh:
    v = np.vstack([a.vertices_mm, b.vertices_mm])
    uniq, inv = np.unique(np.round(v, 9), axis=0, return_inverse=True)
    f = inv.ravel()[np.vstack([a.faces, b.faces + a.n_vertices])]
    return Mesh(uniq, f)


def test_two_cubes_sharing_an_edge_have_a_non_manifold_edge() -> None:
    r = mesh_report(_welded(cube(), cube((1, 1, 0))))
    assert r.closed and r.nonmanifold_edges == 1 and not r.manifold


def test_two_cubes_sharing_a_corner_have_a_non_manifold_vertex() -> None:
    r = mesh_report(_welded(cube(), cube((1, 1, 1))))
    assert r.nonmanifold_edges == 0 and r.nonmanifold_vertices == 1 and not r.manifold


def test_keep_large_pieces_drops_debris() -> None:
    tet_v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float) * 0.1 + 5
    tet_f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    both = Mesh(np.vstack([CUBE_V, tet_v]), np.vstack([CUBE_F, tet_f + 8]))
    assert mesh_report(both).n_components == 2 and mesh_report(Mesh(tet_v, tet_f)).ok
    kept, removed = keep_large_pieces(both, min_faces=5)
    assert removed == 1 and kept.n_faces == 12 and kept.n_vertices == 8
    kept, removed = keep_large_pieces(both, min_fraction=0.5)
    assert removed == 1 and kept.n_faces == 12


def test_close_small_holes_fans_a_missing_patch_with_the_right_orientation() -> None:
    from stages.mesh.topology import close_small_holes

    open_cube = Mesh(CUBE_V, CUBE_F[2:])  # the x = 0 face (two triangles) missing: a 4-edge hole
    closed, n = close_small_holes(open_cube, max_edges=8)
    r = mesh_report(closed)
    assert n == 1 and r.closed and r.manifold and r.misoriented_edges == 0 and r.outward
    assert np.isclose(r.volume_mm3, 1.0)
    tri_hole = Mesh(CUBE_V, CUBE_F[1:])  # one triangle missing: a 3-edge hole
    closed, n = close_small_holes(tri_hole)
    assert n == 1 and mesh_report(closed).ok and closed.n_faces == 12
    _, n = close_small_holes(open_cube, max_edges=3)
    assert n == 0  # bigger holes than allowed stay open


def _sphere(radius_mm: float, centre: tuple[float, float, float], resolution: int) -> Mesh:
    from vtkmodules.vtkFiltersSources import vtkSphereSource

    s = vtkSphereSource()
    s.SetRadius(radius_mm)
    s.SetCenter(*centre)
    s.SetThetaResolution(resolution)
    s.SetPhiResolution(resolution)
    s.Update()
    return Mesh.from_vtk(s.GetOutput(), "sphere")


def test_decimation_in_worker_processes_equals_the_serial_one(monkeypatch) -> None:
    """Two big surfaces decimated with fast-simplification in forked workers (two at once) come
    out identical to the same decimation run here under the lock, one at a time."""
    import multiprocessing

    import stages.concurrency as conc
    from stages.ct.decimate import DecimateParams, decimate

    surfaces = {n: _sphere(60.0 + 10 * i, (i * 200.0, 0.0, 0.0), 260).with_name(n) for i, n in enumerate(("a", "b"))}
    assert all(m.n_faces > 100_000 for m in surfaces.values())
    params = DecimateParams(target_faces=5000, adaptive="off")
    used = []
    real = conc.simplify

    def spy(points, faces, **kw):
        used.append(conc._SIMPLIFY_POOL is not None)
        return real(points, faces, **kw)

    monkeypatch.setattr("stages.ct.decimate.simplify", spy)
    monkeypatch.setenv("HEADMODEL_THREADS", "2")
    parallel, _ = decimate(surfaces, params=params)
    monkeypatch.setenv("HEADMODEL_THREADS", "1")
    serial, _ = decimate(surfaces, params=params)
    if "fork" in multiprocessing.get_all_start_methods():
        assert used[:2] == [True, True] and used[2:] == [False, False]
    for n in surfaces:
        assert np.array_equal(parallel[n].faces, serial[n].faces)
        assert np.array_equal(parallel[n].vertices_mm, serial[n].vertices_mm)
        assert 4500 <= parallel[n].n_faces <= 5000 and mesh_report(parallel[n]).ok


def test_depth_inside_a_closed_surface_by_ray_casting() -> None:
    """Points inside a sphere (r = 20 mm) are as deep as 20 - r; points outside are 0."""
    from stages.mesh.distance import depth_inside_mm

    sphere = _sphere(20.0, (0.0, 0.0, 0.0), 120)
    rng = np.random.default_rng(1)
    d = rng.normal(size=(300, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = rng.uniform(0.0, 40.0, 300)
    r = r[np.abs(r - 20.0) > 0.1]
    depth = depth_inside_mm(d[: len(r)] * r[:, None], sphere)
    inside = r < 20.0
    # the faceted sphere lies within 0.007 mm inside r = 20 (120 facets)
    assert np.allclose(depth[inside], 20.0 - r[inside], atol=0.01)
    assert np.all(depth[~inside] == 0.0)
    assert depth_inside_mm(np.zeros((0, 3)), sphere).shape == (0,)


def _glued_spheres(shared: int) -> tuple[Mesh, float]:
    """Two spheres (r 10 mm) side by side, glued at ``shared`` (1 or 2) vertices of one meridian of
    the second, which take the first's: a pinched vertex (1) or an edge of four faces (2); and the
    volume of the two spheres (mm³)."""
    a = _sphere(10.0, (0.0, 0.0, 0.0), 24)
    b = _sphere(10.0, (20.0, 0.0, 0.0), 24)
    va, vb = a.vertices_mm, b.vertices_mm
    # the first sphere's vertices nearest x = +10 and the second's nearest x = +10 (its -x side)
    ia = np.argsort(np.linalg.norm(va - (10.0, 0.0, 0.0), axis=1))[:shared]
    ib = [int(np.argmin(np.linalg.norm(vb - va[i], axis=1))) for i in ia]
    fb = b.faces + a.n_vertices
    for i, j in zip(ia, ib, strict=True):
        fb[fb == j + a.n_vertices] = i
    m = Mesh(np.vstack([va, vb]), np.vstack([a.faces, fb]))
    vol = mesh_report(a).volume_mm3 + mesh_report(b).volume_mm3
    return compact(m, np.ones(m.n_faces, bool)), vol


def test_a_few_pinches_are_cut_out_and_filled_without_pymeshlab(monkeypatch) -> None:
    """A decimation's few pinches (two sheets on one edge, a fan pinched at a vertex) are mended in
    place: the faces round them cut out, the holes fanned; pymeshlab (1.2 s to import) is not needed.
    The mended pair is closed, manifold, outward, and keeps its volume within 1 % (the cut is a few
    faces of ~1 mm²; the fans are flat)."""
    import sys

    from stages.mesh.repair import repair_and_report

    monkeypatch.setitem(sys.modules, "pymeshlab", None)  # importing it would fail
    for shared, defect in ((1, "nonmanifold_vertices"), (2, "nonmanifold_edges")):
        glued, vol = _glued_spheres(shared)
        before = mesh_report(glued)
        assert getattr(before, defect) >= 1 and not before.ok, before
        mended, rep = repair_and_report(glued)
        assert rep.ok and rep.n_components == 2, rep
        assert abs(rep.volume_mm3 - vol) / vol < 0.01, (rep.volume_mm3, vol)
        assert glued.n_faces - mended.n_faces <= 30


def test_every_decimation_backend_keeps_a_sphere_closed_round_and_near_its_target() -> None:
    """``stages.decimate.backend``: fast-simplification (the default), pymeshlab and VTK's quadric
    decimation each take a 79 k-face sphere (r 50 mm) to within 10 % of 4 000 faces, one closed,
    manifold, outward piece, its vertices within 0.1 mm of the sphere (edges ~4 mm: the chords' sagitta is
    ~0.04 mm) and its volume within 0.5 %."""
    import pytest

    from stages.ct.decimate import decimate_mesh

    sphere = _sphere(50.0, (1.0, -2.0, 3.0), 200)
    for backend in ("fast-simplification", "pymeshlab", "vtk"):
        out = decimate_mesh(sphere, 4000, backend)
        rep = mesh_report(out)
        r = np.linalg.norm(out.vertices_mm - (1.0, -2.0, 3.0), axis=1)
        assert 3600 <= out.n_faces <= 4400, (backend, out.n_faces)
        assert rep.ok and rep.n_components == 1, (backend, rep)
        assert np.abs(r - 50.0).max() < 0.1, (backend, np.abs(r - 50.0).max())
        assert rep.volume_mm3 == pytest.approx(mesh_report(sphere).volume_mm3, rel=5e-3), backend
