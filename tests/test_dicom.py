"""DICOM reading: geometry and HU of the bundled phantom, series choice, skipped files, refusals."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pydicom
import pytest
import SimpleITK as sitk

from pipeline.data import InputPath
from pipeline.errors import InputError
from sample_volumes.dicom_out import write_ct_series
from stages.io.dicom import read_dicom
from stages.report.targets import DICOM_DECIMAL_REL
from tests.conftest import BUNDLED


def _read(folder: Path, **kw):
    return read_dicom(InputPath(folder, "ct"), **kw)


def test_bundled_phantom_geometry_and_hu() -> None:
    vol = _read(BUNDLED / "ct")
    grid = json.loads((BUNDLED / "phantom.json").read_text())["grid"]
    assert vol.image.GetSize() == tuple(grid["size_xyz"])
    np.testing.assert_allclose(vol.spacing_mm, grid["spacing_mm"], rtol=DICOM_DECIMAL_REL)
    np.testing.assert_allclose(vol.image.GetOrigin(), grid["origin_mm"], rtol=DICOM_DECIMAL_REL, atol=1e-4)
    assert vol.image.GetDirection() == (1, 0, 0, 0, 1, 0, 0, 0, 1)
    assert vol.image.GetPixelID() == sitk.sitkInt16
    # HU = stored * slope + intercept, exactly, slice by slice
    ds = pydicom.dcmread(BUNDLED / "ct" / "slice_0060.dcm")
    hu = ds.pixel_array.astype(np.int32) * int(ds.RescaleSlope) + int(ds.RescaleIntercept)
    np.testing.assert_array_equal(vol.array_zyx()[60], hu)
    assert vol.info.modality == "CT" and vol.info.patient_position == "HFS"
    assert vol.array_zyx().min() >= -1100 and vol.array_zyx().max() >= 2000  # air ... enamel


def _small_series(tmp_path: Path, name: str, n: int = 6, **kw) -> Path:
    arr = np.full((n, 16, 16), -1000, np.int16)
    arr[:, 4:12, 4:12] = 40
    img = sitk.GetImageFromArray(arr)
    img.SetSpacing((1.0, 1.0, 2.0))
    return Path(write_ct_series(img, tmp_path / name, **kw)[0]).parent


def test_several_series_picks_the_ct_with_most_slices_and_logs_the_others(tmp_path: Path, caplog) -> None:
    folder = tmp_path / "mixed"
    a = _small_series(tmp_path, "a", n=4, series_number=1, series_description="short")
    b = _small_series(tmp_path, "b", n=9, series_number=2, series_description="long")
    folder.mkdir()
    for src in (a, b):
        for f in src.iterdir():
            shutil.copy(f, folder / f"{src.name}_{f.name}")
    with caplog.at_level(logging.INFO):
        vol = _read(folder)
    assert vol.image.GetSize()[2] == 9
    assert "short" in caplog.text
    vol = _read(folder, series="short")
    assert vol.image.GetSize()[2] == 4
    with pytest.raises(InputError, match="no series matches"):
        _read(folder, series="nothing")


def test_non_dicom_files_are_skipped_quietly_and_named_in_the_log(tmp_path: Path, caplog) -> None:
    """A folder's bookkeeping (a README, a DICOMDIR) is no warning on the console; the log names it."""
    folder = _small_series(tmp_path, "s")
    (folder / "README.txt").write_text("hello")
    with caplog.at_level(logging.INFO):
        vol = _read(folder)
    assert vol.image.GetSize()[2] == 6
    said = [r for r in caplog.records if "README.txt" in r.getMessage()]
    assert said and all(r.levelno == logging.INFO for r in said) and "not a DICOM file" in said[0].getMessage()


def test_non_ct_modality_is_refused(tmp_path: Path) -> None:
    folder = _small_series(tmp_path, "mr")
    for f in folder.iterdir():
        ds = pydicom.dcmread(f)
        ds.Modality = "MR"
        ds.save_as(f)
    with pytest.raises(InputError, match="no CT series"):
        _read(folder)


def test_thick_slices_are_read_with_a_warning_that_says_what_they_cost(tmp_path: Path, caplog) -> None:
    """5 mm slices read (the geometry is right) with a warning and a note: thin bone is lost at that
    slab; the bundled phantom's 2 mm slices get none."""
    arr = np.full((6, 16, 16), -1000, np.int16)
    arr[:, 4:12, 4:12] = 40
    img = sitk.GetImageFromArray(arr)
    img.SetSpacing((1.0, 1.0, 5.0))
    folder = Path(write_ct_series(img, tmp_path / "thick")[0]).parent
    with caplog.at_level(logging.WARNING):
        vol = _read(folder)
    assert vol.spacing_mm[2] == pytest.approx(5.0)
    said = [r.getMessage() for r in caplog.records if "thin bone" in r.getMessage()]
    assert said and "5.0 mm" in said[0] and "<= 2.5 mm" in said[0]
    assert any("thin bone" in n for n in vol.info.notes)
    assert not any("thin bone" in n for n in _read(BUNDLED / "ct").info.notes)


