"""CT route accuracy against the phantom's ground truth, on every preset.

``trabecular`` (marrow spaces in the cancellous bone) and ``neck`` (the cervical spine and the hyoid)
stand for what real head CTs have and the smooth phantom lacks; without the rules for them the
trabecular maxilla's Dice would be 0.84 and the neck's vertebrae would come out as 'cranium' (its Dice 0.95).

Each preset is generated on the bundled grid (1.6 × 1.6 × 2.0 mm; 5 mm slices
for ``thick-slices``), run through read-free stages (segment, extract,
smooth, decimate with defaults), and compared with the exact labels (Dice)
and exact surfaces (symmetric surface distance, in voxels of the
geometric-mean voxel size). Targets and the documented exceptions live in
``stages/report/targets.py``.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.data import Mesh
from stages.ct.decimate import decimate
from stages.mesh.distance import point_to_surface_mm
from stages.mesh.topology import mesh_report
from stages.report.targets import accuracy_targets
from tests.conftest import bundled_grid_phantom, ct_case, exact_truth_surface, preset_group

# the normal anatomy's variants on the bundled grid first, one after another: they share its parts'
# rasters (tests/conftest.py, NORMAL_ANATOMY)
PRESETS = [
    "normal",
    "metal",
    "braces",
    "table",
    "low-dose",
    "trabecular",
    "neck",
    "thick-slices",
    "prognathic",
    "asymmetric",
]
LABELS = {"soft_tissue": 1, "cranium": 2, "maxilla": 3, "mandible": 4, "teeth_upper": 5, "teeth_lower": 6}
LABELS_IF_PRESENT = {"neck_bones": 10}  # the 'neck' variant's cervical vertebrae and hyoid


def _exact_surface(ph, part: str) -> Mesh:
    m = exact_truth_surface(ph.params.name, part)
    R = ph.params.head_rotation()
    return Mesh(m.vertices_mm @ R.T, m.faces, name=part)


@pytest.fixture(
    scope="module", params=[pytest.param(p, marks=pytest.mark.xdist_group(preset_group(p))) for p in PRESETS]
)
def run(request: pytest.FixtureRequest):
    case = ct_case(request.param)
    # default decimation without landmarks: curvature-adaptive skin, the setting the accuracy targets are for
    surfaces, _ = case.derived("decimated", lambda: decimate(case.smooth))
    return case.preset, case.phantom, case.labels, surfaces


def test_label_dice(run) -> None:
    preset, ph, labels, _ = run
    a, b = labels.array_zyx(), ph.raster.labels_zyx
    targets = accuracy_targets(preset)
    for name, v in {**LABELS, **{k: v for k, v in LABELS_IF_PRESENT.items() if k in targets["dice"]}}.items():
        x, y = a == v, b == v
        dice = 2 * (x & y).sum() / (x.sum() + y.sum())
        assert dice >= targets["dice"][name], (preset, name, round(float(dice), 3))
    for name, v in LABELS_IF_PRESENT.items():
        if name not in targets["dice"]:  # none invented where there are none (a loose bit of maxilla)
            assert not (a == v).any(), (preset, name, int((a == v).sum()))


def test_surface_distance_and_closed_manifold_parts(run) -> None:
    preset, ph, _, surfaces = run
    g = ph.raster.grid
    voxel = float(np.prod(g.spacing_mm)) ** (1 / 3)
    lo = np.asarray(g.origin_mm) + 2
    hi = np.asarray(g.origin_mm) + (np.asarray(g.size_xyz) - 1) * np.asarray(g.spacing_mm) - 2
    targets = accuracy_targets(preset)
    assert {"skin", "cranium", "maxilla", "mandible", "teeth_upper", "teeth_lower"} <= set(surfaces)
    for name, mesh in surfaces.items():
        rep = mesh_report(mesh)
        assert rep.ok, (preset, name, rep)
        if name == "mandible":
            assert rep.n_components == 1, preset  # a separate, single closed surface
        truth = _exact_surface(ph, name)
        inside = np.all((truth.vertices_mm > lo) & (truth.vertices_mm < hi), axis=1)  # within the CT's view
        d = np.concatenate(
            [point_to_surface_mm(mesh.vertices_mm, truth), point_to_surface_mm(truth.vertices_mm[inside][::3], mesh)]
        )
        mean_vox, p95_vox = d.mean() / voxel, np.percentile(d, 95) / voxel
        mean_t, p95_t = targets["surface"][name]
        assert mean_vox <= mean_t and p95_vox <= p95_t, (preset, name, round(mean_vox, 3), round(p95_vox, 3))


def test_a_ct_without_the_jaws_gives_one_skull_part(caplog: pytest.LogCaptureFixture) -> None:
    """The bundled phantom cut above the orbit floors (no teeth in the field of view), with a speck of
    vault as dense as enamel, as the real brain-only CT below has: no maxilla, mandible or teeth are
    invented from it; the skull is one part, 'cranium', and the log says why."""
    import logging

    import SimpleITK as sitk

    from pipeline.data import InputPath, Volume
    from stages.ct.segment import segment_ct
    from stages.io.dicom import read_dicom
    from tests.conftest import BUNDLED

    vol = read_dicom(InputPath(BUNDLED / "ct", "ct"))
    img = vol.image
    z_mm = np.array([img.TransformIndexToPhysicalPoint((0, 0, k))[2] for k in range(img.GetSize()[2])])
    keep = np.flatnonzero(z_mm > 0.0)  # the phantom's orbit floors lie ~4 mm below its Frankfort plane (z = 0)
    cut = img[:, :, int(keep.min()) : int(keep.max()) + 1]
    a = sitk.GetArrayFromImage(cut)
    vault = np.argwhere(a > 1000)
    k, j, i = vault[len(vault) // 2]  # a voxel of cortical vault
    a[k, j : j + 2, i : i + 2] = 2500  # 4 voxels (20 mm3) above enamel_min_hu: not a dentition
    top_img = sitk.GetImageFromArray(a)
    top_img.CopyInformation(cut)
    top = Volume(top_img)
    with caplog.at_level(logging.WARNING, logger="headmodel"):
        labels = segment_ct(top)
    present = {labels.labels[v] for v in np.unique(labels.array_zyx()) if v in labels.labels}
    assert "cranium" in present and not present & {"maxilla", "mandible", "teeth_upper", "teeth_lower"}, present
    assert "no dentition found" in caplog.text


def test_an_object_larger_than_the_head_is_not_taken_for_it(caplog: pytest.LogCaptureFixture) -> None:
    """A plastic block (120 HU, 8 L: more than the head) beside the bundled phantom's head, apart from it,
    as a stereotactic insert or a phantom's base can be: the head is the object with the skull, its labels
    are the head's alone, and the log says why."""
    import logging

    import SimpleITK as sitk

    from pipeline.data import InputPath, Volume
    from stages.ct.segment import segment_ct
    from stages.io.dicom import read_dicom
    from tests.conftest import BUNDLED

    vol = read_dicom(InputPath(BUNDLED / "ct", "ct"))
    a = sitk.GetArrayFromImage(vol.image)
    pad = 160  # voxels (256 mm) to the patient's right: room for the block
    big = np.full((a.shape[0], a.shape[1], a.shape[2] + pad), -1000, np.int16)
    big[:, :, pad:] = a
    big[5:-5, 10:-10, 10 : pad - 10] = 120  # 140 x 130 voxels x the slices: ~8 L of plastic
    img = sitk.GetImageFromArray(big)
    img.SetSpacing(vol.image.GetSpacing())
    img.SetDirection(vol.image.GetDirection())
    img.SetOrigin(vol.image.TransformIndexToPhysicalPoint((-pad, 0, 0)))
    with caplog.at_level(logging.WARNING, logger="headmodel"):
        labels = segment_ct(Volume(img))
    got = labels.array_zyx()
    assert not got[:, :, :pad].any(), "the block was labelled"
    own = segment_ct(vol).array_zyx()
    assert (got[:, :, pad:] == own).mean() > 0.999
    assert "not the one with the skull" in caplog.text


