"""The X-ray route's pieces: landmark files, cephalostat geometry, 3D cephalometry.

Accuracy tests project a known head's landmarks through the phantom's
cephalostat (``sample_volumes/ceph.py``, an independent implementation of
the same geometry), add 2D noise and reconstruct. The head is the bundled
phantom's truth, scaled by 1.08 with the mandible 5 mm forward, so that the
population prior (the generic model, which is the unscaled head) is off by
what a real patient's would be.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import InputError
from sample_volumes.ceph import CephGeometry, project_points
from stages.ceph.cephalometry import Observations, frankfort_frame, reconstruct
from stages.ceph.geometry import CephView, rotation_x, standard_view
from stages.io.ceph_files import ISBI_NAMES, read_image_points, vocabulary_name
from stages.model.landmarks import ISBI_LATERAL, RULES
from stages.report.targets import CEPH
from tests.conftest import BUNDLED

FIXTURES = Path(__file__).parent / "fixtures" / "ceph"


def _truth_head() -> dict[str, np.ndarray]:
    """A head unlike the template: the bundled truth x 1.08, mandible and lower teeth 5 mm forward."""
    with open(BUNDLED / "truth" / "landmarks_head_frame.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    out = {}
    for r in rows:
        p = np.array([float(r["x_mm"]), float(r["y_mm"]), float(r["z_mm"])]) * 1.08
        if RULES[r["name"]].part in ("mandible", "teeth_lower"):
            p[1] -= 5.0
        out[r["name"]] = p
    return out


def _prior() -> dict[str, np.ndarray]:
    from stages.model.generic import load_generic

    return {p.name: np.asarray(p.position_mm) for p in load_generic().landmarks.points}


def _observe(truth: dict[str, np.ndarray], theta_deg: float, sigma_mm: float, seed: int) -> tuple:
    rng = np.random.default_rng(seed)
    names = sorted(truth)
    X = np.array([truth[n] for n in names])
    out = []
    for g in (CephGeometry("lateral"), CephGeometry("pa", center_offset_mm=(0.0, -20.0), rotation_deg=theta_deg)):
        px = project_points(g, X) + rng.normal(0.0, sigma_mm / g.pixel_mm, (len(X), 2))
        out.append(Observations(g.as_view(), {n: tuple(p) for n, p in zip(names, px, strict=True)}))
    return out[0], out[1]


# ------------------------------------------------------------------------------ landmark files


def test_isbi_fixture_loads_all_19_in_the_challenge_order() -> None:
    pf = read_image_points(FIXTURES / "isbi_001.txt")
    assert pf.format == "ISBI 2015"
    assert len(pf.points_px) == 19 and set(pf.points_px) == set(ISBI_LATERAL.values())
    assert pf.points_px["S"] == (835.0, 996.0)  # line 1 is sella
    assert pf.points_px["Ar_R"] == (688.0, 1562.0)  # line 19 is articulare
    assert pf.points_px["Pog'"] == (1507.0, 2130.0)  # line 16 is soft-tissue pogonion


def test_labelme_fixture_names_numbers_isbi_names_and_contours() -> None:
    pf = read_image_points(FIXTURES / "labelme_001.json")
    assert pf.format == "labelme"
    # our names, ISBI numbers ("2" = nasion) and ISBI names ("porion", "Subnasale") all resolve
    assert {"S", "N", "Or_R", "Po_R", "A", "B", "Pog", "Me", "ANS", "Sn"} <= set(pf.points_px)
    assert pf.points_px["N"] == (1473.0, 1029.0)
    assert pf.unknown == ["ruler tip"]  # listed, not guessed
    assert pf.contours_px["soft_profile"].shape == (6, 2)


def test_isbi_numbers_with_a_letter_prefix_are_read_and_a_duplicated_label_is_refused(tmp_path: Path) -> None:
    """Orthodontists' labelme files label the ISBI order ``l1``...``l19``: read as the ISBI numbers. A label
    given twice (two ``l1``, the second near ANS, turned a real head upside down) is refused, naming both
    points; a file of unknown labels says which labels are accepted."""
    shapes = [
        {"label": f"l{i}", "points": [[100.0 + 10 * i, 200.0 + 5 * i]], "shape_type": "point"} for i in range(1, 20)
    ]
    doc = {"shapes": shapes, "imageWidth": 1000, "imageHeight": 1000}
    ok = tmp_path / "l.json"
    ok.write_text(json.dumps(doc))
    pf = read_image_points(ok)
    assert set(pf.points_px) == set(ISBI_LATERAL.values()) and pf.points_px["S"] == (110.0, 205.0)
    twice = tmp_path / "twice.json"
    twice.write_text(json.dumps({**doc, "shapes": [*shapes, {"label": "l1", "points": [[640.0, 480.0]]}]}))
    with pytest.raises(
        InputError, match=r"S is given twice \(label 'l1'\): at \(110.0, 205.0\) px and at \(640.0, 480.0\)"
    ):
        read_image_points(twice)
    unknown = tmp_path / "unknown.json"
    unknown.write_text(json.dumps({"shapes": [{"label": "pt-a", "points": [[1.0, 2.0]]}]}))
    with pytest.raises(InputError) as ei:
        read_image_points(unknown)
    assert "ISBI number 1-19" in str(ei.value) and "l1" in str(ei.value) and "sella" in str(ei.value)


def test_isbi_names_cover_the_vocabulary_mapping() -> None:
    for i, name in ISBI_NAMES.items():
        assert vocabulary_name(name) == ISBI_LATERAL[i]
        assert vocabulary_name(str(i)) == ISBI_LATERAL[i]


@pytest.mark.parametrize(
    ("name", "text", "problem"),
    [
        ("bad.csv", "label,x,y\nS,1,2\n", "not name,x_px,y_px"),
        ("empty.csv", "name,x_px,y_px\n", "holds no landmark"),
        ("nan.csv", "name,x_px,y_px\nS,nan,3\n", "not finite"),
        ("bad.json", "{not json", "not valid JSON"),
        ("other.json", '{"a": 1}', "neither labelme"),
        ("short.csv", "name,x_px,y_px\nS,1\n", "fewer than 3 columns"),
    ],
)
def test_bad_landmark_files_name_the_file_and_the_fix(tmp_path: Path, name: str, text: str, problem: str) -> None:
    p = tmp_path / name
    p.write_text(text)
    with pytest.raises(InputError) as e:
        read_image_points(p)
    assert problem in e.value.problem and e.value.file == str(p)
    assert p.read_text() == text  # inputs are never modified


def test_missing_landmark_file_is_an_input_error(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="does not exist"):
        read_image_points(tmp_path / "none.txt")


# ------------------------------------------------------------------------------------ geometry


def test_standard_view_projects_and_back_projects() -> None:
    lat = standard_view("lateral", (0.1, 0.1), (1000.0, 1200.0))
    p = np.array([[12.0, -80.0, -30.0], [-30.0, 10.0, 40.0]])
    px = lat.project(p)
    # the ear rods (origin) image at the principal point; a midline point is magnified by L2 / L1
    assert np.allclose(lat.project(np.zeros((1, 3))), [[1000.0, 1200.0]])
    m = lat.project(np.array([[0.0, -100.0, 0.0]]))[0, 0] - 1000.0
    assert m * 0.1 == pytest.approx(100.0 * 1674.0 / 1524.0)
    back = lat.point_at_depth(px, 0, p[:, 0])
    assert np.allclose(back, p, atol=1e-9)
    pa = standard_view("pa", (0.1, 0.1), (900.0, 1100.0))
    R = rotation_x(5.0)
    back_pa = R.T @ pa.point_at_depth(pa.project(p, R), 1, (p @ R.T)[:, 1]).T
    assert np.allclose(back_pa.T, p, atol=1e-9)


def test_frankfort_frame_levels_a_pitched_head() -> None:
    truth = _truth_head()
    R0 = rotation_x(7.0)  # the head tipped in the cephalostat
    pts = {n: R0 @ p for n, p in truth.items()}
    R, o, how = frankfort_frame(pts)
    R1, o1, _ = frankfort_frame(truth)
    assert "Frankfort" in how
    for n in ("Po_L", "Po_R", "Or_L", "Or_R", "N", "Me"):
        assert np.allclose(R @ (pts[n] - o), R1 @ (truth[n] - o1), atol=1e-9), n
    level = R @ (pts["Or_L"] + pts["Or_R"]) / 2 - R @ o
    assert abs(level[2]) < 1e-9  # orbitale on the Frankfort plane


# ----------------------------------------------------------------------------- 3D cephalometry


def test_cephalometry_accuracy_both_methods() -> None:
    """σ = 0.5 mm 2D noise, ~10 % magnification, PA rotation 5°: RMS 3D error ≤ 1.0 mm."""
    truth = _truth_head()
    prior = _prior()
    rms, theta = {}, {}
    for method in ("paper", "least_squares"):
        errs, th = [], []
        for seed in range(5):
            lat, pa = _observe(truth, 5.0, 0.5, seed)
            rec = reconstruct(lat, pa, prior, method=method)
            errs += [rec.points_mm[n] - truth[n] for n in truth]
            th.append(rec.theta_deg)
        e = np.array(errs)
        rms[method] = float(np.sqrt((e**2).sum(1).mean()))
        theta[method] = float(np.mean(np.abs(np.array(th) - 5.0)))
    print("RMS 3D error (mm):", {k: round(v, 3) for k, v in rms.items()}, "|θ error| (deg):", theta)
    assert rms["least_squares"] <= CEPH.landmark_rms_mm
    assert rms["paper"] <= CEPH.paper_landmark_rms_mm
    assert rms["least_squares"] < rms["paper"]  # the default is the better one
    assert theta["least_squares"] <= CEPH.theta_error_deg


def test_cephalometry_noise_free_least_squares_is_exact() -> None:
    truth = _truth_head()
    lat, pa = _observe(truth, 4.0, 0.0, 0)
    rec = reconstruct(lat, pa, _prior())
    err = max(np.linalg.norm(rec.points_mm[n] - truth[n]) for n in truth)
    assert err < 0.01 and rec.theta_deg == pytest.approx(4.0, abs=1e-4)


def test_lateral_only_midsagittal_points_in_the_sagittal_plane() -> None:
    truth = _truth_head()
    mid = [n for n, p in truth.items() if abs(p[0]) < 0.5]
    errs = []
    for seed in range(5):
        lat, _ = _observe(truth, 0.0, 0.5, seed)
        rec = reconstruct(lat, None, _prior())
        errs += [rec.points_mm[n][1:] - truth[n][1:] for n in mid]
        assert rec.theta_deg is None
        assert all(v == ("lateral",) for v in rec.views.values())
    rms = float(np.sqrt((np.array(errs) ** 2).sum(1).mean()))
    print(f"lateral only: {len(mid)} mid-sagittal landmarks, sagittal-plane RMS {rms:.3f} mm")
    assert rms <= CEPH.lateral_midsagittal_rms_mm


def test_points_on_one_view_keep_the_population_depth() -> None:
    truth = _truth_head()
    lat, pa = _observe(truth, 0.0, 0.0, 0)
    pa_only = {k: v for k, v in pa.points_px.items() if k in ("Or_L", "Or_R", "N", "Me", "Go_L", "Go_R", "ANS")}
    lat_s = {k: v for k, v in lat.points_px.items() if k != "Zy_L"}
    rec = reconstruct(Observations(lat.view, lat_s), Observations(pa.view, {**pa_only, "Zy_L": pa.points_px["Zy_L"]}))
    assert rec.views["S"] == ("lateral",) and rec.views["Zy_L"] == ("pa",) and rec.views["N"] == ("lateral", "pa")
    # Zy_L seen on the PA only: on its ray, at the prior depth (0 without a prior)
    assert abs(rec.points_mm["Zy_L"][1]) < 0.5
    rep = rec.report()
    assert "S" in rep["lateral_only"] and rep["pa_only"] == ["Zy_L"]
    json.dumps(rep)  # the report is plain JSON


# ------------------------------------------------------------------------------ images, geometry


def _write_dicom(path: Path, arr: np.ndarray, **tags: object) -> None:
    import pydicom
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.1.1"  # Digital X-Ray Image Storage
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = FileDataset(str(path), {}, file_meta=meta, preamble=b"\0" * 128)
    ds.SOPClassUID = meta.MediaStorageSOPClassUID
    ds.Modality = "DX"
    ds.PatientName = "Doe^Jane"
    ds.PatientID = "SECRET-42"
    ds.Rows, ds.Columns = arr.shape
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated = ds.BitsStored = 16
    ds.HighBit = 15
    ds.PixelRepresentation = 0
    for k, v in tags.items():
        setattr(ds, k, v)
    ds.PixelData = arr.astype(np.uint16).tobytes()
    pydicom.dcmwrite(path, ds, enforce_file_format=True)


def test_dicom_cephalogram_gives_film_spacing_and_distances_but_no_identifier(tmp_path: Path) -> None:
    from stages.io.ceph_files import read_radiograph

    arr = (np.arange(64 * 80).reshape(64, 80) % 4000).astype(np.uint16)
    p = tmp_path / "lat.dcm"
    _write_dicom(
        p, arr, ImagerPixelSpacing=[0.1, 0.12], DistanceSourceToDetector=1650.0, DistanceSourceToPatient=1500.0
    )
    img = read_radiograph(p)
    assert np.array_equal(img.image, arr)
    assert img.pixel_spacing_mm == (0.12, 0.1)  # (column, row): DICOM stores (row, column)
    assert "ImagerPixelSpacing" in img.spacing_source
    assert (img.source_film_mm, img.source_patient_mm) == (1650.0, 1500.0)
    assert "Doe" not in repr(vars(img)) and "SECRET" not in repr(vars(img))


def test_tiff_and_png_16_bit_load_and_bad_images_are_refused(tmp_path: Path) -> None:
    from PIL import Image

    from stages.io.ceph_files import read_radiograph

    arr = (np.arange(40 * 50).reshape(40, 50) * 13 % 65535).astype(np.uint16)
    for suffix in (".tif", ".png"):
        Image.fromarray(arr).save(tmp_path / f"c{suffix}")
        assert np.array_equal(read_radiograph(tmp_path / f"c{suffix}").image, arr)
    Image.fromarray(np.zeros((40, 50, 3), np.uint8) + np.array([200, 10, 10], np.uint8)).save(tmp_path / "rgb.png")
    (tmp_path / "note.png").write_text("not an image")
    full = (tmp_path / "c.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(full[: len(full) // 2])
    for name, problem in (("rgb.png", "colour image"), ("note.png", "cannot be read"), ("cut.png", "cannot be read")):
        with pytest.raises(InputError) as e:
            read_radiograph(tmp_path / name)
        assert problem in e.value.problem and e.value.file == str(tmp_path / name), name


def test_standard_geometry_from_spacing_and_porions_equals_the_phantoms(tmp_path: Path) -> None:
    """No sidecar: L1/L2 defaults, the given pixel spacing and the marked porions (the ear rods)
    rebuild the phantom's projection exactly (its source lies on the ear-rod axis)."""
    from PIL import Image

    from pipeline.data import InputPath
    from stages.io.ceph_files import ReadCephParams, load_cephalogram

    truth = _truth_head()
    g = CephGeometry("lateral")
    names = sorted(truth)
    px = project_points(g, np.array([truth[n] for n in names]))
    Image.fromarray(np.zeros((g.height_px, g.width_px), np.uint16)).save(tmp_path / "lat.png")
    with open(tmp_path / "lat.csv", "w") as f:
        f.write("name,x_px,y_px\n")
        for n, (c, r) in zip(names, px, strict=True):
            if 0 <= c < g.width_px and 0 <= r < g.height_px:
                f.write(f"{n},{c},{r}\n")
    ceph = load_cephalogram(
        InputPath(tmp_path / "lat.png", "ceph_lateral"),
        "lateral",
        InputPath(tmp_path / "lat.csv", "l"),
        None,
        ReadCephParams(lateral_pixel_mm=g.pixel_mm),
    )
    view = CephView.from_dict(ceph.geometry)
    X = np.array([truth[n] for n in names])
    assert np.abs(view.project(X) - px).max() < 1e-6
    assert "marked porion" in ceph.provenance["ear_rods"]
    assert "missing_isbi_landmarks" not in ceph.provenance  # all 19 are on this film
    # a ruler of 50 mm at the mid-sagittal plane, imaged 50 * L2 / L1 mm long on the film
    film_mm = 50.0 * 1674.0 / 1524.0
    ruler = {"p1_px": (10.0, 10.0), "p2_px": (10.0 + film_mm / 0.25, 10.0), "distance_mm": 50.0}
    ceph_r = load_cephalogram(
        InputPath(tmp_path / "lat.png", "ceph_lateral"),
        "lateral",
        InputPath(tmp_path / "lat.csv", "l"),
        None,
        ReadCephParams(lateral_ruler=ruler),
    )
    assert ceph_r.pixel_spacing_mm == pytest.approx((0.25, 0.25))
    # without any spacing: a clear error that says what to give
    with pytest.raises(InputError, match="pixel spacing is unknown"):
        load_cephalogram(
            InputPath(tmp_path / "lat.png", "ceph_lateral"), "lateral", InputPath(tmp_path / "lat.csv", "l"), None,
            ReadCephParams(),
        )  # fmt: skip


