"""Iso-surfaces of segmented CT tissues (VTK flying edges) and their smoothing.

Sub-voxel accuracy from a label mask
------------------------------------
Contouring a binary mask gives a staircase half a voxel off; contouring raw
HU gives sub-voxel boundaries but also every table, noise island and airway.
So each tissue is contoured on the HU values *constrained by its mask*: inside
the mask the value is raised to at least the threshold, outside it is lowered
to below it, and the iso-value sits between. Where the mask follows the
threshold (almost everywhere) the surface is exactly the HU iso-surface with
its partial-volume interpolation; where clean-up changed the mask (filled
airway, removed table) the surface follows the mask.

The volume is padded with air so every surface is closed, also where the
head leaves the field of view.
"""

from __future__ import annotations

import logging

import numpy as np
import SimpleITK as sitk
from pydantic import Field
from vtkmodules.util import numpy_support as ns
from vtkmodules.vtkCommonDataModel import vtkImageData
from vtkmodules.vtkFiltersCore import vtkFlyingEdges3D, vtkWindowedSincPolyDataFilter

from pipeline.data import SKULL_PART_NAMES, LabelMap, Mesh, Volume
from pipeline.errors import StageError
from pipeline.stage import Params, stage
from pipeline.toolkit_logs import vtk_errors_raise
from stages.concurrency import map_threads
from stages.ct.arrays import block_sums, bounding_box, index_box, index_to_lps, lps_to_index
from stages.mesh.topology import flip_faces, keep_large_pieces, signed_volume_mm3

log = logging.getLogger("headmodel.stages.ct.surface")


def isosurface(
    hu_zyx: np.ndarray,
    mask_zyx: np.ndarray,
    threshold: int,
    image: sitk.Image,
    name: str,
    crop: bool = True,
    pool: int = 1,
    offset_zyx: tuple[int, int, int] = (0, 0, 0),
) -> Mesh:
    """The threshold iso-surface of ``hu_zyx`` constrained to ``mask_zyx`` (see module docstring).

    The volume is padded with air, so the surface is closed also where the tissue leaves the array.

    Parameters
    ----------
    hu_zyx : (Z, Y, X) int16 ndarray
        CT values (HU), indexed (z, y, x).
    mask_zyx : (Z, Y, X) bool ndarray
        The tissue.
    threshold : int
        HU; voxels of the tissue have at least this value. The surface lies at ``threshold - 0.5``.
    image : SimpleITK.Image
        The image giving the geometry of the grid (origin, spacing, direction).
    name : str
        The surface's name.
    crop : bool, optional
        Work in the mask's bounding box (+2 voxels) only: same surface, less work.
    pool : int, optional
        Average ``pool`` × ``pool`` voxels in-plane first (large surfaces on fine grids:
        4× fewer triangles to smooth and decimate, sub-voxel accuracy kept by the averaging; the mask
        by majority).
    offset_zyx : tuple of 3 int, optional
        Index of ``hu_zyx[0, 0, 0]`` in ``image`` (the arrays may be a box of it).

    Returns
    -------
    Mesh
        Closed, outward-oriented triangles in LPS mm; empty (no vertices) when the mask is empty.

    Raises
    ------
    ToolkitError
        VTK reported an error in flying edges.

    Examples
    --------
    >>> from pathlib import Path
    >>> from pipeline.data import InputPath
    >>> from stages.io.dicom import read_dicom
    >>> from stages.ct.segment import segment_ct
    >>> ct = read_dicom(InputPath(Path("sample_volumes/normal/ct"), "ct"))  # doctest: +SKIP
    >>> labels = segment_ct(ct)  # doctest: +SKIP
    >>> hu, lab = ct.array_zyx(), labels.array_zyx()  # doctest: +SKIP
    >>> mandible = isosurface(hu, lab == labels.value("mandible"), 300, ct.image, "mandible")  # doctest: +SKIP
    """
    offset = np.array(offset_zyx[::-1], float)  # (x, y, z) index offset
    if pool > 1:
        return _pooled_isosurface(hu_zyx, mask_zyx, threshold, image, name, pool, offset)
    if crop:
        box = bounding_box(mask_zyx, margin=2)
        if box is None:
            return Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int32), name=name)
        hu_zyx, mask_zyx = hu_zyx[box], mask_zyx[box]
        offset += np.array([box[2].start, box[1].start, box[0].start], float)
    lo = np.int16(threshold - 1)
    s = np.full(tuple(n + 2 for n in hu_zyx.shape), -1024, dtype=np.int16)
    inner = s[1:-1, 1:-1, 1:-1]
    np.copyto(inner, hu_zyx)
    np.maximum(inner, np.int16(threshold), out=inner, where=mask_zyx)
    np.minimum(inner, lo, out=inner, where=~mask_zyx)
    vimg = vtkImageData()
    nz, ny, nx = s.shape
    vimg.SetDimensions(nx, ny, nz)
    vimg.SetOrigin(-1.0, -1.0, -1.0)  # index space of the unpadded volume
    vimg.SetSpacing(1.0, 1.0, 1.0)
    arr = ns.numpy_to_vtk(s.ravel(), deep=False)
    arr.SetName("hu")
    vimg.GetPointData().SetScalars(arr)
    fe = vtkFlyingEdges3D()
    fe.SetInputData(vimg)
    fe.SetValue(0, threshold - 0.5)
    fe.ComputeNormalsOff()
    fe.ComputeGradientsOff()
    fe.ComputeScalarsOff()
    with vtk_errors_raise(f"flying edges on {name}"):
        fe.Update()
    out = fe.GetOutput()
    if out.GetNumberOfPoints() == 0:
        return Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int32), name=name)
    ijk = ns.vtk_to_numpy(out.GetPoints().GetData()).astype(np.float64) + offset
    faces = ns.vtk_to_numpy(out.GetPolys().GetConnectivityArray()).reshape(-1, 3)
    mesh = Mesh(index_to_lps(image, ijk), faces, name=name)
    # A region's enclosed volume is positive when faces point outward.
    if signed_volume_mm3(mesh.vertices_mm, mesh.faces) < 0:
        mesh = flip_faces(mesh)
    return mesh


