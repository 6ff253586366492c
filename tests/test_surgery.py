"""Surgery simulation on the prognathic phantom: configs/surgery_setback.yaml and the solvers.

Thresholds and their sources are in stages/report/targets.py (SURGERY).
"""

from __future__ import annotations

import csv
import itertools
import json

import numpy as np
import pytest

from pipeline.errors import ConfigError, StageError
from stages.report.targets import SURGERY
from stages.simulate.surgery import FLAT_TET_QUALITY
from tests.conftest import CONFIGS, ct_case

# the prognathic phantom is made once per worker: share it with test_model.py
pytestmark = pytest.mark.xdist_group("prognathic")


@pytest.fixture(scope="module")
def setback_run(tmp_path_factory: pytest.TempPathFactory, session_cache):
    """The 6 mm setback config on the prognathic phantom (the one test_model.py uses), both solvers."""
    from pipeline.config import load_run_file
    from pipeline.runner import StageCache, execute
    from sample_volumes.phantom import write_phantom

    root = tmp_path_factory.mktemp("surgery")
    write_phantom(ct_case("prognathic").phantom, root / "prognathic", nrrd=False, truth=False, modalities=False)
    config = load_run_file(
        CONFIGS / "surgery_setback.yaml",
        [f"inputs.ct={root / 'prognathic' / 'ct'}", f"output={root / 'run'}", "simulate.surgery.solver=both"],
    )
    return execute(config, cache=StageCache(session_cache))


@pytest.fixture(scope="module")
def model(setback_run):
    from stages.io.model_files import read_model

    return read_model(setback_run.output / "model")


@pytest.fixture(scope="module")
def tissue(model):
    from stages.simulate.surgery import MeshParams, tissue_mesh

    return tissue_mesh(model, MeshParams())


def _fem(model, tm, surgery, fem=None):
    from stages.simulate.surgery import FemParams, solve_fem
    from stages.simulate.surgery_plan import resolve_plan, segment_labels

    labels = segment_labels(model)
    plan = resolve_plan(model, surgery)
    x, info = solve_fem(model, tm, plan, labels, FemParams(**(fem or {})))
    return x, info, plan, labels


def test_setback_run_writes_the_design_outputs(setback_run):
    from PIL import Image

    from stages.io.meshes import read_mesh

    folder = setback_run.output / "simulation" / "surgery-setback_6mm"
    skin = read_mesh(folder / "postop_skin.vtp")
    d = skin.point_arrays["displacement_mm"]
    assert d.shape == (skin.n_vertices, 3) and np.linalg.norm(d, axis=1).max() > 3.0
    for piece in ("mandible_distal", "teeth_lower", "mandible_proximal"):
        assert (folder / f"postop_{piece}.vtp").is_file()
    with open(folder / "landmarks.csv") as fh:
        rows = {r["name"]: r for r in csv.DictReader(fh)}
    assert rows["Pog"]["kind"] == "hard" and float(rows["Pog"]["move_posterior_mm"]) == pytest.approx(6.0, abs=1e-3)
    assert rows["Pog'"]["ratio_to"] == "Pog" and 0.5 < float(rows["Pog'"]["soft_hard_ratio"]) < 1.2
    for png in ("profile_overlay.png", "displacement_map.png"):
        img = np.asarray(Image.open(folder / png).convert("L"), float)
        assert img.std() > 10, f"{png} is blank"
    doc = json.loads((folder / "surgery.json").read_text())
    assert not [c for c in doc["collisions"] if c["collision"]] and doc["warnings"] == []
    assert set(doc["solvers"]) == {"fem", "mass-spring"} and "solver_agreement_mm" in doc
    assert (folder / "postop_skin_mass_spring.vtp").is_file()


def test_no_inverted_tets_and_no_skin_inside_bone(setback_run):
    doc = json.loads((setback_run.output / "simulation" / "surgery-setback_6mm" / "surgery.json").read_text())
    fem = doc["solvers"]["fem"]
    assert fem["mesh"]["inverted"] == 0 and fem["post_inverted_tets"] == 0
    # the release is widened while a tet is flatter than FLAT_TET_QUALITY (measured: 0.019 at the left
    # ramus' release edge with 5.8 mm released, then 0.27 with 6.8)
    assert fem["post_min_quality"] >= FLAT_TET_QUALITY
    before, after = doc["skin_vertices_inside_bone_before"], doc["skin_vertices_inside_bone"]
    # no skin vertex more than 0.5 mm inside any bone, before or after the move (inside by ray casting:
    # the closest face's normal counts 2 cheek vertices 10 mm outside the split mandible as inside)
    assert sum(after.values()) == 0 and sum(before.values()) == 0, (before, after)


def test_zero_move_gives_zero_displacement(model, tissue):
    from stages.simulate.surgery import SurgeryParams, solve_mass_spring

    x, _, plan, labels = _fem(model, tissue, {"setback_mm": 0.0})
    assert np.abs(x - model.skin.vertices_mm).max() < SURGERY.zero_move_mm
    xm, _ = solve_mass_spring(model, plan, labels, SurgeryParams().physics)
    assert np.abs(xm - model.skin.vertices_mm).max() < SURGERY.zero_move_mm


def test_small_moves_scale_linearly(model, tissue):
    x1, *_ = _fem(model, tissue, {"setback_mm": 1.0})
    x2, *_ = _fem(model, tissue, {"setback_mm": 2.0})
    d1, d2 = x1 - model.skin.vertices_mm, x2 - model.skin.vertices_mm
    assert np.abs(d2 - 2 * d1).max() < SURGERY.linearity_mm
    # the corotational model is nonlinear by rotation only: at 1 mm it is the linear answer
    c1, info, *_ = _fem(model, tissue, {"setback_mm": 1.0}, {"model": "corotational"})
    assert info["linear_solve"]["solver"] == "corotational"
    assert np.abs(c1 - x1).max() < SURGERY.corotational_linearity_mm


def _plan_mesh(model, setback_mm, **mesh):
    """The default mesh of a setback's plan (refined near its osteotomy), as the pipeline makes it."""
    from stages.simulate.surgery import MeshParams, tissue_mesh
    from stages.simulate.surgery_plan import resolve_plan

    return tissue_mesh(model, MeshParams(**mesh), resolve_plan(model, {"setback_mm": setback_mm}))


