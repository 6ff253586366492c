"""Reading surface scans (``stages/io/scan_files.py``) and finding the head in them (``stages/scan/register.py``).

The scans are the normal phantom's exact skin (``step_mm=2.0``: ~2 mm edges, cheap) through the
phantom's scanner model (``sample_volumes/scan.py``): σ = 0.3 mm noise along the normals, holes
(under the chin, nostrils, hair, the back of the head), the neck cut, vertex colours with redder lips,
an arbitrary rigid pose; written as binary PLY (float32 coordinates). The texture test writes its own
small OBJ + MTL + PNG.
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.data import InputPath, Mesh
from pipeline.errors import InputError
from stages.io.meshes import read_mesh, write_mesh
from stages.io.scan_files import ReadScanParams, read_scan, read_scan_mesh, remove_spikes
from stages.mesh.distance import point_to_surface_mm
from stages.mesh.geometry import vertex_normals
from stages.mesh.topology import component_labels, mesh_report
from stages.model.register import Similarity

#: the scanner-like pose the symmetry-plane and colour tests use (simulate_scan's default)
DEFAULT_POSE = dict(pose_deg=(10.0, -20.0, 35.0), pose_shift_mm=(120.0, -40.0, 900.0))
#: an arbitrary pose for the head search (far from any axis-aligned start)
ODD_POSE = dict(pose_deg=(-60.0, 120.0, 200.0), pose_shift_mm=(-250.0, 80.0, 1100.0))
SOFT = ("Prn", "N'", "Pog'", "En_L", "En_R", "Ch_L", "Ch_R")

pytestmark = pytest.mark.xdist_group("scan_io")  # one worker builds the phantom's scans for the module


# ----------------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def phantom():
    """(anatomy, exact skin) of the normal phantom."""
    from sample_volumes.anatomy import build_anatomy
    from sample_volumes.presets import preset_params
    from sample_volumes.surfaces import exact_surface

    anatomy = build_anatomy(preset_params("normal").anatomy_shape())
    return anatomy, exact_surface(anatomy.parts["skin"], "skin", step_mm=2.0)


def _simulate(phantom, **kw):
    from sample_volumes.scan import ScanParams, simulate_scan

    anatomy, skin = phantom
    return simulate_scan(skin, anatomy, ScanParams(**{**DEFAULT_POSE, **kw}))


@pytest.fixture(scope="module")
def scan(phantom):
    """The scan in mm, default pose: (mesh with ``rgb``, pose dict)."""
    return _simulate(phantom)


@pytest.fixture(scope="module")
def scan_dir(tmp_path_factory: pytest.TempPathFactory, phantom, scan) -> Path:
    """The same scan written in mm, cm and m (``scan_mm.ply``, ``scan_cm.ply``, ``scan_m.ply``)."""
    from sample_volumes.scan import write_scan

    d = tmp_path_factory.mktemp("scans")
    mesh, pose = scan
    write_scan(d / "scan_mm.ply", mesh, pose)
    cm = Mesh(mesh.vertices_mm * 0.1, mesh.faces, mesh.point_arrays, name="scan")
    write_scan(d / "scan_cm.ply", cm, {**pose, "units": "cm"})
    m_scan, m_pose = _simulate(phantom, units="m")  # the same seed: the same scan, in metres
    write_scan(d / "scan_m.ply", m_scan, m_pose)
    return d


def _digest(folder: Path) -> dict[str, tuple[str, int, int]]:
    """name -> (sha256, size, mtime_ns) of every file in ``folder``."""
    out = {}
    for p in sorted(folder.iterdir()):
        st = p.stat()
        out[p.name] = (hashlib.sha256(p.read_bytes()).hexdigest(), st.st_size, st.st_mtime_ns)
    return out


@pytest.fixture(scope="module")
def odd_read(tmp_path_factory: pytest.TempPathFactory, phantom):
    """The ``read_scan`` stage on the scan in an arbitrary pose, with the folder's digests before and after."""
    from sample_volumes.scan import write_scan

    d = tmp_path_factory.mktemp("odd")
    mesh, pose = _simulate(phantom, seed=5, **ODD_POSE)
    write_scan(d / "scan.ply", mesh, pose)
    before = _digest(d)
    out_mesh, rep = read_scan(InputPath(d / "scan.ply", "scan"))
    return d, before, _digest(d), out_mesh, rep, pose


