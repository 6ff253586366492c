"""Read face photos and their points (the paper's photo route): the frontal 63 feature points, the profile landmarks.

Frontal points come from an annotation file (:func:`read_frontal_points`):
CSV ``name,x_px,y_px`` or JSON (``points_px``, or labelme ``shapes``) with our
names (``stages.photo.features``), or an iBUG 68-point ``.pts`` file mapped
onto ours; without one, from MediaPipe's face mesh (the optional ``photo``
extra, stage ``detect_frontal_photo``). Profile landmarks come from the
silhouette's curvature (``stages.photo.profile``) unless a point file gives
them; a skin mask (PNG, non-zero = head) replaces the colour segmentation.

Scale (``PhotoScale``, per photo): a camera (distance to the photographed
plane and focal length: perspective), or a ruler on the image, or a known
distance between two named points, or (frontal only) the population
interpupillary distance, with a warning. A profile
without any of these is scaled on the frontal photo by the fusion.
EXIF and other metadata are never read: no identifier leaves the reader.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from pipeline.data import ImagePoints, InputPath, Photo
from pipeline.errors import InputError
from pipeline.stage import Params, module_backend, stage
from stages.io.ceph_files import read_image_points
from stages.model.landmarks import RULES
from stages.photo.features import (
    FRONTAL_NAMES,
    detect_mediapipe,
    from_ibug68,
    frontal_name,
    photo_landmarks,
    read_pts,
)

__all__ = ["PhotoScale", "read_frontal_points", "read_photo_image"]

log = logging.getLogger("headmodel.stages.io.photo")

# Adult mean interpupillary distance (Dodgson 2004, 3976 adults: 63.4 mm, SD 3.8): a scale of last resort.
POPULATION_IPD_MM = 63.4
PROFILE_NAMES = ("G'", "N'", "Prn", "Sn", "Ls", "Sto", "Li", "B'", "Pog'", "Me'", "Gn'")


class PhotoRuler(BaseModel):
    """A known length on the image: two pixel points and the distance between them (mm)."""

    model_config = ConfigDict(extra="forbid")
    a_px: tuple[float, float]
    b_px: tuple[float, float]
    length_mm: float = Field(gt=0)


class KnownDistance(BaseModel):
    """A known distance between two named points of the photo (our names: frontal feature points or
    the landmarks derived from them, e.g. En_R/En_L; profile landmarks, e.g. N'/Me')."""

    model_config = ConfigDict(extra="forbid")
    a: str
    b: str
    length_mm: float = Field(gt=0)


class PhotoScale(BaseModel):
    """How a photo's pixels become millimetres (the first one given wins)."""

    model_config = ConfigDict(extra="forbid")
    camera_distance_mm: float | None = Field(
        None,
        gt=0,
        description="Camera to the photographed plane (mm): the eye corners' plane for a frontal photo, the "
        "mid-sagittal plane for a profile. With focal_length_mm: a perspective camera.",
    )
    focal_length_mm: float | None = Field(None, gt=0, description="Lens focal length (mm).")
    sensor_height_mm: float = Field(24.0, gt=0, description="Sensor height (mm; 24 = full frame).")
    ruler: PhotoRuler | None = Field(None, description="A known length on the image.")
    known_distance: KnownDistance | None = Field(
        None, description="A known distance between two named points (e.g. the patient's measured En_R-En_L)."
    )

    def resolve(
        self, height_px: int, view: str, source: Path, points: dict[str, Any] | None = None
    ) -> tuple[float | None, dict | None, str]:
        """The photo's scale by the first method given: camera, ruler, known distance.

        Parameters
        ----------
        height_px : int
            The image's height (px), for the focal length in pixels.
        view : {'frontal', 'profile'}
            The photo's view, for the messages (``stages.read_<view>_photo.scale``).
        source : pathlib.Path
            The photo, named in the errors.
        points : dict of str to (float, float), optional
            Name -> (column, row) px of the photo's named points, for a known distance.

        Returns
        -------
        mm_per_px : float or None
            Millimetres per pixel at the photographed plane; None when no method is given.
        camera : dict or None
            ``{"distance_mm": float, "focal_px": float}`` for a camera scale, else None.
        how : str
            How the scale was found (for provenance).

        Raises
        ------
        InputError
            A camera with only one of distance and focal length, a ruler or known distance shorter than
            5 px, or a known distance naming points the photo does not have.

        Examples
        --------
        >>> s = PhotoScale(camera_distance_mm=1000.0, focal_length_mm=50.0)
        >>> s.resolve(2400, "frontal", Path("frontal.jpg"))
        (0.2, {'distance_mm': 1000.0, 'focal_px': 5000.0}, 'camera (distance and focal length)')
        """
        if self.camera_distance_mm is not None and self.focal_length_mm is not None:
            f_px = self.focal_length_mm / self.sensor_height_mm * height_px
            cam = {"distance_mm": float(self.camera_distance_mm), "focal_px": float(f_px)}
            return self.camera_distance_mm / f_px, cam, "camera (distance and focal length)"
        if (self.camera_distance_mm is None) != (self.focal_length_mm is None):
            raise InputError(
                source,
                "a camera scale needs both camera_distance_mm and focal_length_mm.",
                f"Set both in stages.read_{view}_photo.scale, or give a ruler.",
            )
        if self.ruler is not None:
            d = float(np.hypot(*np.subtract(self.ruler.a_px, self.ruler.b_px)))
            if d < 5:
                raise InputError(source, f"the ruler is {d:.1f} px long.", "Mark two points farther apart.")
            return self.ruler.length_mm / d, None, "ruler"
        if self.known_distance is not None:
            k = self.known_distance
            pts = points or {}
            missing = [n for n in (k.a, k.b) if n not in pts]
            if missing:
                raise InputError(
                    source,
                    f"the known distance's points {', '.join(missing)} are not on this photo.",
                    f"Name two of its points in stages.read_{view}_photo.scale.known_distance "
                    f"(known: {', '.join(sorted(pts)[:12])} ...).",
                )
            d = float(np.hypot(*np.subtract(pts[k.a], pts[k.b])))
            if d < 5:
                raise InputError(source, f"{k.a} and {k.b} are {d:.1f} px apart.", "Name two points farther apart.")
            return k.length_mm / d, None, f"known distance {k.a}-{k.b} {k.length_mm} mm"
        return None, None, "none given"