@pytest.mark.parametrize("setback_mm", [3.0, 6.0, 9.0])
def test_setback_ratios_in_clinical_ranges(model, setback_mm):
    from stages.simulate.surgery import landmark_table

    x, info, plan, labels = _fem(model, _plan_mesh(model, setback_mm), {"setback_mm": setback_mm})
    # no tet inverts: the tissue within max(4.5 mm, 0.8 x the move) of the osteotomy is released, widened
    # 1 mm at a time while a tet inverts or is nearly flat (measured: 3 mm none, 6 mm by 2 to
    # 6.8 mm, 9 mm by 6 to 13.2 mm)
    assert info["post_inverted_tets"] == 0
    assert info["release_mm"] == pytest.approx(max(4.5, 0.8 * setback_mm) + info["release_widened_mm"], abs=0.01)
    ratio = {r["name"]: r["ratio"] for r in landmark_table(model, plan, labels, x)}
    for soft, (lo, hi) in SURGERY.ratio_ranges.items():
        assert lo <= ratio[soft] <= hi, f"{soft}: {ratio[soft]:.3f} not in [{lo}, {hi}] at {setback_mm} mm"


def test_the_two_solvers_agree(setback_run, model):
    doc = json.loads((setback_run.output / "simulation" / "surgery-setback_6mm" / "surgery.json").read_text())
    agree = doc["solver_agreement_mm"]
    assert agree["mean"] <= SURGERY.solver_agreement_mean_mm, agree
    assert agree["max"] <= SURGERY.solver_agreement_max_mm, agree
    from stages.io.meshes import read_mesh

    folder = setback_run.output / "simulation" / "surgery-setback_6mm"
    a = read_mesh(folder / "postop_skin.vtp").vertices_mm
    b = read_mesh(folder / "postop_skin_mass_spring.vtp").vertices_mm
    lm = {r["name"]: r for r in doc["landmarks"]}
    for name in SURGERY.solver_agreement_landmarks:
        v = model.landmarks[name].vertex
        assert np.linalg.norm(a[v] - b[v]) <= SURGERY.solver_agreement_landmark_mm, (name, lm[name])


def test_mass_spring_submental_skin_does_not_follow_the_mandible(setback_run, model):
    """Skin 20-35 mm from any bone, below the mandible, is held by the neck more than tied to the bone.

    Measured (6 mm setback): at most 0.60 mm with ``far_tissue_hold`` (the FEM: 1.9 mm), 5.8 mm without
    it (all of the bone's move: the fill tied it to the mandible up to fill_max_depth_mm).
    """
    from scipy.spatial import cKDTree

    from stages.io.meshes import read_mesh
    from stages.physics.loads import head_coords

    x0 = model.skin.vertices_mm
    post = read_mesh(setback_run.output / "simulation" / "surgery-setback_6mm" / "postop_skin_mass_spring.vtp")
    d_bone, _ = cKDTree(np.vstack([m.vertices_mm for m in model.skull.values()])).query(x0)
    below = head_coords(model, x0)[:, 2] < head_coords(model, model.skull["mandible"].vertices_mm)[:, 2].min()
    deep = below & (d_bone >= 20.0) & (d_bone < 35.0)
    assert deep.sum() > 20
    moved = np.linalg.norm(post.vertices_mm[deep] - x0[deep], axis=1)
    assert moved.max() <= SURGERY.submental_move_max_mm, moved.max()


def test_coarse_and_fine_tet_meshes_agree(model, tissue):
    """The default mesh (4 mm voxels halved within 10 mm of the osteotomy and of the mouth corners) against
    2 mm voxels everywhere (4.4x its tets), with the same boundary conditions: a release of 5.8 mm around
    the osteotomy, with which neither inverts a tet. Measured: max 0.39 mm, p99 0.19 (0.58 at the left
    mouth corner without the corners' refinement, where the fissure's cut ends on a 4 mm node)."""
    from stages.simulate.surgery import MeshParams, tissue_mesh

    coarse = _plan_mesh(model, 6.0)
    assert len(coarse.hanging) and len(coarse.tets) > 1.5 * len(tissue.tets)  # (refined near the split)
    fine = tissue_mesh(model, MeshParams(voxel_mm=2.0, refine_mouth_corners_mm=0.0))
    assert len(fine.tets) > 4 * len(coarse.tets) and not len(fine.hanging)
    same = {"osteotomy_release_mm": 5.8, "osteotomy_release_per_mm": 0.0, "release_widenings": 0}
    xc, ic, *_ = _fem(model, coarse, {"setback_mm": 6.0}, same)
    xf, if_, *_ = _fem(model, fine, {"setback_mm": 6.0}, same)
    assert ic["post_inverted_tets"] == 0 and if_["post_inverted_tets"] == 0
    d = np.linalg.norm(xc - xf, axis=1)
    msg = f"max {d.max():.2f}, p99 {np.percentile(d, 99):.2f}"
    assert np.percentile(d, 99) <= SURGERY.mesh_convergence_p99_mm, msg
    assert d.max() <= SURGERY.mesh_convergence_max_mm, msg


def test_the_release_is_widened_while_tets_invert(model, tissue):
    """A 9 mm setback with the release held at 4.5 mm inverts 84 tets of the unrefined 4 mm mesh: the solve
    widens the release by 1 mm at a time until none is (once); with 3 mm and one widening 190 stay
    inverted, and that is warned about (log and surgery.json), not passed silently."""
    from stages.simulate.surgery import FemParams, SurgeryParams, simulate_surgery

    narrow = {"osteotomy_release_mm": 4.5, "osteotomy_release_per_mm": 0.0}
    _, info, *_ = _fem(model, tissue, {"setback_mm": 9.0}, {**narrow, "release_widenings": 0})
    assert info["post_inverted_tets"] > 0 and info["release_widened_mm"] == 0.0
    _, info, *_ = _fem(model, tissue, {"setback_mm": 9.0}, narrow)
    assert info["post_inverted_tets"] == 0 and info["release_widened_mm"] >= 1.0
    assert info["release_mm"] == pytest.approx(4.5 + info["release_widened_mm"])
    fem = FemParams(osteotomy_release_mm=3.0, osteotomy_release_per_mm=0.0, release_widenings=1)
    surgery = {"name": "s", "setback_mm": 9.0, "solver": "fem"}
    _, report = simulate_surgery(model, surgery, tissue, params=SurgeryParams(fem=fem))
    assert report["solvers"]["fem"]["post_inverted_tets"] > 0
    assert any("inverted after the move" in w and "release_widenings" in w for w in report["warnings"])


