"""A scanner's whole study as inputs.ct: the series read is named with why, the others with why not.

The study (``sample_volumes.dicom_out.write_study``) holds a localizer, a 5 mm series, STD and BONE
1 mm series of the same slices and two secondary captures, flat or in a DICOMDIR layout (files
without extension in nested folders). What real export folders hold besides: two studies, a slice of
another patient, only screenshots, only a scout, a file cut short.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np
import pydicom
import pytest
import SimpleITK as sitk

from pipeline.data import InputPath
from pipeline.errors import InputError
from sample_volumes.dicom_out import write_ct_series, write_study
from stages.io.dicom import read_dicom


def _head(n: int = 20) -> sitk.Image:
    """A small head-like CT: air, a tissue block, a bone core (int16 HU), 1 mm voxels."""
    arr = np.full((n, 24, 24), -1000, np.int16)
    arr[:, 6:18, 6:18] = 40
    arr[:, 9:15, 9:15] = 1200
    img = sitk.GetImageFromArray(arr)
    img.SetSpacing((1.0, 1.0, 1.0))
    return img


def _warnings(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]


@pytest.mark.parametrize("layout", ["flat", "dicomdir"])
def test_the_study_reads_the_standard_thin_series_and_says_why(tmp_path: Path, layout: str, caplog) -> None:
    folder = tmp_path / "study"
    files = write_study(_head(), folder, layout=layout)
    if layout == "dicomdir":
        assert (folder / "DICOMDIR").is_file() and all(p.suffix == "" for p in files["std"])
    with caplog.at_level(logging.INFO):
        vol = read_dicom(InputPath(folder, "ct"))
    assert vol.image.GetSize()[2] == 20 and vol.info.series_description == "STD 1mm"
    sel = vol.info.selection
    assert sel[0].startswith("read: CT 'STD 1mm'") and "smoother kernel" in sel[0]
    why_not = {line.split("'")[1]: line for line in sel[1:]}
    assert "sharper kernel" in why_not["BONE 1mm"]
    assert "fewer slices (4 against 20)" in why_not["5 mm"]
    assert "localizer" in why_not["Scout"]
    assert "secondary captures" in why_not["Dose Report"] and "secondary captures" in why_not["Screen Save"]
    said = _warnings(caplog)
    # the choice on the console: the tie and the chosen series, the rule and how to read the other
    assert any("tie" in w and "BONE 1mm" in w and "stages.read_dicom.series" in w for w in said), said
    assert any("holds 6 series" in w and "STD 1mm" in w for w in said), said
    # the DICOMDIR index is bookkeeping: the log names it, the console does not
    assert not any("DICOMDIR" in w for w in said)
    # the other series on request
    assert read_dicom(InputPath(folder, "ct"), series="BONE 1mm").info.series_description == "BONE 1mm"


def test_the_choice_reaches_run_json_and_the_report(tmp_path: Path) -> None:
    from pipeline.report import render_report
    from pipeline.runner import _summary

    write_study(_head(), tmp_path / "study")
    vol = read_dicom(InputPath(tmp_path / "study", "ct"))
    summary = _summary({"ct_volume": vol})
    assert summary["ct_volume"]["series"] == list(vol.info.selection)
    html = render_report(tmp_path, {"status": "ok", "stages": [{"stage": "read_dicom", "summary": summary}]})
    assert "The CT series" in html and "STD 1mm" in html and "sharper kernel" in html


def test_two_studies_in_one_folder_are_a_warning(tmp_path: Path, caplog) -> None:
    folder = tmp_path / "mixed"
    folder.mkdir()
    for k, seed in enumerate((1, 2)):
        for f in write_ct_series(_head(12 + k), tmp_path / f"s{k}", seed=seed, name=f"exam{k}"):
            shutil.copy(f, folder / f"{k}_{f.name}")
    with caplog.at_level(logging.WARNING):
        vol = read_dicom(InputPath(folder, "ct"))
    assert vol.image.GetSize()[2] == 13
    assert any("mixes 2 studies" in w for w in _warnings(caplog))


def test_a_slice_of_another_patient_is_skipped_with_a_warning(tmp_path: Path, caplog) -> None:
    folder = tmp_path / "s"
    files = write_ct_series(_head(), folder, identity={"PatientID": "A-1", "PatientName": "Doe^Jane"})
    ds = pydicom.dcmread(files[7])
    ds.PatientID, ds.PatientName = "B-2", "Roe^Richard"
    ds.save_as(files[7])
    with caplog.at_level(logging.WARNING):
        vol = read_dicom(InputPath(folder, "ct"))
    said = _warnings(caplog)
    assert any("1 file(s) of the series belong to another patient" in w for w in said), said
    # the slice's gap is resampled: the volume keeps its extent; no name or ID leaves the reader
    assert vol.image.GetSize()[2] == 20
    text = " ".join(said) + " ".join(vol.info.selection) + str(vol.info.to_dict())
    assert not any(x in text for x in ("A-1", "B-2", "Doe", "Roe"))


def test_folders_without_a_ct_volume_say_what_they_hold(tmp_path: Path) -> None:
    study = tmp_path / "study"
    files = write_study(_head(), study)
    sc_only = tmp_path / "sc"
    sc_only.mkdir()
    for f in files["secondary"]:
        shutil.copy(f, sc_only / f.name)
    with pytest.raises(InputError, match="only secondary captures"):
        read_dicom(InputPath(sc_only, "ct"))
    scout = tmp_path / "scout"
    scout.mkdir()
    shutil.copy(files["localizer"][0], scout / "scout.dcm")
    with pytest.raises(InputError, match="only a localizer"):
        read_dicom(InputPath(scout, "ct"))
    cut = tmp_path / "cut"
    cut.mkdir()
    (cut / "slice.dcm").write_bytes(files["std"][0].read_bytes()[:100])
    with pytest.raises(InputError, match="too short for a DICOM file"):
        read_dicom(InputPath(cut, "ct"))
    damaged = tmp_path / "damaged"
    damaged.mkdir()
    (damaged / "slice.dcm").write_bytes(files["std"][0].read_bytes()[:140])
    with pytest.raises(InputError, match="damaged or truncated"):
        read_dicom(InputPath(damaged, "ct"))