def read_photo_image(path: Path) -> np.ndarray:
    """An RGB photo's pixels (no metadata is read: no EXIF, no identifier).

    Parameters
    ----------
    path : pathlib.Path
        A PNG or JPEG (any format Pillow reads).

    Returns
    -------
    (H, W, 3) uint8 ndarray
        The pixels, converted to RGB.

    Raises
    ------
    InputError
        The file is missing, not an image, or smaller than 64 px on a side.

    Examples
    --------
    >>> rgb = read_photo_image(Path("data/s01/frontal.jpg"))  # doctest: +SKIP
    >>> rgb.shape, rgb.dtype  # doctest: +SKIP
    ((1600, 1200, 3), dtype('uint8'))
    """
    from PIL import Image

    if not path.is_file():
        raise InputError(path, "the photo does not exist.", "Check inputs.photos.")
    try:
        with Image.open(path) as im:
            arr = np.asarray(im.convert("RGB"))
    except (OSError, ValueError) as exc:
        raise InputError(path, f"cannot be read as an image ({exc}).", "Give a PNG or JPEG photo.") from None
    if min(arr.shape[:2]) < 64:
        raise InputError(path, f"is only {arr.shape[1]} x {arr.shape[0]} px.", "Give a photo of at least 64 px.")
    return arr


