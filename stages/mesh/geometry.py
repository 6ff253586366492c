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
    """Area-weighted face normals (M, 3): the cross product, length = 2 × area (mm²)."""
    v, f = m.vertices_mm, m.faces
    return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])


def face_areas(m: Mesh) -> np.ndarray:
    """Face areas (M,) in mm²."""
    return 0.5 * np.linalg.norm(face_normals(m), axis=1)


def folded_faces(faces: np.ndarray, rest_mm: np.ndarray, moved_mm: np.ndarray) -> np.ndarray:
    """True for the faces a motion turned over: the moved face's normal points against the rest
    one's (more than 90°), where a simulated skin folds over. ``rest_mm``: (N, 3); ``moved_mm``:
    (N, 3) or (T, N, 3), the same vertices moved (one frame or T); returns (M,) or (T, M). A face
    degenerate at rest is never folded."""
    rest = face_normals(Mesh(rest_mm, faces))
    x = np.asarray(moved_mm, float)
    moved = np.cross(x[..., faces[:, 1], :] - x[..., faces[:, 0], :], x[..., faces[:, 2], :] - x[..., faces[:, 0], :])
    return np.einsum("...ij,ij->...i", moved, rest) < 0.0


def vertex_normals(m: Mesh) -> np.ndarray:
    """Unit vertex normals (N, 3): area-weighted mean of the adjacent face normals."""
    fn = face_normals(m)
    nv = m.n_vertices
    idx = m.faces.ravel()
    w = np.repeat(fn, 3, axis=0)
    n = np.column_stack([np.bincount(idx, weights=w[:, k], minlength=nv) for k in range(3)])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.maximum(length, 1e-12)


def grid_subsample(points_mm: np.ndarray, cell_mm: float) -> np.ndarray:
    """Indices of one point per occupied cubic cell of side ``cell_mm`` (the first met), sorted."""
    if len(points_mm) == 0:
        return np.zeros(0, np.int64)
    keys = np.floor(np.asarray(points_mm) / cell_mm).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]  # one int per cell: 1-D unique is fast
    _, idx = np.unique(flat, return_index=True)
    return np.sort(idx)


def resample_polyline(poly: np.ndarray, *, step: float | None = None, n: int | None = None) -> np.ndarray:
    """Points at equal arc length along a polyline (K, D): every ``step`` from its start (the end
    itself not repeated), or ``n`` points from start to end inclusive. Give exactly one of the two."""
    if (step is None) == (n is None):
        raise ValueError("give step or n")
    poly = np.asarray(poly, float)
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))]
    ts = np.arange(0.0, s[-1], step) if step is not None else np.linspace(0.0, s[-1], n)
    return np.column_stack([np.interp(ts, s, poly[:, i]) for i in range(poly.shape[1])])


def iso_polylines(data: Any, value: float, what: str = "iso-line") -> list[np.ndarray]:
    """The iso-lines at ``value`` of a VTK dataset's point scalars (a 2D image or a surface mesh),
    joined into polylines: a list of (K, 3) point arrays (the dataset's coordinates), longest first.

    VTK errors are raised (``pipeline.toolkit_logs.vtk_errors_raise``), not just logged.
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
