"""The model checks itself (``check_model``, stages/model/qc.py).

The phantom's model passes every check. Each way a real CT has broken a model — a second object in the
skin, a head shrunk to fit an insert, a slab at the bite taken for the mandible, the mandible left in
the cranium, a landmark on another feature (sella in a sinus, nasion off the midline, a porion 42 mm
behind its partner), a skin drawn inside the face — is made on the phantom's model and fails its check;
a real asymmetry of the jaw warns and never fails. A run whose model fails is written, names the
failure on its last lines, lowers its accuracy class and exits with 6.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import SimpleITK as sitk

from pipeline.data import HeadModel, InputPath, LabelMap, Mesh, ModelLandmark
from pipeline.errors import QC_FAILED_EXIT
from stages.io.dicom import read_dicom
from stages.io.model_files import read_model
from stages.model.qc import CheckParams, lowered_class, qc_status, run_checks
from tests.conftest import BUNDLED, CONFIGS

P = CheckParams()


@pytest.fixture(scope="module")
def phantom(ct_run) -> dict[str, Any]:
    """The shared CT run's model, template fit, CT and labels."""
    out = ct_run.output
    run = json.loads((out / "run.json").read_text())
    fit = next(s for s in run["stages"] if s["stage"] == "fit_template")["summary"]["report.fit"]
    labels_json = json.loads((out / "model" / "labels.json").read_text())
    labels = LabelMap(
        sitk.ReadImage(str(out / "model" / "labels.nrrd")),
        {int(k): v for k, v in labels_json["labels"].items()},
        min_hu=labels_json["min_hu"],
    )
    return {
        "model": read_model(out),
        "fit": fit,
        "volume": read_dicom(InputPath((BUNDLED / "ct").resolve(), "ct")),
        "labels": labels,
    }


def _checks(ph: dict[str, Any], model: HeadModel | None = None, **kw: Any) -> dict[str, dict[str, Any]]:
    args = {"fit_report": ph["fit"], "volume": ph["volume"], "labels": ph["labels"], **kw}
    return {c.name: c.to_dict() for c in run_checks(model or ph["model"], P, **args)}


def _moved(model: HeadModel, moves: dict[str, np.ndarray]) -> HeadModel:
    lms = dict(model.landmarks)
    for name, d in moves.items():
        lm = lms[name]
        lms[name] = ModelLandmark(
            lm.name, lm.mesh, lm.vertex, tuple(np.add(lm.position_mm, d)), lm.confidence, lm.source
        )
    return replace(model, landmarks=lms)


def _box(lo: np.ndarray, hi: np.ndarray) -> Mesh:
    """A closed box (12 triangles, outward), LPS mm."""
    c = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = [t for a, b, cc, d in quads for t in ((a, b, cc), (a, cc, d))]
    return Mesh(c, np.array(faces), name="box")


def _joined(a: Mesh, b: Mesh, name: str) -> Mesh:
    return Mesh(
        np.vstack([a.vertices_mm, b.vertices_mm]), np.vstack([a.faces, b.faces + len(a.vertices_mm)]), name=name
    )


def test_the_phantom_passes_every_check(phantom: dict[str, Any]) -> None:
    checks = _checks(phantom)
    expected = {
        "skin pieces", "mandible pieces", "mandible apart from the skull", "soft tissue", "head scale",
        "cranial length", "cranial breadth", "mandible rami", "mandible condyles", "midline, upper face",
        "midline, lower face", "symmetry, cranial", "symmetry, face and jaw", "landmarks on bone",
        "landmarks on skin",
        *(f"fit {p}" for p in ("skin", "cranium", "maxilla", "mandible", "teeth_upper", "teeth_lower")),
    }  # fmt: skip
    assert expected <= set(checks)
    assert {n: c["status"] for n, c in checks.items() if c["status"] != "pass"} == {}
    # the figures behind the passes: a symmetric phantom, the template fitted to it within a voxel
    assert checks["midline, upper face"]["value"]["max_mm"] <= 1.0
    assert checks["symmetry, cranial"]["value"]["max_mm"] <= 1.0
    assert abs(checks["head scale"]["value"] - 1.0) <= 0.02


def test_the_shared_run_records_its_checks(ct_run) -> None:
    """model.json's qc, run.json's summary, the report's first section, the route's class kept."""
    index = json.loads((ct_run.output / "model" / "model.json").read_text())
    assert index["qc"]["status"] == "pass" and index["accuracy_class"] == "high"
    assert all({"name", "value", "limit", "status", "why"} <= set(c) for c in index["qc"]["checks"])
    run = json.loads((ct_run.output / "run.json").read_text())
    assert run["qc"] == {"status": "pass", "accuracy_class": "high", "failed": [], "warned": []}
    html = (ct_run.output / "report.html").read_text()
    assert html.index('id="checks"') < html.index("Route and why") and "The model passed its checks" in html


