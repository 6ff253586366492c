"""Tetrahedral meshes of the soft tissue between skin and bone, for the FEM surgery solver.

Two meshers, same output (a :class:`pipeline.data.TetMesh` in LPS mm with
node tags ``skin``, ``bone``, ``crop``):

* :func:`voxel_tet_mesh`: the tissue (inside the skin, outside every bone)
  voxelised on a grid aligned with the head frame, each voxel cut into six
  tetrahedra around its diagonal (Freudenthal/Kuhn: neighbouring voxels
  share faces, so the mesh is conforming; every tet has the same shape,
  mean-ratio quality 0.76). Fast (~1 s for 130 k tets) and never fails; the boundary is a
  staircase within half a voxel of the surfaces.
* :func:`tetwild_tet_mesh`: fTetWild (pytetwild) on the skin and the
  reversed bone surfaces (reversed so that the bones are cavities; measured
  in ``../shared/MEASURED.md``), with its optimisation on (unoptimised
  meshes are full of slivers that make the stiffness singular). It runs in a
  child process, in a temporary directory (fTetWild writes
  ``__tracked_surface.stl`` into the working directory), with a time limit;
  the surfaces are coarsened first (its time grows with the input size).

Both are cropped to a region of interest in the head frame (the lower face
by default, where jaw surgery moves tissue); nodes on the crop's cut faces
are tagged ``crop`` and held still (tissue that far from the moved bone does
not move: the mass-spring model gives < 0.1 mm there).

:func:`split_mouth` cuts the tissue along the oral fissure (from the skin
between the mouth corners back to the front of the teeth), so that the
upper and lower lips can slide on each other, as the mass-spring model's
opened fissure lets them.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from vtkmodules.util import numpy_support as ns
from vtkmodules.vtkCommonDataModel import vtkImageData
from vtkmodules.vtkImagingStencil import vtkImageStencilToImage, vtkPolyDataToImageStencil

from pipeline.data import Mesh, TetMesh
from stages.concurrency import simplify  # fast-simplification has global state: under its lock
from stages.mesh.distance import point_to_surface_mm
from stages.physics.fem import tet_quality, tet_volumes_mm3

__all__ = [
    "TetMeshError",
    "bone_part_names",
    "boundary_faces",
    "classify_boundary",
    "inside_mask",
    "split_mouth",
    "tetwild_tet_mesh",
    "voxel_tet_mesh",
]

log = logging.getLogger("headmodel.stages.physics")


class TetMeshError(RuntimeError):
    """A mesher failed or ran out of time (the caller may fall back to the voxel mesher)."""


# the six tets of a unit cube around its diagonal 0 -> 7; corner c = dx + 2 dy + 4 dz
_KUHN = np.array([[0, 1, 3, 7], [0, 1, 5, 7], [0, 2, 3, 7], [0, 2, 6, 7], [0, 4, 5, 7], [0, 4, 6, 7]])
_CORNER = np.array([[c & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)])


def inside_mask(surface_h: Mesh, origin: np.ndarray, spacing_mm: float, shape_xyz: tuple[int, int, int]) -> np.ndarray:
    """Boolean (nx, ny, nz) — indexed (x, y, z) — of voxel centres inside a closed surface (VTK scan conversion).

    ``surface_h`` is in the grid's frame (here: the head frame); ``origin`` is the first voxel centre.
    """
    img = vtkImageData()
    img.SetOrigin(*map(float, origin))
    img.SetSpacing(spacing_mm, spacing_mm, spacing_mm)
    img.SetExtent(0, shape_xyz[0] - 1, 0, shape_xyz[1] - 1, 0, shape_xyz[2] - 1)
    st = vtkPolyDataToImageStencil()
    st.SetInputData(surface_h.to_vtk())
    st.SetOutputOrigin(img.GetOrigin())
    st.SetOutputSpacing(img.GetSpacing())
    st.SetOutputWholeExtent(img.GetExtent())
    conv = vtkImageStencilToImage()
    conv.SetInputConnection(st.GetOutputPort())
    conv.SetInsideValue(1)
    conv.SetOutsideValue(0)
    conv.SetOutputScalarTypeToUnsignedChar()
    conv.Update()
    a = ns.vtk_to_numpy(conv.GetOutput().GetPointData().GetScalars())
    return a.reshape(shape_xyz[::-1]).transpose(2, 1, 0).astype(bool)  # VTK is x-fastest


def _to_head(mesh: Mesh, origin: np.ndarray, R: np.ndarray) -> Mesh:
    return Mesh((mesh.vertices_mm - origin) @ R.T, mesh.faces, name=mesh.name)


def voxel_tet_mesh(
    skin: Mesh,
    bones: dict[str, Mesh],
    frame: tuple[np.ndarray, np.ndarray],
    roi_lo_h: np.ndarray,
    roi_hi_h: np.ndarray,
    spacing_mm: float,
) -> TetMesh:
    """Six tets per tissue voxel inside the head-frame box [roi_lo_h, roi_hi_h] (mm).

    ``frame`` is (origin (3,), R (3, 3) rows = head axes in LPS). The largest
    connected piece of tissue is kept. Nodes come back in LPS.
    """
    o, R = frame
    lo = np.asarray(roi_lo_h, float)
    shape = tuple(int(v) for v in np.maximum(np.ceil((np.asarray(roi_hi_h) - lo) / spacing_mm), 1))
    c0 = lo + 0.5 * spacing_mm
    tissue = inside_mask(_to_head(skin, o, R), c0, spacing_mm, shape)
    for m in bones.values():
        if m.n_vertices:
            tissue &= ~inside_mask(_to_head(m, o, R), c0, spacing_mm, shape)
    from scipy import ndimage

    lab, n = ndimage.label(tissue)
    if n == 0:
        raise TetMeshError("no soft tissue inside the region of interest: is the skin closed and around the bones?")
    if n > 1:
        sizes = np.bincount(lab.ravel())
        sizes[0] = 0
        tissue = lab == int(sizes.argmax())
    vox = np.argwhere(tissue)  # (V, 3) voxel (i, j, k) = (x, y, z) indices
    corner_ijk = (vox[:, None, :] + _CORNER[None]).reshape(-1, 3)
    dims = np.array(shape) + 1
    flat = np.ravel_multi_index(corner_ijk.T, dims)
    uniq, inv = np.unique(flat, return_inverse=True)
    corners = inv.reshape(-1, 8)
    tets = corners[:, _KUHN].reshape(-1, 4)
    nodes_h = lo + np.array(np.unravel_index(uniq, dims)).T * spacing_mm
    nodes = o + nodes_h @ R
    vol = tet_volumes_mm3(nodes, tets)
    tets[vol < 0] = tets[vol < 0][:, [0, 2, 1, 3]]
    return TetMesh(nodes, tets, np.zeros(len(tets), np.int32), {})


def _coarsen(mesh: Mesh, faces: int) -> tuple[np.ndarray, np.ndarray]:
    if len(mesh.faces) <= faces:
        return mesh.vertices_mm, mesh.faces
    v, f = simplify(
        mesh.vertices_mm.astype(np.float32), mesh.faces.astype(np.int32), target_reduction=1.0 - faces / len(mesh.faces)
    )
    return v.astype(np.float64), f.astype(np.int64)


_WORKER = """
import sys, numpy as np
import pytetwild
z = np.load(sys.argv[1])
nodes, tets = pytetwild.tetrahedralize(
    z["v"], z["f"].astype(np.int32), edge_length_abs=float(z["edge"]), optimize=True,
    num_threads=int(z["threads"]), stop_energy=float(z["stop_energy"]), num_opt_iter=int(z["iters"]),
)
np.savez(sys.argv[2], nodes=nodes, tets=tets)
"""


def tetwild_tet_mesh(
    skin: Mesh,
    bones: dict[str, Mesh],
    frame: tuple[np.ndarray, np.ndarray],
    roi_lo_h: np.ndarray,
    roi_hi_h: np.ndarray,
    edge_mm: float,
    *,
    skin_faces: int = 6000,
    bone_faces: int = 8000,
    timeout_s: float = 240.0,
    stop_energy: float = 10.0,
    iterations: int = 80,
    threads: int = 0,
) -> TetMesh:
    """fTetWild's mesh of the tissue (see module docstring), cropped to the region of interest.

    Raises
    ------
    TetMeshError : pytetwild is missing, crashed, produced no tets, or took longer than ``timeout_s``.
    """
    o, R = frame
    parts = [_coarsen(skin, skin_faces)]
    total = sum(len(m.faces) for m in bones.values()) or 1
    for m in bones.values():
        if m.n_vertices:
            v, f = _coarsen(m, max(200, int(bone_faces * len(m.faces) / total)))
            parts.append((v, f[:, ::-1]))  # reversed: the bones are holes in the tissue
    offs = np.cumsum([0] + [len(v) for v, _ in parts])
    V = np.vstack([v for v, _ in parts])
    F = np.vstack([f + offs[i] for i, (_, f) in enumerate(parts)])
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="headmodel-tetwild-") as tmp:
        src, dst = Path(tmp) / "in.npz", Path(tmp) / "out.npz"
        np.savez(src, v=V, f=F, edge=edge_mm, threads=threads, stop_energy=stop_energy, iters=iterations)
        env = {**os.environ, "PYTHONWARNINGS": "ignore"}
        try:
            proc = subprocess.run(
                [sys.executable, "-c", _WORKER, str(src), str(dst)], cwd=tmp, env=env, capture_output=True,
                text=True, timeout=timeout_s,
            )  # fmt: skip
        except subprocess.TimeoutExpired as e:
            raise TetMeshError(f"pytetwild took longer than {timeout_s:.0f} s") from e
        if proc.returncode != 0 or not dst.exists():
            tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
            raise TetMeshError(f"pytetwild failed (exit {proc.returncode}): {' | '.join(tail)}")
        with np.load(dst) as z:
            nodes, tets = z["nodes"].astype(np.float64), z["tets"].astype(np.int64)
    log.info("pytetwild: %d nodes, %d tets in %.1f s", len(nodes), len(tets), time.perf_counter() - t0)
    if len(tets) == 0:
        raise TetMeshError("pytetwild produced no tetrahedra")
    vol = tet_volumes_mm3(nodes, tets)
    tets[vol < 0] = tets[vol < 0][:, [0, 2, 1, 3]]
    # crop to the region of interest by centroid, keep the nodes used
    c = (nodes[tets].mean(axis=1) - o) @ R.T
    keep = np.all((c >= roi_lo_h) & (c <= roi_hi_h), axis=1)
    tets = tets[keep]
    used, inv = np.unique(tets.ravel(), return_inverse=True)
    return TetMesh(nodes[used], inv.reshape(-1, 4), np.zeros(len(tets), np.int32), {})


def bone_part_names(bones: dict[str, Mesh]) -> list[str]:
    """The non-empty bone parts in the order the ``bone_part`` tag's codes index."""
    return sorted(k for k, m in bones.items() if m.n_vertices)


