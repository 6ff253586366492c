"""The synthetic phantom: deterministic, and the bundled files are what the generator makes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import SimpleITK as sitk

from pipeline.data import InputPath
from sample_volumes.bundled import bundled_params
from sample_volumes.phantom import make_phantom, write_phantom
from sample_volumes.presets import preset_params
from stages.io.dicom import read_dicom
from tests.conftest import BUNDLED


def _coarse(**kw):
    return preset_params("normal", pixel_mm=4.0, slice_mm=4.0, supersample=2, **kw)


def test_same_parameters_and_seed_give_identical_volumes() -> None:
    a, b = make_phantom(_coarse()), make_phantom(_coarse())
    assert a.ct_hu_zyx.tobytes() == b.ct_hu_zyx.tobytes()
    assert a.raster.labels_zyx.tobytes() == b.raster.labels_zyx.tobytes()
    c = make_phantom(_coarse(seed=1))
    assert c.ct_hu_zyx.tobytes() != a.ct_hu_zyx.tobytes()  # the noise follows the seed
    assert c.raster.labels_zyx.tobytes() == a.raster.labels_zyx.tobytes()  # the anatomy does not


def test_dicom_files_are_byte_identical_for_the_same_phantom(tmp_path: Path) -> None:
    ph = make_phantom(_coarse())
    # the CT only: truth files and simulated modalities have their own tests
    write_phantom(ph, tmp_path / "a", nrrd=False, truth=False, modalities=False)
    write_phantom(ph, tmp_path / "b", nrrd=False, truth=False, modalities=False)
    assert (
        InputPath(tmp_path / "a" / "ct", "ct").content_hash() == InputPath(tmp_path / "b" / "ct", "ct").content_hash()
    )


def test_bundled_phantom_is_current() -> None:
    """sample_volumes/normal is exactly what the generator makes (else: python -m sample_volumes.bundled)."""
    ph = make_phantom(bundled_params())
    vol = read_dicom(InputPath(BUNDLED / "ct", "ct"))
    np.testing.assert_array_equal(vol.array_zyx(), ph.ct_hu_zyx)
    labels = sitk.GetArrayFromImage(sitk.ReadImage(str(BUNDLED / "labels.nrrd")))
    np.testing.assert_array_equal(labels, ph.raster.labels_zyx)


def test_every_part_is_present_with_plausible_volume() -> None:
    lab = sitk.GetArrayFromImage(sitk.ReadImage(str(BUNDLED / "labels.nrrd")))
    voxel_ml = 1.6 * 1.6 * 2.0 / 1000.0
    ml = {v: float((lab == v).sum()) * voxel_ml for v in range(1, 8)}
    # adult ranges: cranium 450-750 ml of bone, mandible 60-150 ml, teeth crowns 2-15 ml per arch
    assert 450 < ml[2] < 750 and 60 < ml[4] < 150 and 20 < ml[3] < 120
    assert 2 < ml[5] < 15 and 2 < ml[6] < 15
    assert ml[7] > 20  # airway, sinuses and nasal cavity
