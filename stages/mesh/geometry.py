"""Per-face and per-vertex geometry of triangle meshes (numpy, vectorised)."""

from __future__ import annotations

from typing import Any

import numpy as np

from pipeline.data import Mesh

__all__ = [
    "face_areas",
    "face_normals",
    "folded_faces",
    "grid_subsample",
    "iso_polylines",
    "resample_polyline",
    "vertex_normals",
]


def face_normals(m: Mesh) -> np.ndarray:
    """Area-weighted face normals: the cross product of each face's edges, length = 2 × area.

    Parameters
    ----------
    m : Mesh
        The surface.

    Returns
    -------
    (M, 3) float64 ndarray
        ``(b - a) × (c - a)`` per face (mm²), pointing outward for counter-clockwise faces.
    """
    v, f = m.vertices_mm, m.faces
    return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])


def face_areas(m: Mesh) -> np.ndarray:
    """Face areas in mm².

    Parameters
    ----------
    m : Mesh
        The surface.

    Returns
    -------
    (M,) float64 ndarray
        Area of each face (mm²).

    Examples
    --------
    >>> import numpy as np
    >>> from pipeline.data import Mesh
    >>> tet = Mesh(np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], float),
    ...            np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))
    >>> face_areas(tet)[:3]
    array([50., 50., 50.])
    """
    return 0.5 * np.linalg.norm(face_normals(m), axis=1)


def folded_faces(faces: np.ndarray, rest_mm: np.ndarray, moved_mm: np.ndarray) -> np.ndarray:
    """True for the faces a motion turned over, where a simulated skin folds over.

    A face is folded when the moved face's normal points against the rest one's (more than 90°). A face
    degenerate at rest is never folded.

    Parameters
    ----------
    faces : (M, 3) int ndarray
        Triangle vertex indices.
    rest_mm : (N, 3) float64 ndarray
        The vertices at rest (mm).
    moved_mm : (N, 3) or (T, N, 3) float64 ndarray
        The same vertices moved, one frame or T frames (mm).

    Returns
    -------
    (M,) or (T, M) bool ndarray
        Per face (and frame): folded.

    Examples
    --------
    >>> import numpy as np
    >>> from pipeline.data import Mesh
    >>> tet = Mesh(np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], float),
    ...            np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))
    >>> folded_faces(tet.faces, tet.vertices_mm, tet.vertices_mm * [1, 1, -1])
    array([False,  True,  True,  True])
    """
    rest = face_normals(Mesh(rest_mm, faces))
    x = np.asarray(moved_mm, float)
    moved = np.cross(x[..., faces[:, 1], :] - x[..., faces[:, 0], :], x[..., faces[:, 2], :] - x[..., faces[:, 0], :])
    return np.einsum("...ij,ij->...i", moved, rest) < 0.0


def vertex_normals(m: Mesh) -> np.ndarray:
    """Unit vertex normals: the area-weighted mean of the adjacent face normals.

    Parameters
    ----------
    m : Mesh
        The surface.

    Returns
    -------
    (N, 3) float64 ndarray
        Unit normals (zero for a vertex no face uses).

    Examples
    --------
    >>> import numpy as np
    >>> from pipeline.data import Mesh
    >>> tet = Mesh(np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], float),
    ...            np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))
    >>> vertex_normals(tet)[0].round(3)
    array([-0.577, -0.577, -0.577])
    """
    fn = face_normals(m)
    nv = m.n_vertices
    idx = m.faces.ravel()
    w = np.repeat(fn, 3, axis=0)
    n = np.column_stack([np.bincount(idx, weights=w[:, k], minlength=nv) for k in range(3)])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.maximum(length, 1e-12)


