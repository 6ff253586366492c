"""A built model against a synthetic phantom's ground truth (regression runs and cohort summaries).

With ``inputs.truth`` (the ``truth/`` folder ``headmodel phantom`` writes: exact part surfaces and
landmarks in the CT's scanner LPS frame), the run also writes ``truth_errors.json``: per surface the
distance of the model's vertices to the exact surface (mean, p95, mm; one-sided, model → truth),
the symmetric figures the tests hold the routes to (``symmetric_mean_mm``, ``symmetric_p95_mm``: also
the exact surface's compared vertices, every third, to the model; the skull's parts also pooled,
``skull_pooled``), and the landmark errors (per landmark, mm). Every route's model is compared in
the frame it is built in, the truth mapped into it (:func:`truth_to_model_frame`: the CT's scanner
frame, the scan's, the films' Frankfort frame, the cameras' head frame), so that a model from films
is not charged the phantom's frame convention (its Frankfort plane is pitched 0.6° on the prognathic
head) and a scan route's model not the scan's pose. The exact phantom runs on past what a model
covers: the CT route's model is compared where the CT sees (below), the others above
``CEPH.compare_above_z_mm`` of the phantom's head frame (its neck runs on; the template's skin ends
where the template CT's field of view ended).

With the CT route's label map (``labels``): the vertices on the caps that close a surface where it
leaves the CT's field of view (within ``FOV_EDGE_VOXELS`` of the grid's faces) are left out of the
surface figures, as they are no anatomy (the skin's cap across the neck would raise its mean from
0.09 to 0.32 mm on the bundled phantom), and so are the exact surface's vertices the CT does not
see; and, in a phantom folder (``truth/`` beside ``labels.nrrd`` and ``phantom.json``, as
``headmodel phantom`` writes it), the Dice of every label against the phantom's exact labels on the
same grid.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.data import TISSUE_LABELS, HeadModel, InputPath, LabelMap, Mesh
from pipeline.errors import InputError
from pipeline.stage import Params, stage
from stages.ct.arrays import lps_to_index
from stages.model.register import Similarity

__all__ = ["FOV_EDGE_VOXELS", "TruthParams", "compare_truth", "truth_errors", "truth_to_model_frame"]

#: model vertices this close to the CT grid's faces (voxels) lie on the caps that close a surface at the
#: field of view's edge: the iso-surface of the padded volume sits half a voxel outside the last
#: sample, and smoothing moves it by a fraction of a voxel more
FOV_EDGE_VOXELS = 1.5

log = logging.getLogger("headmodel.stages.report.truth")


class TruthParams(Params):
    """No parameters: the comparison is fixed so that figures compare across runs."""


def _in_view(points_mm: np.ndarray, labels: LabelMap) -> np.ndarray:
    """(N,) True for the LPS points (N, 3) farther than ``FOV_EDGE_VOXELS`` inside the label grid's faces."""
    ijk = lps_to_index(labels.image, points_mm)
    last = np.asarray(labels.image.GetSize()) - 1
    return np.all((ijk > FOV_EDGE_VOXELS - 0.5) & (ijk < last + 0.5 - FOV_EDGE_VOXELS), axis=1)


def _label_dice(labels: LabelMap, truth_dir: Path) -> dict[str, float] | None:
    """Dice per label name against the phantom folder's ``labels.nrrd`` (None: not a phantom folder, or
    another grid)."""
    import SimpleITK as sitk

    folder = truth_dir.parent
    f = folder / "labels.nrrd"
    if not (f.is_file() and (folder / "phantom.json").is_file()):
        return None
    truth = sitk.ReadImage(str(f))
    img = labels.image
    same = truth.GetSize() == img.GetSize() and all(
        np.allclose(a, b, atol=1e-3)
        for a, b in ((truth.GetOrigin(), img.GetOrigin()), (truth.GetSpacing(), img.GetSpacing()),
                     (truth.GetDirection(), img.GetDirection()))
    )  # fmt: skip
    if not same:
        log.warning("the phantom's labels.nrrd is on another grid than the CT's: no Dice")
        return None
    a, b = labels.array_zyx(), sitk.GetArrayViewFromImage(truth)
    out = {}
    for value in sorted(set(labels.labels) | set(np.unique(b).tolist())):
        if value == 0:
            continue
        x, y = a == value, b == value
        n = int(x.sum()) + int(y.sum())
        name = labels.labels.get(value) or TISSUE_LABELS.get(value, str(value))
        out[name] = round(2.0 * float((x & y).sum()) / n, 4) if n else 1.0
    return out


