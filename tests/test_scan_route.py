"""The scan routes end to end, and the fallback when the best route's input is unusable.

The prognathic phantom (not the template: its mandible sits 7 mm forward of the normal head's), in
the xdist group of the other tests that share its CT, is radiographed (1 mm film pixels, landmark
files with σ = 0.5 px of annotator noise, as the X-ray route's test) and scanned: σ = 0.3 mm noise
along the normals, holes (under the chin, nostrils, hair, the back of the head), the neck cut, vertex
colours, written in **metres** in an arbitrary scanner pose (-25°, 40°, 160°; 1.2 m away). The model
is in the scanner's frame; the truth is mapped there by the scan's recorded pose.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.config import load_run_file
from pipeline.data import Mesh
from pipeline.errors import InputError
from pipeline.runner import StageCache, execute
from sample_volumes.phantom import jitter_marks
from stages.io.meshes import read_mesh, write_mesh
from stages.mesh.distance import point_to_surface_mm
from stages.report.targets import PHOTO, SCAN
from tests.conftest import ct_case, exact_truth_surface
from tests.route_truth import SKULL_PARTS, model_figures

pytestmark = pytest.mark.xdist_group("prognathic")

CEPHS = {
    "lateral": "ceph/lateral.png",
    "lateral_landmarks": "ceph/lateral_landmarks.csv",
    "lateral_geometry": "ceph/lateral.json",
    "pa": "ceph/pa.png",
    "pa_landmarks": "ceph/pa_landmarks.csv",
    "pa_geometry": "ceph/pa.json",
}


@pytest.fixture(scope="module")
def scan_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from sample_volumes.phantom import write_cephalograms
    from sample_volumes.scan import ScanParams, simulate_scan, write_scan
    from sample_volumes.truth_landmarks import phantom_landmarks

    case = ct_case("prognathic")
    out = tmp_path_factory.mktemp("scan") / "prognathic"
    lms_head, _ = phantom_landmarks(case.phantom.anatomy)
    write_cephalograms(case.phantom, out, lms_head, pixel_mm=1.0)
    for view in ("lateral", "pa"):
        marks = out / "ceph" / f"{view}_landmarks.csv"
        jitter_marks(marks, marks, 0.5, seed={"lateral": 1, "pa": 2}[view])
    (out / "scan").mkdir()
    params = ScanParams(seed=3, pose_deg=(-25.0, 40.0, 160.0), pose_shift_mm=(-300.0, 50.0, 1200.0), units="m")
    scan, pose = simulate_scan(exact_truth_surface("prognathic", "skin"), case.phantom.anatomy, params)
    write_scan(out / "scan" / "scan.ply", scan, pose)
    # an unusable CT: a folder whose only file is not DICOM
    (out / "badct").mkdir()
    (out / "badct" / "IM0001.dcm").write_bytes(np.random.default_rng(0).bytes(4096))
    return out


def _run(folder: Path, inputs: dict, cache: Path, name: str, **extra):
    (folder / f"{name}.yaml").write_text(yaml.safe_dump({"inputs": inputs, "output": f"runs/{name}", **extra}))
    return execute(load_run_file(folder / f"{name}.yaml"), cache=StageCache(cache))


def _truth(scan_dir: Path):
    pose = json.loads((scan_dir / "scan" / "scan.pose.json").read_text())
    R, t = np.array(pose["R_head_to_scanner"]), np.array(pose["t_mm"])
    truth = {p: exact_truth_surface("prognathic", p) for p in ("skin", *SKULL_PARTS)}
    from sample_volumes.truth_landmarks import phantom_landmarks

    head, _ = phantom_landmarks(ct_case("prognathic").phantom.anatomy)
    lms = {p.name: np.asarray(p.position_mm) for p in head.points}
    return R, t, truth, lms


@pytest.fixture(scope="module")
def ct_fallback_run(scan_dir: Path, session_cache: Path):
    """Every input but a CT that turns out unusable: the run falls back to the scan + ceph route."""
    return _run(scan_dir, {"ct": "badct", "scan": "scan/scan.ply", "cephalograms": CEPHS}, session_cache, "fb_ct")


def test_unusable_ct_falls_back_to_the_scan_route_and_says_so(ct_fallback_run) -> None:
    out = ct_fallback_run.output
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "ok" and run["plan"]["route"] == "scan_ceph"
    (fb,) = run["fallback"]
    assert fb["from_route"] == "ct" and fb["to_route"] == "scan_ceph" and fb["input"] == "inputs.ct"
    assert "DICOM" in fb["reason"] and fb["to_accuracy_class"] == "medium-high"
    rows = {r["route"]: r["status"] for r in run["plan"]["routes"]}
    assert rows["ct"] == "input unusable" and rows["scan_ceph"] == "CHOSEN"
    meta = json.loads((out / "model" / "model.json").read_text())
    assert meta["route"] == "scan_ceph" and meta["accuracy_class"] == "medium-high"
    log = (out / "log.txt").read_text()
    assert "FALLBACK: inputs.ct is unusable" in log
    assert "scan units detected from the head's size: m" in log
    report = (out / "report.html").read_text()
    assert "scan_ceph" in report and "inputs.ct" in report


def test_scan_route_skin_is_the_scan_and_the_skull_is_placed_by_the_cephalograms(
    ct_fallback_run, scan_dir: Path
) -> None:
    """The scan route's targets: skin within 0.5 mm of the scan, skull within 2 mm of the truth, landmarks
    ≤ 2 mm mean."""
    from stages.mesh.topology import mesh_report

    model = ct_fallback_run.output / "model"
    skin = read_mesh(model / "skin.vtp")
    # the skin is closed and carries the scan's colours (the holes are completed by the template)
    assert mesh_report(skin).ok and skin.point_arrays["rgb"].shape == (skin.n_vertices, 3)
    scan = read_mesh(scan_dir / "scan" / "scan.ply")
    d_scan = point_to_surface_mm(scan.vertices_mm * 1000.0, skin)  # the scan is in metres, the model in mm
    R, t, truth, lms = _truth(scan_dir)
    fig = model_figures(model, truth, lms, R, t)
    fig["scan_to_skin_mean_mm"] = round(float(d_scan.mean()), 3)
    print("scan + ceph route on the prognathic phantom:", fig)
    assert d_scan.mean() <= SCAN.skin_to_scan_mm, fig
    assert fig["skull_mean_mm"] <= SCAN.skull_placement_mm and fig["mandible_mean_mm"] <= SCAN.skull_placement_mm
    assert fig["landmark_mean_mm"] <= SCAN.landmark_mean_mm, fig
    assert fig["skin_mean_mm"] <= SCAN.skull_placement_mm, fig


def test_compare_truth_puts_the_truth_in_the_scans_frame(ct_fallback_run, scan_dir: Path) -> None:
    """``truth_errors.json`` of the scan + ceph route's model: the truth in the scan's frame (its pose on the
    phantom from ``scan/scan.pose.json`` beside ``truth/``), the figures above; the regression's checks pass."""
    from stages.report.regress import checks_for
    from tests.route_truth import truth_errors_on

    doc = truth_errors_on(ct_fallback_run.output / "model", scan_dir, "prognathic")
    R, t, truth, lms = _truth(scan_dir)
    fig = model_figures(ct_fallback_run.output / "model", truth, lms, R, t)
    assert doc["route"] == "scan_ceph"
    assert abs(doc["surfaces"]["skin"]["symmetric_mean_mm"] - fig["skin_mean_mm"]) < 0.05
    assert abs(doc["skull_pooled"]["symmetric_mean_mm"] - fig["skull_mean_mm"]) < 0.05
    assert abs(np.mean(list(doc["landmarks"].values())) - fig["landmark_mean_mm"]) < 0.01  # the same landmarks
    checks = checks_for("prognathic", doc, "scan_ceph")
    assert len(checks) == 4 and all(c.ok for c in checks), checks


