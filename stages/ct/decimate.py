"""Decimation of surfaces to target face counts.

Backends (``../shared/MEASURED.md``, 2.0 M -> 20 k faces, same 0.04 mm error):
``fast-simplification`` 3 s (default), ``pymeshlab`` quadric edge collapse
30 s (best triangle quality), ``vtk`` vtkQuadricDecimation 23 s.
fast-simplification can stop short of the target at low aggressiveness, so the
face count is checked and the call repeated more aggressively if needed.
"""

from __future__ import annotations

import logging
from typing import Literal

import numpy as np
from pydantic import Field

from pipeline.data import Mesh
from pipeline.errors import StageError
from pipeline.stage import Params, module_backend, stage
from pipeline.toolkit_logs import vtk_errors_raise
from stages.mesh.topology import keep_large_pieces
from stages.tolerances import DECIMATION_TARGET_SLACK

__all__ = ["DecimateParams", "decimate", "decimate_mesh"]

log = logging.getLogger("headmodel.stages.ct.decimate")


class DecimateParams(Params):
    """Target face counts and the decimation backend."""

    target_faces: int = Field(40000, gt=0, description="Faces per surface after decimation.")
    surface_target_faces: dict[str, int] = Field(
        default_factory=lambda: {"skull": 60000},
        description="Per-surface overrides of target_faces, by surface name (skin, skull, ...).",
    )
    backend: Literal["auto", "fast-simplification", "pymeshlab", "vtk"] = Field(
        "auto", description="`auto`: the first available of fast-simplification, pymeshlab, vtk."
    )
    aggressiveness: float = Field(
        7.0, ge=0, le=10, description="fast-simplification `agg`: higher is faster and coarser."
    )

    def target_for(self, name: str) -> int:
        return self.surface_target_faces.get(name, self.target_faces)


def _fast_simplification(mesh: Mesh, target: int, agg: float) -> Mesh:
    import fast_simplification

    for a in (agg, min(10.0, agg + 2), 10.0):
        # the C++ binding needs writable, contiguous arrays (ours are frozen)
        pts, faces = fast_simplification.simplify(
            np.array(mesh.vertices_mm), np.array(mesh.faces), target_count=target, agg=a
        )
        if len(faces) <= (1 + DECIMATION_TARGET_SLACK) * target:
            break
        log.info(
            "%s: fast-simplification stopped at %d faces (target %d, agg %.1f); retrying",
            mesh.name,
            len(faces),
            target,
            a,
        )
    return Mesh(pts, faces, name=mesh.name)


def _pymeshlab(mesh: Mesh, target: int) -> Mesh:
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(mesh.vertices_mm, mesh.faces))
    ms.meshing_decimation_quadric_edge_collapse(
        targetfacenum=target, preservenormal=True, preservetopology=True, planarquadric=True
    )
    m = ms.current_mesh()
    return Mesh(m.vertex_matrix(), m.face_matrix(), name=mesh.name)


def _vtk(mesh: Mesh, target: int) -> Mesh:
    from vtkmodules.vtkFiltersCore import vtkQuadricDecimation

    f = vtkQuadricDecimation()
    f.SetInputData(mesh.to_vtk())
    f.SetTargetReduction(1.0 - target / mesh.n_faces)
    f.VolumePreservationOn()
    with vtk_errors_raise(f"decimating {mesh.name}"):
        f.Update()
    return Mesh.from_vtk(f.GetOutput(), mesh.name)


def decimate_mesh(mesh: Mesh, target: int, backend: str = "fast-simplification", agg: float = 7.0) -> Mesh:
    """Decimate one surface to about ``target`` faces (no-op when already smaller)."""
    if mesh.n_faces <= target:
        return mesh
    if backend == "fast-simplification":
        out = _fast_simplification(mesh, target, agg)
    elif backend == "pymeshlab":
        out = _pymeshlab(mesh, target)
    elif backend == "vtk":
        out = _vtk(mesh, target)
    else:
        raise StageError("decimate", backend, f"unknown backend '{backend}'")
    # collapses can leave unreferenced vertices or slivers detached from the surface
    out, _ = keep_large_pieces(out, min_faces=4)
    return out


@stage(
    name="decimate",
    version="1",
    params=DecimateParams,
    consumes={"surfaces": "surfaces_smooth"},
    produces=("surfaces",),
    backends=(
        module_backend("fast-simplification", "fast_simplification", "pip install fast-simplification"),
        module_backend("pymeshlab", "pymeshlab", "pip install pymeshlab"),
        module_backend("vtk", "vtkmodules.vtkFiltersCore", "pip install vtk"),
    ),
)
def decimate(
    surfaces: dict[str, Mesh], params: DecimateParams, backend: str = "fast-simplification"
) -> dict[str, Mesh]:
    """Decimate every surface to its target face count (``target_faces``, per-surface overrides)."""
    out = {}
    for name, mesh in surfaces.items():
        target = params.target_for(name)
        dec = decimate_mesh(mesh, target, backend, params.aggressiveness)
        log.info("%s: %d -> %d faces (%s)", name, mesh.n_faces, dec.n_faces, backend)
        out[name] = dec
    return out
