"""Read a CT DICOM series from a folder into a de-identified :class:`Volume` (HU, LPS mm).

Real folders are messy; SimpleITK alone hides the worst of it (it reads only
the first series of a folder, drops non-DICOM files silently and averages the
spacing over a missing slice). So headers are read
with pydicom first, each file is classified, the series is chosen, the
geometry is checked slice by slice, and only then are the pixels read with
SimpleITK (GDCM) from the exact, sorted file list.

What leaves the reader: voxels in HU (int16), spacing, origin, direction, and
a :class:`SeriesInfo` with modality, scanner model, kernel, slice thickness,
patient position. Never names, IDs, dates or UIDs.

``inputs.ct`` may also be one CT volume file already in HU (NRRD, NIfTI,
MetaImage: what 3D Slicer saves and dcm2niix makes of series this reader
refuses, such as multi-frame enhanced DICOM): SimpleITK reads it (LPS, as
ITK does for every format), only its voxels and geometry are kept (no
header field: NRRD and NIfTI headers can carry free text), and it must hold
air at about -1000 HU (a cone-beam CT's uncalibrated grey values would
otherwise segment as a head of bone). An InVesalius project (``.inv3``) is read
the same way, its CT only (``stages.io.inv3``).
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import SimpleITK as sitk
from pydantic import Field

from pipeline.data import InputPath, SeriesInfo, Volume, image_view_zyx
from pipeline.errors import InputError
from pipeline.stage import Params, stage
from stages.io.inv3 import INV3_SUFFIX, read_inv3

log = logging.getLogger("headmodel.stages.io.dicom")

# Above this slab (the slice spacing or thickness, whichever is larger) thin bone is partial-volumed
# away: the thick-slices phantom (5 mm) loses a quarter of its maxilla (docs/routes/ct.md).
# Clinical CBCT/CT for craniofacial planning is reconstructed at <= 1.25 mm; 2.5 leaves room for the
# bundled phantom's 2 mm and for ordinary head CTs.
THICK_SLICE_WARN_MM = 2.5

# Only these tags are read from the headers (privacy and speed).
_HEADER_TAGS = [
    "SOPClassUID",
    "Modality",
    "StudyInstanceUID",
    "SeriesInstanceUID",
    # compared between files (a slice of another patient's series) and never kept: only whether they
    # agree leaves the reader
    "PatientID",
    "PatientName",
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
    "BitsAllocated",
    "PixelPaddingValue",
    "PixelPaddingRangeLimit",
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
    irregular: Literal["resample", "refuse"] = Field(
        "resample",
        description="Gantry tilt, uneven spacing or missing slices: resample onto a regular grid (with a warning) "
        "or refuse the series.",
    )
    resample_spacing_mm: float | None = Field(
        None, gt=0, description="Slice spacing of the regular grid when resampling; default: the median slice gap."
    )
    truncated: Literal["skip", "refuse"] = Field(
        "skip", description="A truncated slice file: skip it with a warning (its gap is then resampled) or refuse."
    )


@dataclass(frozen=True)
class _Header:
    path: Path
    modality: str
    study_uid: str
    #: whose the file is, as a comparison key only (PatientID and PatientName, never written anywhere)
    patient_key: str
    sop_class: str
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
    bits: int
    ds: Any


#: why a file is skipped; files that are not DICOM or hold no image (DICOMDIR, reports) are a folder's
#: bookkeeping and are skipped quietly (the log names them); a damaged DICOM file is a warning
NOT_DICOM = "not a DICOM file"
BOOKKEEPING = "DICOM without image data (a DICOMDIR, a report or a presentation state)"
DAMAGED = "a damaged or truncated DICOM file (its header cannot be read)"
TOO_SHORT = "too short for a DICOM file (a truncated copy?)"
#: every DICOM file starts with a 128-byte preamble and "DICM"
DICOM_PREAMBLE_BYTES = 132
QUIET_SKIPS = (NOT_DICOM, BOOKKEEPING)
#: the SOP classes of stored images (CT, MR, secondary captures, ...); a DICOMDIR's is 1.2.840.10008.1.3.10
IMAGE_STORAGE_PREFIX = "1.2.840.10008.5.1.4.1.1."
#: secondary captures (screenshots, dose summaries, reformatted pictures): images without geometry
SECONDARY_CAPTURE_PREFIX = "1.2.840.10008.5.1.4.1.1.7"
#: a volume needs at least this many slices (a single picture is a localizer or a reformat)
MIN_SERIES_SLICES = 2
#: reconstruction kernels that sharpen edges (bone, lung, detail): noisier soft tissue and skin, so on
#: a tie the smoother series is read (GE's BONE, LUNG, EDGE and DETAIL, any vendor's "sharp"; Siemens's
#: B/H/I/J/Br kernels of 60 and above)
SHARP_KERNEL_WORDS = ("BONE", "LUNG", "EDGE", "SHARP", "DETAIL")
_SHARP_SIEMENS = ("B6", "B7", "B8", "B9", "H6", "H7", "H8", "H9", "I6", "I7", "I8", "J6", "J7", "J8", "BR6", "BR7",
                  "BR8")  # fmt: skip


def _has_dicom_preamble(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            head = f.read(DICOM_PREAMBLE_BYTES)
    except OSError:
        return False
    return len(head) == DICOM_PREAMBLE_BYTES and head[128:132] == b"DICM"


def _read_header(path: Path) -> _Header | str:
    """A header, or the reason the file is skipped."""
    import pydicom
    from pydicom.errors import InvalidDicomError

    try:
        ds = pydicom.dcmread(path, stop_before_pixels=True, specific_tags=_HEADER_TAGS)
    except InvalidDicomError:
        if _has_dicom_preamble(path):
            return DAMAGED
        size = path.stat().st_size if path.is_file() else 0
        if size < DICOM_PREAMBLE_BYTES and path.suffix.lower() in (".dcm", ".dicom", ""):
            return f"{TOO_SHORT}: {size} bytes"
        return NOT_DICOM
    except (OSError, EOFError, ValueError, TypeError, AttributeError, KeyError) as exc:
        return f"{DAMAGED} ({type(exc).__name__})"
    if "Rows" not in ds or "SOPClassUID" not in ds:
        media = str(getattr(getattr(ds, "file_meta", None), "MediaStorageSOPClassUID", ""))
        # an image's file (its meta header says so) without its image tags, or a file whose meta header
        # lacks the class every DICOM file names, is cut short
        return DAMAGED if not media or media.startswith(IMAGE_STORAGE_PREFIX) else BOOKKEEPING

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
        study_uid=str(ds.get("StudyInstanceUID", "")),
        patient_key=f"{ds.get('PatientID', '')}\x00{ds.get('PatientName', '')}",
        sop_class=str(ds.get("SOPClassUID", "")),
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
        bits=int(ds.get("BitsAllocated", 16) or 16),
        ds=ds,
    )


_UNCOMPRESSED = {"1.2.840.10008.1.2", "1.2.840.10008.1.2.1", "1.2.840.10008.1.2.2"}


def _truncated(h: _Header) -> bool:
    """True when an uncompressed file is shorter than its own pixel data."""
    tsyntax = str(getattr(getattr(h.ds, "file_meta", None), "TransferSyntaxUID", ""))
    if tsyntax not in _UNCOMPRESSED:
        return False  # compressed: GDCM will tell
    need = h.rows * h.cols * max(1, h.bits // 8) * max(1, h.frames)
    return h.path.stat().st_size < need


def _scan_folder(folder: Path) -> tuple[list[_Header], list[tuple[Path, str]], list[_Header]]:
    """(image headers, skipped files with reasons, truncated image headers)."""
    headers: list[_Header] = []
    skipped: list[tuple[Path, str]] = []
    truncated: list[_Header] = []
    for f in InputPath(folder, "ct").files():
        h = _read_header(f)
        if isinstance(h, str):
            skipped.append((f, h))
        elif _truncated(h):
            truncated.append(h)
        else:
            headers.append(h)
    return headers, skipped, truncated


def _sharp(kernel: str) -> bool:
    k = kernel.upper().replace(" ", "")
    return any(w in k for w in SHARP_KERNEL_WORDS) or k.startswith(_SHARP_SIEMENS)


@dataclass
class _Candidate:
    uid: str
    files: list[_Header]

    @property
    def first(self) -> _Header:
        return self.files[0]

    @property
    def slices(self) -> list[_Header]:
        return [h for h in self.files if "LOCALIZER" not in h.image_type]

    @property
    def thickness_mm(self) -> float:
        t = self.first.ds.get("SliceThickness")
        try:
            return float(t)
        except (TypeError, ValueError):
            return float("inf")

    @property
    def kernel(self) -> str:
        return str(self.first.ds.get("ConvolutionKernel", "") or "")

    def label(self) -> str:
        desc = self.first.description or "no description"
        t = f", {self.thickness_mm:g} mm" if np.isfinite(self.thickness_mm) else ""
        k = f", kernel {self.kernel}" if self.kernel else ""
        return f"{self.first.modality} '{desc}' ({len(self.files)} files{t}{k})"

    def unusable(self) -> str | None:
        """Why this series is no CT volume (None when it is one)."""
        if self.first.modality != "CT":
            return f"modality {self.first.modality or 'unknown'}, not CT"
        if all(h.sop_class.startswith(SECONDARY_CAPTURE_PREFIX) for h in self.files):
            return "secondary captures (screenshots or summaries, no slice geometry)"
        if not self.slices:
            return "a localizer (scout) only"
        if len(self.slices) < MIN_SERIES_SLICES:
            return "a single slice: not a volume"
        return None


def _choose_series(folder: Path, headers: list[_Header], wanted: str | None) -> tuple[list[_Header], list[str]]:
    """The series to read and the lines that say which, why, and why not the others.

    Among the CT volumes (not secondary captures, not localizers, at least ``MIN_SERIES_SLICES``
    slices): the most slices, then the thinnest, then the smoother kernel (:data:`SHARP_KERNEL_WORDS`).
    A tie, several studies and files of another patient are warnings.
    """
    groups: dict[str, _Candidate] = {}
    for h in headers:
        groups.setdefault(h.series_uid, _Candidate(h.series_uid, [])).files.append(h)
    cands = list(groups.values())
    if wanted is not None:
        pick = [c for c in cands if c.uid == wanted or c.first.description == wanted]
        if not pick:
            listing = "; ".join(c.label() for c in cands)
            raise InputError(
                folder,
                f"no series matches stages.read_dicom.series = '{wanted}'. Series here: {listing}.",
                "Give the SeriesInstanceUID or the exact SeriesDescription of one of them.",
            )
        chosen = pick[0]
        if chosen.first.modality != "CT":
            raise InputError(
                folder, f"the chosen series is {chosen.first.modality}, not CT.", "Point inputs.ct at a CT series."
            )
        why = "named by stages.read_dicom.series"
    else:
        usable = [c for c in cands if c.unusable() is None]
        if not usable:
            raise _no_volume(folder, cands)

        def rank(c: _Candidate) -> tuple[int, float, bool]:
            return (-len(c.slices), c.thickness_mm, _sharp(c.kernel))

        usable.sort(key=rank)
        chosen = usable[0]
        why = f"the CT volume with the most slices ({len(chosen.slices)})"
        if len(usable) > 1 and len(usable[1].slices) == len(chosen.slices):
            runner_up = usable[1]
            if runner_up.thickness_mm > chosen.thickness_mm:
                why += f", the thinnest ({chosen.thickness_mm:g} mm)"
            else:
                by_kernel = _sharp(runner_up.kernel) != _sharp(chosen.kernel)
                why += ", the smoother kernel of a tie" if by_kernel else ", first of a tie"
                log.warning(
                    "two CT series tie (%d slices of %g mm): %s and %s; reading the first (%s). To read the other, "
                    "set stages.read_dicom.series to its SeriesDescription",
                    len(chosen.slices), chosen.thickness_mm, chosen.label(), runner_up.label(),
                    "its kernel is smoother: less noise in the skin" if by_kernel else "no kernel is sharper",
                )  # fmt: skip
    lines = [f"read: {chosen.label()}: {why}"]
    for c in cands:
        if c is not chosen:
            lines.append(f"not read: {c.label()}: {c.unusable() or _why_not(c, chosen, wanted)}")
    for line in lines[1:]:
        log.info("other series in the folder, %s", line)
    if len(cands) > 1:
        log.warning("the folder holds %d series; %s", len(cands), lines[0])
    studies = {c.first.study_uid for c in cands if c.unusable() is None or c is chosen}
    if len(studies) > 1:
        log.warning(
            "the folder mixes %d studies (several examinations); the series read is from one of them. Give the "
            "folder of one study, or name the series (stages.read_dicom.series)", len(studies),
        )  # fmt: skip
    files = chosen.files
    owners = Counter(h.patient_key for h in files)
    if len(owners) > 1:
        main = owners.most_common(1)[0][0]
        foreign = [h for h in files if h.patient_key != main]
        log.warning(
            "%d file(s) of the series belong to another patient (their patient tags differ from the other %d "
            "slices): skipped, and their gaps interpolated. Check the export", len(foreign), len(files) - len(foreign),
        )  # fmt: skip
        files = [h for h in files if h.patient_key == main]
        lines.append(f"skipped: {len(foreign)} file(s) of another patient in the series")
    return files, lines


def _why_not(c: _Candidate, chosen: _Candidate, wanted: str | None) -> str:
    """Why a CT volume is not the one read."""
    if wanted is not None:
        return "not the series named"
    if len(c.slices) < len(chosen.slices):
        return f"fewer slices ({len(c.slices)} against {len(chosen.slices)})"
    if c.thickness_mm > chosen.thickness_mm:
        return f"thicker slices ({c.thickness_mm:g} against {chosen.thickness_mm:g} mm)"
    if _sharp(c.kernel) and not _sharp(chosen.kernel):
        return "a sharper kernel (noisier skin) in a tie"
    return "second in a tie"


def _no_volume(folder: Path, cands: list[_Candidate]) -> InputError:
    """The error for a folder without a CT volume, saying what it holds instead."""
    kinds = {c.unusable() for c in cands}
    if all(c.first.modality != "CT" for c in cands):
        mods = ", ".join(sorted({c.first.modality or "unknown" for c in cands}))
        return InputError(
            folder,
            f"the folder holds no CT series (modalities found: {mods}).",
            "Point inputs.ct at a CT series; MR and other modalities are not supported by the CT route.",
        )
    listing = "; ".join(f"{c.label()}: {c.unusable()}" for c in cands)
    if kinds == {"secondary captures (screenshots or summaries, no slice geometry)"}:
        problem = f"the folder holds only secondary captures (screenshots or summaries), no CT slices: {listing}."
    elif kinds == {"a localizer (scout) only"}:
        problem = f"the folder holds only a localizer (scout) image, no CT volume: {listing}."
    else:
        problem = f"the folder holds no CT volume: {listing}."
    return InputError(folder, problem, "Export the CT series itself (its axial slices) from the scanner or PACS.")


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
            "Convert it to a volume file (dcm2niix -z y FOLDER makes a .nii.gz; 3D Slicer saves .nrrd) and "
            "give that file as inputs.ct.",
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
    version="3",
    params=ReadDicomParams,
    consumes={"ct": "input.ct"},
    produces=("ct_volume",),
)
def read_dicom(ct: InputPath, params: ReadDicomParams) -> Volume:
    """Read the CT series of a DICOM folder into a Volume in HU (int16, LPS mm).

    Headers are read first (only the tags the pipeline needs), the series chosen (the CT series
    with the most slices, or ``params.series``), the slice geometry checked; a tilted gantry or
    uneven spacing is resampled onto a regular grid (or refused), truncated slices skipped (or
    refused), and pixel padding handled before the pixels are read by SimpleITK (GDCM) from the sorted
    file list. A series whose slices are thicker or farther apart than
    :data:`THICK_SLICE_WARN_MM` gets a warning note.

    Parameters
    ----------
    ct : InputPath
        The run input ``inputs.ct``: a folder of DICOM files, or a volume file in HU
        (:data:`VOLUME_SUFFIXES`; see the module docstring).
    params : ReadDicomParams
        Series choice, tolerances (mm, deg) and what to do with irregular or truncated series.

    Returns
    -------
    Volume
        HU voxels (int16) with spacing, origin and direction (LPS mm) from the checked headers, and a
        de-identified :class:`~pipeline.data.SeriesInfo` (modality, scanner, kernel, slice thickness,
        patient position, notes on what the reader did).

    Raises
    ------
    InputError
        Not a folder, no DICOM, no CT series, missing geometry,
        gantry tilt or uneven slice spacing with ``irregular=refuse`` (named, with the figures),
        truncated slices with ``truncated=refuse``, or GDCM cannot decode the pixels; a volume file
        that cannot be read or holds no air at about -1000 HU.

    Examples
    --------
    >>> from pipeline.data import InputPath
    >>> from stages.io.dicom import read_dicom
    >>> ct = read_dicom(InputPath(Path("data/s01/CT"), "ct"), irregular="refuse")  # doctest: +SKIP
    >>> ct.spacing_mm, ct.info.n_files  # doctest: +SKIP
    ((0.488, 0.488, 1.0), 214)
    """
    folder = Path(ct.path)
    if not folder.exists():
        raise InputError(folder, "the CT folder does not exist.", "Check inputs.ct.")
    if not folder.is_dir():
        if folder.name.lower().endswith(VOLUME_SUFFIXES):
            return _read_volume_file(folder)
        raise InputError(
            folder,
            "inputs.ct must be a folder of DICOM files or a CT volume file "
            f"({', '.join(VOLUME_SUFFIXES)}), not this kind of file.",
            "Give the folder that holds the series, or the volume file.",
        )
    headers, skipped, truncated = _scan_folder(folder)
    for f, why in skipped:
        (log.info if why in QUIET_SKIPS else log.warning)("skipping %s: %s", f.relative_to(folder), why)
    if not headers:
        n = len(skipped) + len(truncated)
        what = "is empty" if n == 0 else f"holds {n} file(s) but none is a readable DICOM image"
        reasons: dict[str, int] = {}
        for _f, why in skipped:
            key = why.split(":")[0]
            reasons[key] = reasons.get(key, 0) + 1
        if truncated:
            reasons["truncated (shorter than their pixel data)"] = len(truncated)
        if reasons:
            what += " (" + "; ".join(f"{k}: {v}" for k, v in reasons.items()) + ")"
        raise InputError(
            folder, f"the CT folder {what}.", "Point inputs.ct at the folder that holds the CT series (.dcm files)."
        )
    series, selection = _choose_series(folder, headers, params.series)
    uid = series[0].series_uid
    bad = [h for h in truncated if h.series_uid == uid]
    if bad and params.truncated == "refuse":
        raise InputError(
            bad[0].path,
            f"{len(bad)} slice file(s) of the series are truncated (shorter than their pixel data).",
            "Copy the series again from the source, or set stages.read_dicom.truncated=skip.",
        )
    for h in bad:
        log.warning("skipping %s: truncated (shorter than its pixel data); its slice will be interpolated", h.path.name)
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
    if problems and params.irregular == "refuse":
        raise InputError(
            folder,
            "this series cannot be read as one regular volume: " + "; and ".join(problems) + ".",
            "Set stages.read_dicom.irregular=resample to resample it onto a regular grid, or resample it "
            "yourself (e.g. 3D Slicer) and give the volume file (.nrrd, .nii.gz) as inputs.ct.",
        )
    img = _read_pixels(folder, hs)
    h0 = hs[0]
    notes: list[str] = []
    img = _apply_padding(img, h0, notes)  # before any resampling blends padding into tissue
    assert h0.orientation is not None and h0.position is not None and h0.spacing is not None
    row, col = h0.orientation[:3], h0.orientation[3:]
    normal = geo["normal"]
    if problems:
        spacing = params.resample_spacing_mm or geo["gap_median_mm"]
        img = _resample_regular(img, hs, row, col, normal, spacing)
        msg = "; ".join(problems) + f": resampled onto a regular grid of {spacing:.3f} mm slices"
        if geo["gap_max_mm"] > 1.5 * spacing:
            msg += f" (largest gap {geo['gap_max_mm']:.2f} mm is interpolated)"
        log.warning("%s", msg)
        notes.append(msg)
    else:
        # the geometry is ours, from the checked headers, not GDCM's guess
        img.SetSpacing((h0.spacing[1], h0.spacing[0], geo["gap_median_mm"]))  # DICOM PixelSpacing is (row, col)
        img.SetOrigin(tuple(float(x) for x in h0.position))
        img.SetDirection(tuple(float(x) for x in np.column_stack([row, col, normal]).ravel()))
    ds = h0.ds
    thickness = ds.get("SliceThickness")
    thickness_mm = float(thickness) if thickness not in (None, "") else None
    notes += _thick_slices(max(float(img.GetSpacing()[2]), thickness_mm or 0.0))
    info = SeriesInfo(
        modality="CT",
        manufacturer=str(ds.get("Manufacturer", "") or ""),
        model=str(ds.get("ManufacturerModelName", "") or ""),
        convolution_kernel=str(ds.get("ConvolutionKernel", "") or ""),
        slice_thickness_mm=thickness_mm,
        patient_position=str(ds.get("PatientPosition", "") or ""),
        series_description=h0.description,
        n_files=len(hs),
        gantry_tilt_deg=geo["tilt_tag_deg"],
        notes=tuple(notes),
        selection=tuple(selection),
    )
    a = image_view_zyx(img)
    log.info(
        "read %d slices %dx%d -> %s voxels, spacing %.3f x %.3f x %.3f mm, HU %d..%d",
        len(hs),
        h0.cols,
        h0.rows,
        "x".join(str(n) for n in img.GetSize()),
        *img.GetSpacing(),
        int(a.min()),
        int(a.max()),
    )
    return Volume(img, info)


#: volume files inputs.ct may name instead of a DICOM folder (SimpleITK reads them)
VOLUME_SUFFIXES = (".nrrd", ".nhdr", ".nii", ".nii.gz", ".mha", ".mhd", INV3_SUFFIX)
#: a head CT in HU has air (the room, the airway) at about -1000 HU: at least this fraction of
#: voxels below -900 HU (the bundled phantom: 40 %; a CT cropped to the skull still has its airway
#: and the air between the skin and the crop's corners, > 1 %)
MIN_AIR_FRACTION = 0.001


def _thick_slices(slab_mm: float) -> list[str]:
    """The warning (logged, and returned as the series' note) for a slab over THICK_SLICE_WARN_MM."""
    if slab_mm <= THICK_SLICE_WARN_MM:
        return []
    msg = (
        f"the slices are {slab_mm:.1f} mm thick or apart: thin bone (palate, orbit floors, sinus walls) "
        f"is averaged over {slab_mm:.1f} mm and partly lost (on the phantom at 5 mm: maxilla Dice 0.77, "
        f"cranium 0.90, against 0.93 and 0.98 at 2 mm); for bone models and surgery planning give a "
        f"series of <= {THICK_SLICE_WARN_MM} mm slices"
    )
    log.warning("%s", msg)
    return [msg]


def _read_volume_file(path: Path) -> Volume:
    """A CT volume file (``VOLUME_SUFFIXES``) in HU as a Volume: voxels and geometry only."""
    try:
        src = read_inv3(path) if path.name.lower().endswith(INV3_SUFFIX) else sitk.ReadImage(str(path))
    except RuntimeError:
        raise InputError(
            path,
            "SimpleITK cannot read this volume file (truncated, or not the format its name says).",
            "Check that the file is complete, or save the volume again.",
        ) from None
    if src.GetDimension() != 3 or src.GetNumberOfComponentsPerPixel() != 1:
        raise InputError(
            path,
            f"the volume is {src.GetDimension()}-D with {src.GetNumberOfComponentsPerPixel()} value(s) per voxel; "
            "a CT is 3-D with one.",
            "Give the CT volume itself (not a 2-D image, a time series or a colour rendering).",
        )
    a = sitk.GetArrayFromImage(src)  # (z, y, x), any scalar pixel type
    lo, hi = float(np.min(a)), float(np.max(a))
    air = float(np.count_nonzero(a < -900)) / a.size
    if air < MIN_AIR_FRACTION:
        raise InputError(
            path,
            f"the volume holds no air at about -1000 HU (values {lo:.0f} to {hi:.0f}; {100 * air:.2f} % below "
            "-900): it is not in Hounsfield units (a cone-beam CT's uncalibrated grey values, or a scaled export).",
            "Convert it to HU first (the scanner's rescale slope and intercept, or a CBCT's HU calibration), "
            "or give the DICOM series.",
        )
    if lo < -32768 or hi > 32767:
        raise InputError(path, f"HU values {lo:.0f} to {hi:.0f} do not fit 16 bits.", "Give the CT volume in HU.")
    img = sitk.GetImageFromArray(np.rint(a).astype(np.int16) if a.dtype.kind == "f" else a.astype(np.int16))
    img.SetSpacing(src.GetSpacing())
    img.SetOrigin(src.GetOrigin())
    img.SetDirection(src.GetDirection())  # a fresh image: none of the file's metadata comes along
    info = SeriesInfo(
        modality="CT",
        series_description="",
        n_files=1,
        notes=(
            f"read from a {next(s for s in VOLUME_SUFFIXES if path.name.lower().endswith(s))} volume file",
            *_thick_slices(float(img.GetSpacing()[2])),
        ),
    )
    log.info(
        "read a volume file: %s voxels, spacing %.3f x %.3f x %.3f mm, HU %d..%d",
        "x".join(str(n) for n in img.GetSize()),
        *img.GetSpacing(),
        int(lo),
        int(hi),
    )
    return Volume(img, info)


def _read_pixels(folder: Path, hs: list[_Header]) -> sitk.Image:
    """Pixels of the sorted slices, in HU (GDCM applies the rescale), int16."""
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames([str(h.path) for h in hs])
    reader.SetOutputPixelType(sitk.sitkInt16)
    reader.MetaDataDictionaryArrayUpdateOff()  # keep tags (and identifiers) out of the image
    reader.LoadPrivateTagsOff()
    try:
        return reader.Execute()
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[-1] if str(exc).strip() else "unknown"
        # find the file GDCM cannot decode, to name it
        for h in hs:
            try:
                sitk.ReadImage(str(h.path))
            except RuntimeError:
                raise InputError(
                    h.path,
                    f"GDCM could not decode the pixel data ({first}).",
                    "The file may be truncated or use an unsupported compression; re-export it uncompressed.",
                ) from None
        raise InputError(folder, f"GDCM could not read the series ({first}).", "Re-export the series.") from None


def _resample_regular(
    img: sitk.Image, hs: list[_Header], row: np.ndarray, col: np.ndarray, normal: np.ndarray, spacing_mm: float
) -> sitk.Image:
    """Resample sheared (gantry tilt) and/or unevenly spaced slices onto a regular grid.

    The grid keeps the slices' own in-plane axes (row, col) and stacks along
    their normal, every ``spacing_mm``; it is widened in-plane to hold every
    slice after the shear. Each output slice interpolates linearly between the
    two source slices around it, each shifted in-plane to its true position.
    """
    from scipy.ndimage import shift as nd_shift

    src = sitk.GetArrayFromImage(img)  # (k, rows, cols), slices in hs order
    h0 = hs[0]
    assert h0.spacing is not None and h0.position is not None
    dy, dx = h0.spacing  # PixelSpacing = (row spacing, column spacing)
    pos = np.array([h.position for h in hs])
    rel = pos - pos[0]
    a = rel @ row / dx  # each slice's origin in output pixels, along the rows
    b = rel @ col / dy
    d = rel @ normal
    amin, bmin = np.floor(a.min()), np.floor(b.min())
    nx = src.shape[2] + int(np.ceil(a.max() - amin))
    ny = src.shape[1] + int(np.ceil(b.max() - bmin))
    nt = int(np.floor(d[-1] / spacing_mm + 1e-6)) + 1
    out = np.full((nt, ny, nx), -1024, np.int16)
    pad = np.full((ny, nx), -1024, np.float32)
    cache: dict[int, np.ndarray] = {}

    def placed(k: int) -> np.ndarray:
        if k not in cache:
            canvas = pad.copy()
            canvas[: src.shape[1], : src.shape[2]] = src[k]
            # move slice k from the canvas origin to its true place in the output grid
            cache[k] = nd_shift(canvas, (b[k] - bmin, a[k] - amin), order=1, mode="constant", cval=-1024.0)
            for old in [j for j in cache if j < k - 1]:
                del cache[old]
        return cache[k]

    for t in range(nt):
        dt = t * spacing_mm
        k = int(np.clip(np.searchsorted(d, dt, side="right") - 1, 0, len(d) - 2))
        w = float(np.clip((dt - d[k]) / (d[k + 1] - d[k]), 0.0, 1.0))
        out[t] = np.rint((1 - w) * placed(k) + w * placed(k + 1)).astype(np.int16)
    res = sitk.GetImageFromArray(out)
    res.SetSpacing((dx, dy, spacing_mm))
    res.SetOrigin(tuple(float(v) for v in pos[0] + amin * dx * row + bmin * dy * col))
    res.SetDirection(tuple(float(v) for v in np.column_stack([row, col, normal]).ravel()))
    return res


def _apply_padding(img: sitk.Image, h0: _Header, notes: list[str]) -> sitk.Image:
    """Voxels at the series' PixelPaddingValue (outside the scan field) become air (-1024 HU)."""
    ds = h0.ds
    pad = ds.get("PixelPaddingValue")
    if pad is None:
        return img
    try:
        pad_hu = float(pad) * h0.slope + h0.intercept
        limit = ds.get("PixelPaddingRangeLimit")
        lim_hu = float(limit) * h0.slope + h0.intercept if limit is not None else pad_hu
    except (TypeError, ValueError):
        return img
    lo, hi = min(pad_hu, lim_hu), max(pad_hu, lim_hu)
    a = sitk.GetArrayFromImage(img)
    m = (a >= lo) & (a <= hi)
    if m.any():
        a[m] = -1024
        out = sitk.GetImageFromArray(a)
        out.CopyInformation(img)
        notes.append(f"{int(m.sum())} padding voxels ({lo:.0f}..{hi:.0f} HU) set to air")
        return out
    return img
