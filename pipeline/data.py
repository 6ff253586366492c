"""The typed data objects passed between stages.

Conventions (see docs/design.md):

* physical space is DICOM/ITK **LPS, millimetres**; points are ``(x, y, z)``;
* arrays from ``SimpleITK.GetArrayFromImage`` are indexed ``(z, y, x)``;
* every array carries its geometry; units are in the names.

All objects are frozen dataclasses. Numpy arrays inside them are made
read-only so that a stage cannot change another stage's input by accident;
SimpleITK images cannot be frozen, so stages must copy before modifying.

Every object has :meth:`content_hash`, a digest of its content (not its
identity), which the runner uses for caching and provenance. Saving and
loading for the cache lives in :mod:`pipeline.artifacts`.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import SimpleITK as sitk

__all__ = [
    "SKULL_PART_NAMES",
    "TISSUE_LABELS",
    "Cephalogram",
    "HeadModel",
    "ImagePoints",
    "InputPath",
    "LabelMap",
    "Landmark",
    "Landmarks",
    "Mesh",
    "Muscle",
    "Photo",
    "SeriesInfo",
    "TetMesh",
    "Trajectory",
    "Volume",
    "hash_array",
    "hash_json",
]


# The tissue label table every route and the phantom share (LabelMap.labels
# holds the subset a label map uses). "bone" is the undivided skeleton, before
# the parts are separated. The docs list it value by value (docs/design.md,
# docs/routes/ct.md, sample_volumes/README.md, stages/ct/segment.py's module
# docstring); tests/test_label_table.py checks those lists against it.
TISSUE_LABELS: dict[int, str] = {
    0: "background",
    1: "soft_tissue",
    2: "cranium",
    3: "maxilla",
    4: "mandible",
    5: "teeth_upper",
    6: "teeth_lower",
    7: "air_cavity",
    8: "metal",
    9: "bone",
    10: "neck_bones",
}
#: the skull's parts, each its own label and surface, in the label table's order
SKULL_PART_NAMES: tuple[str, ...] = tuple(TISSUE_LABELS[k] for k in range(2, 7))


def _new_hash() -> Any:
    return hashlib.blake2b(digest_size=16)


def hash_array(h: Any, a: np.ndarray) -> None:
    """Feed dtype, shape and bytes of an array into hash ``h``."""
    a = np.ascontiguousarray(a)
    h.update(f"{a.dtype.str}{a.shape}".encode())
    if a.size:  # memoryview cannot cast an empty array (an empty mesh part): its shape says it all
        h.update(memoryview(a).cast("B"))


def hash_json(obj: Any) -> str:
    """Digest of a JSON-serialisable object, independent of key order."""
    h = _new_hash()
    h.update(json.dumps(obj, sort_keys=True, default=str).encode())
    return h.hexdigest()


def _frozen(a: Any, dtype: Any) -> np.ndarray:
    arr = np.array(a, dtype=dtype, copy=True)
    arr.setflags(write=False)
    return arr


def _image_geometry(img: sitk.Image) -> dict[str, Any]:
    return {
        "size_xyz": list(img.GetSize()),
        "spacing_mm": list(img.GetSpacing()),
        "origin_lps_mm": list(img.GetOrigin()),
        "direction": list(img.GetDirection()),
        "pixel_type": img.GetPixelIDTypeAsString(),
    }


class _ImageVoxels:
    """The voxel buffer of an image, holding the image: numpy arrays made from it keep it alive.

    SimpleITK's ``GetArrayViewFromImage`` does not: its view reads freed memory once the image is
    garbage (``segment_ct(v).array_zyx()`` returned labels that later allocations overwrote).
    """

    def __init__(self, image: sitk.Image):
        view = sitk.GetArrayViewFromImage(image)
        self.image = image
        self.__array_interface__ = {**view.__array_interface__, "data": (view.__array_interface__["data"][0], True)}


def image_view_zyx(image: sitk.Image) -> np.ndarray:
    """A read-only numpy view of an image's voxels, indexed (z, y, x), that keeps the image alive."""
    return np.asarray(_ImageVoxels(image))


