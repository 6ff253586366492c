"""The profile photo (the paper's photo route): skin region, silhouette, curvature (eq. 2), profile landmarks.

1. **Skin region**: skin and lip chroma in YCbCr (Cr 133-185, Cb 77-135: Chai
   & Ngan 1999's skin box, Cr widened to keep the redder lips); when that
   region is implausible (under 3 % or over 90 % of the image, or most of the
   image border) the fallback is the distance from the background colour (the
   median of the image border) above an Otsu threshold. A user mask replaces
   both. Then hole filling and the largest connected region (no closing,
   which would fill the lips' notch).
2. **Silhouette**: the region's outline (VTK flying edges at 0.5 on the mask
   smoothed by σ = 1 px, sub-pixel); the **facing direction** is the side whose
   row-wise edge varies most (nose, lips, chin) unless given; the front
   contour runs from the top of the head down the facing side to the image's
   lower edge (forehead, nose, lips, chin, under the chin, neck).
3. **Curvature** along the front contour, resampled at 1 px: eq. 2,
   ``C_s = dD_s/ds`` with ``D_s = P_{i+1} - P_i`` (the signed curvature of
   the contour), after Gaussian smoothing of the coordinates (scale space,
   ``sigma_mm``, 3 mm). Positive is convex (bulging forward).
4. **Landmarks**: the contour splits where the curvature changes sign; each
   piece's peak is a candidate (convex or concave). They are named by order
   and geometry: the pronasale is the most anterior point; below it
   alternate concave/convex candidates are subnasale, labrale superius,
   stomion, labrale inferius, soft B and soft pogonion; above it soft nasion
   (concave) and soft glabella (convex); soft menton is the lowest point
   after the soft pogonion, soft gnathion the point farthest from the
   Pog′-Me′ chord. Each name is then refined by the geometry of its
   definition (``stages.model.landmarks``): the most anterior point between
   the neighbouring candidates for the ``extreme`` landmarks, the deepest for
   the ``deepest`` ones.
"""

from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage

from pipeline.errors import InputError
from stages.model.landmarks import PROFILE_PLATEAU_MM

__all__ = [
    "ProfileTrace",
    "curvature",
    "front_contour",
    "name_contour",
    "profile_landmarks",
    "segment_skin",
    "trace_profile",
]

log = logging.getLogger("headmodel.stages.photo")

CR_RANGE = (133.0, 185.0)
# a candidate's curvature peak must exceed this (a 50 mm radius): the silhouette's pixel steps and
# skin texture give smaller peaks at the default scale (3 mm), the nose, lips and chin larger ones
MIN_CURVATURE_PER_MM = 0.02
CB_RANGE = (77.0, 135.0)