def _border_vertices(mesh: Mesh) -> np.ndarray:
    f = mesh.faces
    e, c = np.unique(np.sort(np.vstack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1), axis=0, return_counts=True)
    b = np.zeros(mesh.n_vertices, bool)
    b[e[c == 1].ravel()] = True
    return b


def _template_distance(T: Similarity, pose: dict) -> float:
    """Mean distance (mm) between the template skin placed by ``T`` and by the true pose (vertex to vertex)."""
    from stages.model.generic import load_generic

    tv = load_generic().surfaces["skin"].vertices_mm
    R, t = np.array(pose["R_head_to_scanner"]), np.array(pose["t_mm"])
    return float(np.linalg.norm(T.apply(tv) - (tv @ R.T + t), axis=1).mean())


# ----------------------------------------------------------------------------------- 1. units


def test_units_mm_cm_m_read_back_to_the_same_millimetres(scan_dir: Path, caplog) -> None:
    ref, rep_mm = read_scan_mesh(scan_dir / "scan_mm.ply", ReadScanParams())
    assert rep_mm["units"] == "mm" and rep_mm["units_detected"]
    # the files hold float32 coordinates, each rounded in its own unit: the mm read and a cm or m read
    # differ by the rounding of both, ≤ 1 float32 ulp at the largest coordinate each (~900 mm from the
    # scanner's origin: 6e-5 mm); 4 ulps of margin. Cleaning is scale-invariant: same vertices, same order.
    tol = 4.0 * float(np.spacing(np.float32(np.abs(ref.vertices_mm).max())))
    for unit in ("cm", "m"):
        with caplog.at_level(logging.INFO, logger="headmodel.stages.io.scan_files"):
            m, rep = read_scan_mesh(scan_dir / f"scan_{unit}.ply", ReadScanParams())
        assert rep["units"] == unit and rep["units_detected"], rep
        assert f"scan units detected from the head's size: {unit}" in caplog.text
        assert m.n_vertices == ref.n_vertices and np.array_equal(m.faces, ref.faces)
        err = float(np.abs(m.vertices_mm - ref.vertices_mm).max())
        print(f"{unit}: max vertex difference to the mm read {err:.2e} mm (tolerance {tol:.1e})")
        assert err <= tol
        assert rep["extent_mm"] == pytest.approx(rep_mm["extent_mm"], abs=0.11)  # rounded to 0.1 mm
    # an explicit unit overrides the detection: the cm file read as cm is the mm scan, the mm file read
    # as cm is ten times it
    m, rep = read_scan_mesh(scan_dir / "scan_cm.ply", ReadScanParams(units="cm"))
    assert rep["units"] == "cm" and not rep["units_detected"]
    assert np.abs(m.vertices_mm - ref.vertices_mm).max() <= tol
    m, rep = read_scan_mesh(scan_dir / "scan_mm.ply", ReadScanParams(units="cm"))
    assert rep["units"] == "cm" and not rep["units_detected"]
    assert np.allclose(m.vertices_mm, 10.0 * ref.vertices_mm, rtol=0, atol=1e-9)


@pytest.mark.parametrize("factor", [20.0, "1mm"], ids=["5m_across", "1mm_across"])
def test_a_mesh_head_sized_in_no_unit_is_refused_naming_the_file(tmp_path: Path, scan, factor) -> None:
    mesh, _ = scan
    v = mesh.vertices_mm - mesh.vertices_mm.mean(0)
    scale = 20.0 if factor == 20.0 else 1.0 / float(np.linalg.norm(np.ptp(v, axis=0)))
    path = tmp_path / "odd_size.ply"
    write_mesh(Mesh(v * scale, mesh.faces, name="scan"), path)
    diag = float(np.linalg.norm(np.ptp(v * scale, axis=0)))
    assert diag > 5000.0 or diag < 1.01  # 5 m across (in mm), or 1 unit across
    with pytest.raises(InputError) as exc:
        read_scan_mesh(path, ReadScanParams())
    msg = str(exc.value)
    assert str(path) in msg and "stages.read_scan.units" in msg and "head-sized in none of" in msg
    assert exc.value.file == str(path)
    # told the unit, the reader takes the file as it is
    m, rep = read_scan_mesh(path, ReadScanParams(units="mm"))
    assert rep["units"] == "mm" and m.n_faces > 2000


