"""Exact high-resolution surfaces of the phantom's parts (ground truth for distance checks).

Each part's SDF is sampled on a fine grid (default 0.4 mm) around its bounding
box, exactly near the surface (hierarchical evaluation, as for the CT), and
its zero level set is extracted with VTK flying edges; the linear
interpolation of an SDF on a 0.4 mm grid is within a few micrometres of the
analytic surface for the smooth solids used here.
"""

from __future__ import annotations

import numpy as np
from vtkmodules.util import numpy_support as ns
from vtkmodules.vtkCommonDataModel import vtkImageData
from vtkmodules.vtkFiltersCore import vtkFlyingEdges3D

from pipeline.data import Mesh
from sample_volumes.anatomy import Anatomy
from sample_volumes.raster import _hier_eval
from sample_volumes.sdf import SDF

__all__ = ["exact_part_surface", "exact_surface"]


def exact_surface(
    sdf: SDF,
    name: str,
    step_mm: float = 0.4,
    to_scan: np.ndarray | None = None,
    shift_mm: np.ndarray | None = None,
    clip_lo: np.ndarray | None = None,
    clip_hi: np.ndarray | None = None,
) -> Mesh:
    """The zero level set of ``sdf`` as a closed triangle mesh, in the head frame.

    Parameters
    ----------
    to_scan, shift_mm : optional head pose; vertices are mapped to scanner LPS as
        ``R @ p + shift``.
    clip_lo, clip_hi : optional box (head frame) to restrict to (e.g. the CT field
        of view); the surface is closed by the box faces.
    """
    lo = sdf.lo - 2 * step_mm
    hi = sdf.hi + 2 * step_mm
    if clip_lo is not None:
        lo = np.maximum(lo, clip_lo)
    if clip_hi is not None:
        hi = np.minimum(hi, clip_hi)
    n = np.ceil((hi - lo) / step_mm).astype(int) + 1
    nx, ny, nz = (int(v) for v in n)
    diag = float(np.sqrt(3) * step_mm)
    levels = np.array([0.0])

    def to_world(ijk: np.ndarray) -> np.ndarray:
        return lo + ijk * step_mm

    vals = np.empty((nz, ny, nx), np.float32)
    slab = 32
    for z0 in range(0, nz, slab):
        z1 = min(nz, z0 + slab)
        d = _hier_eval(sdf, to_world, (z1 - z0, ny, nx), z0, diag, levels)
        vals[z0:z1] = d.reshape(z1 - z0, ny, nx)
    # close the surface at the box faces
    for sl in (np.s_[0, :, :], np.s_[-1, :, :], np.s_[:, 0, :], np.s_[:, -1, :], np.s_[:, :, 0], np.s_[:, :, -1]):
        vals[sl] = np.maximum(vals[sl], step_mm)
    img = vtkImageData()
    img.SetDimensions(nx, ny, nz)
    img.SetSpacing(step_mm, step_mm, step_mm)
    img.SetOrigin(*lo)
    arr = ns.numpy_to_vtk(np.ascontiguousarray(vals).ravel(), deep=True)
    img.GetPointData().SetScalars(arr)
    fe = vtkFlyingEdges3D()
    fe.SetInputData(img)
    fe.SetValue(0, 0.0)
    fe.ComputeNormalsOff()
    fe.ComputeScalarsOff()
    fe.Update()
    out = fe.GetOutput()
    pts = ns.vtk_to_numpy(out.GetPoints().GetData()).astype(np.float64)
    faces = ns.vtk_to_numpy(out.GetPolys().GetConnectivityArray()).reshape(-1, 3)
    if to_scan is not None:
        pts = pts @ np.asarray(to_scan).T
    if shift_mm is not None:
        pts = pts + np.asarray(shift_mm)
    # inside is negative here: flying edges winds faces toward increasing values,
    # so reverse them to point outward
    return Mesh(pts, faces[:, ::-1], name=name)


def exact_part_surface(anatomy: Anatomy, part: str, step_mm: float = 1.0) -> Mesh:
    """:func:`exact_surface` of one of the anatomy's parts in its head frame, made once per anatomy
    and step (the phantom writer and the tests ask for the same ones; the skin at 1 mm takes ~15 s).
    Treat the result as read-only."""

    def make() -> Mesh:
        m = exact_surface(anatomy.parts[part], part, step_mm=step_mm)
        m.vertices_mm.setflags(write=False)  # shared: an in-place change would reach every user
        m.faces.setflags(write=False)
        return m

    return anatomy.derive(f"exact_surface:{part}:{float(step_mm)}", make)
