"""The expression stage on the bundled phantom (configs/expression_smile.yaml) and its inverse.

Thresholds are in stages/report/targets.py (PHYSICS) with their sources.
"""

from __future__ import annotations

import csv
import json
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from stages.report.targets import PHYSICS
from tests.conftest import CONFIGS

pytestmark = pytest.mark.xdist_group("expression")


@pytest.fixture(scope="module")
def smile_run(tmp_path_factory: pytest.TempPathFactory, session_cache):
    from pipeline.config import load_run_file
    from pipeline.runner import StageCache, execute

    out = tmp_path_factory.mktemp("runs") / "smile"
    config = load_run_file(CONFIGS / "expression_smile.yaml", [f"output={out}"])
    return execute(config, cache=StageCache(session_cache))


@pytest.fixture(scope="module")
def model(smile_run):
    from stages.io.model_files import read_model

    return read_model(smile_run.output / "model")


def test_expression_folder_layout(smile_run):
    from PIL import Image

    from stages.io.meshes import read_mesh

    folder = smile_run.output / "simulation" / "expression-smile"
    doc = json.loads((folder / "expression.json").read_text())
    n = doc["frames"]
    assert n == 61  # 2 s at 30 fps, both ends
    pvd = ET.parse(folder / "frames.pvd").getroot()
    sets = pvd.findall("./Collection/DataSet")
    assert len(sets) == n
    assert float(sets[-1].get("timestep")) == pytest.approx(2.0)
    assert all((folder / s.get("file")).is_file() for s in sets)
    final = read_mesh(folder / "final_skin.vtp")
    assert "displacement_mm" in final.point_arrays
    assert final.point_arrays["displacement_mm"].shape == (final.n_vertices, 3)
    with open(folder / "landmarks.csv") as fh:
        rows = list(csv.DictReader(fh))
    names = {r["name"] for r in rows}
    assert {"Ch_L", "Ch_R", "Ls", "Li"} <= names and len(rows) == len(names) * n
    gif = Image.open(folder / "png" / "expression.gif")
    assert gif.n_frames == n
    first = np.asarray(Image.open(folder / "png" / "frame_0000.png").convert("L"), float)
    last = np.asarray(Image.open(folder / "png" / f"frame_{n - 1:04d}.png").convert("L"), float)
    assert first.std() > 10  # a face, not a blank image
    assert np.abs(first - last).mean() > 0.1  # and it moved
    assert (folder / "before_after.png").is_file()
    run = json.loads((smile_run.output / "run.json").read_text())
    assert [s["stage"] for s in run["stages"]][-2:] == ["simulate_expression", "write_expression"]


def test_skin_folds_are_counted_and_placed(smile_run):
    """``skin_folded`` in expression.json: a smile creases the skin at the mouth corners only, a few
    faces turned over (24 of 10 000 measured on this model), under the warning's 1 %;
    and the count itself on a square whose corner is pushed through the other triangle's side."""
    from stages.mesh.geometry import folded_faces
    from stages.simulate.expression import FOLDED_WARN_FRACTION

    doc = json.loads((smile_run.output / "simulation" / "expression-smile" / "expression.json").read_text())
    f = doc["skin_folded"]
    assert 0 < f["max_faces"] <= FOLDED_WARN_FRACTION * f["of_faces"], f
    assert {"Ch_L", "Ch_R"} & set(f["near_landmarks"][:2]), f
    square = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    pushed = square.copy()
    pushed[3] = [1.5, -0.5, 0.0]  # past the diagonal: the second face turns over, the first does not
    assert folded_faces(faces, square, pushed).tolist() == [False, True]
    assert not folded_faces(faces, square, square + [0, 0, 5]).any()  # a translation folds nothing


