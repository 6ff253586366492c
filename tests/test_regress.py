"""``headmodel regress``: a run file on synthetic phantoms, checked against their ground truth.

On the bundled grid's ``normal`` phantom (its parts' rasters and exact surfaces shared with the other
tests of the "normal" group, so the phantom costs seconds): the CT route passes every check the test
suite holds it to; the same run with the bone surfaces' threshold raised to 1100 HU (shrunken bones)
fails the surface checks and exits 5; the truth comparison leaves the field of view's caps out and
measures the labels' Dice.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from stages.report.regress import checks_for, ensure_phantom, regress
from stages.report.targets import accuracy_targets
from tests.conftest import CONFIGS

pytestmark = pytest.mark.xdist_group("normal")


@pytest.fixture(scope="module")
def regressed(tmp_path_factory: pytest.TempPathFactory, session_cache: Path):
    out = tmp_path_factory.mktemp("regress")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HEADMODEL_CACHE", str(session_cache))
        checks = regress(out, CONFIGS / "ct.yaml", presets=["normal"])
    return out, checks


def test_the_ct_route_passes_its_checks_on_the_normal_phantom(regressed) -> None:
    out, checks = regressed
    assert checks and all(c.ok for c in checks), [c for c in checks if not c.ok]
    metrics = {c.metric for c in checks}
    targets = accuracy_targets("normal")
    assert {f"dice.{k}" for k in targets["dice"]} <= metrics  # every label the tests hold to a target
    stats = ("symmetric_mean_mm", "symmetric_p95_mm")  # the tests' figure, both ways
    assert {f"surface.{k}.{s}" for k in targets["surface"] for s in stats} <= metrics
    assert {"landmarks.mean_mm", "landmarks.max_mm"} <= metrics
    assert "model_checks.failed" in metrics  # the model passes its own checks (model.json's qc)
    doc = json.loads((out / "regress.json").read_text())
    assert doc["passed"] is True and len(doc["checks"]) == len(checks) and doc["presets"] == ["normal"]
    assert str(CONFIGS) not in json.dumps(doc)  # no path of the user's files (paths name patients)
    errors = json.loads((out / "runs" / "normal" / "truth_errors.json").read_text())
    # the skin's cap across the neck, where the CT's field of view ends, is no anatomy: left out (with it
    # the skin's mean is 0.32 mm, without it 0.09 on this grid)
    assert errors["surfaces"]["skin"]["vertices_left_out"] > 100
    assert errors["surfaces"]["skin"]["mean_mm"] < 0.15
    assert errors["surfaces"]["cranium"]["vertices_left_out"] == 0  # inside the field of view
    # the labels against the phantom's own, on the CT grid (the accuracy tests' figures: 0.99 / 0.98)
    assert errors["dice"]["soft_tissue"] > 0.985 and errors["dice"]["cranium"] > 0.97
    assert errors["voxel_mm"] == [1.6, 1.6, 2.0]
    # a cohort's summary columns: the symmetric means, the skull's parts pooled
    summary = errors["summary"]
    assert summary["truth_skin_mean_mm"] == errors["surfaces"]["skin"]["symmetric_mean_mm"]
    assert summary["truth_skull_mean_mm"] == errors["skull_pooled"]["symmetric_mean_mm"] < 0.5


def test_a_phantom_is_made_once_and_reused_and_its_run_is_redone(
    regressed, session_cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out, checks = regressed
    meta = out / "phantoms" / "normal" / "phantom.json"
    before = meta.stat().st_mtime_ns
    assert ensure_phantom("normal", out / "phantoms") == out / "phantoms" / "normal"
    assert meta.stat().st_mtime_ns == before
    # a second regression runs the phantom again (a complete run of older code is not this code's
    # answer; batch's resume would have skipped it), its stages from the cache, the same figures
    run_json = out / "runs" / "normal" / "run.json"
    was = run_json.stat().st_mtime_ns
    monkeypatch.setenv("HEADMODEL_CACHE", str(session_cache))
    again = regress(out, CONFIGS / "ct.yaml", presets=["normal"])
    assert run_json.stat().st_mtime_ns != was and meta.stat().st_mtime_ns == before
    assert again == checks


def test_worse_figures_fail_their_checks(regressed) -> None:
    out, _ = regressed
    errors = json.loads((out / "runs" / "normal" / "truth_errors.json").read_text())
    errors["dice"]["maxilla"] = 0.85
    errors["surfaces"]["skin"]["symmetric_mean_mm"] = 0.9  # 0.52 voxel of 1.72 mm: over the 0.3-voxel target
    del errors["surfaces"]["mandible"]
    errors["truth_surfaces"].remove("teeth_upper")  # a phantom without it (edentulous): not checked
    checks = checks_for("normal", errors)
    assert not [c for c in checks if c.metric.startswith("surface.teeth_upper")]
    failed = {c.metric for c in checks if not c.ok}
    assert failed == {
        "dice.maxilla", "surface.skin.symmetric_mean_mm", "surface.mandible.mean_mm", "surface.mandible.p95_mm"
    }  # fmt: skip


def test_shrunken_bones_fail_the_regression_and_the_command_exits_5(
    regressed,
    session_cache: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    import shutil

    from pipeline.cli import main

    # its own folder (the other tests read the fixture's runs), with the fixture's phantom: not made again
    out = tmp_path / "regress"
    shutil.copytree(regressed[0] / "phantoms", out / "phantoms")
    monkeypatch.setenv("HEADMODEL_CACHE", str(session_cache))
    # bone surfaces at 1100 HU instead of the soft/cortical mid-point (700): every bone shrinks by ~0.5 mm
    code = main(["regress", str(out), "--presets", "normal", "--set", "stages.segment_ct.bone_surface_hu=1100"])
    table = capsys.readouterr().out
    assert code == 5, table
    assert "FAIL normal         surface.cranium.symmetric_mean_mm" in table and "failed" in table.splitlines()[-1]
    assert json.loads((out / "regress.json").read_text())["passed"] is False


def test_bad_arguments_are_refused_before_any_phantom_is_made(tmp_path: Path) -> None:
    from pipeline.errors import ConfigError

    run = tmp_path / "holo.yaml"
    run.write_text("route: holography\noutput: x\n")
    with pytest.raises(ConfigError, match="route"):
        regress(tmp_path / "out", run, presets=["normal"])
    with pytest.raises(ConfigError, match="unknown phantom presets: nope"):
        regress(tmp_path / "out", None, presets=["nope"])
    with pytest.raises(ConfigError, match=r"stages\.nope"):  # a bad override: before the phantom is made
        regress(tmp_path / "out2", None, presets=["normal"], overrides=["stages.nope.x=1"])
    with pytest.raises(ConfigError, match="bogus_key"):
        regress(tmp_path / "out3", None, presets=["normal"], phantom_overrides={"bogus_key": 3})
    with pytest.raises(ConfigError, match="at least 1"):
        regress(tmp_path / "out4", None, presets=["normal"], jobs=0)
    from pipeline.cli import main

    assert main(["regress", str(tmp_path / "out5"), "--route", "photos", "--presets", "nope"]) == 2
    assert not (tmp_path / "out").exists() and not (tmp_path / "out2" / "phantoms").exists()  # nothing made
    assert not (tmp_path / "out5").exists()


def test_the_other_routes_take_each_phantoms_own_inputs_and_their_issues_targets(tmp_path: Path) -> None:
    """Without running anything: a route's inputs and per-phantom settings come from the phantom's own run
    file (absolute paths; the scan route without the films), and its checks are its tests' targets."""
    from pipeline.config import parse_overrides
    from pipeline.planner import ROUTES as PLANNED
    from sample_volumes.phantom import RUN_PHOTOS, RUN_SCAN
    from stages.report.regress import ROUTE_RUN_FILES, ROUTES, _route_inputs, checks_for
    from stages.report.targets import CEPH, PHOTO

    assert set(ROUTES) == {r.name for r in PLANNED}  # every route the planner knows is regressed
    assert set(ROUTES) - {"ct"} == set(ROUTE_RUN_FILES)  # each with the phantom's run file for it

    (tmp_path / "run_photos.yaml").write_text(RUN_PHOTOS.format(frontal_mm=917.5, profile_mm=1000.0, focal_mm=85.0,
                                                                sensor_mm=24.0))  # fmt: skip
    (tmp_path / "run_scan.yaml").write_text(RUN_SCAN)
    inputs, sets = _route_inputs("photos", tmp_path)
    assert inputs["photos"]["profile"] == str(tmp_path / "photos" / "profile.png")
    parsed = {".".join(k): v for k, v, _raw in parse_overrides(sets)}
    assert parsed["stages.read_frontal_photo.scale"] == {"camera_distance_mm": 917.5, "focal_length_mm": 85.0,
                                                         "sensor_height_mm": 24.0}  # fmt: skip
    assert parsed["stages.read_profile_photo.scale"]["camera_distance_mm"] == 1000.0
    assert set(_route_inputs("scan_ceph", tmp_path)[0]) == {"scan", "cephalograms"}
    assert _route_inputs("scan", tmp_path) == ({"scan": str(tmp_path / "scan" / "scan.ply")}, [])

    # an annotator's error: on copies of the marked points (fixed seeds), the phantom's exact files untouched
    from sample_volumes.phantom import RUN_XRAY

    (tmp_path / "run_xray.yaml").write_text(RUN_XRAY)
    rng = np.random.default_rng(0)
    exact = {}
    for f in ("ceph/lateral_landmarks.csv", "ceph/pa_landmarks.csv", "photos/frontal.json"):
        (tmp_path / f).parent.mkdir(exist_ok=True)
        xy = rng.uniform(100, 700, (400, 2))
        if f.endswith(".json"):  # the X-ray route takes the frontal points as the phantom's JSON
            text = json.dumps({"camera": {"focal_px": 1}, "points_px": {f"p{i}": list(p) for i, p in enumerate(xy)}})
        else:
            text = "name,x_px,y_px\n" + "".join(f"p{i},{x:.3f},{y:.3f}\n" for i, (x, y) in enumerate(xy))
        (tmp_path / f).write_text(text)
        exact[f] = text
    noisy, _ = _route_inputs("ceph_photo", tmp_path, annotator_noise=True)
    assert noisy["cephalograms"]["lateral"] == str(tmp_path / "ceph" / "lateral.png")  # the images as they are
    again, _ = _route_inputs("ceph_photo", tmp_path, annotator_noise=True)
    for key, sigma in (("cephalograms.lateral_landmarks", 1.0), ("photos.frontal_points", 2.0)):
        group, name = key.split(".")
        f = Path(noisy[group][name])
        assert f.parent.parent.name == "noisy_marks" and f.read_text() == Path(again[group][name]).read_text()
        if f.suffix == ".json":
            a, b = (json.loads(q.read_text()) for q in (f, tmp_path / f.relative_to(tmp_path / "noisy_marks")))
            assert a["camera"] == b["camera"]
            d = np.array(list(a["points_px"].values())) - np.array(list(b["points_px"].values()))
        else:
            d = np.loadtxt(f, delimiter=",", skiprows=1, usecols=(1, 2)) - np.loadtxt(
                tmp_path / f.relative_to(tmp_path / "noisy_marks"), delimiter=",", skiprows=1, usecols=(1, 2)
            )
        assert abs(d.std() - sigma) < 0.15 * sigma, (key, d.std())  # 800 samples: the σ within ~5 %
    assert all((tmp_path / f).read_text() == t for f, t in exact.items())

    parts = ["cranium", "maxilla", "mandible", "teeth_upper", "teeth_lower"]
    fig = {"symmetric_mean_mm": 1.0, "symmetric_p95_mm": 3.0}
    doc = {"surfaces": {p: dict(fig) for p in ["skin", *parts]}, "skull_pooled": dict(fig),
           "truth_surfaces": ["skin", *parts]}  # fmt: skip
    xray = checks_for("prognathic", doc, "ceph_photo")
    assert [c.metric for c in xray] == [
        "surface.skin.symmetric_mean_mm", "surface.skin.symmetric_p95_mm", "surface.skull_pooled.symmetric_mean_mm",
        "surface.skull_pooled.symmetric_p95_mm", "surface.mandible.symmetric_mean_mm",
    ]  # fmt: skip
    assert all(c.ok for c in xray) and {c.limit for c in xray} == {CEPH.surface_mean_mm, CEPH.surface_p95_mm}
    doc["surfaces"]["mandible"]["symmetric_mean_mm"] = 4.5  # past the photo route's 4 mm
    photos = {c.metric: c for c in checks_for("prognathic", doc, "photos")}
    assert len(photos) == 6 and not photos["surface.mandible.symmetric_mean_mm"].ok
    assert photos["surface.skin.symmetric_mean_mm"].limit == PHOTO.skin_mean_mm
    # an edentulous head has no teeth to check; a part the model lacks fails, saying so
    doc["truth_surfaces"] = ["skin", "cranium", "maxilla", "mandible"]
    del doc["surfaces"]["maxilla"]
    photos = {c.metric: c for c in checks_for("edentulous", doc, "photos")}
    assert len(photos) == 4 and photos["surface.maxilla.symmetric_mean_mm"].note == "surface absent"