def truth_to_model_frame(route: str, truth_dir: Path) -> tuple[Similarity, Similarity, str]:
    """Where the truth goes in the model's frame: ``(to_model, to_head, how)``.

    ``to_model`` maps the truth folder's coordinates (the CT's scanner LPS, mm) into the frame the
    route's model is built in; ``to_head`` maps them into the phantom's own head frame, where the
    non-CT routes are compared above ``CEPH.compare_above_z_mm``. Per route (docs/routes/together.md,
    "Comparing the routes"): ``ct`` the CT's scanner frame (the truth's); ``scan`` and
    ``scan_ceph`` the scan's scanner frame (``scan/scan.pose.json`` beside ``truth/``); ``ceph_photo``
    the Frankfort frame of the films' porions and orbitales (``truth/head_frame.json``: the truth's
    own Frankfort frame); ``photos`` the camera's, the phantom's head frame. The head frame comes
    from the two landmark files (``landmarks.csv`` in the CT's frame, ``landmarks_head_frame.csv``),
    a rigid least-squares fit (exact: one is the other rotated).

    Parameters
    ----------
    route : str
        The model's route (``ct``, ``scan``, ``scan_ceph``, ``ceph_photo``, ``photos``).
    truth_dir : pathlib.Path
        The phantom's ``truth/`` folder.

    Returns
    -------
    to_model : Similarity
        Truth (CT LPS mm) -> the model's frame.
    to_head : Similarity
        Truth -> the phantom's head frame.
    how : str
        Which frame the model's is.

    Raises
    ------
    InputError
        A file the route's frame needs is missing.
    """
    from stages.io.landmark_files import read_landmarks
    from stages.model.register import umeyama

    ident = Similarity.identity()
    a, b = truth_dir / "landmarks.csv", truth_dir / "landmarks_head_frame.csv"
    to_head = ident
    if a.is_file() and b.is_file():
        ct = {p.name: p.position_mm for p in read_landmarks(a).points}
        head = {p.name: p.position_mm for p in read_landmarks(b).points}
        names = sorted(set(ct) & set(head))
        if len(names) >= 3:
            to_head = umeyama(np.array([ct[n] for n in names]), np.array([head[n] for n in names]), scale=False)
    elif route != "ct":
        raise InputError(b, "is missing: the truth cannot be put in the head frame of a model from photos, films "
                         "or a scan.", "Give the whole truth/ folder `headmodel phantom OUT` writes.")  # fmt: skip
    if route == "ct":
        return ident, to_head, "the CT's scanner frame (the truth's own)"
    if route in ("scan", "scan_ceph"):
        f = truth_dir.parent / "scan" / "scan.pose.json"
        if not f.is_file():
            raise InputError(f, "is missing: a scan route's model is in the scan's frame, whose pose on the "
                             "phantom this file gives.", "Keep scan/ beside truth/, as `headmodel phantom` "
                             "writes them.")  # fmt: skip
        pose = json.loads(f.read_text())
        head_to_scan = Similarity(1.0, np.asarray(pose["R_head_to_scanner"], float), np.asarray(pose["t_mm"], float))
        return head_to_scan.after(to_head), to_head, "the scan's scanner frame (scan/scan.pose.json)"
    if route == "ceph_photo":
        f = truth_dir / "head_frame.json"
        if not f.is_file():
            raise InputError(f, "is missing: the X-ray route's model is in the Frankfort frame this file gives.",
                             "Give the whole truth/ folder `headmodel phantom OUT` writes.")  # fmt: skip
        fr = json.loads(f.read_text())
        F = np.array([fr["x"], fr["y"], fr["z"]], float)  # rows: the frame's axes in the CT's LPS
        return (
            Similarity(1.0, F, -F @ np.asarray(fr["origin_mm"], float)),
            to_head,
            ("the Frankfort frame of the truth's porions and orbitales (truth/head_frame.json)"),
        )
    return to_head, to_head, "the phantom's head frame (the cameras')"


