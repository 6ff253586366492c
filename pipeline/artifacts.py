"""Saving and loading data objects for the stage cache.

One folder per artefact: ``artifact.json`` says what type it is, the rest are
fast, lossless files (``.mha`` for images, ``.npz`` for arrays). These are
cache files, not user outputs (those are VTP/NRRD/STL, written by I/O stages).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import SimpleITK as sitk

from pipeline.data import (
    Cephalogram,
    HeadModel,
    ImagePoints,
    LabelMap,
    Landmarks,
    Mesh,
    Photo,
    SeriesInfo,
    TetMesh,
    Trajectory,
    Volume,
)

__all__ = ["load_artifact", "save_artifact"]


def _save_mesh(m: Mesh, d: Path) -> None:
    arrays = {"vertices_mm": m.vertices_mm, "faces": m.faces}
    arrays.update({f"p_{k}": v for k, v in m.point_arrays.items()})
    arrays.update({f"c_{k}": v for k, v in m.cell_arrays.items()})
    np.savez(d / "mesh.npz", **arrays)
    (d / "mesh.json").write_text(json.dumps({"name": m.name}))


def _load_mesh(d: Path) -> Mesh:
    with np.load(d / "mesh.npz") as z:
        p = {k[2:]: z[k] for k in z.files if k.startswith("p_")}
        c = {k[2:]: z[k] for k in z.files if k.startswith("c_")}
        name = json.loads((d / "mesh.json").read_text())["name"]
        return Mesh(z["vertices_mm"], z["faces"], p, c, name)


def _points_doc(p: ImagePoints) -> dict[str, Any]:
    return {"points_px": {k: list(v) for k, v in p.points_px.items()}, "spacing": p.pixel_spacing_mm}


def _points_obj(doc: dict[str, Any] | None) -> ImagePoints | None:
    if doc is None:
        return None
    spacing = None if doc["spacing"] is None else tuple(doc["spacing"])
    return ImagePoints({k: (float(a), float(b)) for k, (a, b) in doc["points_px"].items()}, spacing)


def save_artifact(obj: Any, d: Path) -> None:
    """Write a data object into the (new, empty) cache folder ``d``.

    The folder gets ``artifact.json`` naming the object's type and lossless files for its content:
    ``image.mha`` for volumes and label maps, ``.npz`` for mesh, tet-mesh, trajectory and image
    arrays, JSON for landmarks and metadata. A :class:`~pipeline.data.HeadModel` is saved as its skin,
    its skull dict and ``model.json``; a dict of data objects one sub-folder per item; anything else as
    JSON.

    Parameters
    ----------
    obj : Volume, LabelMap, Mesh, TetMesh, Landmarks, HeadModel, Trajectory, Cephalogram, Photo, dict or JSON value
        The artefact to save. A dict whose values are all meshes, volumes, label maps, landmarks,
        cephalograms or photos is saved item by item; any other object must be JSON-serialisable.
    d : pathlib.Path
        The folder to write into; created (with its parents) if needed.

    Raises
    ------
    TypeError
        When ``obj`` is none of the data objects and not JSON-serialisable.
    """
    d.mkdir(parents=True, exist_ok=True)
    if isinstance(obj, Volume):
        kind = "Volume"
        sitk.WriteImage(obj.image, str(d / "image.mha"), useCompression=False)
        (d / "info.json").write_text(json.dumps(obj.info.to_dict()))
    elif isinstance(obj, LabelMap):
        kind = "LabelMap"
        sitk.WriteImage(obj.image, str(d / "image.mha"), useCompression=False)
        (d / "labels.json").write_text(
            json.dumps({"labels": {str(k): v for k, v in obj.labels.items()}, "min_hu": obj.min_hu})
        )
    elif isinstance(obj, Mesh):
        kind = "Mesh"
        _save_mesh(obj, d)
    elif isinstance(obj, TetMesh):
        kind = "TetMesh"
        np.savez(
            d / "tet.npz",
            nodes_mm=obj.nodes_mm,
            tets=obj.tets,
            region=obj.region,
            hanging=obj.hanging,
            **{f"t_{k}": v for k, v in obj.surface_tags.items()},
        )
    elif isinstance(obj, Landmarks):
        kind = "Landmarks"
        (d / "landmarks.json").write_text(json.dumps(obj.to_dict()))
    elif isinstance(obj, HeadModel):
        kind = "HeadModel"
        save_artifact(obj.skin, d / "skin")
        save_artifact(obj.skull, d / "skull")
        (d / "model.json").write_text(json.dumps(obj.meta()))
    elif isinstance(obj, Trajectory):
        kind = "Trajectory"
        np.savez(
            d / "trajectory.npz", times_s=obj.times_s, skin_mm=obj.skin_mm, skin_faces=obj.skin_faces,
            skin_vertex=obj.skin_vertex, **{f"m_{k}": v for k, v in obj.part_motion.items()},
        )  # fmt: skip
        (d / "trajectory.json").write_text(json.dumps({"name": obj.name, "landmarks": obj.landmarks, "info": obj.info}))
    elif isinstance(obj, Cephalogram):
        kind = "Cephalogram"
        np.savez(d / "image.npz", image=obj.image, **{f"c_{i}": v for i, v in enumerate(obj.contours_px.values())})
        meta = {k: getattr(obj, k) for k in ("view", "pixel_spacing_mm", "source_midsagittal_mm", "source_film_mm")}
        meta.update(geometry=obj.geometry, provenance=obj.provenance, contours=list(obj.contours_px))
        meta["points"] = None if obj.points is None else _points_doc(obj.points)
        (d / "ceph.json").write_text(json.dumps(meta))
    elif isinstance(obj, Photo):
        kind = "Photo"
        np.savez(d / "image.npz", image=obj.image, **{f"c_{i}": v for i, v in enumerate(obj.contours_px.values())})
        meta = {"view": obj.view, "mm_per_px": obj.mm_per_px, "camera": obj.camera, "provenance": obj.provenance}
        meta["contours"] = list(obj.contours_px)
        meta["points"] = None if obj.points is None else _points_doc(obj.points)
        (d / "photo.json").write_text(json.dumps(meta))
    elif isinstance(obj, dict) and all(
        isinstance(v, Mesh | Volume | LabelMap | Landmarks | Cephalogram | Photo) for v in obj.values()
    ):
        kind = "dict"
        keys = list(obj)
        for i, k in enumerate(keys):
            save_artifact(obj[k], d / f"item{i:03d}")
        (d / "keys.json").write_text(json.dumps(keys))
    else:
        kind = "json"
        (d / "value.json").write_text(json.dumps(obj))
    (d / "artifact.json").write_text(json.dumps({"type": kind}))


def load_artifact(d: Path) -> Any:
    """Read back what :func:`save_artifact` wrote into ``d``.

    Parameters
    ----------
    d : pathlib.Path
        An artefact folder holding ``artifact.json``.

    Returns
    -------
    object
        The data object (or dict of them, or JSON value) that was saved, equal in content.

    Raises
    ------
    ValueError
        When ``artifact.json`` names an unknown type.
    """
    kind = json.loads((d / "artifact.json").read_text())["type"]
    if kind == "Volume":
        return Volume(
            sitk.ReadImage(str(d / "image.mha")), SeriesInfo.from_dict(json.loads((d / "info.json").read_text()))
        )
    if kind == "LabelMap":
        meta = json.loads((d / "labels.json").read_text())
        labels = {int(k): v for k, v in meta["labels"].items()}
        return LabelMap(sitk.ReadImage(str(d / "image.mha")), labels, meta["min_hu"])
    if kind == "Mesh":
        return _load_mesh(d)
    if kind == "TetMesh":
        with np.load(d / "tet.npz") as z:
            tags = {k[2:]: z[k] for k in z.files if k.startswith("t_")}
            hanging = z["hanging"] if "hanging" in z.files else np.zeros((0, 3), np.int64)
            return TetMesh(z["nodes_mm"], z["tets"], z["region"], tags, hanging)
    if kind == "Landmarks":
        return Landmarks.from_dict(json.loads((d / "landmarks.json").read_text()))
    if kind == "HeadModel":
        meta = json.loads((d / "model.json").read_text())
        return HeadModel.from_meta(meta, load_artifact(d / "skin"), load_artifact(d / "skull"))
    if kind == "Trajectory":
        meta = json.loads((d / "trajectory.json").read_text())
        with np.load(d / "trajectory.npz") as z:
            motion = {k[2:]: z[k] for k in z.files if k.startswith("m_")}
            return Trajectory(
                meta["name"], z["times_s"], z["skin_mm"], z["skin_faces"], z["skin_vertex"], motion,
                {k: int(v) for k, v in meta["landmarks"].items()}, meta["info"],
            )  # fmt: skip
    if kind == "Cephalogram":
        meta = json.loads((d / "ceph.json").read_text())
        with np.load(d / "image.npz") as z:
            image = z["image"]
            contours = {k: z[f"c_{i}"] for i, k in enumerate(meta["contours"])}
        return Cephalogram(
            image, meta["view"], tuple(meta["pixel_spacing_mm"]), meta["source_midsagittal_mm"],
            meta["source_film_mm"], _points_obj(meta["points"]), meta["geometry"], contours, meta["provenance"],
        )  # fmt: skip
    if kind == "Photo":
        meta = json.loads((d / "photo.json").read_text())
        with np.load(d / "image.npz") as z:
            image = z["image"]
            contours = {k: z[f"c_{i}"] for i, k in enumerate(meta.get("contours", []))}
        return Photo(
            image, meta["view"], meta["mm_per_px"], _points_obj(meta["points"]), contours, meta.get("camera"),
            meta.get("provenance", {}),
        )  # fmt: skip
    if kind == "dict":
        keys = json.loads((d / "keys.json").read_text())
        return {k: load_artifact(d / f"item{i:03d}") for i, k in enumerate(keys)}
    if kind == "json":
        return json.loads((d / "value.json").read_text())
    raise ValueError(f"unknown cached artefact type '{kind}' in {d}")
