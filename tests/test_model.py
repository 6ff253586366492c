"""The layered head model from CT: generic model, fit, landmarks, muscles, springs, round trip.

Landmark accuracy is measured on phantom presets the generic model was not
built from (it is built from ``normal``), on the bundled grid, against the
phantom's exact landmarks (``sample_volumes/truth_landmarks.py``: the same
rules on the exact surfaces). Targets: mean ≤ 1.5 mm and max ≤ 4 mm over all
landmarks in the field of view (``stages/report/targets.py``, ``LANDMARK_TARGETS``).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.data import Landmark, Landmarks, Mesh
from stages.ct.decimate import decimate
from stages.io.landmark_files import write_landmarks_csv
from stages.io.model_files import read_model, write_model
from stages.mesh.topology import mesh_report
from stages.model.assemble import assemble_model
from stages.model.fit import LandmarkParams, _fov_box, fit_template, locate_landmarks
from stages.model.generic import load_generic
from stages.model.landmarks import LANDMARKS
from stages.model.register import DEFAULT_REGISTRATION, Similarity, similarity_icp
from stages.model.tables import EXPRESSIONS, MUSCLES, muscle_specs
from stages.report.targets import LANDMARK_TARGETS, MAX_FLIPPED_FRACTION
from tests.conftest import ct_case, preset_group

ACCURACY_PRESETS = ["scaled-up", "scaled-down", "prognathic", "asymmetric", "thick-slices", "rotated"]
FOV_PRESETS = ["no-vault", "no-chin"]


def _grouped(presets: list[str]) -> list:
    """Parameters that keep each preset's tests on one xdist worker (the preset is made once there)."""
    return [pytest.param(p, marks=pytest.mark.xdist_group(preset_group(p))) for p in presets]


ROUTE = {"name": "ct", "accuracy_class": "high"}


def _model(preset: str):
    """Fit, landmarks, landmark-adaptive decimation and assembly for a preset (memoised)."""
    case = ct_case(preset)

    def make():
        fit, rep = fit_template(case.smooth, labels=case.labels)
        lms = locate_landmarks(case.smooth, fit, rep, labels=case.labels)
        surfaces, _ = decimate(case.smooth, landmarks=lms)
        model, arep = assemble_model(surfaces, ROUTE, landmarks=lms, fit_report=rep)
        return fit, rep, lms, model, arep

    return case, *case.derived("model", make)


# ------------------------------------------------------------------ generic model and tables


def test_generic_model_is_clean_and_complete() -> None:
    g = load_generic()
    assert set(g.surfaces) == {"skin", "cranium", "maxilla", "mandible", "teeth_upper", "teeth_lower"}
    for name, m in g.surfaces.items():
        assert mesh_report(m).ok, name
    assert set(g.landmarks.names()) == {r.name for r in LANDMARKS}
    for name, (mesh, face, bary) in g.landmark_faces.items():
        m = g.surfaces[mesh]
        if face >= 0:
            p = np.asarray(bary) @ m.vertices_mm[m.faces[face]]
            assert np.allclose(p, g.landmarks[name].position_mm, atol=1e-3), name
        v = g.landmark_vertices[name][1]
        assert 0 <= v < m.n_vertices


def test_a_skull_without_its_jaws_lists_the_missing_parts() -> None:
    """Skin and cranium only (a brain-only CT): the model says which skull parts it lacks; a full
    skull lacks none, and an unsplit 'skull' is not a missing split."""
    g = load_generic()
    jawless, _ = assemble_model({k: g.surfaces[k] for k in ("skin", "cranium")}, ROUTE)
    assert {k for k in jawless.missing if k.startswith("part:")} == {
        "part:maxilla", "part:mandible", "part:teeth_upper", "part:teeth_lower"
    }  # fmt: skip
    full, _ = assemble_model(dict(g.surfaces), ROUTE)
    unsplit, _ = assemble_model({"skin": g.surfaces["skin"], "skull": g.surfaces["cranium"]}, ROUTE)
    assert not any(k.startswith("part:") for k in (*full.missing, *unsplit.missing))


def test_an_edentulous_skull_hangs_the_maxillary_muscles_on_the_cranium() -> None:
    """Skin, cranium and mandible without a maxilla (an edentulous CT: no upper teeth to cut it by):
    the maxilla is inside the cranium, so the muscles that arise from it (levator anguli oris) arise
    from the cranium there instead of going missing; a skull without jaws (no mandible) keeps them
    missing: its cranium has no maxilla in it."""
    g = load_generic()
    keep = {"skin", "cranium", "mandible"}
    lms = Landmarks(tuple(p for p in g.landmarks.points if p.source in keep))
    model, _ = assemble_model({k: g.surfaces[k] for k in keep}, ROUTE, landmarks=lms)
    lao = {m.name: m for m in model.muscles if m.name.startswith("levator_anguli_oris")}
    assert set(lao) == {"levator_anguli_oris_L", "levator_anguli_oris_R"}, sorted(model.missing)
    assert all(m.origin_part == "cranium" for m in lao.values()) and "part:maxilla" in model.missing
    jawless, _ = assemble_model({k: g.surfaces[k] for k in ("skin", "cranium")}, ROUTE, landmarks=lms)
    assert "muscle:levator_anguli_oris_L" in jawless.missing


