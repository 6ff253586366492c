"""Figures of a built model against a phantom's truth, for the route tests and benchmarks.

The truth is in the phantom's head frame; a model may be in another frame (the scan route's is the
scanner's): ``head_to_model`` (a 3×3 rotation and a translation, mm) maps the truth into it.
Surfaces are compared above ``CEPH.compare_above_z_mm`` of the head frame (the phantom's neck runs
on below, while models end where their input ends), symmetrically; landmarks by name.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.data import SKULL_PART_NAMES, Mesh
from stages.io.landmark_files import read_landmarks
from stages.io.meshes import read_mesh
from stages.mesh.distance import point_to_surface_mm
from stages.report.targets import CEPH

SKULL_PARTS = SKULL_PART_NAMES


def model_file(model_dir: Path, part: str) -> Path:
    return model_dir / (f"skull_{part}.vtp" if part in ("cranium", "maxilla", "mandible") else f"{part}.vtp")


def surface_distances(
    mesh: Mesh, truth_head: Mesh, R: np.ndarray | None = None, t: np.ndarray | None = None
) -> np.ndarray:
    """Symmetric point-to-surface distances (mm) above the compared height of the head frame."""
    R = np.eye(3) if R is None else np.asarray(R, float)
    t = np.zeros(3) if t is None else np.asarray(t, float)
    truth = Mesh(truth_head.vertices_mm @ R.T + t, truth_head.faces)
    z = CEPH.compare_above_z_mm
    a = mesh.vertices_mm[((mesh.vertices_mm - t) @ R)[:, 2] > z]
    b = truth.vertices_mm[truth_head.vertices_mm[:, 2] > z]
    return np.concatenate([point_to_surface_mm(a, truth), point_to_surface_mm(b[::2], mesh)])


def model_figures(
    model_dir: Path,
    truth: dict[str, Mesh],
    truth_landmarks: dict[str, np.ndarray],
    R: np.ndarray | None = None,
    t: np.ndarray | None = None,
) -> dict[str, float]:
    """Skin and pooled skull mean / p95 (mm), mandible mean, landmark mean and soft/bony means (mm)."""
    from stages.model.landmarks import RULES

    R = np.eye(3) if R is None else np.asarray(R, float)
    t = np.zeros(3) if t is None else np.asarray(t, float)
    out: dict[str, float] = {}
    d_skin = surface_distances(read_mesh(model_dir / "skin.vtp"), truth["skin"], R, t)
    skull = []
    for part in SKULL_PARTS:
        f = model_file(model_dir, part)
        if f.is_file() and part in truth:
            d = surface_distances(read_mesh(f), truth[part], R, t)
            out[f"{part}_mean_mm"] = round(float(d.mean()), 3)
            skull.append(d)
    d_skull = np.concatenate(skull)
    out.update(
        skin_mean_mm=round(float(d_skin.mean()), 3),
        skin_p95_mm=round(float(np.percentile(d_skin, 95)), 3),
        skull_mean_mm=round(float(d_skull.mean()), 3),
        skull_p95_mm=round(float(np.percentile(d_skull, 95)), 3),
    )
    lms = read_landmarks(model_dir / "landmarks.csv")
    err = {
        p.name: float(np.linalg.norm(np.asarray(p.position_mm) - (truth_landmarks[p.name] @ R.T + t)))
        for p in lms.points
        if p.name in truth_landmarks
    }
    soft = [e for n, e in err.items() if RULES[n].part == "skin"]
    bony = [e for n, e in err.items() if RULES[n].part != "skin"]
    out.update(
        landmark_mean_mm=round(float(np.mean(list(err.values()))), 3),
        landmark_soft_mean_mm=round(float(np.mean(soft)), 3) if soft else float("nan"),
        landmark_bony_mean_mm=round(float(np.mean(bony)), 3) if bony else float("nan"),
        landmarks=len(err),
    )
    return out


def truth_errors_on(model_dir: Path, folder: Path, preset: str) -> dict:
    """``compare_truth``'s document for a route's model: the preset's truth folder written into ``folder``
    (``write_truth``, exact surfaces at 1 mm as the tests'), then :func:`truth_errors` (the model's
    route picks the frame)."""
    from sample_volumes.phantom import write_truth
    from stages.io.model_files import read_model
    from stages.report.truth import truth_errors
    from tests.conftest import ct_case

    if not (folder / "truth" / "skin.vtp").is_file():
        write_truth(ct_case(preset).phantom, folder, surface_step_mm=1.0, modalities=False)
    return truth_errors(read_model(model_dir), folder / "truth")