def test_smile_moves_the_mouth_corners_up_back_and_out(smile_run):
    doc = json.loads((smile_run.output / "simulation" / "expression-smile" / "expression.json").read_text())
    d = {k: np.array(v) for k, v in doc["landmark_displacement_mm"].items()}
    lo, hi = PHYSICS.smile_corner_mm
    m = PHYSICS.smile_component_min_mm
    for side, out_sign in (("Ch_L", 1.0), ("Ch_R", -1.0)):
        v = d[side]
        assert lo <= np.linalg.norm(v) <= hi, f"{side} moved {v}"
        assert v[2] > m, f"{side} not up: {v}"  # head frame ~ LPS here: +z up
        assert v[1] > m, f"{side} not back: {v}"  # +y posterior
        assert out_sign * v[0] > m, f"{side} not outward: {v}"
    mirrored_r = d["Ch_R"] * np.array([-1.0, 1.0, 1.0])
    assert np.linalg.norm(d["Ch_L"] - mirrored_r) < PHYSICS.smile_left_right_mm
    # the eyes and the forehead barely move in a smile; the cheeks do
    assert np.linalg.norm(d["G'"]) < 0.5


def test_jaw_opening_parts_the_lips(model):
    from stages.simulate.expression import simulate_expression

    tr = simulate_expression(model, {"jaw": {"opening_deg": 20.0}, "duration_s": 0.6, "fps": 10})
    ls, li = tr.landmark_track_mm("Ls"), tr.landmark_track_mm("Li")
    gap0, gap1 = np.linalg.norm(ls[0] - li[0]), np.linalg.norm(ls[-1] - li[-1])
    assert gap1 - gap0 > PHYSICS.jaw_lip_parting_mm
    assert tr.info["network"]["mouth_opened_vertices"] > 0
    # the chin follows the mandible down and back
    pog = tr.landmark_track_mm("Pog'")
    assert pog[-1][2] < pog[0][2] - 10 and pog[-1][1] > pog[0][1] + 10


def test_bad_expression_names_are_clear_errors(model):
    from pipeline.errors import ConfigError
    from stages.simulate.expression import resolve_contractions

    with pytest.raises(ConfigError, match="no muscle 'zygomatic'"):
        resolve_contractions(model, {"contractions": {"zygomatic": 0.5}})
    c, _ = resolve_contractions(model, {"action_units": {"AU12": 0.7}, "contractions": {"risorius_L": 0.2}})
    assert c["zygomaticus_major_L"] == c["zygomaticus_major_R"] == 0.7 and c["risorius_L"] == 0.2


def test_inverse_recovers_synthetic_contractions(model):
    """Random contractions and a jaw opening, observed at the skin landmarks and at markers on a 5 mm
    grid over each muscle's insertion (as a motion-capture marker set).

    Noise-free (8 muscles), the estimate is exact: the forward model and its Jacobian are right. With
    σ = 0.5 mm noise, landmarks within 1 mm RMS and every contraction within three of its
    reported standard errors; contractions within 0.05 RMS for 8 muscles (170 points), within 0.1
    for all 29 (409 points), where muscles sharing an insertion trade off within their errors.
    """
    from stages.physics.build import build_network
    from stages.simulate.estimate import estimate_contractions

    rng = np.random.default_rng(3)
    sim = build_network(model, jaw_moves=True)
    few = [
        "zygomaticus_major_L", "zygomaticus_major_R", "depressor_anguli_oris_L", "depressor_anguli_oris_R",
        "frontalis_L", "frontalis_R", "orbicularis_oris", "mentalis_L",
    ]  # fmt: skip
    every = [m.name for m in model.muscles]
    for sigma, muscles, rms_max in (
        (0.0, few, PHYSICS.inverse_exact_contraction_rms),
        (0.5, few, PHYSICS.inverse_contraction_rms),
        (0.5, every, PHYSICS.inverse_all_muscles_contraction_rms),
    ):
        truth = rng.uniform(0.0, 0.8, len(muscles))
        jaw_true = float(rng.uniform(0.0, 6.0))
        targets_true = synthetic_targets(model, dict(zip(muscles, truth, strict=True)), jaw_true, muscles)
        lm = [k for k in targets_true if not k.startswith("vertex:")]
        observed = {k: v + rng.normal(0.0, sigma, 3) for k, v in targets_true.items()}
        res = estimate_contractions(model, observed, muscles=muscles, jaw=["opening_deg"])
        est = np.array([res.contractions[m] for m in muscles])
        err_c = np.abs(est - truth)
        rms = float(np.sqrt(np.mean(err_c**2)))
        fitted = np.array([res.fitted_skin_mm[sim.skin_node(model.landmarks[k].vertex)] for k in lm])
        lm_rms = float(np.sqrt(np.mean(np.sum((fitted - np.array([targets_true[k] for k in lm])) ** 2, axis=1))))
        assert rms < rms_max, f"C_r RMS error {rms:.4f} ({len(muscles)} muscles, σ = {sigma} mm)"
        if sigma == 0.0:
            assert abs(res.jaw["opening_deg"] - jaw_true) < 0.2
            assert lm_rms < 0.05
        else:
            assert lm_rms < PHYSICS.inverse_landmark_rms_mm, f"landmark RMS {lm_rms:.2f} mm"
            se = np.array([res.std_error[m] for m in muscles])
            assert np.all(err_c < 3 * se + 0.02), f"errors {err_c.round(3)} vs standard errors {se.round(3)}"