def test_a_far_speck_does_not_spoil_the_unit_detection(tmp_path: Path, scan) -> None:
    """A stray triangle 0.6 m from the face (a bit of wall behind the sitter) is a speck like any other;
    the head alone decides the unit."""
    mesh, _ = scan
    far = mesh.vertices_mm.mean(0) + np.array([600.0, 0.0, 0.0])
    v = np.vstack([mesh.vertices_mm, far + [[0, 0, 0], [2, 0, 0], [0, 2, 0]]])
    f = np.vstack([mesh.faces, mesh.n_vertices + np.array([[0, 1, 2]])])
    write_mesh(Mesh(v, f, name="scan"), tmp_path / "speck.ply")
    _, rep = read_scan_mesh(tmp_path / "speck.ply", ReadScanParams())
    assert rep["units"] == "mm" and rep["pieces_dropped"] == 1


# ----------------------------------------------------------------------------------- 2. colour


def test_ply_vertex_colours_survive_and_the_lips_are_redder(scan_dir: Path, scan, phantom) -> None:
    from sample_volumes.photos import lip_weight

    mesh, pose = scan
    m, rep = read_scan_mesh(scan_dir / "scan_mm.ply", ReadScanParams())
    rgb = m.point_arrays["rgb"]
    assert rep["colour"] == "vertex colours" and rgb.dtype == np.uint8 and rgb.shape == (m.n_vertices, 3)
    # every read vertex is a written one (float32 rounding: < 1e-3 mm) with its colour, except the centres
    # of closed holes, which take their nearest vertex's colour
    d, j = cKDTree(mesh.vertices_mm).query(m.vertices_mm)
    orig = d < 1e-3
    n_new = int((~orig).sum())
    assert 0 < n_new <= rep["holes_closed"] and np.all(orig[: m.n_vertices - n_new])  # appended at the end
    assert np.array_equal(rgb[orig], mesh.point_arrays["rgb"][j[orig]])
    _, k = cKDTree(m.vertices_mm[orig]).query(m.vertices_mm[~orig])
    assert np.array_equal(rgb[~orig], rgb[orig][k])
    # the lips: SKIN_RGB has R-G = 0.19 (48 /255), LIP_RGB 0.36 (92): 44 apart, with σ = 4 of colour noise
    R, t = np.array(pose["R_head_to_scanner"]), np.array(pose["t_mm"])
    w = lip_weight(phantom[0], (m.vertices_mm - t) @ R)
    rg = rgb[:, 0].astype(float) - rgb[:, 1]
    lips, face = rg[w > 0.8].mean(), rg[w < 0.05].mean()
    print(f"R-G: lips {lips:.1f} ({(w > 0.8).sum()} vertices), elsewhere {face:.1f}")
    assert (w > 0.8).sum() > 20 and lips - face > 35.0


