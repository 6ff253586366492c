"""The X-ray route end to end: phantom cephalograms + frontal photo -> fitted layered model.

The prognathic phantom (the CT of ``ct_case``, shared with the surgery and
accuracy tests in the same xdist group) is radiographed at 1 mm film pixels
(DRRs, ``sample_volumes/ceph.py``) and photographed; its landmark files get
σ = 0.5 mm of 2D noise at the film (the noise its targets are for). The fitted model is
compared with the phantom's exact surfaces, which the template (the normal
head) is not: its mandible sits 7 mm back.
"""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import numpy as np
import pytest

from pipeline.config import load_run_file
from pipeline.data import SKULL_PART_NAMES
from pipeline.errors import InputError
from pipeline.runner import StageCache, execute
from sample_volumes.phantom import jitter_marks
from stages.io.meshes import read_mesh
from stages.report.targets import CEPH
from tests.conftest import CONFIGS, ct_case, exact_truth_surface
from tests.route_truth import model_file, surface_distances

pytestmark = pytest.mark.xdist_group("prognathic")
PARTS = SKULL_PART_NAMES


@pytest.fixture(scope="module")
def phantom_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from sample_volumes.phantom import RUN_XRAY, write_cephalograms, write_photos

    case = ct_case("prognathic")
    out = tmp_path_factory.mktemp("xray") / "prognathic"
    ph = case.phantom
    from sample_volumes.truth_landmarks import phantom_landmarks

    lms_head, _ = phantom_landmarks(ph.anatomy)
    write_cephalograms(ph, out, lms_head, pixel_mm=1.0)
    write_photos(ph, out, lms_head, exact_truth_surface("prognathic", "skin"))
    for view in ("lateral", "pa"):  # σ = 0.5 mm at the film = 0.5 px at 1 mm pixels
        marks = out / "ceph" / f"{view}_landmarks.csv"
        jitter_marks(marks, marks, 0.5, seed={"lateral": 1, "pa": 2}[view])
    (out / "run_xray.yaml").write_text(RUN_XRAY)
    return out


@pytest.fixture(scope="module")
def xray_run(phantom_dir: Path, session_cache: Path):
    config = load_run_file(phantom_dir / "run_xray.yaml")
    return execute(config, cache=StageCache(session_cache))


def _frankfort() -> tuple[np.ndarray, np.ndarray]:
    """The truth's head frame -> the X-ray model's: the Frankfort frame of the phantom's own Po and Or
    (the films fix the model's frame by them; the phantom's design frame is pitched 0.6 deg from it on
    prognathic), as ``tests/bench/bench_routes.py`` compares."""
    from sample_volumes.truth_landmarks import phantom_landmarks
    from stages.ceph.cephalometry import frankfort_frame

    lms_head, _ = phantom_landmarks(ct_case("prognathic").phantom.anatomy)
    R, o, _how = frankfort_frame({p.name: np.asarray(p.position_mm) for p in lms_head.points})
    return R, -R @ o


def test_xray_run_builds_the_model_folder_with_route_and_class(xray_run) -> None:
    import json

    model = xray_run.output / "model"
    meta = json.loads((model / "model.json").read_text())
    assert meta["route"] == "ceph_photo" and meta["accuracy_class"] == "medium"
    for f in ("skin.vtp", "skull_cranium.vtp", "skull_maxilla.vtp", "skull_mandible.vtp", "muscles.vtp"):
        assert (model / f).is_file(), f
    run = json.loads((xray_run.output / "run.json").read_text())
    stages = [s["stage"] for s in run["stages"]]
    assert stages[:4] == ["read_cephalograms", "cephalometry", "read_frontal_photo", "fit_ceph_model"]
    # both incisor tips are on the dentate phantom's cephalograms: no template-teeth warning
    fit = next(s for s in run["stages"] if s["stage"] == "fit_ceph_model")
    assert fit["summary"]["report.fit"]["skull"]["incisor_tips_measured"] == ["UIT", "LIT"]
    assembly = next(s for s in run["stages"] if s["stage"] == "assemble_model")
    assert not [w for w in assembly.get("warnings", []) if "on the cephalograms" in w], assembly["warnings"]
    # the skin was fitted to the traced profile, the PA outline and the photo, not to the landmarks alone
    fit_line = next(ln for ln in (xray_run.output / "log.txt").read_text().splitlines() if "ceph fit (" in ln)
    assert "profile: traced on the image" in fit_line and "PA outline: traced on the PA image" in fit_line
    used = dict(g.rsplit(" ", 1) for g in fit_line.split("photo points used: ")[1].split(", "))
    assert int(used["eye_R"]) >= 10 and int(used["eye_L"]) >= 10 and int(used["nose"]) >= 4, fit_line


