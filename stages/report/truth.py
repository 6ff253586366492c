"""A built model against a synthetic phantom's ground truth (regression runs and cohort summaries).

With ``inputs.truth`` (the ``truth/`` folder ``headmodel phantom`` writes: exact part surfaces and
landmarks in the CT's scanner LPS frame), the run also writes ``truth_errors.json``: per surface the
distance of the model's vertices to the exact surface (mean, p95, mm; one-sided, model → truth,
because the exact phantom runs on past the CT's field of view), and the landmark errors (mean, max,
per landmark, mm). The frames must agree: they do for the CT route, and for the other routes on a
phantom whose pose is zero (their head frame is then the CT's); a scan route's model is in its
scanner's frame and is not compared here (the figures would be the scan's pose).

With the CT route's label map (``labels``), three more: the vertices on the caps that close a surface
where it leaves the CT's field of view (within ``FOV_EDGE_VOXELS`` of the grid's faces) are left out
of the surface figures, as they are no anatomy (the skin's cap across the neck had raised its mean
from 0.09 to 0.32 mm on the bundled phantom); the symmetric figures the test suite holds the CT route
to (``symmetric_mean_mm``, ``symmetric_p95_mm``: also the exact surface's vertices where the CT sees
them, every third, to the model); and, in a phantom folder (``truth/`` beside ``labels.nrrd`` and
``phantom.json``, as ``headmodel phantom`` writes it), the Dice of every label against the phantom's
exact labels on the same grid.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.data import TISSUE_LABELS, HeadModel, InputPath, LabelMap
from pipeline.errors import InputError
from pipeline.stage import Params, stage
from stages.ct.arrays import lps_to_index

__all__ = ["FOV_EDGE_VOXELS", "TruthParams", "compare_truth", "truth_errors"]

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


def truth_errors(model: HeadModel, truth_dir: Path, labels: LabelMap | None = None) -> dict[str, Any]:
    """Per-surface and landmark errors of ``model`` against a phantom's truth folder (mm); with the CT
    route's ``labels``, the field of view's caps left out and the labels' Dice (see module docstring)."""
    from stages.io.landmark_files import read_landmarks
    from stages.io.meshes import read_mesh
    from stages.mesh.distance import point_to_surface_mm

    if not ((truth_dir / "skin.vtp").is_file() or (truth_dir / "landmarks.csv").is_file()):
        raise InputError(truth_dir, "is not a phantom truth folder (neither skin.vtp nor landmarks.csv).",
                         "Give the truth/ folder of `headmodel phantom OUT` (OUT/truth).")  # fmt: skip
    surfaces: dict[str, Any] = {}
    for name, mesh in {"skin": model.skin, **model.skull}.items():
        f = truth_dir / f"{name}.vtp"
        if not f.is_file():
            continue
        pts = mesh.vertices_mm
        entry: dict[str, Any] = {}
        if labels is not None:
            keep = _in_view(pts, labels)
            entry["fov_cap_vertices_left_out"] = int((~keep).sum())
            pts = pts[keep]
        if not len(pts):
            continue
        truth = read_mesh(f)
        d = point_to_surface_mm(pts, truth)
        surfaces[name] = {"mean_mm": round(float(d.mean()), 3), "p95_mm": round(float(np.percentile(d, 95)), 3)}
        if labels is not None:
            # the test suite's figure (tests/test_ct_accuracy.py): both ways, the exact surface's vertices
            # (every third) where the CT sees them
            t_pts = truth.vertices_mm[_in_view(truth.vertices_mm, labels)][::3]
            if len(t_pts):
                both = np.concatenate([d, point_to_surface_mm(t_pts, mesh)])
                entry["symmetric_mean_mm"] = round(float(both.mean()), 3)
                entry["symmetric_p95_mm"] = round(float(np.percentile(both, 95)), 3)
        surfaces[name].update(entry)
    how = "model vertices to the exact surface (one-sided), mm"
    if labels is not None:
        how += (
            f"; vertices within {FOV_EDGE_VOXELS} voxels of the CT grid's faces (the field of view's caps) left out; "
            "symmetric_*: also the exact surface's vertices in the field of view (every third) to the model"
        )
    in_truth = sorted(q.stem for q in truth_dir.glob("*.vtp"))
    out: dict[str, Any] = {"surfaces": surfaces, "truth_surfaces": in_truth, "how": how}
    if labels is not None:
        dice = _label_dice(labels, truth_dir)
        if dice is not None:
            out["dice"] = dice
            img = labels.image
            out["voxel_mm"] = [round(float(v), 6) for v in img.GetSpacing()]
    lm_file = truth_dir / "landmarks.csv"
    if lm_file.is_file() and model.landmarks:
        truth = {p.name: np.asarray(p.position_mm) for p in read_landmarks(lm_file).points}
        err = {n: round(float(np.linalg.norm(np.asarray(v.position_mm) - truth[n])), 3)
               for n, v in model.landmarks.items() if n in truth}  # fmt: skip
        out["landmarks"] = err
    skull = [v["mean_mm"] for k, v in surfaces.items() if k != "skin"]
    lms = list(out.get("landmarks", {}).values())
    out["summary"] = {
        "truth_skin_mean_mm": surfaces.get("skin", {}).get("mean_mm"),
        "truth_skull_mean_mm": round(float(np.mean(skull)), 3) if skull else None,
        "truth_landmark_mean_mm": round(float(np.mean(lms)), 3) if lms else None,
    }
    return out


@stage(
    name="compare_truth",
    version="3",
    params=TruthParams,
    consumes={"model": "head_model", "truth": "input.truth", "labels": "labels?"},
    produces=("written.truth",),
    sink=True,
)
def compare_truth(
    model: HeadModel, truth: InputPath, params: TruthParams, out_dir: Path, labels: LabelMap | None = None
) -> dict[str, Any]:
    """``truth_errors.json`` in the run folder: the model against the phantom's exact surfaces and landmarks
    (and, with the CT route's label map, its labels)."""
    doc = truth_errors(model, Path(truth.path), labels)
    (out_dir / "truth_errors.json").write_text(json.dumps(doc, indent=1))
    log.info("against the phantom's truth: %s", doc["summary"])
    return {"file": "truth_errors.json", **doc["summary"]}
