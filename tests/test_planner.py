"""Route planning: the chosen route, rejected producers, and the table of what each route lacks."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.config import load_run_file, validate_run_dict
from pipeline.errors import PlanError
from pipeline.planner import ROUTES, make_plan
from pipeline.stage import Backend, get_stage, registry
from tests.conftest import CONFIGS


def test_ct_config_plans_the_ct_route_in_dependency_order() -> None:
    plan = make_plan(load_run_file(CONFIGS / "ct.yaml"))
    assert plan.route.name == "ct" and plan.route.accuracy_class == "high"
    names = [s.stage for s in plan.steps]
    assert names == [
        "read_dicom",
        "segment_ct",
        "extract_surfaces",
        "smooth_surfaces",
        "fit_template",
        "locate_landmarks",
        "decimate",
        "assemble_model",
        "check_model",
        "write_model",
        "export_meshes",
        "render_model",
    ]
    assert plan.steps[names.index("decimate")].backend == "fast-simplification"
    rows = {r.route.name: r.status for r in plan.table}
    assert rows == {
        "ct": "CHOSEN",
        "scan_ceph": "lacks input",
        "ceph_photo": "lacks input",
        "scan": "lacks input",
        "photos": "lacks input",
    }
    text = plan.format()
    assert "Route: ct" in text and all(r.name in text for r in ROUTES)


def test_no_inputs_fails_at_planning_with_the_table_of_every_route() -> None:
    with pytest.raises(PlanError) as ei:
        make_plan(validate_run_dict({}, base_dir=Path.cwd()))
    msg = ei.value.user_message()
    assert "gives no inputs" in msg
    for r in ROUTES:
        assert r.name in msg
    for needed in (
        "inputs.ct",
        "inputs.scan",
        "inputs.cephalograms.lateral",
        "inputs.photos.frontal",
        "inputs.photos.profile",
    ):
        assert needed in msg


# the six inputs of the route matrix, each with the companion files its readers need
MATRIX_INPUTS: dict[str, dict] = {
    "ct": {"ct": "ct"},
    "scan": {"scan": "scan.ply"},
    "ceph_lateral": {"cephalograms": {"lateral": "l.png", "lateral_landmarks": "l.csv"}},
    "ceph_pa": {"cephalograms": {"pa": "pa.png", "pa_landmarks": "pa.csv"}},
    "photo_frontal": {"photos": {"frontal": "f.png", "frontal_points": "f.csv"}},
    "photo_profile": {"photos": {"profile": "p.png"}},
}


def _expected_route(have: set[str]) -> tuple[str, str] | None:
    """The paper's Table 1, written out independently of the planner: (route, accuracy class)."""
    if "ct" in have:
        return "ct", "high"
    if {"scan", "ceph_lateral"} <= have:
        return "scan_ceph", "medium-high" if "ceph_pa" in have else "medium"
    if "ceph_lateral" in have:
        full = {"ceph_pa", "photo_frontal"} <= have
        return "ceph_photo", "medium" if full else "medium-low"
    if "scan" in have:
        return "scan", "medium-low"
    if {"photo_frontal", "photo_profile"} <= have:
        return "photos", "low"
    return None


@pytest.mark.parametrize("mask", range(64))
def test_every_combination_of_inputs_plans_the_best_route_or_says_what_is_missing(mask: int, tmp_path: Path) -> None:
    """All 2^6 combinations of {CT, scan, lateral ceph, PA ceph, frontal photo, profile photo}."""
    names = list(MATRIX_INPUTS)
    have = {n for i, n in enumerate(names) if mask >> i & 1}
    inputs: dict = {}
    for n in have:
        for k, v in MATRIX_INPUTS[n].items():
            inputs[k] = {**inputs.get(k, {}), **v} if isinstance(v, dict) else v
    cfg = validate_run_dict({"inputs": inputs}, base_dir=tmp_path)
    want = _expected_route(have)
    if want is None:
        with pytest.raises(PlanError) as ei:
            make_plan(cfg)
        msg = ei.value.user_message()
        # the message names, for every route, the inputs it lacks
        for r in ROUTES:
            assert r.name in msg
        for label in ("inputs.ct", "inputs.scan", "inputs.cephalograms.lateral"):
            assert label in msg
        if "photo_frontal" not in have:
            assert "inputs.photos.frontal" in msg
        if "photo_profile" not in have:
            assert "inputs.photos.profile" in msg
        return
    plan = make_plan(cfg)
    assert (plan.route.name, plan.accuracy_class) == want, sorted(have)
    rows = {r.route.name: r.status for r in plan.table}
    assert rows[want[0]] == "CHOSEN"
    # every more accurate route lacks an input; every less accurate one whose inputs exist is possible
    order = [r.name for r in ROUTES]
    for r in ROUTES:
        if order.index(r.name) < order.index(want[0]):
            assert rows[r.name] == "lacks input", (r.name, sorted(have))
        elif r.name != want[0] and set(r.needs) <= have:
            assert rows[r.name] == "possible", (r.name, sorted(have))


def test_an_unusable_input_counts_as_absent_with_its_reason(tmp_path: Path) -> None:
    cfg = validate_run_dict(
        {"inputs": {"ct": "ct", "scan": "s.ply", "cephalograms": {"lateral": "l.png", "lateral_landmarks": "l.csv"}}},
        base_dir=tmp_path,
    )
    assert make_plan(cfg).route.name == "ct"
    plan = make_plan(cfg, unusable={"ct": "no readable DICOM image"})
    assert plan.route.name == "scan_ceph"
    row = next(r for r in plan.table if r.route.name == "ct")
    assert row.status == "input unusable" and "no readable DICOM image" in row.reason
    plan = make_plan(cfg, unusable={"ct": "bad", "scan": "not a face"})
    assert plan.route.name == "ceph_photo"


def test_forced_route_is_respected_and_fails_when_it_lacks_input(tmp_path: Path) -> None:
    cfg = load_run_file(CONFIGS / "ct.yaml", ["route=ct"])
    assert make_plan(cfg).route.name == "ct"
    cfg = load_run_file(CONFIGS / "ct.yaml", ["route=photos"])
    with pytest.raises(PlanError) as ei:
        make_plan(cfg)
    assert "forced route 'photos'" in ei.value.user_message()


def test_unavailable_backend_is_rejected_with_its_reason_and_the_next_one_used(monkeypatch: pytest.MonkeyPatch) -> None:
    spec = get_stage("decimate")
    broken = Backend("fast-simplification", check=lambda: "not installed (test)")
    patched = type(spec)(**{**spec.__dict__, "backends": (broken, *spec.backends[1:])})
    monkeypatch.setitem(registry, "decimate", patched)
    plan = make_plan(load_run_file(CONFIGS / "ct.yaml"))
    step = next(s for s in plan.steps if s.stage == "decimate")
    assert step.backend == "pymeshlab"
    # an explicitly requested backend that is unavailable is a planning error, with the reason
    cfg = load_run_file(CONFIGS / "ct.yaml", ["stages.decimate.backend=fast-simplification"])
    with pytest.raises(PlanError) as ei:
        make_plan(cfg)
    assert "not installed (test)" in ei.value.user_message()


def test_plan_to_dict_is_json_ready() -> None:
    import json

    d = make_plan(load_run_file(CONFIGS / "ct.yaml")).to_dict()
    json.dumps(d)
    assert d["route"] == "ct" and len(d["routes"]) == len(ROUTES) == 5 and d["steps"][0]["stage"] == "read_dicom"
