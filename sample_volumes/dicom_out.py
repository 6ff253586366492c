"""Write a CT volume as a standard DICOM series (CT Image Storage, one file per slice).

HU are stored as signed 16-bit values with RescaleIntercept −1024 and slope 1,
as most scanners do; geometry goes into ImagePositionPatient,
ImageOrientationPatient, PixelSpacing and SliceThickness. UIDs are derived
deterministically from the seed and name (``2.25.<hash>`` form), so the same
phantom gives byte-identical files. No patient identifiers are written unless
a test asks for fake ones (``identity``) to check that nothing leaks them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import SimpleITK as sitk

__all__ = ["write_ct_series", "write_study"]

CT_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.2"


def write_ct_series(
    image: sitk.Image,
    folder: str | Path,
    *,
    seed: int = 0,
    name: str = "phantom",
    series_description: str = "headmodel phantom",
    identity: dict[str, str] | None = None,
    patient_position: str = "HFS",
    intercept: float = -1024.0,
    slope: float = 1.0,
    kernel: str = "SYNTHETIC",
    gantry_tilt_deg: float | None = None,
    series_number: int = 1,
    uid_salt: str = "",
    stored: str = "signed",
    padding_value: int | None = None,
    transfer_syntax: str = "explicit",
    stack_vector_mm: tuple[float, float, float] | None = None,
    modality: str = "CT",
    image_type: tuple[str, ...] = ("DERIVED", "SECONDARY", "AXIAL"),
) -> list[Path]:
    """Write ``image`` (int16 HU) as slices ``folder/slice_NNNN.dcm``; returns the paths.

    Parameters
    ----------
    identity : fake patient tags (PatientName, PatientID, PatientBirthDate...)
        for de-identification tests; default none.
    stored : ``signed`` (int16) or ``unsigned`` (uint16, needs intercept <= -1024).
    padding_value : a stored value written outside the body's field (PixelPaddingValue).
    transfer_syntax : ``explicit`` (little endian), ``rle``, ``jpeg-lossless`` or ``jpeg2000``.
    stack_vector_mm : offset between consecutive slices' ImagePositionPatient; default
        the image's third axis times its spacing. A vector off the slice normal makes a
        sheared (gantry-tilted) series.
    """
    import pydicom
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    arr = sitk.GetArrayFromImage(image)  # (z, y, x)
    spacing = image.GetSpacing()
    direction = np.array(image.GetDirection()).reshape(3, 3)
    origin = np.array(image.GetOrigin())
    row_dir, col_dir, normal = direction[:, 0], direction[:, 1], direction[:, 2]
    salt = [str(seed), name, uid_salt]
    study = generate_uid(entropy_srcs=[*salt, "study"])
    series = generate_uid(entropy_srcs=[*salt, "series", str(series_number)])
    frame = generate_uid(entropy_srcs=[*salt, "frame"])
    paths = []
    values = np.rint((arr.astype(np.float64) - intercept) / slope)
    lo, hi, dtype = (-32768, 32767, np.int16) if stored == "signed" else (0, 65535, np.uint16)
    if values.min() < lo or values.max() > hi:
        raise ValueError(f"HU out of the {stored} 16-bit range for this rescale")
    stored_px = values.astype(dtype)
    if padding_value is not None:
        stored_px[arr <= -1000] = padding_value  # the scanner's "no data" outside the patient
    step = np.asarray(stack_vector_mm, float) if stack_vector_mm is not None else normal * spacing[2]
    for k in range(arr.shape[0]):
        sop = generate_uid(entropy_srcs=[*salt, "sop", str(series_number), str(k)])
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = CT_IMAGE_STORAGE
        meta.MediaStorageSOPInstanceUID = sop
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        meta.ImplementationClassUID = generate_uid(entropy_srcs=["headmodel"])
        ds = Dataset()
        ds.file_meta = meta
        ds.SOPClassUID = CT_IMAGE_STORAGE
        ds.SOPInstanceUID = sop
        ds.StudyInstanceUID = study
        ds.SeriesInstanceUID = series
        ds.FrameOfReferenceUID = frame
        ds.Modality = modality
        ds.Manufacturer = "headmodel"
        ds.ManufacturerModelName = "synthetic phantom"
        ds.SeriesDescription = series_description
        ds.SeriesNumber = series_number
        ds.InstanceNumber = k + 1
        ds.ImageType = list(image_type)
        ds.PatientName = ""
        ds.PatientID = ""
        ds.PatientIdentityRemoved = "YES"
        for tag, value in (identity or {}).items():
            setattr(ds, tag, value)
        ds.PatientPosition = patient_position
        ds.BodyPartExamined = "HEAD"
        ds.ConvolutionKernel = kernel
        ds.SliceThickness = f"{spacing[2]:.4g}"
        pos = origin + step * k
        ds.ImagePositionPatient = [f"{v:.6g}" for v in pos]
        ds.ImageOrientationPatient = [f"{v:.6g}" for v in (*row_dir, *col_dir)]
        ds.PixelSpacing = [f"{spacing[1]:.6g}", f"{spacing[0]:.6g}"]
        ds.SliceLocation = f"{pos @ normal:.6g}"
        if gantry_tilt_deg is not None:
            ds.GantryDetectorTilt = f"{gantry_tilt_deg:.4g}"
        ds.Rows, ds.Columns = arr.shape[1], arr.shape[2]
        ds.SamplesPerPixel = 1
        ds.PhotometricInterpretation = "MONOCHROME2"
        ds.BitsAllocated = 16
        ds.BitsStored = 16
        ds.HighBit = 15
        ds.PixelRepresentation = 1 if stored == "signed" else 0
        if padding_value is not None:
            ds.PixelPaddingValue = int(padding_value)
        ds.RescaleIntercept = f"{intercept:.6g}"
        ds.RescaleSlope = f"{slope:.6g}"
        ds.RescaleType = "HU"
        ds.WindowCenter = "40"
        ds.WindowWidth = "400"
        ds.PixelData = stored_px[k].tobytes()
        p = folder / f"slice_{k:04d}.dcm"
        if transfer_syntax == "rle":
            from pydicom.uid import RLELossless

            ds.compress(RLELossless)
        elif transfer_syntax in ("jpeg-lossless", "jpeg2000"):
            _encapsulate_with_gdcm(ds, stored_px[k], transfer_syntax)
        elif transfer_syntax != "explicit":
            raise ValueError(f"unknown transfer syntax {transfer_syntax}")
        pydicom.dcmwrite(p, ds, enforce_file_format=True)
        paths.append(p)
    return paths


def _encapsulate_with_gdcm(ds, pixels: np.ndarray, syntax: str) -> None:
    """Compress one slice's pixels with GDCM (through SimpleITK) and put them into ``ds``.

    pydicom encodes RLE itself but not JPEG; GDCM does both lossless JPEG
    flavours, so its encapsulated stream is transplanted into our dataset.
    """
    import tempfile

    import pydicom

    compressor = {"jpeg-lossless": "JPEG", "jpeg2000": "JPEG2000"}[syntax]
    img = sitk.GetImageFromArray(pixels)
    with tempfile.TemporaryDirectory() as tmp:
        f = Path(tmp) / "c.dcm"
        w = sitk.ImageFileWriter()
        w.SetFileName(str(f))
        w.SetUseCompression(True)
        w.SetCompressor(compressor)
        w.Execute(img)
        enc = pydicom.dcmread(f)
    ds.file_meta.TransferSyntaxUID = enc.file_meta.TransferSyntaxUID
    ds.PixelData = enc.PixelData
    ds["PixelData"].is_undefined_length = True
    ds["PixelData"].VR = "OB"


#: Secondary Capture Image Storage: screenshots and summaries a scanner adds to a study
SECONDARY_CAPTURE = "1.2.840.10008.5.1.4.1.1.7"


def write_study(
    image: sitk.Image,
    folder: str | Path,
    *,
    seed: int = 0,
    name: str = "study",
    layout: str = "flat",
    thick_mm: float = 5.0,
    identity: dict[str, str] | None = None,
) -> dict[str, list[Path]]:
    """Write ``image`` as a scanner's whole study: what a real export folder holds.

    The study has a localizer (one scout image), a thick series (``thick_mm`` slabs averaged from the
    image), two thin series of the same slices reconstructed with a standard and a bone kernel (``STD``
    and ``BONE``, named with their slice spacing: ``STD 1mm``), and two secondary captures (a dose
    summary and a screenshot: no slice geometry).
    ``layout="flat"`` writes them into one folder as ``<series>_slice_NNNN.dcm``; ``layout="dicomdir"``
    as a PACS or a CD does: a ``DICOMDIR`` index and files without extension in nested folders
    (``PT000000/ST000000/SE00000n/IM00000k``, pydicom's :class:`~pydicom.fileset.FileSet`).

    Parameters
    ----------
    image : SimpleITK.Image
        The CT (int16 HU), the thin series' geometry.
    folder : str or Path
        Where the study goes (created).
    seed, name : int, str
        Make the UIDs (deterministic).
    layout : {"flat", "dicomdir"}
        The folder's layout.
    thick_mm : float
        The thick series' slab (mm).
    identity : dict, optional
        Fake patient tags for every file (privacy tests).

    Returns
    -------
    dict of str to list of Path
        Series name (``localizer``, ``thick``, ``std``, ``bone``, ``secondary``) -> its files.

    Examples
    --------
    >>> files = write_study(phantom_ct, "study", layout="dicomdir")  # doctest: +SKIP
    >>> sorted(files)  # doctest: +SKIP
    ['bone', 'localizer', 'secondary', 'std', 'thick']
    """
    import tempfile

    import pydicom

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=".study-", dir=folder)) if layout == "dicomdir" else folder
    if layout == "dicomdir" and not (identity or {}).get("PatientID"):
        # a DICOMDIR's patient and study records need an ID, a date and a time; these name no one
        identity = {"PatientID": "PHANTOM", "StudyDate": "20000101", "StudyTime": "000000", "StudyID": "1",
                    **(identity or {})}  # fmt: skip
    common = {"seed": seed, "name": name, "identity": identity}
    out: dict[str, list[Path]] = {}
    thin = f"{image.GetSpacing()[2]:g}mm"
    axial = ("ORIGINAL", "PRIMARY", "AXIAL")
    out["std"] = write_ct_series(image, work / "std", series_number=2, series_description=f"STD {thin}",
                                 kernel="STANDARD", image_type=axial, **common)  # fmt: skip
    out["bone"] = write_ct_series(image, work / "bone", series_number=3, series_description=f"BONE {thin}",
                                  kernel="BONE", image_type=axial, **common)  # fmt: skip
    k = max(1, round(thick_mm / image.GetSpacing()[2]))
    thick = sitk.BinShrink(image, [1, 1, k])
    out["thick"] = write_ct_series(sitk.Cast(thick, sitk.sitkInt16), work / "thick", series_number=4,
                                   series_description=f"{thick_mm:g} mm", kernel="STANDARD", **common)  # fmt: skip
    mid = image.GetSize()[2] // 2
    scout = image[:, :, mid : mid + 1]
    out["localizer"] = write_ct_series(scout, work / "localizer", series_number=1, series_description="Scout",
                                       image_type=("ORIGINAL", "PRIMARY", "LOCALIZER"), **common)  # fmt: skip
    sc = []
    for i, what in enumerate(("Dose Report", "Screen Save")):
        ds = pydicom.dcmread(out["std"][0])
        uid = pydicom.uid.generate_uid(entropy_srcs=[str(seed), name, "sc", str(i)])
        ds.file_meta.MediaStorageSOPClassUID = ds.SOPClassUID = SECONDARY_CAPTURE
        ds.file_meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID = uid
        ds.SeriesInstanceUID = pydicom.uid.generate_uid(entropy_srcs=[str(seed), name, "sc-series", str(i)])
        ds.SeriesDescription, ds.SeriesNumber, ds.ImageType = what, 900 + i, ["DERIVED", "SECONDARY", "SCREEN SAVE"]
        for tag in ("ImagePositionPatient", "ImageOrientationPatient", "PixelSpacing", "SliceLocation"):
            delattr(ds, tag)
        p = work / "secondary" / f"sc_{i}.dcm"
        p.parent.mkdir(parents=True, exist_ok=True)
        pydicom.dcmwrite(p, ds, enforce_file_format=True)
        sc.append(p)
    out["secondary"] = sc
    if layout == "flat":
        flat: dict[str, list[Path]] = {}
        for series, files in out.items():
            flat[series] = []
            for f in files:
                dest = folder / f"{series}_{f.name}"
                f.rename(dest)
                flat[series].append(dest)
            (folder / series).rmdir()
        return flat
    if layout != "dicomdir":
        raise ValueError(f"unknown layout {layout}")
    import shutil

    from pydicom.fileset import FileSet

    series_of = {}
    fs = FileSet()
    for series, files in out.items():
        for f in files:
            series_of[str(pydicom.dcmread(f, stop_before_pixels=True).SOPInstanceUID)] = series
            fs.add(f)
    fs.write(folder)
    placed: dict[str, list[Path]] = {s: [] for s in out}
    for inst in fs:
        placed[series_of[str(inst.SOPInstanceUID)]].append(Path(inst.path))
    shutil.rmtree(work)
    return placed