def boundary_faces(tets: np.ndarray) -> np.ndarray:
    """(B, 3) faces that belong to one tet only, oriented outward."""
    f = np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 3, 2]], tets[:, [0, 1, 3]], tets[:, [0, 2, 1]]])
    key = np.sort(f, axis=1)
    _, idx, cnt = np.unique(key, axis=0, return_index=True, return_counts=True)
    return f[idx[cnt == 1]]


def classify_boundary(
    tm: TetMesh,
    skin: Mesh,
    bones: dict[str, Mesh],
    frame: tuple[np.ndarray, np.ndarray],
    roi_lo_h: np.ndarray,
    roi_hi_h: np.ndarray,
    crop_tol_mm: float,
) -> TetMesh:
    """Tag the boundary nodes: ``crop`` (on a cut face of the region box), ``bone`` (nearer a bone than
    the skin) or ``skin``; ``surface_tags['bone_part']`` gives each ``bone`` node's part as an index into
    :func:`bone_part_names`."""
    o, R = frame
    faces = boundary_faces(tm.tets)
    bnd = np.unique(faces)
    p = tm.nodes_mm[bnd]
    h = (p - o) @ R.T
    on_box = np.any((np.abs(h - roi_lo_h) < crop_tol_mm) | (np.abs(h - roi_hi_h) < crop_tol_mm), axis=1)
    d_skin = point_to_surface_mm(p, skin)
    names = bone_part_names(bones)
    d_bone = np.full(len(p), np.inf)
    part = np.full(len(p), -1)
    for i, name in enumerate(names):
        d, _ = cKDTree(bones[name].vertices_mm).query(p)
        better = d < d_bone
        d_bone[better], part[better] = d[better], i
    is_bone = (d_bone < d_skin) & ~on_box
    is_crop = on_box & (d_skin > crop_tol_mm)  # the box face inside the head, not the skin it cuts
    is_skin = ~is_bone & ~is_crop
    tags = {
        "skin": bnd[is_skin],
        "bone": bnd[is_bone],
        "bone_part": part[is_bone],
        "crop": bnd[is_crop],
    }
    return TetMesh(tm.nodes_mm, tm.tets, tm.region, tags)


