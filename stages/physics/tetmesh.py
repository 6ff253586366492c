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
  reversed bone surfaces (reversed so that the bones are cavities: as given,
  fTetWild fills them), with its optimisation on (unoptimised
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
    "voxel_grid_shape",
    "voxel_tet_mesh",
]

log = logging.getLogger("headmodel.stages.physics")


class TetMeshError(RuntimeError):
    """A mesher failed or ran out of time (the caller may fall back to the voxel mesher)."""


# the six tets of a unit cube around its diagonal 0 -> 7; corner c = dx + 2 dy + 4 dz
_KUHN = np.array([[0, 1, 3, 7], [0, 1, 5, 7], [0, 2, 3, 7], [0, 2, 6, 7], [0, 4, 5, 7], [0, 4, 6, 7]])
_CORNER = np.array([[c & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)])


def inside_mask(surface_h: Mesh, origin: np.ndarray, spacing_mm: float, shape_xyz: tuple[int, int, int]) -> np.ndarray:
    """Voxel centres inside a closed surface (VTK scan conversion), indexed (x, y, z).

    Parameters
    ----------
    surface_h : Mesh
        A closed surface in the grid's frame (here: the head frame), mm.
    origin : (3,) float ndarray
        The first voxel centre (mm).
    spacing_mm : float
        The voxel size (mm), the same on every axis.
    shape_xyz : tuple of 3 int
        Voxels per axis (x, y, z).

    Returns
    -------
    (nx, ny, nz) bool ndarray
        True inside.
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


def voxel_grid_shape(roi_lo_h: np.ndarray, roi_hi_h: np.ndarray, spacing_mm: float) -> tuple[int, int, int]:
    """Voxels per axis (x, y, z) of :func:`voxel_tet_mesh`'s grid: the box [lo, hi] rounded up to whole voxels.

    The grid ends at ``lo + shape * spacing_mm``, at ``hi`` when the box is a whole number of voxels.

    Parameters
    ----------
    roi_lo_h, roi_hi_h : (3,) float ndarray
        The box's corners in the head frame (mm).
    spacing_mm : float
        The voxel size (mm).

    Returns
    -------
    tuple of 3 int
        At least 1 per axis.

    Examples
    --------
    >>> voxel_grid_shape(np.array([-50.0, -120.0, -110.0]), np.array([50.0, -20.0, -30.0]), 3.0)
    (34, 34, 27)
    """
    n = np.ceil((np.asarray(roi_hi_h, float) - np.asarray(roi_lo_h, float)) / spacing_mm - 1e-9)
    return tuple(int(v) for v in np.maximum(n, 1))


def _tissue_mask(
    skin: Mesh, bones: dict[str, Mesh], frame: tuple[np.ndarray, np.ndarray], c0: np.ndarray, s: float, shape: tuple
) -> np.ndarray:
    """(nx, ny, nz) voxels, first centre ``c0`` (head frame), inside the skin and outside every bone."""
    o, R = frame
    tissue = inside_mask(_to_head(skin, o, R), c0, s, shape)
    for m in bones.values():
        if m.n_vertices:
            tissue &= ~inside_mask(_to_head(m, o, R), c0, s, shape)
    return tissue


def _up2(a: np.ndarray) -> np.ndarray:
    """Each voxel of a (nx, ny, nz) array as its 2 x 2 x 2 halves."""
    return a.repeat(2, 0).repeat(2, 1).repeat(2, 2)


def _shift(a: np.ndarray, axis: int, step: int) -> np.ndarray:
    """``a`` moved by ``step`` (+-1) voxels along ``axis``, the vacated layer False."""
    out = np.zeros_like(a)
    src = [slice(None)] * 3
    dst = [slice(None)] * 3
    src[axis], dst[axis] = (slice(None, -1), slice(1, None)) if step > 0 else (slice(1, None), slice(None, -1))
    out[tuple(dst)] = a[tuple(src)]
    return out


def voxel_tet_mesh(
    skin: Mesh,
    bones: dict[str, Mesh],
    frame: tuple[np.ndarray, np.ndarray],
    roi_lo_h: np.ndarray,
    roi_hi_h: np.ndarray,
    spacing_mm: float,
    refine: np.ndarray | None = None,
) -> TetMesh:
    """Six tets per tissue voxel inside the head-frame box [roi_lo_h, roi_hi_h] (mm).

    The largest connected piece of tissue (inside the skin, outside every bone) is kept. Nodes come
    back in LPS.

    ``refine`` (nx, ny, nz) bool over the grid (:func:`voxel_grid_shape`) marks voxels cut into eight
    halves, each kept where its own centre is tissue (the staircase follows the surfaces twice as
    closely there). The halves' Kuhn cuts nest in the whole voxels' (every cube is cut along the same
    diagonal direction), so a half-size node on a whole voxel's face or edge lies in the middle of one
    of its tets' edges: it is returned in ``hanging`` with that edge's ends, and the solver ties its
    displacement to their mean, which keeps the mesh conforming (one level of refinement, 2:1).

    Parameters
    ----------
    skin : Mesh
        The closed skin (LPS mm).
    bones : dict of str to Mesh
        The bone surfaces (LPS mm), cavities in the tissue.
    frame : tuple of ((3,) ndarray, (3, 3) ndarray)
        The head frame: origin (LPS mm) and R, rows = head axes in LPS.
    roi_lo_h, roi_hi_h : (3,) float ndarray
        The region of interest in the head frame (mm).
    spacing_mm : float
        The voxel size (mm).
    refine : (nx, ny, nz) bool ndarray, optional
        Voxels to halve.

    Returns
    -------
    TetMesh
        Nodes (N, 3) LPS mm, positively oriented tets (T, 4), region 0, no tags, and ``hanging``
        (H, 3) rows (node, a, b).

    Raises
    ------
    ValueError
        ``refine`` does not have the grid's shape.
    TetMeshError
        No soft tissue inside the region of interest.

    Examples
    --------
    >>> from stages.physics.loads import frame_axes
    >>> tm = voxel_tet_mesh(model.skin, model.skull, frame_axes(model), np.array([-60.0, -130.0, -120.0]),
    ...                     np.array([60.0, -20.0, -30.0]), 3.0)  # doctest: +SKIP
    >>> mesh_quality(tm)["median_quality"]  # doctest: +SKIP
    0.7631
    """
    lo = np.asarray(roi_lo_h, float)
    s = float(spacing_mm)
    shape = voxel_grid_shape(lo, roi_hi_h, s)
    tissue = _tissue_mask(skin, bones, frame, lo + 0.5 * s, s, shape)
    if refine is not None:
        refine = np.asarray(refine, bool)
        if refine.shape != shape:  # checked before an all-False mask is let go as "none"
            raise ValueError(f"refine has shape {refine.shape}, the grid {shape}")
        if not refine.any():
            refine = None
    if refine is None:
        occ, scale = tissue, 1  # the lattice: whole voxels
    else:
        fine_shape = tuple(2 * n for n in shape)
        fine = _tissue_mask(skin, bones, frame, lo + 0.25 * s, 0.5 * s, fine_shape)
        ref2, whole2 = _up2(refine), _up2(tissue & ~refine)
        # the four halves against a whole voxel's face are kept, so that they cover it: a face half
        # covered would leave part of it neither inside nor on the boundary (the halves differ from the
        # whole voxel by at most a half voxel there, as the staircase does)
        touch = np.zeros_like(whole2)
        for axis in range(3):
            for step in (1, -1):
                touch |= _shift(whole2, axis, step)
        occ, scale = np.where(ref2, fine | touch, whole2), 2  # the lattice: half voxels
    from scipy import ndimage

    lab, n = ndimage.label(occ)
    if n == 0:
        raise TetMeshError("no soft tissue inside the region of interest: is the skin closed and around the bones?")
    if n > 1:
        sizes = np.bincount(lab.ravel())
        sizes[0] = 0
        occ = lab == int(sizes.argmax())
    if scale == 1:
        corner_ijk = [(np.argwhere(occ)[:, None, :] + _CORNER[None]).reshape(-1, 3)]
        n_whole = int(occ.sum())
    else:
        whole = (tissue & ~refine) & occ[::2, ::2, ::2]  # (a whole voxel's eight halves share one label)
        vox, half = np.argwhere(whole), np.argwhere(occ & ref2)
        corner_ijk = [(2 * vox[:, None, :] + 2 * _CORNER[None]).reshape(-1, 3),
                      (half[:, None, :] + _CORNER[None]).reshape(-1, 3)]  # fmt: skip
        n_whole = len(vox)
    dims = scale * np.array(shape) + 1
    flat = np.ravel_multi_index(np.vstack(corner_ijk).T, dims)
    uniq, inv = np.unique(flat, return_inverse=True)
    corners = inv.reshape(-1, 8)
    tets = corners[:, _KUHN].reshape(-1, 4)
    nodes_h = lo + np.array(np.unravel_index(uniq, dims)).T * (s / scale)
    hanging = np.zeros((0, 3), np.int64)
    if scale == 2:
        # a node in the middle of an edge of a whole voxel's tet hangs on that edge
        ct = tets[: 6 * n_whole]
        a, b = (ct[:, [0, 0, 0, 1, 1, 2]].ravel(), ct[:, [1, 2, 3, 2, 3, 3]].ravel())
        ijk = np.array(np.unravel_index(uniq, dims)).T
        mid = np.ravel_multi_index(((ijk[a] + ijk[b]) // 2).T, dims)
        pos = np.clip(np.searchsorted(uniq, mid), 0, len(uniq) - 1)
        hit = uniq[pos] == mid
        hanging = np.unique(np.column_stack([pos[hit], np.minimum(a, b)[hit], np.maximum(a, b)[hit]]), axis=0)
    o, R = frame
    nodes = o + nodes_h @ R
    vol = tet_volumes_mm3(nodes, tets)
    tets[vol < 0] = tets[vol < 0][:, [0, 2, 1, 3]]
    return TetMesh(nodes, tets, np.zeros(len(tets), np.int32), {}, hanging)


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

    The skin and the reversed bones are coarsened, meshed by pytetwild in a child process (in a
    temporary folder, with a time limit), re-oriented positively and cropped by tet centroid.

    Parameters
    ----------
    skin : Mesh
        The closed skin (LPS mm).
    bones : dict of str to Mesh
        The bone surfaces (LPS mm).
    frame : tuple of ((3,) ndarray, (3, 3) ndarray)
        The head frame: origin (LPS mm) and R, rows = head axes in LPS.
    roi_lo_h, roi_hi_h : (3,) float ndarray
        The region of interest in the head frame (mm).
    edge_mm : float
        fTetWild's target edge length (mm).
    skin_faces : int, optional
        The skin is coarsened to this many faces first.
    bone_faces : int, optional
        The bones together are coarsened to about this many faces (at least 200 each).
    timeout_s : float, optional
        The child process's time limit (s).
    stop_energy : float, optional
        fTetWild's optimisation target energy.
    iterations : int, optional
        fTetWild's optimisation iterations.
    threads : int, optional
        fTetWild's threads (0: its default).

    Returns
    -------
    TetMesh
        Nodes (N, 3) LPS mm, tets (T, 4), region 0, no tags.

    Raises
    ------
    TetMeshError
        pytetwild is missing, crashed, produced no tets, or took longer than ``timeout_s``.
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
    """The non-empty bone parts in the order the ``bone_part`` tag's codes index.

    Parameters
    ----------
    bones : dict of str to Mesh
        The bone surfaces.

    Returns
    -------
    list of str
        The names of those with vertices, sorted.
    """
    return sorted(k for k, m in bones.items() if m.n_vertices)


def boundary_faces(tets: np.ndarray, hanging: np.ndarray | None = None) -> np.ndarray:
    """Faces that belong to one tet only, oriented outward.

    With ``hanging`` ((H, 3) node, edge ends: a locally refined mesh), the faces between a whole voxel
    and its neighbour's halves are inside, not boundary: of a large face whose three edge midpoints are
    nodes, the small faces (corners and midpoints) that the halves cover are dropped with it, and those
    they leave open take its place (same orientation); a large face with a midpoint missing stays, less
    the small faces that cover it.

    Parameters
    ----------
    tets : (T, 4) int ndarray
        Positively oriented tets.
    hanging : (H, 3) int ndarray, optional
        Hanging nodes (node, a, b).

    Returns
    -------
    (B, 3) int ndarray
        The boundary faces.

    Examples
    --------
    >>> boundary_faces(np.array([[0, 1, 2, 3]]))
    array([[0, 2, 1],
           [0, 1, 3],
           [0, 3, 2],
           [1, 2, 3]])
    """
    f = np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 3, 2]], tets[:, [0, 1, 3]], tets[:, [0, 2, 1]]])
    n = int(max(tets.max(initial=0), 0 if hanging is None or not len(hanging) else hanging.max())) + 1

    def code(tri: np.ndarray) -> np.ndarray:
        """One int64 per triangle, its sorted nodes (a sort of numbers: np.unique by rows took 0.7 s at 231 k tets)."""
        t = np.sort(tri, axis=1).astype(np.int64)
        return (t[:, 0] * n + t[:, 1]) * n + t[:, 2]

    if n**3 < 2**62:
        _, idx, cnt = np.unique(code(f), return_index=True, return_counts=True)
    else:  # (more than 1.6 M nodes)
        _, idx, cnt = np.unique(np.sort(f, axis=1), axis=0, return_index=True, return_counts=True)
    faces = f[idx[cnt == 1]]
    if hanging is None or not len(hanging):
        return faces

    order = np.argsort(hanging[:, 1] * n + hanging[:, 2])  # (a < b)
    edge_code, mid_node = (hanging[order, 1] * n + hanging[order, 2]), hanging[order, 0]

    def midpoint(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        c = np.minimum(a, b).astype(np.int64) * n + np.maximum(a, b)
        pos = np.clip(np.searchsorted(edge_code, c), 0, len(edge_code) - 1)
        return np.where(edge_code[pos] == c, mid_node[pos], -1)

    a, b, c = faces.T
    mab, mbc, mca = midpoint(a, b), midpoint(b, c), midpoint(c, a)
    fcode = code(faces)
    sorted_codes = np.sort(fcode)
    split = (mab >= 0) & (mbc >= 0) & (mca >= 0)  # large faces cut into four
    drop = split.copy()
    open_subs = []
    for sub in ((a, mab, mca), (mab, b, mbc), (mca, mbc, c), (mab, mbc, mca)):
        tri = np.column_stack(sub)
        ok = (tri >= 0).all(axis=1)
        sc = code(np.where(tri >= 0, tri, 0))
        pos = np.clip(np.searchsorted(sorted_codes, sc), 0, len(sorted_codes) - 1)
        present = ok & (sorted_codes[pos] == sc)  # a half voxel's face covers this quarter
        drop |= np.isin(fcode, sc[present])
        open_subs.append(tri[split & ~present])
    return np.vstack([faces[~drop], *open_subs])


def classify_boundary(
    tm: TetMesh,
    skin: Mesh,
    bones: dict[str, Mesh],
    frame: tuple[np.ndarray, np.ndarray],
    roi_lo_h: np.ndarray,
    roi_hi_h: np.ndarray,
    crop_tol_mm: float,
) -> TetMesh:
    """Tag the boundary nodes: ``crop``, ``bone`` or ``skin``.

    ``crop``: on a cut face of the region box and farther than ``crop_tol_mm`` from the skin;
    ``bone``: nearer a bone than the skin (off the box faces); ``skin``: the rest.
    ``surface_tags['bone_part']`` gives each ``bone`` node's part as an index into
    :func:`bone_part_names`.

    Parameters
    ----------
    tm : TetMesh
        The mesh (LPS mm).
    skin : Mesh
        The skin (LPS mm).
    bones : dict of str to Mesh
        The bone surfaces (LPS mm).
    frame : tuple of ((3,) ndarray, (3, 3) ndarray)
        The head frame: origin (LPS mm) and R, rows = head axes in LPS.
    roi_lo_h, roi_hi_h : (3,) float ndarray
        The region box in the head frame (mm).
    crop_tol_mm : float
        How close to a box face a node is on it (mm).

    Returns
    -------
    TetMesh
        The same mesh with tags ``skin``, ``bone``, ``bone_part`` and ``crop``.
    """
    o, R = frame
    faces = boundary_faces(tm.tets, tm.hanging)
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
    return TetMesh(tm.nodes_mm, tm.tets, tm.region, tags, tm.hanging)


def split_mouth(tm: TetMesh, zone: np.ndarray, upper_tet: np.ndarray) -> tuple[TetMesh, np.ndarray]:
    """Cut the mesh between upper and lower tets at the nodes of ``zone``.

    Nodes in the zone used by both upper and lower tets get a copy for the lower tets, so the faces
    between them open. Tags are carried to the copies (``mouth_cut`` lists both sides' nodes), and
    hanging nodes of the lower side hang on the lower side's copies.

    Parameters
    ----------
    tm : TetMesh
        The mesh.
    zone : (N,) bool ndarray
        The nodes the cut may run through.
    upper_tet : (T,) bool ndarray
        The tets above the cut.

    Returns
    -------
    mesh : TetMesh
        The cut mesh (N' nodes).
    origin : (N',) int ndarray
        For each node, the node it was copied from (identity for the old ones).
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
    hanging = tm.hanging
    if len(hanging):
        # a hanging node of the lower side hangs on the lower side's copies of its edge's ends
        h = hanging[:, 0]
        is_split = np.isin(h, split)
        lower = is_split | (used_lo[h] & ~used_up[h])
        rows = hanging[lower].copy()
        rows[:, 0] = new_id[rows[:, 0]]
        ends = new_id[rows[:, 1:]]
        rows[:, 1:] = np.sort(ends, axis=1)
        hanging = np.vstack([hanging[~lower | is_split], rows])
    return TetMesh(nodes, tets, tm.region, tags, hanging), origin


def mesh_quality(tm: TetMesh) -> dict[str, float]:
    """Minimum, 1st percentile and median mean-ratio quality, and counts.

    Parameters
    ----------
    tm : TetMesh
        The mesh.

    Returns
    -------
    dict
        ``nodes``, ``tets``, ``min_quality``, ``p01_quality``, ``median_quality`` (1 for a regular
        tet) and ``inverted`` (tets of quality <= 0).
    """
    q = tet_quality(tm.nodes_mm, tm.tets)
    return {
        "nodes": len(tm.nodes_mm),
        "tets": len(tm.tets),
        "min_quality": round(float(q.min()), 4),
        "p01_quality": round(float(np.percentile(q, 1)), 4),
        "median_quality": round(float(np.median(q)), 4),
        "inverted": int((q <= 0).sum()),
    }
