"""InVesalius projects (.inv3) as CT input: Debian's invesalius-examples ships a real head CT as one
(Cranium.inv3: 256 x 256 x 108 at 0.957 x 0.957 x 1.5 mm, both dental arches, the rami)."""

from __future__ import annotations

import io
import json
import tarfile
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from pipeline.data import InputPath
from pipeline.errors import InputError
from stages.io.dicom import read_dicom
from stages.io.inv3 import read_inv3

CRANIUM = Path("/usr/share/doc/invesalius-examples/examples/Cranium.inv3")


@pytest.fixture
def cranium() -> Path:
    if not CRANIUM.is_file():
        pytest.skip("Debian's invesalius-examples is not installed (.ci/run installs it where apt-get runs)")
    return CRANIUM


def test_the_real_project_reads_as_an_lps_ct(cranium: Path) -> None:
    """Its geometry, and the anatomy where LPS puts it: the face in front (-y), the vault on top (+z)."""
    vol = read_dicom(InputPath(cranium, "ct"))
    img = vol.image
    assert img.GetSize() == (256, 256, 108)
    assert np.allclose(img.GetSpacing(), (0.95703, 0.95703, 1.5), atol=1e-4)
    a = sitk.GetArrayFromImage(img)  # (z, y, x)
    assert a.min() == -1024 and a.max() == 2986

    def lps(ix: np.ndarray) -> np.ndarray:
        return np.array([img.TransformIndexToPhysicalPoint([int(i) for i in v[::-1]]) for v in ix])

    bone = lps(np.argwhere(a > 300)[::40])
    teeth = lps(np.argwhere(a[:10] > 1500))  # enamel and restorations in the lowest slices
    centre = bone.mean(axis=0)
    # the dental arches lie in front of the skull's centre (-y in LPS: 81 mm measured) and below it
    assert len(teeth) > 1000 and teeth[:, 1].mean() < centre[1] - 50, (teeth.mean(axis=0), centre)
    assert teeth[:, 2].mean() < centre[2] - 50
    # the vault reaches above the centre (+z)
    assert bone[:, 2].max() > centre[2] + 60
    assert "inv3" in " ".join(vol.info.notes)


def test_a_damaged_project_is_a_clear_input_error(tmp_path: Path) -> None:
    bad = tmp_path / "cut.inv3"
    bad.write_bytes(b"\x1f\x8b\x08\x00" + bytes(200))
    with pytest.raises(InputError, match="not a readable InVesalius project"):
        read_inv3(bad)
    # a project whose volume is shorter than its shape says
    plist = (
        b'<?xml version="1.0" encoding="UTF-8"?><plist version="1.0"><dict><key>matrix</key><dict>'
        b"<key>dtype</key><string>int16</string><key>filename</key><string>matrix.dat</string>"
        b"<key>shape</key><array><integer>2</integer><integer>4</integer><integer>4</integer></array></dict>"
        b"<key>modality</key><string>CT</string><key>orientation</key><integer>1</integer>"
        b"<key>spacing</key><array><real>1.0</real><real>1.0</real><real>2.0</real></array></dict></plist>"
    )
    short = tmp_path / "short.inv3"
    with tarfile.open(short, "w:gz") as tar:
        for name, data in (("p/main.plist", plist), ("p/matrix.dat", bytes(20))):
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    with pytest.raises(InputError, match="truncated"):
        read_inv3(short)
    with pytest.raises(InputError):
        read_dicom(InputPath(short, "ct"))


@pytest.fixture(scope="module")
def cranium_run(tmp_path_factory: pytest.TempPathFactory, session_cache: Path) -> Path:
    """The CT route on the real project, once per worker."""
    if not CRANIUM.is_file():
        pytest.skip("Debian's invesalius-examples is not installed (.ci/run installs it where apt-get runs)")
    from pipeline.config import load_run_file
    from pipeline.runner import StageCache, execute
    from tests.conftest import CONFIGS

    out = tmp_path_factory.mktemp("cranium") / "run"
    execute(
        load_run_file(CONFIGS / "ct.yaml", [f"inputs.ct={CRANIUM}", f"output={out}"]), cache=StageCache(session_cache)
    )
    return out