def _write_textured_plane(folder: Path, usemtl: bool, n: int = 40, size: float = 200.0) -> np.ndarray:
    """A gently curved 200 mm square (n × n quads, 2 n² faces) with u = x / size, v = y / size; the faces
    right of the middle column use their own copies of its texture coordinates (a texture seam). Its
    texture: red left (u < 0.5), blue right, green 128 in the bottom half (v < 0.5: the origin is bottom-left).
    Returns the vertex positions."""
    import SimpleITK as sitk

    xs = np.linspace(0.0, size, n + 1)
    X, Y = np.meshgrid(xs, xs, indexing="xy")
    V = np.column_stack([X.ravel(), Y.ravel(), 10.0 * np.sin(X.ravel() / 50.0)])
    uv = V[:, :2] / size

    def at(i: int, j: int) -> int:
        return j * (n + 1) + i

    F = np.array(
        [q for j in range(n) for i in range(n) for q in ((at(i, j), at(i + 1, j), at(i + 1, j + 1)),
                                                        (at(i, j), at(i + 1, j + 1), at(i, j + 1)))]
    )  # fmt: skip
    seam = {at(n // 2, j): len(V) + j for j in range(n + 1)}  # the middle column's second vt's
    lines = ["# a textured test plane", "mtllib plane.mtl"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in V]
    lines += [f"vt {a:.6f} {b:.6f}" for a, b in uv]
    lines += [f"vt {uv[i, 0]:.6f} {uv[i, 1]:.6f}" for i in seam]
    if usemtl:
        lines.append("usemtl skin")
    right = V[F].mean(1)[:, 0] > xs[n // 2]
    for face, r in zip(F, right, strict=True):
        vt = [seam.get(int(i), int(i)) if r else int(i) for i in face]
        lines.append("f " + " ".join(f"{a + 1}/{b + 1}" for a, b in zip(face, vt, strict=True)))
    (folder / "plane.obj").write_text("\n".join(lines) + "\n")
    (folder / "plane.mtl").write_text("newmtl skin\nKa 1 1 1\nKd 1 1 1\nmap_Kd tex.png\n")
    h, w = 64, 128
    img = np.zeros((h, w, 3), np.uint8)
    img[:, : w // 2, 0] = 255
    img[:, w // 2 :, 2] = 255
    img[h // 2 :, :, 1] = 128  # image rows run top -> bottom: the bottom half is v < 0.5
    sitk.WriteImage(sitk.GetImageFromArray(img, isVector=True), str(folder / "tex.png"))
    return V


@pytest.mark.parametrize(
    "usemtl",
    [
        False,
        True,
    ],
    ids=["no_usemtl", "usemtl"],
)
def test_obj_texture_is_sampled_at_the_vertices_and_seams_are_merged(tmp_path: Path, usemtl: bool) -> None:
    V = _write_textured_plane(tmp_path, usemtl)
    before = _digest(tmp_path)
    raw = read_mesh(tmp_path / "plane.obj")
    m, rep = read_scan_mesh(tmp_path / "plane.obj", ReadScanParams(min_faces=100))
    assert _digest(tmp_path) == before  # obj, mtl and png untouched, nothing written beside them
    # the OBJ reader splits vertices (here every face corner: 3 per face); the reader merges them back
    # into the plane's (n + 1)² positions, one connected piece whose only border is the square's 4 n edges
    print(
        f"OBJ: {raw.n_vertices} vertices as VTK reads it, {m.n_vertices} after merging; arrays {list(raw.point_arrays)}"
    )
    assert raw.n_vertices > len(V)
    assert m.n_vertices == len(np.unique(V.round(6), axis=0)) == len(V) and m.n_faces == raw.n_faces
    assert component_labels(m.faces, m.n_vertices)[0] == 1 and mesh_report(m).boundary_edges == 160
    assert rep["units"] == "mm" and rep["holes_closed"] == 0  # the square's border: 160 edges, no hole
    assert rep["colour"] == "vertex colours", "the texture was not sampled"
    rgb = m.point_arrays["rgb"]
    u, v = m.vertices_mm[:, 0] / 200.0, m.vertices_mm[:, 1] / 200.0
    # away from the seam (u = 0.5) and the texture's half rows (v = 0.5): 0.45 / 0.55 is ≥ 6 texels off
    left, right, low, high = u < 0.45, u > 0.55, v < 0.45, v > 0.55
    assert np.all(rgb[left] [:, 0] == 255) and np.all(rgb[left][:, 2] == 0)  # fmt: skip
    assert np.all(rgb[right][:, 0] == 0) and np.all(rgb[right][:, 2] == 255)
    assert np.all(rgb[low][:, 1] == 128) and np.all(rgb[high][:, 1] == 0)
    assert left.sum() > 500 and right.sum() > 500


# ----------------------------------------------------------------------------------- 3. cleaning


def test_floating_specks_are_dropped_and_counted(tmp_path: Path, scan) -> None:
    mesh, _ = scan
    lo, hi = mesh.vertices_mm.min(0), mesh.vertices_mm.max(0)
    # three specks 30 mm outside the head's box (close enough to leave the box head-sized in mm):
    # one triangle, a 2-triangle quad, a 4-triangle fan
    tri = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0.0]])
    quad = np.array([[0, 0, 0], [2, 0, 0], [2, 2, 0], [0, 2, 0.0]])
    fan = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0], [-2, 0, 0], [0, -2, 0.0]])
    specks = [
        (hi + 30.0 + tri, [[0, 1, 2]]),
        (lo - 30.0 + quad, [[0, 1, 2], [0, 2, 3]]),
        (np.array([hi[0] + 30.0, lo[1] - 30.0, hi[2]]) + fan, [[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1]]),
    ]
    v, f = [mesh.vertices_mm], [mesh.faces]
    n = mesh.n_vertices
    for sv, sf in specks:
        v.append(sv)
        f.append(n + np.array(sf))
        n += len(sv)
    write_mesh(Mesh(np.vstack(v), np.vstack(f), name="scan"), tmp_path / "plain.ply")
    write_mesh(Mesh(np.vstack(v[:1]), np.vstack(f[:1]), name="scan"), tmp_path / "specks0.ply")
    base, rep0 = read_scan_mesh(tmp_path / "specks0.ply", ReadScanParams())
    m, rep = read_scan_mesh(tmp_path / "plain.ply", ReadScanParams())
    assert rep["units"] == "mm" and rep["faces_read"] == mesh.n_faces + 7
    assert rep["pieces_dropped"] == rep0["pieces_dropped"] + 3 and rep["faces"] == rep0["faces"]
    assert m.n_vertices == base.n_vertices and np.all(m.vertices_mm.max(0) < hi + 1.0)
    assert np.all(m.vertices_mm.min(0) > lo - 1.0)