@pytest.mark.xdist_group("normal")  # the normal anatomy with a head-holder
def test_a_head_holders_side_plates_against_the_temples_are_not_the_patient() -> None:
    """``holder``: two 3 mm plastic plates (300 HU) pressed against the temples, joined to the skin by
    partial volume (no thin bridge to cut): removed as dense objects at the skin, beyond the scalp,
    without cortex; the head's labels as good as without them (soft tissue Dice 0.991 on both)."""
    case = ct_case("holder")
    a, b, hu = case.labels.array_zyx(), case.phantom.raster.labels_zyx, case.phantom.ct_hu_zyx
    plate = (hu > 200) & (b == 0)
    assert plate.sum() > 500 and np.mean(a[plate] > 0) < 0.01, int((a[plate] > 0).sum())
    for name, target in (("soft_tissue", 0.98), ("cranium", 0.95)):
        x, y = a == LABELS[name], b == LABELS[name]
        assert 2 * (x & y).sum() / (x.sum() + y.sum()) >= target, name


@pytest.mark.xdist_group("normal")  # the normal anatomy, its field of view cut
def test_a_mandible_cut_below_the_teeth_is_found_from_its_two_rami() -> None:
    """``jaw-cut``: the field of view ends 60 mm below the Frankfort plane, below the teeth: the mandible's
    body is out of view and its two rami are apart. They are found where they leave the field of view and
    split from the skull base at the joint spaces: the mandible's Dice 0.962 measured (0.93: the 1 mm
    target of the CT route on real anatomy), both rami, the condyles with them (the cranium's Dice)."""
    case = ct_case("jaw-cut")
    a, b = case.labels.array_zyx(), case.phantom.raster.labels_zyx
    dice = {}
    for name in ("mandible", "cranium", "maxilla"):
        x, y = a == LABELS[name], b == LABELS[name]
        dice[name] = 2 * (x & y).sum() / (x.sum() + y.sum())
    assert dice["mandible"] >= 0.93 and dice["cranium"] >= 0.95 and dice["maxilla"] >= 0.9, dice
    rep = mesh_report(case.smooth["mandible"])
    assert rep.n_components == 2 and rep.ok, rep  # the two rami, each closed at the cut