def truth_errors(
    model: HeadModel, truth_dir: Path, labels: LabelMap | None = None, route: str | None = None
) -> dict[str, Any]:
    """Per-surface and landmark errors of ``model`` against a phantom's truth folder (mm).

    With the CT route's ``labels``, the field of view's caps are left out and the labels' Dice
    reported; on the other routes, only what lies above ``CEPH.compare_above_z_mm`` of the head frame
    is compared, in the model's frame (see module docstring).

    Parameters
    ----------
    model : HeadModel
        The model.
    truth_dir : pathlib.Path
        The phantom's ``truth/`` folder (``skin.vtp``, the parts' VTPs, ``landmarks.csv``).
    labels : LabelMap, optional
        The CT route's label map.
    route : str, optional
        The model's route (default ``model.route``).

    Returns
    -------
    dict
        ``surfaces`` (per surface: one-sided ``mean_mm`` and ``p95_mm``, ``symmetric_mean_mm``,
        ``symmetric_p95_mm``, vertices left out), ``skull_pooled``, ``truth_surfaces``, ``how``,
        ``route``, ``dice`` and ``voxel_mm`` (CT), ``landmarks`` (name -> error mm) and ``summary``
        (the cohort table's columns).

    Raises
    ------
    InputError
        Not a phantom truth folder, or a file the route's frame needs is missing.

    Examples
    --------
    >>> errors = truth_errors(read_model("runs/ct"), Path("sample_volumes/normal/truth"))  # doctest: +SKIP
    >>> errors["summary"]  # doctest: +SKIP
    {'truth_skin_mean_mm': 0.21, 'truth_skull_mean_mm': 0.33, 'truth_landmark_mean_mm': 1.12}
    """
    from stages.io.landmark_files import read_landmarks
    from stages.io.meshes import read_mesh
    from stages.mesh.distance import point_to_surface_mm
    from stages.report.targets import CEPH

    if not ((truth_dir / "skin.vtp").is_file() or (truth_dir / "landmarks.csv").is_file()):
        raise InputError(truth_dir, "is not a phantom truth folder (neither skin.vtp nor landmarks.csv).",
                         "Give the truth/ folder of `headmodel phantom OUT` (OUT/truth).")  # fmt: skip
    route = route or model.route
    to_model, to_head, frame_how = truth_to_model_frame(route, truth_dir)
    model_to_head = to_head.after(to_model.inverse())
    z_cut = CEPH.compare_above_z_mm

    def compared(points_model: np.ndarray) -> np.ndarray:
        """(N,) True for the model-frame points that are compared."""
        if labels is not None:
            return _in_view(points_model, labels)  # the CT's frame is the model's
        return model_to_head.apply(points_model)[:, 2] > z_cut

    surfaces: dict[str, Any] = {}
    pooled: list[np.ndarray] = []
    for name, mesh in {"skin": model.skin, **model.skull}.items():
        f = truth_dir / f"{name}.vtp"
        if not f.is_file():
            continue
        keep = compared(mesh.vertices_mm)
        entry: dict[str, Any] = {"vertices_left_out": int((~keep).sum())}
        pts = mesh.vertices_mm[keep]
        if not len(pts):
            continue
        t_mesh = read_mesh(f)
        truth = Mesh(to_model.apply(t_mesh.vertices_mm), t_mesh.faces, name=name)
        d = point_to_surface_mm(pts, truth)
        surfaces[name] = {"mean_mm": round(float(d.mean()), 3), "p95_mm": round(float(np.percentile(d, 95)), 3)}
        # the test suite's figure (tests/test_ct_accuracy.py, tests/route_truth.py): both ways, the exact
        # surface's vertices where they are compared (every third) to the model
        t_pts = truth.vertices_mm[compared(truth.vertices_mm)][::3]
        if len(t_pts):
            both = np.concatenate([d, point_to_surface_mm(t_pts, mesh)])
            entry["symmetric_mean_mm"] = round(float(both.mean()), 3)
            entry["symmetric_p95_mm"] = round(float(np.percentile(both, 95)), 3)
            if name != "skin":
                pooled.append(both)
        surfaces[name].update(entry)
    if pooled:  # the skull's parts pooled, as the X-ray route's target is stated
        both = np.concatenate(pooled)
        skull_pooled = {"symmetric_mean_mm": round(float(both.mean()), 3),
                        "symmetric_p95_mm": round(float(np.percentile(both, 95)), 3)}  # fmt: skip
    if labels is not None:
        cut = f"vertices within {FOV_EDGE_VOXELS} voxels of the CT grid's faces (the field of view's caps) left out"
    else:
        cut = f"vertices below z = {z_cut:g} mm of the phantom's head frame left out (its neck runs on)"
    how = (f"in {frame_how}; model vertices to the exact surface (mean_mm, p95_mm: one-sided), mm; {cut}; "
           "symmetric_*: also the exact surface's vertices where compared (every third) to the model")  # fmt: skip
    in_truth = sorted(q.stem for q in truth_dir.glob("*.vtp"))
    out: dict[str, Any] = {"surfaces": surfaces, "truth_surfaces": in_truth, "how": how, "route": route}
    if pooled:
        out["skull_pooled"] = skull_pooled
    if labels is not None:
        dice = _label_dice(labels, truth_dir)
        if dice is not None:
            out["dice"] = dice
            img = labels.image
            out["voxel_mm"] = [round(float(v), 6) for v in img.GetSpacing()]
    lm_file = truth_dir / "landmarks.csv"
    if lm_file.is_file() and model.landmarks:
        truth = {p.name: to_model.apply(np.asarray(p.position_mm)[None])[0] for p in read_landmarks(lm_file).points}
        err = {n: round(float(np.linalg.norm(np.asarray(v.position_mm) - truth[n])), 3)
               for n, v in model.landmarks.items() if n in truth}  # fmt: skip
        out["landmarks"] = err
    lms = list(out.get("landmarks", {}).values())
    skin = surfaces.get("skin", {})
    # the cohort summary's columns: the symmetric figures (a model that covers only part of the truth
    # scores well one-sided), the skull's parts pooled
    out["summary"] = {
        "truth_skin_mean_mm": skin.get("symmetric_mean_mm", skin.get("mean_mm")),
        "truth_skull_mean_mm": out.get("skull_pooled", {}).get("symmetric_mean_mm"),
        "truth_landmark_mean_mm": round(float(np.mean(lms)), 3) if lms else None,
    }
    return out


