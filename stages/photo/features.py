"""The frontal photo's 63 feature points (the paper's photo route): vocabulary, layouts mapped onto it, detection.

Vocabulary (pixels, column x and row y from the top-left pixel's centre; a
photo facing the patient, so the patient's right is the image's left):

* ``eye_R_01..12``, ``eye_L_01..12``: 6 points on the upper lid margin (01-06)
  and 6 on the lower (07-12), each run from the medial to the lateral corner,
  at 4, 22.4, 40.8, 59.2, 77.6 and 96 % of the corners' horizontal distance
  (``EYE_FRACTIONS``); the corners themselves are the contour's extremes.
* ``nose_01..05``: alare right, right alar base (midway alare–subnasale),
  subnasale, left alar base, alare left.
* ``mouth_01..17``: the vermilion border (outer lip contour) where it meets
  17 rays from the mouth's centre (the ring's area centroid: the corners'
  midpoint lies outside the ring of a smiling mouth) at angles
  -180°, -180° + 360°/17, ... in image coordinates (row down): from the right
  corner over the upper lip to the left corner and back along the lower lip.
* ``outline_01..17``: the lower face outline from the patient's right to the
  left round the chin, at equal arc length. Where its ends lie depends on the
  source (the phantom: below the ears; the 68-point layout: its jaw points;
  MediaPipe: from the oval's points level with the alae), so the outline is
  fitted as a silhouette (sliding) and compared with the truth as a contour.

Sources: our own names (CSV ``name,x_px,y_px`` or a JSON ``points_px``), the
iBUG/300-W 68-point ``.pts`` layout (:func:`from_ibug68`), MediaPipe's
478-point face mesh (:func:`from_mediapipe`, the optional ``photo`` extra).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from pipeline.errors import InputError

__all__ = [
    "EYE_FRACTIONS",
    "FRONTAL_GROUPS",
    "FRONTAL_NAMES",
    "contour_distance_px",
    "detect_mediapipe",
    "from_ibug68",
    "from_mediapipe",
    "frontal_name",
    "photo_landmarks",
    "read_pts",
]

log = logging.getLogger("headmodel.stages.photo")

FRONTAL_GROUPS: dict[str, int] = {"eye_R": 12, "eye_L": 12, "nose": 5, "mouth": 17, "outline": 17}
FRONTAL_NAMES: tuple[str, ...] = tuple(f"{g}_{i:02d}" for g, n in FRONTAL_GROUPS.items() for i in range(1, n + 1))
EYE_FRACTIONS = (np.linspace(-0.92, 0.92, 6) + 1.0) / 2.0
MOUTH_ANGLES_RAD = np.linspace(-np.pi, np.pi, 17, endpoint=False)
_NAMES = set(FRONTAL_NAMES)
PTS_ORIGIN_PX = 1.0  # the .pts files' top-left pixel centre (1-based, MATLAB's), ours is 0


def frontal_name(label: str) -> str | None:
    """Our frontal feature-point name for a label, or None (labels are case-sensitive for R/L).

    Parameters
    ----------
    label : str
        A label from a point file (surrounding blanks ignored).

    Returns
    -------
    str or None
        The name when it is one of :data:`FRONTAL_NAMES`.

    Examples
    --------
    >>> frontal_name(" eye_R_01 "), frontal_name("eye_r_01")
    ('eye_R_01', None)
    """
    s = label.strip()
    return s if s in _NAMES else None


# ----------------------------------------------------------------------------- resampling


def _lid(poly: np.ndarray) -> np.ndarray:
    """6 points on a lid polyline (medial -> lateral corner) at EYE_FRACTIONS of the horizontal span."""
    poly = np.asarray(poly, float)
    x0, x1 = poly[0, 0], poly[-1, 0]
    xs = x0 + EYE_FRACTIONS * (x1 - x0)
    s = np.sign(x1 - x0) or 1.0  # np.interp needs increasing x
    order = np.argsort(s * poly[:, 0], kind="stable")
    px = s * poly[order, 0]
    return np.column_stack([xs, np.interp(s * xs, px, poly[order, 1])])


def ray_hits(centre: np.ndarray, ring: np.ndarray, angles: np.ndarray) -> list[tuple[int, float, np.ndarray]]:
    """Where rays from ``centre`` at ``angles`` (image coordinates) leave the closed polygon ``ring``.

    Parameters
    ----------
    centre : (2,) float ndarray
        The rays' origin (px).
    ring : (K, 2) float ndarray
        The closed polygon (px), its last vertex joined to its first.
    angles : (R,) float ndarray
        The rays' angles (rad; image coordinates, rows down).

    Returns
    -------
    list of tuple of (int, float, (2,) ndarray)
        Per ray: the edge index k, the position u along edge k -> k+1, and the point (px) of its
        farthest crossing.

    Raises
    ------
    ValueError
        A ray meets no edge (the contour does not surround its centre).

    Examples
    --------
    >>> square = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
    >>> ray_hits(np.array([1.0, 1.0]), square, np.array([0.0]))
    [(1, 0.5, array([2., 1.]))]
    """
    a, b = ring, np.roll(ring, -1, axis=0)
    e = b - a
    w = a - centre
    out = []
    for ang in angles:
        d = np.array([np.cos(ang), np.sin(ang)])
        den = d[0] * e[:, 1] - d[1] * e[:, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (w[:, 0] * e[:, 1] - w[:, 1] * e[:, 0]) / den  # along the ray
            u = (w[:, 0] * d[1] - w[:, 1] * d[0]) / den  # along the edge
        ok = np.nonzero(np.isfinite(t) & (t > 0) & (u >= 0) & (u <= 1))[0]
        if not len(ok):
            raise ValueError("the mouth contour does not surround its centre")
        k = int(ok[np.argmax(t[ok])])
        out.append((k, float(u[k]), centre + t[k] * d))
    return out


def _ray_polygon(centre: np.ndarray, ring: np.ndarray, angles: np.ndarray) -> np.ndarray:
    return np.array([p for _k, _u, p in ray_hits(centre, ring, angles)])


def centroid(ring: np.ndarray) -> np.ndarray:
    """Area centroid of a closed polygon; the vertex mean when it is degenerate.

    Parameters
    ----------
    ring : (K, 2) float ndarray
        The polygon's vertices in order.

    Returns
    -------
    (2,) float64 ndarray
        The centroid.

    Examples
    --------
    >>> centroid(np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]]))
    array([1., 1.])
    """
    x, y = ring[:, 0], ring[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    a = cross.sum() / 2
    if abs(a) < 1e-9:
        return ring.mean(0)
    return np.array([((x + xn) * cross).sum(), ((y + yn) * cross).sum()]) / (6 * a)


def _assemble(
    eyes: dict[str, tuple[np.ndarray, np.ndarray]],
    al_r: np.ndarray,
    sn: np.ndarray,
    al_l: np.ndarray,
    mouth_ring: np.ndarray,
    outline: np.ndarray,
    resample_outline: bool = True,
) -> dict[str, tuple[float, float]]:
    from stages.mesh.geometry import resample_polyline

    pts: dict[str, np.ndarray] = {}
    for side, (upper, lower) in eyes.items():
        for i, p in enumerate(np.vstack([_lid(upper), _lid(lower)]), 1):
            pts[f"eye_{side}_{i:02d}"] = p
    for i, p in enumerate([al_r, (al_r + sn) / 2, sn, (al_l + sn) / 2, al_l], 1):
        pts[f"nose_{i:02d}"] = p
    for i, p in enumerate(_ray_polygon(centroid(mouth_ring), mouth_ring, MOUTH_ANGLES_RAD), 1):
        pts[f"mouth_{i:02d}"] = p
    for i, p in enumerate(resample_polyline(outline, n=17) if resample_outline else outline, 1):
        pts[f"outline_{i:02d}"] = p
    return {k: (float(v[0]), float(v[1])) for k, v in pts.items()}


# ------------------------------------------------------------------------- 68-point layout


def from_ibug68(p68: np.ndarray) -> dict[str, tuple[float, float]]:
    """Our 63 points from the iBUG/300-W 68-point layout.

    Jaw 0-16 are the outline (patient's right to left); 31-35 the lower nose
    (their 33 is the subnasale, 31/35 the alae); eyes 36-41 (right: 36 lateral
    corner, 37-38 upper lid, 39 medial corner, 40-41 lower lid) and 42-47
    (left: 42 medial, 43-44 upper, 45 lateral, 46-47 lower) resampled onto our
    lid fractions; the outer lip 48-59 (48 right corner, 51 top, 54 left
    corner, 57 bottom) is the mouth ring.

    Parameters
    ----------
    p68 : (68, 2) float ndarray
        The points (column, row) px in our convention: 0-based from the top-left pixel's centre, as
        :func:`read_pts` returns them.

    Returns
    -------
    dict of str to (float, float)
        Our 63 names -> (column, row) px.
    """
    p = np.asarray(p68, float).reshape(68, 2)
    eyes = {
        "R": (p[[39, 38, 37, 36]], p[[39, 40, 41, 36]]),
        "L": (p[[42, 43, 44, 45]], p[[42, 47, 46, 45]]),
    }
    # the jaw points are the outline as they are
    pts = _assemble(eyes, p[31], p[33], p[35], p[48:60], p[0:17], resample_outline=False)
    # the layout's own nose points: 32 and 34 are the alar bases
    pts["nose_02"], pts["nose_04"] = tuple(map(float, p[32])), tuple(map(float, p[34]))  # type: ignore[assignment]
    return pts


def read_pts(path: str | Path) -> np.ndarray:
    """The points of an iBUG ``.pts`` file (``version: 1``, ``n_points: N``, ``{ ... }``).

    The file's coordinates are 1-based (MATLAB's: the top-left pixel's centre is (1, 1), as the
    300-W annotations are made and as menpo and other readers take them); they are returned in our
    convention, 0-based, so 1 px less on each axis.

    Parameters
    ----------
    path : str or pathlib.Path
        The ``.pts`` file.

    Returns
    -------
    (68, 2) float64 ndarray
        (column, row) px, 0-based.

    Raises
    ------
    InputError
        The file is not in that format, its count disagrees with ``n_points``, it has other than 68
        points, or a point is not finite (the file named).

    Examples
    --------
    >>> p68 = read_pts("data/s01/frontal.pts")  # doctest: +SKIP
    >>> pts = from_ibug68(p68)  # doctest: +SKIP
    """
    p = Path(path)
    fix = "Give an iBUG .pts file: 'version: 1', 'n_points: 68', then '{', 68 lines 'x y', '}'."
    try:
        lines = [ln.strip() for ln in p.read_text(errors="replace").splitlines() if ln.strip()]
        n = int(next(ln for ln in lines if ln.lower().startswith("n_points")).split(":")[1])
        body = lines[lines.index("{") + 1 : lines.index("}")]
        pts = np.array([[float(a) for a in ln.split()[:2]] for ln in body], float)
    except (StopIteration, ValueError, IndexError) as exc:
        raise InputError(p, f"is not an iBUG .pts file ({exc}).", fix) from None
    if len(pts) != n:
        raise InputError(p, f"says n_points: {n} but lists {len(pts)} points.", fix)
    if n != 68:
        raise InputError(p, f"has {n} points; only the 68-point layout is mapped onto our 63.", fix)
    if not np.isfinite(pts).all():
        raise InputError(p, "holds a point that is not finite.", fix)
    return pts - PTS_ORIGIN_PX


# --------------------------------------------------------------------------------- MediaPipe

# MediaPipe face mesh indices (canonical topology, patient's right = image left = "R")
_MP_EYE = {
    "R": ([133, 173, 157, 158, 159, 160, 161, 246, 33], [133, 155, 154, 153, 145, 144, 163, 7, 33]),
    "L": ([362, 398, 384, 385, 386, 387, 388, 466, 263], [362, 382, 381, 380, 374, 373, 390, 249, 263]),
}
_MP_LIPS_OUTER = [61, 185, 40, 39, 37, 0, 267, 269, 270, 409, 291, 375, 321, 405, 314, 17, 84, 181, 91, 146]
_MP_OVAL = [10, 338, 297, 332, 284, 251, 389, 356, 454, 323, 361, 288, 397, 365, 379, 378, 400, 377, 152]
_MP_OVAL += [148, 176, 149, 150, 136, 172, 58, 132, 93, 234, 127, 162, 21, 54, 103, 67, 109]
_MP_AL_R, _MP_AL_L, _MP_SN = 64, 294, 2

# The mesh's face oval (its boundary vertices) runs inside the face's visible contour at the cheeks and
# the jaw's sides, where annotators draw the jaw line: on menpo's annotated faces (iBUG 68, the jaw's
# points between the alae's rows, annotation outside) by +4 to +9 mm along lenna's jaw (+6 at the chin),
# -2 to +6 on takeo's (~0 at the chin), more on the 3/4 view. The lower oval's offsets
# from the face's midline (the medial eye corners' midpoint, across the eyes' axis) are widened by
# this fraction: outline error (mean mm at the population eye distance, tests/bench/bench_faces.py)
# lenna 5.93 -> 4.53, takeo 2.28 -> 1.00, breakingbad 10.92 -> 9.50, einstein 6.22 -> 4.40 at 0.05
# (a plain x scaling, 0.04 / 0.06 / 0.08, on saved meshes: lenna 4.57 / 4.31 / 4.31, takeo 1.50 /
# 1.42 / 1.63: all improve up to 0.06, takeo gets worse beyond); the phantoms' 9.8 / 10.2 unchanged
# (their miss is the chin's height).
MP_OVAL_WIDENING = 0.05


def from_mediapipe(p478: np.ndarray) -> dict[str, tuple[float, float]]:
    """Our 63 points from MediaPipe's face mesh.

    Lids: the mesh's eye contours (medial -> lateral corner); nose: its alae
    (64, 294) and subnasale (2); mouth: the outer lip ring; outline: the face
    oval from the right side down round the chin (152) to the left side,
    between its points level with the alae, widened by ``MP_OVAL_WIDENING``.

    Parameters
    ----------
    p478 : (468, 2) or (478, 2) float ndarray
        The mesh's points (column, row) px.

    Returns
    -------
    dict of str to (float, float)
        Our 63 names -> (column, row) px.
    """
    p = np.asarray(p478, float)
    eyes = {s: (p[u], p[lo]) for s, (u, lo) in _MP_EYE.items()}
    oval = p[_MP_OVAL]
    chin = _MP_OVAL.index(152)
    # the lower oval, patient's right (image left) -> chin -> left, cut at the alae's row
    right_side = oval[chin:][::-1]  # 109 ... 234 ... 152 reversed: from the top right down to the chin
    left_side = oval[: chin + 1]  # 10 ... 454 ... 152
    row = 0.5 * (p[_MP_AL_R, 1] + p[_MP_AL_L, 1])

    def below(side: np.ndarray) -> np.ndarray:
        i = int(np.argmax(side[:, 1] >= row))
        if i == 0:
            return side
        a, b = side[i - 1], side[i]
        f = (row - a[1]) / max(b[1] - a[1], 1e-9)
        return np.vstack([a + f * (b - a), side[i:]])

    lower = np.vstack([below(right_side), below(left_side)[::-1][1:]])
    # widened across the face (MP_OVAL_WIDENING), about its midline, in the eyes' axis (a rolled head)
    (r_med, *_, r_lat), (l_med, *_, l_lat) = _MP_EYE["R"][0], _MP_EYE["L"][0]  # lids run medial -> lateral
    mid = 0.5 * (p[r_med] + p[l_med])
    across = p[l_lat] - p[r_lat]  # the right eye's lateral corner -> the left eye's
    across /= max(float(np.linalg.norm(across)), 1e-9)
    lower = lower + MP_OVAL_WIDENING * ((lower - mid) @ across)[:, None] * across
    return _assemble(eyes, p[_MP_AL_R], p[_MP_SN], p[_MP_AL_L], p[_MP_LIPS_OUTER], lower)


# A face the mesh's own (short-range) detector misses because it is small in the photo (a full figure,
# a distant camera) is looked for by MediaPipe's full-range detector and the mesh fitted on a crop of it:
# the box grown by this fraction of its size on every side (the mesh wants the whole head, the box holds
# the eyes to the mouth). On menpo's einstein (the face 84 px wide in 817) 0.6 gave a 198 px crop.
FULL_RANGE_CROP_MARGIN = 0.6


def _mesh_points(landmarks, w: float, h: float, x0: float = 0.0, y0: float = 0.0) -> np.ndarray:
    return np.array([[x0 + q.x * w, y0 + q.y * h] for q in landmarks.landmark], float)


def _mesh_on_full_range_crop(fm, img: np.ndarray, name: str) -> np.ndarray | None:
    """The mesh (px of ``img``) fitted by ``fm`` on a crop round the full-range detector's most confident
    face (``FULL_RANGE_CROP_MARGIN``), or None when it finds none or the mesh fails on the crop."""
    from mediapipe.python.solutions.face_detection import FaceDetection

    h, w = img.shape[:2]
    with FaceDetection(model_selection=1, min_detection_confidence=0.5) as fd:
        found = fd.process(img).detections or []
    if not found:
        return None
    best = max(found, key=lambda d: d.score[0])
    b = best.location_data.relative_bounding_box
    bx, by, bw, bh = b.xmin * w, b.ymin * h, b.width * w, b.height * h
    m = FULL_RANGE_CROP_MARGIN
    x0, y0 = int(max(0.0, bx - m * bw)), int(max(0.0, by - m * bh))
    x1, y1 = int(min(w, bx + (1 + m) * bw)), int(min(h, by + (1 + m) * bh))
    if x1 - x0 < 8 or y1 - y0 < 8:
        return None
    res = fm.process(np.ascontiguousarray(img[y0:y1, x0:x1]))
    if not res.multi_face_landmarks:
        return None
    log.info(
        "%s: the face is small in the photo (%.0f px wide); found by the full-range detector (score %.2f), "
        "the mesh fitted on a %d x %d px crop of it", name, bw, best.score[0], x1 - x0, y1 - y0,
    )  # fmt: skip
    return _mesh_points(res.multi_face_landmarks[0], x1 - x0, y1 - y0, x0, y0)


def detect_mediapipe(image_rgb: np.ndarray, source: str | Path) -> tuple[dict[str, tuple[float, float]], np.ndarray]:
    """Detect the face mesh on an RGB photo: our 63 points and the mesh.

    The mesh's own detector finds faces that fill a good part of the photo; when it finds none, the
    full-range detector (faces up to ~5 m from the camera) looks for one, and the mesh is fitted on
    a crop round the most confident (``FULL_RANGE_CROP_MARGIN``), its points mapped back.

    Parameters
    ----------
    image_rgb : (H, W, 3) uint8 ndarray
        The photo.
    source : str or pathlib.Path
        The photo's file, named in the error and the log.

    Returns
    -------
    points : dict of str to (float, float)
        Our 63 names -> (column, row) px.
    mesh : (478, 2) float64 ndarray
        The face mesh's points (px).

    Raises
    ------
    InputError
        Neither detector finds a face (``source`` named).

    Examples
    --------
    >>> pts, mesh = detect_mediapipe(read_photo_image(Path("frontal.jpg")), "frontal.jpg")  # doctest: +SKIP
    >>> len(pts), mesh.shape  # doctest: +SKIP
    (63, (478, 2))
    """
    import os

    os.environ.setdefault("GLOG_minloglevel", "2")  # MediaPipe's C++ logging to stderr
    from mediapipe.python.solutions.face_mesh import FaceMesh

    img = np.ascontiguousarray(np.asarray(image_rgb, np.uint8)[..., :3])
    h, w = img.shape[:2]
    with FaceMesh(static_image_mode=True, max_num_faces=1, refine_landmarks=True) as fm:
        res = fm.process(img)
        if res.multi_face_landmarks:
            mesh = _mesh_points(res.multi_face_landmarks[0], w, h)
        else:
            mesh = _mesh_on_full_range_crop(fm, img, Path(source).name)
    if mesh is None:
        raise InputError(
            source,
            "MediaPipe finds no face on the frontal photo.",
            "Give a frontal photo with the whole face visible, or the 63 points in inputs.photos.frontal_points.",
        )
    return from_mediapipe(mesh), mesh


# --------------------------------------------------------------------------------- landmarks


def photo_landmarks(points_px: dict[str, tuple[float, float]]) -> dict[str, np.ndarray]:
    """Vocabulary landmarks from the 63 feature points (the layout above).

    Eye contours: the corners (medial = En, lateral = Ex) extrapolated from
    the lids' end points in our layout, else the contour's horizontal
    extremes; the lower nose: alare right (01), subnasale (03), alare
    left (05); the mouth: its horizontal extremes are the cheilia, its top and
    bottom near the middle the labrale superius and inferius. Columns grow
    toward the patient's left (a photo facing the patient).

    Parameters
    ----------
    points_px : dict of str to (float, float)
        Feature points by name, (column, row) px.

    Returns
    -------
    dict of str to (2,) float64 ndarray
        Landmark name (``En_R``, ``Ex_L``, ``Al_R``, ``Sn``, ``Ch_L``, ``Ls``, ``Li``, ...) -> px, for
        those the points allow.
    """
    out: dict[str, np.ndarray] = {}

    def group(prefix: str) -> np.ndarray:
        return np.array([v for k, v in sorted(points_px.items()) if k.startswith(prefix)], float).reshape(-1, 2)

    f0, f1 = EYE_FRACTIONS[0], EYE_FRACTIONS[-1]
    for side, sign in (("R", -1.0), ("L", 1.0)):
        names = [f"eye_{side}_{i:02d}" for i in (1, 6, 7, 12)]
        if all(n in points_px for n in names):
            # our layout: the lids' first and last points lie at 4 % and 96 % of the way from the medial
            # to the lateral corner: extrapolate both lids to 0 and 100 % and take their mean
            up0, up1, lo0, lo1 = (np.asarray(points_px[n], float) for n in names)
            m0, m1 = (up0 + lo0) / 2, (up1 + lo1) / 2
            step = (m1 - m0) / (f1 - f0)
            out[f"En_{side}"], out[f"Ex_{side}"] = m0 - f0 * step, m1 + (1 - f1) * step
            continue
        e = group(f"eye_{side}_")
        if len(e) >= 4:
            lat_i = np.argmax(sign * e[:, 0])  # the lateral corner is farther toward the patient's side
            med_i = np.argmin(sign * e[:, 0])
            out[f"Ex_{side}"], out[f"En_{side}"] = e[lat_i], e[med_i]
    if "nose_01" in points_px and "nose_05" in points_px:
        out["Al_R"], out["Al_L"] = np.array(points_px["nose_01"]), np.array(points_px["nose_05"])
    if "nose_03" in points_px:
        out["Sn"] = np.array(points_px["nose_03"])
    m = group("mouth_")
    if len(m) >= 6:
        out["Ch_R"], out["Ch_L"] = m[np.argmin(m[:, 0])], m[np.argmax(m[:, 0])]
        mid = 0.5 * (out["Ch_R"][0] + out["Ch_L"][0])
        near = m[np.abs(m[:, 0] - mid) < 0.2 * abs(out["Ch_L"][0] - out["Ch_R"][0])]
        if len(near):
            out["Ls"], out["Li"] = near[np.argmin(near[:, 1])], near[np.argmax(near[:, 1])]
    return out


def contour_distance_px(points_px: dict[str, tuple[float, float]], truth_px: dict[str, tuple[float, float]]) -> dict:
    """Per group, each point's distance to the truth.

    To the same-named point for the nose, to the truth's polyline for the contour groups (lids, mouth
    ring, outline), whose sampling is a convention.

    Parameters
    ----------
    points_px : dict of str to (float, float)
        Feature points found (px).
    truth_px : dict of str to (float, float)
        The true feature points (px).

    Returns
    -------
    dict of str to (K,) float64 ndarray
        Group name (``eye_R``, ``eye_L``, ``nose``, ``mouth``, ``outline``) -> distances (px) of its
        points present in both.
    """
    from stages.ceph.contours import profile_distance_px

    out: dict[str, np.ndarray] = {}
    for g in FRONTAL_GROUPS:
        names = [n for n in FRONTAL_NAMES if n.startswith(g + "_") and n in points_px and n in truth_px]
        if not names:
            continue
        p = np.array([points_px[n] for n in names])
        t = np.array([truth_px[n] for n in names])
        if g == "nose":
            out[g] = np.linalg.norm(p - t, axis=1)
        elif g.startswith("eye"):
            up, lo = t[:6], t[6:]
            out[g] = np.minimum(profile_distance_px(up, p), profile_distance_px(lo, p))
        elif g == "mouth":
            out[g] = profile_distance_px(np.vstack([t, t[:1]]), p)
        else:
            out[g] = profile_distance_px(t, p)
    return out