def test_isbi_and_labelme_files_read_as_cephalograms_with_what_is_missing(tmp_path: Path) -> None:
    """The hand-made fixtures on a blank 1935 x 2400 film (the ISBI images' size, 0.1 mm pixels)."""
    from PIL import Image

    from pipeline.data import InputPath
    from stages.io.ceph_files import ReadCephParams, load_cephalogram

    Image.fromarray(np.zeros((2400, 1935), np.uint16)).save(tmp_path / "001.png")
    params = ReadCephParams(lateral_pixel_mm=0.1)
    img = InputPath(tmp_path / "001.png", "ceph_lateral")
    isbi = load_cephalogram(img, "lateral", InputPath(FIXTURES / "isbi_001.txt", "l"), None, params)
    assert len(isbi.points.points_px) == 19 and "missing_isbi_landmarks" not in isbi.provenance
    assert "face toward the right" in isbi.provenance["geometry"]  # N is right of S on this film
    lm = load_cephalogram(img, "lateral", InputPath(FIXTURES / "labelme_001.json", "l"), None, params)
    missing = lm.provenance["missing_isbi_landmarks"].split(", ")
    assert set(missing) == set(ISBI_LATERAL.values()) - set(lm.points.points_px)
    assert lm.provenance["unknown_labels"] == "ruler tip" and "soft_profile" in lm.contours_px