def _spiked(mesh: Mesh, height_mm: float, n: int = 20, seed: int = 1) -> tuple[Mesh, np.ndarray]:
    """``n`` random interior vertices (not on or next to a border, not neighbours of each other) moved
    ``height_mm`` along their normals."""
    rng = np.random.default_rng(seed)
    border = _border_vertices(mesh)
    near = border.copy()
    near[mesh.faces[border[mesh.faces].any(1)].ravel()] = True
    chosen: list[int] = []
    taken = near.copy()
    for i in rng.permutation(np.flatnonzero(~near)):
        if not taken[i]:
            chosen.append(int(i))
            taken[mesh.faces[(mesh.faces == i).any(1)].ravel()] = True
        if len(chosen) == n:
            break
    idx = np.array(chosen)
    v = mesh.vertices_mm.copy()
    v[idx] += height_mm * vertex_normals(mesh)[idx]
    return Mesh(v, mesh.faces, mesh.point_arrays, name=mesh.name), idx


def test_spikes_are_pulled_back_onto_the_surface_and_counted(tmp_path: Path, scan) -> None:
    """15 mm spikes (7 median edges of this ~2 mm scan; see the 8 mm test for why not fewer)."""
    mesh, _ = scan
    spiked, idx = _spiked(mesh, 15.0)
    out, count = remove_spikes(spiked, ReadScanParams().spike_ratio)
    moved = np.flatnonzero(np.any(out.vertices_mm != spiked.vertices_mm, axis=1))
    # exactly the spikes moved (their neighbours' means shift by ~15/6 mm, within their own threshold)
    assert count == len(idx) == 20 and np.array_equal(moved, np.sort(idx))
    # onto their neighbours' mean: within the chord sag of a 2 mm ring (~0.1 mm) + the 0.3 mm noise of the
    # ring from the surface the scan sampled; 1 mm leaves room
    d = point_to_surface_mm(out.vertices_mm[idx], mesh)
    print(f"15 mm spikes: {count} removed, back to {d.mean():.3f} mm mean / {d.max():.3f} mm max of the surface")
    assert d.max() < 1.0
    # through the reader, from a file
    write_mesh(spiked, tmp_path / "spiked.ply")
    _, rep = read_scan_mesh(tmp_path / "spiked.ply", ReadScanParams())
    assert rep["spikes_removed"] == 20


