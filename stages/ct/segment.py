"""Threshold segmentation of a head CT into soft tissue and bone (PAPER.md §7).

Defaults and where they come from
---------------------------------
``bone_min_hu = 226``: the lower bound of the "Bone" CT preset of 3D Slicer's
Segment Editor and of InVesalius' "Bone" threshold; it keeps thin cortical
plates that partial volume lowers well below cortical HU (≥ 1200).

``skin_min_hu = -500``: half-way between air (−1000 HU) and skin/soft
tissue (≈ 0–40 HU), i.e. the 50 % partial-volume point of the air/skin
boundary; fat (≈ −100 HU) stays inside. InVesalius' "Skin" range (−718..−177)
brackets it.

Artefact removal at this stage: only the largest soft-tissue component is kept
(drops the CT table and head-rest when they do not touch the head, and noise
islands); internal air (airway, sinuses, mouth) is filled in 3D and slice by
slice so that the skin is the outer envelope; bone pieces smaller than a
fraction of the largest are dropped; small enclosed holes in bone (marrow)
are filled, large ones (the brain cavity) are not.
"""

from __future__ import annotations

import logging

import numpy as np
import SimpleITK as sitk
from pydantic import Field

from pipeline.data import TISSUE_LABELS, LabelMap, Volume
from pipeline.errors import InputError
from pipeline.stage import Params, stage

log = logging.getLogger("headmodel.stages.ct.segment")


class SegmentParams(Params):
    """Thresholds (HU) and clean-up sizes for the CT segmentation."""

    skin_min_hu: int = Field(-500, ge=-1000, le=0, description="Voxels above this are body (air/skin 50 % point).")
    bone_min_hu: int = Field(226, ge=100, le=1500, description="Voxels at or above this are bone (3D Slicer preset).")
    min_bone_piece_fraction: float = Field(
        0.01,
        ge=0,
        le=1,
        description="Bone pieces smaller than this fraction of the largest piece are dropped (noise, calcifications).",
    )
    max_marrow_hole_mm3: float = Field(
        2000.0, ge=0, description="Enclosed non-bone holes inside bone up to this volume are filled."
    )


def _largest_component(mask: sitk.Image) -> tuple[sitk.Image, int]:
    cc = sitk.ConnectedComponent(mask, True)
    rel = sitk.RelabelComponent(cc, sortByObjectSize=True)
    n = int(sitk.GetArrayViewFromImage(rel).max())
    return sitk.Equal(rel, 1), n


def _fill_slices(mask: sitk.Image) -> sitk.Image:
    """2D hole filling of every axial slice (closes air open at the field-of-view edge in 3D)."""
    size = mask.GetSize()
    slices = [sitk.BinaryFillhole(mask[:, :, z], fullyConnected=False, foregroundValue=1) for z in range(size[2])]
    out = sitk.JoinSeries(slices)
    out.CopyInformation(mask)
    return out


def fill_body(mask: sitk.Image) -> sitk.Image:
    """Fill internal air of a body mask in 3D and slice by slice (uint8 in, uint8 out)."""
    filled = sitk.BinaryFillhole(mask, fullyConnected=False, foregroundValue=1)
    return _fill_slices(filled)


def fill_small_holes(mask: sitk.Image, max_volume_mm3: float) -> sitk.Image:
    """Fill enclosed holes of a mask up to ``max_volume_mm3`` each."""
    if max_volume_mm3 <= 0:
        return mask
    all_filled = sitk.BinaryFillhole(mask, fullyConnected=False, foregroundValue=1)
    holes = sitk.And(all_filled, sitk.Not(mask))
    cc = sitk.ConnectedComponent(holes, False)
    stats = sitk.LabelShapeStatisticsImageFilter()
    stats.Execute(cc)
    voxel_mm3 = float(np.prod(mask.GetSpacing()))
    small = [lab for lab in stats.GetLabels() if stats.GetNumberOfPixels(lab) * voxel_mm3 <= max_volume_mm3]
    if not small:
        return mask
    lut = np.zeros(int(max(stats.GetLabels())) + 1, np.uint8)
    lut[small] = 1
    fill = sitk.GetImageFromArray(lut[sitk.GetArrayViewFromImage(cc)])
    fill.CopyInformation(mask)
    return sitk.Or(mask, fill)


def keep_pieces(mask: sitk.Image, min_fraction: float) -> tuple[sitk.Image, int, int]:
    """Keep connected pieces of at least ``min_fraction`` of the largest: (mask, kept, dropped)."""
    cc = sitk.RelabelComponent(sitk.ConnectedComponent(mask, True), sortByObjectSize=True)
    stats = sitk.LabelShapeStatisticsImageFilter()
    stats.Execute(cc)
    labels = stats.GetLabels()
    if not labels:
        return mask, 0, 0
    sizes = {lab: stats.GetNumberOfPixels(lab) for lab in labels}
    largest = max(sizes.values())
    keep = [lab for lab, s in sizes.items() if s >= min_fraction * largest]
    out = sitk.BinaryThreshold(cc, 1, max(keep), 1, 0)  # relabelled by size: kept ones are 1..k
    return out, len(keep), len(labels) - len(keep)


@stage(
    name="segment_ct",
    version="1",
    params=SegmentParams,
    consumes={"volume": "ct_volume"},
    produces=("labels",),
)
def segment_ct(volume: Volume, params: SegmentParams) -> LabelMap:
    """Segment a head CT into soft tissue (label 1) and bone (label 9) by HU thresholds.

    Parameters
    ----------
    volume : CT in HU.
    params : :class:`SegmentParams`.

    Returns
    -------
    LabelMap : on the CT grid; 0 background, 1 soft tissue (internal air
        filled), 9 bone (largest pieces, marrow filled).

    Raises
    ------
    InputError : nothing in the volume is above the skin threshold (not a
        head CT, or not in HU).
    """
    img = volume.image
    body = sitk.BinaryThreshold(img, params.skin_min_hu + 1, 32767, 1, 0)
    if not np.any(sitk.GetArrayViewFromImage(body)):
        raise InputError(
            None,
            f"no voxel of the CT is above {params.skin_min_hu} HU: it is empty, not in Hounsfield units, or not a CT.",
            "Check the series (a localizer or a blank series?) or stages.segment_ct.skin_min_hu.",
        )
    body, n_body = _largest_component(body)
    if n_body > 1:
        log.info("soft tissue: kept the largest of %d pieces (table, head-rest, noise dropped)", n_body)
    body = fill_body(body)
    bone = sitk.And(sitk.BinaryThreshold(img, params.bone_min_hu, 32767, 1, 0), body)
    if not np.any(sitk.GetArrayViewFromImage(bone)):
        raise InputError(
            None,
            f"no bone (>= {params.bone_min_hu} HU) inside the head.",
            "Check that the series is a head CT in HU, or lower stages.segment_ct.bone_min_hu.",
        )
    bone, kept, dropped = keep_pieces(bone, params.min_bone_piece_fraction)
    log.info("bone: kept %d piece(s), dropped %d small piece(s)", kept, dropped)
    bone = fill_small_holes(bone, params.max_marrow_hole_mm3)
    labels = sitk.Add(sitk.Cast(body, sitk.sitkUInt8), sitk.Cast(bone, sitk.sitkUInt8) * 8)  # 1 body, 9 bone
    labels.CopyInformation(img)
    return LabelMap(
        labels,
        {0: TISSUE_LABELS[0], 1: TISSUE_LABELS[1], 9: TISSUE_LABELS[9]},
        min_hu={"soft_tissue": params.skin_min_hu + 1, "bone": params.bone_min_hu},
    )
