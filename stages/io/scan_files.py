"""Read a face/head surface scan (PLY, OBJ with texture, STL, VTP): units, colour, cleaning.

Structured-light and photogrammetry scanners write metres, centimetres or
millimetres, in their own frame, with specks of floating geometry, spikes,
small holes and often a texture instead of vertex colours. The reader turns
all of that into one millimetre mesh with an ``rgb`` point array (uint8,
(N, 3)) where the file has colour:

- **units** by head size (the bounding-box diagonal of a face or head is
  150-500 mm): ``auto`` says which it detected; a size that fits no unit is
  an error naming the file (set ``units`` explicitly);
- **colour**: PLY/VTP vertex colours are kept; an OBJ's texture (``mtllib`` ->
  ``map_Kd``) is sampled at each vertex's texture coordinate;
- **cleaning**: pieces smaller than ``min_piece_fraction`` of the largest are
  dropped (scanner specks), spikes (a vertex far off the plane of its
  neighbours, relative to the local edge length) are pulled back onto their
  neighbours' mean, holes of at most ``max_hole_edges`` boundary edges
  (nostrils, speckle) are closed; the large openings (neck, hair, back of the
  head) stay open — the fit completes them.

Cropping to the head needs the head's frame and happens in the fit
(``stages/scan``). The input file is read, never written.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field

from pipeline.data import InputPath, Mesh
from pipeline.errors import InputError
from pipeline.stage import Params, stage
from stages.io.meshes import read_mesh
from stages.mesh.topology import close_small_holes, compact, component_labels
from stages.scan.register import HeadSearchSettings, locate_head

__all__ = ["ReadScanParams", "detect_units", "read_scan", "read_scan_mesh", "remove_spikes"]

log = logging.getLogger("headmodel.stages.io.scan_files")

SCAN_SUFFIXES = (".ply", ".obj", ".stl", ".vtp")
#: millimetres per unit; the bounding-box diagonal of a scanned face or head lies in this range (mm)
UNITS_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
HEAD_DIAGONAL_MM = (120.0, 600.0)


class ReadScanParams(Params):
    """How a surface scan is read and cleaned."""

    units: Literal["auto", "mm", "cm", "m"] = Field(
        "auto", description="The file's length unit; auto: from the head's size (bounding-box diagonal 120-600 mm)."
    )
    min_piece_fraction: float = Field(
        0.01, ge=0, le=1, description="Pieces with fewer faces than this fraction of the largest are dropped."
    )
    spike_ratio: float = Field(
        2.5,
        gt=0,
        description="A vertex farther than this many local edge lengths from its neighbours' mean is a spike.",
    )
    max_hole_edges: int = Field(30, ge=0, description="Holes with at most this many boundary edges are closed.")
    min_faces: int = Field(2000, ge=1, description="Fewer faces than this after cleaning: not a usable scan.")
    head_search: HeadSearchSettings = Field(
        default_factory=HeadSearchSettings,
        description="How the generic head is found in the scan, and how much of the scan it must explain for the "
        "scan to count as a face (stages.read_scan.head_search.min_explained_fraction).",
    )


def detect_units(vertices: np.ndarray, path: Path | None = None) -> tuple[str, float]:
    """The scan's length unit, from the size of a head.

    Units are tried in the order mm, m, cm: the first that makes the bounding-box diagonal lie in
    :data:`HEAD_DIAGONAL_MM` is taken.

    Parameters
    ----------
    vertices : (N, 3) float ndarray
        The scan's vertices, in the file's unit.
    path : pathlib.Path, optional
        The file, named in the error.

    Returns
    -------
    unit : {'mm', 'cm', 'm'}
        The detected unit.
    diagonal : float
        The bounding-box diagonal in that unit.

    Raises
    ------
    InputError
        No unit makes the scan head-sized.

    Examples
    --------
    >>> unit, diagonal = detect_units(np.array([[0.0, 0.0, 0.0], [0.15, 0.2, 0.12]]))
    >>> unit, round(diagonal, 3)
    ('m', 0.277)
    """
    diag = float(np.linalg.norm(np.ptp(vertices, axis=0)))
    lo, hi = HEAD_DIAGONAL_MM
    for unit in ("mm", "m", "cm"):  # mm first: most files are in mm
        if lo <= diag * UNITS_MM[unit] <= hi:
            return unit, diag
    raise InputError(
        path,
        f"the scan's bounding box ({diag:.4g} units across) is head-sized in none of mm, cm or m "
        f"(a face or head is {lo:.0f}-{hi:.0f} mm across).",
        "Check that it is a face/head scan, or set stages.read_scan.units.",
    )


def remove_spikes(mesh: Mesh, ratio: float) -> tuple[Mesh, int]:
    """Vertices farther than ``ratio`` local edge lengths from their neighbours' mean, moved onto it.

    The local length is the mean of the edges *opposite* the vertex in its faces (its ring), which a
    spike does not lengthen; border vertices are left alone (their neighbours lie to one side).

    Parameters
    ----------
    mesh : Mesh
        The scan (mm).
    ratio : float
        The spike threshold, in local edge lengths.

    Returns
    -------
    mesh : Mesh
        The mesh with the spikes moved (``mesh`` itself when there are none); faces and arrays kept.
    n_spikes : int
        The number of vertices moved.
    """
    v, f = mesh.vertices_mm, mesh.faces
    n = len(v)
    e_all = np.sort(np.vstack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    e, count = np.unique(e_all, axis=0, return_counts=True)
    border = np.zeros(n, bool)
    border[e[count == 1].ravel()] = True
    deg = np.bincount(e.ravel(), minlength=n).astype(float)
    s = np.zeros_like(v)
    np.add.at(s, e[:, 0], v[e[:, 1]])
    np.add.at(s, e[:, 1], v[e[:, 0]])
    ring = np.zeros(n)
    ring_n = np.zeros(n)
    for i in range(3):  # the edge opposite corner i of each face
        a, b = f[:, (i + 1) % 3], f[:, (i + 2) % 3]
        np.add.at(ring, f[:, i], np.linalg.norm(v[a] - v[b], axis=1))
        np.add.at(ring_n, f[:, i], 1.0)
    ok = (deg > 0) & (ring_n > 0)
    ref = np.where(ok, ring / np.maximum(ring_n, 1), 0.0)
    centre = np.where(ok[:, None], s / np.maximum(deg, 1)[:, None], v)
    spike = ok & ~border & (np.linalg.norm(v - centre, axis=1) > ratio * np.maximum(ref, 1e-9))
    if not spike.any():
        return mesh, 0
    out = v.copy()
    out[spike] = centre[spike]
    return Mesh(out, f, mesh.point_arrays, mesh.cell_arrays, mesh.name), int(spike.sum())


def _obj_texture(path: Path) -> Path | None:
    """The texture image an OBJ's material library names (first ``map_Kd``), if it exists."""
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return None
    m = re.search(r"^mtllib\s+(.+?)\s*$", text, re.M)
    if not m:
        return None
    mtl = path.parent / m.group(1)
    if not mtl.is_file():
        return None
    k = re.search(r"^\s*map_Kd\s+(?:-\S+\s+\S+\s+)*(.+?)\s*$", mtl.read_text(errors="replace"), re.M)
    if not k:
        return None
    tex = mtl.parent / k.group(1)
    return tex if tex.is_file() else None


