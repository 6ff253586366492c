"""The scan routes (the paper's 3D-digitizer route): the skin *is* the scan; the skull from cephalograms or depths.

``fit_scan_ceph`` (route ``scan_ceph``, accuracy medium-high):

1. the skull: the template's parts fitted to the 3D cephalometric landmarks
   (``stages.ceph.fit.fit_skull``, as the X-ray route), in the cephalograms'
   head frame;
2. the scan into that frame: the generic head found in the scan from any pose
   (``read_scan``'s ``locate_head``), then refined by the lateral
   cephalogram's soft-tissue profile and soft landmarks, which lie on the
   scan's mid-sagittal profile (``register.profile_pose``): the scan and the
   X-rays registered to each other;
3. the skin: the scan, cropped to the head (below the chin by more than
   ``neck_margin_mm`` and farther than ``crop_distance_mm`` from the placed
   template is not head), completed where the scanner saw nothing (neck, hair,
   the back of the head, the nostrils) by the template fitted to it
   (``stages.model.register.fit_template``): the template's skin, subdivided,
   each vertex moved onto the scan where the scan covers it, the uncovered
   ones carried along by a harmonic extension of those moves (no step at the
   scan's border). The result is closed (the FEM and the springs need it),
   carries the scan's colours (``rgb``) and a ``scanned`` flag, and is
   resampled adaptively by the shared ``decimate`` stage (dense at eyes, nose,
   lips);
4. landmarks: the soft ones found on the scan skin (``locate_landmarks``'s
   transfer and rules), the bony ones measured on the cephalograms.

``fit_scan`` (route ``scan``, accuracy medium-low): no cephalograms. The frame
is the generic head's (the found pose, rigid); the upper skull follows the
skin's fit; the mandible is placed under the scan's chin by published
soft-tissue depths (Stephan's T-Table, as the photo route), fitted as its own
part.
"""

from __future__ import annotations

import logging
from typing import Any, Literal

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from pydantic import Field

from pipeline.data import Cephalogram, InputPath, Landmark, Landmarks, Mesh
from pipeline.errors import StageError
from pipeline.stage import Params, stage
from stages.ceph.fit import bone_group, fit_skull, skull_from_ceph, subdivide
from stages.mesh.distance import closest_points
from stages.mesh.geometry import face_normals, vertex_normals
from stages.mesh.topology import compact, keep_large_pieces
from stages.model.register import Similarity, _edge_laplacian, umeyama, warp_points
from stages.model.register import fit_template as register_template
from stages.scan.register import ScanRegistrationSettings, plane_aligned, profile_pose

__all__ = ["ScanFitParams", "complete_skin", "fit_scan", "fit_scan_ceph"]

log = logging.getLogger("headmodel.stages.scan")


class ScanFitParams(Params):
    """How the scan becomes the model's skin and where the skull goes."""

    skin_subdivide: int = Field(
        2, ge=0, le=3, description="Linear subdivisions of the template's skin before it is moved onto the scan "
        "(each quadruples its 16 k faces; the shared decimation then resamples it adaptively).",
    )  # fmt: skip
    cover_distance_mm: float = Field(
        4.0, gt=0, description="A fitted skin vertex farther than this from the scan is not covered by it (mm)."
    )
    cover_tangential_mm: float = Field(
        1.0,
        gt=0,
        description="... nor one whose closest scan point lies this far off its normal (past the scan's border).",
    )
    neck_margin_mm: float = Field(30.0, gt=0, description="Scan below the soft menton by more than this is cut (mm).")
    crop_distance_mm: float = Field(
        25.0, gt=0, description="Scan farther than this from the placed template is not head (shoulders, props) (mm)."
    )
    profile: bool = Field(True, description="Register the scan to the cephalograms by the lateral soft profile.")
    registration: ScanRegistrationSettings = Field(
        default_factory=ScanRegistrationSettings,
        description="How the scan's symmetry plane and the cephalograms' profile are registered to it.",
    )
    skull_method: Literal["tps", "piecewise"] = Field(
        "tps", description="Skull fit to the ceph landmarks (scan_ceph route), as fit_ceph_model's."
    )
    tps_smoothing: float = Field(1000.0, ge=0, description="Thin-plate spline smoothing (as fit_ceph_model's).")
    depth_table: Literal["t-table", "template"] = Field(
        "t-table", description="Soft-tissue depths that place the mandible (scan route without cephalograms)."
    )