def test_a_skull_without_soft_tissue_is_said_to_be_one(phantom: dict[str, Any]) -> None:
    """A dry skull or a bone phantom: its 'skin' is the bone's surface (the cranium's, here)."""
    model = phantom["model"]
    checks = _checks(phantom, replace(model, skin=model.skull["cranium"]))
    assert checks["soft tissue"]["status"] == "warn" and checks["soft tissue"]["value"] < 1.0
    assert 5.0 <= _checks(phantom)["soft tissue"]["value"] <= 12.0  # the phantom's own: 8.6 mm measured


def test_a_second_object_in_the_skin_fails(phantom: dict[str, Any]) -> None:
    model = phantom["model"]
    lo = model.skin.vertices_mm.min(axis=0)
    plate = _box(lo - [0, 0, 30], lo - [-120, -10, 25])  # a plate below the head, apart from it
    checks = _checks(phantom, replace(model, skin=_joined(model.skin, plate, "skin")))
    assert checks["skin pieces"]["status"] == "fail" and checks["skin pieces"]["value"] == 2


@pytest.mark.parametrize(("scale", "status"), [(0.35, "fail"), (1.25, "warn"), (1.1, "pass")])
def test_a_head_the_template_must_shrink_or_grow_far_is_not_an_adult_head(phantom, scale: float, status: str) -> None:
    fit = json.loads(json.dumps(phantom["fit"]))
    fit["global"]["scale"] = scale
    checks = _checks(phantom, fit_report=fit)
    assert checks["head scale"]["status"] == status


def test_a_slab_at_the_bite_is_not_a_mandible(phantom: dict[str, Any]) -> None:
    """The slab a real CT's split gave: the width of the dental arch at the occlusal level, no rami."""
    model = phantom["model"]
    teeth = model.skull["teeth_lower"].vertices_mm
    c = teeth.mean(axis=0)
    slab = _box(c + [-28.0, -25.0, -8.0], c + [28.0, 15.0, 0.0])
    checks = _checks(phantom, replace(model, skull={**model.skull, "mandible": slab}))
    assert checks["mandible rami"]["status"] == "fail"
    assert checks["mandible condyles"]["status"] == "fail" and checks["mandible condyles"]["value"] > 30


def test_a_mandible_left_in_the_cranium_fails_and_a_field_of_view_without_jaw_does_not(phantom) -> None:
    model = phantom["model"]
    skull = {k: m for k, m in model.skull.items() if k != "mandible"}
    skull["cranium"] = _joined(model.skull["cranium"], model.skull["mandible"], "cranium")
    merged = replace(model, skull=skull)
    assert _checks(phantom, merged)["mandible found"]["status"] == "fail"
    # the same model, its CT cut above the jaw (the labels' grid, that is the field of view, from the
    # orbits up): nothing of the jaw in view, nothing to fail
    lab = phantom["labels"].image
    z_orbit = int(0.55 * lab.GetSize()[2])
    size = [lab.GetSize()[0], lab.GetSize()[1], lab.GetSize()[2] - z_orbit]
    top = sitk.RegionOfInterest(lab, size, [0, 0, z_orbit])
    top_labels = LabelMap(top, phantom["labels"].labels, min_hu=phantom["labels"].min_hu)
    no_jaw = replace(model, skull={k: m for k, m in model.skull.items() if k != "mandible"})
    check = _checks(phantom, no_jaw, labels=top_labels, volume=None)["mandible found"]
    assert check["status"] in ("pass", "skip")


def test_landmarks_on_other_features_fail(phantom: dict[str, Any]) -> None:
    model = phantom["model"]
    moved = _moved(model, {"N": np.array([35.0, 0.0, 0.0]), "Po_L": np.array([0.0, 42.0, 0.0])})
    checks = _checks(phantom, moved)
    assert checks["midline, upper face"]["status"] == "fail"
    assert checks["midline, upper face"]["value"]["landmark"] == "N"
    assert checks["symmetry, cranial"]["status"] == "fail" and checks["symmetry, cranial"]["value"]["pair"] == "Po"


def test_a_real_asymmetry_of_the_jaw_warns_and_never_fails(phantom: dict[str, Any]) -> None:
    moved = _moved(phantom["model"], {"Pog": np.array([12.0, 0, 0]), "Me": np.array([12.0, 0, 0])})
    check = _checks(phantom, moved)["midline, lower face"]
    assert check["status"] == "warn" and check["value"]["max_mm"] >= 11