@stage(
    name="compare_truth",
    version="5",
    params=TruthParams,
    consumes={"model": "head_model", "truth": "input.truth", "labels": "labels?"},
    produces=("written.truth",),
    sink=True,
)
def compare_truth(
    model: HeadModel, truth: InputPath, params: TruthParams, out_dir: Path, labels: LabelMap | None = None
) -> dict[str, Any]:
    """Write ``truth_errors.json`` in the run folder: the model against the phantom's exact surfaces and landmarks.

    With the CT route's label map, its labels are compared too. The truth is put in the model's frame
    (:func:`truth_to_model_frame`).

    Parameters
    ----------
    model : HeadModel
        The model (``head_model``).
    truth : InputPath
        The phantom's ``truth/`` folder (``input.truth``).
    params : TruthParams
        No parameters.
    out_dir : pathlib.Path
        The (staging) run folder.
    labels : LabelMap, optional
        The CT route's label map (``labels``).

    Returns
    -------
    dict
        ``file`` (``truth_errors.json``) and the summary's figures (mm).

    Raises
    ------
    InputError
        Not a phantom truth folder, or a file the route's frame needs is missing.

    Examples
    --------
    >>> from stages.report.truth import compare_truth
    >>> compare_truth(model, InputPath(Path("sample_volumes/normal/truth"), "truth"),
    ...               out_dir=Path("runs/ct"), labels=labels)  # doctest: +SKIP
    {'file': 'truth_errors.json', 'truth_skin_mean_mm': 0.21, ...}
    """
    doc = truth_errors(model, Path(truth.path), labels)
    (out_dir / "truth_errors.json").write_text(json.dumps(doc, indent=1))
    log.info("against the phantom's truth: %s", doc["summary"])
    return {"file": "truth_errors.json", **doc["summary"]}
