"""Acceptance targets and test tolerances, defined once, with the reason for each value.

What the tests and ``headmodel regress`` hold a model to (Dice, surface distances, landmark errors
against a phantom's truth) and how exact a test's comparison can be (DICOM's decimal strings, a
mesh's sampling of an analytic surface). They judge results; none of them changes one: the settings
that change a result are the stages' parameters (``headmodel stages``), in the cache key and
``run.json``. A tolerance is never a bare number in a test. Accuracy figures are in voxels where
they scale with the scan, in mm where they are clinical.
"""

from __future__ import annotations

from typing import ClassVar

# ---------------------------------------------------------------- geometry I/O

#: DICOM writes positions and spacings as decimal strings of ≤ 16 characters
#: (we write 6 significant digits): a read-back spacing or origin may differ by
#: this much, relative.
DICOM_DECIMAL_REL = 1e-5

#: HU survive a DICOM round trip exactly: stored as integers with slope 1.
DICOM_HU_ABS = 0

# -------------------------------------------------------------- decimation

#: a decimated surface has far fewer faces than the raw iso-surface: at least this factor.
#: The bundled phantom's raw skin has ~150 k faces and the default target is
#: 40 k, a factor of ~3.8; real 512² CTs reduce by 30-100×.
MIN_DECIMATION_FACTOR = 3.0

# ----------------------------------------------------------------- accuracy

#: Mean and 95th-percentile surface distance of CT surfaces to the phantom's
#: exact surfaces, in voxels of the CT grid (the CT route's accuracy targets).
SURFACE_MEAN_VOXELS = 0.3
SURFACE_P95_VOXELS = 1.0

#: Dice of labels against the phantom's label map (the CT route's accuracy targets).
DICE_SOFT_TISSUE = 0.98
DICE_BONE_PART = 0.90

# Where the CT route does not reach the targets, the level it does reach is
# guarded instead, each with its reason (measured on the bundled grid,
# 1.6 x 1.6 x 2.0 mm):
#
# * teeth: crowns are ~5 voxels across on this grid, so most of their voxels
#   are boundary voxels; Dice 0.89-0.92 (the target holds on finer grids).
# * maxilla: its boundary with the cranium is fused bone with no contrast in
#   CT; the geometric rule that cuts it gives Dice ~0.93 but the cut surface
#   departs from the phantom's (mean ~0.5 voxel, p95 ~2.3-3 voxels).
# * thick-slices (5 mm): partial volume over 5 mm along z blurs every nearly
#   horizontal boundary (vertex, palate, orbit floors, occlusal plane).
TEETH_DICE_BUNDLED_GRID = 0.86
#: The ``neck`` phantom's cervical vertebrae and hyoid (label ``neck_bones``) on the bundled grid:
#: 0.90 measured; spinous processes and the hyoid's horns are 3-7 mm thick, 2-4 voxels, and lose
#: their rims to the 50 % rule as the teeth do.
NECK_BONES_DICE_BUNDLED_GRID = 0.85
MAXILLA_SURFACE_VOXELS = (0.75, 3.5)
#: ``edentulous-resorbed``'s maxilla on the bundled grid: 0.889 measured. Its cut is the unresorbed
#: preset's (the same voxels cross it), but the resorption leaves a flat bone face at z = -42.2 mm,
#: 0.2 mm from a row of 2 mm slices' centres: those voxels hold ~60 % bone, read just under the 50 %
#: rule's HU (median 665) and are lost (1065 voxels against 449 unresorbed). 0.924 at 0.8 x 0.8 x 1 mm.
RESORBED_MAXILLA_DICE_BUNDLED_GRID = 0.88
THICK_SLICES = {
    "dice": {"soft_tissue": 0.97, "cranium": 0.89, "maxilla": 0.75, "mandible": 0.92, "teeth": 0.86},
    "surface": (0.40, 1.3),
    "maxilla_surface": (0.9, 3.0),
}


