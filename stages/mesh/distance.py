"""Point-to-surface distances (VTK, in C++), for accuracy reports and tests."""

from __future__ import annotations

import numpy as np
from vtkmodules.util import numpy_support as ns
from vtkmodules.vtkCommonCore import vtkPoints
from vtkmodules.vtkFiltersCore import vtkImplicitPolyDataDistance

from pipeline.data import Mesh
from pipeline.toolkit_logs import vtk_errors_raise

__all__ = ["closest_points", "depth_inside_mm", "point_to_surface_mm", "surface_distance_stats"]


def point_to_surface_mm(points_mm: np.ndarray, surface: Mesh, signed: bool = False) -> np.ndarray:
    """Distance from each point to the closest point of ``surface`` (vtkImplicitPolyDataDistance).

    Signed distances are negative inside a closed, outward-oriented surface; the sign follows the
    closest face's normal (see :func:`depth_inside_mm` for a robust inside test).

    Parameters
    ----------
    points_mm : (N, 3) float ndarray
        Query points, in the surface's frame (mm).
    surface : Mesh
        The surface.
    signed : bool, optional
        Return signed distances.

    Returns
    -------
    (N,) float64 ndarray
        Distances (mm).

    Examples
    --------
    >>> import numpy as np
    >>> from pipeline.data import Mesh
    >>> tet = Mesh(np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], float),
    ...            np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))
    >>> point_to_surface_mm(np.array([[20.0, 0, 0], [1, 1, 1]]), tet, signed=True)
    array([10., -1.])
    """
    f = vtkImplicitPolyDataDistance()
    f.SetInput(surface.to_vtk())
    pts = vtkPoints()
    pts.SetData(ns.numpy_to_vtk(np.ascontiguousarray(points_mm, dtype=np.float64), deep=True))
    out = ns.numpy_to_vtk(np.zeros(len(points_mm)), deep=True)
    f.FunctionValue(pts.GetData(), out)
    d = ns.vtk_to_numpy(out).copy()
    return d if signed else np.abs(d)


#: the inside test is cast in three frames and decided by majority: one ray through an edge or a vertex
#: of the mesh miscounts its crossings (the upper teeth, unmoved, held a lower incisor's vertex "2.92 mm
#: inside" at a 6.5 mm setback, 0.61 and 0.51 mm at 6.4 and 6.6)
_VOTE_ROTATIONS = (
    np.eye(3),
    *(
        np.array(m)
        for m in (
            [[0.36, 0.48, -0.8], [-0.8, 0.6, 0.0], [0.48, 0.64, 0.6]],
            [[0.6, 0.0, 0.8], [0.64, 0.6, -0.48], [-0.48, 0.8, 0.36]],
        )
    ),
)


def depth_inside_mm(points_mm: np.ndarray, surface: Mesh) -> np.ndarray:
    """How deep each point lies inside the closed ``surface``; 0 outside.

    Inside is decided by ray casting (vtkSelectEnclosedPoints, in three frames by majority), not by the sign of
    :func:`point_to_surface_mm`, which follows the closest face's normal and flips near sharp
    edges and where a moved mesh overlaps itself (a skin vertex 10 mm outside a split mandible
    came out 11.8 mm "inside" it).

    Parameters
    ----------
    points_mm : (N, 3) float ndarray
        Query points (mm).
    surface : Mesh
        A closed surface (mm).

    Returns
    -------
    (N,) float64 ndarray
        Distance to the surface (mm) for points inside, 0 for points outside.

    Raises
    ------
    ToolkitError
        VTK reported an error in the inside test.

    Examples
    --------
    >>> import numpy as np
    >>> from pipeline.data import Mesh
    >>> tet = Mesh(np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], float),
    ...            np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))
    >>> depth_inside_mm(np.array([[20.0, 0, 0], [1, 1, 1]]), tet)
    array([0., 1.])
    """
    from vtkmodules.vtkCommonDataModel import vtkPolyData
    from vtkmodules.vtkFiltersModeling import vtkSelectEnclosedPoints

    p = np.ascontiguousarray(points_mm, dtype=np.float64).reshape(-1, 3)
    out = np.zeros(len(p))
    if not len(p) or not surface.n_faces:
        return out
    # only points in the surface's box can be inside; a frame's vote is cast only where the earlier
    # frames have not already made a majority (the third frame: where the first two disagree)
    v = surface.vertices_mm
    todo = np.flatnonzero(np.all((p >= v.min(axis=0)) & (p <= v.max(axis=0)), axis=1))
    votes = np.zeros(len(p), int)
    need = len(_VOTE_ROTATIONS) // 2 + 1
    for k, R in enumerate(_VOTE_ROTATIONS):
        left = len(_VOTE_ROTATIONS) - k
        todo = todo[(votes[todo] < need) & (votes[todo] + left >= need)]
        if not len(todo):
            break
        pts = vtkPoints()
        pts.SetData(ns.numpy_to_vtk(np.ascontiguousarray(p[todo] @ R.T), deep=True))
        pd = vtkPolyData()
        pd.SetPoints(pts)
        sel = vtkSelectEnclosedPoints()
        sel.SetInputData(pd)
        sel.SetSurfaceData(Mesh(v @ R.T, surface.faces, name=surface.name).to_vtk())
        with vtk_errors_raise(f"inside test against {surface.name or 'a surface'}"):
            sel.Update()
        votes[todo] += ns.vtk_to_numpy(sel.GetOutput().GetPointData().GetArray("SelectedPoints")).astype(bool)
    inside = votes >= need
    if inside.any():
        out[inside] = point_to_surface_mm(p[inside], surface)
    return out