def test_whole_mandible_setback_collides_with_the_skull(model):
    from stages.simulate.surgery import SurgeryParams, simulate_surgery

    plan = {"name": "whole", "moves": [{"segment": "mandible", "translation_mm": (0.0, 6.0, 0.0)}], "solver": "fem"}
    with pytest.raises(ConfigError, match="mandible enters cranium"):
        simulate_surgery(model, plan, None, params=SurgeryParams())


def test_a_plan_that_moves_no_bone_of_the_model_is_an_error(model):
    """Wrong parts (a mandible cut as a slab above the osteotomy, no lower teeth apart): the setback's moving
    piece holds no vertex, and zeros everywhere would be reported as a prediction. It is an error naming
    the pieces and the parts; a zero move is still zeros."""
    from dataclasses import replace

    from pipeline.data import Mesh
    from stages.simulate.surgery import SurgeryParams, simulate_surgery

    co = np.asarray(model.landmarks["Co_L"].position_mm)
    c = np.array([[x, y, z] for x in (-2, 2) for y in (-2, 2) for z in (-2, 2)], float) + co
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    box = Mesh(c, np.array([t for a, b, cc, d in quads for t in ((a, b, cc), (a, cc, d))]), name="mandible")
    skull = {k: m for k, m in model.skull.items() if k != "teeth_lower"}
    skull["mandible"] = box
    wrong = replace(model, skull=skull, springs=None, muscles=())
    plan = {"name": "setback", "procedure": "mandibular_setback", "setback_mm": 6.0, "solver": "mass-spring"}
    with pytest.raises(StageError, match="no bone of the model moves"):
        simulate_surgery(wrong, plan, None, params=SurgeryParams(on_collision="warn"))


def test_setbacks_in_small_steps_pass_the_collision_check(model):
    """The split mandible's moved mesh overlaps itself once the distal segment slides past the ramus; a
    ray-casting inside test on it would find the maxilla or cranium "11-31 mm inside" the mandible at some
    setbacks (6.8, 6.9, 7.5 mm) and not at their neighbours, and one ray through an edge would put a lower
    incisor 2.9 mm into the upper teeth at 6.5. Inside is tested piece by piece on the part's own closed
    mesh, so every setback from 6 to 8 mm passes (measured in 0.1 mm steps; tested in quarters and at those
    four setbacks, 11 checks instead of 21: ~18 s instead of 35)."""
    from stages.simulate.surgery_plan import check_collisions, resolve_plan, segment_labels

    labels = segment_labels(model)
    for setback in sorted({*np.round(np.arange(6.0, 8.01, 0.25), 2), 6.5, 6.8, 6.9, 7.5}):
        plan = resolve_plan(model, {"setback_mm": float(setback)})
        records = check_collisions(model, plan, labels, teeth_contact_mm=0.5, bone_contact_mm=0.5)
        hits = [(r["part"], r["into"], r["depth_after_mm"]) for r in records if r["collision"]]
        assert not hits, (round(float(setback), 1), hits)


def test_a_move_beyond_orthognathic_ranges_is_warned_about(model, tissue, caplog):
    """A 20 mm advancement (no collision: the mandible leaves the maxilla) is simulated but warned about,
    in the log and in surgery.json's warnings: 20 mm is past what the linear models are made for. (The
    FEM with one solve, not widened: its inverted tets are warned about too; the mass-spring solve took
    ~9 s of the suite.)"""
    from stages.simulate.surgery import FemParams, SurgeryParams, simulate_surgery

    plan = {"name": "far", "setback_mm": -20.0, "solver": "fem"}
    with caplog.at_level("WARNING", logger="headmodel"):
        _, report = simulate_surgery(model, plan, tissue, params=SurgeryParams(fem=FemParams(release_widenings=0)))
    assert report["warnings"] and "mandible moves up to 20.0 mm" in report["warnings"][0]
    assert "beyond large_move_mm" in caplog.text


def test_without_tooth_landmarks_the_lips_are_measured_against_the_alveolar_crest(model, tissue):
    """An edentulous model has no incisor tips: the lower lip's ratio is then taken against infradentale
    (Id, the crest where the incisors stood) and the 'incisors' pivot is the crest too. Under the BSSO's
    translation both points move alike, so on the prognathic model without its tooth landmarks the Li
    ratio is the one against the incisor tip, to round-off."""
    import dataclasses

    from stages.simulate.surgery import landmark_table
    from stages.simulate.surgery_plan import resolve_plan

    x, _, plan, labels = _fem(model, tissue, {"setback_mm": 6.0})
    teeth = {"UIT", "LIT", "U6_L", "U6_R", "L6_L", "L6_R"}
    toothless = dataclasses.replace(model, landmarks={k: v for k, v in model.landmarks.items() if k not in teeth})
    full = {r["name"]: r for r in landmark_table(model, plan, labels, x)}
    bare = {r["name"]: r for r in landmark_table(toothless, plan, labels, x)}
    assert full["Li"]["ratio_to"] == "LIT" and bare["Li"]["ratio_to"] == "Id"
    assert bare["Li"]["ratio"] == pytest.approx(full["Li"]["ratio"], abs=1e-6)
    assert bare["Ls"]["ratio_to"] == "Id"  # the maxilla does not move: Pr gives no ratio, the crest below does
    moved = resolve_plan(toothless, {"moves": [{"segment": "mandible_distal", "rotation_deg": (0.0, 0.0, 0.0),
                                                "translation_mm": (0.0, 2.0, 0.0), "pivot": "incisors"}]})  # fmt: skip
    assert moved.moves[0]["pivot_lps_mm"] == pytest.approx(list(model.landmarks["Id"].position_mm), abs=1e-3)


def test_plan_errors_name_the_problem(model):
    from stages.simulate.surgery_plan import resolve_plan

    with pytest.raises(ConfigError, match="genioplasty moves chin"):
        resolve_plan(model, {"procedure": "genioplasty", "moves": [{"segment": "maxilla"}]})
    with pytest.raises(ConfigError, match="not both"):
        resolve_plan(model, {"setback_mm": 5, "moves": [{"segment": "mandible_distal"}]})
    with pytest.raises(ConfigError, match="moved twice"):
        resolve_plan(model, {"moves": [{"segment": "chin"}, {"segment": "chin"}]})