def test_the_route_keeps_the_patient_and_drops_the_head_holder(cranium_run: Path) -> None:
    """The head-holder's arc behind the head (plastic, ~160 HU, joined to the scalp by partial volume) is not
    the patient; the forehead in front of the frontal sinus, the ears and the nose tip, which an opened mask
    also cuts off, are."""
    img = read_inv3(CRANIUM)
    a = sitk.GetArrayFromImage(img)  # (z, y, x); y grows toward the face
    lab = sitk.GetArrayFromImage(sitk.ReadImage(str(cranium_run / "model" / "labels.nrrd")))
    from scipy import ndimage

    # the holder: the large dense pieces apart from the skeleton (its two halves, ~55 cm3 each)
    pieces, n = ndimage.label(a > 100)
    sizes = np.bincount(pieces.ravel(), minlength=n + 1)
    sizes[0] = 0
    holder = [k for k in np.argsort(sizes)[::-1][1:4] if sizes[k] > 20_000]
    assert len(holder) == 2, sorted(sizes)[-4:]
    for k in holder:
        assert np.mean(lab[pieces == k] == 0) > 0.99
    x = 128  # the midline
    # the forehead: the most anterior body voxel on the midline at the frontal sinus's level is the skin's
    for z in (50, 55, 60):
        skin_y = np.flatnonzero(a[z, :, x] > -500).max()
        assert np.flatnonzero(lab[z, :, x] > 0).max() >= skin_y - 1, z
    # the ears: the lateral-most tissue at the ear canal's level (the holder and its rim apart) is labelled
    rim = ndimage.binary_dilation(np.isin(pieces[21], holder), iterations=3)
    for side in (slice(0, 128), slice(128, 256)):
        tissue = np.argwhere(((a[21] > -500) & ~rim)[:, side])
        labelled = np.argwhere(lab[21, :, side] > 0)
        extreme = (lambda p: p[:, 1].min()) if side.start == 0 else (lambda p: p[:, 1].max())
        assert abs(extreme(tissue) - extreme(labelled)) <= 1


def test_the_real_ct_has_its_mandible_apart_and_passes_its_checks(cranium_run: Path) -> None:
    """Its field of view cuts the mandible below the teeth: the two rami are found at the cut and split from
    the skull base at the joint spaces; the model passes its checks (none fails): the mandible on both
    sides of the midline, its top at the template's condyles, no face shared with the maxilla; sella in
    the pituitary fossa (not the sphenoid sinus), the soft landmarks on the skin."""
    index = json.loads((cranium_run / "model" / "model.json").read_text())
    assert {"skin", "cranium", "maxilla", "mandible"} <= set(index["meshes"])
    qc = {c["name"]: c for c in index["qc"]["checks"]}
    assert index["qc"]["status"] != "fail", [c for c in qc.values() if c["status"] == "fail"]
    assert qc["mandible pieces"]["value"] == 2 and qc["mandible pieces"]["status"] == "pass"  # the two rami
    assert min(qc["mandible rami"]["value"]) >= 0.3
    assert qc["mandible condyles"]["value"] <= 6.0
    assert qc["mandible apart from the skull"]["value"] <= 0.05
    # the mandible's volume: two rami with their condyles and coronoids, no maxilla (~11 cm3 measured)
    mand = index["meshes"]["mandible"]["volume_mm3"]
    assert 6_000 <= mand <= 20_000, mand
    bone = qc["landmarks on bone"]["value"]
    assert bone["in air"] == [] and len(bone["off bone"]) <= 1, bone  # the left coronoid tip, 72 HU
    assert qc["landmarks on skin"]["status"] == "pass", qc["landmarks on skin"]
    assert qc["midline, upper face"]["value"]["max_mm"] <= 3.0
    assert qc["skin pieces"]["status"] == "pass" and qc["head scale"]["status"] == "pass"