@pytest.mark.xdist_group("edentulous-resorbed")
def test_resorbed_edentulous_ridges_keep_the_mandible_and_the_maxillas_cut() -> None:
    """``edentulous-resorbed`` (the ridges 8 mm lower in the mandible, 4.8 mm higher in the maxilla's front,
    as years after the teeth were lost; the tuberosity behind stands): the mandible is still found by its
    shape, and the maxilla's cut is the unresorbed preset's — its box and front come from the crest along
    the whole arch (from the lowest 4 mm of the ridge alone, which is only the tuberosity, the box would
    miss the front and take 3024 voxels of the cranium: Dice 0.770). Measured: cut errors (voxels either way
    across the cut) 644, as on ``edentulous``; Dice maxilla 0.889 (its tolerance in
    ``stages/report/targets.py``: the resorbed face's partial volume), mandible 0.978, cranium 0.978.
    (It reads ``segment_ct(...).array_zyx()`` of a label map nobody holds: ``pipeline.data.image_view_zyx``
    keeps the image alive, which a bare view of a freed image would not: Dice 0.)"""
    from pipeline.data import Volume
    from stages.ct.segment import segment_ct

    # the labels only (no CtCase: its surfaces are not needed here)
    ph = bundled_grid_phantom("edentulous-resorbed")
    a, b = segment_ct(Volume(ph.ct_image())).array_zyx(), ph.raster.labels_zyx
    targets = accuracy_targets("edentulous-resorbed")["dice"]
    dice = {}
    for name, v in (*((n, LABELS[n]) for n in ("cranium", "maxilla", "mandible")), ("neck_bones", 10)):
        x, y = a == v, b == v
        dice[name] = 2 * (x & y).sum() / (x.sum() + y.sum())
        assert dice[name] >= targets[name], (name, dice)
    # across the cut: 7.7 % of the truth's maxilla measured (37 % with the box from the ridge's lowest 4 mm)
    cut = ((a == LABELS["maxilla"]) & (b == LABELS["cranium"])) | ((a == LABELS["cranium"]) & (b == LABELS["maxilla"]))
    assert cut.sum() <= 0.10 * (b == LABELS["maxilla"]).sum(), int(cut.sum())


