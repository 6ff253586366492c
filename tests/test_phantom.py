"""The synthetic phantom: deterministic, and the bundled files are what the generator makes."""

from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from pipeline.data import InputPath
from sample_volumes import raster
from sample_volumes.anatomy import build_anatomy
from sample_volumes.bundled import bundled_params
from sample_volumes.phantom import make_phantom, write_phantom
from sample_volumes.presets import preset_params
from sample_volumes.raster import clear_raster_cache
from stages.io.dicom import read_dicom
from tests.conftest import BUNDLED, ct_case


def _coarse(**kw):
    return preset_params("normal", **{"pixel_mm": 4.0, "slice_mm": 4.0, "supersample": 2, **kw})


@pytest.fixture
def private_raster_cache(monkeypatch: pytest.MonkeyPatch) -> None:
    """An empty part cache for the test (the worker's own, with the bundled grid's parts, is kept)."""
    monkeypatch.setattr(raster, "_PART_CACHE", OrderedDict())


def test_same_parameters_and_seed_give_identical_volumes(private_raster_cache) -> None:
    # b rasterised again, not served from a's cached parts
    a = make_phantom(_coarse())
    clear_raster_cache()
    b = make_phantom(_coarse())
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


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def test_phantom_folder_is_written_whole_and_never_over_foreign_files(tmp_path: Path) -> None:
    from pipeline.errors import InputError

    ph = make_phantom(_coarse())
    out = tmp_path / "p"
    write_phantom(ph, out, nrrd=False, truth=False, modalities=False)
    first = InputPath(out / "ct", "ct").content_hash()
    write_phantom(ph, out, nrrd=False, truth=False, modalities=False)  # its own phantom folder: replaced whole
    assert InputPath(out / "ct", "ct").content_hash() == first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p"]  # no staging or old folder left
    assert (out.stat().st_mode & 0o777) == 0o777 & ~_umask()  # the umask's, not mkdtemp's private 0700
    # a file the user added to a phantom folder, or a file the user changed, is not the generator's to delete
    (out / "notes.txt").write_text("the user's")
    with pytest.raises(InputError, match=r"did not write, or that changed since: notes\.txt"):
        write_phantom(ph, out, nrrd=False, truth=False, modalities=False)
    (out / "notes.txt").unlink()
    (out / "ct" / "slice_0000.dcm").write_bytes(b"edited")
    with pytest.raises(InputError, match=r"ct/slice_0000\.dcm \(changed\)"):
        write_phantom(ph, out, nrrd=False, truth=False, modalities=False)
    assert (out / "ct" / "slice_0000.dcm").read_bytes() == b"edited"
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("the user's")
    with pytest.raises(InputError, match="not a phantom folder"):
        write_phantom(ph, mine, nrrd=False, truth=False, modalities=False)
    assert [p.name for p in mine.iterdir()] == ["notes.txt"]


@pytest.mark.xdist_group("normal")  # the accuracy tests' "normal" case is this phantom: made once
def test_bundled_phantom_is_current() -> None:
    """sample_volumes/normal is exactly what the generator makes (else: python -m sample_volumes.bundled)."""
    ph = ct_case("normal").phantom
    assert ph.params == bundled_params()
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