def _pooled_isosurface(
    hu_zyx: np.ndarray,
    mask_zyx: np.ndarray,
    threshold: int,
    image: sitk.Image,
    name: str,
    pool: int,
    offset: np.ndarray,
) -> Mesh:
    """:func:`isosurface` on a grid averaged ``pool`` × ``pool`` in-plane (mask by majority)."""
    box = bounding_box(mask_zyx, margin=2 * pool)
    if box is None:
        return Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int32), name=name)
    hu, m = hu_zyx[box], mask_zyx[box]
    f = (1, pool, pool)
    # integer sums over whole blocks (a float64 mean of the box costs 3x more); the mean truncated as before
    hu_p = (block_sums(hu, f) / np.float32(pool * pool)).astype(np.int16)
    m_p = 2 * block_sums(m, f) >= pool * pool
    mesh = isosurface(hu_p, m_p, threshold, image, name, crop=False)
    # pooled index (i, j, k) is the centre of a pool x pool block of original voxels
    ijk_pooled = lps_to_index(image, mesh.vertices_mm)  # what isosurface used: the pooled index in original units
    ijk = ijk_pooled * np.array([pool, pool, 1.0]) + np.array([(pool - 1) / 2, (pool - 1) / 2, 0.0])
    ijk += np.array([box[2].start, box[1].start, box[0].start], float) + offset
    return Mesh(index_to_lps(image, ijk), mesh.faces, name=name)


def _start(box: tuple[slice, slice, slice]) -> tuple[int, int, int]:
    return box[0].start, box[1].start, box[2].start


class ExtractParams(Params):
    """Which surfaces to extract, their iso-values, and how much debris to drop."""

    teeth_surface_hu: int = Field(
        1270, ge=226, le=3000, description="50 % point between enamel (~2500) and soft tissue (~40)."
    )
    min_piece_faces: int = Field(
        200, ge=0, description="Surface pieces with fewer faces are dropped (partial-volume debris)."
    )
    min_bone_piece_fraction: float = Field(
        0.01, ge=0, le=1, description="Pieces of a bone part smaller than this fraction of its largest are dropped."
    )
    pooled_resolution_mm: float = Field(
        1.4,
        ge=0,
        description="Skin and cranium on grids finer than this in-plane are extracted from p x p averaged "
        "voxels, p the whole number of voxels that fits in it (3 at 0.47 mm; 0: never); smaller parts always "
        "at full resolution.",
    )


PART_SURFACES = (*SKULL_PART_NAMES, "bone")