def synthetic_targets(
    model, contractions: dict[str, float], jaw_deg: float, muscles: list[str]
) -> dict[str, np.ndarray]:
    """Exact positions of the skin landmarks and of markers around the insertions, at an expression."""
    from stages.physics.build import build_network, restrict_to_active
    from stages.simulate.estimate import Forward, _observation_nodes

    names = marker_names(model, muscles)
    sim = build_network(model, jaw_moves=True)
    nodes, _ = _observation_nodes(model, sim, names)
    net, node_map = restrict_to_active(sim, sim.network.x0_mm, muscles, ("mandible", "teeth_lower"), 30.0)
    fw = Forward(model, sim, net, node_map, muscles, ["opening_deg"], nodes)
    x = fw.solve(np.r_[[contractions[m] for m in muscles], jaw_deg])
    return {n: x[i] for i, n in enumerate(names)}


def marker_names(model, muscles: list[str]) -> list[str]:
    """The skin landmarks plus markers on a 5 × 5 grid, 5 mm apart (head x, z), on each muscle's insertion."""
    v = model.skin.vertices_mm
    markers: set[int] = set()
    for mu in model.muscles:
        if mu.name not in muscles:
            continue
        c = v[list(mu.insertion_vertices)].mean(axis=0)
        for off in ((a, 0, b) for a in (-10, -5, 0, 5, 10) for b in (-10, -5, 0, 5, 10)):
            markers.add(int(np.argmin(np.linalg.norm(v - (c + np.array(off)), axis=1))))
    lms = [k for k, lm in model.landmarks.items() if lm.mesh == "skin"]
    return sorted(lms + [f"vertex:{i}" for i in sorted(markers)])


def test_estimate_command_line(smile_run, tmp_path, capsys):
    """``headmodel estimate MODEL TARGETS``: the smile's own landmarks give back a contracted zygomaticus."""
    from pipeline.cli import main

    with open(smile_run.output / "simulation" / "expression-smile" / "landmarks.csv") as fh:
        rows = list(csv.DictReader(fh))
    last = max(int(r["frame"]) for r in rows)
    targets = tmp_path / "targets.csv"
    with open(targets, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["name", "x_mm", "y_mm", "z_mm"])
        for r in rows:
            if int(r["frame"]) == last:
                w.writerow([r["name"], r["x_mm"], r["y_mm"], r["z_mm"]])
    before = targets.read_bytes()
    out = tmp_path / "est"
    rc = main(["estimate", str(smile_run.output / "model"), str(targets), "-o", str(out), "--name", "smile",
               "--muscles", "zygomaticus_major_L,zygomaticus_major_R", "--jaw", ""])  # fmt: skip
    assert rc == 0
    assert targets.read_bytes() == before  # inputs are never modified
    doc = json.loads((out / "estimate-smile" / "estimate.json").read_text())
    assert doc["contractions"]["zygomaticus_major_L"] > 0.4 and doc["contractions"]["zygomaticus_major_R"] > 0.4
    assert (out / "estimate-smile" / "fitted_skin.vtp").is_file()
    assert not any(p.name.startswith(".") for p in out.iterdir())  # no staging folder left behind
    bad = tmp_path / "bad.csv"
    bad.write_text("label,a,b\nCh_L,1,2\n")
    rc = main(["estimate", str(smile_run.output / "model"), str(bad), "-o", str(out)])
    assert rc != 0
    assert "bad.csv" in capsys.readouterr().err
    bad.write_text("name,x_mm,y_mm,z_mm\nNose_tip,1,2,3\n")
    rc = main(["estimate", str(smile_run.output / "model"), str(bad), "-o", str(out)])
    err = capsys.readouterr().err
    assert rc != 0 and "bad.csv" in err and "Nose_tip" in err and "Prn" in err