def test_an_edentulous_mandible_keeps_its_buccinators() -> None:
    """Without lower molars (an edentulous CT: no tooth surfaces, no tooth landmarks) the buccinator arises
    where the table's fallback puts it, from infradentale, gonion and the coronoid tip: on the mandible,
    its origin patch within 2.5 mm of the one the molars give (0.3-2.1 mm measured on six head shapes
    when the offset was chosen; the origin patch has a 4 mm radius), and the report says so."""
    g = load_generic()
    full, _ = assemble_model(dict(g.surfaces), ROUTE, landmarks=g.landmarks)
    keep = {"skin", "cranium", "maxilla", "mandible"}
    lms = Landmarks(tuple(p for p in g.landmarks.points if p.source in keep))
    assert "L6_L" not in lms.names() and {"Id", "Go_L", "Cor_L"} <= set(lms.names())
    model, rep = assemble_model({k: g.surfaces[k] for k in keep}, ROUTE, landmarks=lms)
    for side in ("L", "R"):
        name = f"buccinator_{side}"
        got = {m.name: m for m in model.muscles}[name]
        ref = {m.name: m for m in full.muscles}[name]
        assert got.origin_part == "mandible", name
        c_got = model.skull["mandible"].vertices_mm[list(got.origin_vertices)].mean(axis=0)
        c_ref = full.skull["mandible"].vertices_mm[list(ref.origin_vertices)].mean(axis=0)
        assert np.linalg.norm(c_got - c_ref) <= 2.5, (name, np.round(c_got - c_ref, 2))
        assert f"muscle:{name}" not in model.missing and rep["muscles"][name]["bone_crossings"] == 0
        assert rep["muscles"][name]["origin_from"].startswith("Id+Go_"), rep["muscles"][name]


def test_absent_teeth_are_left_out_with_their_landmarks() -> None:
    """``absent_parts`` (an edentulous patient on a route that fits the template's dentate skull): the
    teeth and the landmarks on them leave the model, say why in ``missing``, and the buccinators take
    their fallback origin; without it the template's teeth stay."""
    from stages.model.assemble import AssembleParams

    g = load_generic()
    params = AssembleParams(absent_parts=["teeth_upper", "teeth_lower"])
    model, rep = assemble_model(dict(g.surfaces), ROUTE, landmarks=g.landmarks, params=params)
    assert not set(model.skull) & {"teeth_upper", "teeth_lower"}
    assert not set(model.landmarks) & {"UIT", "LIT", "U6_L", "U6_R", "L6_L", "L6_R"}
    assert "absent_parts" in model.missing["part:teeth_lower"] and "absent_parts" in model.missing["landmark:LIT"]
    assert rep["muscles"]["buccinator_L"]["origin_from"].startswith("Id+Go_L")
    full, _ = assemble_model(dict(g.surfaces), ROUTE, landmarks=g.landmarks)
    assert {"teeth_upper", "teeth_lower"} <= set(full.skull) and "LIT" in full.landmarks


def test_template_teeth_no_cephalogram_showed_are_warned_about() -> None:
    """An X-ray/scan fit whose cephalograms show no incisor tip of an arch (an edentulous patient's)
    keeps the template's teeth there: the assembly warns, naming ``absent_parts``; not for an arch
    whose tip was measured, nor for one left out, nor on routes that do not say (CT, photos)."""
    from stages.model.assemble import unseen_teeth

    skull = dict(load_generic().surfaces)
    got = unseen_teeth(skull, {"skull": {"incisor_tips_measured": ["UIT"]}})
    assert len(got) == 1 and "no LIT" in got[0] and "absent_parts: [teeth_lower]" in got[0], got
    (both,) = unseen_teeth(skull, {"skull": {"incisor_tips_measured": []}})
    assert "no UIT, LIT" in both and "absent_parts: [teeth_upper, teeth_lower]" in both, both
    no_lower = {k: m for k, m in skull.items() if k != "teeth_lower"}
    assert unseen_teeth(no_lower, {"skull": {"incisor_tips_measured": ["UIT"]}}) == []
    assert unseen_teeth(skull, None) == [] and unseen_teeth(skull, {"global": {}}) == []


