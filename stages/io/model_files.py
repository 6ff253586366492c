"""Write the ``model/`` folder and the ``exports/`` of a run (DESIGN.md "Run folder layout").

These are sink stages: the runner gives them the (staging) run folder and
never caches them; everything they write lands atomically with the run.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any, Literal

import SimpleITK as sitk
from pydantic import Field

from pipeline.data import HeadModel, LabelMap, Mesh
from pipeline.stage import Params, stage
from stages.io.meshes import write_mesh
from stages.mesh.topology import mesh_report

log = logging.getLogger("headmodel.stages.io.model_files")

MODEL_FORMAT_VERSION = 1


def mesh_filename(part: str) -> str:
    """File name of a model surface: ``skin.vtp``, ``skull_cranium.vtp``, ``teeth_upper.vtp``."""
    if part == "skin":
        return "skin.vtp"
    if part.startswith("teeth_") or part == "skull":
        return f"{part}.vtp"
    return f"skull_{part}.vtp"


def model_surfaces(model: HeadModel) -> dict[str, Mesh]:
    """Every surface of the model by part name, skin first."""
    return {"skin": model.skin, **model.skull}


class WriteModelParams(Params):
    """No parameters yet."""


@stage(
    name="write_model",
    version="1",
    params=WriteModelParams,
    consumes={"model": "head_model", "labels": "labels?"},
    produces=("written.model",),
    sink=True,
)
def write_model(model: HeadModel, labels: LabelMap | None, params: WriteModelParams, out_dir: Path) -> dict[str, Any]:
    """Write ``model/``: surfaces as VTP, ``labels.nrrd`` (CT route) and the ``model.json`` index.

    Returns
    -------
    dict : files written and a topology report per surface (closed, manifold, outward).
    """
    mdir = out_dir / "model"
    mdir.mkdir(parents=True, exist_ok=True)
    meshes: dict[str, Any] = {}
    for part, mesh in model_surfaces(model).items():
        fname = mesh_filename(part)
        write_mesh(mesh, mdir / fname)
        rep = mesh_report(mesh)
        if not rep.ok:
            log.warning(
                "%s is not a clean closed surface: %d boundary edges, %d non-manifold edges, %d non-manifold vertices",
                fname,
                rep.boundary_edges,
                rep.nonmanifold_edges,
                rep.nonmanifold_vertices,
            )
        meshes[part] = {"file": fname, **rep.to_dict()}
    files = [f"model/{m['file']}" for m in meshes.values()]
    if labels is not None:
        img = sitk.Cast(labels.image, sitk.sitkUInt8)
        sitk.WriteImage(img, str(mdir / "labels.nrrd"), useCompression=True)
        (mdir / "labels.json").write_text(
            json.dumps(
                {"labels": {str(k): v for k, v in sorted(labels.labels.items())}, "min_hu": labels.min_hu}, indent=2
            )
        )
        files += ["model/labels.nrrd", "model/labels.json"]
    index = {
        "format": "headmodel-model",
        "format_version": MODEL_FORMAT_VERSION,
        "units": "mm",
        "frame": "LPS",
        "route": model.route,
        "accuracy_class": model.accuracy_class,
        "meshes": meshes,
        "landmarks": {k: {"mesh": m, "vertex": i} for k, (m, i) in model.landmarks.items()},
        "muscles": [vars(m) for m in model.muscles],
        "missing": list(model.missing),
        "labels": "labels.nrrd" if labels is not None else None,
    }
    (mdir / "model.json").write_text(json.dumps(index, indent=2))
    files.append("model/model.json")
    return {"files": files, "meshes": meshes}


class ExportParams(Params):
    """Extra surface formats written to ``exports/``."""

    formats: list[Literal["stl", "ply", "obj"]] = Field(
        default_factory=lambda: ["stl"], description="Formats to export every surface in ([] for none)."
    )


@stage(
    name="export_meshes",
    version="1",
    params=ExportParams,
    consumes={"model": "head_model"},
    produces=("written.exports",),
    sink=True,
)
def export_meshes(model: HeadModel, params: ExportParams, out_dir: Path) -> dict[str, Any]:
    """Write every model surface to ``exports/`` in the requested formats (STL by default)."""
    files = []
    for fmt in params.formats:
        for part, mesh in model_surfaces(model).items():
            name = Path(mesh_filename(part)).with_suffix(f".{fmt}").name
            write_mesh(mesh, out_dir / "exports" / name)
            files.append(f"exports/{name}")
    return {"files": files}