def test_inverse_from_frontal_photo_points(model):
    """2D targets: the synthetic expression's points seen by a frontal pinhole camera (600 mm away,
    focal 3000 px, image 2000 × 2000) give the contractions back, noise-free."""
    from stages.simulate.estimate import Camera, estimate_contractions

    muscles = ["zygomaticus_major_L", "zygomaticus_major_R", "depressor_anguli_oris_L", "depressor_anguli_oris_R"]
    truth = np.array([0.6, 0.3, 0.2, 0.5])
    targets = synthetic_targets(model, dict(zip(muscles, truth, strict=True)), 0.0, muscles)
    cam = Camera((0.0, -700.0, -20.0), (0.0, 0.0, -20.0), 3000.0, (1000.0, 1000.0))
    names = sorted(targets)
    px = cam.project(np.array([targets[n] for n in names]))
    assert np.all((px > 0) & (px < 2000))
    res = estimate_contractions(model, dict(zip(names, px, strict=True)), camera=cam, muscles=muscles, jaw=[])
    est = np.array([res.contractions[m] for m in muscles])
    assert res.units == "px"
    assert np.sqrt(np.mean((est - truth) ** 2)) < 0.02


def test_expression_renders_are_in_the_head_frame(model, tmp_path):
    """A model turned 25° in its scanner frame (a tilted CT) renders the same upright pictures: the
    frames are drawn in the head frame, as the model's renders are."""
    import dataclasses

    from PIL import Image
    from scipy.spatial.transform import Rotation

    from pipeline.data import Trajectory
    from stages.io.simulation_files import WriteExpressionParams, write_expression

    Q = Rotation.from_euler("xz", [25, -15], degrees=True).as_matrix()
    t = np.array([12.0, -30.0, 7.0])
    f = model.frame
    turned = dataclasses.replace(
        model,
        frame={
            **f,
            "origin_mm": list(Q @ np.asarray(f["origin_mm"]) + t),
            **{k: list(Q @ np.asarray(f[k])) for k in "xyz"},
        },
    )
    rest = model.skin.vertices_mm
    smile = rest + np.where(rest[:, 2:3] > rest[:, 2].mean(), 0.0, 2.0) * np.array([0.0, 0.0, 1.0])
    images = []
    for m, frames in ((model, np.stack([rest, smile])), (turned, np.stack([rest, smile]) @ Q.T + t)):
        mo = Trajectory("check", np.array([0.0, 1.0]), frames, model.skin.faces, np.arange(len(rest)))
        out = tmp_path / str(len(images))
        out.mkdir()
        write_expression(mo, m, params=WriteExpressionParams(frames=False, size_px=200), out_dir=out)
        images.append(np.asarray(Image.open(out / "simulation" / "expression-check" / "before_after.png"), float))
    assert images[0].shape == images[1].shape
    assert np.abs(images[0] - images[1]).mean() < 1.0  # grey levels: rasterisation of rounded coordinates


def test_a_preset_on_a_model_without_its_muscles(model, caplog):
    """A model of part of the head (a brain-only CT) lacks the face's muscles: a preset with none of its
    muscles is refused, one with some of them runs those and says which are missing."""
    import dataclasses
    import logging

    from pipeline.errors import ConfigError
    from stages.simulate.expression import resolve_contractions

    upper = dataclasses.replace(model, muscles=[m for m in model.muscles if m.name.startswith("frontalis")])
    with pytest.raises(ConfigError, match="none of the muscles of 'smile'"):
        resolve_contractions(upper, {"preset": "smile"})
    with caplog.at_level(logging.WARNING, logger="headmodel"):
        c, _ = resolve_contractions(upper, {"preset": "sadness"})
    assert set(c) == {"frontalis_L", "frontalis_R"}
    assert "sadness without corrugator_supercilii, depressor_anguli_oris, mentalis" in caplog.text