@pytest.mark.parametrize("variant", ["prognathic", "retrognathic", "asymmetric"])
def test_skin_has_no_step_where_the_chin_soft_tissue_starts_following_the_mandible(variant: str) -> None:
    """The skin over the cheeks, crossing the mouth's level (z -60 to -40 mm, 0.5 mm apart), is smooth
    on the variants whose mandible moves: the soft tissue follows the moved mandible through a ramp. A
    switch at z = -50 would leave a step there: second differences of the skin's depth up to 1.56 mm
    (prognathic), 1.02 (retrognathic), 1.16 (asymmetric), a line across the face in every photo and scan.
    With the ramp <= 0.09 mm is measured; 0.3 allows for the cheeks' own curvature."""
    from sample_volumes.sdf import ray_hit

    skin = build_anatomy(preset_params(variant).anatomy_shape()).parts["skin"]
    z = np.arange(-60.0, -40.0, 0.5)
    # x = +-30, +-35: the cheeks between the mouth's corners (|x| < 25: the lips' own folds) and the
    # jaw's sides (|x| >= 40: the asymmetric head's right side has a real ledge over the moved jaw)
    for x in (30.0, 35.0, -30.0, -35.0):
        origins = np.column_stack([np.full_like(z, x), np.full_like(z, -150.0), z])
        y = ray_hit(skin, origins, np.tile([0.0, 1.0, 0.0], (len(z), 1)), max_mm=150)[:, 1]
        assert np.isfinite(y).all()
        assert np.abs(np.diff(y, 2)).max() < 0.3, (variant, x, np.round(np.diff(y, 2), 2))


def test_sdf_sections_sample_exactly_where_the_contour_passes(monkeypatch) -> None:
    """SdfQuery.section evaluates the SDF finely only near its zero level; the contour must be the
    very one a full 0.1 mm grid gives (same points, bit for bit), on blended and offset solids."""
    import sample_volumes.sdf_query as sq
    from sample_volumes.sdf import SDF, Ellipsoid, Offset, Subtraction, Union

    class Steep(SDF):  # values change 1.9 mm per mm, as the phantom's warped blends nearly do
        def __init__(self, child: SDF):
            self.child, self.lo, self.hi = child, child.lo, child.hi

        def _eval(self, p: np.ndarray, pad: float = 0.0) -> np.ndarray:
            return 1.9 * self.child.eval_bounded(p, pad)

    solid = Steep(
        Subtraction(
            Offset(Union([Ellipsoid((0, 0, 0), (30, 20, 25)), Ellipsoid((25, 5, 0), (12, 14, 9))], k=6.0), 1.5),
            Ellipsoid((-10, 0, 5), (8, 30, 6)),
            k=2.0,
        )
    )
    lo, hi = np.array([-45.0, -40.0, -40.0]), np.array([50.0, 40.0, 40.0])
    q = sq.SdfQuery(solid)
    fast = [q.section(axis, off, lo, hi) for axis, off in (("z", 3.0), ("y", -7.3), ("x", 21.0))]

    def full_grid(sdf, to_plane, shape_zyx, z0, diag, levels, margin=None):  # every point evaluated
        _, ny, nx = shape_zyx
        j, i = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
        return sdf(to_plane(np.stack([i.ravel(), j.ravel(), np.zeros(i.size)], axis=1).astype(float)))

    monkeypatch.setattr(sq, "_hier_eval", full_grid)
    slow = [q.section(axis, off, lo, hi) for axis, off in (("z", 3.0), ("y", -7.3), ("x", 21.0))]
    assert [len(s) for s in fast] == [len(s) for s in slow] and all(len(s) for s in fast)
    for a, b in zip(fast, slow, strict=True):
        for pa, pb in zip(a, b, strict=True):
            np.testing.assert_array_equal(pa, pb)


def test_variants_of_one_anatomy_share_its_parts_and_get_what_they_would_alone(private_raster_cache) -> None:
    """rasterize keeps the anatomy's parts per grid: a variant made after another of the same anatomy
    (the table, the neck bones added) must be voxel for voxel what it is made alone."""
    make_phantom(_coarse(slice_mm=8.0))
    assert len(raster._PART_CACHE) == len(build_anatomy(_coarse().anatomy_shape()).parts)
    served = {v: make_phantom(preset_params(v, pixel_mm=4.0, slice_mm=8.0, supersample=2)) for v in ("table", "neck")}
    for v, ph in served.items():
        clear_raster_cache()
        alone = make_phantom(preset_params(v, pixel_mm=4.0, slice_mm=8.0, supersample=2))
        assert ph.ct_hu_zyx.tobytes() == alone.ct_hu_zyx.tobytes(), v
        assert ph.raster.labels_zyx.tobytes() == alone.raster.labels_zyx.tobytes(), v