def _ycbcr(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ITU-R BT.601 full-range Y, Cb, Cr of an (H, W, 3) uint8 image."""
    f = np.asarray(rgb, np.float32)[..., :3]
    r, g, b = f[..., 0], f[..., 1], f[..., 2]
    y = 0.299 * r + 0.587 * g + 0.114 * b
    return y, 128.0 + 0.564 * (b - y), 128.0 + 0.713 * (r - y)


def _otsu(values: np.ndarray) -> float:
    """Otsu's threshold of an image's values (SimpleITK, 256 bins)."""
    import SimpleITK as sitk

    f = sitk.OtsuThresholdImageFilter()
    f.SetNumberOfHistogramBins(256)
    f.Execute(sitk.GetImageFromArray(np.asarray(values, np.float32)))
    return float(f.GetThreshold())


def _largest(mask: np.ndarray) -> np.ndarray:
    # no closing: it would fill the lips' notch at the stomion; holes (eyes, nostrils) are filled
    mask = ndimage.binary_fill_holes(mask)
    lab, n = ndimage.label(mask)
    if n == 0:
        return mask
    sizes = ndimage.sum(mask, lab, index=np.arange(1, n + 1))
    return lab == (1 + int(np.argmax(sizes)))


def segment_skin(image_rgb: np.ndarray, mask: np.ndarray | None = None) -> tuple[np.ndarray, str]:
    """The head's region on a profile photo, and how it was found.

    Skin and lip chroma in YCbCr; when that region is implausible (under 3 % or over 90 % of the
    image, or most of the border) the distance from the background colour above an Otsu threshold
    (at least 10). A user mask replaces both. Holes are filled and the largest connected region kept.

    Parameters
    ----------
    image_rgb : (H, W, 3) uint8 ndarray
        The profile photo.
    mask : (H, W) bool ndarray, optional
        A user mask (True = head).

    Returns
    -------
    mask : (H, W) bool ndarray
        The head's region.
    how : str
        How it was found.
    """
    if mask is not None:
        return _largest(np.asarray(mask, bool)), "user mask"
    _, cb, cr = _ycbcr(image_rgb)
    skin = (cr >= CR_RANGE[0]) & (cr <= CR_RANGE[1]) & (cb >= CB_RANGE[0]) & (cb <= CB_RANGE[1])
    frac = float(skin.mean())
    border = np.concatenate([skin[0], skin[-1], skin[:, 0], skin[:, -1]])
    if 0.03 <= frac <= 0.9 and float(border.mean()) < 0.5:
        return _largest(skin), f"skin chroma (YCbCr), {100 * frac:.0f} % of the image"
    img = np.asarray(image_rgb, np.float32)[..., :3]
    edge = np.concatenate([img[0], img[-1], img[:, 0], img[:, -1]])
    bg = np.median(edge, axis=0)
    dist = np.linalg.norm(img - bg, axis=2)
    thr = max(_otsu(dist), 10.0)
    log.info("profile photo: skin chroma covers %.0f %% of the image; using the background difference", 100 * frac)
    return _largest(dist > thr), f"background difference > {thr:.0f} (skin chroma implausible: {100 * frac:.0f} %)"


def _outline(mask: np.ndarray) -> np.ndarray:
    """The longest closed outline (K, 2) (col, row) of a mask, sub-pixel."""
    from vtkmodules.util import numpy_support as ns
    from vtkmodules.vtkCommonDataModel import vtkImageData

    from stages.mesh.geometry import iso_polylines

    pad = np.pad(ndimage.gaussian_filter(mask.astype(np.float32), 1.0), 2)
    h, w = pad.shape
    im = vtkImageData()
    im.SetDimensions(w, h, 1)
    im.SetOrigin(-2.0, -2.0, 0.0)
    im.GetPointData().SetScalars(ns.numpy_to_vtk(pad.ravel(), deep=True))
    lines = iso_polylines(im, 0.5, "profile outline")
    return lines[0][:, :2] if lines else np.zeros((0, 2))


def _facing_right(mask: np.ndarray) -> bool:
    rows = np.nonzero(mask.any(axis=1))[0]
    top, bottom = rows.min(), rows.max()
    band = range(top, top + int(0.75 * (bottom - top)))
    right = np.array([np.nonzero(mask[r])[0].max() for r in band if mask[r].any()], float)
    left = np.array([np.nonzero(mask[r])[0].min() for r in band if mask[r].any()], float)
    # the face's side has the nose, lips and chin: its edge turns most
    return float(np.abs(np.diff(right, 2)).sum()) > float(np.abs(np.diff(left, 2)).sum())


def front_contour(mask: np.ndarray, facing: str = "auto") -> tuple[np.ndarray, bool]:
    """The front contour from the top of the head down the face to the image's lower edge.

    Parameters
    ----------
    mask : (H, W) bool ndarray
        The head's region.
    facing : {'auto', 'left', 'right'}, optional
        Which way the face looks; ``auto``: the side whose edge turns most.

    Returns
    -------
    contour : (K, 2) float64 ndarray
        (column, row) px, sub-pixel, from the top of the head down the facing side.
    facing_right : bool
        Whether the face looks toward increasing columns.

    Raises
    ------
    ValueError
        The head's outline is shorter than 50 points.
    """
    ring = _outline(mask)
    if len(ring) < 50:
        raise ValueError("the head's outline is too short")
    right = _facing_right(mask) if facing == "auto" else facing == "right"
    if np.allclose(ring[0], ring[-1]):
        ring = ring[:-1]
    top = int(np.argmin(ring[:, 1] + 1e-3 * np.abs(ring[:, 0] - ring[:, 0].mean())))
    ring = np.roll(ring, -top, axis=0)
    # walk toward the face: the direction whose first points move toward the facing side
    ahead = ring[1:20, 0].mean() - ring[0, 0]
    if (ahead > 0) != right:
        ring = np.vstack([ring[:1], ring[1:][::-1]])
    bottom = ring[:, 1].max() - 3.0
    end = int(np.argmax(ring[:, 1] >= bottom))
    return ring[: end + 1], right


def curvature(contour_px: np.ndarray, sigma_px: float, facing_right: bool) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 2 on the scale-space-smoothed contour: the smoothed contour and its signed curvature.

    The contour must be sampled at 1 px (see :func:`trace_profile`); positive is convex toward the face's front.

    Parameters
    ----------
    contour_px : (K, 2) float ndarray
        The front contour (column, row) px, at 1 px steps.
    sigma_px : float
        The Gaussian smoothing of the coordinates (px).
    facing_right : bool
        Whether the face looks toward increasing columns (sets the sign).

    Returns
    -------
    smoothed : (K, 2) float64 ndarray
        The smoothed contour (px).
    kappa : (K,) float64 ndarray
        Signed curvature (1/px).
    """
    c = np.column_stack([ndimage.gaussian_filter1d(contour_px[:, i], sigma_px, mode="nearest") for i in range(2)])
    d = np.gradient(c, axis=0)  # D_s = P_{i+1} - P_i (central)
    dd = np.gradient(d, axis=0)  # dD_s/ds
    k = (d[:, 0] * dd[:, 1] - d[:, 1] * dd[:, 0]) / np.maximum(np.linalg.norm(d, axis=1) ** 3, 1e-9)
    # walking down the front of a face that looks right, a convex bump (the nose) turns the walker
    # clockwise on the screen, a positive cross product in image coordinates (rows down)
    return c, (k if facing_right else -k)


@dataclass
class ProfileTrace:
    """A traced profile: the front contour (px), curvature, candidates, named landmarks (px)."""

    contour_px: np.ndarray
    curvature: np.ndarray
    facing_right: bool
    landmarks_px: dict[str, tuple[float, float]]
    candidates: list[tuple[int, int, int, int]] = field(default_factory=list)  # see profile_landmarks
    how: str = ""


def profile_landmarks(
    contour: np.ndarray, kappa: np.ndarray, facing_right: bool, px_mm: float, raw: np.ndarray | None = None
) -> tuple[dict[str, int], list[tuple[int, int, int, int]]]:
    """Name the profile landmarks on a 1 px-sampled contour.

    ``contour`` is the smoothed contour ``kappa`` was computed on; ``raw`` the unsmoothed one at the same
    samples, on which each landmark is refined within its candidate's piece (smoothing fills the narrow
    lip notch). A candidate is (peak index, +1 convex / -1 concave, piece start, piece end); pieces
    shorter than 2 mm or with a peak under :data:`MIN_CURVATURE_PER_MM` are not candidates.

    Parameters
    ----------
    contour : (K, 2) float ndarray
        The smoothed contour (px).
    kappa : (K,) float ndarray
        Its signed curvature (1/px).
    facing_right : bool
        Whether the face looks toward increasing columns.
    px_mm : float
        Millimetres per pixel at the midline.
    raw : (K, 2) float ndarray, optional
        The unsmoothed contour at the same samples; default ``contour``.

    Returns
    -------
    names : dict of str to int
        Landmark name (``Prn``, ``Sn``, ``Ls``, ``Sto``, ``Li``, ``B'``, ``Pog'``, ``N'``, ``G'``,
        ``Me'``, ``Gn'``) -> contour index, for those found.
    candidates : list of tuple of 4 int
        The curvature candidates.
    """
    raw = contour if raw is None else raw
    a = raw[:, 0] * (1.0 if facing_right else -1.0)  # anterior coordinate
    row = raw[:, 1]
    sgn = np.sign(kappa)
    sgn[sgn == 0] = 1
    cuts = np.r_[0, np.nonzero(np.diff(sgn))[0] + 1, len(kappa)]
    min_len = max(2, round(2.0 / px_mm))  # pieces shorter than 2 mm are noise
    cands = []
    for lo, hi in itertools.pairwise(cuts):
        if hi - lo < min_len:
            continue
        i = lo + int(np.argmax(np.abs(kappa[lo:hi])))
        if abs(kappa[i]) / px_mm < MIN_CURVATURE_PER_MM:
            continue
        cands.append((i, int(sgn[i]), int(lo), int(hi)))
    # the neck and the back of the jaw are far posterior: the nose tip is the most anterior point
    prn = int(np.argmax(a[: int(0.9 * len(a))]))
    names: dict[str, int] = {"Prn": prn}
    pad = round(1.0 / px_mm)

    def refine(c: tuple[int, int, int, int], kind: str) -> int:
        lo, hi = max(0, c[2] - pad), min(len(a), c[3] + pad)
        seg = a[lo:hi] if kind == "extreme" else -a[lo:hi]
        # the middle of the plateau: a rounded tip spans several samples within a fraction of a pixel; a
        # flat front (an upper lip) is read as the landmark rules read it, the middle of what lies within
        # PROFILE_PLATEAU_MM of its extreme
        tol = max(0.3, PROFILE_PLATEAU_MM / px_mm) if kind == "extreme" else 0.3
        top = np.nonzero(seg >= seg.max() - tol)[0]
        return lo + round(float(np.median(top)))

    def walk(cs: list, wanted: list[tuple[str, int]]) -> None:
        j = 0
        for name, s in wanted:
            while j < len(cs) and cs[j][1] != s:
                j += 1
            if j >= len(cs):
                return
            names[name] = refine(cs[j], "extreme" if s > 0 else "deepest")
            j += 1

    gap = int(3 / px_mm)
    walk(
        [c for c in cands if c[0] > prn + gap],
        [("Sn", -1), ("Ls", 1), ("Sto", -1), ("Li", 1), ("B'", -1), ("Pog'", 1)],
    )

    # above the nose the dorsum and the eyes' edges add small pieces: the soft nasion is the most concave
    # piece 12-60 mm above the nose tip, the soft glabella the most convex 3-30 mm above the nasion
    def strongest(sign: int, lo_mm: float, hi_mm: float, ref: int) -> tuple[int, int, int, int] | None:
        ok = [c for c in cands if c[1] == sign and lo_mm <= (row[ref] - row[c[0]]) * px_mm <= hi_mm]
        return max(ok, key=lambda c: abs(kappa[c[0]])) if ok else None

    n_c = strongest(-1, 12.0, 60.0, prn)
    if n_c is not None:
        names["N'"] = refine(n_c, "deepest")
        g_c = strongest(1, 3.0, 30.0, names["N'"])
        if g_c is not None:
            names["G'"] = refine(g_c, "extreme")
    if "Pog'" in names:
        p = names["Pog'"]
        # soft menton: the first lowest point after the soft pogonion (the under-chin rises to the neck)
        r = ndimage.gaussian_filter1d(row, 2.0)
        after = np.arange(p + 1, len(row) - 1)
        peaks = after[(r[after] >= r[after - 1]) & (r[after] >= r[after + 1])]
        if len(peaks):
            me = int(peaks[0])
            names["Me'"] = me
            # soft gnathion: the contour point farthest from the Pog'-Me' chord
            P = np.column_stack([a, row])
            u = (P[me] - P[p]) / max(np.linalg.norm(P[me] - P[p]), 1e-9)
            rel = P[p : me + 1] - P[p]
            names["Gn'"] = p + int(np.argmax(np.abs(rel[:, 0] * u[1] - rel[:, 1] * u[0])))
    return names, cands


def trace_profile(
    image_rgb: np.ndarray,
    px_mm: float,
    source: str | Path,
    mask: np.ndarray | None = None,
    facing: str = "auto",
    sigma_mm: float = 3.0,
) -> ProfileTrace:
    """Segment, trace and name the profile landmarks of a profile photo.

    Parameters
    ----------
    image_rgb : (H, W, 3) uint8 ndarray
        The profile photo.
    px_mm : float
        Millimetres per pixel at the midline (an estimate suffices: it sizes tolerances).
    source : str or pathlib.Path
        The photo's file, named in the errors.
    mask : (H, W) bool ndarray, optional
        A user head mask.
    facing : {'auto', 'left', 'right'}, optional
        Which way the face looks.
    sigma_mm : float, optional
        Scale-space smoothing before the curvature (mm).

    Returns
    -------
    ProfileTrace
        The front contour (1 px steps), its curvature, facing, landmarks (px), candidates and how the
        head was segmented.

    Raises
    ------
    InputError
        No head region, no usable silhouette, or the curvature gives no pronasale, subnasale, lips,
        stomion or soft pogonion (``source`` named).

    Examples
    --------
    >>> tr = trace_profile(read_photo_image(Path("profile.jpg")), 0.25, "profile.jpg")  # doctest: +SKIP
    >>> tr.facing_right, tr.landmarks_px["Prn"]  # doctest: +SKIP
    (False, (212.4, 388.0))
    """
    region, how = segment_skin(image_rgb, mask)
    if region.sum() < 0.01 * region.size:
        raise InputError(source, f"no head region found on the profile photo ({how}).", _FIX)
    try:
        raw, right = front_contour(region, facing)
    except ValueError as exc:
        raise InputError(source, f"no usable head silhouette ({exc}; {how}).", _FIX) from None
    from stages.mesh.geometry import resample_polyline

    contour = resample_polyline(raw, step=1.0)
    lm, kappa, cands, missing = name_contour(contour, right, px_mm, sigma_mm)
    if missing:
        raise InputError(
            source,
            f"the profile's curvature gives no {', '.join(missing)} ({how}, facing {'right' if right else 'left'}).",
            _FIX,
        )
    return ProfileTrace(contour, kappa, right, lm, cands, how)


def name_contour(
    contour: np.ndarray, facing_right: bool, px_mm: float, sigma_mm: float = 3.0
) -> tuple[dict[str, tuple[float, float]], np.ndarray, list, list[str]]:
    """Curvature (eq. 2) and the named landmarks on a front contour sampled at 1 px.

    The contour's image rows point down the face (a levelled contour for a pitched head, see
    ``stages.photo.fit``).

    Parameters
    ----------
    contour : (K, 2) float ndarray
        The front contour (column, row) px at 1 px steps.
    facing_right : bool
        Whether the face looks toward increasing columns.
    px_mm : float
        Millimetres per pixel at the midline.
    sigma_mm : float, optional
        Scale-space smoothing (mm; at least 1 px).

    Returns
    -------
    landmarks : dict of str to (float, float)
        Name -> (column, row) px on ``contour``.
    kappa : (K,) float64 ndarray
        The curvature (1/px).
    candidates : list of tuple of 4 int
        The curvature candidates (:func:`profile_landmarks`).
    missing : list of str
        The required landmarks (``Prn``, ``Sn``, ``Ls``, ``Sto``, ``Li``, ``Pog'``) not found.
    """
    smooth, kappa = curvature(contour, max(1.0, sigma_mm / px_mm), facing_right)
    names, cands = profile_landmarks(smooth, kappa, facing_right, px_mm, raw=contour)
    missing = [n for n in ("Prn", "Sn", "Ls", "Sto", "Li", "Pog'") if n not in names]
    lm = {n: (float(contour[i, 0]), float(contour[i, 1])) for n, i in names.items()}
    return lm, kappa, cands, missing


_FIX = (
    "Give a profile photo of the whole head against a plain background, or a skin mask "
    "(inputs.photos.mask), or the profile landmarks (inputs.photos.profile_points)."
)