@stage(
    name="extract_surfaces",
    version="4",
    params=ExtractParams,
    consumes={"volume": "ct_volume", "labels": "labels"},
    produces=("surfaces_raw",),
    route="ct",
)
def extract_surfaces(volume: Volume, labels: LabelMap, params: ExtractParams) -> dict[str, Mesh]:
    """Iso-surfaces of the skin and of every skull part, each constrained to its label.

    The skin lies at the air/skin 50 % point (``min_hu['soft_tissue']``), bone
    parts at the soft/cortical 50 % point (``min_hu['bone_surface']``), teeth at
    the soft/enamel one; where a part touches another part its surface follows
    the label boundary. Skin and cranium are contoured on pooled voxels on fine grids
    (``pooled_resolution_mm``); debris pieces are dropped, and a part left with no surface is left
    out with a warning.

    Parameters
    ----------
    volume : Volume
        The CT in HU (``ct_volume``).
    labels : LabelMap
        Its segmentation (``labels``), with ``min_hu`` thresholds.
    params : ExtractParams
        Teeth iso-value (HU), debris limits and the pooling resolution (mm).

    Returns
    -------
    dict of str to Mesh
        ``skin`` and one mesh per skull part present (``cranium``, ``maxilla``,
        ``mandible``, ``teeth_upper``, ``teeth_lower``; ``skull`` when parts are
        not separated), raw full-resolution surfaces in LPS mm.

    Raises
    ------
    StageError
        The label map is empty.

    Examples
    --------
    >>> from pathlib import Path
    >>> from pipeline.data import InputPath
    >>> from stages.io.dicom import read_dicom
    >>> from stages.ct.segment import segment_ct
    >>> ct = read_dicom(InputPath(Path("sample_volumes/normal/ct"), "ct"))  # doctest: +SKIP
    >>> labels = segment_ct(ct)  # doctest: +SKIP
    >>> from stages.ct.surface import extract_surfaces
    >>> raw = extract_surfaces(ct, labels)  # doctest: +SKIP
    >>> sorted(raw)  # doctest: +SKIP
    ['cranium', 'mandible', 'maxilla', 'skin', 'teeth_lower', 'teeth_upper']
    """
    hu = volume.array_zyx()
    lab = labels.array_zyx()
    skin_thr = labels.min_hu["soft_tissue"]
    bone_thr = labels.min_hu.get("bone_surface", labels.min_hu["bone"])
    out: dict[str, Mesh] = {}
    # the skin is the outer envelope of everything that is not background
    sx, sy = volume.image.GetSpacing()[:2]
    # working voxels of about pooled_resolution_mm in-plane for the two big surfaces (3 x 3 at 0.47 mm)
    r = params.pooled_resolution_mm
    pool = max(1, int((r + 0.1) / max(sx, sy))) if r > 0 else 1
    # every label's box in one pass: each surface is contoured in its own box
    stats = sitk.LabelShapeStatisticsImageFilter()
    stats.SetComputePerimeter(False)  # on by default: 3x the cost, and unused
    stats.Execute(labels.image)
    boxes = {v: index_box(stats.GetBoundingBox(v), 2 * pool + 1, lab.shape) for v in stats.GetLabels()}
    if not boxes:
        raise StageError("extract_surfaces", None, "the label map is empty: nothing to contour")
    ub = tuple(slice(min(b[i].start for b in boxes.values()), max(b[i].stop for b in boxes.values())) for i in range(3))
    skin = isosurface(hu[ub], lab[ub] > 0, skin_thr, volume.image, "skin", pool=pool, offset_zyx=_start(ub))
    skin, dropped = keep_large_pieces(skin, min_faces=params.min_piece_faces)
    skin, dropped2 = keep_large_pieces(skin, min_fraction=0.5)  # the head is one closed envelope
    log.info("skin: %d faces (%d debris pieces dropped)", skin.n_faces, dropped + dropped2)
    out["skin"] = skin
    jobs = [(v, n) for v, n in sorted(labels.labels.items()) if n in PART_SURFACES and v in boxes]

    def part(job: tuple[int, str]) -> Mesh:
        value, name = job
        thr = params.teeth_surface_hu if name.startswith("teeth") else bone_thr
        big = name in ("cranium", "bone")
        out_name = "skull" if name == "bone" else name
        b = boxes[value]
        mesh = isosurface(
            hu[b], lab[b] == value, thr, volume.image, out_name, pool=pool if big else 1, offset_zyx=_start(b)
        )
        mesh, dropped = keep_large_pieces(
            mesh, min_fraction=params.min_bone_piece_fraction, min_faces=params.min_piece_faces // 4
        )
        log.info("%s: %d faces (%d debris pieces dropped)", name, mesh.n_faces, dropped)
        return mesh

    for mesh in map_threads(part, jobs):
        if mesh.n_faces:  # a part of a few voxels leaves nothing after the debris filter: no empty mesh
            out[mesh.name] = mesh
        else:
            log.warning("%s: no surface left after dropping debris pieces: the part is left out", mesh.name)
    return out