def test_8mm_spikes_on_a_2mm_scan_are_removed(scan) -> None:
    """8 mm spikes on a scan with 2.07 mm median edges are ~4 local edge lengths off their neighbours'
    mean, more than ``spike_ratio`` = 2.5: spikes by the documented rule."""
    mesh, _ = scan
    spiked, idx = _spiked(mesh, 8.0)
    out, count = remove_spikes(spiked, ReadScanParams().spike_ratio)
    assert count == 20
    assert point_to_surface_mm(out.vertices_mm[idx], mesh).max() < 1.0


def test_a_clean_scan_keeps_its_vertices(scan, phantom) -> None:
    """The noisy (σ 0.3 mm) scan and a noiseless one: no vertex is a spike, the borders' one-sided
    vertices (neck, hairline, nostrils) included."""
    mesh, _ = scan
    noiseless, _ = _simulate(phantom, noise_mm=0.0)
    for m, what in ((mesh, "σ 0.3 mm"), (noiseless, "noiseless")):
        out, count = remove_spikes(m, ReadScanParams().spike_ratio)
        print(f"clean scan ({what}): {count} of {m.n_vertices} vertices flagged as spikes")
        assert count == 0 and out is m
    # twice the noise: still at most a handful
    noisier, _ = _simulate(phantom, noise_mm=0.6)
    _, count = remove_spikes(noisier, ReadScanParams().spike_ratio)
    print(f"clean scan (σ 0.6 mm): {count} flagged")
    assert count <= 5


def test_small_holes_are_closed_and_the_big_openings_stay_open(tmp_path: Path, scan) -> None:
    mesh, _ = scan
    # punch a 6-face hole: the one-ring of an interior valence-6 vertex with no border vertex within
    # three rings (so the hole is a loop of its own, not merged with an opening)
    border = _border_vertices(mesh)
    valence = np.bincount(mesh.faces.ravel(), minlength=mesh.n_vertices)
    near = border.copy()
    for _ in range(3):
        near[mesh.faces[near[mesh.faces].any(1)].ravel()] = True
    c = int(np.flatnonzero((valence == 6) & ~near)[0])
    ring_faces = (mesh.faces == c).any(1)
    ring = np.setdiff1d(mesh.faces[ring_faces].ravel(), [c])
    assert ring_faces.sum() == 6 and len(ring) == 6
    write_mesh(Mesh(mesh.vertices_mm, mesh.faces[~ring_faces], name="scan"), tmp_path / "holed.ply")
    write_mesh(Mesh(mesh.vertices_mm, mesh.faces, name="scan"), tmp_path / "whole.ply")
    m0, rep0 = read_scan_mesh(tmp_path / "whole.ply", ReadScanParams())
    m, rep = read_scan_mesh(tmp_path / "holed.ply", ReadScanParams())
    print(f"holes closed: {rep0['holes_closed']} on the scan as simulated, {rep['holes_closed']} with the punched one")
    assert rep["holes_closed"] == rep0["holes_closed"] + 1
    # the punched hole is closed: its ring is on no border any more, and the fan's new centre (the ring's
    # centroid) lies where the punched-out vertex was: within the sag of a ~4 mm wide cap (~0.1 mm) plus
    # that vertex's own noise (σ 0.3 mm), which the centroid of its six neighbours does not share: < 1 mm
    at = cKDTree(m.vertices_mm).query(mesh.vertices_mm[ring])[1]
    assert not _border_vertices(m)[at].any()
    d_c, j_c = cKDTree(m.vertices_mm).query(mesh.vertices_mm[c])
    assert d_c < 1.0 and cKDTree(mesh.vertices_mm).query(m.vertices_mm[j_c])[0] > 1e-3  # a new vertex
    assert point_to_surface_mm(m.vertices_mm[j_c : j_c + 1], mesh)[0] < 1.0
    # the neck, the hairline and the back of the head (hundreds of boundary edges) stay open
    r0, r = mesh_report(m0), mesh_report(m)
    print(f"boundary edges after cleaning: {r0.boundary_edges} (as simulated), {r.boundary_edges} (punched)")
    assert r.boundary_edges == r0.boundary_edges > 200


# ----------------------------------------------------------------------------------- 4. the input


def test_the_input_file_is_never_modified(odd_read) -> None:
    _, before, after, *_ = odd_read
    assert set(before) == {"scan.ply", "scan.pose.json"}
    assert after == before  # same bytes, same size, same mtime, no file added beside it