def split_mouth(tm: TetMesh, zone: np.ndarray, upper_tet: np.ndarray) -> tuple[TetMesh, np.ndarray]:
    """Cut the mesh between upper and lower tets at the nodes of ``zone`` (N,) bool.

    Nodes in the zone used by both upper and lower tets (``upper_tet`` (T,)
    bool) get a copy for the lower tets, so the faces between them open.
    Returns the new mesh and, for each new node, the node it was copied from
    (N', ) (identity for the old ones). Tags are carried to the copies.
    """
    n = len(tm.nodes_mm)
    used_up = np.zeros(n, bool)
    used_lo = np.zeros(n, bool)
    used_up[tm.tets[upper_tet].ravel()] = True
    used_lo[tm.tets[~upper_tet].ravel()] = True
    split = np.flatnonzero(zone & used_up & used_lo)
    new_id = np.arange(n)
    new_id[split] = n + np.arange(len(split))
    tets = tm.tets.copy()
    lo = ~upper_tet
    tets[lo] = new_id[tets[lo]]
    origin = np.r_[np.arange(n), split]
    nodes = tm.nodes_mm[origin]
    # every node tag gains the copies of its split nodes; bone_part stays parallel to bone
    tags = dict(tm.surface_tags)
    for k in ("skin", "bone", "crop"):
        if k in tags:
            v = tags[k]
            m = np.isin(v, split)
            tags[k] = np.r_[v, new_id[v[m]]]
            if k == "bone" and "bone_part" in tags:
                tags["bone_part"] = np.r_[tags["bone_part"], tags["bone_part"][m]]
    tags["mouth_cut"] = np.r_[split, new_id[split]]
    return TetMesh(nodes, tets, tm.region, tags), origin


def mesh_quality(tm: TetMesh) -> dict[str, float]:
    """Minimum, 1st percentile and median mean-ratio quality, and counts."""
    q = tet_quality(tm.nodes_mm, tm.tets)
    return {
        "nodes": len(tm.nodes_mm),
        "tets": len(tm.tets),
        "min_quality": round(float(q.min()), 4),
        "p01_quality": round(float(np.percentile(q, 1)), 4),
        "median_quality": round(float(np.median(q)), 4),
        "inverted": int((q <= 0).sum()),
    }