# --------------------------------------------------------------------------- the skin


def _harmonic_extension(faces: np.ndarray, n: int, known: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Per-vertex values (n, 3): ``values`` where ``known``, the harmonic (membrane) interpolation elsewhere."""
    out = np.zeros((n, values.shape[1]))
    out[known] = values
    unknown = ~known
    if not unknown.any() or not known.any():
        return out
    L = _edge_laplacian(faces, n)
    Luu = L[unknown][:, unknown].tocsc()
    rhs = -(L[unknown][:, known] @ values)
    # vertices in pieces with no known vertex (none on a closed skin) would make Luu singular: a tiny ridge
    lu = spla.splu(Luu + 1e-9 * sp.eye(Luu.shape[0], format="csc"))
    out[unknown] = lu.solve(np.asarray(rhs))
    return out


def complete_skin(fitted: Mesh, scan: Mesh, params: ScanFitParams) -> tuple[Mesh, dict[str, Any]]:
    """The fitted template skin, subdivided, moved onto the scan where the scan covers it.

    A vertex is covered when its closest scan point is within ``cover_distance_mm``, lies within
    ``cover_tangential_mm`` of its normal and the normals agree; the moves of the uncovered
    vertices are the harmonic extension of the covered ones' (no step at the scan's border).

    Parameters
    ----------
    fitted : Mesh
        The template skin fitted to the scan (head frame, mm).
    scan : Mesh
        The cropped scan in the same frame, with ``rgb`` when it has colour.
    params : ScanFitParams
        ``skin_subdivide`` and the cover limits (mm).

    Returns
    -------
    skin : Mesh
        The closed skin with point arrays ``rgb`` (the nearest scan colour, uint8 (N, 3), when the
        scan has colour) and ``scanned`` (uint8, 1 where the vertex lies on the scan).
    report : dict
        Faces, covered fraction, the mean move onto the scan (mm), the distance of the scan to the
        result (mean, 95th percentile; mm) and the fraction of scan vertices it explains.
    """
    fine = subdivide(fitted, params.skin_subdivide)
    v = fine.vertices_mm
    d, q, f = closest_points(v, scan)
    off = q - v
    n = vertex_normals(fine)
    along = np.einsum("ij,ij->i", off, n)
    tangential = np.linalg.norm(off - along[:, None] * n, axis=1)
    agree = np.einsum("ij,ij->i", n, face_normals(scan)[f]) > 0.5
    covered = (d <= params.cover_distance_mm) & (tangential <= params.cover_tangential_mm) & agree
    moves = _harmonic_extension(fine.faces, len(v), covered, off[covered])
    out_v = v + moves
    arrays: dict[str, np.ndarray] = {"scanned": covered.astype(np.uint8)}
    if "rgb" in scan.point_arrays:
        from scipy.spatial import cKDTree

        _, j = cKDTree(scan.vertices_mm).query(out_v)
        arrays["rgb"] = np.asarray(scan.point_arrays["rgb"])[j]
    skin = Mesh(out_v, fine.faces, arrays, name="skin")
    # how far the scan lies from the result (every scan vertex the result covers)
    ds, _, _ = closest_points(scan.vertices_mm, skin)
    near = ds <= params.cover_distance_mm
    rep = {
        "faces": skin.n_faces,
        "covered_fraction": round(float(covered.mean()), 3),
        "move_onto_scan_mean_mm": round(float(d[covered].mean()), 3) if covered.any() else None,
        "scan_to_skin_mean_mm": round(float(ds[near].mean()), 3) if near.any() else None,
        "scan_to_skin_p95_mm": round(float(np.percentile(ds[near], 95)), 3) if near.any() else None,
        "scan_vertices_explained": round(float(near.mean()), 3),
    }
    return skin, rep


def _crop(scan: Mesh, template_skin: Mesh, chin_z_mm: float, params: ScanFitParams) -> tuple[Mesh, dict[str, Any]]:
    """The scan (head frame) without neck/shoulders below the chin and what is far from the placed template."""
    c = scan.vertices_mm[scan.faces].mean(1)
    d, _, _ = closest_points(c, template_skin)
    keep = (c[:, 2] >= chin_z_mm - params.neck_margin_mm) & (d <= params.crop_distance_mm)
    out = compact(scan, keep)
    out, _ = keep_large_pieces(out, min_fraction=0.01)
    return out, {"faces_cropped": int((~keep).sum()), "faces_kept": out.n_faces}


def _scan_in_frame(scan: Mesh, head_to_scanner: Similarity) -> Mesh:
    inv = head_to_scanner.inverse()
    return Mesh(inv.apply(scan.vertices_mm), scan.faces, scan.point_arrays, name="scan")


def _skin_from_scan(
    scan_h: Mesh, params: ScanFitParams, chin_z_mm: float, placed_template: Mesh
) -> tuple[Mesh, Mesh, Any, dict[str, Any]]:
    """(final skin, the template skin fitted to the scan, the fit result, report) in the head frame."""
    from stages.model.generic import load_generic

    g = load_generic()
    cropped, rep_crop = _crop(scan_h, placed_template, chin_z_mm, params)
    init = umeyama(g.surfaces["skin"].vertices_mm, placed_template.vertices_mm)  # the found pose, in this frame
    res = register_template({"skin": g.surfaces["skin"]}, {"skin": cropped}, None, voxel_mm=1.0, init=init)
    fitted = res.surfaces["skin"]
    skin, rep_skin = complete_skin(fitted, cropped, params)
    return skin, fitted, res, {"crop": rep_crop, "template_fit": res.report, "skin": rep_skin, "scan": cropped}


def _landmarks(skin: Mesh, fitted_skin: Mesh, skull: dict[str, Mesh], res: Any) -> Landmarks:
    """The vocabulary's landmarks: soft ones on the scan skin (transfer + rules), bony ones on the skull."""
    from stages.model.fit import LandmarkParams, locate_landmarks

    rep = {
        "global": res.global_similarity.to_dict(),
        "parts": {"skin": res.report["parts"]["skin"], **{k: {"residual_mean_mm": 0.0} for k in skull}},
        "voxel_mm": 1.0,
    }
    return locate_landmarks(  # type: ignore[no-any-return]
        {"skin": skin, **skull}, {"skin": fitted_skin, **skull}, rep, params=LandmarkParams()
    )