def test_genioplasty_and_le_fort_move_their_segments(model, tissue):
    from stages.simulate.surgery import landmark_table

    x, info, plan, labels = _fem(
        model, tissue,
        {"procedure": "custom", "moves": [
            {"segment": "chin", "translation_mm": (0.0, -5.0, 0.0), "pivot": "centroid"},
            {"segment": "maxilla", "translation_mm": (0.0, -3.0, 0.0), "pivot": "incisors"},
        ]},
    )  # fmt: skip
    rows = {r["name"]: r for r in landmark_table(model, plan, labels, x)}
    assert rows["Pog"]["move_head_mm"][1] == pytest.approx(-5.0, abs=1e-6)  # the chin forward
    assert rows["B"]["move_head_mm"][1] == pytest.approx(0.0, abs=1e-6)  # B is above the cut
    assert rows["UIT"]["move_head_mm"][1] == pytest.approx(-3.0, abs=1e-6)
    assert rows["LIT"]["move_head_mm"][1] == pytest.approx(0.0, abs=1e-6)
    assert rows["Pog'"]["move_head_mm"][1] < -3.0 and rows["Ls"]["move_head_mm"][1] < -1.0
    assert info["post_inverted_tets"] == 0


def test_corotational_is_exact_for_a_rigid_rotation():
    """A cube held by two opposite faces rotated 30°, sides free: the corotational answer is the rigid
    rotation (no stress); linear elasticity's is not (its strain of a rotation is not zero, so the free
    sides bulge)."""
    from scipy.spatial.transform import Rotation

    from pipeline.data import Mesh
    from stages.physics.fem import solve_corotational, solve_linear, stiffness_matrix
    from stages.physics.tetmesh import voxel_tet_mesh

    cube = Mesh(*_box_surface(10.0))
    tm = voxel_tet_mesh(cube, {}, (np.zeros(3), np.eye(3)), np.full(3, -12.0), np.full(3, 12.0), 2.0)
    z = tm.nodes_mm[:, 2]
    held = np.flatnonzero((z <= z.min() + 1e-9) | (z >= z.max() - 1e-9))
    R = Rotation.from_euler("x", 30, degrees=True).as_matrix()
    exact = tm.nodes_mm @ R.T - tm.nodes_mm
    co = solve_corotational(tm.nodes_mm, tm.tets, 0.003, 0.45, held, exact[held], tol_mm=1e-7, max_iterations=50)
    lin = solve_linear(stiffness_matrix(tm.nodes_mm, tm.tets, 0.003, 0.45), held, exact[held])
    assert np.abs(co.u_mm - exact).max() < 1e-4
    assert np.abs(lin.u_mm - exact).max() > 0.1


def test_element_matrices_by_shape_equal_the_direct_ones(monkeypatch):
    """A voxel mesh's tets have six shapes, whose matrices are computed once each: in a rotated frame
    (positions not exact, so the shapes agree only to rounding) they equal the per-tet ones to 1e-12;
    a jittered mesh (every tet its own shape) takes the direct path, with the same answer."""
    from scipy.spatial.transform import Rotation

    from pipeline.data import Mesh
    from stages.physics import fem
    from stages.physics.tetmesh import voxel_tet_mesh

    R = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix()
    tm = voxel_tet_mesh(Mesh(*_box_surface(10.0)), {}, (np.array([3.0, -2.0, 7.0]), R), np.full(3, -12.0),
                        np.full(3, 12.0), 2.0)  # fmt: skip
    jittered = tm.nodes_mm + np.random.default_rng(0).normal(0.0, 0.05, tm.nodes_mm.shape)
    lam, mu = fem.lame(0.003, 0.45)
    by_shape = {}
    for name, nodes in (("voxel", tm.nodes_mm), ("jittered", jittered)):
        g, vol = fem.shape_gradients(nodes, tm.tets)
        by_shape[name] = fem.element_matrices(g, vol, lam, mu)
        with monkeypatch.context() as m:
            m.setattr(fem, "SHAPES_MIN_TETS", 10**12)
            direct = fem.element_matrices(g, vol, lam, mu)
        assert len(tm.tets) > fem.SHAPES_MIN_TETS
        np.testing.assert_allclose(by_shape[name], direct, rtol=0, atol=1e-12 * np.abs(direct).max(), err_msg=name)
    # the voxel mesh's matrices are exact copies of its six shapes' (computed per tet, the rotated frame's
    # rounding makes 3480 of 4182 differ in their last bits)
    assert len(np.unique(by_shape["voxel"].reshape(len(tm.tets), -1), axis=0)) == 6


def test_anderson_acceleration_of_the_corotational_iterations():
    """A cube twisted 90° between its held faces: the plain corotational scheme converges slowly there
    (measured: 17 iterations to 1e-6 mm, its updates shrinking by ~0.6 each), the accelerated one in 12,
    to the same answer; at 30° (fast plain steps, not mixed) both take 7."""
    from scipy.spatial.transform import Rotation

    from pipeline.data import Mesh
    from stages.physics.fem import solve_corotational
    from stages.physics.tetmesh import voxel_tet_mesh

    box = (np.full(3, -12.0), np.full(3, 12.0))
    tm = voxel_tet_mesh(Mesh(*_box_surface(10.0)), {}, (np.zeros(3), np.eye(3)), *box, 2.0)
    z = tm.nodes_mm[:, 2]
    bottom, top = np.flatnonzero(z <= z.min() + 1e-9), np.flatnonzero(z >= z.max() - 1e-9)
    held = np.r_[bottom, top]
    for angle_deg, fewer in ((90.0, True), (30.0, False)):
        R = Rotation.from_euler("z", angle_deg, degrees=True).as_matrix()
        u = np.zeros((len(held), 3))
        u[len(bottom) :] = tm.nodes_mm[top] @ R.T - tm.nodes_mm[top]
        runs = {
            acc: solve_corotational(
                tm.nodes_mm, tm.tets, 0.003, 0.45, held, u, tol_mm=1e-6, max_iterations=60, accelerate=acc
            )
            for acc in (False, True)
        }
        assert not runs[True].notes and not runs[False].notes
        np.testing.assert_allclose(runs[True].u_mm, runs[False].u_mm, rtol=0, atol=1e-4)
        its = (runs[True].iterations, runs[False].iterations)
        assert (its[0] < its[1]) if fewer else (its[0] == its[1]), (angle_deg, its)


