"""Segmentation of a head CT into tissues and skull parts (the paper's CT route).

Labels (``pipeline.data.TISSUE_LABELS``): 1 soft tissue, 2 cranium,
3 maxilla, 4 mandible, 5 upper teeth, 6 lower teeth, 7 internal air, 8 metal.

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
  is kept; internal air (airway, sinuses, mouth) is filled in 3D and slice by
  slice so that the skin is the outer envelope, and labelled 7.
* Metal: voxels ≥ ``metal_min_hu`` are labelled 8; within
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

SOFT, CRANIUM, MAXILLA, MANDIBLE, TEETH_UP, TEETH_LOW, AIR, METAL, NECK = 1, 2, 3, 4, 5, 6, 7, 8, 10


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


def _largest_component(mask: sitk.Image, margin: int) -> tuple[sitk.Image, tuple[slice, slice, slice], int]:
    """The largest (fully connected) piece of a 0/1 mask, cut to its (z, y, x) box grown by ``margin``
    voxels; the box; and how many pieces there were."""
    cc = sitk.ConnectedComponent(mask, True)
    stats = sitk.LabelShapeStatisticsImageFilter()
    stats.SetComputePerimeter(False)  # on by default: 3x the cost, and unused
    stats.Execute(cc)
    labels = stats.GetLabels()
    big = max(labels, key=stats.GetNumberOfPixels)
    box = index_box(stats.GetBoundingBox(big), margin, mask.GetSize()[::-1])
    return sitk.Equal(_roi(cc, box), big), box, len(labels)


def _cut_thin_bridges(mask: sitk.Image, cut_mm: float) -> sitk.Image:
    """Remove what hangs on the body only by bridges thinner than ~2 × ``cut_mm`` (table, head-rest).

    Partial volume fills narrow air gaps (a head-rest a few mm from the skin)
    just enough to join them to the body. The mask is opened at ~1.5 mm
    resolution: eroded by ``cut_mm``, the largest piece kept and grown back by
    twice that, and the full-resolution mask is cut to it. Cheap at any grid size.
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
    return sitk.And(sitk.Cast(mask, sitk.sitkUInt8), allowed_img)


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


def _teeth_mask(a: np.ndarray, bone: np.ndarray, p: SegmentParams) -> np.ndarray:
    """Teeth by the 50 % rule: enamel cores (≥ ``enamel_min_hu``, near the enamel/cortex mid-point)
    plus their rim voxels that reach the enamel/soft-tissue mid-point where they face soft tissue."""
    from scipy.ndimage import binary_dilation, minimum_filter

    out = np.zeros(bone.shape, bone.dtype)
    box = bounding_box((a >= p.enamel_min_hu) & bone, margin=2)
    if box is None:
        return out
    ab, bb = a[box], bone[box]
    core = (ab >= p.enamel_min_hu) & bb
    rim = binary_dilation(core, iterations=1) & ~core & bb
    faces_soft = minimum_filter(ab, size=3) < p.bone_min_hu
    rim &= faces_soft & (ab >= 0.5 * (2500 + 40))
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


