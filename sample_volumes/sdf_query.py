"""Surface queries on the phantom's exact SDF parts (the ground-truth side of the landmark rules)."""

from __future__ import annotations

import numpy as np
from vtkmodules.util import numpy_support as ns
from vtkmodules.vtkCommonDataModel import vtkImageData
from vtkmodules.vtkFiltersCore import vtkContourFilter, vtkStripper

from sample_volumes.raster import LIPSCHITZ, _hier_eval
from sample_volumes.sdf import SDF, project_to_surface

__all__ = ["SdfQuery"]

_AX = {"x": 0, "y": 1, "z": 2}


class SdfQuery:
    """:class:`stages.model.landmarks.SurfaceQuery` on an SDF, in its own frame.

    Sections sample the SDF on a 0.1 mm grid in the plane and contour it
    (marching squares); points are then within a few micrometres of the surface
    and :meth:`project` puts a chosen one exactly on it.
    """

    def __init__(self, sdf: SDF, step_mm: float = 0.1):
        self.sdf = sdf
        self.step = step_mm

    def section(self, axis: str, offset_mm: float, lo: np.ndarray, hi: np.ndarray) -> list[np.ndarray]:
        a = _AX[axis]
        uv = [i for i in range(3) if i != a]
        m = 4 * self.step  # margin so contours are not cut exactly at the box edge
        # grid lines at multiples of the step, so mirror-image boxes sample mirror-image points
        u = np.arange(np.floor((lo[uv[0]] - m) / self.step), np.ceil((hi[uv[0]] + m) / self.step) + 1) * self.step
        v = np.arange(np.floor((lo[uv[1]] - m) / self.step), np.ceil((hi[uv[1]] + m) / self.step) + 1) * self.step
        k0 = np.array([u[0], v[0]]) / self.step

        def to_plane(ij: np.ndarray) -> np.ndarray:
            # (k0 + i) * step: the very values np.arange(...) * step gives at whole i
            P = np.empty((len(ij), 3))
            P[:, a] = offset_mm
            P[:, uv[0]] = (np.round(k0[0]) + ij[:, 0]) * self.step
            P[:, uv[1]] = (np.round(k0[1]) + ij[:, 1]) * self.step
            return P

        # exact values only where a contour may pass: every corner of a cell that the zero
        # level crosses lies within a cell diagonal of the surface, so within LIPSCHITZ
        # diagonals in value; the rest keeps a coarse value of the right sign, so the
        # contour is the same as from the full grid, at a fraction of the evaluations
        diag = self.step * np.sqrt(2.0)
        d = _hier_eval(self.sdf, to_plane, (1, len(v), len(u)), 0, diag, np.zeros(1), margin=1.05 * LIPSCHITZ * diag)
        img = vtkImageData()
        img.SetDimensions(len(u), len(v), 1)
        img.SetOrigin(u[0], v[0], 0.0)
        img.SetSpacing(self.step, self.step, 1.0)
        img.GetPointData().SetScalars(ns.numpy_to_vtk(d.astype(np.float64), deep=True))
        cf = vtkContourFilter()
        cf.SetInputData(img)
        cf.SetValue(0, 0.0)
        st = vtkStripper()
        st.SetInputConnection(cf.GetOutputPort())
        st.JoinContiguousSegmentsOn()
        st.Update()
        out = st.GetOutput()
        if out.GetNumberOfPoints() == 0:
            return []
        pts2 = ns.vtk_to_numpy(out.GetPoints().GetData())
        lines = out.GetLines()
        offsets = ns.vtk_to_numpy(lines.GetOffsetsArray())
        conn = ns.vtk_to_numpy(lines.GetConnectivityArray())
        polys = []
        for i in range(len(offsets) - 1):
            ids = conn[offsets[i] : offsets[i + 1]]
            q = np.empty((len(ids), 3))
            q[:, a] = offset_mm
            q[:, uv[0]] = pts2[ids, 0]
            q[:, uv[1]] = pts2[ids, 1]
            polys.append(q)
        return polys

    def project(self, p: np.ndarray) -> np.ndarray:
        return project_to_surface(self.sdf, np.asarray(p, float).reshape(1, 3))[0]