@pytest.mark.xdist_group("edentulous")
def test_an_edentulous_ct_gives_a_separate_mandible(caplog: pytest.LogCaptureFixture) -> None:
    """The ``edentulous`` preset (no teeth, the jaws where they were; the neck's bones in view): the mandible
    is found by its shape, a horseshoe hanging below the skull (with no dentition to go by the skull would
    stay one part), the maxilla and the neck bones by their rules measured from the upper alveolar ridge, with
    the Dice and surface targets of the dentate presets (measured: Dice mandible 0.978, maxilla 0.936,
    cranium 0.978, neck bones 0.903; the maxilla's surface 0.57 / 3.3 voxels, its documented exception
    0.75 / 3.5)."""
    import logging

    from stages.ct.segment import segment_ct

    case = ct_case("edentulous")
    with caplog.at_level(logging.WARNING, logger="headmodel"):
        labels = segment_ct(case.volume)  # again, for its log (the case's labels are the same)
    assert "found by its shape" in caplog.text
    a, b = labels.array_zyx(), case.phantom.raster.labels_zyx
    targets = accuracy_targets("edentulous")
    present = {labels.labels[v] for v in np.unique(a) if v in labels.labels}
    assert not present & {"teeth_upper", "teeth_lower"}, present
    for name, v in (*((n, LABELS[n]) for n in ("cranium", "maxilla", "mandible")), ("neck_bones", 10)):
        x, y = a == v, b == v
        dice = 2 * (x & y).sum() / (x.sum() + y.sum())
        assert dice >= targets["dice"][name], (name, round(float(dice), 3))
    surfaces, _ = case.derived("decimated", lambda: decimate(case.smooth))
    assert set(surfaces) >= {"skin", "cranium", "maxilla", "mandible"} and not set(surfaces) & {"teeth_upper"}
    voxel = float(np.prod(case.phantom.raster.grid.spacing_mm)) ** (1 / 3)
    for name in ("cranium", "maxilla", "mandible"):
        mesh = surfaces[name]
        rep = mesh_report(mesh)
        assert rep.ok and (name != "mandible" or rep.n_components == 1), (name, rep)
        truth = _exact_surface(case.phantom, name)
        d = np.concatenate([point_to_surface_mm(mesh.vertices_mm, truth), point_to_surface_mm(truth.vertices_mm, mesh)])
        mean_vox, p95_vox = d.mean() / voxel, np.percentile(d, 95) / voxel
        mean_t, p95_t = targets["surface"][name]
        assert mean_vox <= mean_t and p95_vox <= p95_t, (name, round(mean_vox, 3), round(p95_vox, 3))


def test_mandible_shape_test_on_analytic_shapes() -> None:
    """``_mandible_shaped`` (the edentulous mandible's test), on point clouds in LPS mm (+y posterior):
    a horseshoe open to the back hanging below the skull passes; a ring of vault, a horseshoe open to
    the front, a horseshoe level with the skull's bottom (a frontal arc of the vault) and a plate fail."""
    from stages.ct.segment import _mandible_shaped

    t = np.linspace(-0.75 * np.pi, 0.75 * np.pi, 400)  # 270 degrees, the gap at +y
    arc = np.column_stack([45 * np.sin(t), -45 * np.cos(t)])
    z = np.linspace(-95.0, -60.0, 8)

    def cloud(xy: np.ndarray) -> np.ndarray:
        return np.array([(x, y, zz) for x, y in xy for zz in z])

    assert _mandible_shaped(cloud(arc), skull_bottom_z=-45.0)
    full = np.linspace(-np.pi, np.pi, 500)
    assert not _mandible_shaped(cloud(np.column_stack([70 * np.sin(full), 70 * np.cos(full)])), -45.0)
    assert not _mandible_shaped(cloud(arc * [1, -1]), -45.0)  # open to the front
    assert not _mandible_shaped(cloud(arc), skull_bottom_z=-100.0)  # does not hang below the skull
    g = np.mgrid[-40:40:2.0, -40:40:2.0].reshape(2, -1).T
    assert not _mandible_shaped(cloud(g), -45.0)  # a plate: its centre is bone