def grid_subsample(points_mm: np.ndarray, cell_mm: float) -> np.ndarray:
    """Indices of one point per occupied cubic cell of side ``cell_mm`` (the first met), sorted.

    Parameters
    ----------
    points_mm : (N, 3) float ndarray
        Points (mm).
    cell_mm : float
        The cell's edge (mm).

    Returns
    -------
    (K,) int64 ndarray
        Indices into ``points_mm``, ascending.

    Examples
    --------
    >>> grid_subsample(np.array([[0, 0, 0], [0.5, 0.5, 0], [3, 0, 0]]), 2.0)
    array([0, 2])
    """
    if len(points_mm) == 0:
        return np.zeros(0, np.int64)
    keys = np.floor(np.asarray(points_mm) / cell_mm).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]  # one int per cell: 1-D unique is fast
    _, idx = np.unique(flat, return_index=True)
    return np.sort(idx)


def resample_polyline(poly: np.ndarray, *, step: float | None = None, n: int | None = None) -> np.ndarray:
    """Points at equal arc length along a polyline.

    Give exactly one of ``step`` and ``n``.

    Parameters
    ----------
    poly : (K, D) float ndarray
        The polyline's points, in order (D = 2 or 3; px or mm).
    step : float, optional
        Arc length between points, from the start (the end itself not repeated).
    n : int, optional
        Number of points from start to end inclusive.

    Returns
    -------
    (K', D) float64 ndarray
        The resampled points.

    Raises
    ------
    ValueError
        Neither or both of ``step`` and ``n`` given.

    Examples
    --------
    >>> resample_polyline(np.array([[0.0, 0.0], [10.0, 0.0]]), n=3)
    array([[ 0.,  0.],
           [ 5.,  0.],
           [10.,  0.]])
    """
    if (step is None) == (n is None):
        raise ValueError("give step or n")
    poly = np.asarray(poly, float)
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))]
    ts = np.arange(0.0, s[-1], step) if step is not None else np.linspace(0.0, s[-1], n)
    return np.column_stack([np.interp(ts, s, poly[:, i]) for i in range(poly.shape[1])])


def iso_polylines(data: Any, value: float, what: str = "iso-line") -> list[np.ndarray]:
    """The iso-lines at ``value`` of a VTK dataset's point scalars, joined into polylines.

    On an image the lines are traced by flying edges, on a surface by the contour filter; VTK errors
    are raised (``pipeline.toolkit_logs.vtk_errors_raise``), not just logged.

    Parameters
    ----------
    data : vtkImageData or vtkPolyData
        A 2D image or a surface mesh with active point scalars.
    value : float
        The iso-value.
    what : str, optional
        What is traced, for error messages.

    Returns
    -------
    list of (K, 3) float64 ndarray
        The polylines in the dataset's coordinates, longest first; empty when the value is not crossed.

    Raises
    ------
    ToolkitError
        VTK reported an error.
    """
    from vtkmodules.util import numpy_support as ns
    from vtkmodules.vtkCommonDataModel import vtkImageData
    from vtkmodules.vtkFiltersCore import vtkContourFilter, vtkFlyingEdges2D, vtkStripper

    from pipeline.toolkit_logs import vtk_errors_raise

    # on an image, flying edges: the generic contour filter's segments do not all join into one loop
    cf = vtkFlyingEdges2D() if isinstance(data, vtkImageData) else vtkContourFilter()
    cf.SetInputData(data)
    cf.SetValue(0, float(value))
    st = vtkStripper()
    st.SetInputConnection(cf.GetOutputPort())
    st.JoinContiguousSegmentsOn()
    with vtk_errors_raise(what):
        st.Update()
    out = st.GetOutput()
    if out.GetNumberOfPoints() == 0 or out.GetLines().GetNumberOfCells() == 0:
        return []
    pts = ns.vtk_to_numpy(out.GetPoints().GetData()).astype(np.float64)
    offs = ns.vtk_to_numpy(out.GetLines().GetOffsetsArray())
    conn = ns.vtk_to_numpy(out.GetLines().GetConnectivityArray())
    lines = [pts[conn[offs[i] : offs[i + 1]]] for i in range(len(offs) - 1)]
    return sorted(lines, key=len, reverse=True)