def read_frontal_points(path: Path, shape: tuple[int, ...]) -> tuple[dict[str, tuple[float, float]], str]:
    """The 63 frontal points from an annotation file.

    An iBUG 68-point ``.pts`` file is mapped onto our names; a CSV ``name,x_px,y_px`` or a JSON
    (``points_px`` or labelme ``shapes``) gives our names directly. Missing points are a warning.

    Parameters
    ----------
    path : pathlib.Path
        The annotation file.
    shape : tuple of int
        The photo's array shape ((H, W, 3)), to check that the points lie on it.

    Returns
    -------
    points : dict of str to (float, float)
        Name -> (column, row) px, from the top-left pixel's centre.
    format : str
        The file's format, for provenance.

    Raises
    ------
    InputError
        The file cannot be read as points, or points lie off the photo.

    Examples
    --------
    >>> pts, fmt = read_frontal_points(Path("data/s01/frontal.pts"), rgb.shape)  # doctest: +SKIP
    >>> fmt  # doctest: +SKIP
    'iBUG 68-point .pts'
    """
    if path.suffix.lower() == ".pts":
        pts, fmt = from_ibug68(read_pts(path)), "iBUG 68-point .pts"
    else:
        pf = read_image_points(path, names=frontal_name, run_key="inputs.photos.frontal_points", formats_fix=(
            "Use a CSV with header name,x_px,y_px (our 63 names), labelme JSON (a point shape per name) or an "
            "iBUG 68-point .pts file."))  # fmt: skip
        pts, fmt = dict(pf.points_px), pf.format
    _check_on_image(path, pts, shape)
    missing = [n for n in FRONTAL_NAMES if n not in pts]
    if missing:
        log.warning("%s: %d of the 63 frontal points missing (%s ...)", path.name, len(missing), ", ".join(missing[:6]))
    return pts, fmt


def _check_on_image(path: Path, pts: dict[str, tuple[float, float]], shape: tuple[int, ...]) -> None:
    h, w = shape[:2]
    off = [n for n, (x, y) in pts.items() if not (-0.5 <= x <= w - 0.5 and -0.5 <= y <= h - 0.5)]
    if off:
        raise InputError(
            path,
            f"points lie off the {w} x {h} photo: {', '.join(off[:5])}.",
            "Check that the points belong to this photo (pixels, column then row, from the top left).",
        )


def _population_scale(m: dict[str, np.ndarray], source: Path) -> tuple[float, str]:
    """The scale from the population interpupillary distance; ``m``: the photo's derived landmarks."""
    if not all(k in m for k in ("En_R", "Ex_R", "En_L", "Ex_L")):
        raise InputError(
            source,
            "has no scale reference and no eye points to take the population's eye distance from.",
            "Give stages.read_frontal_photo.scale (camera, ruler or known_distance), or the eye points.",
        )
    c_r, c_l = (m["En_R"] + m["Ex_R"]) / 2, (m["En_L"] + m["Ex_L"]) / 2
    ipd_px = float(np.linalg.norm(c_l - c_r))
    log.warning(
        "%s: no scale reference given; the population interpupillary distance (%.1f mm, Dodgson 2004) sets "
        "the scale: the model's size may be off by ±6 %% (1 SD). Give a camera distance and focal length or a "
        "ruler for the true size.",
        source.name,
        POPULATION_IPD_MM,
    )
    return POPULATION_IPD_MM / ipd_px, f"population interpupillary distance {POPULATION_IPD_MM} mm"


class ReadFrontalParams(Params):
    """The frontal photo's scale (its 63 points come from inputs.photos.frontal_points or detection)."""

    scale: PhotoScale = Field(
        default_factory=PhotoScale,
        description="The frontal photo's scale: camera (distance to the eye corners' plane, focal length) or a "
        "ruler; none: the population interpupillary distance, with a warning.",
    )


def _frontal(photo: Path, pts: dict, fmt: str, arr: np.ndarray, params: ReadFrontalParams) -> Photo:
    marks = photo_landmarks(pts)
    named = {**{k: tuple(v) for k, v in marks.items()}, **pts}
    mm_px, cam, how = params.scale.resolve(arr.shape[0], "frontal", photo, named)
    if mm_px is None:
        mm_px, how = _population_scale(marks, photo)
    prov = {"points": fmt, "n_points": len(pts), "scale": how}
    log.info("frontal photo: %d points (%s), scale %s", len(pts), fmt, how)
    return Photo(arr, "frontal", mm_px, ImagePoints(pts), {}, cam, prov)


