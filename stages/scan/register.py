"""Where the head is in a surface scan, and the scan brought into the head frame (the paper's 3D-digitizer route).

A scanner writes the face in its own frame: any orientation, any position.

- :func:`locate_head` finds the generic head in the scan from any pose: a
  global search over the 60 rotations of the icosahedral group (no rotation
  is farther than 38° from one of them), each composed with a turn of 36°
  about the vertical (so the starts are at most ~20° apart, inside ICP's
  basin), two placements each (the scan's centroid on the template's whole
  head, or on its face, tried when the first finds nothing), a few rigid ICP steps per start on coarse samples,
  scored by how much of the *scan* the template explains (the template is a
  whole head, the scan often only a face); the best few refined with scale.
  With landmarks in the scan's frame (3 or more of the vocabulary's soft
  ones), a Umeyama fit to them replaces the search.
- :func:`profile_pose` refines the head frame -> scanner pose from the
  cephalogram's soft-tissue profile and soft landmarks (mid-sagittal points in
  the head frame, in mm): the scan's own symmetry plane fixes the three
  degrees of freedom the profile cannot see (across the plane, the turn and
  the roll), a trimmed point-to-plane ICP within the plane the other three.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
from pydantic import Field
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from pipeline.data import Mesh
from pipeline.stage import Params
from stages.mesh.geometry import grid_subsample, vertex_normals
from stages.model.register import Similarity, _Target, similarity_icp, umeyama

__all__ = [
    "HeadSearchSettings",
    "ScanRegistrationSettings",
    "explained_fraction",
    "locate_head",
    "plane_aligned",
    "profile_pose",
    "symmetry_plane",
]

log = logging.getLogger("headmodel.stages.scan.register")


class HeadSearchSettings(Params):
    """How the generic head is found in a scan in any pose (:func:`locate_head`), and when a scan is not
    a face. The defaults are tuned on synthetic and real face scans; each description says why."""

    search_sample_mm: float = Field(5.0, gt=0, description="Scan samples of the pose search (mm).")
    search_template_sample_mm: float = Field(9.0, gt=0, description="Template samples of the pose search (mm).")
    search_iterations: int = Field(
        6, ge=1, description="Rigid ICP steps per start: each start is within ~20 deg of the truth, and a few steps "
        "tell its basin.",
    )  # fmt: skip
    search_reach_mm: float = Field(25.0, gt=0, description="The pose search's first pairing reach (mm).")
    search_keep: int = Field(4, ge=1, description="How many of the best starts are refined with scale.")
    explain_reach_mm: float = Field(
        6.0, gt=0, description="A scan sample is explained by the placed template within this (mm): a head differs "
        "from the template by a few mm, by more only where the scan has what the template lacks (hair, shoulders).",
    )  # fmt: skip
    min_explained_fraction: float = Field(
        0.6, ge=0, le=1, description="A face scan is at least this much explained by the generic head at a "
        "plausible size; less, and the scan is refused as not a face (lower it for a scan that holds much besides "
        "the head).",
    )  # fmt: skip
    good_explained_fraction: float = Field(
        0.6, ge=0, le=1, description="A coarse start explaining this much has found the head (refined ones reach "
        "> 0.9): the search stops there.",
    )  # fmt: skip
    scale_range: tuple[float, float] = Field(
        (0.7, 1.4), description="A head is this many times the template's size (at least, at most)."
    )
    refine_rounds: int = Field(
        6, ge=1, description="The best start is refined in rounds of 25 ICP steps until it turns < 0.05 deg and "
        "moves < 0.05 mm, at most this many.",
    )  # fmt: skip


class ScanRegistrationSettings(Params):
    """How a scan's symmetry plane and the cephalograms' profile are registered to it
    (:func:`symmetry_plane`, :func:`profile_pose`)."""

    symmetry_rounds: int = Field(
        5, ge=1, description="Mirror-and-register rounds of the symmetry plane, until it turns < 0.05 deg (from "
        "10 deg off: 3 rounds).",
    )  # fmt: skip
    symmetry_min_matched: float = Field(
        0.9, ge=0, le=1, description="Below this matched fraction of the mirrored scan the plane is uncertain (a "
        "warning).",
    )  # fmt: skip
    profile_reach_mm: float = Field(15.0, gt=0, description="The ceph profile's ICP onto the scan: first reach (mm).")
    profile_min_reach_mm: float = Field(3.0, gt=0, description="... and its smallest reach (mm).")


#: the settings a scan is read and registered with unless its stage's parameters give others
DEFAULT_HEAD_SEARCH = HeadSearchSettings()
DEFAULT_SCAN_REGISTRATION = ScanRegistrationSettings()


def _starts() -> list[np.ndarray]:
    ico = Rotation.create_group("I").as_matrix()
    turn = Rotation.from_euler("z", 36.0, degrees=True).as_matrix()
    return [R for g in ico for R in (g, g @ turn)]


def explained_fraction(
    scan_pts: np.ndarray,
    scan_n: np.ndarray,
    model: Mesh,
    reach_mm: float,
    T: Similarity | None = None,
    tree: cKDTree | None = None,
    normals: np.ndarray | None = None,
) -> tuple[float, float]:
    """How much of the scan a placed model explains.

    Parameters
    ----------
    scan_pts : (N, 3) float ndarray
        Scan samples (mm, scanner frame).
    scan_n : (N, 3) float ndarray
        Their unit normals.
    model : Mesh
        The model in its own frame (the template skin, mm).
    reach_mm : float
        A sample within this of the placed model, with normals agreeing (dot > 0.5), is explained (mm).
    T : Similarity, optional
        The model's placement (model -> scanner); default the identity.
    tree : scipy.spatial.cKDTree, optional
        A tree of the unplaced model's vertices, to save time.
    normals : (V, 3) float ndarray, optional
        The unplaced model's vertex normals, to save time.

    Returns
    -------
    fraction : float
        The fraction of scan samples explained.
    mean_distance : float
        Their mean distance to the placed model (mm); infinite when none is explained.
    """
    T = T or Similarity.identity()
    inv = T.inverse()
    tree = tree or cKDTree(model.vertices_mm)
    mn = vertex_normals(model) if normals is None else normals
    d, j = tree.query(inv.apply(scan_pts), distance_upper_bound=reach_mm / T.scale)
    ok = np.isfinite(d)
    ok[ok] &= np.einsum("ij,ij->i", scan_n[ok] @ T.rotation, mn[j[ok]]) > 0.5  # normals into the model's frame
    return float(ok.mean()), float(d[ok].mean() * T.scale) if ok.any() else np.inf


def _coarse_rigid(
    src: np.ndarray, src_n: np.ndarray, tgt: _Target, T: Similarity, settings: HeadSearchSettings
) -> Similarity:
    """A few trimmed point-to-plane rigid ICP steps of template samples onto the scan (the search's inner loop)."""
    reach = settings.search_reach_mm
    for _ in range(settings.search_iterations):
        x = T.apply(src)
        d, j = tgt.tree.query(x, distance_upper_bound=reach)
        ok = np.isfinite(d)
        ok[ok] &= np.einsum("ij,ij->i", src_n[ok] @ T.rotation.T, tgt.normals[j[ok]]) > 0.5
        if ok.sum() < 20:
            return T
        q, n = tgt.points[j[ok]], tgt.normals[j[ok]]
        y = x[ok] - np.einsum("ij,ij->i", x[ok] - q, n)[:, None] * n
        dist = np.linalg.norm(y - x[ok], axis=1)
        keep = dist <= max(2.5 * float(np.median(dist)), 3.0)
        T = umeyama(src[ok][keep], y[keep], scale=False)
        reach = max(8.0, min(reach, 4.0 * float(np.median(dist)) + 2.0))
    return T


def locate_head(
    scan: Mesh, landmarks: dict[str, np.ndarray] | None = None, settings: HeadSearchSettings = DEFAULT_HEAD_SEARCH
) -> dict[str, Any]:
    """The generic head's similarity into the scan (template -> scanner, mm), from any pose.

    Without landmarks, the search of the module docstring: 120 rotations times two placements, a few
    rigid ICP steps each, scored by how much of the scan the template explains, the best few refined
    with scale and the best of them refined to convergence. With 3 or more landmarks of the template's
    vocabulary in the scan's frame, their similarity (:func:`~stages.model.register.umeyama`) is the
    start instead.

    Parameters
    ----------
    scan : Mesh
        The scan (mm, scanner frame).
    landmarks : dict of str to (3,) ndarray, optional
        Landmarks in the scan's frame (mm), by vocabulary name.
    settings : HeadSearchSettings, optional
        The search's samplings, reaches and acceptance limits.

    Returns
    -------
    dict
        ``Similarity.to_dict()`` plus ``mean_distance_mm`` (scan samples to the placed
        template), ``explained_fraction`` and ``how`` (search or landmarks).

    Raises
    ------
    ValueError
        The template explains too little of the scan (not a face), or at an implausible scale, with
        the figures.

    Examples
    --------
    >>> pose = locate_head(scan)  # doctest: +SKIP
    >>> pose["explained_fraction"], pose["how"]  # doctest: +SKIP
    (0.93, 'search')
    """
    from stages.model.generic import load_generic

    g = load_generic()
    skin_t = g.surfaces["skin"]
    tgt = _Target.of(scan, settings.search_sample_mm)
    sp, sn = tgt.points, tgt.normals  # the scan's samples (no field of view: all of them)
    tmpl = {"skin": skin_t}
    targets = {"skin": tgt}
    how = "search"
    tl = {p.name: np.asarray(p.position_mm) for p in g.landmarks.points}
    shared = [n for n in (landmarks or {}) if n in tl]
    if len(shared) >= 3:
        S0 = umeyama(np.array([tl[n] for n in shared]), np.array([landmarks[n] for n in shared]))  # type: ignore[index]
        cands = [S0]
        how = f"landmarks ({', '.join(shared)})"
    else:
        tv = skin_t.vertices_mm
        face = tv[(tv[:, 1] < 0.0) & (tv[:, 2] > -110.0)].mean(0)  # the part a frontal scanner sees (LPS: -y front)
        centres = (tv.mean(0), face)
        c_scan = sp.mean(0)
        t_tree, t_normals = cKDTree(tv), vertex_normals(skin_t)
        ti = grid_subsample(tv, settings.search_template_sample_mm)
        src, src_n = tv[ti], vertex_normals(skin_t)[ti]
        coarse: list[tuple[float, float, Similarity]] = []
        for c in centres:  # the face's centre only when the whole head's finds no head (a face-only scan)
            for R in _starts():
                T = _coarse_rigid(src, src_n, tgt, Similarity(1.0, R, c_scan - R @ c), settings)
                frac, dist = explained_fraction(sp, sn, skin_t, settings.explain_reach_mm, T, t_tree, t_normals)
                coarse.append((dist / max(frac, 1e-3) ** 2, frac, T))
            if max(x[1] for x in coarse) >= settings.good_explained_fraction:
                break
        coarse.sort(key=lambda x: x[0])
        cands = [T for _s, _f, T in coarse[: settings.search_keep]]
    best: tuple[float, Similarity, float, float] | None = None
    for init in cands:
        T, _d, _f = similarity_icp(tmpl, targets, init, iterations=25, scale=True, max_mm=settings.search_reach_mm)
        frac, dist = explained_fraction(sp, sn, skin_t, settings.explain_reach_mm, T)
        score = dist / max(frac, 1e-3) ** 2
        if best is None or score < best[0]:
            best = (score, T, frac, dist)
    assert best is not None
    # the best start, refined to the bottom of its basin (25 steps leave up to ~10° from a far start;
    # similarity_icp's own stop looks at scale and translation only, so it is rounds of it, checked here)
    T = best[1]
    for _ in range(settings.refine_rounds):
        T_new, _d, _f = similarity_icp(tmpl, targets, T, iterations=25, scale=True, max_mm=10.0)
        turn = float(np.degrees(np.arccos(np.clip((np.trace(T_new.rotation @ T.rotation.T) - 1) / 2, -1, 1))))
        moved = float(np.linalg.norm(T_new.translation_mm - T.translation_mm))
        T = T_new
        if turn < 0.05 and moved < 0.05:
            break
    frac, dist = explained_fraction(sp, sn, skin_t, settings.explain_reach_mm, T)
    lo, hi = settings.scale_range
    if frac < settings.min_explained_fraction or not (lo <= T.scale <= hi):
        raise ValueError(
            f"the generic head explains {100 * frac:.0f} % of it (at least {100 * settings.min_explained_fraction:.0f} "
            f"% expected) at a scale of {T.scale:.2f} (a head is {lo}-{hi} times the template)"
        )
    return {**T.to_dict(), "mean_distance_mm": round(dist, 3), "explained_fraction": round(frac, 3), "how": how}


def symmetry_plane(
    scan: Mesh, normal: np.ndarray, point: np.ndarray, settings: ScanRegistrationSettings = DEFAULT_SCAN_REGISTRATION
) -> tuple[np.ndarray, float, dict[str, Any]]:
    """The scan's plane of mirror symmetry (unit normal n, offset d: n·p = d), from a first guess.

    The scan is mirrored in the guessed plane and registered back onto itself (the trimmed
    point-to-plane ICP of the template fit, rigid): the composition X(p) = A p + b of the mirror and
    that registration is a reflection, whose plane is the symmetry plane: n is A's eigenvector of
    eigenvalue -1, d = n·b / 2. Asymmetric parts and one-sided holes are trimmed by the ICP. Rounds
    repeat from the plane found until it turns < 0.05 deg and moves < 0.05 mm; a low matched
    fraction is a warning.

    Parameters
    ----------
    scan : Mesh
        The scan (mm).
    normal : (3,) float ndarray
        The guessed plane's normal.
    point : (3,) float ndarray
        A point on the guessed plane (mm).
    settings : ScanRegistrationSettings, optional
        Rounds and the matched-fraction warning limit.

    Returns
    -------
    normal : (3,) float64 ndarray
        The plane's unit normal, on the side of ``normal``.
    offset : float
        d in n·p = d (mm).
    report : dict
        ``mirror_distance_mean_mm``, ``matched_fraction`` and ``rounds``.
    """
    n0 = np.asarray(normal, float) / np.linalg.norm(normal)
    n, d = n0, float(n0 @ point)
    tgt = _Target.of(scan, 2.0)
    c = scan.vertices_mm.mean(axis=0)
    dist, frac, rounds = np.inf, 0.0, 0
    # rounds: mirror in the plane found, register back; a far first guess converges over a few rounds
    for rounds in range(1, settings.symmetry_rounds + 1):  # noqa: B007 (reported)
        H = np.eye(3) - 2.0 * np.outer(n, n)  # p -> H p + 2 d n
        mirrored = Mesh(scan.vertices_mm @ H.T + 2.0 * d * n, scan.faces[:, ::-1], name="skin")
        T, dist, frac = similarity_icp(
            {"skin": mirrored}, {"skin": tgt}, Similarity.identity(), iterations=40, scale=False, max_mm=10.0
        )
        A = T.rotation @ H
        b = T.rotation @ (2.0 * d * n) + T.translation_mm
        w, vecs = np.linalg.eig(A)
        n_new = np.real(vecs[:, int(np.argmin(np.abs(w + 1.0)))])
        n_new /= np.linalg.norm(n_new)
        if n_new @ n < 0:
            n_new = -n_new
        d_new = float(n_new @ b) / 2.0
        turn = float(np.degrees(np.arccos(np.clip(n_new @ n, -1.0, 1.0))))
        shift = abs((d_new - n_new @ c) - (d - n @ c))  # the plane's move at the scan's centre
        n, d = n_new, d_new
        if turn < 0.05 and shift < 0.05:
            break
    if frac < settings.symmetry_min_matched:
        log.warning("the scan's symmetry plane is uncertain: only %.0f %% of the mirrored scan matches it", 100 * frac)
    return n, d, {
        "mirror_distance_mean_mm": round(float(dist), 3), "matched_fraction": round(float(frac), 3), "rounds": rounds,
    }  # fmt: skip


def _rotation_onto(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector ``a`` onto unit vector ``b``."""
    v, c = np.cross(a, b), float(a @ b)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K * (1.0 / (1.0 + c))


def plane_aligned(
    scan: Mesh, init: Similarity, settings: ScanRegistrationSettings = DEFAULT_SCAN_REGISTRATION
) -> tuple[Similarity, dict[str, Any]]:
    """``init`` turned and shifted least so that the head's mid-sagittal plane lies on the scan's symmetry plane.

    The head's x axis is turned onto the plane's normal (:func:`symmetry_plane`, started from
    ``init``'s x = 0 plane) and its origin moved onto the plane.

    Parameters
    ----------
    scan : Mesh
        The scan (mm).
    init : Similarity
        Head frame -> scanner, rigid (its scale is not used).
    settings : ScanRegistrationSettings, optional
        The symmetry plane's settings.

    Returns
    -------
    pose : Similarity
        Head frame -> scanner, scale 1.
    report : dict
        The symmetry plane's report.
    """
    R0, t0 = init.rotation, init.translation_mm
    n, d, rep = symmetry_plane(scan, R0[:, 0], t0, settings)
    Rb = _rotation_onto(R0[:, 0], n) @ R0  # head x -> the plane's normal, the rest as init's
    tb = t0 - (n @ t0 - d) * n  # the head frame's origin onto the plane
    return Similarity(1.0, Rb, tb), rep


def profile_pose(
    profile_head: np.ndarray,
    soft_head: np.ndarray,
    scan: Mesh,
    init: Similarity,
    settings: ScanRegistrationSettings = DEFAULT_SCAN_REGISTRATION,
) -> tuple[Similarity, dict[str, Any]]:
    """Head frame -> scanner pose from the ceph's profile points and soft landmarks (head frame, mm).

    The profile lies in the mid-sagittal plane, where by symmetry the skin's normals do too: its
    point-to-plane distances do not see a move across the plane (x), nor a turn about the vertical or
    the front-back axis. Those three come from the scan's own symmetry plane (:func:`symmetry_plane`,
    started from ``init``'s); the profile and the soft landmarks then fix the other three (up-down,
    front-back, the nod) by a trimmed rigid ICP within the plane. The soft landmarks weigh as much as
    the whole profile (few, but exact where a trace may wander).

    Parameters
    ----------
    profile_head : (K, 3) float ndarray
        The ceph's soft-tissue profile points (head frame, mm).
    soft_head : (L, 3) float ndarray
        The ceph's soft landmarks (head frame, mm); may be empty.
    scan : Mesh
        The scan (mm, scanner frame).
    init : Similarity
        A first head -> scanner pose.
    settings : ScanRegistrationSettings, optional
        Symmetry and profile ICP reaches.

    Returns
    -------
    pose : Similarity
        Head frame -> scanner, rigid.
    report : dict
        The symmetry plane's report, the number of points and their residual distances to the scan
        (mean, median, 95th percentile; mm).
    """
    base, rep_sym = plane_aligned(scan, init, settings)
    Rb, tb = base.rotation, base.translation_mm
    pts = np.vstack([profile_head, soft_head]) if len(soft_head) else profile_head
    w = np.r_[np.ones(len(profile_head)), np.full(len(soft_head), max(1.0, len(profile_head) / max(len(soft_head), 1)))]
    tree = cKDTree(scan.vertices_mm)
    normals = vertex_normals(scan)
    theta, ty, tz = 0.0, 0.0, 0.0
    reach = settings.profile_reach_mm

    def pose_of(theta: float, ty: float, tz: float) -> Similarity:
        c, s_ = np.cos(theta), np.sin(theta)
        P = np.array([[1.0, 0, 0], [0, c, -s_], [0, s_, c]])
        return Similarity(1.0, Rb @ P, tb + Rb @ np.array([0.0, ty, tz]))

    T = pose_of(theta, ty, tz)
    for _ in range(60):
        x = T.apply(pts)
        dist, j = tree.query(x, distance_upper_bound=reach)
        ok = np.isfinite(dist)
        if ok.sum() < 6:
            break
        q, nn = scan.vertices_mm[j[ok]], normals[j[ok]]
        y = x[ok] - np.einsum("ij,ij->i", x[ok] - q, nn)[:, None] * nn
        r = np.linalg.norm(y - x[ok], axis=1)
        keep = r <= max(3.0 * float(np.median(r)), 0.5)
        # the targets back in the head frame; a weighted 2D rigid fit in its y-z plane
        yh = T.inverse().apply(y[keep])[:, 1:]
        ph = pts[ok][keep][:, 1:]
        ww = w[ok][keep] / w[ok][keep].sum()
        mp, mq = ww @ ph, ww @ yh
        H = ((ph - mp) * ww[:, None]).T @ (yh - mq)
        dth = float(np.arctan2(H[0, 1] - H[1, 0], H[0, 0] + H[1, 1]))
        c, s_ = np.cos(dth), np.sin(dth)
        R2 = np.array([[c, -s_], [s_, c]])
        shift = mq - R2 @ mp  # head-frame (y, z) move, composed with the current in-plane pose
        cur = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
        t_cur = np.array([ty, tz])
        theta += dth
        ty, tz = (cur @ shift + t_cur).tolist()
        T = pose_of(theta, ty, tz)
        reach = max(settings.profile_min_reach_mm, min(reach, 4.0 * float(np.median(r)) + 1.0))
        if abs(dth) < 1e-6 and np.linalg.norm(shift) < 1e-4:
            break
    dd, _ = tree.query(T.apply(pts))
    return T, {
        "symmetry_plane": rep_sym,
        "points": len(pts),
        "residual_mean_mm": round(float(dd.mean()), 3),
        "residual_median_mm": round(float(np.median(dd)), 3),
        "residual_p95_mm": round(float(np.percentile(dd, 95)), 3),
    }
