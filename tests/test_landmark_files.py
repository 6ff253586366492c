"""3D landmark files: Slicer markups (.mrk.json, legacy .fcsv) and CSV, read into LPS mm."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.data import Landmark, Landmarks
from pipeline.errors import InputError
from stages.io.landmark_files import read_landmarks, write_landmarks_csv, write_markups_json

LMS = Landmarks((Landmark("Pog", (1.5, -80.25, -60.0), "test", 1.0), Landmark("N", (0.0, -85.0, 20.0), "test", 1.0)))


def _positions(lms: Landmarks) -> dict[str, tuple[float, ...]]:
    return {p.name: tuple(p.position_mm) for p in lms.points}


def test_what_we_write_reads_back(tmp_path: Path) -> None:
    for f in (write_markups_json(LMS, tmp_path / "a.mrk.json"), write_landmarks_csv(LMS, tmp_path / "a.csv")):
        got = _positions(read_landmarks(f))
        assert got.keys() == {"Pog", "N"}
        assert np.allclose(got["Pog"], (1.5, -80.25, -60.0), atol=1e-4)  # the CSV keeps 4 decimals


def test_markups_in_ras_are_turned_into_lps_and_undefined_points_skipped(tmp_path: Path) -> None:
    doc = {"markups": [{"type": "Fiducial", "coordinateSystem": "RAS", "coordinateUnits": "mm", "controlPoints": [
        {"label": "Pog", "position": [-1.5, 80.25, -60.0]},
        {"label": "Me", "position": [0.0, 0.0, 0.0], "positionStatus": "undefined"}]}]}  # fmt: skip
    f = tmp_path / "ras.mrk.json"
    f.write_text(json.dumps(doc))
    assert _positions(read_landmarks(f)) == {"Pog": (1.5, -80.25, -60.0)}
    doc["markups"][0]["coordinateUnits"] = "um"
    f.write_text(json.dumps(doc))
    with pytest.raises(InputError, match="not mm"):
        read_landmarks(f)


@pytest.mark.parametrize(
    ("header", "sign"),
    [
        ("# Markups fiducial file version = 4.13\n# CoordinateSystem = LPS\n", 1.0),
        ("# Markups fiducial file version = 4.10\n# CoordinateSystem = 0\n", -1.0),  # 0: RAS, before 4.11
        ("# Markups fiducial file version = 4.6\n", -1.0),  # no line: RAS, as Slicer reads it
    ],
)
def test_slicer_fcsv_files_of_every_version(tmp_path: Path, header: str, sign: float) -> None:
    """The layout of Slicer's documentation (slicer.readthedocs.io, developer guide, markups)."""
    cols = "# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID\n"
    body = "0,1.5,-80.25,-60.0,0,0,0,1,1,1,0,Pog,,\n1,0,-85,20,0,0,0,1,1,1,0,,,\n"
    f = tmp_path / "points.fcsv"
    f.write_text(header + (cols if "4.6" not in header else "") + body)
    got = _positions(read_landmarks(f))
    assert got == {"Pog": (sign * 1.5, sign * -80.25, -60.0), "F-2": (0.0 * sign, sign * -85.0, 20.0)}


def test_bad_landmark_files_are_named_with_the_problem(tmp_path: Path) -> None:
    cases = {
        "sys.fcsv": ("# CoordinateSystem = IJK\n0,1,2,3,0,0,0,1,1,1,0,A,,\n", "unknown CoordinateSystem"),
        "short.fcsv": ("# CoordinateSystem = LPS\n0,1\n", "not a valid 3D Slicer fiducial file"),
        "cols.csv": ("name,x,y\nA,1,2\n", "not a landmark CSV"),
        "none.fcsv": ("# CoordinateSystem = LPS\n", "holds no landmarks"),
        "nan.csv": ("name,x_mm,y_mm,z_mm\nA,1,nan,3\n", "not finite"),
    }
    for name, (text, says) in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(InputError, match=says) as err:
            read_landmarks(tmp_path / name)
        assert name in str(err.value)
