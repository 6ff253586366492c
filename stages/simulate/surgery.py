"""Jaw-surgery simulation (an application in the paper): move bone segments, predict the face.

``simulate: {surgery: ...}`` (``pipeline.config.Surgery``: procedure,
``setback_mm`` shorthand or segment moves, solver) runs three stages:

* ``mesh_soft_tissue`` (FEM only): the tetrahedral mesh of the tissue
  between skin and bone in the lower face (``stages/physics/tetmesh.py``),
  cut along the oral fissure; cached by the model and its parameters, so
  changing the plan's amounts reuses it;
* ``simulate_surgery``: resolves the plan (``surgery_plan.py``), checks
  that no moved segment enters another bone, then solves the soft tissue
  with the same boundary conditions in either model:

  - **mass-spring** (eq. 1): the model's network with the mouth opened;
    kinematic bone nodes follow their piece; static equilibrium;
  - **fem**: linear elasticity (or corotational, large deformation) on the
    tet mesh, near-incompressible (ν 0.45 default); nodes on moved bone
    follow their segment, nodes on fixed bone and on the crop faces stay,
    skin free; optionally the tissue slides on the teeth (normal held only);
    the skin's displacement is interpolated from the tets;
  - **both**: FEM for the prediction, the mass-spring answer beside it and
    their agreement in ``surgery.json``.

* ``write_surgery`` (``stages/io/simulation_files.py``): the outputs in
  the run folder's ``simulation/surgery-<name>/``.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Any, Literal

import numpy as np
from pydantic import Field
from scipy.spatial import cKDTree

from pipeline.data import HeadModel, Mesh, TetMesh
from pipeline.errors import ConfigError, ConfigProblem, StageError
from pipeline.stage import Params, stage
from stages.mesh.distance import closest_points, depth_inside_mm
from stages.mesh.geometry import vertex_normals
from stages.physics.build import PhysicsParams, build_network, fissure_path
from stages.physics.fem import (
    lumped_body_force,
    solve_corotational,
    solve_linear,
    stiffness_matrix,
    tet_quality,
    tet_volumes_mm3,
)
from stages.physics.integrate import static_equilibrium
from stages.physics.loads import Loads, apply_rigid, frame_axes, gravity_lps, head_coords
from stages.physics.tetmesh import (
    TetMeshError,
    bone_part_names,
    boundary_faces,
    classify_boundary,
    mesh_quality,
    split_mouth,
    tetwild_tet_mesh,
    voxel_grid_shape,
    voxel_tet_mesh,
)
from stages.simulate.surgery_plan import (
    SurgicalPlan,
    check_collisions,
    depth_inside_moved_mm,
    moved_parts,
    piece_meshes,
    resolve_plan,
    segment_labels,
    with_crest_stand_ins,
)

__all__ = [
    "FemBoundary",
    "FemParams",
    "MeshParams",
    "SurgeryParams",
    "fem_boundary",
    "landmark_table",
    "locate",
    "mesh_soft_tissue",
    "simulate_surgery",
    "solve_fem",
    "solve_mass_spring",
    "tissue_mesh",
]

log = logging.getLogger("headmodel.stages.simulate")

#: soft landmark -> the hard landmarks whose movement it follows (the ratio is taken against the first
#: the model has that moves): the pairs of the setback literature (soft/bony pogonion, B, lower lip/lower
#: incisor, upper lip against the upper incisor, else the lower incisor that drives it in a mandibular
#: move); without teeth (edentulous) each incisor tip's alveolar crest point in its place
SOFT_HARD_PAIRS: dict[str, tuple[str, ...]] = {
    soft: with_crest_stand_ins(hard)
    for soft, hard in {
        "Pog'": ("Pog",),
        "B'": ("B",),
        "Me'": ("Me",),
        "Gn'": ("Gn",),
        "Li": ("LIT",),
        "Sto": ("LIT",),
        "Ls": ("UIT", "LIT"),
        "Sn": ("A", "LIT"),
        "Prn": ("ANS", "LIT"),
    }.items()
}
#: a hard landmark moving less than this (mm) does not define a ratio
RATIO_MIN_MOVE_MM = 0.1
#: each widening of the osteotomy's release (FemParams.release_widenings) adds this much: a quarter of
#: the default 4 mm voxel, so the band grows by less than an element per step
RELEASE_WIDEN_STEP_MM = 1.0
#: a tet flatter than this after the move (mean-ratio quality: 1 regular, 0 flat, < 0 inverted; the voxel
#: mesh's tets start at 0.76) counts as one that inverts, and the release is widened as for one: its strain
#: means nothing and a little more motion inverts it (6 mm setback on the prognathic phantom:
#: three tets at 0.019-0.10 on the left ramus' release edge with 5.8 mm released; with 6.8 the worst
#: tet anywhere is 0.27)
FLAT_TET_QUALITY = 0.05
#: CG's relative residual of the solves that only screen a release for inverted tets (the answer kept is
#: solved to ``CG_RTOL``)
SCREEN_RTOL = 1e-3


class MeshParams(Params):
    """How the soft tissue is tetrahedralised for the FEM solver."""

    mesher: Literal["auto", "voxel", "tetwild"] = Field(
        "voxel",
        description="'voxel' (six tets per voxel of the tissue, < 1 s, regular quality), 'tetwild' (fTetWild, "
        "conforming to the surfaces, ~1-3 min), 'auto' (tetwild, the voxel mesh when it fails or exceeds "
        "tetwild_timeout_s). The voxel mesh is the default: see docs for the measured accuracy and speed.",
    )
    voxel_mm: float = Field(4.0, gt=0.5, le=10, description="Voxel size of the voxel mesher.")
    tetwild_edge_mm: float = Field(8.0, gt=1, le=30, description="fTetWild's ideal edge length.")
    tetwild_timeout_s: float = Field(240.0, gt=0, description="fTetWild is stopped (and the voxel mesh used) after.")
    tetwild_skin_faces: int = Field(4000, ge=500, description="The skin is coarsened to this many faces first.")
    tetwild_bone_faces: int = Field(5000, ge=500, description="All bones together are coarsened to this many.")
    roi_top_mm: float = Field(10.0, description="Region of interest: up to this height above the Frankfort plane.")
    roi_back_mm: float = Field(30.0, description="Region of interest: up to this far behind the porions.")
    roi_neck_mm: float = Field(
        10.0, ge=0, description="Region of interest: from this far above the skin's lowest point (the neck's cut)."
    )
    cut_mouth: bool = Field(True, description="Cut the tissue along the oral fissure so the lips slide apart.")
    refine_osteotomy_mm: float = Field(
        10.0,
        ge=0,
        description="Voxel mesher: voxels within this distance of bone lying within this distance of bone "
        "that the plan moves differently (the osteotomies' edges, the opposing teeth) are halved, so the "
        "edge of the released tissue is placed twice as finely (see docs for the measured convergence); 0: off.",
    )
    refine_mouth_corners_mm: float = Field(
        10.0,
        ge=0,
        description="Voxel mesher: voxels within this distance of a mouth corner (Ch) are halved, so the end "
        "of the oral fissure's cut is placed to half a voxel (6 mm setback: the default mesh's largest "
        "difference from 2 mm voxels 0.58 -> 0.39 mm, at the corner, for 1 % more tets); 0: off.",
    )


class FemParams(Params):
    """The FEM solver of the surgery simulation."""

    model: Literal["linear", "corotational"] = Field(
        "linear", description="Linear elasticity, or corotational (large rotations, iterated)."
    )
    poisson: float = Field(0.45, ge=0.0, le=0.49, description="Poisson's ratio (soft tissue: 0.45-0.49).")
    youngs_kpa: float = Field(
        3.0, gt=0, description="Young's modulus (facial soft tissue: ~1-10 kPa); matters only with gravity."
    )
    osteotomy_release_mm: float = Field(
        4.5,
        ge=0,
        description="Tissue on bone within this distance of bone that moves differently (the other side of "
        "an osteotomy, where the periosteum is stripped; the opposing teeth) is released from the bone: a jump "
        "in the bone's motion under one element would invert it.",
    )
    osteotomy_release_per_mm: float = Field(
        0.8,
        ge=0,
        description="...and at least this many mm per mm of the largest bone move: a larger jump needs a wider "
        "release (9 mm setback: 7.2 mm; at 4.5 mm, 33 of 132 k tets inverted).",
    )
    release_widenings: int = Field(
        6,
        ge=0,
        le=10,
        description="While a tet inverts (or is nearly flat: quality < 0.05) after the move, the release is "
        "widened by 1 mm and the FEM solved "
        "again, up to this many times (a mesh fine at the osteotomy resolves the strain at the release's edge: "
        "the default refined mesh and a 2 mm one invert three tets at a 6 mm setback with 4.8 mm released, none "
        "with 5.8, where three are nearly flat, none with 6.8; at 9 mm some up to 12.2 mm, none with 13.2); "
        "0: never. Tets still inverted after them are "
        "warned about.",
    )
    sliding: Literal["none", "teeth"] = Field(
        "none", description="'teeth': tissue on the teeth follows only their normal motion (slides along them)."
    )


class SurgeryParams(Params):
    """How a surgical plan is simulated (what to do is ``simulate.surgery``)."""

    on_collision: Literal["error", "warn"] = Field(
        "error", description="A moved segment entering another bone: stop with an error, or warn and go on."
    )
    teeth_contact_mm: float = Field(0.5, ge=0, description="Teeth may enter each other this deep (contact).")
    large_move_mm: float = Field(
        15.0,
        gt=0,
        description="A bone moving farther than this is warned about (run log and surgery.json 'warnings'): "
        "beyond orthognathic moves (mandibular setback or advancement, Le Fort I: up to ~10-12 mm) and the "
        "small-strain range the linear FEM and the mass-spring tethers are made for.",
    )
    bone_contact_mm: float = Field(0.5, ge=0, description="Other bones may enter each other this deep.")
    posture: Literal["capture", "upright", "supine", "none"] = Field(
        "capture", description="Gravity relative to the capture posture (as for expressions): 'capture' adds none."
    )
    static_tol_mm: float = Field(0.01, gt=0, description="The mass-spring equilibrium's Newton tolerance.")
    load_steps: int = Field(3, ge=1, le=20, description="Mass-spring continuation steps (the move in increments).")
    fem: FemParams = Field(default_factory=FemParams, description="The FEM solver (solver: fem or both).")
    physics: PhysicsParams = Field(
        default_factory=lambda: PhysicsParams(open_mouth="always", support_radius_mm=8.0),
        description="The mass-spring network: the mouth opened (the lips slide on each other) and each skin "
        "node supported by the tissue springs within 8 mm (4 mm for expressions): with 4 mm the upper lip "
        "follows a setback by 0.39 of the lower incisor's move on the prognathic phantom, with 8 mm by 0.09 "
        "(clinically < 0.3).",
    )


def _roi(model: HeadModel, params: MeshParams, pad_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Head-frame box of the lower face: the skin's extent, up to roi_top_mm and back to roi_back_mm."""
    h = head_coords(model, model.skin.vertices_mm)
    lo = h.min(axis=0) - pad_mm
    hi = h.max(axis=0) + pad_mm
    po = [model.landmarks[k] for k in ("Po_L", "Po_R") if k in model.landmarks]
    y_po = float(np.mean([head_coords(model, np.array([p.position_mm]))[0, 1] for p in po])) if po else 0.0
    hi[1] = min(hi[1], y_po + params.roi_back_mm)
    hi[2] = min(hi[2], params.roi_top_mm)
    lo[2] = h[:, 2].min() + params.roi_neck_mm  # the neck's cut is no free surface: held like the crop
    return lo, hi


