"""Write the ``model/`` folder and the ``exports/`` of a run (the run folder's layout: docs/design.md).

These are sink stages: the runner gives them the (staging) run folder and
never caches them; everything they write lands atomically with the run.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any, Literal

import numpy as np
import SimpleITK as sitk
from pydantic import Field

from pipeline.atomic import atomic_path, write_text_atomic
from pipeline.data import HeadModel, LabelMap, Landmark, Landmarks, Mesh
from pipeline.errors import InputError
from pipeline.stage import Params, stage
from pipeline.toolkit_logs import vtk_errors_raise
from stages.io.landmark_files import write_landmarks_csv, write_markups_json
from stages.io.meshes import read_mesh, write_mesh
from stages.mesh.topology import mesh_report
from stages.model.assemble import muscle_lines
from stages.model.landmarks import RULES

log = logging.getLogger("headmodel.stages.io.model_files")

MODEL_FORMAT_VERSION = 2


def mesh_filename(part: str) -> str:
    """File name of a model surface: ``skin.vtp``, ``skull_cranium.vtp``, ``teeth_upper.vtp``.

    Parameters
    ----------
    part : str
        ``skin``, a skull part name, or ``skull`` (parts not separated).

    Returns
    -------
    str
        The VTP file name in ``model/``.

    Examples
    --------
    >>> mesh_filename("mandible"), mesh_filename("teeth_lower"), mesh_filename("skin")
    ('skull_mandible.vtp', 'teeth_lower.vtp', 'skin.vtp')
    """
    if part == "skin":
        return "skin.vtp"
    if part.startswith("teeth_") or part == "skull":
        return f"{part}.vtp"
    return f"skull_{part}.vtp"


def model_surfaces(model: HeadModel) -> dict[str, Mesh]:
    """Every surface of the model by part name, skin first.

    Parameters
    ----------
    model : HeadModel
        The model.

    Returns
    -------
    dict of str to Mesh
        ``skin`` then the skull parts in the model's order.
    """
    return {"skin": model.skin, **model.skull}


class WriteModelParams(Params):
    """The ``write_model`` stage has no parameters."""


@stage(
    name="write_model",
    version="3",
    params=WriteModelParams,
    consumes={"model": "head_model", "labels": "labels?", "assembly": "report.assembly?", "qc": "report.qc?"},
    produces=("written.model",),
    sink=True,
)
def write_model(
    model: HeadModel,
    labels: LabelMap | None,
    params: WriteModelParams,
    out_dir: Path,
    assembly: dict[str, Any] | None = None,
    qc: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Write the run's ``model/`` folder: surfaces, muscles, landmarks, label map and index.

    Every surface as VTP (with a warning for one that is not closed, manifold and outward),
    ``muscles.vtp``, the landmarks as markups JSON and CSV (mesh, vertex, confidence, source),
    ``labels.nrrd`` and ``labels.json`` (CT route) and the ``model.json`` index: everything
    :func:`read_model` needs to load it back (LPS, mm).

    Parameters
    ----------
    model : HeadModel
        The assembled model (``head_model``).
    labels : LabelMap or None
        The CT route's label map (``labels``), else None.
    params : WriteModelParams
        No parameters.
    out_dir : pathlib.Path
        The (staging) run folder.
    assembly : dict, optional
        The assembly's checks (``report.assembly``), recorded in ``model.json``'s ``checks``.
    qc : dict, optional
        The model's checks (``report.qc``, :func:`stages.model.qc.check_model`), recorded as
        ``model.json``'s ``qc``; its accuracy class (lowered by failed checks) is the model's.

    Returns
    -------
    dict
        ``files``: the paths written, relative to ``out_dir``; ``meshes``: per surface its file and
        topology report (closed, manifold, outward, ...).

    Examples
    --------
    >>> from stages.io.model_files import read_model, write_model
    >>> record = write_model(model, None, out_dir=Path("runs/ct"))  # doctest: +SKIP
    >>> record["files"][:2]  # doctest: +SKIP
    ['model/skin.vtp', 'model/skull_cranium.vtp']
    >>> read_model("runs/ct").route  # doctest: +SKIP
    'ct'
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
    if model.muscles:
        write_muscles_vtp(model, mdir / "muscles.vtp")
        files.append("model/muscles.vtp")
    if model.landmarks:
        lms = Landmarks(tuple(Landmark(k, v.position_mm, v.source, v.confidence) for k, v in model.landmarks.items()))
        extra = {
            k: {"mesh": v.mesh, "vertex": v.vertex, "confidence": v.confidence, "source": v.source}
            for k, v in model.landmarks.items()
        }
        descriptions = {k: RULES[k].description for k in model.landmarks if k in RULES}
        write_markups_json(lms, mdir / "landmarks.mrk.json", descriptions)
        write_landmarks_csv(lms, mdir / "landmarks.csv", extra)
        files += ["model/landmarks.mrk.json", "model/landmarks.csv"]
    index = {
        "format": "headmodel-model",
        "format_version": MODEL_FORMAT_VERSION,
        "units": "mm",
        "coordinates": "LPS",
        "meshes": meshes,
        **model.meta(),
        "labels": "labels.nrrd" if labels is not None else None,
        "checks": assembly or {},
    }
    if qc is not None:
        index["qc"] = qc
        index["accuracy_class"] = qc["accuracy_class"]
    write_text_atomic(mdir / "model.json", json.dumps(index, indent=1))
    files.append("model/model.json")
    return {"files": files, "meshes": meshes}


def write_muscles_vtp(model: HeadModel, path: Path) -> Path:
    """Write the model's muscles as VTP polylines.

    One polyline cell per muscle: radial origin -> insertion (centroids of their vertices),
    sphincters as closed rings; cell arrays ``name`` (string), ``kind`` (0 radial, 1 sphincter),
    ``stiffness_n_per_mm``, ``max_shortening``, ``influence_radius_mm``. The file is written
    atomically.

    Parameters
    ----------
    model : HeadModel
        The model whose muscles are written.
    path : pathlib.Path
        The destination (``muscles.vtp``).

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    ToolkitError
        VTK reported an error while writing.
    OSError
        The file could not be written.
    """
    from vtkmodules.util import numpy_support as ns
    from vtkmodules.vtkCommonCore import vtkPoints, vtkStringArray
    from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData, vtkPolyLine
    from vtkmodules.vtkIOXML import vtkXMLPolyDataWriter

    pts = vtkPoints()
    lines = vtkCellArray()
    names = vtkStringArray()
    names.SetName("name")
    num = {k: [] for k in ("kind", "stiffness_n_per_mm", "max_shortening", "influence_radius_mm")}
    for m, poly in zip(model.muscles, muscle_lines(model), strict=True):
        line = vtkPolyLine()
        line.GetPointIds().SetNumberOfIds(len(poly))
        for j, p in enumerate(poly):
            line.GetPointIds().SetId(j, pts.InsertNextPoint(*map(float, p)))
        lines.InsertNextCell(line)
        names.InsertNextValue(m.name)
        num["kind"].append(1 if m.kind == "sphincter" else 0)
        num["stiffness_n_per_mm"].append(m.stiffness)
        num["max_shortening"].append(m.max_shortening)
        num["influence_radius_mm"].append(m.influence_radius_mm)
    pd = vtkPolyData()
    pd.SetPoints(pts)
    pd.SetLines(lines)
    pd.GetCellData().AddArray(names)
    for k, v in num.items():
        arr = ns.numpy_to_vtk(np.asarray(v, np.int32 if k == "kind" else np.float64), deep=True)
        arr.SetName(k)
        pd.GetCellData().AddArray(arr)
    w = vtkXMLPolyDataWriter()
    w.SetInputData(pd)
    w.SetDataModeToBinary()
    with atomic_path(path) as tmp, vtk_errors_raise(f"writing {path.name}"):
        w.SetFileName(str(tmp))
        if not w.Write():
            raise OSError(f"could not write {path}")
    return path


def read_model(folder: str | Path) -> HeadModel:
    """Load a ``model/`` folder (or the run folder holding it) back into a :class:`HeadModel`.

    Parameters
    ----------
    folder : str or pathlib.Path
        A run folder or its ``model/`` folder.

    Returns
    -------
    HeadModel
        Skin, skull parts (read from their VTP files), landmarks, muscles, springs, regions, frame and
        what is missing, as written by :func:`write_model` (LPS mm).

    Raises
    ------
    InputError
        ``model.json`` is missing, not valid JSON or not a model index (named), or a surface file
        cannot be read.

    Examples
    --------
    >>> model = read_model("runs/ct")  # doctest: +SKIP
    >>> sorted(model.skull)  # doctest: +SKIP
    ['cranium', 'mandible', 'maxilla', 'teeth_lower', 'teeth_upper']
    """
    d = Path(folder)
    if (d / "model" / "model.json").exists():
        d = d / "model"
    index_path = d / "model.json"
    if not index_path.exists():
        raise InputError(index_path, "there is no model.json here.", "Give a run folder or its model/ folder.")
    try:
        index = json.loads(index_path.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(
            index_path, f"not valid JSON ({exc.msg}, line {exc.lineno}).", "Re-run the pipeline."
        ) from None
    if index.get("format") != "headmodel-model":
        raise InputError(index_path, "this is not a headmodel model index.", "Give a headmodel run's model folder.")
    surfaces = {part: read_mesh(d / info["file"], name=part) for part, info in index["meshes"].items()}
    skin = surfaces.pop("skin")
    return HeadModel.from_meta(index, skin, surfaces)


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
    """Write every model surface to ``exports/`` in the requested formats (STL by default).

    Parameters
    ----------
    model : HeadModel
        The model (``head_model``).
    params : ExportParams
        ``formats``: the formats to write (``stl``, ``ply``, ``obj``).
    out_dir : pathlib.Path
        The (staging) run folder.

    Returns
    -------
    dict
        ``files``: the paths written, relative to ``out_dir`` (``exports/skin.stl``, ...).

    Examples
    --------
    >>> export_meshes(model, out_dir=Path("runs/ct"), formats=["stl", "ply"])  # doctest: +SKIP
    {'files': ['exports/skin.stl', 'exports/skull_cranium.stl', ...]}
    """
    files = []
    for fmt in params.formats:
        for part, mesh in model_surfaces(model).items():
            name = Path(mesh_filename(part)).with_suffix(f".{fmt}").name
            write_mesh(mesh, out_dir / "exports" / name)
            files.append(f"exports/{name}")
    return {"files": files}