def test_enclosed_holes_filled_by_volume_or_by_width() -> None:
    """A solid block (0.5 mm voxels) holding three enclosed holes: a 1 mm3 speck and a 2 mm wide slab of
    7.7 cm3 (a marrow network) are filled, a 10 mm wide cavity of 2.5 cm3 (a sinus) is kept; with the width
    rule off the slab stays open (the trabecular phantom's diploe at 0.47 mm: 6 such networks, 5-38 cm3)."""
    from stages.ct.segment import fill_small_holes

    sp = (0.5, 0.5, 0.5)  # (z, y, x) mm
    mask = np.ones((60, 160, 160), bool)  # 30 x 80 x 80 mm
    mask[5:7, 5:7, 5:7] = False  # 1 mm3
    mask[10:14, 10:150, 10:120] = False  # 2 x 70 x 55 mm slab: 7.7 cm3, nowhere wider than 2 mm
    mask[10:30, 60:100, 125:150] = False  # 10 x 20 x 12.5 mm: 2.5 cm3, 10 mm wide
    vox = float(np.prod(sp))
    out = fill_small_holes(mask, vox, 2000.0, spacing_zyx_mm=sp, max_width_mm=4.0)
    assert out[5:7, 5:7, 5:7].all() and out[10:14, 10:150, 10:120].all()
    assert not out[10:30, 60:100, 125:150].any()
    off = fill_small_holes(mask, vox, 2000.0, spacing_zyx_mm=sp, max_width_mm=0.0)
    assert off[5:7, 5:7, 5:7].all() and not off[10:14, 10:150, 10:120].any()
    assert not mask[10:14, 10:150, 10:120].any()  # the input is not modified


@pytest.mark.parametrize("radius_xyz", [(1, 1, 1), (2, 2, 1), (3, 3, 2), (5, 3, 1), (1, 1, 0)])
def test_itk_ball_is_simpleitks_kernel(radius_xyz) -> None:
    """The scipy structuring element stands in for sitkBall (the segmentation's masks must not change):
    eroding a one-voxel hole with SimpleITK's ball grows it into exactly that kernel."""
    import SimpleITK as sitk

    from stages.ct.arrays import itk_ball

    rx, ry, rz = radius_xyz
    probe = np.ones((2 * rz + 3, 2 * ry + 3, 2 * rx + 3), np.uint8)
    probe[rz + 1, ry + 1, rx + 1] = 0
    grown = sitk.GetArrayFromImage(sitk.GrayscaleErode(sitk.GetImageFromArray(probe), radius_xyz, sitk.sitkBall)) == 0
    assert np.array_equal(grown[1:-1, 1:-1, 1:-1], itk_ball(radius_xyz))


@pytest.mark.parametrize("factors", [(1, 2, 2), (1, 3, 3), (2, 2, 2), (1, 1, 1)])
@pytest.mark.parametrize("dtype", [bool, np.int16])
def test_block_sums_are_block_sums(factors, dtype) -> None:
    """The strided block sums equal a plain reshaped sum over whole blocks (trailing voxels left out),
    exactly, for masks and for HU (int16 in, int32 out: 3 x 3 blocks of 3000 HU do not overflow)."""
    from stages.ct.arrays import block_sums

    rng = np.random.default_rng(3)
    a = rng.integers(-1024, 3000, size=(7, 11, 13)).astype(dtype)
    n = [s // k for s, k in zip(a.shape, factors, strict=True)]
    whole = a[: n[0] * factors[0], : n[1] * factors[1], : n[2] * factors[2]]
    expect = whole.reshape(n[0], factors[0], n[1], factors[1], n[2], factors[2]).sum(axis=(1, 3, 5), dtype=np.int64)
    got = block_sums(a, factors)
    assert got.dtype == np.int32 and got.shape == tuple(n)
    assert np.array_equal(got, expect)


def test_cell_factors_are_whole_voxels_per_cell() -> None:
    """Voxels per working cell: rounded, never 0, in the spacing's own axis order."""
    from stages.ct.arrays import cell_factors

    assert cell_factors((0.9, 0.46875, 0.46875), 1.0) == [1, 2, 2]
    assert cell_factors((0.46875, 0.46875, 0.9), 1.5) == [3, 3, 2]
    assert cell_factors((2.0, 1.6, 1.6), 1.0) == [1, 1, 1]


def test_hash_of_an_empty_mesh() -> None:
    """An empty part (a label of a few voxels) hashes like any other artefact (it crashed the cache)."""
    from pipeline.data import content_hash

    empty = Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), name="teeth_upper")
    one = Mesh(np.eye(3), np.array([[0, 1, 2]]), name="teeth_upper")
    assert content_hash(empty) != content_hash(one) and content_hash(empty) == content_hash(empty)