def _mouth_plane(model: HeadModel) -> tuple[float, float, np.ndarray] | None:
    """(height of the oral fissure (head frame z, mm), its half width + 2 mm, the Ch_L, Ch_R, Sto points)."""
    names = ("Ch_L", "Ch_R", "Sto")
    if not all(n in model.landmarks for n in names):
        return None
    pts = head_coords(model, np.array([model.landmarks[n].position_mm for n in names]))
    return float(pts[:, 2].mean()), float(np.abs(pts[:, 0]).max()) + 2.0, pts


def _mouth_zone(model: HeadModel, tm: TetMesh) -> tuple[np.ndarray, np.ndarray] | None:
    """(zone nodes (N,) bool, upper tets (T,) bool) of the oral fissure cut, or None without the landmarks.

    The cut is the horizontal plane through the mouth corners and stomion,
    between the corners (+2 mm), from the skin back to the front of the teeth.
    """
    plane = _mouth_plane(model)
    if plane is None:
        return None
    z_cut, x_half, pts = plane
    h = head_coords(model, tm.nodes_mm)
    teeth = [model.skull[p].vertices_mm for p in ("teeth_upper", "teeth_lower") if p in model.skull]
    if teeth:
        th = head_coords(model, np.vstack(teeth))
        # the front of the arches per 2 mm of x (the smallest y of the teeth in each bin)
        bins = np.round(th[:, 0] / 2.0).astype(int)
        keys, inv = np.unique(bins, return_inverse=True)
        front = np.full(len(keys), np.inf)
        np.minimum.at(front, inv, th[:, 1])
        y_front = np.interp(h[:, 0] / 2.0, keys, front)
    else:
        y_front = np.full(len(h), float(pts[:, 1].max()) + 10.0)
    # the nodes of the grid layer nearest the cut height (tets straddle it otherwise)
    dz = np.abs(h[:, 2] - z_cut)
    step = float(np.median(np.abs(np.diff(np.unique(np.round(h[:, 2], 3)))))) if len(h) > 1 else 1.0
    zone = (dz <= 0.5 * step + 1e-6) & (np.abs(h[:, 0]) <= x_half) & (h[:, 1] < y_front)
    centroid_z = h[tm.tets, 2].mean(axis=1)
    return zone, centroid_z > z_cut


@stage(
    name="mesh_soft_tissue",
    version="4",
    params=MeshParams,
    consumes={"model": "head_model", "solver": "plan.surgery_solver", "surgery": "plan.surgery"},
    produces=("tet_mesh",),
)
def mesh_soft_tissue(
    model: HeadModel, solver: str | None, surgery: dict[str, Any] | None, params: MeshParams
) -> TetMesh | None:
    """The tet mesh of the lower face's soft tissue, refined near the plan's osteotomies (FEM surgery only).

    Parameters
    ----------
    model : HeadModel
        The model (``head_model``).
    solver : str or None
        The plan's surgery solver (``plan.surgery_solver``): ``fem``, ``both`` or ``mass-spring``.
    surgery : dict or None
        The run file's ``simulate.surgery`` (``plan.surgery``), whose moves place the refinement.
    params : MeshParams
        Mesher, voxel size (mm), region of interest, refinement and mouth cut.

    Returns
    -------
    TetMesh or None
        The tagged, mouth-cut mesh (:func:`tissue_mesh`); None for the mass-spring solver.

    Raises
    ------
    StageError
        ``mesher: tetwild`` and fTetWild failed.
    ConfigError
        The plan does not fit the model.

    Examples
    --------
    >>> from stages.simulate.surgery import mesh_soft_tissue
    >>> tm = mesh_soft_tissue(model, "fem", {"procedure": "bsso", "setback_mm": 6.0}, voxel_mm=3.0)  # doctest: +SKIP
    >>> sorted(tm.surface_tags)  # doctest: +SKIP
    ['bone', 'bone_part', 'crop', 'mouth_cut', 'skin']
    """
    if solver not in ("fem", "both"):
        return None
    plan = resolve_plan(model, surgery) if surgery else None
    return tissue_mesh(model, params, plan)


