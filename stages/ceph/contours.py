"""Soft-tissue outlines on cephalograms: the lateral facial profile (the face outline of the paper's X-ray route).

A given contour (a labelme ``linestrip`` or CSV ``contour:`` rows labelled
``soft_profile``) is used as it is; otherwise the profile is traced on the
image: per row, from the anterior edge inward, the first pixel whose
(smoothed) value rises above the air level by ``max(6 σ_air, 3 % of the
tissue range)`` — the soft tissue/air silhouette, which in front of the face
is the mid-sagittal profile (traced from the top-most marked profile landmark
down to the chin's front, Gn′ or Pog′). Either way the profile must pass through the
marked soft-tissue landmarks (median distance ≤ ``max_landmark_distance_mm``);
one that does not (a filter edge, a positioning device, a wrong threshold)
is dropped with a warning, never used.
"""

from __future__ import annotations

import logging

import numpy as np
from scipy.ndimage import gaussian_filter

from pipeline.data import Cephalogram
from stages.ceph.geometry import CephView

__all__ = ["PROFILE_LANDMARKS", "lateral_profile_px", "pa_outline_px", "profile_distance_px"]

log = logging.getLogger("headmodel.stages.ceph")

# soft landmarks on the mid-sagittal profile, top to bottom
PROFILE_LANDMARKS = ("G'", "N'", "Prn", "Sn", "Ls", "Sto", "Li", "B'", "Pog'", "Gn'", "Me'")


def profile_distance_px(profile_px: np.ndarray, points_px: np.ndarray) -> np.ndarray:
    """Distance from each point to a polyline.

    Parameters
    ----------
    profile_px : (K, 2) float ndarray
        The polyline (column, row) px.
    points_px : (N, 2) float ndarray
        The points (column, row) px.

    Returns
    -------
    (N,) float64 ndarray
        Each point's distance to the nearest segment (px).

    Examples
    --------
    >>> profile_distance_px(np.array([[0.0, 0.0], [0.0, 10.0]]), np.array([[3.0, 5.0], [0.0, 12.0]]))
    array([3., 2.])
    """
    a, b = profile_px[:-1], profile_px[1:]
    ab = b - a
    L2 = np.maximum((ab**2).sum(1), 1e-12)
    out = []
    for p in np.asarray(points_px, float).reshape(-1, 2):
        t = np.clip(((p - a) * ab).sum(1) / L2, 0, 1)
        out.append(np.sqrt((((a + t[:, None] * ab) - p) ** 2).sum(1)).min())
    return np.array(out)


def _threshold(img: np.ndarray, air: np.ndarray) -> float:
    """The tissue/air threshold: air level + max(6 σ_air, 3 % of the tissue range)."""
    air_level, air_sigma = float(np.median(air)), float(1.4826 * np.median(np.abs(air - np.median(air))))
    tissue = float(np.percentile(img, 99))
    return air_level + max(6 * air_sigma, 0.03 * (tissue - air_level))


def _trace(image: np.ndarray, rows: np.ndarray, anterior_right: bool, start_col: float) -> np.ndarray:
    img = gaussian_filter(np.asarray(image, np.float32), 1.0)
    if not anterior_right:
        img = img[:, ::-1]
        start_col = img.shape[1] - 1 - start_col
    c0 = int(min(img.shape[1] - 1, max(0, start_col)))
    thr = _threshold(img, img[:, c0:] if c0 < img.shape[1] - 4 else img[:, -8:])
    out = []
    for r in rows:
        line = img[int(r)]
        above = np.nonzero(line > thr)[0]
        if len(above) == 0:
            continue
        c = int(above.max())  # the anterior-most tissue pixel of the row
        if c + 1 < len(line):  # sub-pixel: where the row crosses the threshold
            f = (line[c] - thr) / max(line[c] - line[c + 1], 1e-9)
            cc = c + float(np.clip(f, 0, 1))
        else:
            cc = float(c)
        out.append((cc, float(r)))
    prof = np.array(out, float).reshape(-1, 2)
    if not anterior_right:
        prof[:, 0] = img.shape[1] - 1 - prof[:, 0]
    return prof