def _separate_mandible(
    hu: sitk.Image, bone: np.ndarray, t_up: np.ndarray, t_low: np.ndarray, *, toothless: bool = False
) -> tuple[np.ndarray, int]:
    """Mandible mask: the large bone piece below the skull once thin bridges are opened.

    Works on the lower part of the skull (up to 65 mm above the teeth) at
    ~1 mm: the bone mask (teeth removed) is eroded with a growing radius until a
    piece wider than 50 mm separates below the skull; every bone voxel then goes
    to the nearer of the two cores (the lower teeth count as mandible, the
    upper as skull), so the cut runs through the middle of the joint space.
    ``toothless`` (no dentition): up to ``TOOTHLESS_REACH_MM`` above the lowest
    large bone, and the piece must also be shaped as a mandible
    (:func:`_mandible_shaped`): without teeth nothing else tells it from a piece
    of the vault.
    Returns the mask and the erosion radius in working voxels (0: none separated).
    """
    from scipy.ndimage import binary_erosion

    out = np.zeros(bone.shape, bone.dtype)
    sign = np.sign(np.array(hu.GetDirection()).reshape(3, 3)[2, 2]) or 1.0
    if not bone.any():
        return out, 0
    if toothless:
        z_low = _lowest_large_bone(bone, sign)
        reach = int(np.ceil(TOOTHLESS_REACH_MM / hu.GetSpacing()[2]))
        z_top = z_low + reach if sign > 0 else z_low - reach
    else:
        z_teeth = np.nonzero(t_up.any(axis=(1, 2)) | t_low.any(axis=(1, 2)))[0]
        if not len(z_teeth):  # the caller has a dentition (segment_ct's min_teeth_mm3)
            return out, 0
        reach = int(np.ceil(65.0 / hu.GetSpacing()[2]))
        z_top = z_teeth.max() + reach if sign > 0 else z_teeth.min() - reach
    zsel = slice(0, min(len(bone), z_top + 1)) if sign > 0 else slice(max(0, z_top), len(bone))
    outer = bounding_box(bone[zsel], margin=0)
    if outer is None:
        return out, 0
    outer = (slice(outer[0].start + zsel.start, outer[0].stop + zsel.start), outer[1], outer[2])
    inner = bounding_box(bone[outer] & ~t_up[outer] & ~t_low[outer], margin=0)  # the skull without its teeth
    if inner is None:
        return out, 0
    lim = ((zsel.start, zsel.stop), (0, bone.shape[1]), (0, bone.shape[2]))
    box = tuple(
        slice(max(lo, o.start + i.start - 3), min(hi, o.start + i.stop + 3))
        for o, i, (lo, hi) in zip(outer, inner, lim, strict=True)
    )
    sub = bone[box] & ~t_up[box] & ~t_low[box]
    f = cell_factors(hu.GetSpacing()[::-1], 1.0)  # (z, y, x) to ~1 mm
    shape_s = tuple(-(-n // k) for n, k in zip(sub.shape, f, strict=True))
    pad = [(0, s * k - n) for s, k, n in zip(shape_s, f, sub.shape, strict=True)]

    def pooled(a: np.ndarray, mode: str = "constant") -> np.ndarray:
        # integer sums over each working voxel's cell (a float mean costs 3x more)
        return block_sums(np.pad(a, pad, mode=mode) if any(p for _, p in pad) else a, f)

    def touched(a: np.ndarray) -> np.ndarray:
        # working voxels holding any voxel of a small mask (teeth): from its voxels' indices
        hit = np.zeros(shape_s, bool)
        hit[tuple(i // k for i, k in zip(np.nonzero(a), f, strict=True))] = True
        return hit

    bone_count = pooled(sub)
    small = 2 * bone_count >= int(np.prod(f))
    lowt, upt = touched(t_low[box]), touched(t_up[box])
    spacing_s = np.array(hu.GetSpacing())[::-1] * f
    for r in (1, 2, 3):
        er = binary_erosion(small, iterations=r)
        # face-connected pieces numbered by size (1: the largest) with their sizes, in one C++ pass
        # (scipy's label and a bincount of its labels took 3x longer)
        rc = sitk.RelabelComponentImageFilter()
        lab = sitk.GetArrayFromImage(
            rc.Execute(sitk.ConnectedComponent(sitk.GetImageFromArray(er.view(np.uint8)), False))
        )
        n = rc.GetNumberOfObjects()
        if n < 2:
            continue
        sizes = np.array(rc.GetSizeOfObjectsInPixels())
        order = np.arange(1, n + 1)
        skull = order[0]
        skull_bottom_z: float | None = None  # the skull piece's lowest point (LPS z), for a toothless test
        cand = []
        for c in order[1:6]:
            if sizes[c - 1] < 0.02 * sizes[skull - 1]:
                break
            where = np.nonzero(lab == c)
            width_mm = (where[2].max() - where[2].min()) * spacing_s[2]
            zc = where[0].mean() * sign
            if width_mm > 50 and zc <= np.median(np.nonzero(er)[0]) * sign:
                if toothless:
                    lps = index_to_lps_axes(
                        hu,
                        *(
                            w[:: max(1, len(w) // 20000)] * k + b.start + k // 2
                            for w, k, b in zip(where, f, box, strict=True)
                        ),
                    )
                    if skull_bottom_z is None:
                        skull_bottom_z = float(
                            index_to_lps_axes(
                                hu,
                                *(w * k + b.start for w, k, b in zip(np.nonzero(lab == skull), f, box, strict=True)),
                            )[:, 2].min()
                        )
                    if not _mandible_shaped(lps, skull_bottom_z):
                        continue
                cand.append((sizes[c - 1], c))
        if not cand:
            continue
        mand = max(cand)[1]
        seeds = np.zeros(lab.shape, np.uint8)
        seeds[(lab > 0) & (lab != mand)] = 1  # skull, and small pieces (hyoid, vertebrae) with it
        seeds[upt] = 1
        seeds[lab == mand] = 2
        seeds[lowt] = 2
        # pieces the erosion cut off (a condyle whose neck eroded away) are not seeds: the
        # marker watershed on -HU gives them to the side they are joined to through bone (the
        # neck) rather than through the joint space, whose HU is lower
        small_pieces = (lab > 0) & (lab != mand) & (lab != skull)
        seeds[small_pieces & ~upt] = 0
        # working voxels farther than 2 from any bone are a third marker, so the flood runs only
        # through bone and the spaces between (joints, contacts): ~3x faster, the same split
        near = sitk.BinaryDilate(sitk.GetImageFromArray((bone_count > 0).astype(np.uint8)), [2, 2, 2])
        seeds[(image_view_zyx(near) == 0) & (seeds == 0)] = 3
        hu_s = pooled(image_view_zyx(hu)[box], "edge").astype(np.float32) / float(np.prod(f))
        feature = sitk.GetImageFromArray(-hu_s)
        markers = sitk.GetImageFromArray(seeds)
        ws = sitk.MorphologicalWatershedFromMarkers(feature, markers, markWatershedLine=False, fullyConnected=False)
        nearest = sitk.GetArrayFromImage(ws)
        # back to full resolution: each voxel takes its working voxel's side (one gather)
        full = (nearest == 2)[np.ix_(*(np.arange(n) // k for n, k in zip(sub.shape, f, strict=True)))]
        out[box] = np.logical_and(full, sub, out=full)
        return out, r
    return out, 0


#: without teeth, the mandible is looked for up to this far above the lowest large bone (its lower
#: border): menton to the top of the glenoid fossa is ~95 mm on the phantom, ~105 mm scaled by 1.1
TOOTHLESS_REACH_MM = 120.0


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


@stage(
    name="segment_ct",
    version="7",
    params=SegmentParams,
    consumes={"volume": "ct_volume"},
    produces=("labels",),
)
def segment_ct(volume: Volume, params: SegmentParams) -> LabelMap:
    """Segment a head CT into soft tissue, internal air, metal and skull parts (see module docstring).

    Parameters
    ----------
    volume : CT in HU.
    params : :class:`SegmentParams`.

    Returns
    -------
    LabelMap : on the CT grid; ``min_hu`` records the thresholds used.

    Raises
    ------
    InputError : nothing in the volume is above the skin threshold, or no
        bone inside the head (not a head CT, or not in HU).
    """
    img = volume.image
    sigma = noise_sigma_hu(img)
    work = img
    if sigma > params.denoise_above_hu:
        work = sitk.Cast(
            sitk.SmoothingRecursiveGaussian(sitk.Cast(img, sitk.sitkFloat32), [0.6 * s for s in img.GetSpacing()]),
            sitk.sitkInt16,
        )
        log.info("noise sigma %.0f HU in air: smoothing before thresholding", sigma)
    body = sitk.BinaryThreshold(work, params.skin_min_hu + 1, 32767, 1, 0)
    if not np.any(image_view_zyx(body)):
        raise InputError(
            None,
            f"no voxel of the CT is above {params.skin_min_hu} HU: it is empty, not in Hounsfield units, or not a CT.",
            "Check the series (a localizer or a blank series?) or stages.segment_ct.skin_min_hu.",
        )
    body = _cut_thin_bridges(body, params.bridge_cut_mm)
    # the rest runs in the head's box (the table and the air around the head are most of a field
    # of view): the same result, every filter on a third to a half of the voxels
    full_shape = image_view_zyx(body).shape
    body, box, n_body = _largest_component(body, margin=2)
    if n_body > 1:
        log.info("soft tissue: kept the largest of %d pieces (table, head-rest, noise dropped)", n_body)
    same = work is img
    img = _roi(img, box)
    work = img if same else _roi(work, box)
    # views, not copies (GetArrayFromImage copies, then astype again); each holds its image
    # (image_view_zyx); `a` is only read
    # the hole filling (one ITK thread) runs beside the thresholds and the bone's clean-up, which need
    # only the body: bone and metal are above the skin threshold, so inside the filled body only where
    # they are body
    filled_result = in_background(fill_body, body)
    tissue = image_view_zyx(body).astype(bool)
    a = image_view_zyx(work)
    metal = a >= params.metal_min_hu
    bone = a >= params.bone_min_hu
    metal &= tissue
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
    # the bone's clean-up in the bone's box (the same result, on about half of the head's box)
    bb = bounding_box(bone, margin=2)
    if bb is None:
        raise _no_bone(params)
    b, ab = bone[bb], a[bb]
    # marrow spaces first: enclosed holes (cancellous bone below the threshold) are bone, so that
    # the rim below is the bone's outer surface only (with the holes still open, the cancellous
    # walls of every marrow space would be rim below 700 HU and be peeled off: a trabecular
    # phantom's cranium would lose 8 % of its voxels, its maxilla 22 %)
    voxel_mm3 = float(np.prod(img.GetSpacing()))
    b = fill_small_holes(
        b,
        voxel_mm3,
        params.max_marrow_hole_mm3,
        spacing_zyx_mm=img.GetSpacing()[::-1],
        max_width_mm=params.max_marrow_width_mm,
    )
    # 50 % rule at the boundary: a rim voxel of the bone mask is bone only when it holds at
    # least half bone (HU at least the soft/cortical mid-point); interior voxels (marrow,
    # diploe) are bone whatever their HU
    rim = _np(sitk.BinaryContour(sitk.GetImageFromArray(b.astype(np.uint8)), fullyConnected=False)).astype(bool)
    b &= ~(rim & (ab < params.bone_surface_hu))
    if not b.any():
        raise _no_bone(params)
    b, kept, dropped = keep_pieces(b, params.min_bone_piece_fraction)
    log.info("bone: kept %d piece(s), dropped %d small piece(s)", kept, dropped)
    bone = np.zeros(a.shape, bool)
    bone[bb] = b & ~metal[bb]
    filled_img = filled_result()
    filled = image_view_zyx(filled_img).view(bool)  # 0/1: a view of filled_img
    # labels by arithmetic on the masks, not masked assignments (each of which costs ~3x a pass)
    labels = np.multiply(filled, SOFT, dtype=np.uint8)
    air = np.greater(filled, tissue)  # filled and not tissue (bool > bool): no temporaries
    del filled, filled_img
    labels[np.greater(air, bone, out=air)] = AIR
    table = {0: TISSUE_LABELS[0], SOFT: TISSUE_LABELS[SOFT], AIR: TISSUE_LABELS[AIR]}
    if params.split_parts:
        teeth = _teeth_mask(a, bone, params)
        teeth_mm3 = float(np.count_nonzero(teeth)) * voxel_mm3
        dentition = teeth_mm3 >= params.min_teeth_mm3
        if not dentition:
            teeth[:] = False
        t_up, t_low = _split_arches(teeth, a, img)
        # the mandible is found from the lower teeth up; without them by its shape (a horseshoe hanging
        # below the skull: an edentulous patient), which a brain-only CT's vault does not have, and the
        # maxilla then from the upper ridge
        mand, radius = _separate_mandible(work, bone, t_up, t_low, toothless=not dentition)
        if not dentition:
            log.warning(
                "no dentition found (%.0f mm3 at >= %d HU, under min_teeth_mm3 %.0f): %s", teeth_mm3,
                params.enamel_min_hu, params.min_teeth_mm3,
                "the mandible was found by its shape (an edentulous patient), the maxilla's cut measured from "
                "the upper alveolar ridge" if mand.any() else
                "the jaws are not in the field of view (or the mandible could not be told from the skull "
                "without teeth); the skull is one part, 'cranium' (no maxilla, mandible or teeth)",
            )  # fmt: skip
        if mand.any():
            # the mandible is one bone: islands the split handed it (bits of the skull base
            # near the condyles, noise) go back to the skull
            # face connectivity, as the surface sees it
            mb = bounding_box(mand, margin=1)
            cc = sitk.RelabelComponent(
                sitk.ConnectedComponent(sitk.GetImageFromArray(mand[mb].astype(np.uint8)), False), sortByObjectSize=True
            )
            mand = np.zeros(mand.shape, mand.dtype)
            mand[mb] = _np(cc) == 1
        if dentition and not mand.any():
            log.warning("the mandible could not be separated from the skull (no gap found): it stays in 'cranium'")
        skull = bone & ~teeth & ~mand
        # the neck bones and the maxilla are told by the upper teeth's reach; without a dentition by the
        # upper ridge's above the mandible
        reach = _upper_teeth_reach(t_up, img)
        if reach is None and not dentition and mand.any():
            reach = _upper_ridge_reach(skull, mand, img)
        # separate bone pieces are what the neck's bones are: with one piece, none to look for
        neck = _neck_bones(skull, mand, reach, img) if kept > 1 else np.zeros(skull.shape, bool)
        skull &= ~neck
        maxilla = _split_maxilla(skull, reach, img)
        labels[skull] = CRANIUM
        if neck.any():
            labels[neck] = NECK
            table[NECK] = TISSUE_LABELS[NECK]
        labels[maxilla] = MAXILLA
        labels[mand] = MANDIBLE
        labels[t_up] = TEETH_UP
        labels[t_low] = TEETH_LOW
        table.update({v: TISSUE_LABELS[v] for v in (CRANIUM, MAXILLA, MANDIBLE, TEETH_UP, TEETH_LOW)})
        log.info("parts: mandible separated at erosion radius %d voxel(s)", radius)
    else:
        labels[bone] = 9
        table[9] = TISSUE_LABELS[9]
    if metal.any():
        labels[metal] = METAL
        table[METAL] = TISSUE_LABELS[METAL]
    labels_full = np.zeros(full_shape, np.uint8)
    labels_full[box] = labels
    out = _img(labels_full, volume.image)
    return LabelMap(
        out,
        table,
        min_hu={
            "soft_tissue": params.skin_min_hu + 1,
            "bone": params.bone_min_hu,
            "bone_surface": params.bone_surface_hu,
            "enamel": params.enamel_min_hu,
        },
    )