class SmoothParams(Params):
    """Windowed-sinc smoothing (volume-preserving, Taubin's low-pass filter)."""

    iterations: int = Field(20, ge=0, le=200, description="Number of windowed-sinc iterations (0 = off).")
    passband: float = Field(
        0.1, gt=0, lt=2, description="Pass band of the filter; lower smooths more (3D Slicer uses 0.01..0.1)."
    )


def smooth_mesh(mesh: Mesh, iterations: int, passband: float) -> Mesh:
    """Windowed-sinc smoothing of one surface; topology is unchanged.

    Coordinates are normalised inside the filter (independent of the mesh's size and position);
    boundary and feature edges are not smoothed, non-manifold vertices are.

    Parameters
    ----------
    mesh : Mesh
        The surface (mm).
    iterations : int
        Windowed-sinc iterations; 0 returns ``mesh``.
    passband : float
        The filter's pass band (0 < passband < 2); lower smooths more.

    Returns
    -------
    Mesh
        The smoothed vertices (LPS mm) with the same faces, arrays and name.

    Raises
    ------
    ToolkitError
        VTK reported an error.

    Examples
    --------
    >>> smooth = smooth_mesh(raw["skin"], iterations=20, passband=0.1)  # doctest: +SKIP
    """
    if iterations == 0 or mesh.n_faces == 0:
        return mesh
    f = vtkWindowedSincPolyDataFilter()
    f.SetInputData(mesh.to_vtk())
    f.SetNumberOfIterations(iterations)
    f.SetPassBand(passband)
    f.NormalizeCoordinatesOn()  # makes the filter independent of the mesh's size and position
    f.BoundarySmoothingOff()
    f.FeatureEdgeSmoothingOff()
    f.NonManifoldSmoothingOn()
    with vtk_errors_raise(f"smoothing {mesh.name}"):
        f.Update()
    pts = ns.vtk_to_numpy(f.GetOutput().GetPoints().GetData()).astype(np.float64)
    return Mesh(pts, mesh.faces, mesh.point_arrays, mesh.cell_arrays, mesh.name)


@stage(
    name="smooth_surfaces",
    version="1",
    params=SmoothParams,
    consumes={"surfaces": "surfaces_raw"},
    produces=("surfaces_smooth",),
)
def smooth_surfaces(surfaces: dict[str, Mesh], params: SmoothParams) -> dict[str, Mesh]:
    """Smooth every surface with a windowed-sinc filter (vertices move, faces stay).

    The surfaces are smoothed in parallel threads (:func:`smooth_mesh`).

    Parameters
    ----------
    surfaces : dict of str to Mesh
        The raw surfaces (``surfaces_raw``), LPS mm.
    params : SmoothParams
        ``iterations`` (0 = off) and ``passband``.

    Returns
    -------
    dict of str to Mesh
        The same keys, smoothed surfaces (LPS mm).

    Examples
    --------
    >>> from pathlib import Path
    >>> from pipeline.data import InputPath
    >>> from stages.io.dicom import read_dicom
    >>> from stages.ct.segment import segment_ct
    >>> ct = read_dicom(InputPath(Path("sample_volumes/normal/ct"), "ct"))  # doctest: +SKIP
    >>> labels = segment_ct(ct)  # doctest: +SKIP
    >>> from stages.ct.surface import extract_surfaces, smooth_surfaces
    >>> smooth = smooth_surfaces(extract_surfaces(ct, labels), iterations=30, passband=0.05)  # doctest: +SKIP
    """
    names = list(surfaces)
    done = map_threads(lambda k: smooth_mesh(surfaces[k], params.iterations, params.passband), names)
    return dict(zip(names, done, strict=True))
