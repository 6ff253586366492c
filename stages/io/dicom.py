"""Read a CT DICOM series from a folder into a de-identified :class:`Volume` (HU, LPS mm).

Real folders are messy; SimpleITK alone hides the worst of it (it reads only
the first series of a folder, drops non-DICOM files silently and averages the
spacing over a missing slice: ``../shared/MEASURED.md``). So headers are read
with pydicom first, each file is classified, the series is chosen, the
geometry is checked slice by slice, and only then are the pixels read with
SimpleITK (GDCM) from the exact, sorted file list.

What leaves the reader: voxels in HU (int16), spacing, origin, direction, and
a :class:`SeriesInfo` with modality, scanner model, kernel, slice thickness,
patient position. Never names, IDs, dates or UIDs.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import SimpleITK as sitk
from pydantic import Field

from pipeline.data import InputPath, SeriesInfo, Volume
from pipeline.errors import InputError
from pipeline.stage import Params, stage

log = logging.getLogger("headmodel.stages.io.dicom")

# Only these tags are read from the headers (privacy and speed).
_HEADER_TAGS = [
    "SOPClassUID",
    "Modality",
    "SeriesInstanceUID",
    "SeriesDescription",
    "SeriesNumber",
    "ImageType",
    "ImagePositionPatient",
    "ImageOrientationPatient",
    "PixelSpacing",
    "SliceThickness",
    "GantryDetectorTilt",
    "Rows",
    "Columns",
    "RescaleSlope",
    "RescaleIntercept",
    "Manufacturer",
    "ManufacturerModelName",
    "ConvolutionKernel",
    "PatientPosition",
    "InstanceNumber",
    "NumberOfFrames",
]


class ReadDicomParams(Params):
    """How to choose and check the CT series."""

    series: str | None = Field(
        None,
        description="SeriesInstanceUID or SeriesDescription of the series to read when the folder "
        "holds several; default: the CT series with the most slices.",
    )
    spacing_tolerance_mm: float = Field(
        0.01,
        gt=0,
        le=1.0,
        description="Largest deviation (mm) of a slice gap from the median gap still called uniform.",
    )
    tilt_tolerance_deg: float = Field(
        0.05,
        gt=0,
        le=5.0,
        description="Largest angle (deg) between slice stacking and slice normal still called untilted.",
    )


@dataclass(frozen=True)
class _Header:
    path: Path
    modality: str
    series_uid: str
    description: str
    image_type: tuple[str, ...]
    position: np.ndarray | None
    orientation: np.ndarray | None
    spacing: tuple[float, float] | None
    rows: int
    cols: int
    slope: float
    intercept: float
    tilt_deg: float
    frames: int
    ds: Any


def _read_header(path: Path) -> _Header | str:
    """A header, or the reason the file is skipped."""
    import pydicom
    from pydicom.errors import InvalidDicomError

    try:
        ds = pydicom.dcmread(path, stop_before_pixels=True, specific_tags=_HEADER_TAGS)
    except InvalidDicomError:
        return "not a DICOM file"
    except (OSError, EOFError, ValueError, TypeError, AttributeError, KeyError) as exc:
        return f"unreadable DICOM ({type(exc).__name__})"
    if "Rows" not in ds or "SOPClassUID" not in ds:
        return "DICOM without image data (e.g. DICOMDIR or report)"

    def vec(name: str, n: int) -> np.ndarray | None:
        v = ds.get(name)
        if v is None:
            return None
        try:
            a = np.array([float(x) for x in v], dtype=np.float64)
        except (TypeError, ValueError):
            return None
        return a if a.size == n else None

    sp = vec("PixelSpacing", 2)
    return _Header(
        path=path,
        modality=str(ds.get("Modality", "")).upper(),
        series_uid=str(ds.get("SeriesInstanceUID", "")),
        description=str(ds.get("SeriesDescription", "") or ""),
        image_type=tuple(str(x).upper() for x in (ds.get("ImageType") or ())),
        position=vec("ImagePositionPatient", 3),
        orientation=vec("ImageOrientationPatient", 6),
        spacing=(float(sp[0]), float(sp[1])) if sp is not None else None,
        rows=int(ds.get("Rows", 0)),
        cols=int(ds.get("Columns", 0)),
        slope=float(ds.get("RescaleSlope", 1) or 1),
        intercept=float(ds.get("RescaleIntercept", 0) or 0),
        tilt_deg=float(ds.get("GantryDetectorTilt", 0) or 0),
        frames=int(ds.get("NumberOfFrames", 1) or 1),
        ds=ds,
    )


def _scan_folder(folder: Path) -> tuple[list[_Header], list[tuple[Path, str]]]:
    headers: list[_Header] = []
    skipped: list[tuple[Path, str]] = []
    for f in InputPath(folder, "ct").files():
        h = _read_header(f)
        if isinstance(h, str):
            skipped.append((f, h))
        else:
            headers.append(h)
    return headers, skipped


def _choose_series(folder: Path, headers: list[_Header], wanted: str | None) -> list[_Header]:
    groups: dict[str, list[_Header]] = {}
    for h in headers:
        groups.setdefault(h.series_uid, []).append(h)

    def label(uid: str) -> str:
        g = groups[uid]
        desc = g[0].description or "no description"
        return f"{g[0].modality} '{desc}' ({len(g)} files)"

    if wanted is not None:
        pick = [u for u in groups if u == wanted or groups[u][0].description == wanted]
        if not pick:
            listing = "; ".join(label(u) for u in groups)
            raise InputError(
                folder,
                f"no series matches stages.read_dicom.series = '{wanted}'. Series here: {listing}.",
                "Give the SeriesInstanceUID or the exact SeriesDescription of one of them.",
            )
        chosen = pick[0]
    else:
        ct = [u for u in groups if groups[u][0].modality == "CT"]
        if not ct:
            mods = ", ".join(sorted({groups[u][0].modality or "unknown" for u in groups}))
            raise InputError(
                folder,
                f"the folder holds no CT series (modalities found: {mods}).",
                "Point inputs.ct at a CT series; MR and other modalities are not supported by the CT route.",
            )
        chosen = max(ct, key=lambda u: len([h for h in groups[u] if "LOCALIZER" not in h.image_type]))
    for u in groups:
        if u != chosen:
            log.info("other series in the folder, not used: %s", label(u))
    if groups[chosen][0].modality != "CT":
        raise InputError(
            folder,
            f"the chosen series is {groups[chosen][0].modality}, not CT.",
            "Point inputs.ct at a CT series.",
        )
    return groups[chosen]


def _slice_geometry(folder: Path, hs: list[_Header], params: ReadDicomParams) -> tuple[list[_Header], dict[str, Any]]:
    """Sort slices along the normal and check orientation, spacing and tilt."""
    loc = [h for h in hs if "LOCALIZER" in h.image_type]
    for h in loc:
        log.warning("skipping localizer/scout image %s", h.path.name)
    hs = [h for h in hs if "LOCALIZER" not in h.image_type]
    bad = [h for h in hs if h.position is None or h.orientation is None or h.spacing is None]
    if bad:
        raise InputError(
            bad[0].path,
            f"{len(bad)} slice(s) lack ImagePositionPatient, ImageOrientationPatient or PixelSpacing, "
            "so their place in space is unknown.",
            "Export the series again from the scanner or PACS with full geometry.",
        )
    if any(h.frames > 1 for h in hs):
        raise InputError(
            hs[0].path,
            "multi-frame (enhanced) DICOM is not supported yet.",
            "Convert it to single-frame files (e.g. with dcm2niix or gdcmconv --split) first.",
        )
    if len(hs) < 2:
        raise InputError(
            folder, f"the CT series has only {len(hs)} image(s); a volume needs many slices.", "Give the full series."
        )
    o0 = hs[0].orientation
    assert o0 is not None
    for h in hs:
        assert h.orientation is not None
        if np.abs(h.orientation - o0).max() > 1e-3:
            raise InputError(
                h.path, "slices of the series have different orientations.", "Give a single axial acquisition."
            )
        if (h.rows, h.cols) != (hs[0].rows, hs[0].cols) or h.spacing != hs[0].spacing:
            raise InputError(
                h.path, "slices of the series have different sizes or pixel spacings.", "Give a single acquisition."
            )
    row, col = o0[:3], o0[3:]
    normal = np.cross(row, col)
    normal /= np.linalg.norm(normal)
    pos = np.array([h.position for h in hs])
    d = pos @ normal
    order = np.argsort(d, kind="stable")
    hs = [hs[i] for i in order]
    pos, d = pos[order], d[order]
    gaps = np.diff(d)
    if np.any(gaps < 1e-3):
        i = int(np.argmin(gaps))
        raise InputError(
            hs[i + 1].path,
            f"two slices share the same position ({hs[i].path.name}, {hs[i + 1].path.name}): "
            "duplicate or overlapping acquisitions.",
            "Remove duplicates or name one series with stages.read_dicom.series.",
        )
    med = float(np.median(gaps))
    uneven = float(np.abs(gaps - med).max()) > params.spacing_tolerance_mm
    steps = np.diff(pos, axis=0)
    cosang = np.clip(np.abs(steps @ normal) / np.linalg.norm(steps, axis=1), -1, 1)
    shear_deg = float(np.degrees(np.arccos(cosang)).max())
    geo = {
        "gap_min_mm": float(gaps.min()),
        "gap_max_mm": float(gaps.max()),
        "gap_median_mm": med,
        "uneven": uneven,
        "tilt_tag_deg": hs[0].tilt_deg,
        "shear_deg": shear_deg,
        "tilted": shear_deg > params.tilt_tolerance_deg,
        "normal": normal,
    }
    return hs, geo


@stage(
    name="read_dicom",
    version="1",
    params=ReadDicomParams,
    consumes={"ct": "input.ct"},
    produces=("ct_volume",),
)
def read_dicom(ct: InputPath, params: ReadDicomParams) -> Volume:
    """Read the CT series of a DICOM folder into a Volume in HU (int16, LPS mm).

    Parameters
    ----------
    ct : the run input ``inputs.ct`` (a folder).
    params : :class:`ReadDicomParams`.

    Returns
    -------
    Volume : HU voxels (int16), geometry from the headers, de-identified info.

    Raises
    ------
    InputError : not a folder, no DICOM, no CT series, missing geometry,
        gantry tilt or uneven slice spacing (named, with the figures), or
        GDCM cannot decode the pixels.
    """
    folder = Path(ct.path)
    if not folder.exists():
        raise InputError(folder, "the CT folder does not exist.", "Check inputs.ct.")
    if not folder.is_dir():
        raise InputError(
            folder, "inputs.ct must be a folder of DICOM files, not a file.", "Give the folder that holds the series."
        )
    headers, skipped = _scan_folder(folder)
    for f, why in skipped:
        log.warning("skipping %s: %s", f.relative_to(folder), why)
    if not headers:
        n = len(skipped)
        what = "is empty" if n == 0 else f"holds {n} file(s) but none is a DICOM image"
        raise InputError(
            folder, f"the CT folder {what}.", "Point inputs.ct at the folder that holds the CT series (.dcm files)."
        )
    series = _choose_series(folder, headers, params.series)
    hs, geo = _slice_geometry(folder, series, params)
    problems = []
    if geo["tilted"]:
        problems.append(
            f"the gantry is tilted (GantryDetectorTilt {geo['tilt_tag_deg']:+.1f} deg; slices are sheared "
            f"{geo['shear_deg']:.1f} deg off their normal)"
        )
    if geo["uneven"]:
        problems.append(
            f"the slice spacing is uneven ({geo['gap_min_mm']:.2f} to {geo['gap_max_mm']:.2f} mm between "
            f"slices; missing or variable slices)"
        )
    if problems:
        raise InputError(
            folder,
            "this series cannot be read as one regular volume: " + "; and ".join(problems) + ".",
            "This version refuses it rather than return a volume with a fake uniform spacing; "
            "resample it first (e.g. dcm2niix, which undoes tilt and uneven spacing), then give the result "
            "as a DICOM series.",
        )
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames([str(h.path) for h in hs])
    reader.SetOutputPixelType(sitk.sitkInt16)
    reader.MetaDataDictionaryArrayUpdateOff()  # keep tags (and identifiers) out of the image
    reader.LoadPrivateTagsOff()
    try:
        img = reader.Execute()
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[-1] if str(exc).strip() else "unknown"
        raise InputError(
            folder,
            f"GDCM could not decode the pixel data ({first}).",
            "The file may be truncated or use an unsupported compression; re-export it uncompressed.",
        ) from None
    # The geometry is ours, from the checked headers, not GDCM's guess.
    h0 = hs[0]
    assert h0.orientation is not None and h0.position is not None and h0.spacing is not None
    row, col = h0.orientation[:3], h0.orientation[3:]
    normal = geo["normal"]
    img.SetSpacing((h0.spacing[1], h0.spacing[0], geo["gap_median_mm"]))  # DICOM PixelSpacing is (row, col)
    img.SetOrigin(tuple(float(x) for x in h0.position))
    img.SetDirection(tuple(float(x) for x in np.column_stack([row, col, normal]).ravel()))
    ds = h0.ds
    thickness = ds.get("SliceThickness")
    info = SeriesInfo(
        modality="CT",
        manufacturer=str(ds.get("Manufacturer", "") or ""),
        model=str(ds.get("ManufacturerModelName", "") or ""),
        convolution_kernel=str(ds.get("ConvolutionKernel", "") or ""),
        slice_thickness_mm=float(thickness) if thickness not in (None, "") else None,
        patient_position=str(ds.get("PatientPosition", "") or ""),
        series_description=h0.description,
        n_files=len(hs),
        gantry_tilt_deg=geo["tilt_tag_deg"],
    )
    log.info(
        "read %d slices %dx%d, spacing %.3f x %.3f x %.3f mm, HU %d..%d",
        len(hs),
        h0.cols,
        h0.rows,
        *img.GetSpacing(),
        int(sitk.GetArrayViewFromImage(img).min()),
        int(sitk.GetArrayViewFromImage(img).max()),
    )
    return Volume(img, info)