def _replace(lms: Landmarks, new: dict[str, Landmark]) -> Landmarks:
    pts = [new.get(p.name, p) for p in lms.points]
    have = {p.name for p in pts}
    pts += [p for n, p in new.items() if n not in have]
    return Landmarks(tuple(pts), {k: v for k, v in lms.missing.items() if k not in new})


def _to_scanner(
    surfaces: dict[str, Mesh], lms: Landmarks, pose: Similarity, rep: dict[str, Any]
) -> tuple[dict[str, Mesh], Landmarks, dict[str, Any]]:
    """Everything from the head frame into the scan's own frame (the model overlays the scan, as the CT
    route's overlays the CT); the fit's similarity becomes template -> scanner."""
    out = {k: Mesh(pose.apply(m.vertices_mm), m.faces, m.point_arrays, name=k) for k, m in surfaces.items()}
    xyz = pose.apply(lms.as_array_mm().reshape(-1, 3))
    pts = tuple(
        Landmark(p.name, (float(q[0]), float(q[1]), float(q[2])), p.source, p.confidence)
        for p, q in zip(lms.points, xyz, strict=True)
    )
    S = Similarity.from_dict(rep["global"])
    t = pose.apply(S.translation_mm.reshape(1, 3))[0]
    rep["global"] = Similarity(S.scale, pose.rotation @ S.rotation, t).to_dict()
    rep["frame"] = "the scan's own frame (scanner), mm; registration.head_to_scanner maps the head frame into it"
    return out, Landmarks(pts, lms.missing), rep


def _with_user(
    out: tuple[dict[str, Mesh], Landmarks, dict[str, Any]], user: InputPath | None
) -> tuple[dict[str, Mesh], Landmarks, dict[str, Any]]:
    """User landmarks (in the scan's frame, mm, as the model) override the found ones, per landmark."""
    if user is None:
        return out
    from stages.model.fit import _user_landmarks

    surfaces, lms, rep = out
    given = _user_landmarks(user)
    rep["user_landmarks"] = sorted(given)
    return surfaces, _replace(lms, given), rep