def test_unusable_lateral_ceph_falls_back_to_the_scan_only_route(scan_dir: Path, tmp_path: Path, session_cache) -> None:
    """A truncated lateral cephalogram: the scan route without cephalograms (skull by soft-tissue depths)."""
    folder = tmp_path / "case"
    shutil.copytree(scan_dir / "scan", folder / "scan")
    shutil.copytree(scan_dir / "ceph", folder / "ceph")
    data = (folder / "ceph" / "lateral.png").read_bytes()
    (folder / "ceph" / "lateral.png").write_bytes(data[: len(data) // 3])
    res = _run(folder, {"scan": "scan/scan.ply", "cephalograms": CEPHS}, session_cache, "fb_ceph")
    run = json.loads((res.output / "run.json").read_text())
    assert [(f["from_route"], f["to_route"]) for f in run["fallback"]] == [("scan_ceph", "scan")]
    meta = json.loads((res.output / "model" / "model.json").read_text())
    assert meta["route"] == "scan" and meta["accuracy_class"] == "medium-low"
    R, t, truth, lms = _truth(scan_dir)
    fig = model_figures(res.output / "model", truth, lms, R, t)
    print("scan route (no cephalograms) on the prognathic phantom:", fig)
    assert fig["skin_mean_mm"] <= SCAN.skull_placement_mm
    assert fig["skull_mean_mm"] <= PHOTO.skull_mean_mm, fig  # placed by depths: the photo route's bound


def test_a_scan_that_is_not_a_face_falls_back_to_the_xray_route(scan_dir: Path, tmp_path: Path, session_cache) -> None:
    import vtk

    folder = tmp_path / "case"
    shutil.copytree(scan_dir / "ceph", folder / "ceph")
    src = vtk.vtkCubeSource()
    src.SetXLength(180.0)
    src.SetYLength(200.0)
    src.SetZLength(220.0)
    tri = vtk.vtkTriangleFilter()
    tri.SetInputConnection(src.GetOutputPort())
    sub = vtk.vtkLinearSubdivisionFilter()
    sub.SetInputConnection(tri.GetOutputPort())
    sub.SetNumberOfSubdivisions(6)
    sub.Update()
    box = Mesh.from_vtk(sub.GetOutput())
    write_mesh(box, folder / "box.stl")
    res = _run(folder, {"scan": "box.stl", "cephalograms": CEPHS}, session_cache, "fb_scan")
    run = json.loads((res.output / "run.json").read_text())
    (fb,) = run["fallback"]
    assert (fb["from_route"], fb["to_route"]) == ("scan_ceph", "ceph_photo") and "face" in fb["reason"]
    assert json.loads((res.output / "model" / "model.json").read_text())["route"] == "ceph_photo"
    # asked to fail instead, the run stops with the scan's error, naming the file
    with pytest.raises(InputError) as ei:
        _run(folder, {"scan": "box.stl", "cephalograms": CEPHS}, session_cache, "fail", on_unusable_input="fail")
    assert "box.stl" in ei.value.user_message() and "does not look like a face" in ei.value.user_message()


def test_the_last_route_has_nothing_to_fall_back_to(tmp_path: Path) -> None:
    """A frontal photo that is not an image: the photo route is the last; the error is the input's."""
    (tmp_path / "f.png").write_text("not an image")
    (tmp_path / "p.png").write_text("not an image")
    (tmp_path / "f.csv").write_text("name,x_px,y_px\n")
    with pytest.raises(InputError) as ei:
        _run(
            tmp_path,
            {"photos": {"frontal": "f.png", "frontal_points": "f.csv", "profile": "p.png"}},
            tmp_path / "cache",
            "photos",
        )
    assert "f.png" in ei.value.user_message() or "f.csv" in ei.value.user_message()
    assert (tmp_path / "runs" / "photos.failed" / "run.json").is_file()


def test_user_landmarks_override_in_the_scan_frame(tmp_path: Path) -> None:
    """User landmarks are in the scan's frame (mm), as the model is: they replace the found ones as given."""
    from pipeline.data import InputPath, Landmark, Landmarks
    from stages.scan.fit import _with_user

    (tmp_path / "lm.csv").write_text("name,x_mm,y_mm,z_mm\nPrn,1.0,2.0,3.0\n")
    found = Landmarks((Landmark("Prn", (9.0, 9.0, 9.0), "rule", 0.9), Landmark("Sn", (4.0, 4.0, 4.0), "rule", 0.9)))
    _, lms, rep = _with_user(({}, found, {}), InputPath(tmp_path / "lm.csv", "landmarks"))
    assert lms["Prn"].position_mm == (1.0, 2.0, 3.0) and lms["Prn"].source == "user"
    assert lms["Sn"].position_mm == (4.0, 4.0, 4.0) and rep["user_landmarks"] == ["Prn"]