@stage(
    name="read_frontal_photo",
    version="3",
    params=ReadFrontalParams,
    consumes={"photo": "input.photo_frontal", "points": "input.photo_frontal_points"},
    produces=("photo_frontal",),
)
def read_frontal_photo(photo: InputPath, points: InputPath, params: ReadFrontalParams) -> Photo:
    """The frontal photo with its 63 feature points from an annotation file (CSV, JSON, labelme, .pts).

    The scale is the parameters' camera, ruler or known distance, else the population
    interpupillary distance (63.4 mm) with a warning.

    Parameters
    ----------
    photo : InputPath
        The frontal photo (``input.photo_frontal``).
    points : InputPath
        Its feature points (``input.photo_frontal_points``).
    params : ReadFrontalParams
        ``scale``: how pixels become mm.

    Returns
    -------
    Photo
        View ``frontal``: the image (H, W, 3) uint8, ``mm_per_px`` at the eye corners' plane, the
        points (px), the camera (perspective) or None, and provenance (points format, count, scale).

    Raises
    ------
    InputError
        The photo or points cannot be read, points lie off the photo, or no scale can be found.

    Examples
    --------
    >>> from pipeline.data import InputPath
    >>> from stages.io.photo_files import read_frontal_photo
    >>> photo = read_frontal_photo(InputPath(Path("data/frontal.jpg"), "photo_frontal"),
    ...                            InputPath(Path("data/frontal.pts"), "photo_frontal_points"),
    ...                            scale={"camera_distance_mm": 1000, "focal_length_mm": 50})  # doctest: +SKIP
    >>> photo.provenance["scale"]  # doctest: +SKIP
    'camera (distance and focal length)'
    """
    arr = read_photo_image(photo.path)
    pts, fmt = read_frontal_points(points.path, arr.shape)
    return _frontal(photo.path, pts, fmt, arr, params)


@stage(
    name="detect_frontal_photo",
    version="3",
    params=ReadFrontalParams,
    consumes={"photo": "input.photo_frontal"},
    produces=("photo_frontal",),
    backends=(
        module_backend(
            "mediapipe",
            "mediapipe.python.solutions.face_mesh",
            "install the photo extra (pip install 'headmodel[photo]') or give inputs.photos.frontal_points",
        ),
    ),
    rank=1,
)
def detect_frontal_photo(photo: InputPath, params: ReadFrontalParams, backend: str = "mediapipe") -> Photo:
    """The frontal photo with its 63 feature points detected by MediaPipe's face mesh.

    Parameters
    ----------
    photo : InputPath
        The frontal photo (``input.photo_frontal``).
    params : ReadFrontalParams
        ``scale``: how pixels become mm (as for :func:`read_frontal_photo`).
    backend : str, optional
        ``mediapipe``, the only backend.

    Returns
    -------
    Photo
        As :func:`read_frontal_photo`'s, the points' provenance naming MediaPipe's version.

    Raises
    ------
    InputError
        The photo cannot be read, no face is found on it, or no scale can be found.

    Examples
    --------
    >>> from pipeline.data import InputPath
    >>> from stages.io.photo_files import detect_frontal_photo
    >>> photo = detect_frontal_photo(InputPath(Path("data/frontal.jpg"), "photo_frontal"))  # doctest: +SKIP
    >>> len(photo.points.points_px)  # doctest: +SKIP
    63
    """
    arr = read_photo_image(photo.path)
    pts, _mesh = detect_mediapipe(arr, photo.path)
    import mediapipe

    return _frontal(photo.path, pts, f"MediaPipe {mediapipe.__version__} face mesh", arr, params)


class ReadProfileParams(Params):
    """The profile photo: scale, segmentation and the curvature's scale."""

    scale: PhotoScale = Field(
        default_factory=PhotoScale,
        description="The profile photo's scale: camera (distance to the mid-sagittal plane, focal length) or a "
        "ruler; none: from the frontal photo (shared vertical features).",
    )
    facing: Literal["auto", "left", "right"] = Field("auto", description="Which way the face looks on the image.")
    sigma_mm: float = Field(
        3.0,
        gt=0,
        description="Scale-space smoothing of the contour before the curvature (eq. 2), mm: 3 mm keeps the "
        "lips, chin and nose and drops the nostril's small wiggles (2 mm does not, on the scaled-up phantom; "
        "4 mm loses the flat prognathic chin).",
    )