def _hash_image(h: Any, img: sitk.Image) -> None:
    h.update(json.dumps(_image_geometry(img), sort_keys=True).encode())
    hash_array(h, image_view_zyx(img))


# --------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class InputPath:
    """A file or folder given in the run file's ``inputs`` (a run input artefact).

    Its content hash covers the names, sizes and bytes of every file under
    it, so a cached result is reused only while the input is unchanged.
    """

    path: Path
    kind: str

    def files(self) -> list[Path]:
        """Regular files under the path, sorted (a file is its own list)."""
        if self.path.is_file():
            return [self.path]
        if self.path.is_dir():
            return sorted(p for p in self.path.rglob("*") if p.is_file())
        return []

    def content_hash(self) -> str:
        h = _new_hash()
        h.update(self.kind.encode())
        base = self.path if self.path.is_dir() else self.path.parent
        for f in self.files():
            h.update(str(f.relative_to(base)).encode())
            h.update(f.stat().st_size.to_bytes(8, "little"))
            with open(f, "rb") as fh:
                while chunk := fh.read(1 << 22):
                    h.update(chunk)
        return h.hexdigest()


# -------------------------------------------------------------------- volumes


@dataclass(frozen=True)
class SeriesInfo:
    """De-identified description of an image series.

    Only what the pipeline needs crosses the reader: no names, IDs, dates or
    UIDs. ``notes`` records what the reader had to do to the geometry
    (resampling over uneven spacing, undoing gantry tilt, ...); ``selection`` which series of the
    folder was read, why, and why not the others.
    """

    modality: str = "CT"
    manufacturer: str = ""
    model: str = ""
    convolution_kernel: str = ""
    slice_thickness_mm: float | None = None
    patient_position: str = ""
    series_description: str = ""
    n_files: int = 0
    gantry_tilt_deg: float = 0.0
    notes: tuple[str, ...] = ()
    #: which series of the folder was read and why, and why not each other one
    selection: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["notes"] = list(self.notes)
        d["selection"] = list(self.selection)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SeriesInfo:
        d = dict(d)
        d["notes"] = tuple(d.get("notes", ()))
        d["selection"] = tuple(d.get("selection", ()))
        return cls(**d)


@dataclass(frozen=True, eq=False)
class Volume:
    """A scalar 3D image in LPS millimetres, e.g. a CT in Hounsfield units.

    Parameters
    ----------
    image : SimpleITK image; for CT, pixel values are HU (int16).
    info : de-identified series description.
    """

    image: sitk.Image
    info: SeriesInfo = field(default_factory=SeriesInfo)

    @property
    def spacing_mm(self) -> tuple[float, float, float]:
        """Voxel spacing (x, y, z) in mm."""
        return tuple(self.image.GetSpacing())  # type: ignore[return-value]

    @property
    def shape_zyx(self) -> tuple[int, int, int]:
        """Array shape as numpy sees it, (z, y, x)."""
        return tuple(reversed(self.image.GetSize()))  # type: ignore[return-value]

    def array_zyx(self) -> np.ndarray:
        """A read-only numpy view of the voxels, indexed (z, y, x)."""
        return image_view_zyx(self.image)

    def geometry(self) -> dict[str, Any]:
        return _image_geometry(self.image)

    def content_hash(self) -> str:
        h = _new_hash()
        h.update(b"Volume")
        _hash_image(h, self.image)
        h.update(json.dumps(self.info.to_dict(), sort_keys=True).encode())
        return h.hexdigest()