def test_stiffness_by_node_blocks_equals_a_plain_assembly(monkeypatch):
    """K summed by 3 x 3 node blocks (per shape on a voxel mesh, per tet on a jittered one, and the
    corotational path's per-tet matrices) equals the textbook assembly: every tet's 144 entries added at
    their dofs (to rounding: 1e-13 of K's largest entry)."""
    import scipy.sparse as sp
    from scipy.spatial.transform import Rotation

    from pipeline.data import Mesh
    from stages.physics import fem
    from stages.physics.tetmesh import voxel_tet_mesh

    R = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix()
    tm = voxel_tet_mesh(Mesh(*_box_surface(10.0)), {}, (np.zeros(3), R), np.full(3, -12.0), np.full(3, 12.0), 2.0)
    jittered = tm.nodes_mm + np.random.default_rng(1).normal(0.0, 0.05, tm.nodes_mm.shape)
    lam, mu = fem.lame(0.003, 0.45)
    for nodes in (tm.nodes_mm, jittered):
        g, vol = fem.shape_gradients(nodes, tm.tets)
        Ke = fem._element_matrices(g, vol, lam, mu)
        dofs = (3 * tm.tets[:, :, None] + np.arange(3)).reshape(-1, 12)
        rows, cols = np.repeat(dofs, 12, axis=1).ravel(), np.tile(dofs, (1, 12)).ravel()
        plain = sp.coo_matrix((Ke.ravel(), (rows, cols)), shape=(3 * len(nodes),) * 2).tocsr()
        tol = 1e-13 * abs(plain).max()
        K = fem.stiffness_matrix(nodes, tm.tets, 0.003, 0.45)
        assert abs(K - plain).max() <= tol and abs(K - K.T).max() == 0.0
        per_tet = fem._assemble(fem._Pattern.of(tm.tets, len(nodes)), fem._pair_blocks(Ke))
        assert abs(per_tet - plain).max() <= tol


def test_cg_products_on_threads_give_the_same_answer(monkeypatch):
    """The FEM's CG with its products cut into row blocks on two threads gives the one-thread answer
    (each row's sum is the same; only BLAS's dot products may round differently)."""
    from scipy.spatial.transform import Rotation

    from pipeline.data import Mesh
    from stages.physics import fem
    from stages.physics.tetmesh import voxel_tet_mesh

    R = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix()
    tm = voxel_tet_mesh(Mesh(*_box_surface(10.0)), {}, (np.zeros(3), R), np.full(3, -12.0), np.full(3, 12.0), 1.0)
    K = fem.stiffness_matrix(tm.nodes_mm, tm.tets, 0.003, 0.45)
    held = np.flatnonzero(tm.nodes_mm[:, 2] < tm.nodes_mm[:, 2].min() + 1e-6)
    top = np.flatnonzero(tm.nodes_mm[:, 2] > tm.nodes_mm[:, 2].max() - 1e-6)
    fixed = np.r_[held, top]
    u_fixed = np.r_[np.zeros((len(held), 3)), np.tile([1.0, 0.0, -0.5], (len(top), 1))]
    monkeypatch.setattr(fem, "THREADED_MATVEC_MIN_NNZ", 0)
    monkeypatch.setattr(fem, "DIRECT_MAX_DOF", 0)
    x = np.random.default_rng(0).standard_normal(K.shape[0])
    answers = {}
    for threads in ("1", "2"):
        monkeypatch.setenv("HEADMODEL_THREADS", threads)
        with fem._threaded_matvec(K) as op:
            assert (threads == "1") == (op is K)
            np.testing.assert_array_equal(op @ x, K @ x)
        answers[threads] = fem.solve_linear(K, fixed, u_fixed)
    assert answers["2"].solver == "cg-jacobi"
    np.testing.assert_allclose(answers["2"].u_mm, answers["1"].u_mm, rtol=0, atol=1e-7)


def _box_surface(a: float) -> tuple[np.ndarray, np.ndarray]:
    """A closed, outward-oriented cube surface [-a, a]³ (8 vertices, 12 triangles)."""
    v = np.array([[x, y, z] for z in (-a, a) for y in (-a, a) for x in (-a, a)], float)
    quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
    f = [t for q in quads for t in ((q[0], q[1], q[2]), (q[0], q[2], q[3]))]
    return v, np.array(f)


def _half_refined_box():
    """Tissue in a 21 mm cube around a 5 mm bone cube, 4 mm voxels, those with x < 0 halved."""
    from pipeline.data import Mesh
    from stages.physics.tetmesh import voxel_grid_shape, voxel_tet_mesh

    lo, hi = np.full(3, -12.0), np.full(3, 12.0)
    shape = voxel_grid_shape(lo, hi, 4.0)
    centres = lo + (np.indices(shape).reshape(3, -1).T + 0.5) * 4.0
    refine = (centres[:, 0] < 0).reshape(shape)
    skin, bone = Mesh(*_box_surface(10.5)), Mesh(*_box_surface(2.5))
    return voxel_tet_mesh(skin, {"bone": bone}, (np.zeros(3), np.eye(3)), lo, hi, 4.0, refine)


def _patch_error(tm, hanging):
    """Largest error (mm) of the FEM's answer when the boundary follows a linear field (the patch test:
    a conforming mesh reproduces it exactly)."""
    from stages.physics.fem import solve_linear, stiffness_matrix
    from stages.physics.tetmesh import boundary_faces

    A = np.array([[0.01, 0.02, -0.03], [0.0, 0.015, 0.01], [0.02, -0.01, 0.005]])
    exact = tm.nodes_mm @ A.T + np.array([0.1, -0.2, 0.3])
    bnd = np.unique(boundary_faces(tm.tets, tm.hanging))
    K = stiffness_matrix(tm.nodes_mm, tm.tets, 0.003, 0.45)
    return np.abs(solve_linear(K, bnd, exact[bnd], hanging=hanging).u_mm - exact).max()


