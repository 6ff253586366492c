"""InVesalius projects (.inv3) as CT input: Debian's invesalius-examples ships a real head CT as one
(Cranium.inv3: 256 x 256 x 108 at 0.957 x 0.957 x 1.5 mm, both dental arches, the rami)."""

from __future__ import annotations

import io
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