# ----------------------------------------------------------------------------------- 5. the face check


def test_read_scan_refuses_a_box(tmp_path: Path) -> None:
    from vtkmodules.vtkFiltersCore import vtkTriangleFilter
    from vtkmodules.vtkFiltersSources import vtkTessellatedBoxSource

    box = vtkTessellatedBoxSource()
    box.SetBounds(0, 180, 0, 200, 0, 220)
    box.SetLevel(14)
    box.QuadsOff()
    tri = vtkTriangleFilter()
    tri.SetInputConnection(box.GetOutputPort())
    tri.Update()
    m = Mesh.from_vtk(tri.GetOutput(), "box")
    assert m.n_faces > 2000 and mesh_report(m).closed
    path = write_mesh(m, tmp_path / "box.stl")
    with pytest.raises(InputError) as exc:
        read_scan(InputPath(path, "scan"))
    msg = str(exc.value)
    print("box:", msg)
    assert str(path) in msg and "does not look like a face" in msg and exc.value.file == str(path)


def test_read_scan_finds_the_head_in_an_arbitrary_pose(odd_read) -> None:
    """The template is this phantom through our CT route (segmented, smoothed, decimated to 16k faces):
    placed by the true pose it explains 99.7 % of the scan, and from a landmark start the fit lands 0.2 mm
    (mean over its vertices) from the true place (next test). The scan sees only the front of the head (no
    back, top, under the chin), so any rotation error of the search grows with the lever arm across the whole
    template head (1° at 200 mm: 3.5 mm). The 8 mm bound is the brief's; the converged search is much
    closer (next test: within 2 mm of the landmark start; before the refinement rounds it stopped 7.1 mm,
    3.1° short).
    explained_fraction > 0.9: 9 in 10 scan samples within 6 mm of the placed template, normals agreeing."""
    *_, mesh, rep, pose = odd_read
    loc = rep["template_to_scan"]
    T = Similarity.from_dict(loc)
    dist = _template_distance(T, pose)
    print(f"search: template {dist:.2f} mm mean from its true place; {json.dumps(loc)}")
    assert loc["how"] == "search" and loc["explained_fraction"] > 0.9 and dist < 8.0
    assert 0.95 < T.scale < 1.05  # the template is this phantom's size
    assert rep["units"] == "mm" and rep["colour"] == "vertex colours" and mesh.n_faces == rep["faces"]


def test_locate_head_from_soft_landmarks(odd_read) -> None:
    """Seven soft landmarks of the template mapped by the true pose: the Umeyama start is all but exact and
    the refinement keeps it; within 1 mm mean (observed 0.2 mm: the template's own CT-route surface is a
    few tenths of a mm off the exact skin the scan sampled, with σ 0.3 mm noise)."""
    from stages.scan.register import locate_head

    *_, mesh, _rep, pose = odd_read
    loc = locate_head(mesh, landmarks=_true_landmarks(pose))
    dist = _template_distance(Similarity.from_dict(loc), pose)
    print(f"landmarks: template {dist:.2f} mm mean from its true place; {loc['how']}, {loc['explained_fraction']}")
    assert loc["how"].startswith("landmarks") and all(n in loc["how"] for n in SOFT)
    assert loc["explained_fraction"] > 0.9 and dist < 1.0


def _true_landmarks(pose: dict) -> dict[str, np.ndarray]:
    from stages.model.generic import load_generic

    R, t = np.array(pose["R_head_to_scanner"]), np.array(pose["t_mm"])
    tl = {p.name: np.asarray(p.position_mm) for p in load_generic().landmarks.points}
    return {name: R @ tl[name] + t for name in SOFT}


def test_the_search_converges_as_far_as_the_landmark_start(odd_read) -> None:
    """The search finds the right basin from this pose; refined in rounds until it stops moving
    (``stages.read_scan.head_search.refine_rounds``; 25 steps alone leave it 7 mm, 3° off, explained
    0.938 vs the truth's 0.997), it lands where the landmark start does (0.2 mm): within 2 mm."""
    from stages.scan.register import locate_head

    *_, mesh, rep, pose = odd_read
    search = rep["template_to_scan"]
    lm = locate_head(mesh, landmarks=_true_landmarks(pose))
    assert search["explained_fraction"] >= lm["explained_fraction"] - 0.01
    assert _template_distance(Similarity.from_dict(search), pose) < 2.0