# --------------------------------------------------------------------------- stages


@stage(
    name="fit_scan_ceph",
    version="5",
    params=ScanFitParams,
    consumes={
        "scan": "scan_surface",
        "scan_report": "report.scan",
        "ceph_landmarks": "ceph_landmarks",
        "ceph_report": "report.cephalometry",
        "cephalograms": "cephalograms",
        "user": "input.landmarks?",
    },
    produces=("surfaces_smooth", "landmarks", "report.fit"),
    route="scan_ceph",
)
def fit_scan_ceph(
    scan: Mesh,
    scan_report: dict[str, Any],
    ceph_landmarks: Landmarks,
    ceph_report: dict[str, Any],
    cephalograms: dict[str, Cephalogram],
    params: ScanFitParams,
    user: InputPath | None = None,
) -> tuple[dict[str, Mesh], Landmarks, dict[str, Any]]:
    """Skin from the scan, skull from the cephalograms, registered to each other (the scan's frame, mm).

    The skull is fitted to the cephalometric landmarks in the head frame; the scan is brought into
    that frame from the template's pose in it, refined by the lateral profile and the soft landmarks
    (:func:`~stages.scan.register.profile_pose`); the skin is the cropped scan completed by the
    template (:func:`complete_skin`). Soft landmarks are found on the skin, bony ones are the
    cephalograms' (mirrored partners at confidence 0.4), user landmarks override by name. Everything
    is returned in the scan's own frame, so the model overlays the scan.

    Parameters
    ----------
    scan : Mesh
        The cleaned scan (``scan_surface``), mm, scanner frame.
    scan_report : dict
        The scan reader's report (``report.scan``), with ``template_to_scan``.
    ceph_landmarks : Landmarks
        The 3D cephalometric landmarks (``ceph_landmarks``), head frame mm.
    ceph_report : dict
        The cephalometry's report (``report.cephalometry``), with ``cephalostat_to_head``.
    cephalograms : dict of str to Cephalogram
        The cephalograms (``cephalograms``), for the lateral profile.
    params : ScanFitParams
        Subdivision, cover and crop limits (mm), profile registration, skull method.
    user : InputPath, optional
        User landmarks in the scan's frame (``input.landmarks``).

    Returns
    -------
    surfaces : dict of str to Mesh
        ``skin`` (with ``rgb`` and ``scanned``) and the skull parts, scanner frame (mm).
    landmarks : Landmarks
        The landmarks, scanner frame (mm).
    report : dict
        Skull fit, registration (how, ``head_to_scanner``), crop, template fit, skin cover and
        ``global`` (template -> scanner).

    Raises
    ------
    StageError
        Too few bony cephalometric landmarks to fit the skull.
    InputError
        The user's landmark file cannot be read.

    Examples
    --------
    >>> from stages.scan.fit import fit_scan_ceph
    >>> surfaces, lms, report = fit_scan_ceph(scan, scan_report, ceph_lms, ceph_report, cephs,
    ...                                       neck_margin_mm=40.0)  # doctest: +SKIP
    >>> report["registration"]["how"]  # doctest: +SKIP
    'lateral profile (traced on the image, ...), 61 points) + 9 soft landmarks'
    """
    from stages.ceph.fit import profile_head_mm
    from stages.model.generic import load_generic

    g = load_generic()
    cs = skull_from_ceph(g, ceph_landmarks, params.skull_method, params.tps_smoothing, "fit_scan_ceph")
    tl, meas, bony_all, mirrored, sk = cs.template, cs.measured, cs.bony, cs.mirrored, cs.fit
    bony = [n for n in meas if tl[n][0] != "skin"]
    rep: dict[str, Any] = {"skull": sk.report, "mirrored_landmarks": mirrored}
    # the template's pose in the scan, as a first head -> scanner pose: its rigid part, about the bony fit
    S0 = Similarity.from_dict(scan_report["template_to_scan"])  # the template found in the scan
    soft = [n for n in meas if tl[n][0] == "skin"]
    soft_h = np.array([meas[n] for n in soft]).reshape(-1, 3)
    # the template's soft landmarks placed by S0 against the measured ones: the rigid start
    if len(soft) >= 3:
        start = umeyama(soft_h, S0.apply(np.array([tl[n][1] for n in soft])), scale=False)
    else:
        start = Similarity(1.0, S0.rotation, S0.translation_mm)
    how = "template pose"
    pose = start
    if params.profile:
        frame = ceph_report["cephalostat_to_head"]
        prof, how_p = profile_head_mm(
            cephalograms["lateral"], (np.array(frame["rotation"]), np.array(frame["origin_mm"])), 1.5
        )
        from stages.mesh.geometry import resample_polyline

        q = resample_polyline(prof, step=2.0) if prof is not None else np.zeros((0, 3))
        if len(q) + len(soft_h) >= 6:
            pose, rep["profile_registration"] = profile_pose(q, soft_h, scan, start, params.registration)
            how = f"lateral profile ({how_p}, {len(q)} points) + {len(soft)} soft landmarks"
    rep["registration"] = {"how": how, "head_to_scanner": pose.to_dict()}
    scan_h = _scan_in_frame(scan, pose)
    placed = Mesh(pose.inverse().apply(S0.apply(g.surfaces["skin"].vertices_mm)), g.surfaces["skin"].faces)
    chin = meas.get("Me'", meas.get("Me", np.array([0.0, 0.0, placed.vertices_mm[:, 2].min()])))
    skin, fitted, res, rs = _skin_from_scan(scan_h, params, float(chin[2]), placed)
    rep.update({k: v for k, v in rs.items() if k != "scan"})
    rep["global"] = res.global_similarity.to_dict()
    lms = _landmarks(skin, fitted, sk.surfaces, res)
    measured = {n: ceph_landmarks[n] for n in bony}
    measured.update(
        {n: Landmark(n, tuple(float(a) for a in bony_all[n]), "mirrored (symmetry)", 0.4) for n in mirrored}
    )
    lms = _replace(lms, measured)
    log.info(
        "scan + ceph: registered by %s (%s); skin covered %.0f %%, scan to skin %s mm; skull RMS %s mm",
        how, rep.get("profile_registration", {}).get("residual_median_mm", "-"),
        100 * rs["skin"]["covered_fraction"], rs["skin"]["scan_to_skin_mean_mm"], sk.report["landmark_rms_mm"],
    )  # fmt: skip
    return _with_user(_to_scanner({"skin": skin, **sk.surfaces}, lms, pose, rep), user)


