"""The generic head model: skin and skull-part meshes with landmarks as vertex indices.

Built from the bundled ``normal`` phantom by our own CT route, as the paper
built its generic model from a CT, at modest face counts so
that fitting is fast. Rebuild with ``python -m stages.model.generic`` after
changing the CT route, the phantom or the landmark rules; a test checks that
the package data matches the rules' vocabulary.

The generic frame is the phantom's: LPS millimetres with the head frame's
axes (x to the patient's left, y posterior, z superior), origin between the
porions. The landmark rules' seeds (``stages/model/landmarks.py``) are
positions in this frame.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from pipeline.data import InputPath, Landmark, Landmarks, Mesh

__all__ = [
    "GENERIC_DIR",
    "GenericModel",
    "build_frontal_points",
    "build_generic",
    "frontal_point_faces",
    "load_generic",
]

log = logging.getLogger("headmodel.stages.model.generic")

GENERIC_DIR = Path(__file__).parent
GENERIC_FORMAT_VERSION = 1
# faces per surface of the template: enough for 1 mm landmark accuracy after the
# fit (mean edge ~3 mm on the skin), few enough to fit in seconds
TEMPLATE_FACES = {
    "skin": 16000,
    "cranium": 16000,
    "maxilla": 5000,
    "mandible": 8000,
    "teeth_upper": 2500,
    "teeth_lower": 2500,
}


@dataclass(frozen=True, eq=False)
class GenericModel:
    """The template: surfaces by name (``skin`` and skull parts) and landmarks (generic frame, mm).

    ``landmark_vertices``: landmark name -> (surface name, nearest vertex index);
    ``landmark_faces``: landmark name -> (surface name, face index, barycentric
    coordinates), the exact position on the template, which moves with the fit.
    """

    surfaces: dict[str, Mesh]
    landmarks: Landmarks
    landmark_vertices: dict[str, tuple[str, int]]
    landmark_faces: dict[str, tuple[str, int, tuple[float, float, float]]]
    source: dict

    def landmark_positions(self, surfaces: dict[str, Mesh]) -> dict[str, np.ndarray]:
        """Landmark positions on deformed copies of the template surfaces (same faces).

        A landmark on a surface keeps its face and barycentric coordinates; a construction point (sella,
        face -1) is carried by the deformation of its surface's vertices (:func:`~stages.model.register.warp_points`).

        Parameters
        ----------
        surfaces : dict of str to Mesh
            Deformed template surfaces by name, with the template's faces; landmarks of surfaces not
            given are left out.

        Returns
        -------
        dict of str to (3,) float64 ndarray
            Landmark name -> position (mm, the surfaces' frame).

        Examples
        --------
        >>> g = load_generic()
        >>> moved = g.landmark_positions({"skin": g.surfaces["skin"]})  # doctest: +SKIP
        >>> moved["Prn"]  # doctest: +SKIP
        array([  0.1, -112.4,  -18.9])
        """
        from stages.model.register import warp_points

        out = {}
        for name, (mesh, face, bary) in self.landmark_faces.items():
            if mesh not in surfaces:
                continue
            m = surfaces[mesh]
            if face >= 0:
                out[name] = np.asarray(bary) @ m.vertices_mm[m.faces[face]]
            else:
                p = np.asarray(self.landmarks[name].position_mm)
                out[name] = warp_points(p, self.surfaces[mesh].vertices_mm, m.vertices_mm)[0]
        return out


def load_generic(folder: Path | None = None) -> GenericModel:
    """Read the generic model (the package's, or one rebuilt into ``folder``).

    Loaded models are cached (two folders at most).

    Parameters
    ----------
    folder : pathlib.Path, optional
        A folder written by :func:`build_generic`; default the package's :data:`GENERIC_DIR`.

    Returns
    -------
    GenericModel
        Surfaces (``skin`` and the skull parts) and landmarks in the generic frame (mm).

    Examples
    --------
    >>> g = load_generic()
    >>> sorted(g.surfaces)
    ['cranium', 'mandible', 'maxilla', 'skin', 'teeth_lower', 'teeth_upper']
    """
    return _load(str(folder or GENERIC_DIR))


@lru_cache(maxsize=2)
def _load(folder: str) -> GenericModel:
    from stages.io.meshes import read_mesh

    d = Path(folder)
    index = json.loads((d / "generic.json").read_text())
    surfaces = {name: read_mesh(d / f).with_name(name) for name, f in index["surfaces"].items()}
    lms = Landmarks(tuple(Landmark(p["name"], tuple(p["position_mm"]), p["mesh"], 1.0) for p in index["landmarks"]))
    lv = {p["name"]: (p["mesh"], int(p["vertex"])) for p in index["landmarks"]}
    lf = {p["name"]: (p["mesh"], int(p["face"]), tuple(p["barycentric"])) for p in index["landmarks"]}
    return GenericModel(surfaces, lms, lv, lf, index["source"])


def frontal_point_faces(folder: Path | None = None) -> dict[str, tuple[int, tuple[float, float, float]]]:
    """The template skin's 63 frontal feature points (the paper's photo route, ``stages.photo.features``).

    Parameters
    ----------
    folder : pathlib.Path, optional
        The generic model's folder; default the package's.

    Returns
    -------
    dict of str to (int, (float, float, float))
        Name -> (face index, barycentric coordinates) on the template skin; {} when
        ``frontal_points.json`` is not built.
    """
    f = Path(folder or GENERIC_DIR) / "frontal_points.json"
    if not f.is_file():
        return {}
    doc = json.loads(f.read_text())
    return {p["name"]: (int(p["face"]), tuple(p["barycentric"])) for p in doc["points"]}


def build_frontal_points(out_dir: Path = GENERIC_DIR) -> dict[str, tuple[int, tuple[float, float, float]]]:
    """Annotate the template's 63 frontal feature points and write ``frontal_points.json``.

    The bundled phantom's exact points (as its photos define them, ``sample_volumes.photos``) are
    projected onto the template skin.

    Parameters
    ----------
    out_dir : pathlib.Path, optional
        The generic model's folder; default the package's.

    Returns
    -------
    dict of str to (int, (float, float, float))
        :func:`frontal_point_faces` of the file written.
    """
    from sample_volumes.anatomy import build_anatomy
    from sample_volumes.photos import Camera, frontal_feature_points_3d
    from sample_volumes.presets import preset_params
    from sample_volumes.surfaces import exact_surface
    from sample_volumes.truth_landmarks import phantom_landmarks
    from stages.mesh.query import MeshQuery

    an = build_anatomy(preset_params("normal").anatomy_shape())
    lms, _ = phantom_landmarks(an)
    exact = exact_surface(an.parts["skin"], "skin", step_mm=1.0)
    pts = frontal_feature_points_3d(an, lms, exact, Camera.frontal())
    skin = load_generic(out_dir).surfaces["skin"]
    q = MeshQuery(skin)
    rows = []
    for name, p in pts.items():
        face, bary, pos = q.closest(np.asarray(p, float))
        rows.append(
            {
                "name": name,
                "face": int(face),
                "barycentric": [round(float(x), 6) for x in bary],
                "position_mm": [round(float(x), 4) for x in pos],
                "truth_distance_mm": round(float(np.linalg.norm(pos - p)), 4),
            }
        )
    doc = {
        "format": "headmodel-generic-frontal-points",
        "source": "sample_volumes.photos.frontal_feature_points_3d on the bundled phantom (normal), frontal camera "
        "at 1 m, projected onto skin.vtp; the outline points are the silhouette of that view",
        "points": rows,
    }
    (out_dir / "frontal_points.json").write_text(json.dumps(doc, indent=1))
    return frontal_point_faces(out_dir)


def build_generic(out_dir: Path = GENERIC_DIR) -> GenericModel:
    """Run the CT route on the bundled phantom and write the template into ``out_dir``.

    The phantom's CT is read, segmented, contoured, smoothed and decimated (curvature-adaptive, to
    :data:`TEMPLATE_FACES`); its ground-truth landmarks are projected onto the meshes. The surfaces
    (VTP) and ``generic.json`` are written.

    Parameters
    ----------
    out_dir : pathlib.Path, optional
        Where to write; default the package's :data:`GENERIC_DIR`.

    Returns
    -------
    GenericModel
        The model as :func:`load_generic` reads it back.

    Raises
    ------
    RuntimeError
        The phantom's truth lacks landmarks of the vocabulary.

    Examples
    --------
    >>> g = build_generic(Path("/tmp/generic"))  # doctest: +SKIP
    """
    from pipeline.stage import load_stages
    from stages.ct.decimate import decimate
    from stages.ct.segment import segment_ct
    from stages.ct.surface import extract_surfaces, smooth_surfaces
    from stages.io.dicom import read_dicom
    from stages.io.landmark_files import read_landmarks
    from stages.io.meshes import write_mesh
    from stages.mesh.query import MeshQuery
    from stages.model.landmarks import LANDMARKS

    load_stages()
    root = Path(__file__).resolve().parents[3]
    vol = read_dicom(InputPath(root / "sample_volumes" / "normal" / "ct", "ct"))
    labels = segment_ct(vol)
    smooth = smooth_surfaces(extract_surfaces(vol, labels))
    surfaces, _ = decimate(smooth, target_faces=16000, surface_target_faces=TEMPLATE_FACES, adaptive="curvature")
    truth = read_landmarks(root / "sample_volumes" / "normal" / "truth" / "landmarks.csv")
    part_of = {r.name: r.part for r in LANDMARKS}
    lacking = sorted(set(part_of) - set(truth.names()))
    if lacking:
        raise RuntimeError(f"the bundled phantom's truth lacks landmarks {lacking}: regenerate it")
    out_dir.mkdir(parents=True, exist_ok=True)
    index_surfaces = {}
    for name, m in surfaces.items():
        f = f"{name}.vtp"
        write_mesh(m, out_dir / f)
        index_surfaces[name] = f
    queries = {k: MeshQuery(m) for k, m in surfaces.items()}
    lm_rows = []
    on_surface = {r.name: r.on_surface for r in LANDMARKS}
    for p in truth.points:
        mesh = surfaces[part_of[p.name]]
        face, bary, pos = queries[part_of[p.name]].closest(np.array(p.position_mm))
        if not on_surface[p.name]:
            # a construction point (sella): kept where it is, carried by the fit's deformation field
            face, bary, pos = -1, np.zeros(3), np.array(p.position_mm)
        v = int(mesh.faces[face][np.argmax(bary)])
        lm_rows.append(
            {
                "name": p.name,
                "mesh": part_of[p.name],
                "vertex": v,
                "face": int(face),
                "barycentric": [round(float(x), 6) for x in bary],
                "position_mm": [round(float(x), 4) for x in pos],
                "truth_distance_mm": round(float(np.linalg.norm(pos - np.array(p.position_mm))), 4),
            }
        )
    index = {
        "format": "headmodel-generic",
        "format_version": GENERIC_FORMAT_VERSION,
        "frame": "generic (phantom head frame, LPS axes, mm)",
        "surfaces": index_surfaces,
        "landmarks": lm_rows,
        "source": {
            "phantom": "sample_volumes/normal (bundled)",
            "built_by": "stages.model.generic.build_generic: read_dicom, segment_ct, extract_surfaces, "
            "smooth_surfaces, decimate (curvature-adaptive); landmarks: the phantom's ground truth "
            "(sample_volumes/normal/truth) projected onto these meshes (the paper's generic model was "
            "annotated by hand; ours by its exact definition)",
            "faces": {k: m.n_faces for k, m in surfaces.items()},
        },
    }
    (out_dir / "generic.json").write_text(json.dumps(index, indent=1))
    _load.cache_clear()
    log.info("generic model written to %s", out_dir)
    return load_generic(out_dir)
