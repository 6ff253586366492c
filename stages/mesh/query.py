"""Geometric queries on triangle meshes: plane sections, nearest surface points, segment hits.

:class:`MeshQuery` is the mesh side of :class:`stages.model.landmarks.SurfaceQuery`
(the phantom's exact SDF is the other side, ``sample_volumes/sdf_query.py``):
the same landmark rules run on both.
"""

from __future__ import annotations

import numpy as np
from vtkmodules.util import numpy_support as ns
from vtkmodules.vtkCommonCore import reference, vtkIdList, vtkPoints
from vtkmodules.vtkCommonDataModel import vtkPlane, vtkStaticCellLocator
from vtkmodules.vtkFiltersCore import vtkCutter, vtkStripper

from pipeline.data import Mesh
from pipeline.toolkit_logs import vtk_errors_raise

__all__ = ["MeshQuery"]

_AX = {"x": 0, "y": 1, "z": 2}


class MeshQuery:
    """Section and projection queries on one closed surface (LPS or any frame, mm).

    The VTK polydata and a static cell locator are built once; sections are
    clipped to their box before stripping, so a query costs one pass over the
    cells the plane cuts.

    Parameters
    ----------
    mesh : Mesh
        The surface; its vertices are used as given (no copy of the frame).

    Examples
    --------
    >>> import numpy as np
    >>> from pipeline.data import Mesh
    >>> tet = Mesh(np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], float),
    ...            np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))
    >>> q = MeshQuery(tet)
    >>> q.project(np.array([20.0, 0.0, 0.0]))
    array([10.,  0.,  0.])
    >>> q.segment_hits(np.array([1.0, 1.0, -5.0]), np.array([1.0, 1.0, 20.0]))
    array([0.2 , 0.52])
    """

    def __init__(self, mesh: Mesh):
        self.mesh = mesh
        self._pd = mesh.to_vtk()
        self._loc = vtkStaticCellLocator()
        self._loc.SetDataSet(self._pd)
        self._loc.BuildLocator()
        tri = mesh.vertices_mm[mesh.faces]
        self._face_lo, self._face_hi = tri.min(axis=1), tri.max(axis=1)

    def section(self, axis: str, offset_mm: float, lo: np.ndarray, hi: np.ndarray) -> list[np.ndarray]:
        """Contour polylines where the plane ``p[axis] = offset_mm`` cuts the mesh, within [lo, hi].

        Only faces reaching the plane inside the box (widened by 3 mm) are cut; the polylines are split
        where they leave the box (widened by 2 mm), and pieces of fewer than two points are dropped.

        Parameters
        ----------
        axis : {'x', 'y', 'z'}
            The plane's normal axis.
        offset_mm : float
            The plane's position on that axis (mm).
        lo, hi : (3,) float ndarray
            Corners of the box of interest (mm).

        Returns
        -------
        list of (K, 3) float64 ndarray
            The contour pieces (mm), their ``axis`` coordinate exactly ``offset_mm``.

        Raises
        ------
        ToolkitError
            VTK reported an error.
        """
        a = _AX[axis]
        normal = [0.0, 0.0, 0.0]
        normal[a] = 1.0
        origin = [0.0, 0.0, 0.0]
        origin[a] = float(offset_mm)
        plane = vtkPlane()
        plane.SetOrigin(origin)
        plane.SetNormal(normal)
        # only the faces that reach the plane inside the (widened) box: a dense 2 M-face skin
        # would otherwise be scanned whole for every landmark
        m = 3.0
        lo_b, hi_b = np.asarray(lo, float) - m, np.asarray(hi, float) + m
        lo_b[a], hi_b[a] = offset_mm, offset_mm
        sel = np.all((self._face_hi >= lo_b) & (self._face_lo <= hi_b), axis=1)
        if not sel.any():
            return []
        used, inv = np.unique(self.mesh.faces[sel], return_inverse=True)
        sub = Mesh(self.mesh.vertices_mm[used], inv.reshape(-1, 3)).to_vtk()
        cut = vtkCutter()
        cut.SetInputData(sub)
        cut.SetCutFunction(plane)
        st = vtkStripper()
        st.SetInputConnection(cut.GetOutputPort())
        st.JoinContiguousSegmentsOn()
        with vtk_errors_raise("section of " + (self.mesh.name or "mesh")):
            st.Update()
        out = st.GetOutput()
        if out.GetNumberOfPoints() == 0 or out.GetLines().GetNumberOfCells() == 0:
            return []
        pts = ns.vtk_to_numpy(out.GetPoints().GetData()).astype(np.float64)
        pts[:, a] = offset_mm
        lines = out.GetLines()
        offsets = ns.vtk_to_numpy(lines.GetOffsetsArray())
        conn = ns.vtk_to_numpy(lines.GetConnectivityArray())
        m = 2.0  # keep a margin around the box so contours are not cut at its edge
        keep = np.all((pts >= np.asarray(lo) - m) & (pts <= np.asarray(hi) + m), axis=1)
        polys: list[np.ndarray] = []
        for i in range(len(offsets) - 1):
            ids = conn[offsets[i] : offsets[i + 1]]
            # split the polyline where it leaves the box: runs of kept points
            k = keep[ids]
            if not k.any():
                continue
            edges = np.flatnonzero(np.diff(np.r_[0, k.astype(np.int8), 0]))
            for s, e in zip(edges[::2], edges[1::2], strict=True):
                if e - s >= 2:
                    polys.append(pts[ids[s:e]])
        return polys

    def project(self, p: np.ndarray) -> np.ndarray:
        """The nearest point of the surface to ``p``.

        Parameters
        ----------
        p : (3,) float ndarray
            A point (mm).

        Returns
        -------
        (3,) float64 ndarray
            The closest surface point (mm).
        """
        closest = [0.0, 0.0, 0.0]
        cell, sub, d2 = reference(0), reference(0), reference(0.0)
        self._loc.FindClosestPoint([float(v) for v in np.asarray(p, float)], closest, cell, sub, d2)
        return np.array(closest)

    def closest(self, p: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
        """The closest surface point to ``p``, with its face and barycentric coordinates.

        Parameters
        ----------
        p : (3,) float ndarray
            A point (mm).

        Returns
        -------
        face : int
            The face the closest point lies on.
        bary : (3,) float64 ndarray
            Its barycentric coordinates in that face (non-negative, summing to 1).
        point : (3,) float64 ndarray
            The point (mm), ``bary @ face_vertices``.
        """
        closest = [0.0, 0.0, 0.0]
        cell, sub, d2 = reference(0), reference(0), reference(0.0)
        self._loc.FindClosestPoint([float(v) for v in np.asarray(p, float)], closest, cell, sub, d2)
        face = int(cell)
        tri = self.mesh.vertices_mm[self.mesh.faces[face]]
        x = np.array(closest)
        # barycentric coordinates by least squares in the triangle's plane
        A = np.column_stack([tri[1] - tri[0], tri[2] - tri[0]])
        uv, *_ = np.linalg.lstsq(A, x - tri[0], rcond=None)
        bary = np.clip(np.array([1 - uv.sum(), uv[0], uv[1]]), 0.0, 1.0)
        bary /= bary.sum()
        return face, bary, bary @ tri

    def segment_hits(self, a: np.ndarray, b: np.ndarray, tol_mm: float = 1e-3) -> np.ndarray:
        """Parametric positions t ∈ [0, 1] where the segment a→b crosses the surface (sorted, unique).

        VTK reports a crossing once per cell it touches: a hit on an edge or a
        vertex comes back two or more times; those are merged (to 1e-4 of the segment).

        Parameters
        ----------
        a, b : (3,) float ndarray
            The segment's ends (mm).
        tol_mm : float, optional
            The locator's intersection tolerance (mm).

        Returns
        -------
        (K,) float64 ndarray
            The crossings' positions along the segment (0 at ``a``, 1 at ``b``), rounded to 1e-4.
        """
        pts, ids = vtkPoints(), vtkIdList()
        self._loc.IntersectWithLine([float(v) for v in a], [float(v) for v in b], tol_mm, pts, ids)
        if pts.GetNumberOfPoints() == 0:
            return np.zeros(0)
        x = ns.vtk_to_numpy(pts.GetData()).astype(float)
        ab = np.asarray(b, float) - np.asarray(a, float)
        t = (x - np.asarray(a, float)) @ ab / max(float(ab @ ab), 1e-12)
        return np.unique(np.round(t, 4))