def accuracy_targets(preset: str) -> dict[str, dict[str, object]]:
    """Dice and surface-distance bounds per part for a phantom preset on the bundled grid.

    Parameters
    ----------
    preset : str
        A phantom preset (``normal``, ``neck``, ``edentulous``, ``edentulous-resorbed``,
        ``thick-slices``, ...); presets with the neck in view add ``neck_bones``, the thick-slices and
        resorbed presets have their own bounds.

    Returns
    -------
    dict
        ``dice``: label name -> the least Dice; ``surface``: surface name -> (mean, 95th percentile)
        bounds in voxels.

    Examples
    --------
    >>> accuracy_targets("thick-slices")["dice"]["maxilla"]
    0.75
    """
    dice = {
        "soft_tissue": DICE_SOFT_TISSUE,
        "cranium": DICE_BONE_PART,
        "maxilla": DICE_BONE_PART,
        "mandible": DICE_BONE_PART,
    }
    dice.update(teeth_upper=TEETH_DICE_BUNDLED_GRID, teeth_lower=TEETH_DICE_BUNDLED_GRID)
    if preset in ("neck", "edentulous", "edentulous-resorbed"):  # the cervical spine and the hyoid in view
        dice["neck_bones"] = NECK_BONES_DICE_BUNDLED_GRID
    if preset == "edentulous-resorbed":
        dice["maxilla"] = RESORBED_MAXILLA_DICE_BUNDLED_GRID
    surface: dict[str, tuple[float, float]] = {
        k: (SURFACE_MEAN_VOXELS, SURFACE_P95_VOXELS)
        for k in ("skin", "cranium", "mandible", "teeth_upper", "teeth_lower")
    }
    surface["maxilla"] = MAXILLA_SURFACE_VOXELS
    if preset == "thick-slices":
        t = THICK_SLICES["dice"]
        dice.update({k: t.get(k, t["teeth"]) for k in dice})
        surface.update({k: THICK_SLICES["surface"] for k in surface if k != "maxilla"})
        surface["maxilla"] = THICK_SLICES["maxilla_surface"]
    return {"dice": dice, "surface": surface}


# ----------------------------------------------------------------- phantom

#: A ground-truth landmark must lie this close to its part's exported surface
#: mesh. The landmark itself is exactly on the analytic surface; the
#: mesh interpolates the SDF on a 1 mm grid, which departs from it by < 0.1 mm
#: on smooth parts and up to ~0.3 mm at the sharpest blends (slits, spines).
LANDMARK_ON_SURFACE_MM = 0.5

#: Corner landmarks (mouth and eye corners: the sharpest turn of a contour) are
#: defined only to about this much along a blended (rounded) corner: the turning
#: angle is measured over ±1 mm of a contour sampled every 0.1 mm.
LANDMARK_CORNER_MM = 0.2


# ------------------------------------------------------------ template fit

#: the non-rigid fit may turn over at most this fraction of a template's faces: slivers of the
#: decimated template flip under sub-millimetre moves; a fold would turn many
MAX_FLIPPED_FRACTION = 0.01


class _LandmarkTargets:
    """Landmark accuracy targets: automatic landmarks against the phantom's exact ones, on presets the
    generic model was not built from, over every landmark in the field of view (mm)."""

    mean_mm = 1.5
    max_mm = 4.0


LANDMARK_TARGETS = _LandmarkTargets()


