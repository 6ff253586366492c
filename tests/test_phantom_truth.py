"""The phantom's ground truth and simulated modalities agree with each other."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from sample_volumes.phantom import make_phantom, write_phantom
from sample_volumes.presets import preset_params
from stages.io.meshes import read_mesh
from stages.mesh.distance import point_to_surface_mm
from stages.model.landmarks import RULES
from stages.report.targets import LANDMARK_CORNER_MM, LANDMARK_ON_SURFACE_MM

PIXEL_MM = 2.0


@pytest.fixture(scope="module")
def phantom_dir(tmp_path_factory: pytest.TempPathFactory):
    ph = make_phantom(preset_params("normal", pixel_mm=PIXEL_MM, slice_mm=PIXEL_MM))
    out = write_phantom(ph, tmp_path_factory.mktemp("phantom") / "normal")
    return ph, out


def _landmarks(path: Path) -> dict[str, np.ndarray]:
    with open(path) as f:
        return {r["name"]: np.array([float(r["x_mm"]), float(r["y_mm"]), float(r["z_mm"])]) for r in csv.DictReader(f)}


@pytest.mark.xdist_group("normal")  # one worker builds the folder for all (and the normal anatomy's cases)
def test_at_least_40_named_landmarks_lie_on_their_surfaces(phantom_dir) -> None:
    ph, out = phantom_dir
    lms = _landmarks(out / "truth" / "landmarks.csv")
    assert len(lms) >= 40
    assert json.loads((out / "phantom.json").read_text())["truth"]["missing_landmarks"] == {}
    meshes: dict[str, object] = {}
    for name, p in lms.items():
        rule = RULES[name]
        if not rule.on_surface:
            continue
        assert abs(ph.anatomy.parts[rule.part](p[None])[0]) < 1e-3, name  # exactly on the SDF surface
        mesh = meshes.setdefault(rule.part, read_mesh(out / "truth" / f"{rule.part}.vtp"))
        assert point_to_surface_mm(p[None], mesh)[0] < LANDMARK_ON_SURFACE_MM, name  # and on the exported mesh
    # bilateral landmarks of the symmetric phantom are mirror images
    for name, p in lms.items():
        if name.endswith("_L"):
            q = lms[name[:-2] + "_R"]
            tol = LANDMARK_CORNER_MM if RULES[name].kind == "corner" else 0.05
            np.testing.assert_allclose([p[0], p[1], p[2]], [-q[0], q[1], q[2]], atol=tol, err_msg=name)
    # soft-tissue landmarks are anterior to (or below) their bony counterparts
    for bone, soft in (("N", "N'"), ("Pog", "Pog'"), ("B", "B'")):
        assert lms[soft][1] < lms[bone][1] - 3, (bone, soft)


@pytest.mark.xdist_group("normal")  # one worker builds the folder for all (and the normal anatomy's cases)
def test_head_frame_is_the_frankfort_frame(phantom_dir) -> None:
    _, out = phantom_dir
    fr = json.loads((out / "truth" / "head_frame.json").read_text())
    np.testing.assert_allclose(fr["origin_mm"], [0, 0, 0], atol=0.05)
    np.testing.assert_allclose(fr["x"], [1, 0, 0], atol=1e-3)
    np.testing.assert_allclose(fr["z"], [0, 0, 1], atol=0.03)  # orbitale sits within 1 mm of z = 0


@pytest.mark.xdist_group("normal")  # one worker builds the folder for all (and the normal anatomy's cases)
def test_label_map_agrees_with_the_exact_solids(phantom_dir) -> None:
    ph, _ = phantom_dir
    lab = ph.raster.labels_zyx
    g = ph.raster.grid
    rng = np.random.default_rng(0)
    idx = rng.integers(0, lab.size, 60000)
    zz, rem = np.divmod(idx, lab.shape[1] * lab.shape[2])
    yy, xx = np.divmod(rem, lab.shape[2])
    p = np.asarray(g.origin_mm) + np.stack([xx, yy, zz], 1) * np.asarray(g.spacing_mm)
    lv = lab.ravel()[idx]
    for part, value in (("cranium", 2), ("maxilla", 3), ("mandible", 4), ("teeth_upper", 5), ("teeth_lower", 6)):
        d = ph.anatomy.parts[part](p)
        assert np.all(d[lv == value] < 0), part  # a voxel labelled with a part has its centre inside it
        assert np.all(lv[d < 0] == value), part  # bony parts are disjoint: inside means labelled so
    d = ph.anatomy.parts["skin"](p)
    assert np.all((lv > 0) == (d < 0))


@pytest.mark.xdist_group("normal")  # one worker builds the folder for all (and the normal anatomy's cases)
def test_mandible_and_cranium_do_not_overlap_and_the_joint_gap_is_visible(phantom_dir) -> None:
    ph, out = phantom_dir
    mand = read_mesh(out / "truth" / "mandible.vtp")
    # exact within 10 mm (beyond a part's box the SDF returns a lower bound)
    d = ph.anatomy.parts["cranium"].eval_bounded(mand.vertices_mm, 10.0)
    assert d.min() > 1.0, d.min()  # the 2 mm joint gap, less the surface sampling
    assert d.min() < 3.0  # and the condyles do sit in the fossae
    # teeth in occlusion: the arches come within a millimetre of each other
    lower = read_mesh(out / "truth" / "teeth_lower.vtp")
    assert ph.anatomy.parts["teeth_upper"].eval_bounded(lower.vertices_mm, 10.0).min() < 1.0


@pytest.mark.xdist_group("normal")  # one worker builds the folder for all (and the normal anatomy's cases)
def test_hu_statistics_per_label_match_the_specification(phantom_dir) -> None:
    from scipy.ndimage import binary_erosion

    from sample_volumes.raster import HU, _hu_at

    ph, _ = phantom_dir
    # the tissue model itself, at points (no partial volume): exactly the specified values
    an = ph.anatomy
    rng = np.random.default_rng(1)
    pts = rng.uniform([-80, -120, -100], [80, 110, 130], (200000, 3))
    d = {k: v(pts) for k, v in an.parts.items()}
    h = _hu_at(d, an.shape.cortical_mm, HU())
    cran = h[d["cranium"] < 0]
    assert set(np.unique(cran)) == {HU().cancellous, HU().cortical_cranium}
    assert HU().cortical_cranium >= 1200 and 300 <= HU().cancellous <= 400 and HU().enamel >= 2000
    assert np.all(h[d["teeth_upper"] < 0] == HU().enamel)
    # the CT voxels: noise around the tissue values, partial volume at boundaries
    hu, lab = ph.ct_hu_zyx.astype(float), ph.raster.labels_zyx

    def interior(v: int) -> np.ndarray:
        return hu[binary_erosion(lab == v, iterations=1)]

    air = hu[binary_erosion(lab == 0, iterations=2)]
    assert abs(np.median(air) + 1000) < 10 and 10 < air.std() < 20  # noise sigma 15 HU
    assert abs(np.median(interior(1)) - 40) < 15  # soft tissue (fat layer is only near the skin)
    assert np.median(interior(7)) < -900  # air cavities
    c = hu[lab == 2]
    assert 300 < np.median(c) < 1400 and np.percentile(c, 99) > 1100  # diploe and (partial-volumed) cortex
    assert np.median(hu[lab == 5]) >= 1500  # enamel crowns (small: partial volume at 2 mm)


@pytest.mark.xdist_group("normal")  # one worker builds the folder for all (and the normal anatomy's cases)
def test_phantom_writes_the_xray_run_file_and_landmark_files(phantom_dir) -> None:
    """``headmodel phantom OUT`` leaves a ready run file for the X-ray route that plans."""
    from pipeline.config import load_run_file
    from pipeline.planner import make_plan
    from stages.io.ceph_files import read_image_points

    _, out = phantom_dir
    plan = make_plan(load_run_file(out / "run_xray.yaml"))
    assert plan.route.name == "ceph_photo" and plan.accuracy_class == "medium"
    lat = read_image_points(out / "ceph" / "lateral_landmarks.csv")
    isbi = read_image_points(out / "ceph" / "lateral_isbi.txt")
    side = json.loads((out / "ceph" / "lateral.json").read_text())["landmarks_px"]
    assert isbi.format == "ISBI 2015" and len(isbi.points_px) == 19
    for n, (c, r) in isbi.points_px.items():  # the ISBI file holds whole pixels
        assert abs(c - side[n][0]) <= 0.5 and abs(r - side[n][1]) <= 0.5, n
    assert {"S", "N", "Prn", "Pog'"} <= set(lat.points_px) and "V'" not in lat.points_px  # V' is above the film
    pa = read_image_points(out / "ceph" / "pa_landmarks.csv")
    assert "S" not in pa.points_px and {"Or_L", "Or_R", "Go_L", "Go_R"} <= set(pa.points_px)


@pytest.mark.xdist_group("normal")  # one worker builds the folder for all (and the normal anatomy's cases)
def test_phantom_writes_the_photo_run_file_and_point_files(phantom_dir) -> None:
    """``headmodel phantom OUT`` leaves a ready run file for the photo route that plans,
    with the camera distances of its photos (to the eye corners' plane, to the midline)."""
    from pipeline.config import load_run_file
    from pipeline.planner import make_plan
    from stages.photo.features import FRONTAL_NAMES

    _, out = phantom_dir
    cfg = load_run_file(out / "run_photos.yaml")
    plan = make_plan(cfg)
    assert plan.route.name == "photos" and plan.accuracy_class == "low"
    assert [s.stage for s in plan.steps][:3] == ["read_frontal_photo", "read_profile_photo", "fit_photo_model"]
    head = _landmarks(out / "truth" / "landmarks_head_frame.csv")
    eyes_y = np.mean([head[n][1] for n in ("En_R", "En_L", "Ex_R", "Ex_L")])
    assert abs(cfg.stages.read_frontal_photo.scale.camera_distance_mm - (eyes_y + 1000.0)) < 0.1
    assert cfg.stages.read_profile_photo.scale.camera_distance_mm == 1000.0
    rows = (out / "photos" / "frontal_points.csv").read_text().splitlines()
    assert rows[0] == "name,x_px,y_px" and [r.split(",")[0] for r in rows[1:]] == list(FRONTAL_NAMES)


@pytest.mark.xdist_group("normal")  # one worker builds the folder for all (and the normal anatomy's cases)
def test_phantom_writes_the_scan_and_all_inputs_run_files(phantom_dir) -> None:
    """``run_scan.yaml`` plans the scan + ceph route; ``run_all.yaml`` (every input) the CT route, with
    every other route possible (the fallbacks)."""
    from pipeline.config import load_run_file
    from pipeline.planner import make_plan

    _, out = phantom_dir
    plan = make_plan(load_run_file(out / "run_scan.yaml"))
    assert plan.route.name == "scan_ceph" and plan.accuracy_class == "medium-high"
    assert [s.stage for s in plan.steps][:4] == ["read_scan", "read_cephalograms", "cephalometry", "fit_scan_ceph"]
    plan = make_plan(load_run_file(out / "run_all.yaml"))
    rows = {r.route.name: r.status for r in plan.table}
    assert plan.route.name == "ct" and set(rows.values()) == {"CHOSEN", "possible"}, rows
    pose = json.loads((out / "scan" / "scan.pose.json").read_text())
    assert pose["units"] == "mm" and np.allclose(np.linalg.det(np.array(pose["R_head_to_scanner"])), 1.0)


@pytest.mark.xdist_group("normal")  # one worker builds the folder for all (and the normal anatomy's cases)
def test_ceph_landmarks_are_the_projections_of_the_3d_landmarks(phantom_dir) -> None:
    from PIL import Image

    from sample_volumes.ceph import CephGeometry, project_points

    _, out = phantom_dir
    head = _landmarks(out / "truth" / "landmarks_head_frame.csv")
    skin = read_mesh(out / "truth" / "skin.vtp")
    for view in ("lateral", "pa"):
        side = json.loads((out / "ceph" / f"{view}.json").read_text())
        g = side["geometry"]
        geom = CephGeometry(
            **{
                k: (tuple(v) if isinstance(v, list) else v)
                for k, v in g.items()
                if k in CephGeometry.__dataclass_fields__
            }
        )
        names = list(side["landmarks_px"])
        px = project_points(geom, np.array([head[n] for n in names]))
        # the CSV keeps 0.1 µm: re-projection agrees to a thousandth of a pixel
        np.testing.assert_allclose(px, np.array([side["landmarks_px"][n] for n in names]), atol=1e-3)
        img = np.array(Image.open(out / "ceph" / f"{view}.png")).astype(float)
        assert img.dtype == np.float64 and img.max() > 10000  # 16-bit, bone bright
        # the skin's projection falls inside the head's shadow, and the corner is empty
        in_fov = skin.vertices_mm[:, 2] > -135  # the CT (the DRR's source) stops at z = -140
        head_px = project_points(geom, skin.vertices_mm[in_fov][::20])
        inside = (
            (head_px[:, 0] >= 0)
            & (head_px[:, 0] < img.shape[1] - 1)
            & (head_px[:, 1] >= 0)
            & (head_px[:, 1] < img.shape[0] - 1)
        )
        vals = img[np.rint(head_px[inside, 1]).astype(int), np.rint(head_px[inside, 0]).astype(int)]
        assert np.mean(vals > 50) > 0.97, view
        assert img[:10, :10].max() < 0.02 * img.max()  # only the CT noise of air along the ray


@pytest.mark.xdist_group("normal")  # one worker builds the folder for all (and the normal anatomy's cases)
def test_photo_points_lie_on_the_face_and_the_camera_model_matches_vtk(phantom_dir) -> None:
    from PIL import Image

    from sample_volumes.photos import BACKGROUND_RGB, Camera

    _ph, out = phantom_dir
    for view, n_expected in (("frontal", 63), ("profile", 11)):
        side = json.loads((out / "photos" / f"{view}.json").read_text())
        pts = np.array(list(side["points_px"].values()))
        assert len(pts) == n_expected
        img = np.array(Image.open(out / "photos" / f"{view}.png")).astype(int)
        bg = np.rint(np.array(BACKGROUND_RGB) * 255).astype(int)
        face = np.any(np.abs(img - bg) > 2, axis=2)
        r, c = np.rint(pts[:, 1]).astype(int), np.rint(pts[:, 0]).astype(int)
        # silhouette points may sit on the last face pixel: look one pixel around
        near = [face[max(0, i - 1) : i + 2, max(0, j - 1) : j + 2].any() for i, j in zip(r, c, strict=True)]
        assert all(near), view
        if view == "frontal":
            mouth = np.array([v for k, v in side["points_px"].items() if k.startswith("mouth_")])
            red = (img[..., 0] - img[..., 1]) > 45
            hits = [red[int(y) - 3 : int(y) + 4, int(x) - 3 : int(x) + 4].any() for x, y in mouth]
            assert np.mean(hits) > 0.8
    # our pinhole model is VTK's camera
    cam = Camera.frontal()
    _check_vtk_projection(cam, np.array([[0, -110, -14.0], [30, -80, 16], [-40, -60, -60]]))


def _check_vtk_projection(cam, pts: np.ndarray) -> None:
    from vtkmodules.vtkRenderingCore import vtkRenderer, vtkRenderWindow

    ren = vtkRenderer()
    win = vtkRenderWindow()
    win.SetOffScreenRendering(True)
    win.SetSize(cam.width_px, cam.height_px)
    win.AddRenderer(ren)
    c = ren.GetActiveCamera()
    c.SetPosition(*cam.position_mm)
    c.SetFocalPoint(*cam.target_mm)
    c.SetViewUp(*cam.up)
    c.SetViewAngle(cam.view_angle_deg)
    ours = cam.project(pts)
    for p, q in zip(pts, ours, strict=True):
        ren.SetWorldPoint(*p, 1.0)
        ren.WorldToDisplay()
        x, y, _ = ren.GetDisplayPoint()
        assert abs(x - q[0]) < 0.6 and abs((cam.height_px - y) - q[1]) < 0.6


@pytest.mark.xdist_group("normal")  # one worker builds the folder for all (and the normal anatomy's cases)
def test_surface_scan_has_noise_holes_colour_and_a_known_pose(phantom_dir) -> None:
    from stages.mesh.topology import mesh_report

    _ph, out = phantom_dir
    scan = read_mesh(out / "scan" / "scan.ply")
    pose = json.loads((out / "scan" / "scan.pose.json").read_text())
    assert "RGB" in scan.point_arrays or "rgb" in scan.point_arrays
    R, t = np.array(pose["R_head_to_scanner"]), np.array(pose["t_mm"])
    head = (scan.vertices_mm - t) @ R  # undo the pose
    d = point_to_surface_mm(head[::5], read_mesh(out / "truth" / "skin.vtp"))
    rms = float(np.sqrt(np.mean(d**2)))
    assert 0.2 < rms < 0.45, rms  # sigma 0.3 mm noise (+ decimation)
    rep = mesh_report(scan)
    assert rep.boundary_edges > 100  # holes and the cut neck
    assert head[:, 2].min() > pose["params"]["neck_cut_z_mm"] - 3


@pytest.mark.xdist_group("normal")  # one worker builds the folder for all (and the normal anatomy's cases)
def test_renders_look_like_images(phantom_dir) -> None:
    from PIL import Image

    from sample_volumes.renders import render_phantom_folder

    _, out = phantom_dir
    files = render_phantom_folder(out)
    assert {f.stem for f in files} >= {
        "ct_midsagittal",
        "skull_parts_left",
        "ceph_lateral",
        "ceph_pa",
        "photos_frontal",
        "photos_profile",
    }
    for f in files:
        a = np.array(Image.open(f).convert("L")).astype(float)
        assert a.std() > 10, f


@pytest.mark.parametrize(
    "preset,check",
    [
        ("prognathic", "pog_forward"),
        ("asymmetric", "chin_left"),
        ("thick-slices", "spacing"),
        ("metal", "metal"),
        ("rotated", "pose"),
    ],
)
def test_presets_do_what_they_say(preset: str, check: str, tmp_path: Path) -> None:
    from sample_volumes.anatomy import build_anatomy
    from sample_volumes.truth_landmarks import phantom_landmarks

    params = preset_params(preset, pixel_mm=3.0, slice_mm=preset_params(preset).slice_mm if check == "spacing" else 3.0)
    if check in ("pog_forward", "chin_left"):
        base, _ = phantom_landmarks(build_anatomy(preset_params("normal").anatomy_shape()))
        var, _ = phantom_landmarks(build_anatomy(params.anatomy_shape()))
        d = np.subtract(var["Pog"].position_mm, base["Pog"].position_mm)
        dc = np.subtract(var["Co_L"].position_mm, base["Co_L"].position_mm)
        assert np.linalg.norm(dc) < 0.5  # the condyles stay in their fossae
        if check == "pog_forward":
            assert 6.0 < -d[1] < 8.0  # 7 mm forward (-y)
        else:
            assert 3.5 < d[0] < 4.5  # 4 mm to the left (+x)
        return
    ph = make_phantom(params)
    if check == "spacing":
        write_phantom(ph, tmp_path / "p", truth=False, modalities=False)
        r = sitk.ImageSeriesReader()
        r.SetFileNames(r.GetGDCMSeriesFileNames(str(tmp_path / "p" / "ct")))
        img = r.Execute()
        np.testing.assert_allclose(img.GetSpacing(), (3.0, 3.0, 5.0), rtol=1e-5)
    elif check == "metal":
        assert (ph.raster.labels_zyx == 8).sum() > 0 and ph.ct_hu_zyx.max() >= 3000
        # streaks: soft tissue near the metal varies far beyond the noise
        soft = ph.ct_hu_zyx[(ph.raster.labels_zyx == 1)]
        assert soft.max() > 300
    elif check == "pose":
        lab = ph.raster.labels_zyx
        base = make_phantom(preset_params("normal", pixel_mm=3.0, slice_mm=3.0)).raster.labels_zyx
        assert (lab != base).mean() > 0.005  # the head is turned in the scanner
        assert abs(int((lab == 4).sum()) - int((base == 4).sum())) / int((base == 4).sum()) < 0.1


@pytest.mark.xdist_group("normal")  # one worker builds the folder for all (and the normal anatomy's cases)
def test_written_phantom_folder(phantom_dir) -> None:
    _, out = phantom_dir
    for name in ("ct", "ct.nrrd", "labels.nrrd", "phantom.json"):
        assert (out / name).exists()
    img = sitk.ReadImage(str(out / "ct.nrrd"))
    assert img.GetSpacing() == (PIXEL_MM, PIXEL_MM, PIXEL_MM)


def test_cephalogram_landmark_files_of_a_head_without_incisors(tmp_path) -> None:
    """An edentulous head has no incisal tips or molars: the landmark CSVs list what it has, and the
    19-line ISBI file, which cannot be complete, is not written (writing the edentulous phantom with
    its modalities crashed with a KeyError)."""
    import csv

    from sample_volumes.ceph import CephGeometry, write_landmark_files
    from stages.model.landmarks import ISBI_LATERAL

    names = [ISBI_LATERAL[i] for i in range(1, 20) if ISBI_LATERAL[i] not in ("UIT", "LIT")]
    pts = {n: (100.0 + i, 200.0 + i) for i, n in enumerate(names)}
    for view in ("lateral", "pa"):
        geom = CephGeometry(view, pixel_mm=0.5, width_px=600, height_px=640, center_px=(300.0, 320.0))
        write_landmark_files(tmp_path, geom, pts, set(names))
        with open(tmp_path / f"{view}_landmarks.csv") as fh:
            got = {r["name"] for r in csv.DictReader(fh)}
        assert got and got <= set(names) and not got & {"UIT", "LIT"}
    assert not (tmp_path / "lateral_isbi.txt").exists()
