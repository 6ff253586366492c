"""A built model against a synthetic phantom's ground truth (regression runs and cohort summaries).

With ``inputs.truth`` (the ``truth/`` folder ``headmodel phantom`` writes: exact part surfaces and
landmarks in the CT's scanner LPS frame), the run also writes ``truth_errors.json``: per surface the
distance of the model's vertices to the exact surface (mean, p95, mm; one-sided, model → truth,
because the exact phantom runs on past the CT's field of view), and the landmark errors (mean, max,
per landmark, mm). The frames must agree: they do for the CT route, and for the other routes on a
phantom whose pose is zero (their head frame is then the CT's); a scan route's model is in its
scanner's frame and is not compared here (the figures would be the scan's pose).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.data import HeadModel, InputPath
from pipeline.errors import InputError
from pipeline.stage import Params, stage

__all__ = ["TruthParams", "compare_truth", "truth_errors"]

log = logging.getLogger("headmodel.stages.report.truth")


class TruthParams(Params):
    """No parameters: the comparison is fixed so that figures compare across runs."""


def truth_errors(model: HeadModel, truth_dir: Path) -> dict[str, Any]:
    """Per-surface and landmark errors of ``model`` against a phantom's truth folder (mm)."""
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
        d = point_to_surface_mm(mesh.vertices_mm, read_mesh(f))
        surfaces[name] = {"mean_mm": round(float(d.mean()), 3), "p95_mm": round(float(np.percentile(d, 95)), 3)}
    out: dict[str, Any] = {"surfaces": surfaces, "how": "model vertices to the exact surface (one-sided), mm"}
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
    version="1",
    params=TruthParams,
    consumes={"model": "head_model", "truth": "input.truth"},
    produces=("written.truth",),
    sink=True,
)
def compare_truth(model: HeadModel, truth: InputPath, params: TruthParams, out_dir: Path) -> dict[str, Any]:
    """``truth_errors.json`` in the run folder: the model against the phantom's exact surfaces and landmarks."""
    doc = truth_errors(model, Path(truth.path))
    (out_dir / "truth_errors.json").write_text(json.dumps(doc, indent=1))
    log.info("against the phantom's truth: %s", doc["summary"])
    return {"file": "truth_errors.json", **doc["summary"]}
