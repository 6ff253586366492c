"""Point-to-surface distances (VTK, in C++), for accuracy reports and tests."""

from __future__ import annotations

import numpy as np
from vtkmodules.util import numpy_support as ns
from vtkmodules.vtkCommonCore import vtkPoints
from vtkmodules.vtkFiltersCore import vtkImplicitPolyDataDistance

from pipeline.data import Mesh

__all__ = ["point_to_surface_mm", "surface_distance_stats"]


def point_to_surface_mm(points_mm: np.ndarray, surface: Mesh, signed: bool = False) -> np.ndarray:
    """Distance (mm) from each point (N, 3) to the closest point of ``surface``.

    Signed distances are negative inside a closed, outward-oriented surface.
    """
    f = vtkImplicitPolyDataDistance()
    f.SetInput(surface.to_vtk())
    pts = vtkPoints()
    pts.SetData(ns.numpy_to_vtk(np.ascontiguousarray(points_mm, dtype=np.float64), deep=True))
    out = ns.numpy_to_vtk(np.zeros(len(points_mm)), deep=True)
    f.FunctionValue(pts.GetData(), out)
    d = ns.vtk_to_numpy(out).copy()
    return d if signed else np.abs(d)


def surface_distance_stats(a: Mesh, b: Mesh) -> dict[str, float]:
    """Symmetric surface distance between two meshes: mean, RMS, 95th percentile and max (mm)."""
    d = np.concatenate([point_to_surface_mm(a.vertices_mm, b), point_to_surface_mm(b.vertices_mm, a)])
    return {
        "mean_mm": float(d.mean()),
        "rms_mm": float(np.sqrt((d**2).mean())),
        "p95_mm": float(np.percentile(d, 95)),
        "max_mm": float(d.max()),
    }