# ----------------------------------------------------------------------------------- 6. symmetry plane


def _plane_error(n: np.ndarray, d: float, pose: dict) -> tuple[float, float]:
    """(angle in degrees between ``n`` and the true mid-sagittal normal, distance in mm of the head frame's
    origin from the plane n·p = d). The normal phantom is mirror-symmetric about its x = 0 plane, which
    holds the head origin: in the scanner frame the plane's normal is R[:, 0] and it passes through t. The
    offset is taken at the head, not as d itself: d is measured from the scanner's origin 0.9 m away,
    where 0.5° of tilt alone moves it by 8 mm."""
    R, t = np.array(pose["R_head_to_scanner"]), np.array(pose["t_mm"])
    return float(np.degrees(np.arccos(np.clip(n @ R[:, 0], -1, 1)))), float(n @ t - d)


def _guess(pose: dict, deg: float) -> tuple[np.ndarray, np.ndarray]:
    """A plane ``deg`` off the true one (turned about the head's vertical) and 3 mm off it: (normal, point)."""
    R, t = np.array(pose["R_head_to_scanner"]), np.array(pose["t_mm"])
    a = np.radians(deg)
    return np.cos(a) * R[:, 0] + np.sin(a) * R[:, 1], t + 3.0 * R[:, 0]


def test_symmetry_plane_from_the_located_pose(odd_read) -> None:
    """As ``plane_aligned`` uses it: from the pose ``locate_head`` found (its x axis ~1° off), the plane is
    within 0.5° and 0.5 mm; what is left is the σ 0.3 mm noise and the random hair patches, averaged
    over ~10^4 samples (observed < 0.2°, < 0.1 mm)."""
    from stages.scan.register import symmetry_plane

    *_, mesh, rep, pose = odd_read
    T = Similarity.from_dict(rep["template_to_scan"])
    start = _plane_error(T.rotation[:, 0], float(T.rotation[:, 0] @ T.translation_mm), pose)
    n, d, srep = symmetry_plane(mesh, T.rotation[:, 0], T.translation_mm)
    ang, off = _plane_error(n, d, pose)
    print(
        f"symmetry plane from the located pose ({start[0]:.2f}°, {start[1]:+.2f} mm): {ang:.3f}°, {off:+.3f} mm; {srep}"
    )
    assert abs(np.linalg.norm(n) - 1.0) < 1e-9 and ang < 0.5 and abs(off) < 0.5
    assert srep["matched_fraction"] > 0.95


def test_symmetry_plane_from_a_guess_2_degrees_off(scan_dir: Path, scan) -> None:
    from stages.scan.register import symmetry_plane

    _, pose = scan
    m, _ = read_scan_mesh(scan_dir / "scan_mm.ply", ReadScanParams())
    n, d, srep = symmetry_plane(m, *_guess(pose, 2.0))
    ang, off = _plane_error(n, d, pose)
    print(f"symmetry plane from 2° / 3 mm off: {ang:.3f}°, {off:+.3f} mm; {srep}")
    assert ang < 0.5 and abs(off) < 0.5


def test_symmetry_plane_from_a_guess_10_degrees_off(scan_dir: Path, scan) -> None:
    """10° off, the mirrored scan starts 20° from the scan; one round of 40 ICP steps ended ~4.7° short
    (matched 0.72); mirroring again in the plane found, round after round
    (``ScanRegistrationSettings.symmetry_rounds``), converges (observed 0.02°, 0.01 mm)."""
    from stages.scan.register import symmetry_plane

    _, pose = scan
    m, _ = read_scan_mesh(scan_dir / "scan_mm.ply", ReadScanParams())
    n, d, srep = symmetry_plane(m, *_guess(pose, 10.0))
    ang, off = _plane_error(n, d, pose)
    print(f"symmetry plane from 10° / 3 mm off: {ang:.3f}°, {off:+.3f} mm; {srep}")
    assert ang < 0.5 and abs(off) < 0.5
