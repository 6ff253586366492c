"""A simulated 3D surface scan of the face/head, as a structured-light digitizer gives it.

From the exact skin surface: decimated to a scanner-like density, noise along
the normals (σ mm), holes where scanners fail (under the chin, in the
nostrils, along the hairline and on top of the head), the neck cut off, vertex
colours (skin, redder lips), and an arbitrary rigid pose (scanner frame); the
pose is recorded so tests can undo it.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from pipeline.data import Mesh
from stages.mesh.topology import compact, keep_large_pieces

__all__ = ["ScanParams", "simulate_scan", "write_scan"]


@dataclass(frozen=True)
class ScanParams:
    noise_mm: float = 0.3
    target_faces: int = 120_000
    neck_cut_z_mm: float = -115.0
    hairline_z_mm: float = 75.0  # above this the scan has only patches (hair)
    pose_deg: tuple[float, float, float] = (10.0, -20.0, 35.0)
    pose_shift_mm: tuple[float, float, float] = (120.0, -40.0, 900.0)
    units: str = "mm"  # "m" writes metres, as some scanners do
    seed: int = 0


def simulate_scan(skin: Mesh, anatomy, params: ScanParams = ScanParams()) -> tuple[Mesh, dict]:
    """The scan mesh (in the scanner frame and units, with ``rgb`` colours) and its pose (head -> scanner)."""
    import fast_simplification

    from sample_volumes.photos import LIP_RGB, SKIN_RGB, lip_weight
    from sample_volumes.sdf import rotation_matrix

    rng = np.random.default_rng(params.seed)
    v, f = np.array(skin.vertices_mm), np.array(skin.faces)
    if len(f) > params.target_faces:
        v, f = fast_simplification.simplify(v, f, target_count=params.target_faces)
    m = Mesh(v, f, name="scan")
    c = m.vertices_mm[m.faces].mean(1)
    n = np.cross(*(m.vertices_mm[m.faces[:, i]] - m.vertices_mm[m.faces[:, 0]] for i in (1, 2)))
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    drop = (m.vertices_mm[m.faces][:, :, 2] < params.neck_cut_z_mm).any(axis=1)
    drop |= (n[:, 2] < -0.55) & (c[:, 2] < -70) & (c[:, 1] < 10)  # under the chin
    drop |= anatomy.features["nostrils"].eval_bounded(c, 5.0) < 1.5  # inside the nostrils
    hair = c[:, 2] > params.hairline_z_mm
    drop |= hair & (rng.random(len(c)) < 0.97)  # hair: almost nothing comes back
    drop |= (c[:, 1] > 40) & (c[:, 2] > 20)  # the back of the head is not scanned (frontal scanner)
    m = compact(m, ~drop)
    m, _ = keep_large_pieces(m, min_faces=50)
    # noise along vertex normals
    vn = np.zeros_like(m.vertices_mm)
    fn = np.cross(*(m.vertices_mm[m.faces[:, i]] - m.vertices_mm[m.faces[:, 0]] for i in (1, 2)))
    for i in range(3):
        np.add.at(vn, m.faces[:, i], fn)
    vn /= np.linalg.norm(vn, axis=1, keepdims=True) + 1e-12
    noisy = m.vertices_mm + vn * rng.normal(0, params.noise_mm, (len(vn), 1))
    w = lip_weight(anatomy, m.vertices_mm)[:, None]
    rgb = np.clip(
        np.rint(((1 - w) * np.array(SKIN_RGB) + w * np.array(LIP_RGB)) * 255 + rng.normal(0, 4, (len(w), 3))), 0, 255
    ).astype(np.uint8)
    rx, ry, rz = params.pose_deg
    R = rotation_matrix((0, 0, 1), rz) @ rotation_matrix((0, 1, 0), ry) @ rotation_matrix((1, 0, 0), rx)
    t = np.asarray(params.pose_shift_mm, float)
    scanned = noisy @ R.T + t
    scale = 0.001 if params.units == "m" else 1.0
    out = Mesh(scanned * scale, m.faces, {"rgb": rgb}, name="scan")
    pose = {"R_head_to_scanner": R.tolist(), "t_mm": t.tolist(), "units": params.units, "params": asdict(params)}
    return out, pose


def write_scan(path: Path, scan: Mesh, pose: dict) -> None:
    """PLY with vertex colours + ``<name>.pose.json``."""
    from vtkmodules.vtkIOPLY import vtkPLYWriter

    pd = scan.to_vtk()
    pd.GetPointData().SetActiveScalars("rgb")
    w = vtkPLYWriter()
    w.SetFileName(str(path))
    w.SetInputData(pd)
    w.SetArrayName("rgb")
    w.SetColorModeToDefault()
    w.SetFileTypeToBinary()
    w.Write()
    path.with_name(path.stem + ".pose.json").write_text(json.dumps(pose, indent=2))