def test_fitted_skull_and_skin_match_the_truth(xray_run) -> None:
    """Mean ≤ 2 mm and p95 ≤ 5 mm for the skull (all parts pooled) and the skin."""
    model = xray_run.output / "model"
    R, t = _frankfort()
    skull = []
    per_part = {}
    for part in PARTS:
        d = surface_distances(read_mesh(model_file(model, part)), exact_truth_surface("prognathic", part), R, t)
        per_part[part] = round(float(d.mean()), 2)
        skull.append(d)
    d_skull = np.concatenate(skull)
    d_skin = surface_distances(read_mesh(model / "skin.vtp"), exact_truth_surface("prognathic", "skin"), R, t)
    figures = {
        "skull": (round(float(d_skull.mean()), 2), round(float(np.percentile(d_skull, 95)), 2)),
        "skin": (round(float(d_skin.mean()), 2), round(float(np.percentile(d_skin, 95)), 2)),
    }
    print("X-ray route (mean, p95) mm:", figures, "per part mean:", per_part)
    for d in (d_skull, d_skin):
        assert d.mean() <= CEPH.surface_mean_mm and np.percentile(d, 95) <= CEPH.surface_p95_mm, figures
    # the mandible is fitted as its own part: prognathism recovered (the template's sits 7 mm back)
    assert per_part["mandible"] <= CEPH.surface_mean_mm


def test_compare_truth_puts_the_truth_in_the_xray_models_frame(xray_run, tmp_path: Path) -> None:
    """``truth_errors.json`` of a model from films (``inputs.truth``, ``headmodel regress --route ceph_photo``)
    is this file's figure: the truth in the films' Frankfort frame, above z = -100 mm; and the regression's
    X-ray checks pass on it."""
    from stages.report.regress import checks_for
    from tests.route_truth import truth_errors_on

    model = xray_run.output / "model"
    doc = truth_errors_on(model, tmp_path, "prognathic")
    R, t = _frankfort()
    d_skin = surface_distances(read_mesh(model / "skin.vtp"), exact_truth_surface("prognathic", "skin"), R, t)
    # the same figure up to which of the truth's vertices are sampled (every third here, every second there)
    assert doc["route"] == "ceph_photo" and abs(doc["surfaces"]["skin"]["symmetric_mean_mm"] - d_skin.mean()) < 0.05
    checks = checks_for("prognathic", doc, "ceph_photo")
    assert len(checks) == 5 and all(c.ok for c in checks), checks
    assert "Frankfort" in doc["how"]
    # the landmarks, the same points both ways, tell the frames apart (the skin's figure barely does: 0.53
    # in the Frankfort frame, 0.56 in the truth's): the mean is this file's own to the rounding, and 0.81
    # instead of 0.94 mm would mean the truth was left in its own frame
    from sample_volumes.truth_landmarks import phantom_landmarks
    from tests.route_truth import model_figures

    lms_head, _ = phantom_landmarks(ct_case("prognathic").phantom.anatomy)
    lms = {p.name: np.asarray(p.position_mm) for p in lms_head.points}
    fig = model_figures(model, {p: exact_truth_surface("prognathic", p) for p in ("skin", *PARTS)}, lms, R, t)
    assert abs(np.mean(list(doc["landmarks"].values())) - fig["landmark_mean_mm"]) < 0.01, fig