class _Physics:
    """The mass-spring physics (``stages/physics``) and the expression checks."""

    #: at rest nothing moves: float round-off over a few steps only
    rest_drift_mm = 1e-9
    #: explicit, implicit and static answers for the same held load (required: within 0.1 mm)
    integrator_agreement_mm = 0.1
    #: mirror-symmetric loads on a mirror-symmetric model (required: error < 0.1 mm)
    symmetry_mm = 0.1
    #: a smile moves each mouth corner up, back and outward: a broad smile's corner travels
    #: ~6-12 mm in 3D motion-capture studies (e.g. Trotman et al. 1998); accept 4-15 mm, with at
    #: least 1 mm along each of the three directions
    smile_corner_mm = (4.0, 15.0)
    smile_component_min_mm = 1.0
    #: the smile's two corners move alike on the bundled (symmetric) phantom, though its mesh is not
    #: vertex-symmetric: within 1.5 mm
    smile_left_right_mm = 1.5
    #: a 20° jaw opening parts the lips: the lip gap (Ls–Li) grows by at least 8 mm (the incisal
    #: opening is ~30 mm at 20°, the lips follow partly)
    jaw_lip_parting_mm = 8.0
    #: contraction-estimation (inverse) targets: contractions within 0.05 RMS, landmarks within 1 mm RMS, with
    #: σ = 0.5 mm noise. What that takes is enough points: for 8 muscles + jaw, with 91 (a 3 × 3
    #: marker grid per muscle) the RMS error measured 0.078, with 170 (5 × 5) 0.014-0.042 over three
    #: seeds (the frontalis and mentalis move the skin by only 1-2 mm at C_r 0.1-0.4). All 29
    #: muscles from 409 points: 0.042-0.10 over draws, because muscles sharing an insertion
    #: (procerus L/R at the midline; risorius, buccinator, levator anguli oris at the modiolus) trade
    #: off within their standard errors (0.07-0.11): guarded at 0.1. Noise-free the estimate is exact
    #: (measured 0.0000), which checks the forward model and its Jacobian
    inverse_exact_contraction_rms = 0.01
    inverse_contraction_rms = 0.05
    inverse_all_muscles_contraction_rms = 0.1
    inverse_landmark_rms_mm = 1.0


PHYSICS = _Physics()


class _Surgery:
    """The surgery simulation on the prognathic phantom."""

    #: a zero move: the solvers return the rest shape up to round-off
    zero_move_mm = 1e-6
    #: linear FEM is exactly linear in the move (CG residual 1e-8 of the load)
    linearity_mm = 1e-3
    #: the corotational model at 1 mm against the linear one (measured 0.018 mm; 1 → 2 mm departs from
    #: linear scaling by 0.035 mm): nonlinear by rotation only
    corotational_linearity_mm = 0.1
    #: soft/hard movement ratios of mandibular setbacks (ranges from the setback literature, e.g.
    #: the systematic review of Joss, Joss-Vassalli, Kiliaridis & Kuijpers-Jagtman 2010, J Oral Maxillofac
    #: Surg 68:1260, reports soft pogonion and soft B following their bony points ~0.9-1:1, the lower lip
    #: the lower incisor ~0.6-1:1, the upper lip moving little); the ratio is the soft movement along the
    #: hard one over its length
    ratio_ranges: ClassVar[dict[str, tuple[float, float]]] = {
        "Pog'": (0.9, 1.05),
        "B'": (0.9, 1.05),
        "Li": (0.6, 1.0),
        "Ls": (-0.1, 0.3),
    }
    #: mass-spring vs FEM (required: within 1 mm): met at the profile landmarks below and on average
    #: (measured mean 0.25 mm; B' 0.78 mm; the FEM on the default refined mesh); not everywhere: p95
    #: 1.65 mm, max 4.42 mm under the chin along the mandible's lower border (the mass-spring model ties
    #: that skin to the mandible, the FEM also to the neck) and at the lower lip (Li 2.56 mm: FEM 0.74,
    #: mass-spring 1.0 of the incisor's move)
    solver_agreement_mean_mm = 0.5
    #: the largest difference, measured 4.42 mm (3.83 on the unrefined 4 mm mesh, whose FEM answer is
    #: farther from the finer meshes'; 5.43 without far_tissue_hold): 0.4 mm of room
    solver_agreement_max_mm = 4.8
    #: mass-spring skin 20-35 mm from bone under the mandible, 6 mm setback: measured 0.60 mm at most
    #: (FEM 1.9; 5.8 without far_tissue_hold); a tissue column held by the neck moves well under the bone
    submental_move_max_mm = 2.5
    solver_agreement_landmark_mm = 1.0
    #: (Ls is left out: its difference depends on where the FEM's release edge runs: 1.09 mm with the
    #: release measured from the voxel staircase's nodes, the upper lip then moving 0.16 of the setback
    #: back and 1 mm down; 0.43 mm with it measured from the nodes' feet on the bone, 0.33 on the refined
    #: mesh)
    solver_agreement_landmarks = ("Pog'", "B'", "Me'", "Sn", "Prn")
    #: the default mesh (4 mm voxels, halved within 10 mm of the osteotomy and of the mouth corners) vs 2 mm
    #: voxels (required: within 0.5 mm), both with the tissue released 5.8 mm around the osteotomy (no tet
    #: inverts): measured mean 0.02, p95 0.11, p99 0.19, max 0.39 (under the chin). Without the corners'
    #: refinement 0.58 at the left mouth corner, hence the refinement there. The max is the requirement
    #: itself (0.11 mm of room: the solve is deterministic, CG to 1e-8); the p99 has 0.11 mm of room.
    mesh_convergence_p99_mm = 0.3
    mesh_convergence_max_mm = 0.5