def _sample_texture(tex: Path, uv: np.ndarray) -> np.ndarray:
    """RGB (N, 3) uint8 of the texture image at texture coordinates ``uv`` (N, 2), origin bottom-left."""
    import SimpleITK as sitk

    img = sitk.GetArrayFromImage(sitk.ReadImage(str(tex)))  # (rows, cols[, channels])
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    h, w = img.shape[:2]
    col = np.clip(np.rint(uv[:, 0] * (w - 1)), 0, w - 1).astype(int)
    row = np.clip(np.rint((1.0 - uv[:, 1]) * (h - 1)), 0, h - 1).astype(int)
    return np.asarray(img[row, col, :3], np.uint8)


def _merge_duplicates(mesh: Mesh) -> Mesh:
    """Vertices at the same place merged (OBJ readers split vertices at texture seams)."""
    key, first, inverse = np.unique(np.round(mesh.vertices_mm, 6), axis=0, return_index=True, return_inverse=True)
    if len(key) == len(mesh.vertices_mm):
        return mesh
    arrays = {k: a[first] for k, a in mesh.point_arrays.items()}
    return Mesh(mesh.vertices_mm[first], inverse.ravel()[mesh.faces], arrays, mesh.cell_arrays, mesh.name)


def _colours(mesh: Mesh, path: Path) -> np.ndarray | None:
    for name in ("rgb", "RGB", "RGBA", "Colors", "colors"):
        a = mesh.point_arrays.get(name)
        if a is not None and a.ndim == 2 and a.shape[1] >= 3:
            a = a[:, :3]
            if np.issubdtype(a.dtype, np.floating) and float(np.nanmax(a, initial=0.0)) <= 1.0:
                a = a * 255.0
            return np.clip(np.rint(a), 0, 255).astype(np.uint8)
    uv = mesh.point_arrays.get("TCoords")
    if uv is None and path.suffix.lower() == ".obj":  # VTK names an OBJ's texture coordinates after its material
        uv = next((a for a in mesh.point_arrays.values() if a.ndim == 2 and a.shape[1] == 2 and a.dtype.kind == "f"),
                  None)  # fmt: skip
    if path.suffix.lower() == ".obj" and uv is not None:
        tex = _obj_texture(path)
        if tex is not None:
            try:
                return _sample_texture(tex, np.asarray(uv, float)[:, :2])
            except RuntimeError as exc:
                log.warning("the scan's texture %s could not be read (%s): no colour", tex.name, exc)
    return None