def tissue_mesh(model: HeadModel, params: MeshParams, plan: SurgicalPlan | None = None) -> TetMesh:
    """The tagged, mouth-cut tet mesh of a model (the function behind ``mesh_soft_tissue``).

    fTetWild first when asked (``auto`` falls back to the voxel mesher with a warning), else the voxel
    mesher on a grid with a node layer at the oral fissure's height; with a ``plan``, voxels near its
    osteotomies (``refine_osteotomy_mm``) and near the mouth corners are halved. The boundary is
    tagged (:func:`~stages.physics.tetmesh.classify_boundary`) and the mesh cut along the fissure.

    Parameters
    ----------
    model : HeadModel
        The model.
    params : MeshParams
        The mesher's parameters.
    plan : SurgicalPlan, optional
        The resolved plan, for the refinement.

    Returns
    -------
    TetMesh
        Nodes LPS mm, tets, tags ``skin``, ``bone``, ``bone_part``, ``crop`` and ``mouth_cut``, and
        hanging nodes where refined.

    Raises
    ------
    StageError
        ``mesher: tetwild`` and fTetWild failed.
    TetMeshError
        No soft tissue inside the region of interest.
    """
    t0 = time.perf_counter()
    frame = frame_axes(model)
    bones = {k: m for k, m in model.skull.items() if m.n_vertices}
    lo, hi = _roi(model, params, pad_mm=params.voxel_mm)
    mesher = params.mesher
    notes = []
    tm: TetMesh | None = None
    if mesher in ("tetwild", "auto"):
        try:
            tm = tetwild_tet_mesh(
                model.skin, bones, frame, lo, hi, params.tetwild_edge_mm, skin_faces=params.tetwild_skin_faces,
                bone_faces=params.tetwild_bone_faces, timeout_s=params.tetwild_timeout_s,
            )  # fmt: skip
            mesher = "tetwild"
        except TetMeshError as e:
            if params.mesher == "tetwild":
                raise StageError("mesh_soft_tissue", "tetwild", str(e)) from e
            log.warning("tetwild failed (%s): using the voxel mesher", e)
            notes.append(f"tetwild failed: {e}; voxel mesh used")
    if tm is None:
        plane = _mouth_plane(model) if params.cut_mouth else None
        lo = np.array(lo, float)
        if plane is not None:
            # a node layer exactly at the fissure's height: the cut then runs between the lips, not up to
            # half a voxel above or below them (which tied a lip to the other jaw)
            lo[2] = plane[0] - np.ceil((plane[0] - lo[2]) / params.voxel_mm) * params.voxel_mm
        # the back's cut exactly on a node plane (the front is free space, the grid may start earlier)
        lo[1] = hi[1] - np.ceil((hi[1] - lo[1]) / params.voxel_mm - 1e-9) * params.voxel_mm
        shape = voxel_grid_shape(lo, hi, params.voxel_mm)
        centres_h = lo + (np.indices(shape).reshape(3, -1).T + 0.5) * params.voxel_mm
        near = np.zeros(len(centres_h), bool)
        if plan is not None and params.refine_osteotomy_mm > 0:
            near |= near_osteotomy(
                model, plan, segment_labels(model), frame[0] + centres_h @ frame[1], params.refine_osteotomy_mm
            )
        if plane is not None and params.refine_mouth_corners_mm > 0:
            # the cut ends at the corners' nodes: halved voxels place its end to half a voxel
            corners_h = plane[2][:2]
            d_mm = np.linalg.norm(centres_h[:, None, :] - corners_h[None], axis=2).min(axis=1)
            near |= d_mm < params.refine_mouth_corners_mm
        refine = near.reshape(shape) if near.any() else None
        tm = voxel_tet_mesh(model.skin, bones, frame, lo, hi, params.voxel_mm, refine)
        # the crop is where the grid ends, up to a voxel past the box asked for (not within half a voxel
        # of the box: the 2 mm grid ended 1.9 mm past the back's cut and left that cut face free)
        hi = lo + np.array(voxel_grid_shape(lo, hi, params.voxel_mm)) * params.voxel_mm
        mesher = "voxel"
    crop_tol = 0.5 * params.voxel_mm if mesher == "voxel" else 0.35 * params.tetwild_edge_mm
    tm = classify_boundary(tm, model.skin, bones, frame, lo, hi, crop_tol)
    n_split = 0
    if params.cut_mouth:
        mz = _mouth_zone(model, tm)
        if mz is not None:
            tm, _ = split_mouth(tm, *mz)
            n_split = len(tm.surface_tags.get("mouth_cut", ())) // 2
    q = mesh_quality(tm)
    log.info(
        "soft-tissue mesh (%s): %d nodes, %d tets, min quality %.3f, %d nodes split at the mouth, %.1f s",
        mesher, q["nodes"], q["tets"], q["min_quality"], n_split, time.perf_counter() - t0,
    )  # fmt: skip
    return tm