@stage(
    name="read_profile_photo",
    version="1",
    params=ReadProfileParams,
    consumes={"photo": "input.photo_profile", "points": "input.photo_profile_points?", "mask": "input.photo_mask?"},
    produces=("photo_profile",),
)
def read_profile_photo(
    photo: InputPath, params: ReadProfileParams, points: InputPath | None = None, mask: InputPath | None = None
) -> Photo:
    """The profile photo: silhouette, curvature landmarks (or given ones), scale.

    The head is segmented (or taken from the mask), its front contour traced and the profile
    landmarks found from its curvature (eq. 2); landmarks in a point file replace the traced ones of
    the same name. Without a camera or ruler the scale is a known distance between two of the
    landmarks, else None (the fusion scales the profile on the frontal photo).

    Parameters
    ----------
    photo : InputPath
        The profile photo (``input.photo_profile``).
    params : ReadProfileParams
        ``scale``, ``facing`` and ``sigma_mm`` (the contour's smoothing, mm).
    points : InputPath, optional
        Profile landmarks (``input.photo_profile_points``): CSV ``name,x_px,y_px`` or labelme JSON.
    mask : InputPath, optional
        A head mask of the photo's size (``input.photo_mask``; non-zero = head).

    Returns
    -------
    Photo
        View ``profile``: the image (H, W, 3) uint8, ``mm_per_px`` at the mid-sagittal plane or None,
        the landmarks (px), contour ``front`` (K, 2) px, the camera or None, and provenance
        (landmarks, segmentation, facing, scale, ``sigma_mm``).

    Raises
    ------
    InputError
        The photo, mask or points cannot be read, the mask's size differs from the photo's, points lie
        off the photo, or no profile can be traced.

    Examples
    --------
    >>> from pipeline.data import InputPath
    >>> from stages.io.photo_files import read_profile_photo
    >>> photo = read_profile_photo(InputPath(Path("data/profile.jpg"), "photo_profile"),
    ...                            facing="left")  # doctest: +SKIP
    >>> sorted(photo.points.points_px)[:3]  # doctest: +SKIP
    ["B'", "G'", 'Li']
    """
    from stages.photo.profile import trace_profile

    arr = read_photo_image(photo.path)
    known = params.scale.known_distance
    mm_px, cam, how = params.scale.model_copy(update={"known_distance": None}).resolve(
        arr.shape[0], "profile", photo.path
    )
    user_mask = None
    if mask is not None:
        m = read_photo_image(mask.path)
        if m.shape[:2] != arr.shape[:2]:
            raise InputError(mask.path, f"is {m.shape[1]} x {m.shape[0]}, the photo {arr.shape[1]} x {arr.shape[0]}.",
                             "Give a mask of the photo's size (non-zero = head).")  # fmt: skip
        user_mask = m.max(axis=2) > 0
    # the landmarks' tolerances are in mm: without a scale yet, assume a head ~ 60 % of the image high
    px_mm = mm_px or 230.0 / (0.6 * arr.shape[0])
    tr = trace_profile(arr, px_mm, photo.path, user_mask, params.facing, params.sigma_mm)
    lms, src = tr.landmarks_px, "curvature (eq. 2)"
    if points is not None:
        pf = read_image_points(
            points.path, names=lambda s: s.strip() if s.strip() in RULES else None,
            run_key="inputs.photos.profile_points",
            formats_fix="Use a CSV with header name,x_px,y_px (profile landmark names) or labelme JSON.",
        )  # fmt: skip
        _check_on_image(points.path, dict(pf.points_px), arr.shape)
        lms = {**lms, **{n: p for n, p in pf.points_px.items() if n in PROFILE_NAMES}}
        src = f"given ({pf.format}), the rest by curvature"
    if mm_px is None and known is not None:  # a known distance between two of the landmarks just found
        mm_px, cam, how = params.scale.resolve(arr.shape[0], "profile", photo.path, lms)
    prov = {
        "landmarks": src,
        "segmentation": tr.how,
        "facing": "right" if tr.facing_right else "left",
        "scale": how,
        "sigma_mm": params.sigma_mm,
        "traced_mm_per_px": round(float(px_mm), 5),
    }
    log.info("profile photo: %s; landmarks %s; scale %s", tr.how, ", ".join(lms), how)
    return Photo(arr, "profile", mm_px, ImagePoints(lms), {"front": tr.contour_px}, cam, prov)
