"""Segmentation of a head CT into tissues and skull parts (the paper's CT route).

Labels (``pipeline.data.TISSUE_LABELS``): 0 ``background``, 1 ``soft_tissue``,
2 ``cranium``, 3 ``maxilla``, 4 ``mandible``, 5 ``teeth_upper``,
6 ``teeth_lower``, 7 ``air_cavity``, 8 ``metal``, 9 ``bone`` (the skull
undivided, with ``split_parts`` off), 10 ``neck_bones`` (the cervical
vertebrae and the hyoid, when found).

Thresholds and where they come from
-----------------------------------
``bone_min_hu = 226``: the "Bone" preset of 3D Slicer's Segment Editor and of
InVesalius; it keeps thin plates that partial volume lowers far below the HU
of cortical bone (≥ 1200). It decides *what* is bone; surfaces are placed at
the 50 % points (see ``stages/ct/surface.py``).
``skin_min_hu = -500``: half-way between air (−1000) and skin (≈ 0–40), the
50 % partial-volume point of the air/skin boundary; fat (≈ −100) stays inside.
``enamel_min_hu = 2100``: enamel is 2500–3000 HU, cortical bone ≤ 1900 (real vaults reach ~2100).
``metal_min_hu = 3000``: amalgam, titanium and gold read ≥ 3000 HU (and clip).

Adaptivity and artefacts
------------------------
* Noise: σ is estimated in the air around the head; above ``denoise_above_hu``
  (a low-dose scan) the volume is smoothed (Gaussian, σ ≈ 0.6 voxel) before
  thresholding, so that noise neither punches holes in the skin nor sprinkles
  bone.
* The CT table, head-rest and noise islands: only the largest body component
  is kept; internal air (airway, sinuses, mouth) is filled in 3D, the field of
  view's end slices closed so that the airway leaving at the neck is filled
  too, so that the skin is the outer envelope, and labelled 7 (``air_cavity``).
* Metal: voxels ≥ ``metal_min_hu`` are labelled 8 (``metal``); within
  ``metal_streak_radius_mm`` of metal, in the slices that hold it, bone needs
  ``metal_bone_min_hu`` (streaks of ±several hundred HU would otherwise make
  bone of soft tissue); small marrow holes in bone are filled.

Skull parts
-----------
Teeth by the 50 % rule: enamel cores (≥ ``enamel_min_hu``) plus the rim
voxels that face soft tissue and reach the enamel/soft-tissue mid-point; they
are split into upper and lower by the occlusal plane fitted through the HU
dips where crowns meet. The mandible is found on the lower skull at ~1 mm: the
bone mask (teeth removed) is eroded with a growing radius (1–3 working
voxels) until a piece wider than 50 mm separates below the skull (opening the
1–3 mm joint spaces and the occlusal contacts); every bone voxel then goes to
the nearer core (a Voronoi split, lower teeth with the mandible, upper with
the skull), so the cut runs through the middle of the joint space, and the
mandible is the largest face-connected piece of its side. The maxilla is cut
from the rest of the skull geometrically: bone within the height of the upper
alveolus up to the orbit floors, medial to the zygomas and anterior to the
pterygoid plates, measured from the upper teeth (a convention: the border is
fused bone without contrast). With less than ``min_teeth_mm3`` of tooth (no
jaws in the field of view, or no teeth) the mandible is looked for by its shape
(a horseshoe hanging below the skull, open to the back: an edentulous patient)
and the maxilla measured from the upper alveolar ridge; with no such piece (a
brain-only CT) the skull is one part, ``cranium``.
"""

from __future__ import annotations

import logging
from typing import NamedTuple

import numpy as np
import SimpleITK as sitk
from pydantic import Field

from pipeline.data import TISSUE_LABELS, LabelMap, Volume, image_view_zyx
from pipeline.errors import InputError
from pipeline.stage import Params, stage
from stages.concurrency import in_background
from stages.ct.arrays import (
    block_sums,
    bounding_box,
    cell_factors,
    index_box,
    index_to_lps,
    index_to_lps_axes,
    itk_ball,
)

log = logging.getLogger("headmodel.stages.ct.segment")

#: the label values this stage writes, looked up by name in the label table (pipeline.data.TISSUE_LABELS)
_VALUE_OF = {name: value for value, name in TISSUE_LABELS.items()}
SOFT, AIR, METAL = _VALUE_OF["soft_tissue"], _VALUE_OF["air_cavity"], _VALUE_OF["metal"]
CRANIUM, MAXILLA, MANDIBLE = _VALUE_OF["cranium"], _VALUE_OF["maxilla"], _VALUE_OF["mandible"]
TEETH_UP, TEETH_LOW = _VALUE_OF["teeth_upper"], _VALUE_OF["teeth_lower"]
#: the skull undivided (``split_parts`` off), and the cervical vertebrae and the hyoid
BONE, NECK = _VALUE_OF["bone"], _VALUE_OF["neck_bones"]


class SegmentParams(Params):
    """Thresholds (HU) and clean-up sizes for the CT segmentation."""

    skin_min_hu: int = Field(-500, ge=-1000, le=0, description="Voxels above this are body (air/skin 50 % point).")
    bone_min_hu: int = Field(226, ge=100, le=1500, description="Voxels at or above this are bone (3D Slicer preset).")
    enamel_min_hu: int = Field(2100, ge=1200, le=4000, description="Cores of teeth (enamel) are at or above this.")
    metal_min_hu: int = Field(3000, ge=2000, le=30000, description="Metal is at or above this.")
    bone_surface_hu: int = Field(
        700,
        ge=226,
        le=1500,
        description="50 % point between soft tissue (~40) and cortical bone (~1350): bone surfaces lie here, "
        "and rim voxels below it are not bone.",
    )
    metal_bone_min_hu: int = Field(
        700, ge=226, le=2000, description="Bone threshold near metal, where streaks raise soft tissue."
    )
    metal_streak_radius_mm: float = Field(45.0, ge=0, description="In-plane reach of metal streaks.")
    bridge_cut_mm: float = Field(
        3.0,
        ge=0,
        le=10,
        description="Cut the body from anything joined to it by bridges thinner than ~2x this (0: off).",
    )
    denoise_above_hu: float = Field(
        35.0, ge=0, description="Smooth before thresholding when the noise in air exceeds this (HU, σ)."
    )
    min_bone_piece_fraction: float = Field(
        0.002, ge=0, le=1, description="Bone pieces smaller than this fraction of the largest are dropped."
    )
    max_marrow_hole_mm3: float = Field(
        2000.0, ge=0, description="Enclosed non-bone holes inside bone up to this volume are filled."
    )
    max_marrow_width_mm: float = Field(
        4.0,
        ge=0,
        description="Enclosed holes inside bone of any volume are filled when nowhere wider than this: the "
        "marrow networks of trabecular bone (at 0.47 mm, the phantom's diploe: 5-38 cm3 each, at most 3.2 mm "
        "wide; unfilled, the cranium's surface has 1650 inner pieces and cannot be decimated closed); "
        "sinuses and the cranial cavity are far wider. 0: volume rule only.",
    )
    split_parts: bool = Field(
        True, description="Separate cranium, maxilla, mandible and teeth (else one 'bone' label)."
    )
    min_teeth_mm3: float = Field(
        500.0,
        ge=0,
        description="Less tooth than this (about one molar crown) is no dentition: the jaws are not in the "
        "field of view (the skull stays one part, 'cranium') or the patient has no teeth (the mandible is "
        "then found by its shape, the maxilla from the upper ridge). Without it a few voxels of dense cortical "
        "bone above enamel_min_hu make 'teeth', and from them a maxilla and a mandible, on a brain-only CT.",
    )


def _bone_per_piece(
    pieces: sitk.Image, hu: sitk.Image, lo_hu: float, hi_hu: float | None
) -> sitk.LabelStatisticsImageFilter:
    """Per piece of a label image, its voxels (``GetCount``) and how many read from ``lo_hu`` up to (not
    including) ``hi_hu`` (``GetSum``; None: no upper bound): the bone in each piece, with ``hi_hu`` at
    metal. (The bounds are compared in the image's pixel type: an infinite one would not survive int16.)"""
    dense = hu >= lo_hu
    stats = sitk.LabelStatisticsImageFilter()
    stats.Execute(dense if hi_hu is None else sitk.And(dense, hu < hi_hu), pieces)
    return stats


def _head_piece(
    mask: sitk.Image, margin: int, hu: sitk.Image | None = None, bone_hu: int = 700, metal_hu: int = 3000
) -> tuple[sitk.Image, tuple[slice, slice, slice], int]:
    """The head: of the (fully connected) pieces of a 0/1 mask, the one with the most bone (voxels from
    ``bone_hu`` up to ``metal_hu`` of the CT ``hu``: a table's metal is no bone), cut to its (z, y, x) box
    grown by ``margin`` voxels; the box; and how many pieces there were.

    A head is the piece with the skull, whatever else in the field of view is larger (a stereotactic
    insert, a positioning block, a phantom's plastic base). Without bone anywhere, or without ``hu``, the
    largest piece."""
    cc = sitk.ConnectedComponent(mask, True)
    stats = sitk.LabelShapeStatisticsImageFilter()
    stats.SetComputePerimeter(False)  # on by default: 3x the cost, and unused
    stats.Execute(cc)
    labels = stats.GetLabels()
    big = max(labels, key=stats.GetNumberOfPixels)
    if hu is not None and len(labels) > 1:
        cortex = _bone_per_piece(cc, hu, bone_hu, metal_hu)
        bone = {k: cortex.GetSum(k) for k in labels}
        boniest = max(labels, key=lambda k: (bone[k], stats.GetNumberOfPixels(k)))
        if bone[boniest] > 0 and boniest != big:
            vox_cm3 = float(np.prod(mask.GetSpacing())) / 1000.0
            log.warning(
                "the largest object in the field of view (%.0f cm3) is not the one with the skull: the head is taken "
                "to be the object with the most bone (%.0f cm3, %.0f cm3 of it bone); the other is not the patient",
                stats.GetNumberOfPixels(big) * vox_cm3, stats.GetNumberOfPixels(boniest) * vox_cm3,
                bone[boniest] * vox_cm3,
            )  # fmt: skip
            big = boniest
    box = index_box(stats.GetBoundingBox(big), margin, mask.GetSize()[::-1])
    return sitk.Equal(_roi(cc, box), big), box, len(labels)


#: a piece cut off the body that holds at least this fraction of bone (bone_surface_hu up to metal) is the
#: patient's: the forehead in front of a frontal sinus, the nasal bones (a head-rest, a table top or a
#: stereotactic insert of plastic or carbon fibre reads 100-400 HU, below cortical bone)
PATIENT_BONE_FRACTION = 0.02
#: a cut-off piece without bone is the patient's when its mean is soft tissue (fat -100 to muscle +50;
#: the plastics of holders and inserts read above) ...
SOFT_TISSUE_MAX_HU = 100.0
#: ... and it is no larger than an ear or a nose tip (an ear is 5-10 cm3; a head-rest or a table is far
#: larger)
BODY_APPENDAGE_MAX_MM3 = 30_000.0