def locate(
    tm: TetMesh, points_mm: np.ndarray, frame: tuple[np.ndarray, np.ndarray] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Node indices and barycentric weights of each skin point in the tet mesh.

    A point outside the mesh (the voxel mesh's staircase lies up to half a
    voxel inside the skin) takes the closest point of the mesh's boundary faces
    whose three nodes are tagged skin or crop (weights on them, the fourth 0):
    not a face on bone nor an inner face of the mouth cut, which would tie it
    to tissue it is not part of.
    With the head ``frame`` (origin, rows = axes), a point beyond the mesh's
    head-frame box by more than one element (skin outside the region of
    interest) gets all weights 0: it stays, as the crop it lies beyond does.

    Parameters
    ----------
    tm : TetMesh
        The mesh (LPS mm).
    points_mm : (P, 3) float ndarray
        Points (LPS mm).
    frame : tuple of ((3,) ndarray, (3, 3) ndarray), optional
        The head frame.

    Returns
    -------
    nodes : (P, 4) int64 ndarray
        The nodes each point is interpolated from.
    weights : (P, 4) float64 ndarray
        Their weights (summing to 1, or all 0 beyond the box).
    """
    from vtkmodules.util import numpy_support as ns
    from vtkmodules.vtkCommonCore import mutable, vtkPoints
    from vtkmodules.vtkCommonDataModel import (
        VTK_TETRA,
        vtkCellArray,
        vtkGenericCell,
        vtkStaticCellLocator,
        vtkUnstructuredGrid,
    )

    ug = vtkUnstructuredGrid()
    pts = vtkPoints()
    pts.SetData(ns.numpy_to_vtk(np.ascontiguousarray(tm.nodes_mm), deep=True))
    ug.SetPoints(pts)
    ca = vtkCellArray()
    ca.SetData(4, ns.numpy_to_vtkIdTypeArray(np.ascontiguousarray(tm.tets.astype(np.int64).ravel()), deep=True))
    ug.SetCells(VTK_TETRA, ca)
    loc = vtkStaticCellLocator()
    loc.SetDataSet(ug)
    loc.BuildLocator()
    P = len(points_mm)
    idx = np.zeros((P, 4), np.int64)
    w = np.zeros((P, 4))
    outside = []
    cell = vtkGenericCell()
    pc = [0.0, 0.0, 0.0]
    wt = [0.0] * 4
    for i, p in enumerate(np.asarray(points_mm, float)):
        c = loc.FindCell(p, 1e-10, cell, pc, wt)
        if c < 0:
            outside.append(i)
            continue
        idx[i] = tm.tets[c]
        w[i] = wt
    if outside and frame is not None:
        beyond = _beyond_box_mm(tm, frame, np.asarray(points_mm, float)[outside]) > _element_size_mm(tm)
        outside = [i for i, b in zip(outside, beyond, strict=True) if not b]  # weights stay 0
    if outside:
        faces = boundary_faces(tm.tets, tm.hanging)
        free = np.zeros(len(tm.nodes_mm), bool)
        for k in ("skin", "crop"):
            free[tm.surface_tags.get(k, np.zeros(0, np.int64))] = True
        on_skin = free[faces].all(axis=1)
        if on_skin.any():  # an untagged mesh (tests' toy meshes) projects onto its whole boundary
            faces = faces[on_skin]
        surf = Mesh(tm.nodes_mm, faces)
        sl = vtkStaticCellLocator()
        pd = surf.to_vtk()
        sl.SetDataSet(pd)
        sl.BuildLocator()
        closest = [0.0, 0.0, 0.0]
        cid, sub, d2 = mutable(0), mutable(0), mutable(0.0)
        for i in outside:
            sl.FindClosestPoint(points_mm[i], closest, cid, sub, d2)
            f = faces[int(cid)]
            a, b, c3 = tm.nodes_mm[f]
            # barycentric weights of the closest point in the triangle
            v0, v1, v2 = b - a, c3 - a, np.asarray(closest) - a
            d00, d01, d11 = v0 @ v0, v0 @ v1, v1 @ v1
            d20, d21 = v2 @ v0, v2 @ v1
            den = d00 * d11 - d01 * d01 or 1.0
            wb = (d11 * d20 - d01 * d21) / den
            wc = (d00 * d21 - d01 * d20) / den
            ww = np.clip([1 - wb - wc, wb, wc], 0, 1)
            idx[i, :3] = f
            idx[i, 3] = f[0]
            w[i, :3] = ww / ww.sum()
            w[i, 3] = 0.0
    return idx, w


def _element_size_mm(tm: TetMesh) -> float:
    """The edge of the cube six tets of the median volume (by volume) would fill, mm: a voxel mesh's voxel
    size (a refined one's whole voxels', which fill most of it).

    (Not the median of the tets' first edges, which half a Kuhn cut's tets, reoriented, have on a
    face diagonal: 4.83 mm for 4 mm voxels.)
    """
    vol = np.abs(tet_volumes_mm3(tm.nodes_mm, tm.tets))
    order = np.argsort(vol)
    w = np.cumsum(vol[order])
    return float(np.cbrt(6.0 * vol[order][min(np.searchsorted(w, 0.5 * w[-1]), len(vol) - 1)]))


def _beyond_box_mm(tm: TetMesh, frame: tuple[np.ndarray, np.ndarray], points_mm: np.ndarray) -> np.ndarray:
    """How far (P,) mm each point lies beyond the mesh nodes' head-frame box, along the farthest axis; 0 in it."""
    o, R = frame
    h_nodes, h = (tm.nodes_mm - o) @ R.T, (points_mm - o) @ R.T
    return np.maximum(h_nodes.min(axis=0) - h, h - h_nodes.max(axis=0)).max(axis=1).clip(min=0.0)


def skin_weights(model: HeadModel, tm: TetMesh) -> tuple[np.ndarray, np.ndarray]:
    """:func:`locate` for the model's skin vertices, the lips' fissure on the upper lip's side.

    Skin vertices outside the mesh get the moving least-squares weights of :func:`_smooth_outside`.
    The skin's fissure vertices (Ch_R -> Sto -> Ch_L) lie on the mouth cut, where the mesh has two
    sides: which one a vertex falls on changed with the voxel size (a 2.7 mm difference between the
    2 and 4 mm meshes at a mouth corner). They follow the upper lip, as in the mass-spring model,
    whose opened fissure gives the lower lip the copies.

    Parameters
    ----------
    model : HeadModel
        The model (its skin, landmarks and frame).
    tm : TetMesh
        The tissue mesh.

    Returns
    -------
    nodes : (V, k) int64 ndarray
        Per skin vertex, the nodes it is interpolated from (k = 4, or :data:`SMOOTH_NEIGHBOURS`).
    weights : (V, k) float64 ndarray
        Their weights.
    """
    frame = frame_axes(model)
    skin = model.skin
    idx, w = _smooth_outside(tm, skin.vertices_mm, *locate(tm, skin.vertices_mm, frame), frame)
    plane = _mouth_plane(model)
    path = fissure_path(model, skin.vertices_mm, skin.faces)
    if plane is None or not len(path) or "mouth_cut" not in tm.surface_tags:
        return idx, w
    upper = head_coords(model, tm.nodes_mm)[tm.tets, 2].mean(axis=1) > plane[0]
    sub = TetMesh(tm.nodes_mm, tm.tets[upper], tm.region[upper], tm.surface_tags, tm.hanging)
    w[path] = 0.0
    idx[path, :4], w[path, :4] = locate(sub, skin.vertices_mm[path], frame)
    return idx, w


#: skin nodes whose displacements a skin point outside the mesh takes (a linear moving least-squares fit)
SMOOTH_NEIGHBOURS = 24
#: ...from this many element sizes away from the mouth's cut (nearer, the lips' two sides would mix)
SMOOTH_MOUTH_CLEARANCE = 2.0
#: ...and within this many element sizes of a skin node (farther lies skin over tissue left unmeshed)
SMOOTH_MAX_GAP = 2.0


def _smooth_outside(
    tm: TetMesh,
    points_mm: np.ndarray,
    idx: np.ndarray,
    w: np.ndarray,
    frame: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Weights (P, k) over nodes (P, k) for skin points: :func:`locate`'s, except for the points outside
    the mesh (closest-face weights), which take a linear moving least-squares fit of the displacements of
    their ``SMOOTH_NEIGHBOURS`` nearest skin nodes (Gaussian weights of width one element).

    A voxel mesh's skin is a staircase up to 0.87 of a voxel inside the skin, and the closest face of
    the staircase changed with the grid: under the chin the 4 mm mesh moved the skin 1.9-2.0 mm where
    the 3 and 2 mm meshes moved it 2.9 (its mirror side 3.7 against 3.1). The fit reproduces a linear
    field exactly and does not depend on which step is closest (6 mm setback, 4 vs 2 mm meshes: max
    difference 1.03 -> 0.66 mm). Points near the mouth's cut keep the closest face: a fit there would
    mix the lips' sides; so do points more than ``SMOOTH_MAX_GAP`` elements from every skin node, and
    points beyond the mesh's head-frame box (``frame``: origin, rows = axes), which lie past a crop: a
    fit would carry the tissue's motion past the held crop.
    """
    out = (w[:, 3] == 0) & (w.sum(axis=1) > 0)
    # the skin's nodes and the crop's (held), as for the closest face: a point by a crop leans on it
    none = np.zeros(0, np.int64)
    skin_nodes = np.unique(np.r_[tm.surface_tags.get("skin", none), tm.surface_tags.get("crop", none)])
    cut = tm.surface_tags.get("mouth_cut", none)
    skin_nodes = np.setdiff1d(skin_nodes, cut)
    k = SMOOTH_NEIGHBOURS
    if not out.any() or len(skin_nodes) < k:
        return idx, w
    edge_mm = _element_size_mm(tm)
    p = np.asarray(points_mm, float)
    if len(cut):
        d_cut, _ = cKDTree(tm.nodes_mm[cut]).query(p)
        out &= d_cut > SMOOTH_MOUTH_CLEARANCE * edge_mm
    if frame is not None:
        out &= _beyond_box_mm(tm, frame, p) == 0.0
    rows = np.flatnonzero(out)
    d, j = cKDTree(tm.nodes_mm[skin_nodes]).query(p[rows], k=k)
    # a point far from every skin node (skin over tissue the mesh left out) keeps the closest face
    near = d[:, 0] <= SMOOTH_MAX_GAP * edge_mm
    rows, d, j = rows[near], d[near], j[near]
    if not len(rows):
        return idx, w
    nodes = skin_nodes[j]  # (R, k)
    g = np.exp(-((d**2 - d[:, :1] ** 2) / edge_mm**2))  # (R, k), the nearest node's weight 1
    B = np.concatenate([np.ones((len(rows), k, 1)), (tm.nodes_mm[nodes] - p[rows, None]) / edge_mm], axis=2)
    # moment matrix, the linear terms regularised (a flat patch of nodes leaves its normal undetermined)
    A = np.einsum("rki,rk,rkj->rij", B, g, B) + 1e-3 * np.diag([0.0, 1.0, 1.0, 1.0])
    a = np.linalg.solve(A, np.broadcast_to(np.eye(4)[:, :1], (len(rows), 4, 1)))[..., 0]  # A^-1 e0, (R, 4)
    phi = np.einsum("ri,rki->rk", a, B) * g  # reproduces constants and linear fields
    nodes_out = np.zeros((len(p), k), np.int64)
    W = np.zeros((len(p), k))
    nodes_out[:, :4], W[:, :4] = idx, w
    nodes_out[rows], W[rows] = nodes, phi
    return nodes_out, W


def _motion_groups(
    model: HeadModel, plan: SurgicalPlan, labels: dict[str, np.ndarray]
) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Every bone vertex (V, 3) LPS with the group (V,) of the motion it gets (-1: still), and piece -> group.

    Pieces that move alike are one group (the distal segment, its chin and the lower teeth).
    """
    names = bone_part_names(model.skull)
    verts = np.vstack([model.skull[p].vertices_mm for p in names])
    vlab = np.concatenate([labels[p] for p in names])
    groups: list[np.ndarray] = []
    group_of: dict[str, int] = {}
    for name, T in plan.piece_motion.items():
        g = next((i for i, G in enumerate(groups) if np.allclose(G, T)), None)
        if g is None:
            groups.append(T)
            g = len(groups) - 1
        group_of[name] = g
    return verts, np.array([group_of.get(v, -1) for v in vlab]), group_of


def near_osteotomy(
    model: HeadModel, plan: SurgicalPlan, labels: dict[str, np.ndarray], points_mm: np.ndarray, radius_mm: float
) -> np.ndarray:
    """Points near the osteotomies' edges: where the release's edge lies.

    True for points within ``radius_mm`` of bone that lies within ``radius_mm`` of bone moving
    differently under the plan (the osteotomies' edges, the opposing teeth): the mesh resolves the
    release's edge only to its element size there.

    Parameters
    ----------
    model : HeadModel
        The model.
    plan : SurgicalPlan
        The resolved plan.
    labels : dict of str to ndarray
        Piece labels per part.
    points_mm : (P, 3) float ndarray
        Points (LPS mm).
    radius_mm : float
        The distance (mm); 0 or less: none.

    Returns
    -------
    (P,) bool ndarray
        True near an osteotomy.
    """
    if radius_mm <= 0 or not len(points_mm):
        return np.zeros(len(points_mm), bool)
    verts, vkey, _ = _motion_groups(model, plan, labels)
    near = np.zeros(len(verts), bool)
    for key in np.unique(vkey):
        mine, others = vkey == key, vkey != key
        if not others.any():
            continue
        d, _ = cKDTree(verts[others]).query(verts[mine], distance_upper_bound=radius_mm)
        near[np.flatnonzero(mine)] = np.isfinite(d)
    if not near.any():
        return np.zeros(len(points_mm), bool)
    d, _ = cKDTree(verts[near]).query(np.asarray(points_mm, float), distance_upper_bound=radius_mm)
    return np.isfinite(d)


def _node_motion(
    model: HeadModel, plan: SurgicalPlan, labels: dict[str, np.ndarray], points: np.ndarray, part_code: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Displacement (K, 3) of bone-contact points by the piece of their foot's nearest vertex, the piece
    names (K,), and the distance (K,) mm from the foot to the nearest bone that moves differently (any
    part; inf when none does): the tissue is released from the bone where it is within the release.

    A point's foot is its closest point on its own part's surface: a voxel mesh's bone nodes stand up
    to 0.87 of a voxel off the bone (its staircase), and measured from the nodes the release's edge
    moved with the grid (4 mm voxels, 6 mm setback: the cheek over the split moved 3.5 mm with a 5.8 mm
    release, 2.4 mm with 6.8, against 2.2 on the 3 and 2 mm meshes; from the feet the 4 and 2 mm
    meshes' skins differ by at most 1.03 mm instead of 1.61).
    """
    names = bone_part_names(model.skull)
    u = np.zeros((len(points), 3))
    piece = np.empty(len(points), dtype=object)
    d_other = np.full(len(points), np.inf)
    feet = np.asarray(points, float).copy()
    for i, part in enumerate(names):
        sel = np.flatnonzero(part_code == i)
        if not len(sel):
            continue
        feet[sel] = closest_points(points[sel], model.skull[part])[1]
        _, j = cKDTree(model.skull[part].vertices_mm).query(feet[sel])
        piece[sel] = labels[part][j]
        u[sel] = apply_rigid(plan.vertex_motion(piece[sel]), points[sel]) - points[sel]
    if len(points):
        # group every bone vertex by the motion it gets: the distance to a vertex of another group
        verts, vkey, group_of = _motion_groups(model, plan, labels)
        nkey = np.array([group_of.get(v, -1) for v in piece])
        for key in set(nkey):
            others = vkey != key
            if others.any():
                mine = np.flatnonzero(nkey == key)
                d_other[mine] = cKDTree(verts[others]).query(feet[mine])[0]
    return u, piece, d_other


@dataclasses.dataclass(frozen=True)
class FemBoundary:
    """The FEM's boundary conditions.

    Attributes
    ----------
    fixed : (K,) int ndarray
        Held nodes.
    u_fixed_mm : (K, 3) float ndarray
        Their displacements (mm).
    slide : dict of str to ndarray
        Sliding nodes (``slide_nodes`` (S,)), their surface normals (``slide_normals`` (S, 3)) and the
        surface's displacement (``slide_u_mm`` (S, 3)), as :func:`~stages.physics.fem.solve_linear`
        takes them; empty without sliding.
    counts : dict of str to float
        Node counts and the release distance (mm), for the report.
    """

    fixed: np.ndarray
    u_fixed_mm: np.ndarray
    slide: dict[str, np.ndarray]
    counts: dict[str, float]


def fem_boundary(
    model: HeadModel,
    tm: TetMesh,
    plan: SurgicalPlan,
    labels: dict[str, np.ndarray],
    params: FemParams,
    widen_mm: float = 0.0,
    motion: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> FemBoundary:
    """The FEM's boundary conditions for a plan.

    Nodes on moved bone follow their piece, on fixed bone and crop faces stay, near differently moving
    bone are released: within ``osteotomy_release_mm``, or ``osteotomy_release_per_mm`` times the largest
    move when that is more, plus ``widen_mm`` (when widened); with ``sliding='teeth'`` nodes on the teeth
    keep only the teeth's normal motion.

    Parameters
    ----------
    model : HeadModel
        The model.
    tm : TetMesh
        The tagged tissue mesh.
    plan : SurgicalPlan
        The resolved plan.
    labels : dict of str to ndarray
        Piece labels per part.
    params : FemParams
        Release distances (mm) and sliding.
    widen_mm : float, optional
        Extra release (mm).
    motion : tuple of 3 ndarray, optional
        The bone nodes' displacement, pieces and distance to differently moving bone, when known (the
        widenings reuse it).

    Returns
    -------
    FemBoundary
        Held and sliding nodes with their displacements, and counts.
    """
    bone = tm.surface_tags["bone"]
    part_code = tm.surface_tags["bone_part"]
    crop = np.setdiff1d(tm.surface_tags.get("crop", np.zeros(0, np.int64)), bone)
    if motion is None:
        motion = _node_motion(model, plan, labels, tm.nodes_mm[bone], part_code)
    u_bone, piece, d_other = motion
    release_mm = params.osteotomy_release_mm
    if len(bone):
        release_mm = max(release_mm, params.osteotomy_release_per_mm * float(np.linalg.norm(u_bone, axis=1).max()))
        release_mm += widen_mm
    release = d_other < release_mm
    bone, part_code, u_bone, piece = bone[~release], part_code[~release], u_bone[~release], piece[~release]
    held = np.ones(len(bone), bool)
    slide: dict[str, np.ndarray] = {}
    if params.sliding == "teeth":
        names = bone_part_names(model.skull)
        teeth_codes = [i for i, n in enumerate(names) if n.startswith("teeth")]
        on_teeth = np.isin(part_code, teeth_codes)
        if on_teeth.any():
            nrm = np.zeros((on_teeth.sum(), 3))
            pts = tm.nodes_mm[bone[on_teeth]]
            for i in teeth_codes:
                sel = part_code[on_teeth] == i
                m = model.skull[names[i]]
                _, j = cKDTree(m.vertices_mm).query(pts[sel])
                nrm[sel] = vertex_normals(m)[j]
            slide = {"slide_nodes": bone[on_teeth], "slide_normals": nrm, "slide_u_mm": u_bone[on_teeth]}
            held = ~on_teeth
    counts = {
        "bone_nodes": len(bone),
        "released_at_osteotomy": int(release.sum()),
        "release_mm": round(release_mm, 2),
        "moved_bone_nodes": int(np.isin(piece, plan.moving_pieces).sum()),
        "crop_nodes": len(crop),
        "sliding_nodes": int((~held).sum()),
    }
    fixed = np.r_[bone[held], crop]
    return FemBoundary(fixed, np.r_[u_bone[held], np.zeros((len(crop), 3))], slide, counts)


def solve_fem(
    model: HeadModel,
    tm: TetMesh,
    plan: SurgicalPlan,
    labels: dict[str, np.ndarray],
    params: FemParams,
    gravity_mm_s2: np.ndarray | None = None,
    density_g_cm3: float = 1.05,
) -> tuple[np.ndarray, dict[str, Any]]:
    """The post-operative skin of the model's skin vertices by FEM on ``tm``, and solver facts.

    Linear (or corotational) elasticity with the boundary of :func:`fem_boundary`; when tets invert or
    flatten, the osteotomy's release is widened (up to ``release_widenings`` times) and the problem
    solved again, screened first by a loose solve. The skin's displacement is interpolated from the
    tets (:func:`skin_weights`).

    Parameters
    ----------
    model : HeadModel
        The model.
    tm : TetMesh
        The tagged tissue mesh.
    plan : SurgicalPlan
        The resolved plan.
    labels : dict of str to ndarray
        Piece labels per part.
    params : FemParams
        Material (kPa, ν), model, release and sliding.
    gravity_mm_s2 : (3,) float ndarray, optional
        A gravity load (LPS mm/s²).
    density_g_cm3 : float, optional
        The tissue's density (g/cm³), for gravity.

    Returns
    -------
    skin : (V, 3) float64 ndarray
        The skin vertices after the surgery (LPS mm).
    info : dict
        Mesh quality before and after, inverted tets, release and its widening (mm), boundary counts,
        the solve's facts, wall times (s) and the material.

    Raises
    ------
    RuntimeError
        CG did not converge.
    """
    t0 = time.perf_counter()
    force = None
    if gravity_mm_s2 is not None and np.any(gravity_mm_s2):
        force = lumped_body_force(tm.nodes_mm, tm.tets, density_g_cm3 * 1e-9, gravity_mm_s2)
    E = params.youngs_kpa * 1e-3  # kPa -> N/mm²
    t_assemble = 0.0
    K = None
    widen_mm, u_prev = 0.0, None
    t1 = time.perf_counter()
    bone = tm.surface_tags["bone"]
    motion = _node_motion(model, plan, labels, tm.nodes_mm[bone], tm.surface_tags["bone_part"])
    t_setup = time.perf_counter() - t1
    for attempt in range(params.release_widenings + 1):
        last = attempt == params.release_widenings
        t1 = time.perf_counter()
        bc = fem_boundary(model, tm, plan, labels, params, widen_mm, motion)
        t_setup += time.perf_counter() - t1
        screened = False  # True: the loose screening solve found flat tets, and its quality q is kept
        if params.model == "corotational" and not bc.slide:
            res = solve_corotational(
                tm.nodes_mm, tm.tets, E, params.poisson, bc.fixed, bc.u_fixed_mm, force, u_start=u_prev,
                hanging=tm.hanging,
            )  # fmt: skip
        else:
            if K is None:
                t1 = time.perf_counter()
                K = stiffness_matrix(tm.nodes_mm, tm.tets, E, params.poisson)
                t_assemble = time.perf_counter() - t1
            args, kw = (K, bc.fixed, bc.u_fixed_mm, force), {**bc.slide, "hanging": tm.hanging}
            screen = not last and not bc.slide
            if screen:
                # a release that may be widened is screened by a loose solve first: whether a tet inverts
                # shows long before CG's 1e-8 (9 mm setback, six widenings: FEM 12.4 -> 9.5 s; 7.8 with the
                # bone motion computed once); only the answer kept is solved fully, from the screen's. (Not
                # with sliding: its stiff penalty leaves a loose solve's nodes off the teeth, and tets then
                # "invert" that the full solve does not: the release would be widened for nothing.)
                res = solve_linear(*args, **kw, x0=u_prev, rtol=SCREEN_RTOL)
                u_prev = res.u_mm
                q = tet_quality(tm.nodes_mm + res.u_mm, tm.tets)
                screened = bool((q < FLAT_TET_QUALITY).any())  # the release widens on the screen's answer
            if not screened:
                res = solve_linear(*args, **kw, x0=u_prev)
            if params.model == "corotational":
                res.notes.append("corotational with sliding is not implemented: solved linear")
        if not screened:
            q = tet_quality(tm.nodes_mm + res.u_mm, tm.tets)
        n_inverted, n_flat = int((q <= 0).sum()), int((q < FLAT_TET_QUALITY).sum())
        if n_flat == 0 or last:
            break
        # a finer mesh resolves the strain at the osteotomy's jump better, and a tet there can then invert
        # (2 mm voxels, 6 mm setback: 3 at 4.8 mm, none at 5.8 mm): free a wider band of tissue and solve again
        log.info(
            "FEM: %d tet(s) inverted, %d flatter than quality %g, with the tissue released %.1f mm around the "
            "osteotomy: widening it by %.1f mm",
            n_inverted, n_flat - n_inverted, FLAT_TET_QUALITY, bc.counts["release_mm"], RELEASE_WIDEN_STEP_MM,
        )  # fmt: skip
        widen_mm += RELEASE_WIDEN_STEP_MM
        u_prev = res.u_mm
    idx, w = skin_weights(model, tm)
    u_skin = np.einsum("pk,pkj->pj", w, res.u_mm[idx])
    info = {
        "mesh": mesh_quality(tm),
        "post_min_quality": round(float(q.min()), 4),
        "post_inverted_tets": n_inverted,
        "release_widened_mm": round(widen_mm, 2),
        **bc.counts,
        "linear_solve": res.to_dict(),
        "wall_s": {
            "setup": round(t_setup, 3),
            "assemble": round(t_assemble, 3),
            "total": round(time.perf_counter() - t0, 3),
        },
        "model": params.model,
        "poisson": params.poisson,
        "youngs_kpa": params.youngs_kpa,
    }
    return model.skin.vertices_mm + u_skin, info


def solve_mass_spring(
    model: HeadModel,
    plan: SurgicalPlan,
    labels: dict[str, np.ndarray],
    physics: PhysicsParams,
    gravity_mm_s2: np.ndarray | None = None,
    *,
    tol_mm: float = 0.01,
    load_steps: int = 3,
) -> tuple[np.ndarray, dict[str, Any]]:
    """The post-operative skin by the mass-spring model's static equilibrium, and solver facts.

    The model's network (mouth opened), its bone nodes re-assigned to the plan's pieces, each piece's
    nodes moved by its motion; the equilibrium is solved in ``load_steps`` increments.

    Parameters
    ----------
    model : HeadModel
        The model.
    plan : SurgicalPlan
        The resolved plan.
    labels : dict of str to ndarray
        Piece labels per part.
    physics : PhysicsParams
        The network's parameters.
    gravity_mm_s2 : (3,) float ndarray, optional
        A gravity load (LPS mm/s²).
    tol_mm : float, optional
        The static solve's tolerance (mm).
    load_steps : int, optional
        Load increments.

    Returns
    -------
    skin : (V, 3) float64 ndarray
        The skin vertices after the surgery (LPS mm).
    info : dict
        The network's report, the solver's counters and wall times (s).
    """
    t0 = time.perf_counter()
    sim = build_network(model, physics, jaw_moves=True)
    net = sim.network
    pieces = list(net.parts)
    node_part = net.node_part.copy()
    bone_nodes = np.flatnonzero(node_part >= 0)
    bone_nodes = bone_nodes[bone_nodes >= sim.n_skin]  # skin nodes held with the cranium stay so
    for pi, part in enumerate(net.parts):
        sel = bone_nodes[node_part[bone_nodes] == pi]
        if not len(sel) or part not in labels:
            continue
        _, j = cKDTree(model.skull[part].vertices_mm).query(net.x0_mm[sel])
        lab = labels[part][j]
        for piece in set(lab) & set(plan.piece_motion):
            if piece not in pieces:
                pieces.append(piece)
            node_part[sel[lab == piece]] = pieces.index(piece)
    net = dataclasses.replace(net, parts=tuple(pieces), node_part=node_part, _cache={})
    g = np.zeros(3) if gravity_mm_s2 is None else np.asarray(gravity_mm_s2, float)
    loads = Loads(np.zeros(len(net.muscles)), dict(plan.piece_motion), g)
    t_build = time.perf_counter() - t0
    x, stats = static_equilibrium(net, net.x0_mm, loads, tol_mm=tol_mm, load_steps=load_steps)
    n = model.skin.n_vertices
    info = {
        "network": sim.report,
        "solver": stats.to_dict(),
        "wall_s": {"build": round(t_build, 3), "total": round(time.perf_counter() - t0, 3)},
    }
    return x[:n].copy(), info


def landmark_table(
    model: HeadModel, plan: SurgicalPlan, labels: dict[str, np.ndarray], post_skin_mm: np.ndarray
) -> list[dict[str, Any]]:
    """Pre/post positions (LPS) and movements (head frame) of every landmark, with soft/hard ratios.

    The ratio of a soft landmark is its movement along its hard partner's
    movement over that movement's length (d_soft · d_hard / |d_hard|²): for a
    pure setback, the soft tissue's setback over the bone's. The partner is the first of
    :data:`SOFT_HARD_PAIRS` that moves at least :data:`RATIO_MIN_MOVE_MM`.

    Parameters
    ----------
    model : HeadModel
        The model.
    plan : SurgicalPlan
        The resolved plan.
    labels : dict of str to ndarray
        Piece labels per part.
    post_skin_mm : (V, 3) float ndarray
        The skin vertices after the surgery (LPS mm).

    Returns
    -------
    list of dict
        Per landmark: ``name``, ``kind`` (soft or hard), ``pre_mm`` and ``post_mm`` (3,) LPS,
        ``move_head_mm`` (3,) head frame, ``ratio_to`` and ``ratio`` (None without a moving partner).
    """
    _, R = frame_axes(model)
    rows: dict[str, dict[str, Any]] = {}
    for name, lm in model.landmarks.items():
        pre = np.asarray(lm.position_mm, float)
        if lm.mesh == "skin":
            # the skin's movement at the landmark's vertex (the landmark need not sit on the vertex:
            # snapping is skipped where it would fold the mesh)
            post = pre + post_skin_mm[lm.vertex] - model.skin.vertices_mm[lm.vertex]
            kind = "soft"
        elif lm.mesh in labels:
            post = apply_rigid(plan.vertex_motion(labels[lm.mesh][[lm.vertex]])[0], pre)
            kind = "hard"
        else:
            continue
        d_h = R @ (post - pre)
        rows[name] = {"name": name, "kind": kind, "pre_mm": pre, "post_mm": post, "move_head_mm": d_h}
    for name, r in rows.items():
        r["ratio_to"], r["ratio"] = "", None
        if r["kind"] != "soft":
            continue
        for hard in SOFT_HARD_PAIRS.get(name, ()):
            if hard in rows and np.linalg.norm(rows[hard]["move_head_mm"]) >= RATIO_MIN_MOVE_MM:
                dh = rows[hard]["move_head_mm"]
                r["ratio_to"], r["ratio"] = hard, float(r["move_head_mm"] @ dh / (dh @ dh))
                break
    return list(rows.values())


def _skin_in_bone(
    skin_mm: np.ndarray,
    bones: dict[str, Mesh],
    tol_mm: float,
    moved: tuple[HeadModel, SurgicalPlan, dict[str, np.ndarray]] | None = None,
) -> dict[str, int]:
    """Skin vertices more than ``tol_mm`` inside each bone: the model's ``bones``, or with ``moved``
    (model, plan, labels) each part after the move (:func:`depth_inside_moved_mm`, piece by piece)."""
    out = {}
    for part, mesh in bones.items():
        lo, hi = mesh.vertices_mm.min(0), mesh.vertices_mm.max(0)
        near = np.all((skin_mm >= lo) & (skin_mm <= hi), axis=1)
        if not near.any():
            out[part] = 0
            continue
        p = skin_mm[near]
        depth = depth_inside_mm(p, mesh) if moved is None else depth_inside_moved_mm(p, *moved, part)
        out[part] = int((depth > tol_mm).sum())
    return out


#: a plan whose motions move a bone by at least this (mm) must move some bone vertex by this much too
MOVES_NOTHING_MM = 0.05


def _check_something_moves(model: HeadModel, plan: Any, done_mm: float) -> None:
    """A plan that asks for a move but moves no bone of the model (``done_mm``: the most any bone vertex
    moves) is an error, not a result of zeros.

    It happens when the model's parts are wrong (a mandible not separated from the cranium, or a slab cut
    at the bite above the osteotomy): the moving pieces hold no vertex.
    """
    probe = np.vstack([m.vertices_mm for m in model.skull.values()])
    asked = 0.0
    for T in plan.piece_motion.values():
        moved = probe @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3]
        asked = max(asked, float(np.linalg.norm(moved - probe, axis=1).max()))
    if asked < MOVES_NOTHING_MM:
        return  # a zero move: zeros are its answer
    if done_mm < MOVES_NOTHING_MM:
        raise StageError(
            "simulate_surgery",
            None,
            f"the plan moves up to {asked:.1f} mm but no bone of the model moves: its moving pieces "
            f"({', '.join(plan.moving_pieces)}) hold no vertex of the model's parts ({', '.join(model.skull)}). "
            "The model's parts are likely wrong (a mandible not separated from the cranium, or cut at the "
            "bite): check model.json's qc and the renders before planning on this model",
        )


@stage(
    name="simulate_surgery",
    version="17",
    params=SurgeryParams,
    consumes={"model": "head_model", "surgery": "plan.surgery", "tets": "tet_mesh"},
    produces=("surgery_meshes", "surgery_report"),
)
def simulate_surgery(
    model: HeadModel, surgery: dict[str, Any], tets: TetMesh | None, params: SurgeryParams
) -> tuple[dict[str, Mesh], dict[str, Any]]:
    """Plan, collision check, soft-tissue solve: the post-operative skin and bones.

    The plan is resolved and checked for collisions (an error or a warning, ``on_collision``); moves
    beyond ``large_move_mm`` are a warning; the soft tissue is solved by FEM on the tet mesh, by the
    mass-spring model, or both (FEM's answer kept, their agreement reported).

    Parameters
    ----------
    model : HeadModel
        The model (``head_model``).
    surgery : dict
        The run file's ``simulate.surgery`` (``plan.surgery``): ``name``, ``procedure``,
        ``setback_mm``, ``moves``, ``solver``.
    tets : TetMesh or None
        The tissue mesh (``tet_mesh``); needed by the FEM.
    params : SurgeryParams
        Collision limits (mm), posture, FEM and network parameters, static tolerance.

    Returns
    -------
    meshes : dict of str to Mesh
        ``postop_skin`` (point arrays ``displacement_mm`` (V, 3), ``displacement_magnitude_mm``),
        ``postop_skin_mass_spring`` with ``both``, and ``bone:<piece>`` for the bone pieces (LPS mm).
    report : dict
        Plan, collisions, warnings, skin vertices inside bone before and after, maximal displacement
        (mm), the landmark table, each solver's facts, wall times (s) and, with ``both``, the solvers'
        agreement (mm).

    Raises
    ------
    ConfigError
        The plan does not fit the model, or a moved piece collides with ``on_collision: error``.
    StageError
        The FEM solver without a tissue mesh.

    Examples
    --------
    >>> from stages.simulate.surgery import mesh_soft_tissue, simulate_surgery
    >>> plan = {"name": "setback", "procedure": "mandibular_setback", "setback_mm": 6.0, "solver": "fem"}
    >>> meshes, report = simulate_surgery(model, plan, mesh_soft_tissue(model, "fem", plan))  # doctest: +SKIP
    >>> report["max_displacement_mm"]  # doctest: +SKIP
    5.71
    """
    t0 = time.perf_counter()
    plan = resolve_plan(model, surgery)
    labels = segment_labels(model)
    collisions = check_collisions(
        model, plan, labels, teeth_contact_mm=params.teeth_contact_mm, bone_contact_mm=params.bone_contact_mm
    )
    hits = [c for c in collisions if c["collision"]]
    for c in hits:
        msg = (
            f"after the move, {c['part']} enters {c['into']} by {c['depth_after_mm']} mm "
            f"(before: {c['depth_before_mm']} mm; allowed {c['allowed_mm']} mm)"
        )
        if params.on_collision == "error":
            raise ConfigError(
                [ConfigProblem("simulate.surgery.moves", msg + "; change the move, or set stages.simulate_surgery."
                               "on_collision: warn to simulate it anyway")]
            )  # fmt: skip
        log.warning("collision: %s", msg)
    bones_post = moved_parts(model, plan, labels)
    moved = {
        k: float(np.linalg.norm(m.vertices_mm - model.skull[k].vertices_mm, axis=1).max())
        for k, m in bones_post.items()
    }
    _check_something_moves(model, plan, max(moved.values(), default=0.0))
    warnings = []
    for part, moved_mm in moved.items():
        if moved_mm > params.large_move_mm:
            warnings.append(
                f"{part} moves up to {moved_mm:.1f} mm, beyond large_move_mm ({params.large_move_mm:g} mm): past "
                "orthognathic moves and the small-strain range of the models; for a planned large move use "
                "stages.simulate_surgery.fem.model: corotational and check the result"
            )
            log.warning("%s", warnings[-1])
    solver = str(surgery.get("solver", "fem"))
    g = None if params.posture == "capture" else gravity_lps(model, params.posture)
    t_check = time.perf_counter() - t0
    results: dict[str, tuple[np.ndarray, dict[str, Any]]] = {}
    if solver in ("fem", "both"):
        if tets is None:
            raise StageError("simulate_surgery", None, "the FEM solver needs the tissue mesh (tet_mesh is missing)")
        results["fem"] = solve_fem(model, tets, plan, labels, params.fem, g, params.physics.tissue_density_g_cm3)
    if solver in ("mass-spring", "both"):
        results["mass-spring"] = solve_mass_spring(
            model, plan, labels, params.physics, g, tol_mm=params.static_tol_mm, load_steps=params.load_steps
        )
    if "fem" in results:
        fem_info = results["fem"][1]
        if fem_info["post_inverted_tets"]:
            warnings.append(
                f"{fem_info['post_inverted_tets']} tet(s) of the FEM mesh inverted after the move, with the tissue "
                f"released {fem_info['release_mm']:.1f} mm around the osteotomy (widened "
                f"{fem_info['release_widened_mm']:g} mm): the skin near them is not reliable; raise "
                "stages.simulate_surgery.fem.osteotomy_release_per_mm or release_widenings, or use a coarser "
                "stages.mesh_soft_tissue.voxel_mm"
            )
            log.warning("%s", warnings[-1])
    main = "fem" if "fem" in results else "mass-spring"
    post_skin = results[main][0]
    d = post_skin - model.skin.vertices_mm
    meshes: dict[str, Mesh] = {
        "postop_skin": Mesh(
            post_skin, model.skin.faces,
            {"displacement_mm": d, "displacement_magnitude_mm": np.linalg.norm(d, axis=1)}, {}, "skin",
        ),
    }  # fmt: skip
    if "mass-spring" in results and main != "mass-spring":
        ms = results["mass-spring"][0]
        meshes["postop_skin_mass_spring"] = Mesh(
            ms, model.skin.faces, {"displacement_mm": ms - model.skin.vertices_mm}, {}, "skin"
        )
    pieces = piece_meshes(model, plan, labels)
    for k, m in pieces.items():
        meshes[f"bone:{k}"] = m
    table = landmark_table(model, plan, labels, post_skin)
    mag = np.linalg.norm(d, axis=1)
    report: dict[str, Any] = {
        "name": plan.name,
        "procedure": plan.procedure,
        "solver": solver,
        "moves": plan.moves,
        "moving_pieces": list(plan.moving_pieces),
        "collisions": collisions,
        "warnings": warnings,
        # skin vertices > 0.5 mm inside a bone, after the move and in the model itself (its thin chin tissue)
        "skin_vertices_inside_bone": _skin_in_bone(post_skin, bones_post, 0.5, (model, plan, labels)),
        "skin_vertices_inside_bone_before": _skin_in_bone(model.skin.vertices_mm, dict(model.skull), 0.5),
        "max_displacement_mm": round(float(mag.max()), 3),
        "landmarks": [
            {
                **r,
                "pre_mm": [round(float(v), 4) for v in r["pre_mm"]],
                "post_mm": [round(float(v), 4) for v in r["post_mm"]],
                "move_head_mm": [round(float(v), 4) for v in r["move_head_mm"]],
                "ratio": None if r["ratio"] is None else round(r["ratio"], 4),
            }
            for r in table
        ],
        "solvers": {k: v[1] for k, v in results.items()},
        "wall_s": {"plan_and_collision_check": round(t_check, 3), "total": round(time.perf_counter() - t0, 3)},
    }
    if len(results) == 2:
        diff = np.linalg.norm(results["fem"][0] - results["mass-spring"][0], axis=1)
        report["solver_agreement_mm"] = {
            "max": round(float(diff.max()), 3),
            "p95": round(float(np.percentile(diff, 95)), 3),
            "mean": round(float(diff.mean()), 3),
        }
    log.info(
        "surgery %s (%s, %s): max skin displacement %.2f mm, %.1f s",
        plan.name, plan.procedure, solver, mag.max(), time.perf_counter() - t0,
    )  # fmt: skip
    return meshes, report