@dataclass(frozen=True, eq=False)
class LabelMap:
    """A uint8 label image on a volume's grid, with its label table.

    ``labels`` maps label value -> tissue name (0 is always background/air).
    ``min_hu`` maps a tissue name to the HU a voxel needs to belong to it,
    where the map came from thresholds (so surfaces can follow the same
    iso-value with sub-voxel accuracy).
    """

    image: sitk.Image
    labels: dict[int, str]
    min_hu: dict[str, int] = field(default_factory=dict)

    def array_zyx(self) -> np.ndarray:
        """A read-only numpy view of the labels, indexed (z, y, x)."""
        return image_view_zyx(self.image)

    def value(self, name: str) -> int:
        """Label value of a tissue name; ``KeyError`` if it is not in the table."""
        for v, n in self.labels.items():
            if n == name:
                return v
        raise KeyError(f"label '{name}' not in table {self.labels}")

    def content_hash(self) -> str:
        h = _new_hash()
        h.update(b"LabelMap")
        _hash_image(h, self.image)
        h.update(json.dumps({str(k): v for k, v in sorted(self.labels.items())}).encode())
        h.update(json.dumps(self.min_hu, sort_keys=True).encode())
        return h.hexdigest()


# --------------------------------------------------------------------- meshes


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle surface in LPS millimetres.

    Parameters
    ----------
    vertices_mm : (N, 3) float64, points (x, y, z).
    faces : (M, 3) int32, vertex indices, counter-clockwise seen from outside.
    point_arrays, cell_arrays : named per-vertex (N, ...) / per-face (M, ...) data.
    name : what the surface is (``skin``, ``skull``, ``mandible`` ...).
    """

    vertices_mm: np.ndarray
    faces: np.ndarray
    point_arrays: dict[str, np.ndarray] = field(default_factory=dict)
    cell_arrays: dict[str, np.ndarray] = field(default_factory=dict)
    name: str = ""

    def __post_init__(self) -> None:
        v = _frozen(self.vertices_mm, np.float64).reshape(-1, 3)
        f = _frozen(self.faces, np.int32).reshape(-1, 3)
        object.__setattr__(self, "vertices_mm", v)
        object.__setattr__(self, "faces", f)
        object.__setattr__(self, "point_arrays", {k: _frozen(a, a.dtype) for k, a in self.point_arrays.items()})
        object.__setattr__(self, "cell_arrays", {k: _frozen(a, a.dtype) for k, a in self.cell_arrays.items()})
        if len(f) and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(f"mesh '{self.name}': face index out of range 0..{len(v) - 1}")
        for k, a in self.point_arrays.items():
            if len(a) != len(v):
                raise ValueError(f"mesh '{self.name}': point array '{k}' has {len(a)} rows, not {len(v)}")
        for k, a in self.cell_arrays.items():
            if len(a) != len(f):
                raise ValueError(f"mesh '{self.name}': cell array '{k}' has {len(a)} rows, not {len(f)}")

    @property
    def n_vertices(self) -> int:
        return len(self.vertices_mm)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    def with_name(self, name: str) -> Mesh:
        return Mesh(self.vertices_mm, self.faces, self.point_arrays, self.cell_arrays, name)

    def content_hash(self) -> str:
        h = _new_hash()
        h.update(b"Mesh" + self.name.encode())
        hash_array(h, self.vertices_mm)
        hash_array(h, self.faces)
        for k in sorted(self.point_arrays):
            h.update(b"p" + k.encode())
            hash_array(h, self.point_arrays[k])
        for k in sorted(self.cell_arrays):
            h.update(b"c" + k.encode())
            hash_array(h, self.cell_arrays[k])
        return h.hexdigest()

    # Converters live here because every stage and test needs them; they move
    # data, they do no processing.
    def to_vtk(self) -> Any:
        """A ``vtkPolyData`` copy of the mesh, with its named arrays."""
        from vtkmodules.util import numpy_support as ns
        from vtkmodules.vtkCommonCore import vtkPoints
        from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData

        pd = vtkPolyData()
        pts = vtkPoints()
        pts.SetData(ns.numpy_to_vtk(np.ascontiguousarray(self.vertices_mm), deep=True))
        pd.SetPoints(pts)
        cells = vtkCellArray()
        offsets = np.arange(0, 3 * self.n_faces + 1, 3, dtype=np.int64)
        conn = np.ascontiguousarray(self.faces.astype(np.int64).ravel())
        cells.SetData(ns.numpy_to_vtkIdTypeArray(offsets, deep=True), ns.numpy_to_vtkIdTypeArray(conn, deep=True))
        pd.SetPolys(cells)
        for k, a in self.point_arrays.items():
            va = ns.numpy_to_vtk(np.ascontiguousarray(a), deep=True)
            va.SetName(k)
            pd.GetPointData().AddArray(va)
        for k, a in self.cell_arrays.items():
            va = ns.numpy_to_vtk(np.ascontiguousarray(a), deep=True)
            va.SetName(k)
            pd.GetCellData().AddArray(va)
        return pd

    @classmethod
    def from_vtk(cls, pd: Any, name: str = "") -> Mesh:
        """Build a mesh from a ``vtkPolyData`` of triangles (other cells are an error)."""
        from vtkmodules.util import numpy_support as ns

        n_pts = pd.GetNumberOfPoints()
        verts = ns.vtk_to_numpy(pd.GetPoints().GetData()).astype(np.float64) if n_pts else np.zeros((0, 3))
        polys = pd.GetPolys()
        if pd.GetNumberOfStrips() or pd.GetNumberOfLines():
            raise ValueError(f"mesh '{name}': polydata has strips or lines; triangulate first")
        if polys.GetNumberOfCells():
            offsets = ns.vtk_to_numpy(polys.GetOffsetsArray())
            if not np.all(np.diff(offsets) == 3):
                raise ValueError(f"mesh '{name}': polydata has non-triangle polygons; triangulate first")
            faces = ns.vtk_to_numpy(polys.GetConnectivityArray()).reshape(-1, 3)
        else:
            faces = np.zeros((0, 3), np.int32)
        parrays = {}
        for i in range(pd.GetPointData().GetNumberOfArrays()):
            arr = pd.GetPointData().GetArray(i)
            if arr is not None and arr.GetName():
                parrays[arr.GetName()] = ns.vtk_to_numpy(arr).copy()
        carrays = {}
        for i in range(pd.GetCellData().GetNumberOfArrays()):
            arr = pd.GetCellData().GetArray(i)
            if arr is not None and arr.GetName():
                carrays[arr.GetName()] = ns.vtk_to_numpy(arr).copy()
        return cls(verts, faces, parrays, carrays, name)


@dataclass(frozen=True, eq=False)
class TetMesh:
    """A tetrahedral mesh in LPS millimetres.

    nodes_mm : (N, 3) float64; tets : (T, 4) int32 (positive orientation);
    region : (T,) int32 region label per tet; surface_tags : name -> node indices;
    hanging : (H, 3) int64 rows (node, a, b): a node in the middle of the edge a-b of a larger tet (a
    locally refined mesh), whose displacement is the mean of a's and b's (keeps the mesh conforming).
    """

    nodes_mm: np.ndarray
    tets: np.ndarray
    region: np.ndarray
    surface_tags: dict[str, np.ndarray] = field(default_factory=dict)
    hanging: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))

    def __post_init__(self) -> None:
        object.__setattr__(self, "nodes_mm", _frozen(self.nodes_mm, np.float64).reshape(-1, 3))
        object.__setattr__(self, "tets", _frozen(self.tets, np.int32).reshape(-1, 4))
        object.__setattr__(self, "region", _frozen(self.region, np.int32).reshape(-1))
        object.__setattr__(self, "surface_tags", {k: _frozen(v, np.int64) for k, v in self.surface_tags.items()})
        object.__setattr__(self, "hanging", _frozen(self.hanging, np.int64).reshape(-1, 3))

    def content_hash(self) -> str:
        h = _new_hash()
        h.update(b"TetMesh")
        for a in (self.nodes_mm, self.tets, self.region):
            hash_array(h, a)
        if len(self.hanging):  # (only a refined mesh hashes its hanging nodes)
            h.update(b"hanging")
            hash_array(h, self.hanging)
        for k in sorted(self.surface_tags):
            h.update(k.encode())
            hash_array(h, self.surface_tags[k])
        return h.hexdigest()


# ------------------------------------------------------------------ landmarks


@dataclass(frozen=True)
class Landmark:
    """A named 3D point (LPS mm) with where it came from and how sure we are (0..1)."""

    name: str
    position_mm: tuple[float, float, float]
    source: str = ""
    confidence: float = 1.0


@dataclass(frozen=True)
class Landmarks:
    """An ordered set of named 3D landmarks (names from the shared vocabulary).

    missing : name -> reason, for landmarks that were looked for and not found
    (outside the field of view, no surface there); never invented.
    """

    points: tuple[Landmark, ...] = ()
    missing: dict[str, str] = field(default_factory=dict)

    def __getitem__(self, name: str) -> Landmark:
        for p in self.points:
            if p.name == name:
                return p
        raise KeyError(name)

    def names(self) -> list[str]:
        return [p.name for p in self.points]

    def as_array_mm(self) -> np.ndarray:
        """(K, 3) float64 positions in the order of :attr:`points`."""
        return np.array([p.position_mm for p in self.points], dtype=np.float64).reshape(-1, 3)

    def __contains__(self, name: object) -> bool:
        return any(p.name == name for p in self.points)

    def get(self, name: str) -> Landmark | None:
        for p in self.points:
            if p.name == name:
                return p
        return None

    def to_dict(self) -> dict[str, Any]:
        return {"points": [asdict(p) for p in self.points], "missing": dict(self.missing)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Landmarks:
        pts = tuple(
            Landmark(p["name"], tuple(float(v) for v in p["position_mm"]), p.get("source", ""), p["confidence"])
            for p in d["points"]
        )
        return cls(pts, dict(d.get("missing", {})))

    def content_hash(self) -> str:
        return hash_json(self.to_dict())


@dataclass(frozen=True)
class ImagePoints:
    """Named 2D points on an image, in pixels (column x, row y), with pixel spacing in mm."""

    points_px: dict[str, tuple[float, float]]
    pixel_spacing_mm: tuple[float, float] | None = None

    def content_hash(self) -> str:
        return hash_json({"p": self.points_px, "s": self.pixel_spacing_mm})


@dataclass(frozen=True, eq=False)
class Cephalogram:
    """A radiograph with its cephalostat geometry and 2D landmarks.

    view : ``lateral`` or ``pa``; image : (rows, cols) array; ``source_midsagittal_mm``
    is L1 and ``source_film_mm`` L2 of the paper's eq. 3; ``geometry`` the full
    projection (:class:`stages.ceph.geometry.CephView` as a dict: source, film
    point and axes in the cephalostat frame, pixel spacing, principal point);
    ``contours_px`` named polylines (K, 2) in pixels (column, row);
    ``provenance`` says where each geometry value came from.
    """

    image: np.ndarray
    view: str
    pixel_spacing_mm: tuple[float, float]
    source_midsagittal_mm: float = 1524.0
    source_film_mm: float = 1674.0
    points: ImagePoints | None = None
    geometry: dict[str, Any] | None = None
    contours_px: dict[str, np.ndarray] = field(default_factory=dict)
    provenance: dict[str, str] = field(default_factory=dict)

    def content_hash(self) -> str:
        h = _new_hash()
        hash_array(h, self.image)
        h.update(
            json.dumps(
                [self.view, self.pixel_spacing_mm, self.source_midsagittal_mm, self.source_film_mm, self.geometry]
            ).encode()
        )
        if self.points is not None:
            h.update(self.points.content_hash().encode())
        for k in sorted(self.contours_px):
            h.update(k.encode())
            hash_array(h, np.asarray(self.contours_px[k], np.float64))
        return h.hexdigest()


@dataclass(frozen=True, eq=False)
class Photo:
    """A colour photograph (rows, cols, 3) uint8 with its view, scale and 2D points.

    view : ``frontal`` or ``profile``; mm_per_px : the scale where the points lie
    (the eye corners' plane for a frontal photo, the mid-sagittal plane for a
    profile), None when unknown; camera : ``distance_mm`` and ``focal_px`` when
    known (perspective correction), else None; points : named points (px);
    contours_px : named polylines (K, 2) px (the profile's front contour);
    provenance : how each was obtained (no patient identifier).
    """

    image: np.ndarray
    view: str
    mm_per_px: float | None = None
    points: ImagePoints | None = None
    contours_px: dict[str, np.ndarray] = field(default_factory=dict)
    camera: dict[str, float] | None = None
    provenance: dict[str, Any] = field(default_factory=dict)

    def content_hash(self) -> str:
        h = _new_hash()
        hash_array(h, self.image)
        h.update(json.dumps([self.view, self.mm_per_px, self.camera, self.provenance], sort_keys=True).encode())
        if self.points is not None:
            h.update(self.points.content_hash().encode())
        for k in sorted(self.contours_px):
            h.update(k.encode())
            hash_array(h, np.asarray(self.contours_px[k], float))
        return h.hexdigest()


# ----------------------------------------------------------------- head model


@dataclass(frozen=True)
class Muscle:
    """A muscle attached by vertex indices: origin on a skull part, insertion on the skin.

    Radial muscles pull their insertion vertices toward the origin; sphincters
    (``kind == "sphincter"``) contract their insertion ring (ordered vertex
    indices) toward ``centre_mm``. ``influence_radius_mm``: zone of influence
    around the insertion (Waters-style falloff); ``stiffness`` in N/mm;
    ``max_shortening``: the largest contraction as a fraction of rest length
    (C_r = 1); ``action_units``: FACS AUs it serves.
    """

    name: str
    kind: str  # "radial" or "sphincter"
    origin_part: str
    origin_vertices: tuple[int, ...]
    insertion_vertices: tuple[int, ...]
    stiffness: float = 1.0
    max_shortening: float = 0.3
    influence_radius_mm: float = 15.0
    action_units: tuple[int, ...] = ()
    centre_mm: tuple[float, float, float] | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Muscle:
        c = d.get("centre_mm")
        return cls(
            name=d["name"],
            kind=d["kind"],
            origin_part=d["origin_part"],
            origin_vertices=tuple(int(v) for v in d["origin_vertices"]),
            insertion_vertices=tuple(int(v) for v in d["insertion_vertices"]),
            stiffness=float(d["stiffness"]),
            max_shortening=float(d["max_shortening"]),
            influence_radius_mm=float(d.get("influence_radius_mm", 15.0)),
            action_units=tuple(int(v) for v in d.get("action_units", ())),
            centre_mm=None if c is None else (float(c[0]), float(c[1]), float(c[2])),
        )


@dataclass(frozen=True)
class ModelLandmark:
    """A landmark of the assembled model: a vertex of one of its meshes, and where it was found."""

    name: str
    mesh: str  # "skin" or a skull part name
    vertex: int
    position_mm: tuple[float, float, float]
    confidence: float = 1.0
    source: str = ""


@dataclass(frozen=True, eq=False)
class SoftTissueSprings:
    """Springs from skull vertices along the bone normal to the skin (the paper's soft-tissue layer).

    All arrays have one row per spring: ``part`` (N,) index into ``parts``,
    ``skull_vertex`` (N,) vertex of that part, ``skin_vertex`` (N,) skin vertex
    nearest the ray's hit, ``rest_length_mm`` (N,), ``stiffness`` (N,) N/mm.
    """

    parts: tuple[str, ...]
    part: np.ndarray
    skull_vertex: np.ndarray
    skin_vertex: np.ndarray
    rest_length_mm: np.ndarray
    stiffness: np.ndarray

    def __post_init__(self) -> None:
        for k, dt in (("part", np.int32), ("skull_vertex", np.int64), ("skin_vertex", np.int64)):
            object.__setattr__(self, k, _frozen(getattr(self, k), dt).reshape(-1))
        for k in ("rest_length_mm", "stiffness"):
            object.__setattr__(self, k, _frozen(getattr(self, k), np.float64).reshape(-1))
        n = len(self.part)
        if any(len(getattr(self, k)) != n for k in ("skull_vertex", "skin_vertex", "rest_length_mm", "stiffness")):
            raise ValueError("soft-tissue spring arrays differ in length")

    def __len__(self) -> int:
        return len(self.part)

    def to_dict(self) -> dict[str, Any]:
        return {
            "parts": list(self.parts),
            "part": self.part.tolist(),
            "skull_vertex": self.skull_vertex.tolist(),
            "skin_vertex": self.skin_vertex.tolist(),
            "rest_length_mm": [round(float(v), 4) for v in self.rest_length_mm],
            "stiffness": [round(float(v), 6) for v in self.stiffness],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SoftTissueSprings:
        return cls(
            tuple(d["parts"]), d["part"], d["skull_vertex"], d["skin_vertex"], d["rest_length_mm"], d["stiffness"]
        )

    def content_hash(self) -> str:
        return hash_json(self.to_dict())


@dataclass(frozen=True, eq=False)
class HeadModel:
    """The layered head model every route ends in (docs/design.md).

    skin : the skin surface (point array ``region`` holds each vertex's region
    index into ``regions``); skull : part name -> surface (``cranium``,
    ``maxilla``, ``mandible``, ``teeth_upper``, ``teeth_lower``, or ``skull``
    while parts are not separated); landmarks : name -> vertex of a mesh;
    muscles; springs : the soft-tissue layer; regions : skin region name ->
    stiffness (N/mm per spring); frame : the head frame (origin_mm, x, y, z
    in LPS); route and accuracy_class : where it came from; missing : what
    could not be built, name -> reason (``landmark:Me``, ``muscle:mentalis_L``).
    """

    skin: Mesh
    skull: dict[str, Mesh]
    route: str
    accuracy_class: str
    landmarks: dict[str, ModelLandmark] = field(default_factory=dict)
    muscles: tuple[Muscle, ...] = ()
    springs: SoftTissueSprings | None = None
    regions: dict[str, float] = field(default_factory=dict)
    frame: dict[str, list[float]] | None = None
    missing: dict[str, str] = field(default_factory=dict)

    def meta(self) -> dict[str, Any]:
        """Everything but the meshes, as JSON-ready data (``model.json`` adds file names and reports)."""
        return {
            "route": self.route,
            "accuracy_class": self.accuracy_class,
            "frame": self.frame,
            "landmarks": {k: asdict(v) for k, v in self.landmarks.items()},
            "muscles": [m.to_dict() for m in self.muscles],
            "soft_tissue_springs": None if self.springs is None else self.springs.to_dict(),
            "regions": dict(self.regions),
            "missing": dict(self.missing),
        }

    @classmethod
    def from_meta(cls, meta: dict[str, Any], skin: Mesh, skull: dict[str, Mesh]) -> HeadModel:
        lms = {}
        for k, v in meta.get("landmarks", {}).items():
            lms[k] = ModelLandmark(
                v["name"], v["mesh"], int(v["vertex"]), tuple(float(x) for x in v["position_mm"]),
                float(v.get("confidence", 1.0)), v.get("source", ""),
            )  # fmt: skip
        sp = meta.get("soft_tissue_springs")
        return cls(
            skin=skin,
            skull=skull,
            route=meta["route"],
            accuracy_class=meta["accuracy_class"],
            landmarks=lms,
            muscles=tuple(Muscle.from_dict(m) for m in meta.get("muscles", [])),
            springs=None if sp is None else SoftTissueSprings.from_dict(sp),
            regions={k: float(v) for k, v in meta.get("regions", {}).items()},
            frame=meta.get("frame"),
            missing=dict(meta.get("missing", {})),
        )

    def content_hash(self) -> str:
        h = _new_hash()
        h.update(self.skin.content_hash().encode())
        for k in sorted(self.skull):
            h.update(k.encode() + self.skull[k].content_hash().encode())
        h.update(hash_json(self.meta()).encode())
        return h.hexdigest()


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A simulated motion of the skin (an expression), frame by frame.

    times_s : (T,); skin_mm : (T, N, 3) LPS positions of the simulated skin
    nodes, whose faces are ``skin_faces`` (F, 3) (the model's skin, with the
    oral fissure cut open: ``skin_vertex`` (N,) maps each node to the model
    skin vertex it came from); part_motion : part name -> (T, 4, 4) rigid
    motion of a moved skull part (the mandible); landmarks : skin landmark
    name -> node index; info : JSON-ready facts (contractions, jaw, solver).
    """

    name: str
    times_s: np.ndarray
    skin_mm: np.ndarray
    skin_faces: np.ndarray
    skin_vertex: np.ndarray
    part_motion: dict[str, np.ndarray] = field(default_factory=dict)
    landmarks: dict[str, int] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "times_s", _frozen(self.times_s, np.float64).reshape(-1))
        object.__setattr__(self, "skin_mm", _frozen(self.skin_mm, np.float64))
        object.__setattr__(self, "skin_faces", _frozen(self.skin_faces, np.int64).reshape(-1, 3))
        object.__setattr__(self, "skin_vertex", _frozen(self.skin_vertex, np.int64).reshape(-1))
        object.__setattr__(
            self, "part_motion", {k: _frozen(v, np.float64).reshape(-1, 4, 4) for k, v in self.part_motion.items()}
        )
        if self.skin_mm.shape != (len(self.times_s), len(self.skin_vertex), 3):
            raise ValueError(f"skin_mm has shape {self.skin_mm.shape}, expected (T, N, 3) for T times, N nodes")

    def frame(self, i: int) -> Mesh:
        """Frame ``i``'s skin as a Mesh, with point arrays ``displacement_mm`` (N, 3) from frame 0."""
        d = self.skin_mm[i] - self.skin_mm[0]
        return Mesh(
            self.skin_mm[i], self.skin_faces,
            {"displacement_mm": d, "displacement_magnitude_mm": np.linalg.norm(d, axis=1)}, {}, "skin",
        )  # fmt: skip

    def landmark_track_mm(self, name: str) -> np.ndarray:
        """(T, 3) positions of a skin landmark over the frames."""
        return np.asarray(self.skin_mm[:, self.landmarks[name]])

    def content_hash(self) -> str:
        h = _new_hash()
        for a in (self.times_s, self.skin_mm, self.skin_faces, self.skin_vertex):
            hash_array(h, a)
        for k in sorted(self.part_motion):
            h.update(k.encode())
            hash_array(h, self.part_motion[k])
        h.update(hash_json({"name": self.name, "landmarks": self.landmarks, "info": self.info}).encode())
        return h.hexdigest()


def content_hash(obj: Any) -> str:
    """Content digest of a data object, or of a dict / tuple of them."""
    if hasattr(obj, "content_hash"):
        return str(obj.content_hash())
    if isinstance(obj, dict):
        return hash_json({str(k): content_hash(v) for k, v in obj.items()})
    if isinstance(obj, list | tuple):
        return hash_json([content_hash(v) for v in obj])
    return hash_json(obj)