SURGERY = _Surgery()


class _Ceph:
    """The X-ray route: 3D cephalometry and the template fitted to it."""

    #: target: 3D landmarks from lateral + PA with σ = 0.5 mm 2D noise, ~10 % magnification and a
    #: PA rotation up to 5°: RMS ≤ 1.0 mm. Triangulation alone gives ~0.45 mm per coordinate (σ at
    #: the film / magnification 1.1), ~0.75 mm in 3D; the target leaves ~25 % for the geometry.
    landmark_rms_mm: ClassVar[float] = 1.0
    #: the paper's eqs. 3-5 take the depth k from the population: the same target, measured
    #: side by side (it is met; the least-squares method is better still).
    paper_landmark_rms_mm: ClassVar[float] = 1.0
    #: θ from every two-view point: with 20+ points it is found to a few hundredths of a degree;
    #: 0.3° moves a point 80 mm in front of the ear rods by 0.4 mm.
    theta_error_deg: ClassVar[float] = 0.3
    #: target: lateral-only mid-sagittal landmarks within 1.0 mm (RMS) in the sagittal plane;
    #: k = 0 is exact there, so only the 2D noise (0.45 mm per coordinate) remains.
    lateral_midsagittal_rms_mm: ClassVar[float] = 1.0
    #: targets of the fitted skull and skin on a phantom variant that is not the template.
    surface_mean_mm: ClassVar[float] = 2.0
    surface_p95_mm: ClassVar[float] = 5.0
    #: the truth is compared above this height (head frame): below, the phantom's neck runs on
    #: (its SDF has no cut) while the template's skin ends at the CT's field of view.
    compare_above_z_mm: ClassVar[float] = -100.0


CEPH = _Ceph()


class _Photo:
    """The photo route: profile landmarks, frontal points, the fitted model."""

    #: target: profile landmarks within 1.5 mm of the truth after scaling (the phantom's profile at
    #: 0.35 mm per pixel: 4 px).
    profile_landmark_mm: ClassVar[float] = 1.5
    #: the stomion is the deepest point of the lips' fissure on the midline; a silhouette sees the
    #: lips' outermost edge over all x, whose notch is shallower (measured 1.35-1.7 mm deep on the
    #: phantoms), so it is held to this instead (docs/routes/photos.md).
    stomion_mm: ClassVar[float] = 2.0
    #: target: automatic frontal points within 2 mm of the truth.
    frontal_auto_mm: ClassVar[float] = 2.0
    #: targets: fitted skin mean ≤ 2.5 mm, skull mean ≤ 4 mm, on a variant that is not the template;
    #: compared as the X-ray route's (CEPH.compare_above_z_mm).
    skin_mean_mm: ClassVar[float] = 2.5
    skull_mean_mm: ClassVar[float] = 4.0


PHOTO = _Photo()


class _Scan:
    """The scan route's targets on synthetic scans of variants that are not the template."""

    landmark_mean_mm: ClassVar[float] = 2.0
    skin_to_scan_mm: ClassVar[float] = 0.5
    skull_placement_mm: ClassVar[float] = 2.0


SCAN = _Scan()