def test_a_locally_refined_voxel_mesh_is_conforming_through_its_hanging_nodes():
    """Halved voxels beside whole ones: every half-size node on a whole voxel's face or edge is the midpoint
    of one of its tets' edges (hanging); tied to it, the mesh passes the patch test (a linear field exactly),
    untied it does not (0.19 mm off: the halves' nodes would open gaps in the whole voxels' faces); the
    boundary is closed (its vector area vanishes) and is the staircase's (3136 mm² outside, 288 mm² round
    the bone: the interface between halves and wholes is inside)."""
    from stages.physics.fem import tet_volumes_mm3
    from stages.physics.tetmesh import boundary_faces

    tm = _half_refined_box()
    H, X = tm.hanging, tm.nodes_mm
    assert len(H) > 50
    np.testing.assert_array_equal(X[H[:, 0]], 0.5 * (X[H[:, 1]] + X[H[:, 2]]))
    edges = {tuple(sorted(e)) for t in tm.tets for e in itertools.combinations(t, 2)}
    assert all((a, b) in edges for a, b in H[:, 1:]) and not np.isin(H[:, 0], H[:, 1:]).any()
    assert (tet_volumes_mm3(X, tm.tets) > 0).all()
    # whole voxels x in [0, 12] (bone [0, 4] x [-4, 4]^2); halves x in [-10, 0] within |y|, |z| <= 10 (bone
    # [-2, 0] x [-2, 2]^2), and the halves against a whole voxel's face, x in [-2, 0], out to 12
    volume = 12 * 24**2 - 4 * 8**2 + 8 * 20**2 + 2 * (24**2 - 4**2)
    assert tet_volumes_mm3(X, tm.tets).sum() == pytest.approx(volume)
    F = boundary_faces(tm.tets, H)
    n = 0.5 * np.cross(X[F[:, 1]] - X[F[:, 0]], X[F[:, 2]] - X[F[:, 0]])
    np.testing.assert_allclose(n.sum(axis=0), 0.0, atol=1e-9)
    assert np.linalg.norm(n, axis=1).sum() == pytest.approx(3136 + 288)
    assert _patch_error(tm, H) < 1e-9
    assert _patch_error(tm, None) > 0.1


def test_a_refine_mask_of_the_wrong_shape_is_refused_even_when_empty():
    """An all-False mask means "no refinement", but only once it is known to be over the grid."""
    from pipeline.data import Mesh
    from stages.physics.tetmesh import voxel_grid_shape, voxel_tet_mesh

    lo, hi = np.full(3, -12.0), np.full(3, 12.0)
    shape = voxel_grid_shape(lo, hi, 4.0)
    skin, bone = Mesh(*_box_surface(10.5)), Mesh(*_box_surface(2.5))
    args = (skin, {"bone": bone}, (np.zeros(3), np.eye(3)), lo, hi, 4.0)
    for wrong in (np.zeros((2, 2, 2), bool), np.ones((shape[0] + 1, *shape[1:]), bool)):
        with pytest.raises(ValueError, match="refine has shape"):
            voxel_tet_mesh(*args, wrong)
    empty, plain = voxel_tet_mesh(*args, np.zeros(shape, bool)), voxel_tet_mesh(*args)
    assert len(empty.hanging) == 0 and np.array_equal(empty.tets, plain.tets)


def test_a_refined_mesh_cut_at_the_mouth_stays_conforming_and_moves_rigidly_without_stress():
    """split_mouth on a refined mesh: a hanging node on the lower side hangs on the lower side's copies,
    so both sides still pass the patch test; the corotational solve of a rigid rotation, hanging nodes
    tied, is exact."""
    from scipy.spatial.transform import Rotation

    from stages.physics.fem import solve_corotational
    from stages.physics.tetmesh import boundary_faces, split_mouth

    tm = _half_refined_box()
    X = tm.nodes_mm
    zone = (np.abs(X[:, 2]) < 1e-9) & (X[:, 1] < 0)  # a cut on z = 0 through both halves and wholes
    upper = X[tm.tets, 2].mean(axis=1) > 0
    cut, origin = split_mouth(tm, zone, upper)
    np.testing.assert_array_equal(cut.nodes_mm, tm.nodes_mm[origin])
    assert len(cut.surface_tags["mouth_cut"]) > 0 and len(cut.hanging) > len(tm.hanging)
    on_lower, on_upper = set(cut.tets[~upper].ravel()), set(cut.tets[upper].ravel())
    for h, a, b in cut.hanging:  # a hanging node of one side only hangs on an edge of that side
        for side, other in ((on_lower, on_upper), (on_upper, on_lower)):
            if h in side and h not in other:
                assert a in side and b in side, (h, a, b)
    np.testing.assert_array_equal(
        cut.nodes_mm[cut.hanging[:, 0]], 0.5 * (cut.nodes_mm[cut.hanging[:, 1]] + cut.nodes_mm[cut.hanging[:, 2]])
    )
    assert len(boundary_faces(cut.tets, cut.hanging)) > len(boundary_faces(tm.tets, tm.hanging))  # opened
    assert _patch_error(cut, cut.hanging) < 1e-9
    z = cut.nodes_mm[:, 2]
    held = np.flatnonzero((z <= z.min() + 1e-9) | (z >= z.max() - 1e-9))
    R = Rotation.from_euler("x", 30, degrees=True).as_matrix()
    exact = cut.nodes_mm @ R.T - cut.nodes_mm
    co = solve_corotational(
        cut.nodes_mm, cut.tets, 0.003, 0.45, held, exact[held], tol_mm=1e-7, max_iterations=50, hanging=cut.hanging
    )
    assert np.abs(co.u_mm - exact).max() < 1e-4