@pytest.mark.real_data
def test_ct_route_on_a_real_brain_only_ct(real_data, tmp_path, session_cache) -> None:
    """The real GE head CT (brain and vault only, tilted gantry, uneven slices) through the whole CT route:
    a model of skin and cranium, no invented jaws (not 'teeth' of 0.005 cm3, a maxilla of 23 cm3 and a
    mandible of 55 cm3 made from the vault's dense bone, nor an empty teeth mesh), the landmarks outside
    the field of view reported."""
    import json

    from pipeline.config import load_run_file
    from pipeline.runner import StageCache, execute
    from tests.conftest import CONFIGS

    out = tmp_path / "ge"
    # 10 000 faces (the expression config's): the 4 mm-slice vault comes out of the collapses with 275
    # boundary edges that repair cannot mend, and is decimated again with topology preserved
    sets = [f"inputs.ct={real_data / 'ge_tilted_head_ct'}", f"output={out}", "stages.decimate.target_faces=10000"]
    config = load_run_file(CONFIGS / "ct.yaml", sets)
    execute(config, cache=StageCache(session_cache))
    meta = json.loads((out / "model" / "model.json").read_text())
    assert set(meta["meshes"]) == {"skin", "cranium"}, list(meta["meshes"])
    # the model says what it lacks (its accuracy class is the route's)
    assert {"part:maxilla", "part:mandible", "part:teeth_upper", "part:teeth_lower"} <= set(meta["missing"])
    log = (out / "log.txt").read_text()
    assert "no dentition found" in log and "outside the CT's field of view" in log
    from stages.io.meshes import read_mesh

    for f in ("skin.vtp", "skull_cranium.vtp"):
        assert mesh_report(read_mesh(out / "model" / f)).ok, f
    run = json.loads((out / "run.json").read_text())
    dec = next(s for s in run["stages"] if s["stage"] == "decimate")["summary"]["report.decimation"]
    assert dec["cranium"]["topology_fallback"]["backend"] == "pymeshlab", dec["cranium"]
    # the head-holder's side plates (plastic, 300-380 HU, against the ears at the skull base's level) are
    # not the patient: not in the labels, while the ear beside them is
    import SimpleITK as sitk

    from pipeline.data import InputPath
    from stages.io.dicom import read_dicom

    a = sitk.GetArrayFromImage(read_dicom(InputPath(real_data / "ge_tilted_head_ct", "ct")).image)
    lab = sitk.GetArrayFromImage(sitk.ReadImage(str(out / "model" / "labels.nrrd")))
    for z in (2, 8, 12):
        row = a[z, 380, :100]
        plate = np.flatnonzero(row > 250)
        assert len(plate) >= 3 and (lab[z, 380, plate] == 0).all(), z
        assert (lab[z, 380, plate.max() + 3 : 100] > 0).any(), z  # the ear or the scalp beside it
    # a model that checks itself: on the midline within 3 mm, no failed check, no mandible expected
    qc = {c["name"]: c for c in meta["qc"]["checks"]}
    assert meta["qc"]["status"] != "fail", [c for c in qc.values() if c["status"] == "fail"]
    assert qc["midline, upper face"]["value"]["max_mm"] <= 3.0
    assert qc["mandible found"]["status"] in ("pass", "skip")


@pytest.mark.xdist_group("normal")  # on the worker that has the normal case already
def test_decimation_that_opens_a_surface_is_redone_with_topology_preserved() -> None:
    """``_topology_safe``: the surface decimated again (pymeshlab, topology preserved) comes out closed."""
    from stages.ct.decimate import _topology_safe
    from stages.mesh.topology import compact

    mandible = _exact_surface(ct_case("normal").phantom, "mandible")
    holed = compact(mandible, np.arange(mandible.n_faces) % 50 != 0)  # every 50th face gone: open
    entry: dict = {}
    out = _topology_safe(mandible, 3000, mesh_report(holed), entry)
    assert mesh_report(out).ok and out.n_faces <= 6000 and entry["topology_fallback"]["boundary_edges"] > 0