def test_missing_slice_is_refused_in_strict_mode_naming_the_uneven_spacing(tmp_path: Path) -> None:
    folder = _small_series(tmp_path, "gap", n=8)
    (folder / "slice_0004.dcm").unlink()
    with pytest.raises(InputError, match=r"spacing is uneven \(2.00 to 4.00 mm"):
        _read(folder, irregular="refuse")


def test_localizer_is_skipped(tmp_path: Path, caplog) -> None:
    folder = _small_series(tmp_path, "loc", n=6)
    ds = pydicom.dcmread(folder / "slice_0005.dcm")
    ds.ImageType = ["ORIGINAL", "PRIMARY", "LOCALIZER"]
    ds.save_as(folder / "slice_0005.dcm")
    with caplog.at_level(logging.WARNING):
        vol = _read(folder)
    assert vol.image.GetSize()[2] == 5 and "localizer" in caplog.text


@pytest.mark.real_data
def test_ge_tilted_real_series_is_refused_in_strict_mode_with_both_problems(real_data: Path) -> None:
    with pytest.raises(InputError) as ei:
        _read(real_data / "ge_tilted_head_ct", irregular="refuse")
    msg = ei.value.user_message()
    assert "GantryDetectorTilt +18.5" in msg and "uneven" in msg


@pytest.mark.parametrize("suffix", [".nrrd", ".nii.gz", ".mha"])
def test_a_volume_file_in_hu_reads_as_the_series_does(tmp_path: Path, suffix: str) -> None:
    """The bundled CT saved as a volume file (what 3D Slicer and dcm2niix make) reads to the same HU and
    geometry as its DICOM series, without any of the file's metadata; the file is left as it was."""
    vol = _read(BUNDLED / "ct")
    f = tmp_path / f"ct{suffix}"
    src = sitk.Image(vol.image)
    src.SetMetaData("PatientName", "Doe^Jane")  # NRRD/MetaImage keep free key-value fields
    sitk.WriteImage(src, str(f))
    before = f.read_bytes()
    got = _read(f)
    np.testing.assert_array_equal(got.array_zyx(), vol.array_zyx())
    np.testing.assert_allclose(got.image.GetOrigin(), vol.image.GetOrigin(), atol=1e-4)
    np.testing.assert_allclose(got.image.GetSpacing(), vol.image.GetSpacing(), rtol=1e-6)
    np.testing.assert_allclose(got.image.GetDirection(), vol.image.GetDirection(), atol=1e-6)
    assert got.image.GetPixelID() == sitk.sitkInt16
    assert not got.image.GetMetaDataKeys() and "Doe" not in json.dumps(got.info.to_dict())
    assert f.read_bytes() == before


def test_volume_files_that_are_not_a_ct_in_hu_are_refused_naming_the_file(tmp_path: Path) -> None:
    vol = _read(BUNDLED / "ct")
    # a cone-beam CT's uncalibrated grey values (air at 0, not -1000 HU)
    raw = sitk.Cast(sitk.Cast(vol.image, sitk.sitkInt32) + 1024, sitk.sitkUInt16)
    sitk.WriteImage(raw, str(tmp_path / "cbct.nrrd"))
    with pytest.raises(InputError, match="not in Hounsfield units") as e:
        _read(tmp_path / "cbct.nrrd")
    assert e.value.file == str(tmp_path / "cbct.nrrd") and "HU" in e.value.fix
    sitk.WriteImage(vol.image[:, :, 60], str(tmp_path / "slice.nrrd"))  # one 2-D slice
    with pytest.raises(InputError, match="2-D"):
        _read(tmp_path / "slice.nrrd")
    sitk.WriteImage(vol.image, str(tmp_path / "cut.nrrd"))
    data = (tmp_path / "cut.nrrd").read_bytes()
    (tmp_path / "cut.nrrd").write_bytes(data[: len(data) // 3])  # truncated
    with pytest.raises(InputError, match="cannot read"):
        _read(tmp_path / "cut.nrrd")
    (tmp_path / "notes.txt").write_text("not a volume")
    with pytest.raises(InputError, match="folder of DICOM files or a CT volume file"):
        _read(tmp_path / "notes.txt")