def test_dicom_cephalogram_rescaled_inverted_and_its_pixel_spacing_fallback(tmp_path: Path) -> None:
    """Rescale slope and intercept applied, MONOCHROME1 (bright = air) inverted to bone-bright as our
    DRRs; without ImagerPixelSpacing the PixelSpacing, said to be perhaps calibrated at the patient;
    a file cut after its header refused, naming it."""
    from stages.io.ceph_files import read_radiograph

    raw = np.random.default_rng(0).integers(0, 4000, size=(40, 64)).astype(np.uint16)
    f = tmp_path / "lat.dcm"
    _write_dicom(f, raw, PhotometricInterpretation="MONOCHROME1", RescaleSlope=2, RescaleIntercept=-10,
                 PixelSpacing=[0.09, 0.11])  # fmt: skip
    im = read_radiograph(f)
    want = raw * 2.0 - 10.0
    assert np.allclose(im.image, want.max() - want)
    assert im.pixel_spacing_mm == (0.11, 0.09) and "may be calibrated at the patient" in im.spacing_source
    assert im.source_film_mm is None and im.source_patient_mm is None
    broken = tmp_path / "broken.dcm"
    broken.write_bytes(f.read_bytes()[:600])  # the header and no pixels
    with pytest.raises(InputError, match=r"broken\.dcm.*not a readable DICOM image"):
        read_radiograph(broken)