def test_muscle_table_covers_the_paper() -> None:
    specs = muscle_specs()
    radial = {m.name for m in MUSCLES if m.kind == "radial"}
    assert len(radial) >= 12  # the paper's 12 radial kinds (+ procerus and LLSAN both)
    assert {"orbicularis_oculi", "orbicularis_oris"} <= {m.name for m in MUSCLES if m.kind == "sphincter"}
    assert len(specs) >= 26
    vocab = {r.name for r in LANDMARKS}
    for s in specs:
        for a in (s.origin, s.origin_fallback, s.insertion, s.ring_centre):
            if a is not None:
                assert set(a.landmarks) <= vocab, s.name
        if s.origin_fallback is not None:  # the same bone, from landmarks the origin does not need
            assert s.origin_fallback.part == s.origin.part and not set(s.origin_fallback.landmarks) & set(
                s.origin.landmarks
            )
        assert s.stiffness_n_per_mm > 0 and 0 < s.max_shortening < 1 and s.action_units, s.name
    kinds = {m.name for m in MUSCLES}
    for name, e in EXPRESSIONS.items():
        assert set(e["contractions"]) <= kinds, name


def test_similarity_icp_recovers_a_known_pose() -> None:
    """Template onto itself moved by a known similarity: scale to 0.3 %, angles to 0.3°, shift to 0.5 mm."""
    from scipy.spatial.transform import Rotation

    from stages.model.register import _initial_guesses, _Target

    g = load_generic()
    R = Rotation.from_euler("xyz", [12.0, -4.0, 6.0], degrees=True).as_matrix()
    true = Similarity(1.07, R, np.array([4.0, -15.0, 22.0]))
    patient = {k: Mesh(true.apply(m.vertices_mm), m.faces, name=k) for k, m in g.surfaces.items()}
    targets = {k: _Target.of(m, DEFAULT_REGISTRATION.target_sample_mm) for k, m in patient.items()}
    best = min(
        (similarity_icp(g.surfaces, targets, s, iterations=8) for s in _initial_guesses(g.surfaces, patient)),
        key=lambda r: r[1] / max(r[2], 1e-3),
    )
    T, _, _ = similarity_icp(g.surfaces, targets, best[0], iterations=30)
    assert abs(T.scale - 1.07) < 0.003
    angle = np.degrees(Rotation.from_matrix(T.rotation @ R.T).magnitude())
    assert angle < 0.3
    assert np.linalg.norm(T.translation_mm - true.translation_mm) < 0.5


# ------------------------------------------------------------------ landmarks on presets


def _inside(p: np.ndarray, box: tuple[np.ndarray, np.ndarray], margin: float) -> bool:
    return bool(np.all(p > box[0] + margin) and np.all(p < box[1] - margin))


@pytest.mark.slow
@pytest.mark.parametrize("preset", _grouped(ACCURACY_PRESETS))
def test_landmark_accuracy(preset: str) -> None:
    case, _, rep, lms, _, _ = _model(preset)
    box = _fov_box(case.labels)
    errors = {}
    for p in lms.points:
        errors[p.name] = float(np.linalg.norm(np.asarray(p.position_mm) - case.truth[p.name]))
    # report per landmark (pytest -s shows it), worst first
    print(preset, {k: round(v, 2) for k, v in sorted(errors.items(), key=lambda x: -x[1])})
    e = np.array(list(errors.values()))
    assert e.mean() <= LANDMARK_TARGETS.mean_mm, (preset, round(float(e.mean()), 2))
    assert e.max() <= LANDMARK_TARGETS.max_mm, (preset, max(errors, key=errors.get), round(float(e.max()), 2))
    # every landmark the CT can see is found; the ones it cannot are listed, not invented
    for name, t in case.truth.items():
        if _inside(t, box, LandmarkParams().fov_margin_mm + LANDMARK_TARGETS.max_mm):
            assert name in lms, (preset, name, lms.missing.get(name))
    for p in lms.points:
        assert 0.0 < p.confidence <= 1.0
    for part, r in rep["parts"].items():
        assert r["flipped_faces"] <= MAX_FLIPPED_FRACTION * load_generic().surfaces[part].n_faces, part


@pytest.mark.slow
@pytest.mark.parametrize("preset", _grouped(ACCURACY_PRESETS))
def test_muscles_attached_on_bone_and_skin_clear_of_bone(preset: str) -> None:
    _, _, _, _, model, arep = _model(preset)
    assert len(model.muscles) == len(muscle_specs()), model.missing
    for m in model.muscles:
        assert m.origin_part in model.skull
        assert max(m.origin_vertices) < model.skull[m.origin_part].n_vertices
        assert max(m.insertion_vertices) < model.skin.n_vertices
        if m.kind == "radial":
            assert arep["muscles"][m.name]["bone_crossings"] == 0, (preset, m.name)
        else:
            assert len(m.insertion_vertices) >= 8, (preset, m.name)
    assert model.springs is not None and len(model.springs) > 1000