def _patient_pieces(cut_off: sitk.Image, hu: sitk.Image, bone_min_hu: int, metal_min_hu: int) -> sitk.Image:
    """Of the pieces a bridge cut took off the body, those that are the patient (0/1 mask).

    A piece is the patient's when it holds bone (:data:`PATIENT_BONE_FRACTION`), or when it reads as soft
    tissue (:data:`SOFT_TISSUE_MAX_HU`) and is no larger than an ear (:data:`BODY_APPENDAGE_MAX_MM3`):
    ears, a nose tip and a forehead hang on the head by thin bridges in an opened mask too. What is not
    (head-rests, table tops, inserts: larger, denser than soft tissue, no bone) stays cut off.
    """
    cc = sitk.ConnectedComponent(cut_off, True)
    n = int(sitk.GetArrayViewFromImage(cc).max())
    if n == 0:
        return cut_off
    voxel_mm3 = float(np.prod(hu.GetSpacing()))
    bone = _bone_per_piece(cc, hu, bone_min_hu, metal_min_hu)
    means = sitk.LabelStatisticsImageFilter()
    means.Execute(hu, cc)
    keep = np.zeros(n + 1, bool)
    dropped = []
    for k in range(1, n + 1):
        if not bone.HasLabel(k):
            continue
        count, mean_hu = bone.GetCount(k), means.GetMean(k)
        keep[k] = bone.GetSum(k) >= PATIENT_BONE_FRACTION * count or (
            mean_hu <= SOFT_TISSUE_MAX_HU and count * voxel_mm3 <= BODY_APPENDAGE_MAX_MM3
        )
        if not keep[k]:
            dropped.append(f"{count * voxel_mm3 / 1000:.0f} cm3 at {mean_hu:.0f} HU")
    if dropped:
        log.info(
            "soft tissue: cut off %d object(s) that are not the patient (%s)", len(dropped), ", ".join(dropped[:5])
        )
    kept = keep[image_view_zyx(cc)]
    out = sitk.GetImageFromArray(kept.view(np.uint8))
    out.CopyInformation(cut_off)
    return out


#: objects that are not the patient and lie against the skin (a head-holder's side plates, a table top) are
#: plastic or carbon fibre with a core denser than any soft tissue: at or above this (holders read 300-400
#: HU; muscle ~50, the ear's cartilage and skin 150-200 in real scans)
DEVICE_MIN_HU = 250
#: ... they are no bone: less than this fraction of their core reads as cortical bone (bone_surface_hu),
#: where every bone of the patient has its cortex (a tooth its enamel)
DEVICE_MAX_CORTEX_FRACTION = 0.02
#: ... they are at least this large (smaller dense bits are calcifications or noise)
DEVICE_MIN_MM3 = 500.0
#: ... and they lie outside the skeleton, beyond the skin over it: half of their core is at least this far
#: from the skeleton (the scalp is 5-7 mm thick; a thin bone near the skeleton is nearer)
DEVICE_MIN_DISTANCE_MM = 5.0
#: the partial-volume rim of a removed object (about two voxels at 0.5 mm) goes with it
DEVICE_RIM_MM = 1.0
#: the distance to the skeleton is measured on up to this many of an object's voxels
DEVICE_DISTANCE_SAMPLES = 2000


def _far_from(points_zyx: np.ndarray, other: np.ndarray, spacing_zyx: np.ndarray, reach_mm: float) -> float:
    """The median distance (mm) of ``points_zyx`` (N, 3) to the True voxels of ``other`` (z, y, x),
    looked for within ``reach_mm`` of the points' box (farther counts as ``reach_mm``)."""
    from scipy.spatial import cKDTree

    pad = np.ceil(reach_mm / spacing_zyx).astype(int)
    lo = np.maximum(points_zyx.min(axis=0) - pad, 0)
    hi = np.minimum(points_zyx.max(axis=0) + pad + 1, other.shape)
    near = np.argwhere(other[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]])
    if not len(near):
        return reach_mm
    d = cKDTree((near + lo) * spacing_zyx).query(points_zyx * spacing_zyx, distance_upper_bound=reach_mm)[0]
    return float(np.median(np.minimum(d, reach_mm)))