def read_scan_mesh(path: Path, params: ReadScanParams) -> tuple[Mesh, dict[str, Any]]:
    """The scan in millimetres (scanner frame), cleaned, with ``rgb`` when the file has colour; and a report.

    Vertices at the same place are merged, pieces smaller than ``min_piece_fraction`` of the largest
    dropped, the unit detected or taken from the parameters and converted to mm, spikes removed and
    small holes closed (a hole's new centre vertex takes its nearest vertex's colour).

    Parameters
    ----------
    path : pathlib.Path
        The scan file (``.ply``, ``.obj``, ``.stl``, ``.vtp``).
    params : ReadScanParams
        The reading and cleaning settings.

    Returns
    -------
    mesh : Mesh
        The cleaned scan named ``scan``, vertices (N, 3) float64 mm in the scanner's frame, point array
        ``rgb`` (N, 3) uint8 when the file has vertex colours or an OBJ texture.
    report : dict
        ``units``, ``units_detected``, ``faces_read``, ``pieces_dropped``, ``spikes_removed``,
        ``holes_closed``, ``faces``, ``colour`` and ``extent_mm`` (3 floats, mm).

    Raises
    ------
    InputError
        Not a scan format, unreadable, head-sized in no unit, or fewer than ``min_faces`` faces
        after cleaning.
    """
    if path.suffix.lower() not in SCAN_SUFFIXES:
        raise InputError(path, f"'{path.suffix}' is not a surface-scan format.", f"Give one of {SCAN_SUFFIXES}.")
    raw = read_mesh(path, "scan")
    rgb = _colours(raw, path)
    m = Mesh(raw.vertices_mm, raw.faces, {} if rgb is None else {"rgb": rgb}, name="scan")
    m = _merge_duplicates(m)
    # specks first (a speck far away would make the head look bigger); nothing here depends on the unit
    n_comp, lab = component_labels(m.faces, m.n_vertices)
    if n_comp > 1:
        size = np.bincount(lab[m.faces[:, 0]], minlength=n_comp)
        keep = size[lab[m.faces[:, 0]]] >= params.min_piece_fraction * size.max()
        dropped = int((size[size > 0] < params.min_piece_fraction * size.max()).sum())
        m = compact(m, keep)
    else:
        dropped = 0
    if params.units == "auto":
        unit, diag = detect_units(m.vertices_mm, path)
        if unit != "mm":
            log.warning("scan units detected from the head's size: %s (%.3g %s across) -> converted to mm",
                        unit, diag, unit)  # fmt: skip
        else:
            log.info("scan units detected from the head's size: mm (%.0f mm across)", diag)
    else:
        unit = params.units
    scale = UNITS_MM[unit]
    m = Mesh(m.vertices_mm * scale, m.faces, m.point_arrays, name="scan")
    rep: dict[str, Any] = {
        "units": unit, "units_detected": params.units == "auto", "faces_read": raw.n_faces, "pieces_dropped": dropped,
    }  # fmt: skip
    m, rep["spikes_removed"] = remove_spikes(m, params.spike_ratio)
    if params.max_hole_edges:
        n_before, arrays = m.n_vertices, m.point_arrays
        m, rep["holes_closed"] = close_small_holes(m, params.max_hole_edges)
        if arrays and m.n_vertices > n_before:  # a closed hole's centre takes its nearest vertex's colour
            from scipy.spatial import cKDTree

            _, j = cKDTree(m.vertices_mm[:n_before]).query(m.vertices_mm[n_before:])
            arrays = {k: np.concatenate([a, a[j]]) for k, a in arrays.items()}
        m = Mesh(m.vertices_mm, m.faces, arrays, name="scan")
    if m.n_faces < params.min_faces:
        raise InputError(
            path,
            f"after cleaning, the scan has {m.n_faces} faces (fewer than {params.min_faces}): not a usable face scan.",
            "Give the full-resolution scan of the face.",
        )
    rep["faces"] = m.n_faces
    rep["colour"] = "vertex colours" if "rgb" in m.point_arrays else "none"
    ext = np.ptp(m.vertices_mm, axis=0)
    rep["extent_mm"] = [round(float(x), 1) for x in ext]
    return m, rep