@pytest.mark.slow
@pytest.mark.parametrize("preset", _grouped(FOV_PRESETS))
def test_field_of_view_cut_lists_missing_never_invents(preset: str) -> None:
    case, _, _, lms, model, _ = _model(preset)
    box = _fov_box(case.labels)
    outside = [n for n, t in case.truth.items() if not _inside(t, box, 0.0)]
    assert outside, "the preset should cut some landmarks off"
    for name in outside:
        assert name not in lms and f"landmark:{name}" in model.missing, (preset, name)
    for p in lms.points:  # what is reported lies in the field of view and is right
        assert _inside(np.asarray(p.position_mm), box, 0.0)
        assert np.linalg.norm(np.asarray(p.position_mm) - case.truth[p.name]) <= LANDMARK_TARGETS.max_mm, p.name

    def cut(a) -> bool:
        return a is not None and bool(set(a.landmarks) & set(outside))

    # a muscle needs its insertion (and ring) landmarks, and its origin's or, without them, its fallback's
    needing = {s.name for s in muscle_specs() if cut(s.insertion) or cut(s.ring_centre)
               or (cut(s.origin) and (s.origin_fallback is None or cut(s.origin_fallback)))}  # fmt: skip
    for name in needing:
        assert f"muscle:{name}" in model.missing
    assert model.muscles  # the rest is still built


# ------------------------------------------------------------------ files


@pytest.mark.xdist_group("prognathic")
def test_model_folder_round_trips(tmp_path) -> None:
    _, _, _, _, model, arep = _model("prognathic")
    write_model(model, None, out_dir=tmp_path, assembly=arep)
    back = read_model(tmp_path)
    assert back.content_hash() == model.content_hash()
    assert back.landmarks == model.landmarks and back.muscles == model.muscles
    mrk = json.loads((tmp_path / "model" / "landmarks.mrk.json").read_text())
    assert mrk["@schema"].startswith("https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups")
    assert mrk["markups"][0]["coordinateSystem"] == "LPS"
    assert len(mrk["markups"][0]["controlPoints"]) == len(model.landmarks)
    from vtkmodules.vtkIOXML import vtkXMLPolyDataReader

    r = vtkXMLPolyDataReader()
    r.SetFileName(str(tmp_path / "model" / "muscles.vtp"))
    r.Update()
    pd = r.GetOutput()
    assert pd.GetNumberOfLines() == len(model.muscles)
    names = pd.GetCellData().GetAbstractArray("name")
    assert {names.GetValue(i) for i in range(names.GetNumberOfValues())} == {m.name for m in model.muscles}


@pytest.mark.xdist_group("prognathic")
def test_user_landmarks_override_per_landmark(tmp_path) -> None:
    from pipeline.data import InputPath

    case, fit, rep, auto, _, _ = _model("prognathic")
    pog = np.asarray(auto["Pog"].position_mm) + (0.0, -1.5, 0.5)
    f = write_landmarks_csv(Landmarks((Landmark("Pog", tuple(pog), "user"),)), tmp_path / "mine.csv")
    lms = locate_landmarks(case.smooth, fit, rep, labels=case.labels, user=InputPath(f, "landmarks"))
    assert lms["Pog"].source == "user" and np.allclose(lms["Pog"].position_mm, pog, atol=1e-3)  # CSV: 4 decimals
    assert np.allclose(lms["N"].position_mm, auto["N"].position_mm, atol=1e-6)


def test_a_head_turned_and_nodded_together_is_found() -> None:
    """A pose beyond the single-axis starts (40° nod with a 25° turn): no start comes close, so the
    search goes on around the best one, and the fit ends at the pose (without that second search it
    ended 11° off at 2 mm mean distance on a CT of this pose)."""
    from scipy.spatial.transform import Rotation

    from stages.model.register import fit_template as register_template

    g = load_generic()
    R = Rotation.from_euler("xyz", [40.0, 0.0, 25.0], degrees=True).as_matrix()
    true = Similarity(1.0, R, np.array([3.0, -8.0, 5.0]))
    patient = {k: Mesh(true.apply(m.vertices_mm), m.faces, name=k) for k, m in g.surfaces.items()}
    res = register_template(g.surfaces, patient)
    glob = res.report["global"]
    angle = np.degrees(Rotation.from_matrix(np.asarray(glob["rotation"]) @ R.T).magnitude())
    assert angle < 1.0 and glob["mean_distance_mm"] < 0.5, glob