def test_the_papers_piecewise_fit_meets_the_route_targets(phantom_dir: Path, tmp_path: Path, session_cache) -> None:
    """The paper's eqs. 6-7 (``skull_method: piecewise``) on the same films: within the route's targets
    on this variant, the template plus a local change (bench_xray.py: 0.51 / 1.61 mm skull, 0.39 / 1.25
    mm skin from the soft landmarks alone, where TPS gives 0.46 / 1.07 and 0.55 / 2.04; this run, with
    the profile, outline and photo: 0.55 / 1.69 and 0.65 / 1.80); run.json records the method."""
    import json

    out = tmp_path / "piecewise"
    config = load_run_file(
        phantom_dir / "run_xray.yaml", ["stages.fit_ceph_model.skull_method=piecewise", f"output={out}"]
    )
    execute(config, cache=StageCache(session_cache))
    R, t = _frankfort()
    skull = np.concatenate(
        [surface_distances(read_mesh(model_file(out / "model", p)), exact_truth_surface("prognathic", p), R, t)
         for p in PARTS]
    )  # fmt: skip
    skin = surface_distances(read_mesh(out / "model" / "skin.vtp"), exact_truth_surface("prognathic", "skin"), R, t)
    figures = [(round(float(d.mean()), 2), round(float(np.percentile(d, 95)), 2)) for d in (skull, skin)]
    print("piecewise skull, skin (mean, p95) mm:", figures)
    for d in (skull, skin):
        assert d.mean() <= CEPH.surface_mean_mm and np.percentile(d, 95) <= CEPH.surface_p95_mm, figures
    run = json.loads((out / "run.json").read_text())
    assert "piecewise" in json.dumps(run["config"]["stages"]["fit_ceph_model"])


def test_lateral_only_run_is_lower_class_with_a_warning(phantom_dir: Path, tmp_path: Path, session_cache) -> None:
    out = tmp_path / "lat"
    config = load_run_file(
        phantom_dir / "run_xray.yaml",
        [
            "inputs.cephalograms.pa=null",
            "inputs.cephalograms.pa_landmarks=null",
            "inputs.cephalograms.pa_geometry=null",
            f"inputs.cephalograms.lateral_landmarks={phantom_dir / 'ceph' / 'lateral_isbi.txt'}",
            f"output={out}",
        ],
    )
    execute(config, cache=StageCache(session_cache))
    import json

    meta = json.loads((out / "model" / "model.json").read_text())
    assert meta["accuracy_class"] == "medium-low"
    log = (out / "log.txt").read_text()
    assert "lateral cephalogram only" in log


def test_landmark_file_of_another_image_is_refused(phantom_dir: Path, tmp_path: Path) -> None:
    bad = tmp_path / "big.csv"
    bad.write_text("name,x_px,y_px\nS,5000,10\nN,20,30\nPog,40,50\n")
    config = load_run_file(
        phantom_dir / "run_xray.yaml",
        [f"inputs.cephalograms.lateral_landmarks={bad}", f"output={tmp_path / 'out'}"],
    )
    with pytest.raises(InputError) as e:
        execute(config)
    assert "outside" in e.value.problem and e.value.file == str(bad)
    assert not (tmp_path / "out" / "model").exists()


def test_pa_without_its_landmarks_is_refused(phantom_dir: Path, tmp_path: Path) -> None:
    config = load_run_file(
        phantom_dir / "run_xray.yaml", ["inputs.cephalograms.pa_landmarks=null", f"output={tmp_path / 'out'}"]
    )
    with pytest.raises(InputError, match="without its landmarks"):
        execute(config)


def test_setback_on_the_xray_model(phantom_dir: Path, tmp_path: Path, session_cache) -> None:
    """The 6 mm setback of configs/surgery_setback.yaml runs unchanged on the X-ray-built model; its ratios
    are reported (docs/validation.md)."""
    runs = tmp_path / "runs"
    runs.mkdir()
    shutil.copytree(phantom_dir, runs / "prognathic", symlinks=True)
    cfg = tmp_path / "configs" / "surgery_setback_xray.yaml"
    cfg.parent.mkdir()
    shutil.copy(CONFIGS / "surgery_setback_xray.yaml", cfg)
    res = execute(load_run_file(cfg), cache=StageCache(session_cache))
    rows = {}
    with open(next((res.output / "simulation").glob("surgery-*/landmarks.csv")), newline="") as f:
        for r in csv.DictReader(f):
            rows[r["name"]] = r
    ratios = {n: round(float(rows[n]["soft_hard_ratio"]), 2) for n in ("Pog'", "B'", "Li", "Ls")}
    print("X-ray-built model, 6 mm setback, soft/hard ratios:", ratios)
    from stages.report.targets import SURGERY

    for n in ("Pog'", "B'", "Li"):
        lo, hi = SURGERY.ratio_ranges[n]
        assert lo <= ratios[n] <= hi, (n, ratios)
    # far from the moved bone nothing moves (the ratio table measures the skin, not landmark offsets)
    assert float(rows["N'"]["move_mm"]) < 0.05 and float(rows["V'"]["move_mm"]) < 0.05