def test_skin_points_outside_the_mesh_follow_its_skin_faces_and_stay_beyond_it():
    """locate(): a point outside the tet mesh takes the closest point of its skin faces, never of a bone
    face (which would tie the skin to the bone it lies over); a point beyond the mesh's box (skin
    outside the region of interest) gets no weight, so it stays like the crop it lies beyond."""
    from pipeline.data import Mesh, TetMesh
    from stages.physics.tetmesh import voxel_tet_mesh
    from stages.simulate.surgery import locate

    box = Mesh(*_box_surface(4.0))
    tm = voxel_tet_mesh(box, {}, (np.zeros(3), np.eye(3)), np.full(3, -4.0), np.full(3, 4.0), 2.0)
    z = tm.nodes_mm[:, 2]
    bone = np.flatnonzero(z <= z.min() + 1e-9)  # the bottom face lies on bone, the rest is skin
    skin = np.setdiff1d(np.flatnonzero(np.abs(tm.nodes_mm).max(axis=1) >= 4.0 - 1e-9), bone)
    tm = TetMesh(tm.nodes_mm, tm.tets, tm.region, {"skin": skin, "bone": bone, "crop": np.zeros(0, np.int64)})
    pts = np.array([[0.5, 0.5, 4.3], [0.5, 0.5, -4.3], [30.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    idx, w = locate(tm, pts, (np.zeros(3), np.eye(3)))
    at = np.einsum("pk,pkj->pj", w, tm.nodes_mm[idx])
    np.testing.assert_allclose(at[0], [0.5, 0.5, 4.0], atol=1e-9)  # above the top: onto the top face
    assert not np.isin(idx[1][w[1] > 0], bone).any()  # under the bone face: onto skin faces only
    assert np.all(w[2] == 0)  # 26 mm beyond the box (> one 2 mm element): no weight
    np.testing.assert_allclose(w[3].sum(), 1.0)  # inside: barycentric
    np.testing.assert_allclose(at[3], pts[3], atol=1e-9)


def test_skin_points_outside_the_mesh_take_a_fit_of_the_skin_nodes_that_does_not_depend_on_the_step():
    """_smooth_outside(): a point outside a voxel mesh's staircase takes a moving least-squares fit of the
    nearby skin nodes' displacements, not the closest step's face: a linear field comes out exactly (to
    the fit's regularisation) wherever the point lies over the steps, where the closest face is off by
    the field's change over the step; points near the mouth's cut keep the closest face (a fit there
    would mix the lips)."""
    from pipeline.data import Mesh, TetMesh
    from stages.physics.tetmesh import boundary_faces, voxel_tet_mesh
    from stages.simulate.surgery import _smooth_outside, locate

    c, s_ = np.cos(np.radians(30)), np.sin(np.radians(30))
    rot = np.array([[c, 0, s_], [0, 1, 0], [-s_, 0, c]])  # a box turned 30 degrees: its faces are stairs
    v, f = _box_surface(10.0)
    frame = (np.zeros(3), np.eye(3))
    tm = voxel_tet_mesh(Mesh(v @ rot.T, f), {}, frame, np.full(3, -16.0), np.full(3, 16.0), 2.0)
    faces_nodes = np.unique(boundary_faces(tm.tets))
    top = faces_nodes[(tm.nodes_mm[faces_nodes] @ rot[:, 2]) > 6.0]  # nodes on the top face's stairs
    cut = top[tm.nodes_mm[top, 1] > 6.0]  # a strip along one edge stands for the mouth's cut
    tags = {"skin": faces_nodes, "crop": np.zeros(0, np.int64), "mouth_cut": cut}
    tm = TetMesh(tm.nodes_mm, tm.tets, tm.region, tags)
    # points 1.8 mm above the true (turned) top face (a voxel kept by its centre sticks out up to 1.7 mm),
    # over the steps; the last one by the "mouth"
    local = np.array([[0, 0, 11.8], [1.3, -2.1, 11.8], [-3.7, 1.1, 11.8], [2.9, -4.6, 11.8], [0, 9, 11.8]])
    pts = local @ rot.T
    idx, w = locate(tm, pts, frame)
    assert np.all(w[:, 3] == 0)  # all outside the staircase: closest-face weights
    idx2, w2 = _smooth_outside(tm, pts, idx, w)
    np.testing.assert_allclose(w2.sum(axis=1), 1.0, atol=1e-12)  # constants exactly
    u = tm.nodes_mm @ np.array([[0.1, 0.0, 0.02], [-0.05, 0.03, 0.0], [0.08, 0.0, -0.04]])  # a linear field
    want = pts @ np.array([[0.1, 0.0, 0.02], [-0.05, 0.03, 0.0], [0.08, 0.0, -0.04]])
    err_fit = np.linalg.norm(np.einsum("pk,pkj->pj", w2, u[idx2]) - want, axis=1)
    err_face = np.linalg.norm(np.einsum("pk,pkj->pj", w, u[idx]) - want, axis=1)
    assert err_fit[:4].max() < 0.01 < err_face[:4].max(), (err_fit, err_face)
    # the point by the cut keeps its closest-face weights
    np.testing.assert_array_equal(idx2[4, :4], idx[4])
    np.testing.assert_array_equal(w2[4, :4], w[4])
    assert np.all(w2[4, 4:] == 0)
    # so does a point more than two elements from every skin node (over tissue the mesh left out)
    far = np.array([[0.0, 0.0, 17.5]]) @ rot.T
    idx_f, w_f = locate(tm, far, frame)
    idx_f2, w_f2 = _smooth_outside(tm, far, idx_f, w_f)
    np.testing.assert_array_equal(idx_f2, idx_f)
    np.testing.assert_array_equal(w_f2, w_f)


def test_tetwild_meshes_the_tissue_between_skin_and_bone_as_the_fem_needs_it():
    """fTetWild (the optional mesher) on a toy head: a sphere of skin around an off-centre sphere of bone.
    Its mesh has the bone as a cavity, no slivers (the optimisation is on), the nodes tagged skin / bone /
    crop, and it is a valid FE mesh: the bone translated by 1 mm with nothing else held moves the tissue
    rigidly with it (the exact answer, to CG's tolerance). The run takes ~1-2 s (in a child process)."""
    pytest.importorskip("pytetwild")
    from pipeline.data import Mesh
    from stages.physics.fem import solve_linear, stiffness_matrix, tet_quality, tet_volumes_mm3
    from stages.physics.tetmesh import classify_boundary, tetwild_tet_mesh

    def sphere(r: float, c: tuple[float, float, float], n: int) -> Mesh:
        import pyvista as pv

        s = pv.Sphere(radius=r, center=c, theta_resolution=n, phi_resolution=n).triangulate()
        return Mesh(np.asarray(s.points, float), s.faces.reshape(-1, 4)[:, 1:])

    skin, bone = sphere(30.0, (0, 0, 0), 40), sphere(15.0, (0, 0, -5), 24)
    frame, lo, hi = (np.zeros(3), np.eye(3)), np.full(3, -40.0), np.full(3, 40.0)
    tm = tetwild_tet_mesh(skin, {"mandible": bone}, frame, lo, hi, 6.0, skin_faces=1000, bone_faces=500)
    assert len(tm.tets) > 1000 and np.all(tet_volumes_mm3(tm.nodes_mm, tm.tets) > 0)
    assert tet_quality(tm.nodes_mm, tm.tets).min() > 0.1  # optimised: no slivers
    centroids = tm.nodes_mm[tm.tets].mean(axis=1)
    assert np.linalg.norm(centroids - (0, 0, -5), axis=1).min() > 14.0  # the bone is a cavity
    vol = tet_volumes_mm3(tm.nodes_mm, tm.tets).sum()
    shell = 4 / 3 * np.pi * (30.0**3 - 15.0**3)
    assert abs(vol - shell) < 0.03 * shell, (vol, shell)  # the tissue's volume, facetted spheres aside
    tm = classify_boundary(tm, skin, {"mandible": bone}, frame, lo, hi, 2.0)
    r_bone = np.linalg.norm(tm.nodes_mm[tm.surface_tags["bone"]] - (0, 0, -5), axis=1)
    r_skin = np.linalg.norm(tm.nodes_mm[tm.surface_tags["skin"]], axis=1)
    assert len(r_bone) > 100 and np.all(np.abs(r_bone - 15.0) < 1.0) and np.all(np.abs(r_skin - 30.0) < 1.0)
    assert len(tm.surface_tags["crop"]) == 0  # the box lies outside the head
    K = stiffness_matrix(tm.nodes_mm, tm.tets, 0.003, 0.45)
    t = np.array([0.0, 1.0, 0.0])
    bone_nodes = tm.surface_tags["bone"]
    res = solve_linear(K, bone_nodes, np.tile(t, (len(bone_nodes), 1)))
    np.testing.assert_allclose(res.u_mm, np.tile(t, (len(tm.nodes_mm), 1)), atol=1e-4)


def test_tissue_on_the_teeth_slides_along_them(model, tissue):
    """``fem.sliding: teeth``: the tissue on the teeth keeps only the teeth's normal motion (a penalty
    1000x the stiffest diagonal: the normal gap under 1e-2 of the move) and slides along them, not
    carried with them; the skin changes little (the lips rest on the teeth either way)."""
    from stages.physics.fem import solve_linear, stiffness_matrix
    from stages.simulate.surgery import FemParams, fem_boundary
    from stages.simulate.surgery_plan import resolve_plan, segment_labels

    labels = segment_labels(model)
    plan = resolve_plan(model, {"setback_mm": 6.0})
    bc = fem_boundary(model, tissue, plan, labels, FemParams(sliding="teeth"))
    assert bc.counts["sliding_nodes"] > 50 and len(bc.slide["slide_nodes"]) == bc.counts["sliding_nodes"]
    K = stiffness_matrix(tissue.nodes_mm, tissue.tets, 0.003, 0.45)
    u = solve_linear(K, bc.fixed, bc.u_fixed_mm, **bc.slide).u_mm
    nodes, n, target = bc.slide["slide_nodes"], bc.slide["slide_normals"], bc.slide["slide_u_mm"]
    gap = np.einsum("ij,ij->i", u[nodes] - target, n)
    assert np.abs(gap).max() < 1e-2 * np.linalg.norm(target, axis=1).max(), np.abs(gap).max()
    tangential = (u[nodes] - target) - gap[:, None] * n
    assert np.percentile(np.linalg.norm(tangential, axis=1), 90) > 0.2  # they slide
    held, *_ = _fem(model, tissue, {"setback_mm": 6.0})
    slid, info_s, *_ = _fem(model, tissue, {"setback_mm": 6.0}, {"sliding": "teeth"})
    assert info_s["post_inverted_tets"] == 0 and info_s["sliding_nodes"] == bc.counts["sliding_nodes"]
    assert np.linalg.norm(slid - held, axis=1).max() < 1.0


def test_gravity_sags_the_tissue_along_the_posture_change_in_proportion_to_its_compliance(model, tissue):
    """The FEM with gravity (``posture``, relative to the CT's supine capture): with no move, upright
    sags the face along the change of gravity (3.9 mm at most at E = 3 kPa, measured), half as far at twice
    the stiffness (linear elasticity), and not at all in the capture posture."""
    from stages.physics.loads import gravity_lps
    from stages.simulate.surgery import FemParams, solve_fem
    from stages.simulate.surgery_plan import resolve_plan, segment_labels

    labels = segment_labels(model)
    plan = resolve_plan(model, {"setback_mm": 0.0})
    g = gravity_lps(model, "upright")
    x0 = model.skin.vertices_mm
    sag = {E: solve_fem(model, tissue, plan, labels, FemParams(youngs_kpa=E), g)[0] - x0 for E in (3.0, 6.0)}
    mean = sag[3.0].mean(axis=0)
    assert mean @ g / (np.linalg.norm(mean) * np.linalg.norm(g)) > 0.9  # along the change of gravity
    assert 1.0 < np.linalg.norm(sag[3.0], axis=1).max() < 10.0
    np.testing.assert_allclose(sag[6.0], sag[3.0] / 2, atol=1e-4)
    still = solve_fem(model, tissue, plan, labels, FemParams(), gravity_lps(model, "supine"))[0] - x0
    assert np.abs(still).max() < 1e-6  # the capture posture: no change of gravity


def test_the_auto_mesher_falls_back_to_voxels_when_tetwild_fails(model, monkeypatch):
    """``mesher: auto`` uses the voxel mesh when fTetWild fails (or times out), and says so; ``tetwild``
    alone stops with an error that names the stage."""
    import stages.simulate.surgery as surgery
    from pipeline.errors import StageError
    from stages.physics.tetmesh import TetMeshError

    def failing(*a, **k):
        raise TetMeshError("pytetwild took longer than 1 s")

    monkeypatch.setattr(surgery, "tetwild_tet_mesh", failing)
    tm = surgery.tissue_mesh(model, surgery.MeshParams(mesher="auto"))
    assert len(tm.tets) > 10_000 and len(tm.surface_tags["skin"]) > 0
    with pytest.raises(StageError, match="longer than 1 s"):
        surgery.tissue_mesh(model, surgery.MeshParams(mesher="tetwild"))


def test_polar_rotations_by_newton_equal_the_svd_ones():
    """The corotational FEM's rotations by Higham's Newton iteration equal the SVD's (to rounding) for
    strained rotations, and tets inverted (det F < 0) or degenerate (det F = 0) take the SVD's rotation:
    every one a proper rotation (det +1)."""
    from stages.physics.fem import _polar_rotations, _polar_rotations_svd

    rng = np.random.default_rng(3)
    Q, _ = np.linalg.qr(rng.standard_normal((2000, 3, 3)))
    Q[np.linalg.det(Q) < 0, :, 0] *= -1
    F = Q @ (np.eye(3) + 0.2 * rng.standard_normal((2000, 3, 3)))
    F[:20, :, 0] *= -1  # inverted
    F[20:30] = 0.0  # degenerate
    F[30:40, :, 2] = F[30:40, :, 1]  # flat
    R = _polar_rotations(F)
    np.testing.assert_allclose(R, _polar_rotations_svd(F), atol=1e-10)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-10)
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-10)