def lateral_profile_px(ceph: Cephalogram, max_landmark_distance_mm: float = 1.5) -> tuple[np.ndarray | None, str]:
    """The lateral soft-tissue profile, top to bottom, or None; and how it was found.

    A given ``soft_profile`` contour is used as it is; otherwise the silhouette is traced on the image
    (module docstring) from the top-most marked profile landmark down to Gn' (else Pog'), which needs
    3 marked profile landmarks and the view's geometry. A profile of fewer than 10 points, or one
    whose median distance to the marked soft landmarks exceeds ``max_landmark_distance_mm``, is not
    used (the latter with a warning).

    Parameters
    ----------
    ceph : Cephalogram
        The lateral cephalogram, with its landmarks and geometry.
    max_landmark_distance_mm : float, optional
        The largest median distance (mm at the film) of the marked soft landmarks from the profile.

    Returns
    -------
    profile : (K, 2) float64 ndarray or None
        The profile (column, row) px, one point per image row.
    how : str
        How it was found, or why there is none.

    Examples
    --------
    >>> prof, how = lateral_profile_px(cephs["lateral"])  # doctest: +SKIP
    >>> how  # doctest: +SKIP
    'traced on the image, median 0.42 mm from the marked soft landmarks'
    """
    pts = ceph.points.points_px if ceph.points else {}
    marks = np.array([pts[n] for n in PROFILE_LANDMARKS if n in pts], float).reshape(-1, 2)
    view = CephView.from_dict(ceph.geometry) if ceph.geometry else None
    px_mm = float(np.mean(ceph.pixel_spacing_mm))
    if "soft_profile" in ceph.contours_px:
        prof, how = np.asarray(ceph.contours_px["soft_profile"], float), "given contour 'soft_profile'"
    else:
        if len(marks) < 3 or view is None:
            return None, "not traced: fewer than 3 soft-tissue profile landmarks marked"
        anterior_right = float(np.asarray(view.u)[1]) < 0  # columns run anteriorly
        # from the top-most profile landmark down to the chin's front (Gn', else Pog'): below it a
        # row meets the chin's underside at a grazing angle and the first tissue pixel is not the midline
        lo = marks[:, 1].min()
        chin = [pts[n][1] for n in ("Gn'", "Pog'") if n in pts]
        hi = max(chin) if chin else marks[:, 1].max()
        rows = np.arange(max(0, np.ceil(lo)), min(ceph.image.shape[0], np.floor(hi) + 1))
        front = marks[:, 0].max() + 15.0 / px_mm if anterior_right else marks[:, 0].min() - 15.0 / px_mm
        prof, how = _trace(ceph.image, rows, anterior_right, front), "traced on the image"
    if len(prof) < 10:
        return None, f"{how}: too short"
    if len(marks):
        d = profile_distance_px(prof, marks) * px_mm
        if float(np.median(d)) > max_landmark_distance_mm:
            log.warning(
                "lateral soft-tissue profile (%s) misses the marked soft landmarks (median %.1f mm): not used",
                how,
                float(np.median(d)),
            )
            return None, f"{how}: rejected, median {float(np.median(d)):.2f} mm from the soft landmarks"
        how += f", median {float(np.median(d)):.2f} mm from the marked soft landmarks"
    return prof, how


def pa_outline_px(ceph: Cephalogram, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The head's outline on a PA image: per row, the left and right edges of the tissue silhouette.

    Parameters
    ----------
    ceph : Cephalogram
        The PA cephalogram.
    rows : (N,) int ndarray
        The image rows to measure.

    Returns
    -------
    rows : (N,) float64 ndarray
        The rows.
    edges : (N, 2) float64 ndarray
        (left-edge, right-edge) columns (px, sub-pixel), NaN where the row lies off the image, has no
        tissue or the tissue touches the image edge.
    """
    img = gaussian_filter(np.asarray(ceph.image, np.float32), 1.0)
    edge = max(4, img.shape[1] // 40)  # the image's outer columns are air on a PA film of the head
    thr = _threshold(img, np.concatenate([img[:, :edge].ravel(), img[:, -edge:].ravel()]))
    out = np.full((len(rows), 2), np.nan)
    for i, r in enumerate(np.asarray(rows, int)):
        if not 0 <= r < img.shape[0]:
            continue
        line = img[r]
        above = np.nonzero(line > thr)[0]
        if len(above) < 2 or above[0] == 0 or above[-1] == len(line) - 1:
            continue
        a, b = int(above[0]), int(above[-1])
        out[i, 0] = a - float(np.clip((line[a] - thr) / max(line[a] - line[a - 1], 1e-9), 0, 1))
        out[i, 1] = b + float(np.clip((line[b] - thr) / max(line[b] - line[b + 1], 1e-9), 0, 1))
    return np.asarray(rows, float), out