def surface_distance_stats(a: Mesh, b: Mesh) -> dict[str, float]:
    """Symmetric surface distance between two meshes: mean, RMS, 95th percentile and max.

    The distances are those of every vertex of each mesh to the other surface.

    Parameters
    ----------
    a, b : Mesh
        The two surfaces, in one frame (mm).

    Returns
    -------
    dict of str to float
        ``mean_mm``, ``rms_mm``, ``p95_mm``, ``max_mm``.

    Examples
    --------
    >>> surface_distance_stats(model_skin, truth_skin)["p95_mm"]  # doctest: +SKIP
    0.41
    """
    d = np.concatenate([point_to_surface_mm(a.vertices_mm, b), point_to_surface_mm(b.vertices_mm, a)])
    return {
        "mean_mm": float(d.mean()),
        "rms_mm": float(np.sqrt((d**2).mean())),
        "p95_mm": float(np.percentile(d, 95)),
        "max_mm": float(d.max()),
    }


def _closest_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest points (N, 3) on triangles (a, b, c) to points p, all (N, 3) (Ericson, RTCD §5.1.5)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(1), (ac * ap).sum(1)
    bp = p - b
    d3, d4 = (ab * bp).sum(1), (ac * bp).sum(1)
    cp = p - c
    d5, d6 = (ab * cp).sum(1), (ac * cp).sum(1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = va + vb + vc
    with np.errstate(divide="ignore", invalid="ignore"):
        v = vb / denom
        w = vc / denom
        out = a + ab * v[:, None] + ac * w[:, None]  # inside the face
        # edges, then vertices: later assignments win, in the order of the regions' priority
        t_ab = d1 / (d1 - d3)
        e_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        out[e_ab] = (a + ab * t_ab[:, None])[e_ab]
        t_ac = d2 / (d2 - d6)
        e_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        out[e_ac] = (a + ac * t_ac[:, None])[e_ac]
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        e_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        out[e_bc] = (b + (c - b) * t_bc[:, None])[e_bc]
    out[(d1 <= 0) & (d2 <= 0)] = a[(d1 <= 0) & (d2 <= 0)]
    out[(d3 >= 0) & (d4 <= d3)] = b[(d3 >= 0) & (d4 <= d3)]
    out[(d6 >= 0) & (d5 <= d6)] = c[(d6 >= 0) & (d5 <= d6)]
    bad = ~np.isfinite(out).all(1)  # degenerate faces: their first vertex
    out[bad] = a[bad]
    return out


def closest_points(points_mm: np.ndarray, surface: Mesh, k: int = 8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each point: the distance to ``surface``, the closest point on it and its face.

    Vectorised: the exact closest point on each of the ``k`` faces whose centroids are nearest,
    the best kept. Exact wherever the closest face is among them, i.e. for points within a few
    face sizes of the surface (what registration and projection need); for far points an upper
    bound of the distance.

    Parameters
    ----------
    points_mm : (N, 3) float ndarray
        Query points (mm).
    surface : Mesh
        The surface (mm).
    k : int, optional
        Candidate faces per point.

    Returns
    -------
    distance : (N,) float64 ndarray
        Distance to the closest point found (mm).
    closest : (N, 3) float64 ndarray
        The closest points on the surface (mm).
    face : (N,) int64 ndarray
        The face each lies on.

    Examples
    --------
    >>> import numpy as np
    >>> from pipeline.data import Mesh
    >>> tet = Mesh(np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], float),
    ...            np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))
    >>> d, q, f = closest_points(np.array([[20.0, 0.0, 0.0]]), tet)
    >>> d, q
    (array([10.]), array([[10.,  0.,  0.]]))
    """
    from scipy.spatial import cKDTree

    p = np.asarray(points_mm, float).reshape(-1, 3)
    v, f = surface.vertices_mm, surface.faces
    tri = v[f]
    k = int(min(k, len(f)))
    _, cand = cKDTree(tri.mean(1)).query(p, k=k)
    cand = cand.reshape(len(p), k)
    best_d = np.full(len(p), np.inf)
    best_q = np.zeros_like(p)
    best_f = np.zeros(len(p), np.int64)
    for i in range(k):
        fi = cand[:, i]
        q = _closest_on_triangles(p, tri[fi, 0], tri[fi, 1], tri[fi, 2])
        d = np.linalg.norm(q - p, axis=1)
        better = d < best_d
        best_d[better], best_q[better], best_f[better] = d[better], q[better], fi[better]
    return best_d, best_q, best_f