def test_sella_in_air_and_bony_points_off_bone_fail(phantom: dict[str, Any]) -> None:
    model = phantom["model"]
    # 8 mm out of the forehead's skin: air, inside the field of view
    g = np.asarray(model.landmarks["G'"].position_mm)
    out = g - model.skin.vertices_mm.mean(axis=0)
    air = g + 8.0 * out / np.linalg.norm(out)
    moved = _moved(model, {"S": air - np.asarray(model.landmarks["S"].position_mm)})
    check = _checks(phantom, moved)["landmarks on bone"]
    assert check["status"] == "fail" and check["value"]["in air"][0].startswith("S ")


def test_a_skin_inside_the_face_fails(phantom: dict[str, Any]) -> None:
    """Soft landmarks 8 mm inside the tissue (where a skin cut into the forehead put them)."""
    model = phantom["model"]
    centre = model.skin.vertices_mm.mean(axis=0)
    soft = [k for k, v in model.landmarks.items() if v.mesh == "skin"]
    moves = {}
    for k in soft:
        p = np.asarray(model.landmarks[k].position_mm)
        moves[k] = 8.0 * (centre - p) / np.linalg.norm(centre - p)
    check = _checks(phantom, _moved(model, moves))["landmarks on skin"]
    assert check["status"] == "fail" and len(check["value"]) >= 0.5 * len(soft)


def test_statuses_and_the_lowered_class() -> None:
    assert qc_status([]) == "pass"
    assert qc_status([{"status": "pass"}, {"status": "skip"}, {"status": "warn"}]) == "warn"
    assert qc_status([{"status": "warn"}, {"status": "fail"}]) == "fail"
    assert lowered_class("high", 0) == "high" and lowered_class("high", 1) == "medium-high"
    assert lowered_class("medium", 9) == "low"


def test_a_run_whose_model_fails_its_checks_is_written_and_exits_6(tmp_path: Path, ct_run, session_cache) -> None:
    """Limits no model meets (midline within 1 µm): the run writes the model, says it failed on its last
    lines, lowers the class in model.json, run.json and the report, and exits with 6."""
    env = {**os.environ, "HEADMODEL_CACHE": str(session_cache)}
    out = tmp_path / "out"
    strict = [
        "--set",
        "stages.check_model.midline_pass_mm=0.000001",
        "--set",
        "stages.check_model.midline_fail_mm=0.000002",
    ]
    cmd = [sys.executable, "-m", "pipeline.cli", "run", str(CONFIGS / "ct.yaml"), "-o", str(out), *strict]
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert p.returncode == QC_FAILED_EXIT == 6, p.stdout + p.stderr
    last = [ln for ln in (p.stdout + p.stderr).splitlines() if ln.startswith("headmodel:")][-2:]
    assert "FAILED its checks" in last[0] and "midline, upper face" in last[0] and "report.html" in last[1]
    assert "Traceback" not in p.stderr
    index = json.loads((out / "model" / "model.json").read_text())
    assert index["qc"]["status"] == "fail" and index["qc"]["route_accuracy_class"] == "high"
    assert index["accuracy_class"] == "medium-high" and (out / "model" / "skin.vtp").is_file()
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "ok" and run["qc"]["status"] == "fail"
    # the lower face's midline warns only (a real asymmetry)
    assert run["qc"]["failed"] == ["midline, upper face"] and "midline, lower face" in run["qc"]["warned"]
    html = (out / "report.html").read_text()
    assert "The model FAILED its checks" in html and html.index('id="checks"') < html.index("Route and why")


@pytest.mark.xdist_group("coarse-neck")
def test_a_coarse_ct_whose_jaw_is_split_wrong_is_not_called_good(tmp_path: Path, session_cache) -> None:
    """``coarse-neck`` (3.2 mm voxels): the joint spaces are thinner than a voxel and the split gives the
    rami's upper half to the cranium (mandible Dice 0.78 measured). Whatever the split gives, the model
    is either right (Dice ≥ 0.85, the target at this voxel size) or fails its checks."""
    from pipeline.config import load_run_file
    from pipeline.runner import StageCache, execute
    from sample_volumes.phantom import write_phantom
    from tests.conftest import bundled_grid_phantom

    ph = tmp_path / "coarse"
    write_phantom(bundled_grid_phantom("coarse-neck"), ph, nrrd=True, truth=True, modalities=False)
    out = tmp_path / "run"
    sets = [f"inputs.ct={ph / 'ct'}", f"inputs.truth={ph / 'truth'}", f"output={out}"]
    result = execute(load_run_file(CONFIGS / "ct.yaml", sets), cache=StageCache(session_cache))
    dice = json.loads((out / "truth_errors.json").read_text())["dice"]["mandible"]
    qc = json.loads((out / "model" / "model.json").read_text())["qc"]
    if dice < 0.85:
        failed = [c["name"] for c in qc["checks"] if c["status"] == "fail"]
        assert qc["status"] == "fail" and result.qc_failed and failed, (dice, failed)
    else:
        assert qc["status"] != "fail"
