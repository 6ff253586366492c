"""Messy DICOM series made from the phantom: each reads into the same geometry and HU."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pydicom
import pytest
import SimpleITK as sitk

from pipeline.data import InputPath
from pipeline.errors import InputError
from sample_volumes.dicom_out import write_ct_series
from stages.io.dicom import read_dicom
from tests.conftest import BUNDLED


@pytest.fixture(scope="module")
def reference() -> sitk.Image:
    """A crop of the bundled phantom CT (small: the variants are written many times)."""
    vol = read_dicom(InputPath(BUNDLED / "ct", "ct"))
    img = vol.image
    return img[20:130, 15:135, 40:100]


def _read(folder: Path, **kw):
    return read_dicom(InputPath(folder, "ct"), **kw).image


def _resample_like(img: sitk.Image, ref: sitk.Image) -> np.ndarray:
    return sitk.GetArrayFromImage(sitk.Resample(img, ref, sitk.Transform(), sitk.sitkLinear, -1024.0, sitk.sitkInt16))


@pytest.mark.parametrize("syntax", ["explicit", "rle", "jpeg-lossless", "jpeg2000"])
@pytest.mark.parametrize("stored", ["signed", "unsigned"])
def test_transfer_syntaxes_and_storage_give_identical_hu(
    tmp_path: Path, reference: sitk.Image, syntax: str, stored: str
) -> None:
    write_ct_series(reference, tmp_path / "s", transfer_syntax=syntax, stored=stored)
    if syntax != "explicit":
        ts = pydicom.dcmread(next((tmp_path / "s").iterdir())).file_meta.TransferSyntaxUID
        assert ts.is_compressed
    back = _read(tmp_path / "s")
    np.testing.assert_array_equal(sitk.GetArrayFromImage(back), sitk.GetArrayFromImage(reference))
    np.testing.assert_allclose(back.GetSpacing(), reference.GetSpacing(), rtol=1e-5)
    np.testing.assert_allclose(back.GetOrigin(), reference.GetOrigin(), atol=1e-3)


def test_pixel_padding_becomes_air(tmp_path: Path, reference: sitk.Image) -> None:
    write_ct_series(reference, tmp_path / "p", padding_value=-2000)
    vol = read_dicom(InputPath(tmp_path / "p", "ct"))
    a = sitk.GetArrayFromImage(vol.image)
    ref = sitk.GetArrayFromImage(reference)
    assert a.min() >= -1024
    np.testing.assert_array_equal(a[ref > -1000], ref[ref > -1000])
    assert any("padding" in n for n in vol.info.notes)


@pytest.mark.parametrize(
    "position,direction",
    [
        ("HFP", (-1, 0, 0, 0, -1, 0, 0, 0, 1)),  # prone: rows and columns reversed
        ("FFS", (-1, 0, 0, 0, 1, 0, 0, 0, -1)),  # feet first: slices run downward
        ("HFDL", (0, 1, 0, -1, 0, 0, 0, 0, 1)),  # decubitus: in-plane axes swapped
    ],
)
def test_patient_positions_give_the_same_lps_geometry(
    tmp_path: Path, reference: sitk.Image, position: str, direction
) -> None:
    # the same head, stored with another orientation of the image axes: each new axis j runs
    # along +-a patient axis i, from the side of the reference box it starts on
    size = np.array(reference.GetSize())
    D = np.array(direction, float).reshape(3, 3)
    lo = np.array(reference.GetOrigin())
    hi = lo + (size - 1) * np.array(reference.GetSpacing())
    grid = sitk.Image([int(v) for v in np.abs(D.T) @ size], sitk.sitkInt16)
    grid.SetSpacing(tuple(float(v) for v in np.abs(D.T) @ np.array(reference.GetSpacing())))
    grid.SetDirection(tuple(D.ravel()))
    origin = lo.copy()
    for j in range(3):
        i = int(np.argmax(np.abs(D[:, j])))
        origin[i] = lo[i] if D[i, j] > 0 else hi[i]
    grid.SetOrigin(tuple(origin))
    moved = sitk.Resample(reference, grid, sitk.Transform(), sitk.sitkNearestNeighbor, -1024.0, sitk.sitkInt16)
    write_ct_series(moved, tmp_path / position, patient_position=position)
    back = _read(tmp_path / position)
    np.testing.assert_allclose(np.array(back.GetDirection()).reshape(3, 3), D, atol=1e-6)
    # resampled back onto the reference grid, the voxels are the reference's (to the 1 HU that
    # the cast of an interpolated value at a voxel centre can cost)
    a = _resample_like(back, reference).astype(int)
    assert np.abs(a - sitk.GetArrayFromImage(reference)).max() <= 1


def test_gantry_tilt_is_undone(tmp_path: Path, reference: sitk.Image) -> None:
    """Slices acquired on planes tilted 15 degrees, stacked along z (sheared), read back in place."""
    tilt = np.radians(15.0)
    row = np.array([1.0, 0, 0])
    col = np.array([0, np.cos(tilt), -np.sin(tilt)])
    normal = np.cross(row, col)
    sp = reference.GetSpacing()
    nx, ny = reference.GetSize()[0], int(reference.GetSize()[1] * 1.1)
    dz = sp[2]
    nz = reference.GetSize()[2]
    o = np.array(reference.GetOrigin()) + np.array([0, -5.0, 10.0])
    arr = sitk.GetArrayFromImage(reference).astype(np.float32)
    from scipy.ndimage import map_coordinates

    slices = []
    jj, ii = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
    for k in range(nz):
        ipp = o + np.array([0, 0, k * dz])
        P = ipp + ii[..., None] * sp[0] * row + jj[..., None] * sp[1] * col
        idx = [reference.TransformPhysicalPointToContinuousIndex(tuple(p)) for p in P.reshape(-1, 3)]
        idx = np.array(idx)
        v = map_coordinates(arr, [idx[:, 2], idx[:, 1], idx[:, 0]], order=1, cval=-1024.0)
        slices.append(np.rint(v).reshape(ny, nx).astype(np.int16))
    img = sitk.GetImageFromArray(np.stack(slices))
    img.SetSpacing((sp[0], sp[1], dz * np.cos(tilt)))
    img.SetOrigin(tuple(o))
    img.SetDirection(tuple(np.column_stack([row, col, normal]).ravel()))
    write_ct_series(img, tmp_path / "tilt", stack_vector_mm=(0, 0, dz), gantry_tilt_deg=15.0)
    vol = read_dicom(InputPath(tmp_path / "tilt", "ct"))
    assert any("tilted" in n for n in vol.info.notes)
    a = _resample_like(vol.image, reference).astype(float)
    ref = sitk.GetArrayFromImage(reference).astype(float)
    covered = a > -1000  # inside the tilted field of view
    err = np.abs(a - ref)[covered & (ref > -500)]
    assert covered.mean() > 0.5 and np.median(err) < 30  # interpolation only (noise 15 HU)
    # reading it naively (ignoring the shear) misplaces the anatomy
    naive = sitk.GetImageFromArray(np.stack(slices))
    naive.SetSpacing((sp[0], sp[1], dz))
    naive.SetOrigin(tuple(o))
    naive.SetDirection(tuple(np.column_stack([row, col, normal]).ravel()))
    b = _resample_like(naive, reference).astype(float)
    assert np.median(np.abs(b - ref)[covered & (ref > -500)]) > 3 * np.median(err)


def test_missing_slice_is_resampled_with_a_warning(tmp_path: Path, reference: sitk.Image, caplog) -> None:
    write_ct_series(reference, tmp_path / "gap")
    (tmp_path / "gap" / "slice_0030.dcm").unlink()
    vol = read_dicom(InputPath(tmp_path / "gap", "ct"))
    assert vol.image.GetSize()[2] == reference.GetSize()[2]  # the grid is regular again
    np.testing.assert_allclose(vol.image.GetSpacing()[2], reference.GetSpacing()[2], rtol=1e-6)
    assert any("uneven" in n for n in vol.info.notes)
    a, ref = sitk.GetArrayFromImage(vol.image), sitk.GetArrayFromImage(reference)
    np.testing.assert_array_equal(a[:30], ref[:30])
    np.testing.assert_array_equal(a[31:], ref[31:])
    # the missing slice is interpolated between its neighbours
    mid = 0.5 * (ref[29].astype(float) + ref[31])
    assert np.abs(a[30] - mid).max() <= 1


def test_truncated_file_is_skipped_with_a_warning_or_refused(tmp_path: Path, reference: sitk.Image, caplog) -> None:
    import logging

    write_ct_series(reference, tmp_path / "t")
    f = tmp_path / "t" / "slice_0010.dcm"
    f.write_bytes(f.read_bytes()[:4000])
    with caplog.at_level(logging.WARNING):
        vol = read_dicom(InputPath(tmp_path / "t", "ct"))
    assert "slice_0010.dcm" in caplog.text and "truncated" in caplog.text
    assert vol.image.GetSize()[2] == reference.GetSize()[2]
    with pytest.raises(InputError, match="truncated"):
        read_dicom(InputPath(tmp_path / "t", "ct"), truncated="refuse")


@pytest.mark.real_data
def test_ge_tilted_head_ct_comes_out_right(real_data: Path) -> None:
    """The real GE series (18.5 deg tilt, uneven gaps): every source pixel ends up where its
    header says, and the axes match dcm2niix's reading of the series."""
    folder = real_data / "ge_tilted_head_ct"
    vol = read_dicom(InputPath(folder, "ct"))
    img = vol.image
    ref = json.loads((folder / "reference_dcm2niix" / "_2.json").read_text())
    D = np.array(img.GetDirection()).reshape(3, 3)
    np.testing.assert_allclose(np.r_[D[:, 0], D[:, 1]], ref["ImageOrientationPatientDICOM"], atol=1e-5)
    assert abs(ref["SliceThickness"] - vol.info.slice_thickness_mm) < 1e-6
    # sample the volume where the headers put each source pixel
    errs = []
    arr = sitk.GetArrayFromImage(img).astype(float)
    from scipy.ndimage import map_coordinates

    for f in sorted(folder.glob("*.dcm"))[::3]:
        ds = pydicom.dcmread(f)
        px = ds.pixel_array.astype(float) * float(ds.RescaleSlope) + float(ds.RescaleIntercept)
        ipp = np.array(ds.ImagePositionPatient, float)
        r, c = np.array(ds.ImageOrientationPatient[:3], float), np.array(ds.ImageOrientationPatient[3:], float)
        dy, dx = (float(v) for v in ds.PixelSpacing)
        jj, ii = np.mgrid[100:412:8, 100:412:8]
        P = ipp + ii[..., None] * dx * r + jj[..., None] * dy * c
        idx = np.array([img.TransformPhysicalPointToContinuousIndex(tuple(p)) for p in P.reshape(-1, 3)])
        v = map_coordinates(arr, [idx[:, 2], idx[:, 1], idx[:, 0]], order=1)
        src = px[jj, ii].ravel()
        keep = src > -1000
        errs.append(np.abs(v[keep] - src[keep]))
    err = np.concatenate(errs)
    assert np.median(err) < 5, np.median(err)  # source slices fall on or between output slices