@stage(
    name="fit_scan",
    version="4",
    params=ScanFitParams,
    consumes={"scan": "scan_surface", "scan_report": "report.scan", "user": "input.landmarks?"},
    produces=("surfaces_smooth", "landmarks", "report.fit"),
    route="scan",
)
def fit_scan(
    scan: Mesh, scan_report: dict[str, Any], params: ScanFitParams, user: InputPath | None = None
) -> tuple[dict[str, Mesh], Landmarks, dict[str, Any]]:
    """Skin from the scan; skull following it, the mandible placed by soft-tissue depths (the scan's frame, mm).

    The head frame is the template's found pose (rigid, unscaled) with its mid-sagittal plane on the
    scan's symmetry plane; the skin is the cropped scan completed by the template; the skull follows
    the skin's fit, and the mandible's landmarks are placed under the scan's soft landmarks by the
    depth table before the skull is fitted to them. Everything is returned in the scan's own frame.

    Parameters
    ----------
    scan : Mesh
        The cleaned scan (``scan_surface``), mm, scanner frame.
    scan_report : dict
        The scan reader's report (``report.scan``), with ``template_to_scan``.
    params : ScanFitParams
        Subdivision, cover and crop limits (mm), symmetry registration, ``depth_table``.
    user : InputPath, optional
        User landmarks in the scan's frame (``input.landmarks``).

    Returns
    -------
    surfaces : dict of str to Mesh
        ``skin`` and the skull parts, scanner frame (mm).
    landmarks : Landmarks
        The landmarks, scanner frame (mm).
    report : dict
        Registration, crop, template fit, skin cover, skull fit (with the landmarks placed by depth)
        and ``global``.

    Raises
    ------
    StageError
        The skull cannot be fitted to the landmarks.
    InputError
        The user's landmark file cannot be read.

    Examples
    --------
    >>> from stages.io.scan_files import read_scan
    >>> from stages.scan.fit import fit_scan
    >>> scan, scan_report = read_scan(InputPath(Path("data/face.ply"), "scan"))  # doctest: +SKIP
    >>> surfaces, lms, report = fit_scan(scan, scan_report, depth_table="template")  # doctest: +SKIP
    """
    from stages.model.generic import load_generic
    from stages.photo.fit import _depths

    g = load_generic()
    tl = {p.name: (p.source, np.asarray(p.position_mm)) for p in g.landmarks.points}
    S0 = Similarity.from_dict(scan_report["template_to_scan"])  # the template found in the scan

    # the template's frame, unscaled (the patient's mm), its mid-sagittal plane on the scan's symmetry plane
    pose, rep_plane = plane_aligned(scan, Similarity(1.0, S0.rotation, S0.translation_mm), params.registration)
    scan_h = _scan_in_frame(scan, pose)
    placed = Mesh(S0.scale * g.surfaces["skin"].vertices_mm, g.surfaces["skin"].faces)
    chin_z = float(S0.scale * tl["Me'"][1][2])
    skin, fitted, res, rs = _skin_from_scan(scan_h, params, chin_z, placed)
    how = scan_report["template_to_scan"].get("how", "search") + " + symmetry plane"
    rep: dict[str, Any] = {"registration": {"how": how, "head_to_scanner": pose.to_dict(), "symmetry_plane": rep_plane}}
    rep.update({k: v for k, v in rs.items() if k != "scan"})
    rep["global"] = res.global_similarity.to_dict()
    # the skull follows the skin's fit: the similarity, then the skin's own non-rigid moves carried inward
    S = res.global_similarity
    rest = S.apply(g.surfaces["skin"].vertices_mm)
    glob = {
        k: Mesh(warp_points(S.apply(m.vertices_mm), rest, fitted.vertices_mm, sigma_mm=15.0, k=24), m.faces, name=k)
        for k, m in g.surfaces.items()
        if k != "skin"
    }
    soft_l = _landmarks(skin, fitted, {}, res)
    soft3 = {p.name: np.asarray(p.position_mm) for p in soft_l.points if tl[p.name][0] == "skin"}
    moved = g.landmark_positions(glob)
    bony = {n: moved[n] for n in moved if tl[n][0] != "skin"}
    depth = _depths(tl, params.depth_table, S.scale)
    from stages.ceph.fit import DEPTH_PAIRS

    placed_by_depth = []
    for s_name, b_name in DEPTH_PAIRS:
        if s_name in soft3 and b_name in depth and b_name in bony and bone_group(tl[b_name][0]) == "lower":
            # the depth's direction: the template's, bone -> skin, turned with the fit (the warped skull's own
            # bone -> skin line would carry the template's mandible position into the placement)
            u = S.rotation @ (tl[s_name][1] - tl[b_name][1])
            u /= max(np.linalg.norm(u), 1e-9)
            bony[b_name] = soft3[s_name] - depth[b_name] * u
            placed_by_depth.append(b_name)
    try:
        sk = fit_skull(glob, {n: (tl[n][0], moved.get(n, tl[n][1])) for n in tl}, bony, "tps", 0.0)
    except ValueError as exc:
        raise StageError("fit_scan", None, str(exc)) from None
    rep["skull"] = {**sk.report, "placed_by_depth": placed_by_depth, "depth_table": params.depth_table}
    lms = _landmarks(skin, fitted, sk.surfaces, res)
    log.info(
        "scan (no cephalograms): skin covered %.0f %%, scan to skin %s mm; mandible placed by %s depths at %s",
        100 * rs["skin"]["covered_fraction"], rs["skin"]["scan_to_skin_mean_mm"], params.depth_table,
        ", ".join(placed_by_depth) or "none",
    )  # fmt: skip
    return _with_user(_to_scanner({"skin": skin, **sk.surfaces}, lms, pose, rep), user)