def _devices(body: sitk.Image, hu: sitk.Image, bone_surface_hu: int) -> sitk.Image | None:
    """The objects that are not the patient lying against the skin, as a 0/1 mask on ``body``'s grid
    (None when there is none).

    Every dense piece (:data:`DEVICE_MIN_HU`) of the body other than the skeleton (the largest) that
    touches the air around the body, holds no cortical bone (:data:`DEVICE_MAX_CORTEX_FRACTION`), is
    larger than :data:`DEVICE_MIN_MM3` and lies away from the skeleton (:data:`DEVICE_MIN_DISTANCE_MM`):
    the patient's dense tissue is bone, under skin, with its cortex; a holder's plate against an ear or a
    table top under the occiput is plastic at the body's surface. Their rim (:data:`DEVICE_RIM_MM`) goes
    with them.
    """
    dense = sitk.And(sitk.BinaryThreshold(hu, DEVICE_MIN_HU, HU_CEILING, 1, 0), sitk.Cast(body, sitk.sitkUInt8))
    cc = sitk.RelabelComponent(sitk.ConnectedComponent(dense, True), sortByObjectSize=True)
    stats = sitk.LabelShapeStatisticsImageFilter()
    stats.SetComputePerimeter(False)
    stats.Execute(cc)
    voxel_mm3 = float(np.prod(hu.GetSpacing()))
    cortex = _bone_per_piece(cc, hu, bone_surface_hu, None)  # metal too: a piece with a pin in it is kept
    lab = image_view_zyx(cc)
    inside = image_view_zyx(body)
    skeleton = lab == 1
    spacing = np.array(hu.GetSpacing())[::-1]
    found = []
    for c in stats.GetLabels():
        n = stats.GetNumberOfPixels(c)
        if c == 1 or n * voxel_mm3 < DEVICE_MIN_MM3:
            continue
        x0, y0, z0, sx, sy, sz = stats.GetBoundingBox(c)
        box = (slice(z0, z0 + sz), slice(y0, y0 + sy), slice(x0, x0 + sx))
        if cortex.GetSum(c) >= DEVICE_MAX_CORTEX_FRACTION * n:
            continue
        grown = tuple(slice(max(b.start - 1, 0), b.stop + 1) for b in box)
        if inside[grown].all():  # no air around it: inside the body
            continue
        pts = np.argwhere(lab[box] == c)[:: max(1, n // DEVICE_DISTANCE_SAMPLES)] + [b.start for b in box]
        if _far_from(pts, skeleton, spacing, 2 * DEVICE_MIN_DISTANCE_MM) < DEVICE_MIN_DISTANCE_MM:
            continue
        found.append((c, box))
    if not found:
        return None
    log.info(
        "soft tissue: removed %d object(s) at the skin that are not the patient (%s)",
        len(found),
        ", ".join(f"{stats.GetNumberOfPixels(c) * voxel_mm3 / 1000:.1f} cm3" for c, _ in found[:5]),
    )
    mask = np.zeros(lab.shape, np.uint8)
    for c, box in found:
        mask[box] |= (lab[box] == c).view(np.uint8)
    out = sitk.GetImageFromArray(mask)
    out.CopyInformation(body)
    return sitk.BinaryDilate(out, [max(1, round(DEVICE_RIM_MM / s)) for s in body.GetSpacing()])


def _cut_thin_bridges(
    mask: sitk.Image, cut_mm: float, hu: sitk.Image | None = None, bone_min_hu: int = 700, metal_min_hu: int = 3000
) -> sitk.Image:
    """Remove what hangs on the body only by bridges thinner than ~2 × ``cut_mm`` (table, head-rest).

    Partial volume fills narrow air gaps (a head-rest a few mm from the skin)
    just enough to join them to the body. The mask is opened at ~1.5 mm
    resolution: eroded by ``cut_mm``, the largest piece kept and grown back by
    twice that, and the full-resolution mask is cut to it. Cheap at any grid size.
    Given the CT (``hu``), the pieces cut off that are the patient (ears, a nose tip, a forehead
    in front of its sinus) are given back (:func:`_patient_pieces`).
    """
    if cut_mm <= 0:
        return mask
    f = cell_factors(mask.GetSpacing(), 1.5)
    # cells at least half body (0/100 in uint8: a quarter of float32's memory traffic; no cell of
    # < 100 voxels can average in [49.5, 50) whichever way the shrink rounds)
    small = sitk.BinaryThreshold(sitk.BinShrink(sitk.Cast(mask, sitk.sitkUInt8) * 100, f), 50, 255, 1, 0)
    r = cell_factors(small.GetSpacing(), cut_mm)
    from scipy.ndimage import binary_erosion

    # ITK's ball, by scipy (7x faster than sitk.BinaryErode; outside the grid counts as body, as there)
    er_zyx = binary_erosion(image_view_zyx(small), structure=itk_ball(r), border_value=1)
    if not er_zyx.any():
        return mask
    er = sitk.GetImageFromArray(er_zyx.view(np.uint8))
    er.CopyInformation(small)
    cores = sitk.RelabelComponent(sitk.ConnectedComponent(er, True), sortByObjectSize=True)
    c = sitk.GetArrayFromImage(cores)
    if c.max() <= 1:
        return mask  # nothing was hanging on a thin bridge
    from scipy.ndimage import distance_transform_edt

    sp = np.array(small.GetSpacing())[::-1]
    d_head = distance_transform_edt(c != 1, sampling=sp)
    d_other = distance_transform_edt(~(c > 1), sampling=sp)
    # voxels nearer the head's core than any other piece's, within the eroded depth of it
    allowed = (d_head <= 2.5 * cut_mm + sp.max()) & (d_head <= d_other)
    allowed_img = sitk.GetImageFromArray(allowed.astype(np.uint8))
    allowed_img.CopyInformation(small)
    allowed_img = sitk.Resample(allowed_img, mask, sitk.Transform(), sitk.sitkNearestNeighbor, 0, sitk.sitkUInt8)
    m8 = sitk.Cast(mask, sitk.sitkUInt8)
    cut = sitk.And(m8, allowed_img)
    if hu is None:
        return cut
    return sitk.Or(cut, _patient_pieces(sitk.And(m8, sitk.Not(cut)), hu, bone_min_hu, metal_min_hu))


def _roi(image: sitk.Image, box: tuple[slice, slice, slice]) -> sitk.Image:
    """The (z, y, x) index ``box`` of ``image``, in place in physical space (origin moved with it)."""
    index = [box[2].start, box[1].start, box[0].start]
    size = [box[2].stop - box[2].start, box[1].stop - box[1].start, box[0].stop - box[0].start]
    return sitk.RegionOfInterest(image, size, index)


def fill_body(mask: sitk.Image) -> sitk.Image:
    """Fill the internal air of a body mask (airway, sinuses, mouth), uint8 in and out.

    The airway leaves the field of view at the neck, so a plain 3D hole filling
    would not fill it: the first and last slices are closed (padded with body)
    before a single 3D fill, then the padding is removed. Air open to the
    outside elsewhere (nostrils, lip line, ear canals) stays outside, as it is.
    """
    pad = sitk.ConstantPad(sitk.Cast(mask, sitk.sitkUInt8), (0, 0, 1), (0, 0, 1), 1)
    filled = sitk.BinaryFillhole(pad, fullyConnected=False, foregroundValue=1)
    size = list(mask.GetSize())
    out = sitk.RegionOfInterest(filled, size, [0, 0, 1])
    out.CopyInformation(mask)
    return out


def fill_small_holes(
    mask: np.ndarray,
    voxel_mm3: float,
    max_volume_mm3: float,
    *,
    spacing_zyx_mm: tuple[float, float, float] | None = None,
    max_width_mm: float = 0.0,
) -> np.ndarray:
    """Fill the enclosed holes of a (z, y, x) bool mask: the face-connected background pieces that do
    not reach the mask's box, up to ``max_volume_mm3`` each (marrow, noise in cancellous bone) and,
    given the grid's spacing, of any volume when nowhere wider than ``max_width_mm`` (no cube of that
    side fits in them: the marrow spaces of trabecular bone join into networks of tens of cm3
    that are ~3 mm wide at most; sinuses and the cranial cavity are far wider).

    Works in the mask's bounding box only (one labelling of the background there).
    """
    box = bounding_box(mask, margin=1)
    if max_volume_mm3 <= 0 or box is None:
        return mask
    relabel = sitk.RelabelComponentImageFilter()  # its sizes: np.bincount of the labels costs 8x more
    background = sitk.GetImageFromArray((~mask[box]).astype(np.uint8))
    cc = relabel.Execute(sitk.ConnectedComponent(background, False))
    lab = image_view_zyx(cc)
    enclosed = np.ones(relabel.GetNumberOfObjects() + 1, bool)
    enclosed[0] = False  # the mask itself
    for face in (lab[0], lab[-1], lab[:, 0], lab[:, -1], lab[:, :, 0], lab[:, :, -1]):
        enclosed[np.unique(face)] = False  # open to the outside
    size_mm3 = np.array([0, *relabel.GetSizeOfObjectsInPixels()], float) * voxel_mm3
    hole = enclosed & (size_mm3 <= max_volume_mm3)
    big = enclosed & ~hole
    if big.any() and max_width_mm > 0 and spacing_zyx_mm is not None:
        thin = big & ~_fits_cube(lab, big, spacing_zyx_mm, max_width_mm)
        if thin.any():
            log.info(
                "bone: %d marrow network(s) of %.0f cm3 filled (enclosed, nowhere wider than %.1f mm)",
                int(thin.sum()),
                float(size_mm3[thin].sum()) / 1000.0,
                max_width_mm,
            )
        hole |= thin
    if not hole.any():
        return mask
    out = mask.copy()
    out[box] |= hole[lab]
    return out


def _fits_cube(
    lab: np.ndarray, candidates: np.ndarray, spacing_zyx_mm: tuple[float, float, float], side_mm: float
) -> np.ndarray:
    """(L,) True for the labels among ``candidates`` (L,) of the (z, y, x) label array ``lab`` whose
    piece holds a cube of about ``side_mm`` (its cells of ~1 mm wholly inside, eroded by half the side).

    On ~1 mm cells (a minimum over each cell, then a separable minimum filter): 0.4 s at 512^2 x 300
    where an ITK ball erosion of the full grid took 1.5-2.6 s. A cell wholly inside holds one piece
    only (its voxels are face-connected), so its first voxel's label names it.
    """
    from scipy.ndimage import minimum_filter

    inside = candidates[lab]
    box = bounding_box(inside, margin=0)
    if box is None:
        return np.zeros(len(candidates), bool)
    sub, lab_sub = inside[box], lab[box]
    f = cell_factors(spacing_zyx_mm, 1.0)  # (z, y, x) voxels per cell
    # the cell's mean of 0/100 (integer means round: 0/1 would call a 3/4-full cell full)
    cells_img = sitk.BinShrink(sitk.GetImageFromArray(sub.view(np.uint8) * np.uint8(100)), f[::-1])
    cells = sitk.GetArrayFromImage(cells_img) >= 100
    size = [2 * max(1, round(0.5 * side_mm / (s * k))) + 1 for s, k in zip(spacing_zyx_mm, f, strict=True)]
    core = minimum_filter(cells, size=size, mode="constant", cval=False)
    first = lab_sub[:: f[0], :: f[1], :: f[2]][: cells.shape[0], : cells.shape[1], : cells.shape[2]]
    return np.bincount(first[core], minlength=len(candidates)) > 0


def keep_pieces(mask: np.ndarray, min_fraction: float) -> tuple[np.ndarray, int, int]:
    """Keep the (fully connected) pieces of a (z, y, x) bool mask of at least ``min_fraction`` of the
    largest: (mask, kept, dropped)."""
    relabel = sitk.RelabelComponentImageFilter()
    relabel.SortByObjectSizeOn()
    cc = relabel.Execute(sitk.ConnectedComponent(sitk.GetImageFromArray(mask.astype(np.uint8)), True))
    sizes = list(relabel.GetSizeOfObjectsInPixels())
    if not sizes:
        return mask, 0, 0
    keep = [i + 1 for i, s in enumerate(sizes) if s >= min_fraction * sizes[0]]
    lab = image_view_zyx(cc)  # relabelled by size: the kept ones are 1..k
    return (lab >= 1) & (lab <= max(keep)), len(keep), len(sizes) - len(keep)


def _no_bone(params: SegmentParams) -> InputError:
    return InputError(
        None,
        f"no bone (>= {params.bone_min_hu} HU) inside the head.",
        "Check that the series is a head CT in HU, or lower stages.segment_ct.bone_min_hu.",
    )


def noise_sigma_hu(img: sitk.Image) -> float:
    """Robust σ of the HU in clear air (below −900 HU), by the median absolute deviation."""
    a = image_view_zyx(img)
    sample = a[::4, ::4, ::4]  # 1 in 64 voxels: ~10^6 at 512 x 512 x 300, plenty for a median
    air = sample[sample < -900].astype(np.float64)
    if air.size < 1000:
        return 0.0
    return float(1.4826 * np.median(np.abs(air - np.median(air))))


def _np(img: sitk.Image) -> np.ndarray:
    return sitk.GetArrayFromImage(img)


def _img(a: np.ndarray, ref: sitk.Image) -> sitk.Image:
    out = sitk.GetImageFromArray(a)
    out.CopyInformation(ref)
    return out


def _metal_zone(metal: np.ndarray, img: sitk.Image, radius_mm: float) -> np.ndarray:
    """Voxels within ``radius_mm`` in-plane of metal in the same slice (±1 slice): where streaks fall."""
    from scipy.ndimage import distance_transform_edt

    zone = np.zeros(metal.shape, metal.dtype)  # np.zeros, not zeros_like: calloc, no pass over the volume
    sx, sy, _ = img.GetSpacing()
    for k in np.nonzero(metal.any(axis=(1, 2)))[0]:
        d = distance_transform_edt(~metal[k], sampling=(sy, sx))
        for kk in range(max(0, k - 1), min(len(metal), k + 2)):
            zone[kk] |= d <= radius_mm
    return zone


#: HU of enamel (2500-3000 HU: its lower end) and of soft tissue (muscle, skin: ~40 HU); a tooth's
#: rim voxel facing soft tissue is tooth when it reaches their mid-point (the 50 % rule)
ENAMEL_HU = 2500
SOFT_TISSUE_HU = 40
ENAMEL_SOFT_MID_HU = 0.5 * (ENAMEL_HU + SOFT_TISSUE_HU)
#: voxels of margin round the boxes the work is cropped to (the head, its bone, the teeth): background
#: all round, so that the filters see a mask's border as they would on the full grid
BOX_MARGIN_VOXELS = 2


def _teeth_mask(a: np.ndarray, bone: np.ndarray, p: SegmentParams) -> np.ndarray:
    """Teeth by the 50 % rule: enamel cores (≥ ``enamel_min_hu``, near the enamel/cortex mid-point)
    plus their rim voxels that reach the enamel/soft-tissue mid-point where they face soft tissue.

    Parameters
    ----------
    a : (z, y, x) int ndarray
        The CT in HU (the head's box).
    bone : (z, y, x) bool ndarray
        The bone mask on the same grid.
    p : SegmentParams
        ``enamel_min_hu``: the cores; ``bone_min_hu``: a neighbour below it is soft tissue.

    Returns
    -------
    (z, y, x) bool ndarray
        The teeth, upper and lower together.
    """
    from scipy.ndimage import binary_dilation, minimum_filter

    out = np.zeros(bone.shape, bone.dtype)
    box = bounding_box((a >= p.enamel_min_hu) & bone, margin=BOX_MARGIN_VOXELS)
    if box is None:
        return out
    ab, bb = a[box], bone[box]
    core = (ab >= p.enamel_min_hu) & bb
    rim = binary_dilation(core, iterations=1) & ~core & bb
    # facing soft tissue: the voxel or one of its 26 neighbours is below the bone threshold
    faces_soft = minimum_filter(ab, size=3) < p.bone_min_hu
    rim &= faces_soft & (ab >= ENAMEL_SOFT_MID_HU)
    out[box] = core | rim
    return out


def _split_arches(teeth: np.ndarray, a: np.ndarray, img: sitk.Image) -> tuple[np.ndarray, np.ndarray]:
    """Upper and lower teeth, split by the occlusal plane fitted through the contacts.

    In every (x, y) column that crosses two crowns, HU dips where they meet;
    a plane z = c0 + c1 x + c2 y (index space) is fitted by least squares, twice
    with outliers dropped, through those dips, and teeth voxels above it are upper
    (above = toward the patient's head, whatever the slice order).
    """
    up = np.zeros(teeth.shape, teeth.dtype)
    low = np.zeros(teeth.shape, teeth.dtype)
    box = bounding_box(teeth, margin=1)
    if box is None:
        return up, low
    t = teeth[box]
    h = a[box].astype(np.float32)  # all voxels of the column: the gap between crowns too
    has = t.any(axis=0)
    z_lo = np.where(has, np.argmax(t, axis=0), 0)
    z_hi = np.where(has, t.shape[0] - 1 - np.argmax(t[::-1], axis=0), 0)
    nz = t.shape[0]
    zidx = np.arange(nz)[:, None, None]
    inner = (zidx > z_lo) & (zidx < z_hi)
    hi_inner = np.where(inner, h, np.inf)
    k = np.argmin(hi_inner, axis=0)
    dip = np.take_along_axis(hi_inner, k[None], 0)[0]
    ht = np.where(t, h, -np.inf)  # crown maxima on either side of the dip
    below = np.where(zidx < k, ht, -np.inf).max(axis=0)
    above = np.where(zidx > k, ht, -np.inf).max(axis=0)
    ok = has & ((z_hi - z_lo) >= 3) & np.isfinite(dip) & (dip < 0.9 * np.minimum(below, above))
    yy, xx = np.nonzero(ok)
    zz_t, yy_t, xx_t = np.nonzero(t)
    if len(yy) >= 6:
        d = np.column_stack([xx, yy, k[ok]]).astype(float)
        A = np.column_stack([np.ones(len(d)), d[:, 0], d[:, 1]])
        keep = np.ones(len(d), bool)
        for _ in range(2):
            c, *_ = np.linalg.lstsq(A[keep], d[keep, 2], rcond=None)
            r = np.abs(A @ c - d[:, 2])
            keep = r <= max(1.0, 2.5 * np.median(r[keep]))
        z_plane = c[0] + c[1] * xx_t + c[2] * yy_t
    else:
        # no contacts: split at the middle of the widest gap in the teeth's height distribution
        hist = np.bincount(zz_t)
        gaps = np.nonzero(hist == 0)[0]
        z_plane = np.full(len(zz_t), gaps[len(gaps) // 2] if len(gaps) else np.median(zz_t))
    sign = np.sign(np.array(img.GetDirection()).reshape(3, 3)[2, 2]) or 1.0
    is_up = (zz_t - z_plane) * sign > 0
    z0, y0, x0 = box[0].start, box[1].start, box[2].start
    up[zz_t[is_up] + z0, yy_t[is_up] + y0, xx_t[is_up] + x0] = True
    low[zz_t[~is_up] + z0, yy_t[~is_up] + y0, xx_t[~is_up] + x0] = True
    return up, low


#: with teeth, the lower skull the mandible is looked for in reaches this far above the crowns: the
#: condyles and their joint spaces lie within it
MANDIBLE_REACH_ABOVE_TEETH_MM = 65.0
#: without teeth, the mandible is looked for up to this far above the lowest large bone (its lower
#: border): menton to the top of the glenoid fossa is ~95 mm on the phantom, ~105 mm scaled by 1.1
TOOTHLESS_REACH_MM = 120.0
#: voxels of margin round the lower skull's bone: background all round the working cells' bone
MANDIBLE_BOX_MARGIN_VOXELS = 3
#: the side of the working cells the mandible is separated on (mm); a cell is bone when at least half
#: its voxels are
MANDIBLE_CELL_MM = 1.0
#: the erosion radii tried, in working cells, smallest first: they open the 1-3 mm joint spaces and
#: occlusal contacts; the first radius at which a mandible separates is used
MANDIBLE_EROSION_RADII = (1, 2, 3)
#: of the eroded pieces, the largest is the skull; the next this many, each of at least
#: MANDIBLE_MIN_PIECE_FRACTION of the skull's cells, may be the mandible
MANDIBLE_MAX_CANDIDATES = 5
MANDIBLE_MIN_PIECE_FRACTION = 0.02
#: a mandible's core is wider than this from left to right (its arch spans its angles, ~90 mm);
#: narrower loose pieces (bits of the skull base, noise) are not
MANDIBLE_MIN_WIDTH_MM = 50.0
#: a candidate's shape (without teeth, :func:`_mandible_shaped`) is judged on up to about this many of
#: its cells' centres
MANDIBLE_SHAPE_POINTS = 20000
#: the watershed floods only through working cells within this many cells of bone (the joint spaces
#: and the contacts between teeth); those farther away are a marker of their own
WATERSHED_BONE_REACH_CELLS = 2
#: the watershed's markers: the skull's side, the mandible's side, the cells far from bone
_SEED_SKULL, _SEED_MANDIBLE, _SEED_FAR = 1, 2, 3
#: the eroded pieces are numbered by size: the largest, the skull, is 1
_SKULL_PIECE = 1


def _z_sign(img: sitk.Image) -> float:
    """+1 when the slice index grows toward the patient's head (LPS +z), -1 when it grows toward the feet."""
    return np.sign(np.array(img.GetDirection()).reshape(3, 3)[2, 2]) or 1.0


class _Cells:
    """The working grid of about ``cell_mm`` cells over a (z, y, x) box of voxels.

    Parameters
    ----------
    shape : tuple of 3 int
        The box's shape in voxels, (z, y, x).
    spacing_zyx_mm : sequence of 3 float
        The voxel spacing (mm), (z, y, x) order.
    cell_mm : float
        The cells' side (mm); each holds whole voxels (:func:`stages.ct.arrays.cell_factors`).

    Attributes
    ----------
    f : list of 3 int
        Voxels per cell, (z, y, x).
    voxels : int
        Voxels per cell.
    shape : tuple of 3 int
        The grid's shape in cells, (z, y, x); the box's trailing voxels are in cells of their own,
        padded.
    spacing_mm : (3,) float ndarray
        The cells' side per axis (mm), (z, y, x).
    """

    def __init__(self, shape: tuple[int, ...], spacing_zyx_mm: tuple[float, ...], cell_mm: float) -> None:
        self.fine_shape = tuple(shape)
        self.f = cell_factors(spacing_zyx_mm, cell_mm)
        self.voxels = int(np.prod(self.f))
        self.shape = tuple(-(-n // k) for n, k in zip(shape, self.f, strict=True))
        self._pad = [(0, s * k - n) for s, k, n in zip(self.shape, self.f, shape, strict=True)]
        self.spacing_mm = np.array(spacing_zyx_mm) * self.f

    def pooled(self, a: np.ndarray, mode: str = "constant") -> np.ndarray:
        """Integer sums of a (z, y, x) box array over each cell (a float mean costs 3x more); the last
        cells padded by ``mode`` (``np.pad``: zeros, or ``"edge"``)."""
        padded = np.pad(a, self._pad, mode=mode) if any(p for _, p in self._pad) else a
        return block_sums(padded, self.f)

    def touched(self, mask: np.ndarray) -> np.ndarray:
        """Cells holding any voxel of a small (z, y, x) box mask (teeth), from its voxels' indices."""
        hit = np.zeros(self.shape, bool)
        hit[tuple(i // k for i, k in zip(np.nonzero(mask), self.f, strict=True))] = True
        return hit

    def to_voxels(self, cells: np.ndarray) -> np.ndarray:
        """A cell mask back on the box's voxels: each voxel takes its cell's value (one gather)."""
        return cells[np.ix_(*(np.arange(n) // k for n, k in zip(self.fine_shape, self.f, strict=True)))]

    def lps(
        self, img: sitk.Image, box: tuple[slice, ...], cells_zyx: tuple[np.ndarray, ...], *, centre: bool = False
    ) -> np.ndarray:
        """LPS points (mm, (N, 3) in (x, y, z) order) of cells given by their (z, y, x) indices: their
        first voxel's, or with ``centre`` their middle voxel's, on ``img``'s grid (``box`` places them)."""
        return index_to_lps_axes(
            img,
            *(w * k + b.start + (k // 2 if centre else 0) for w, k, b in zip(cells_zyx, self.f, box, strict=True)),
        )


def _mandible_slab(
    hu: sitk.Image, bone: np.ndarray, t_up: np.ndarray, t_low: np.ndarray, sign: float, toothless: bool
) -> slice | None:
    """The slices of the lower skull, where the mandible is looked for.

    Parameters
    ----------
    hu : sitk.Image
        The CT (the head's box): its spacing and slice direction.
    bone, t_up, t_low : (z, y, x) bool ndarray
        Bone, upper and lower teeth.
    sign : float
        :func:`_z_sign` of ``hu``.
    toothless : bool
        No dentition: the slab reaches ``TOOTHLESS_REACH_MM`` above the lowest large bone, else
        ``MANDIBLE_REACH_ABOVE_TEETH_MM`` above the teeth.

    Returns
    -------
    slice or None
        Slice indices (z) from the bottom of the grid up to the slab's top; None with teeth expected
        and none found.
    """
    if toothless:
        z_low = _lowest_large_bone(bone, sign)
        reach = int(np.ceil(TOOTHLESS_REACH_MM / hu.GetSpacing()[2]))
        z_top = z_low + reach if sign > 0 else z_low - reach
    else:
        z_teeth = np.nonzero(t_up.any(axis=(1, 2)) | t_low.any(axis=(1, 2)))[0]
        if not len(z_teeth):  # the caller has a dentition (segment_ct's min_teeth_mm3)
            return None
        reach = int(np.ceil(MANDIBLE_REACH_ABOVE_TEETH_MM / hu.GetSpacing()[2]))
        z_top = z_teeth.max() + reach if sign > 0 else z_teeth.min() - reach
    return slice(0, min(len(bone), z_top + 1)) if sign > 0 else slice(max(0, z_top), len(bone))


def _lower_skull_box(
    bone: np.ndarray, t_up: np.ndarray, t_low: np.ndarray, zsel: slice
) -> tuple[slice, slice, slice] | None:
    """The (z, y, x) index box of the bone without its teeth in the slices ``zsel``, grown by
    ``MANDIBLE_BOX_MARGIN_VOXELS`` within those slices; None without such bone.

    Parameters
    ----------
    bone, t_up, t_low : (z, y, x) bool ndarray
        Bone, upper and lower teeth.
    zsel : slice
        The lower skull's slices (:func:`_mandible_slab`).

    Returns
    -------
    tuple of 3 slice or None
        The box, (z, y, x).
    """
    outer = bounding_box(bone[zsel], margin=0)
    if outer is None:
        return None
    outer = (slice(outer[0].start + zsel.start, outer[0].stop + zsel.start), outer[1], outer[2])
    inner = bounding_box(bone[outer] & ~t_up[outer] & ~t_low[outer], margin=0)  # the skull without its teeth
    if inner is None:
        return None
    m = MANDIBLE_BOX_MARGIN_VOXELS
    lim = ((zsel.start, zsel.stop), (0, bone.shape[1]), (0, bone.shape[2]))
    return tuple(
        slice(max(lo, o.start + i.start - m), min(hi, o.start + i.stop + m))
        for o, i, (lo, hi) in zip(outer, inner, lim, strict=True)
    )


def _eroded_pieces(half_bone: np.ndarray, radius: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The working cells' bone eroded by ``radius`` cells, and its face-connected pieces.

    Parameters
    ----------
    half_bone : (z, y, x) bool ndarray
        The working cells at least half bone.
    radius : int
        Erosion radius (cells; scipy's cross iterated).

    Returns
    -------
    eroded : (z, y, x) bool ndarray
        The eroded cells.
    pieces : (z, y, x) int ndarray
        Their pieces numbered by size (1: the largest; 0: not bone).
    sizes : (n,) int ndarray
        The pieces' sizes in cells, largest first.
    """
    from scipy.ndimage import binary_erosion

    eroded = binary_erosion(half_bone, iterations=radius)
    # numbered by size with their sizes in one C++ pass (scipy's label and a bincount of its labels
    # took 3x longer)
    rc = sitk.RelabelComponentImageFilter()
    pieces = sitk.GetArrayFromImage(
        rc.Execute(sitk.ConnectedComponent(sitk.GetImageFromArray(eroded.view(np.uint8)), False))
    )
    return eroded, pieces, np.array(rc.GetSizeOfObjectsInPixels())


def _mandible_piece(
    eroded: np.ndarray,
    pieces: np.ndarray,
    sizes: np.ndarray,
    cells: _Cells,
    hu: sitk.Image,
    box: tuple[slice, ...],
    sign: float,
    toothless: bool,
) -> int | None:
    """Which eroded piece is the mandible's core: the largest of the candidates (the largest pieces
    after the skull, see ``MANDIBLE_MAX_CANDIDATES``) wider than ``MANDIBLE_MIN_WIDTH_MM`` whose mean
    height is at most the eroded bone's median (it hangs low); ``toothless``, it must also be shaped
    as a mandible (:func:`_mandible_shaped`).

    Parameters
    ----------
    eroded, pieces, sizes
        :func:`_eroded_pieces`' result, on ``cells``.
    cells : _Cells
        The working grid over ``box``.
    hu : sitk.Image
        The CT (the head's box): the geometry of ``box``.
    box : tuple of 3 slice
        The lower skull's (z, y, x) box of ``hu``'s voxels.
    sign : float
        :func:`_z_sign` of ``hu``.
    toothless : bool
        No dentition: the shape decides too.

    Returns
    -------
    int or None
        The piece's number in ``pieces``; None when no piece qualifies.
    """
    z_median = np.median(np.nonzero(eroded)[0]) * sign
    skull_bottom_z: float | None = None  # the skull piece's lowest point (LPS z, mm), for a toothless test
    cand = []
    for c in range(_SKULL_PIECE + 1, min(len(sizes), _SKULL_PIECE + MANDIBLE_MAX_CANDIDATES) + 1):
        if sizes[c - 1] < MANDIBLE_MIN_PIECE_FRACTION * sizes[_SKULL_PIECE - 1]:
            break
        where = np.nonzero(pieces == c)
        width_mm = (where[2].max() - where[2].min()) * cells.spacing_mm[2]
        if width_mm <= MANDIBLE_MIN_WIDTH_MM or where[0].mean() * sign > z_median:
            continue
        if toothless:
            if skull_bottom_z is None:
                skull_bottom_z = float(cells.lps(hu, box, np.nonzero(pieces == _SKULL_PIECE))[:, 2].min())
            step = max(1, len(where[0]) // MANDIBLE_SHAPE_POINTS)
            if not _mandible_shaped(cells.lps(hu, box, tuple(w[::step] for w in where), centre=True), skull_bottom_z):
                continue
        cand.append((sizes[c - 1], c))
    return max(cand)[1] if cand else None


def _mandible_side(
    hu: sitk.Image,
    box: tuple[slice, ...],
    cells: _Cells,
    pieces: np.ndarray,
    mand: int,
    bone_count: np.ndarray,
    t_up: np.ndarray,
    t_low: np.ndarray,
) -> np.ndarray:
    """The working cells on the mandible's side of the cut: a marker watershed on -HU from the mandible's
    core with the lower teeth against the rest of the skull with the upper teeth, so the cut runs
    through the middle of the joint spaces and the contacts.

    Parameters
    ----------
    hu : sitk.Image
        The CT (the head's box), in HU.
    box : tuple of 3 slice
        The lower skull's (z, y, x) box of ``hu``'s voxels.
    cells : _Cells
        The working grid over ``box``.
    pieces : (z, y, x) int ndarray
        The eroded pieces (:func:`_eroded_pieces`), on ``cells``.
    mand : int
        The mandible's core among them.
    bone_count : (z, y, x) int ndarray
        Bone voxels per cell.
    t_up, t_low : (z, y, x) bool ndarray
        The upper and lower teeth in ``box``.

    Returns
    -------
    (z, y, x) bool ndarray
        On ``cells``: the mandible's side.
    """
    upt, lowt = cells.touched(t_up), cells.touched(t_low)
    seeds = np.zeros(pieces.shape, np.uint8)
    seeds[(pieces > 0) & (pieces != mand)] = _SEED_SKULL  # small pieces (hyoid, vertebrae) with it
    seeds[upt] = _SEED_SKULL
    seeds[pieces == mand] = _SEED_MANDIBLE
    seeds[lowt] = _SEED_MANDIBLE
    # pieces the erosion cut off (a condyle whose neck eroded away) are not seeds: the watershed gives
    # them to the side they are joined to through bone (the neck) rather than through the joint space,
    # whose HU is lower
    small_pieces = (pieces > 0) & (pieces != mand) & (pieces != _SKULL_PIECE)
    seeds[small_pieces & ~upt] = 0
    return _flooded_side(hu, box, cells, seeds, bone_count)


def _flooded_side(
    hu: sitk.Image, box: tuple[slice, ...], cells: _Cells, seeds: np.ndarray, bone_count: np.ndarray
) -> np.ndarray:
    """The working cells the mandible's seeds win: a marker watershed on -HU from the seeds
    (``_SEED_SKULL``, ``_SEED_MANDIBLE``; 0 elsewhere, changed in place), so the cut between them runs
    through the lowest HU, the middle of the joint spaces and the contacts.

    Parameters
    ----------
    hu : sitk.Image
        The CT (the head's box), in HU.
    box : tuple of 3 slice
        The lower skull's (z, y, x) box of ``hu``'s voxels.
    cells : _Cells
        The working grid over ``box``.
    seeds : (z, y, x) uint8 ndarray
        The markers on ``cells``.
    bone_count : (z, y, x) int ndarray
        Bone voxels per cell.

    Returns
    -------
    (z, y, x) bool ndarray
        On ``cells``: the mandible's side.
    """
    # cells far from bone are a marker of their own, so the flood runs only through bone and the
    # spaces between (joints, contacts): ~3x faster, the same split
    near = sitk.BinaryDilate(
        sitk.GetImageFromArray((bone_count > 0).astype(np.uint8)), [WATERSHED_BONE_REACH_CELLS] * 3
    )
    seeds[(image_view_zyx(near) == 0) & (seeds == 0)] = _SEED_FAR
    hu_cells = cells.pooled(image_view_zyx(hu)[box], "edge").astype(np.float32) / float(cells.voxels)
    feature = sitk.GetImageFromArray(-hu_cells)
    markers = sitk.GetImageFromArray(seeds)
    ws = sitk.MorphologicalWatershedFromMarkers(feature, markers, markWatershedLine=False, fullyConnected=False)
    return sitk.GetArrayFromImage(ws) == _SEED_MANDIBLE


class _LowerSkull(NamedTuple):
    """The lower skull, where the mandible is looked for, on working cells of ~``MANDIBLE_CELL_MM``.

    ``sign``: :func:`_z_sign`; ``box``: its (z, y, x) voxel box (:func:`_lower_skull_box`); ``sub``: the
    bone there without the teeth; ``cells``: the working grid over ``box``; ``bone_count``: bone voxels
    per cell; ``half_bone``: the cells at least half bone.
    """

    sign: float
    box: tuple[slice, ...]
    sub: np.ndarray
    cells: _Cells
    bone_count: np.ndarray
    half_bone: np.ndarray

    @staticmethod
    def of(
        hu: sitk.Image, bone: np.ndarray, t_up: np.ndarray, t_low: np.ndarray, toothless: bool
    ) -> _LowerSkull | None:
        """The lower skull of a CT (None without bone there); arguments as :func:`_separate_mandible`'s."""
        sign = _z_sign(hu)
        zsel = _mandible_slab(hu, bone, t_up, t_low, sign, toothless)
        box = None if zsel is None else _lower_skull_box(bone, t_up, t_low, zsel)
        if box is None:
            return None
        sub = bone[box] & ~t_up[box] & ~t_low[box]
        cells = _Cells(sub.shape, hu.GetSpacing()[::-1], MANDIBLE_CELL_MM)
        bone_count = cells.pooled(sub)
        return _LowerSkull(sign, box, sub, cells, bone_count, 2 * bone_count >= cells.voxels)


def _separate_mandible(
    hu: sitk.Image, bone: np.ndarray, t_up: np.ndarray, t_low: np.ndarray, *, toothless: bool = False
) -> tuple[np.ndarray, int]:
    """Mandible mask: the large bone piece below the skull once thin bridges are opened.

    Works on the lower part of the skull (up to ``MANDIBLE_REACH_ABOVE_TEETH_MM`` above the teeth) on
    cells of ~``MANDIBLE_CELL_MM``: the bone mask (teeth removed) is eroded with a growing radius
    (``MANDIBLE_EROSION_RADII``) until a piece wider than ``MANDIBLE_MIN_WIDTH_MM`` separates below
    the skull; every bone voxel then goes to the nearer of the two cores (the lower teeth count as
    mandible, the upper as skull), so the cut runs through the middle of the joint space.
    ``toothless`` (no dentition): up to ``TOOTHLESS_REACH_MM`` above the lowest large bone, and the
    piece must also be shaped as a mandible (:func:`_mandible_shaped`): without teeth nothing else
    tells it from a piece of the vault.

    Parameters
    ----------
    hu : sitk.Image
        The CT in HU (the head's box; denoised if the scan was), LPS mm.
    bone : (z, y, x) bool ndarray
        The bone mask on ``hu``'s grid.
    t_up, t_low : (z, y, x) bool ndarray
        The upper and lower teeth (empty without a dentition).
    toothless : bool, optional
        No dentition: find the mandible by its shape.

    Returns
    -------
    mandible : (z, y, x) bool ndarray
        On ``hu``'s grid; empty when none separated.
    radius : int
        The erosion radius in working cells (0: none separated).
    """
    out = np.zeros(bone.shape, bone.dtype)
    if not bone.any():
        return out, 0
    low = _LowerSkull.of(hu, bone, t_up, t_low, toothless)
    if low is None:
        return out, 0
    sign, box, sub, cells, bone_count, half_bone = low
    for r in MANDIBLE_EROSION_RADII:
        eroded, pieces, sizes = _eroded_pieces(half_bone, r)
        if len(sizes) < 2:
            continue
        mand = _mandible_piece(eroded, pieces, sizes, cells, hu, box, sign, toothless)
        if mand is None:
            continue
        side = _mandible_side(hu, box, cells, pieces, mand, bone_count, t_up[box], t_low[box])
        full = cells.to_voxels(side)
        out[box] = np.logical_and(full, sub, out=full)
        return out, r
    return out, 0


#: when the field of view cuts the mandible's body, its two rami reach the lowest slices: the bone there
#: within this of the field of view's edge (mm) is looked at
RAMI_CUT_SLAB_MM = 6.0
#: a ramus lies at least this far from the midline (mm; the dental arch, the palate and the spine lie
#: within ~30 mm of it, the rami at 40-50 mm)
RAMI_MIN_LATERAL_MM = 33.0
#: the two rami mirror each other: their centres differ by at most this front-to-back (mm)
RAMI_MAX_ASYMMETRY_MM = 15.0
#: and each holds at least this much bone in the slab (mm3; a styloid process or a bone fragment less)
RAMI_MIN_MM3 = 150.0
#: the skull's seeds: the lower box's slices above this fraction of its height (the box reaches 65 mm
#: above the teeth, the condyles ~45 mm: its top 15 % is skull); the watershed gives the rest to the side
#: it floods from through bone, so the cut falls at the lowest HU between, the joint spaces
SKULL_BASE_FRACTION = 0.85


def _rami_at_the_cut(hu: sitk.Image, bone: np.ndarray, t_up: np.ndarray, t_low: np.ndarray) -> np.ndarray:
    """The mandible of a field of view that cuts it below the teeth: its two rami where they leave the
    field of view seed the mandible, the skull base, the upper teeth and the bone by the midline there
    (the palate, the spine) the skull, and the marker watershed on -HU (:func:`_flooded_side`) cuts
    between them where the image shows it (the joint spaces, the coronoid's gap under the zygomatic arch).

    Parameters
    ----------
    hu : sitk.Image
        The CT in HU (the head's box), LPS mm.
    bone, t_up, t_low : (z, y, x) bool ndarray
        Bone and the upper and lower teeth on ``hu``'s grid (a dentition: the rule runs with one).

    Returns
    -------
    (z, y, x) bool ndarray
        The mandible on ``hu``'s grid; empty when the lowest slices hold no pair of rami.
    """
    out = np.zeros(bone.shape, bool)
    low = _LowerSkull.of(hu, bone, t_up, t_low, toothless=False)
    if low is None:
        return out
    sign, box, sub, cells, bone_count, half_bone = low
    n_slab = max(1, round(RAMI_CUT_SLAB_MM / cells.spacing_mm[0]))
    bottom = slice(0, n_slab) if sign > 0 else slice(half_bone.shape[0] - n_slab, half_bone.shape[0])
    edge = 0 if sign > 0 else len(bone) - 1
    if not bone[edge].any() or (box[0].start > 0 if sign > 0 else box[0].stop < len(bone)):
        return out  # the bone does not leave the field of view at the bottom
    slab = np.zeros_like(half_bone)
    slab[bottom] = half_bone[bottom]
    rc = sitk.RelabelComponentImageFilter()
    pieces = sitk.GetArrayFromImage(
        rc.Execute(sitk.ConnectedComponent(sitk.GetImageFromArray(slab.view(np.uint8)), True))
    )
    sizes_mm3 = np.array(rc.GetSizeOfObjectsInPixels(), float) * float(np.prod(cells.spacing_mm))
    if not len(sizes_mm3):
        return out
    # the midline: the middle of the skull's extent across, above the slab (the vault, the face)
    xs = np.nonzero(half_bone.any(axis=(0, 1)))[0]
    mid_x = 0.5 * (xs.min() + xs.max())
    lps_mid = cells.lps(hu, box, (np.array([0]), np.array([0]), np.array([round(mid_x)])), centre=True)[0]
    sides: dict[int, tuple[float, int, np.ndarray]] = {}
    medial = np.zeros_like(slab)
    for k, size in enumerate(sizes_mm3, start=1):
        where = np.nonzero(pieces == k)
        c = cells.lps(hu, box, tuple(np.array([round(float(w.mean()))]) for w in where), centre=True)[0]
        lateral = float(c[0] - lps_mid[0])  # LPS x: the patient's left
        if abs(lateral) < RAMI_MIN_LATERAL_MM:
            medial |= pieces == k
            continue
        side = 1 if lateral > 0 else -1
        if size >= RAMI_MIN_MM3 and (side not in sides or size > sides[side][0]):
            sides[side] = (float(size), k, c)
    if len(sides) < 2 or abs(sides[1][2][1] - sides[-1][2][1]) > RAMI_MAX_ASYMMETRY_MM:
        return out
    seeds = np.zeros(bone_count.shape, np.uint8)
    n_base = round(SKULL_BASE_FRACTION * seeds.shape[0])
    top = slice(n_base, None) if sign > 0 else slice(0, seeds.shape[0] - n_base)
    seeds[top][half_bone[top]] = _SEED_SKULL
    seeds[medial] = _SEED_SKULL
    seeds[cells.touched(t_up[box])] = _SEED_SKULL
    seeds[(pieces == sides[1][1]) | (pieces == sides[-1][1])] = _SEED_MANDIBLE
    seeds[cells.touched(t_low[box])] = _SEED_MANDIBLE
    side = _flooded_side(hu, box, cells, seeds, bone_count)
    full = cells.to_voxels(side)
    out[box] = np.logical_and(full, sub, out=full)
    return out


def _lowest_large_bone(bone: np.ndarray, sign: float) -> int:
    """The lowest slice index of the bone pieces with >= 5 % of the largest's voxels (the skull, the
    mandible if already apart; not the vertebrae or the hyoid below it), on a 2x subsampled mask."""
    sub = np.ascontiguousarray(bone[::2, ::2, ::2]).view(np.uint8)
    rc = sitk.RelabelComponentImageFilter()
    lab = sitk.GetArrayFromImage(rc.Execute(sitk.ConnectedComponent(sitk.GetImageFromArray(sub), True)))
    sizes = np.array(rc.GetSizeOfObjectsInPixels())
    if not len(sizes):
        return 0
    big = np.flatnonzero(sizes >= 0.05 * sizes[0]) + 1
    z = np.nonzero(np.isin(lab, big).any(axis=(1, 2)))[0] * 2
    return int(z.min() if sign > 0 else z.max())


def _mandible_shaped(points_lps: np.ndarray, skull_bottom_z: float) -> bool:
    """Whether a bone piece (its voxels' LPS points (N, 3)) is shaped as a mandible: it hangs >= 15 mm
    below the rest of the skull, and seen from above it is a horseshoe open to the back — its centre
    is not bone, it covers at most 85 % of the directions around that centre (a ring of the vault: all;
    the phantom's mandible 78 %, a 270-degree arc 83 %, the real brain-only CT's lower vault 92 %), and
    the directions it leaves open point posterior (+y in LPS; a frontal arc's too, but that does not
    hang below the skull)."""
    if points_lps[:, 2].min() > skull_bottom_z - 15.0:
        return False
    xy = points_lps[:, :2]
    cells = np.unique(np.floor(xy / 2.0).astype(np.int64), axis=0)  # 2 mm occupancy seen from above
    centre = cells.mean(axis=0)
    if (np.abs(cells - np.floor(centre)).max(axis=1) <= 1).any():
        return False
    ang = np.arctan2(cells[:, 1] - centre[1], cells[:, 0] - centre[0])
    bins = np.zeros(36, bool)
    bins[((ang + np.pi) / (2 * np.pi) * 36).astype(int) % 36] = True
    if bins.mean() > 0.85:
        return False
    open_ang = (np.flatnonzero(~bins) + 0.5) / 36 * 2 * np.pi - np.pi
    gap = np.array([np.cos(open_ang).mean(), np.sin(open_ang).mean()])
    return bool(gap[1] > 0.7 * np.linalg.norm(gap))


#: the upper dentition's reach: its (z, y, x) box, up to 4000 LPS points (N, 3), its occlusal level (z, mm)
#: and the tuberosity's depth (y, mm) — from the crowns, or from the ridge of a jaw without teeth
Reach = tuple[tuple[slice, slice, slice], np.ndarray, float, float]


def _upper_teeth_reach(teeth_up: np.ndarray, img: sitk.Image) -> Reach | None:
    """The upper crowns' (z, y, x) box, up to 4000 of their LPS points (N, 3), their occlusal level
    (lowest z, mm) and the tuberosity's depth (the last molar's back + 10 mm, y); None without them."""
    tb = bounding_box(teeth_up, margin=0)
    if tb is None:
        return None
    idx = np.argwhere(teeth_up[tb]) + [s.start for s in tb]  # (z, y, x)
    pts = index_to_lps(img, idx[:: max(1, len(idx) // 4000), ::-1].astype(float))
    return tb, pts, float(pts[:, 2].min()), float(pts[:, 1].max()) + 10.0


def _neck_bones(skull: np.ndarray, mand: np.ndarray, reach: Reach | None, img: sitk.Image) -> np.ndarray:
    """The cervical vertebrae and the hyoid: skull-bone pieces apart from the skull's largest piece
    that lie behind the upper dentition's ``reach`` and 15 mm below the condyles' tops (the atlas, the
    axis), or wholly 25 mm below its occlusal level (C3 and lower, the hyoid).

    A real head CT shows them (the phantom's ``neck`` variant too); as 'cranium' they bent its
    Dice and surface. A piece joined to the skull (the atlas fused by partial volume on a coarse
    grid) stays cranium; a loose piece of the maxilla or a zygomatic arch (in front of, or above,
    those limits) too.
    """
    out = np.zeros(skull.shape, bool)
    mb, sb = bounding_box(mand, margin=0), bounding_box(skull, margin=1)
    if reach is None or mb is None or sb is None:
        return out
    rc = sitk.RelabelComponentImageFilter()  # sorted by size: 1 is the skull itself
    lab = _np(rc.Execute(sitk.ConnectedComponent(sitk.GetImageFromArray(skull[sb].view(np.uint8)), True)))
    if rc.GetNumberOfObjects() < 2:
        return out
    _, _, z_occ, y_back = reach
    m_idx = np.argwhere(mand[mb]) + [s.start for s in mb]
    z_condyles = index_to_lps(img, m_idx[:: max(1, len(m_idx) // 4000), ::-1].astype(float))[:, 2].max()
    zz, yy, xx = np.nonzero(lab > 1)
    P = index_to_lps_axes(img, zz + sb[0].start, yy + sb[1].start, xx + sb[2].start)
    piece = lab[zz, yy, xx]
    neck = []
    for k in range(2, rc.GetNumberOfObjects() + 1):
        q = P[piece == k]
        behind = q[:, 1].min() > y_back and q[:, 2].max() < z_condyles - 15.0
        below = q[:, 2].max() < z_occ - 25.0
        if behind or below:
            neck.append(k)
    if neck:
        out[sb] = np.isin(lab, neck)
        log.info(
            "neck bones: %d piece(s), %.1f cm3 (cervical vertebrae, hyoid)",
            len(neck),
            out.sum() * float(np.prod(img.GetSpacing())) / 1000,
        )
    return out


#: an edentulous upper jaw's crest lies this far above where the crowns' occlusal level would be (the
#: phantom's crowns stand ~6.5 mm clear of the bone): the maxilla's rule is measured from that level
RIDGE_TO_OCCLUSAL_MM = 6.5
#: a ridge resorbed in one part stands up to this much higher there than where it is not (the phantom's
#: front stands 4-6 mm above its unresorbed tuberosity; a severely resorbed maxilla loses ~10 mm); the
#: nasal bones above the front stand > 40 mm higher
RIDGE_SLAB_MAX_RISE_MM = 15.0


def _upper_ridge_reach(skull: np.ndarray, mand: np.ndarray, img: sitk.Image) -> Reach | None:
    """:func:`_upper_teeth_reach` for a jaw without teeth (an edentulous CT whose mandible was found by its
    shape): the upper alveolar ridge, the skull's lowest bone within 55 mm behind the mandible's front,
    40 mm of its midline and above its median height (not the hyoid below it) — the crest, the bone within
    4 mm of the lowest in each 4 mm slab of depth along the arch (a 45 mm reach cut the ridge's back off:
    the maxilla surface's p95 4.0 voxels instead of 3.3) — its occlusal level ``RIDGE_TO_OCCLUSAL_MM``
    below the lowest crest, the tuberosity 10 mm behind the ridge's back. None without a mandible or such
    bone."""
    mb = bounding_box(mand, margin=0)
    if mb is None:
        return None
    m_idx = np.argwhere(mand[mb]) + [s.start for s in mb]
    mp = index_to_lps(img, m_idx[:: max(1, len(m_idx) // 4000), ::-1].astype(float))
    y_front, x_c = float(mp[:, 1].min()), float(np.median(mp[:, 0]))
    sb = bounding_box(skull, margin=0)
    if sb is None:
        return None
    # every ~1 mm: the voxels' indices of a 512-grid skull cost 0.5 s and 190 MB
    k = cell_factors(img.GetSpacing()[::-1], 1.0)  # (z, y, x)
    idx = np.argwhere(skull[sb][:: k[0], :: k[1], :: k[2]]) * k + [s.start for s in sb]
    idx = idx[:: max(1, len(idx) // 200000)]
    P = index_to_lps(img, idx[:, ::-1].astype(float))
    front = (P[:, 1] < y_front + 55.0) & (np.abs(P[:, 0] - x_c) < 40.0) & (P[:, 2] > np.median(mp[:, 2]))
    if not front.any():
        return None
    # the crest along the arch: within 4 mm of the lowest bone of its 4 mm slab of depth (y), not of the
    # lowest bone overall — a ridge resorbed in front (and not behind, where the tuberosity stands) would
    # leave only the back as 'crest', and the maxilla's box would miss its front (Dice 0.770); slabs whose
    # lowest bone stands > RIDGE_SLAB_MAX_RISE_MM above the ridge's lowest are not ridge (the nasal bones)
    Pf, idx_f = P[front], idx[front]
    slab = np.floor((Pf[:, 1] - Pf[:, 1].min()) / 4.0).astype(int)
    slab_low = np.full(slab.max() + 1, np.inf)
    np.minimum.at(slab_low, slab, Pf[:, 2])
    crest = (Pf[:, 2] < slab_low[slab] + 4.0) & (slab_low[slab] < Pf[:, 2].min() + RIDGE_SLAB_MAX_RISE_MM)
    pts = Pf[crest]
    sel = idx_f[crest]
    box = tuple(slice(int(sel[:, k].min()), int(sel[:, k].max()) + 1) for k in range(3))
    return box, pts, float(pts[:, 2].min()) - RIDGE_TO_OCCLUSAL_MM, float(pts[:, 1].max()) + 10.0


def _split_maxilla(skull: np.ndarray, reach: Reach | None, img: sitk.Image) -> np.ndarray:
    """Maxilla: skull bone above the upper dentition's ``reach`` up to the orbit floors, medial and anterior
    (see module docstring); nothing without a reach."""
    out = np.zeros(skull.shape, skull.dtype)
    if reach is None:
        return out
    tb, pts, z_occ, y_back = reach  # the upper crowns (or ridge), their occlusal level, the tuberosity
    x_c = np.median(pts[:, 0])
    x_half = np.percentile(np.abs(pts[:, 0] - x_c), 99) + 8.0
    # only skull voxels in the box of the upper teeth's reach can be maxilla
    m = int(np.ceil(45.0 / min(img.GetSpacing())))
    box = tuple(slice(max(0, b.start - m), min(n, b.stop + m)) for b, n in zip(tb, skull.shape, strict=True))
    zz, yy, xx = (i + b.start for i, b in zip(np.nonzero(skull[box]), box, strict=True))
    P = index_to_lps_axes(img, zz, yy, xx)
    # the maxilla rises ~37 mm above the occlusal plane at the front (nasal floor, sinus
    # walls) and ~20 mm at the tuberosity; above lie the orbit floors and the skull base
    y_front = pts[:, 1].min()
    w = np.clip((P[:, 1] - y_front) / max(y_back - y_front, 1.0), 0.0, 1.0)
    top = z_occ + 37.0 - 17.0 * w
    sel = (P[:, 2] < top) & (P[:, 2] > z_occ - 5.0) & (np.abs(P[:, 0] - x_c) < x_half) & (P[:, 1] < y_back)
    out[zz[sel], yy[sel], xx[sel]] = True
    return out


#: the Gaussian's σ, in voxels along each axis, that smooths a noisy (low-dose) CT before thresholding
DENOISE_SIGMA_VOXELS = 0.6
#: the body threshold's upper bound, the largest int16 HU: every voxel above the skin threshold is body
HU_CEILING = 32767


def _denoised(img: sitk.Image, params: SegmentParams) -> sitk.Image:
    """The image the thresholds read: the CT itself, or smoothed when it is as noisy as a low-dose scan.

    Parameters
    ----------
    img : sitk.Image
        The CT in HU, on its grid (LPS, mm).
    params : SegmentParams
        ``denoise_above_hu``: the noise σ (HU, in the air around the head) above which it is smoothed.

    Returns
    -------
    sitk.Image
        ``img`` itself (the same object), or an int16 copy smoothed by a Gaussian of
        ``DENOISE_SIGMA_VOXELS`` on the same grid.
    """
    sigma = noise_sigma_hu(img)
    if sigma <= params.denoise_above_hu:
        return img
    log.info("noise sigma %.0f HU in air: smoothing before thresholding", sigma)
    smooth = sitk.SmoothingRecursiveGaussian(
        sitk.Cast(img, sitk.sitkFloat32), [DENOISE_SIGMA_VOXELS * s for s in img.GetSpacing()]
    )
    return sitk.Cast(smooth, sitk.sitkInt16)


def _body_outline(work: sitk.Image, params: SegmentParams) -> sitk.Image:
    """The body: voxels above the skin threshold, cut from what hangs on it by thin bridges (table,
    head-rest; ``bridge_cut_mm``).

    Parameters
    ----------
    work : sitk.Image
        The CT in HU (:func:`_denoised`), LPS mm.
    params : SegmentParams
        ``skin_min_hu``, ``bridge_cut_mm``.

    Returns
    -------
    sitk.Image
        A 0/1 uint8 mask on ``work``'s grid.

    Raises
    ------
    InputError
        No voxel is above the skin threshold.
    """
    body = sitk.BinaryThreshold(work, params.skin_min_hu + 1, HU_CEILING, 1, 0)
    if not np.any(image_view_zyx(body)):
        raise InputError(
            None,
            f"no voxel of the CT is above {params.skin_min_hu} HU: it is empty, not in Hounsfield units, or not a CT.",
            "Check the series (a localizer or a blank series?) or stages.segment_ct.skin_min_hu.",
        )
    body = _cut_thin_bridges(body, params.bridge_cut_mm, work, params.bone_surface_hu, params.metal_min_hu)
    devices = _devices(body, work, params.bone_surface_hu) if params.bridge_cut_mm > 0 else None
    if devices is not None:
        body = sitk.And(sitk.Cast(body, sitk.sitkUInt8), sitk.Not(devices))
    return body


def _crop_to_head(
    body: sitk.Image, img: sitk.Image, work: sitk.Image, bone_hu: int = 700, metal_hu: int = 3000
) -> tuple[sitk.Image, sitk.Image, sitk.Image, tuple[slice, slice, slice]]:
    """The head: the body's piece with the most bone (the largest when none has any,
    :func:`_head_piece`), and the images cut to its box.

    The table and the air around the head are most of a field of view: the rest runs in the head's box,
    with the same result, every filter on a third to a half of the voxels.

    Parameters
    ----------
    body : sitk.Image
        The body mask (:func:`_body_outline`), on the CT's grid.
    img, work : sitk.Image
        The CT and the image the thresholds read (:func:`_denoised`; may be ``img`` itself).
    bone_hu, metal_hu : int, optional
        Cortical bone's HU (``bone_surface_hu``) and metal's (``metal_min_hu``): the head is the piece
        that holds bone.

    Returns
    -------
    body, img, work : sitk.Image
        Cut to the box, in place in physical space (``work`` is ``img`` when it was).
    box : tuple of 3 slice
        The head's (z, y, x) index box on the CT's grid, grown by ``BOX_MARGIN_VOXELS``.
    """
    body, box, n_body = _head_piece(body, margin=BOX_MARGIN_VOXELS, hu=work, bone_hu=bone_hu, metal_hu=metal_hu)
    if n_body > 1:
        log.info("soft tissue: kept the head of %d pieces (table, head-rest, noise dropped)", n_body)
    same = work is img
    img = _roi(img, box)
    work = img if same else _roi(work, box)
    return body, img, work, box


def _metal(a: np.ndarray, tissue: np.ndarray, params: SegmentParams) -> np.ndarray:
    """Metal: body voxels at or above ``metal_min_hu``; (z, y, x) HU ``a`` and body ``tissue`` in, bool out."""
    return (a >= params.metal_min_hu) & tissue


def _bone_threshold(
    a: np.ndarray, tissue: np.ndarray, metal: np.ndarray, img: sitk.Image, params: SegmentParams
) -> np.ndarray:
    """Bone by its threshold: body voxels at or above ``bone_min_hu``, at or above ``metal_bone_min_hu``
    where metal's streaks fall (:func:`_metal_zone`), and not metal.

    Parameters
    ----------
    a : (z, y, x) int ndarray
        The CT in HU (the head's box).
    tissue, metal : (z, y, x) bool ndarray
        The body and the metal.
    img : sitk.Image
        The head's box: its spacing (mm).
    params : SegmentParams
        ``bone_min_hu``, ``metal_bone_min_hu``, ``metal_streak_radius_mm``.

    Returns
    -------
    (z, y, x) bool ndarray
    """
    bone = a >= params.bone_min_hu
    if metal.any():
        zone = _metal_zone(metal, img, params.metal_streak_radius_mm)
        bone[zone] &= a[zone] >= params.metal_bone_min_hu
        log.info(
            "metal: %d voxels; bone needs %d HU within %.0f mm of it",
            int(metal.sum()),
            params.metal_bone_min_hu,
            params.metal_streak_radius_mm,
        )
    bone &= tissue & ~metal
    return bone


def _bone_surface_rule(bone: np.ndarray, a: np.ndarray, bone_surface_hu: int) -> np.ndarray:
    """The 50 % rule at the bone's boundary: a rim voxel of the (z, y, x) bone mask is bone only when it
    holds at least half bone (HU ``a`` at least ``bone_surface_hu``, the soft/cortical mid-point);
    interior voxels (marrow, diploe) are bone whatever their HU."""
    rim = _np(sitk.BinaryContour(sitk.GetImageFromArray(bone.astype(np.uint8)), fullyConnected=False)).astype(bool)
    return bone & ~(rim & (a < bone_surface_hu))


def _clean_bone(
    bone: np.ndarray, a: np.ndarray, metal: np.ndarray, img: sitk.Image, params: SegmentParams
) -> tuple[np.ndarray, int]:
    """The bone cleaned up: marrow holes filled, the 50 % rule at its surface, small pieces dropped.

    Runs in the bone's box (the same result, on about half of the head's box).

    Parameters
    ----------
    bone : (z, y, x) bool ndarray
        Bone by its threshold (:func:`_bone_threshold`); not modified.
    a : (z, y, x) int ndarray
        The CT in HU.
    metal : (z, y, x) bool ndarray
        The metal, which stays out of the bone.
    img : sitk.Image
        The head's box: its spacing (mm).
    params : SegmentParams
        ``max_marrow_hole_mm3``, ``max_marrow_width_mm``, ``bone_surface_hu``, ``min_bone_piece_fraction``.

    Returns
    -------
    bone : (z, y, x) bool ndarray
    pieces : int
        How many bone pieces were kept.

    Raises
    ------
    InputError
        No bone is left.
    """
    bb = bounding_box(bone, margin=BOX_MARGIN_VOXELS)
    if bb is None:
        raise _no_bone(params)
    b, ab = bone[bb], a[bb]
    # marrow spaces first: enclosed holes (cancellous bone below the threshold) are bone, so that
    # the rim below is the bone's outer surface only (with the holes still open, the cancellous
    # walls of every marrow space would be rim below bone_surface_hu and be peeled off: a trabecular
    # phantom's cranium would lose 8 % of its voxels, its maxilla 22 %)
    b = fill_small_holes(
        b,
        float(np.prod(img.GetSpacing())),
        params.max_marrow_hole_mm3,
        spacing_zyx_mm=img.GetSpacing()[::-1],
        max_width_mm=params.max_marrow_width_mm,
    )
    b = _bone_surface_rule(b, ab, params.bone_surface_hu)
    if not b.any():
        raise _no_bone(params)
    b, kept, dropped = keep_pieces(b, params.min_bone_piece_fraction)
    log.info("bone: kept %d piece(s), dropped %d small piece(s)", kept, dropped)
    out = np.zeros(a.shape, bool)
    out[bb] = b & ~metal[bb]
    return out, kept


def _body_labels(filled_img: sitk.Image, tissue: np.ndarray, bone: np.ndarray) -> np.ndarray:
    """The labels of the body: ``SOFT`` inside the head's outline, ``AIR`` where it holds no tissue or bone.

    Parameters
    ----------
    filled_img : sitk.Image
        The body with its internal air filled (:func:`fill_body`), 0/1, the head's box.
    tissue, bone : (z, y, x) bool ndarray
        The body (above the skin threshold) and the bone.

    Returns
    -------
    (z, y, x) uint8 ndarray
        0 outside, ``SOFT`` or ``AIR`` inside.
    """
    filled = image_view_zyx(filled_img).view(bool)  # 0/1: a view of filled_img
    # labels by arithmetic on the masks, not masked assignments (each of which costs ~3x a pass)
    labels = np.multiply(filled, SOFT, dtype=np.uint8)
    air = np.greater(filled, tissue)  # filled and not tissue (bool > bool): no temporaries
    labels[np.greater(air, bone, out=air)] = AIR
    return labels


def _dentition(
    a: np.ndarray, bone: np.ndarray, img: sitk.Image, params: SegmentParams
) -> tuple[np.ndarray, np.ndarray, float, bool]:
    """The teeth (:func:`_teeth_mask`), split into upper and lower (:func:`_split_arches`), when there are
    at least ``min_teeth_mm3`` of them.

    Parameters
    ----------
    a : (z, y, x) int ndarray
        The CT in HU (the head's box).
    bone : (z, y, x) bool ndarray
        The bone.
    img : sitk.Image
        The head's box: its spacing (mm) and slice direction.
    params : SegmentParams
        ``enamel_min_hu``, ``bone_min_hu``, ``min_teeth_mm3``.

    Returns
    -------
    t_up, t_low : (z, y, x) bool ndarray
        The upper and lower teeth; both empty without a dentition.
    teeth_mm3 : float
        The teeth's volume (mm3), a dentition or not.
    dentition : bool
        Whether they make one (at least ``min_teeth_mm3``).
    """
    teeth = _teeth_mask(a, bone, params)
    teeth_mm3 = float(np.count_nonzero(teeth)) * float(np.prod(img.GetSpacing()))
    dentition = teeth_mm3 >= params.min_teeth_mm3
    if not dentition:
        teeth[:] = False
    t_up, t_low = _split_arches(teeth, a, img)
    return t_up, t_low, teeth_mm3, dentition


def _log_no_dentition(teeth_mm3: float, mandible_found: bool, params: SegmentParams) -> None:
    """Warn that no dentition was found, and what the parts were made of without it."""
    log.warning(
        "no dentition found (%.0f mm3 at >= %d HU, under min_teeth_mm3 %.0f): %s", teeth_mm3,
        params.enamel_min_hu, params.min_teeth_mm3,
        "the mandible was found by its shape (an edentulous patient), the maxilla's cut measured from "
        "the upper alveolar ridge" if mandible_found else
        "the jaws are not in the field of view (or the mandible could not be told from the skull "
        "without teeth); the skull is one part, 'cranium' (no maxilla, mandible or teeth)",
    )  # fmt: skip


#: a second piece of the mandible at least this fraction of the largest is its other ramus (a field of view
#: that cuts the body of the mandible leaves the two rami apart); smaller ones are islands
RAMUS_PIECE_FRACTION = 0.25


def _one_piece(mand: np.ndarray) -> np.ndarray:
    """The largest face-connected piece of a (z, y, x) bool mask (as the surface sees it), and the second
    when it is as large as a ramus (:data:`RAMUS_PIECE_FRACTION`): the mandible is one bone (two rami when
    the field of view cuts its body), and islands the split handed it (bits of the skull base near the
    condyles, noise) go back to the skull."""
    if not mand.any():
        return mand
    mb = bounding_box(mand, margin=1)
    relabel = sitk.RelabelComponentImageFilter()
    relabel.SortByObjectSizeOn()
    cc = relabel.Execute(sitk.ConnectedComponent(sitk.GetImageFromArray(mand[mb].astype(np.uint8)), False))
    sizes = relabel.GetSizeOfObjectsInPixels()
    keep = 2 if len(sizes) > 1 and sizes[1] >= RAMUS_PIECE_FRACTION * sizes[0] else 1
    out = np.zeros(mand.shape, mand.dtype)
    out[mb] = (_np(cc) >= 1) & (_np(cc) <= keep)
    return out


def _jaw(work: sitk.Image, bone: np.ndarray, t_up: np.ndarray, t_low: np.ndarray, dentition: bool) -> np.ndarray:
    """The mandible: by the joint spaces the erosion opens (:func:`_separate_mandible`), else, when the
    field of view cuts it below the teeth, from its two rami at the cut (:func:`_rami_at_the_cut`); the
    log says which. The model's checks (``check_model``) hold either against the template and adult
    anatomy."""
    mand, radius = _separate_mandible(work, bone, t_up, t_low, toothless=not dentition)
    mand = _one_piece(mand)
    if mand.any():
        log.info("parts: mandible separated at erosion radius %d voxel(s)", radius)
        return mand
    if not dentition:
        return mand
    rami = _one_piece(_rami_at_the_cut(work, bone, t_up, t_low))
    if rami.any():
        mm3 = float(np.count_nonzero(rami)) * float(np.prod(work.GetSpacing()))
        log.info("parts: mandible from its two rami at the field of view's edge (%.0f cm3)", mm3 / 1000)
    else:
        log.warning("the mandible could not be separated from the skull (no gap found): it stays in 'cranium'")
    return rami


def _skull_parts(
    a: np.ndarray, bone: np.ndarray, work: sitk.Image, img: sitk.Image, params: SegmentParams, *, pieces: int
) -> dict[int, np.ndarray]:
    """The skull's parts: teeth, mandible, neck bones, maxilla and cranium (see module docstring).

    Parameters
    ----------
    a : (z, y, x) int ndarray
        The CT in HU (the head's box), as the thresholds read it.
    bone : (z, y, x) bool ndarray
        The cleaned-up bone (:func:`_clean_bone`).
    work : sitk.Image
        The image of ``a`` (the HU the mandible's cut follows).
    img : sitk.Image
        The head's box of the CT: its geometry (LPS mm).
    params : SegmentParams
        The thresholds, ``min_teeth_mm3``.
    pieces : int
        How many bone pieces there are: with one, no neck bones are looked for.

    Returns
    -------
    dict of int to (z, y, x) bool ndarray
        The parts' masks by label value, in the order they are written (later wins where they
        overlap): ``CRANIUM``, ``NECK`` (only when found), ``MAXILLA``, ``MANDIBLE``, ``TEETH_UP``,
        ``TEETH_LOW``; empty masks for parts not found.
    """
    t_up, t_low, teeth_mm3, dentition = _dentition(a, bone, img, params)
    # the mandible is found from the lower teeth up; without them by its shape (a horseshoe hanging
    # below the skull: an edentulous patient), which a brain-only CT's vault does not have, and the
    # maxilla then from the upper ridge
    mand = _jaw(work, bone, t_up, t_low, dentition)
    if not dentition:
        _log_no_dentition(teeth_mm3, mand.any(), params)
    skull = bone & ~(t_up | t_low) & ~mand
    # the neck bones and the maxilla are told by the upper teeth's reach; without a dentition by the
    # upper ridge's above the mandible
    reach = _upper_teeth_reach(t_up, img)
    if reach is None and not dentition and mand.any():
        reach = _upper_ridge_reach(skull, mand, img)
    # separate bone pieces are what the neck's bones are: with one piece, none to look for
    neck = _neck_bones(skull, mand, reach, img) if pieces > 1 else np.zeros(skull.shape, bool)
    skull &= ~neck
    parts = {CRANIUM: skull}
    if neck.any():
        parts[NECK] = neck
    parts.update({MAXILLA: _split_maxilla(skull, reach, img), MANDIBLE: mand, TEETH_UP: t_up, TEETH_LOW: t_low})
    return parts


def _min_hu(params: SegmentParams) -> dict[str, int]:
    """The thresholds a label map records (``LabelMap.min_hu``): the HU a voxel needs, by tissue."""
    return {
        "soft_tissue": params.skin_min_hu + 1,
        "bone": params.bone_min_hu,
        "bone_surface": params.bone_surface_hu,
        "enamel": params.enamel_min_hu,
    }


@stage(
    name="segment_ct",
    version="12",
    params=SegmentParams,
    consumes={"volume": "ct_volume"},
    produces=("labels",),
)
def segment_ct(volume: Volume, params: SegmentParams) -> LabelMap:
    """Segment a head CT into soft tissue, internal air, metal and skull parts (see module docstring).

    Parameters
    ----------
    volume : Volume
        The CT in HU, LPS mm.
    params : SegmentParams
        The thresholds and clean-up sizes.

    Returns
    -------
    LabelMap
        On the CT's grid, with the values of ``pipeline.data.TISSUE_LABELS`` it uses; ``min_hu``
        records the thresholds used.

    Raises
    ------
    InputError
        Nothing in the volume is above the skin threshold, or no bone inside the head (not a head
        CT, or not in HU).
    """
    img = volume.image
    work = _denoised(img, params)
    body = _body_outline(work, params)
    full_shape = image_view_zyx(body).shape
    body, img, work, box = _crop_to_head(body, img, work, params.bone_surface_hu, params.metal_min_hu)
    # the hole filling (one ITK thread) runs beside the thresholds and the bone's clean-up, which need
    # only the body: bone and metal are above the skin threshold, so inside the filled body only where
    # they are body
    filled_result = in_background(fill_body, body)
    tissue = image_view_zyx(body).astype(bool)
    a = image_view_zyx(work)  # a view that holds its image; only read
    metal = _metal(a, tissue, params)
    bone = _bone_threshold(a, tissue, metal, img, params)
    bone, pieces = _clean_bone(bone, a, metal, img, params)
    labels = _body_labels(filled_result(), tissue, bone)
    table = {0: TISSUE_LABELS[0], SOFT: TISSUE_LABELS[SOFT], AIR: TISSUE_LABELS[AIR]}
    if params.split_parts:
        parts = _skull_parts(a, bone, work, img, params, pieces=pieces)
        for value, mask in parts.items():
            labels[mask] = value
        if NECK in parts:
            table[NECK] = TISSUE_LABELS[NECK]
        table.update({v: TISSUE_LABELS[v] for v in (CRANIUM, MAXILLA, MANDIBLE, TEETH_UP, TEETH_LOW)})
    else:
        labels[bone] = BONE
        table[BONE] = TISSUE_LABELS[BONE]
    if metal.any():
        labels[metal] = METAL
        table[METAL] = TISSUE_LABELS[METAL]
    labels_full = np.zeros(full_shape, np.uint8)
    labels_full[box] = labels
    return LabelMap(_img(labels_full, volume.image), table, min_hu=_min_hu(params))