@stage(
    name="read_scan",
    version="2",
    params=ReadScanParams,
    consumes={"scan": "input.scan", "landmarks": "input.landmarks?"},
    produces=("scan_surface", "report.scan"),
)
def read_scan(
    scan: InputPath, params: ReadScanParams, landmarks: InputPath | None = None
) -> tuple[Mesh, dict[str, Any]]:
    """A face/head surface scan in mm (its own frame), cleaned, coloured, checked to be a face.

    The check registers the generic head to it (``stages.scan.register.locate_head``, any pose;
    from the user's landmarks when 3 or more are given, in the scan's frame in mm): a mesh the
    template's face does not fit is refused here, naming the file, so that a run can fall back to
    another route.

    Parameters
    ----------
    scan : InputPath
        The scan file (``input.scan``).
    params : ReadScanParams
        Units, cleaning and head-search settings.
    landmarks : InputPath, optional
        The user's landmarks (``input.landmarks``), in the scan's frame (mm).

    Returns
    -------
    scan_surface : Mesh
        The cleaned scan (mm, scanner frame), with ``rgb`` (N, 3) uint8 where the file has colour.
    report : dict
        :func:`read_scan_mesh`'s report and ``template_to_scan``, the pose of the generic head in the
        scan (with ``mean_distance_mm``).

    Raises
    ------
    InputError
        The file cannot be read or cleaned into a usable scan (:func:`read_scan_mesh`), or it does not
        look like a face scan.

    Examples
    --------
    >>> from pipeline.data import InputPath
    >>> from stages.io.scan_files import read_scan
    >>> scan, report = read_scan(InputPath(Path("data/s01/face.ply"), "scan"), units="mm")  # doctest: +SKIP
    >>> report["faces"], report["colour"]  # doctest: +SKIP
    (184310, 'vertex colours')
    """
    from stages.io.landmark_files import read_landmarks

    path = Path(scan.path)
    mesh, rep = read_scan_mesh(path, params)
    given = None
    if landmarks is not None:
        given = {p.name: np.asarray(p.position_mm) for p in read_landmarks(landmarks.path).points}
    try:
        pose = locate_head(mesh, given, params.head_search)
    except ValueError as exc:
        raise InputError(
            path, f"this does not look like a face scan: {exc}.",
            "Give a scan of the face; for a scan that holds much besides the head (shoulders, a chair), crop it or "
            "lower stages.read_scan.head_search.min_explained_fraction.",
        ) from None  # fmt: skip
    rep["template_to_scan"] = pose
    log.info(
        "scan: %d faces, units %s, %s; %d pieces dropped, %d spikes, %d holes closed; face found (%.2f mm mean)",
        rep["faces"], rep["units"], rep["colour"], rep["pieces_dropped"], rep["spikes_removed"],
        rep.get("holes_closed", 0), pose["mean_distance_mm"],
    )  # fmt: skip
    return mesh, rep
