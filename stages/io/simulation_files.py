"""Write simulation results into the run folder (DESIGN.md: ``simulation/<kind>-<name>/``)."""

from __future__ import annotations

import csv
import json
import logging
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field

from pipeline.data import HeadModel, Mesh, Trajectory
from pipeline.stage import Params, stage
from stages.io.meshes import write_mesh
from stages.io.model_files import mesh_filename

__all__ = ["WriteExpressionParams", "safe_name", "write_expression", "write_pvd"]

log = logging.getLogger("headmodel.stages.io")


def safe_name(name: str) -> str:
    """A folder-safe version of a user-given name (letters, digits, '-', '_')."""
    out = "".join(c if c.isalnum() or c in "-_" else "-" for c in name.strip())
    return out.strip("-") or "custom"


def write_pvd(path: Path, files: list[str], times_s: np.ndarray) -> Path:
    """A ParaView collection file listing ``files`` (relative to ``path``) at ``times_s``."""
    rows = "\n".join(
        f'    <DataSet timestep="{t:.6g}" group="" part="0" file="{f}"/>' for f, t in zip(files, times_s, strict=True)
    )
    path.write_text(
        '<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">\n'
        f"  <Collection>\n{rows}\n  </Collection>\n</VTKFile>\n"
    )
    return path


class WriteExpressionParams(Params):
    """What to write for an expression."""

    frames: bool = Field(True, description="Write frame_NNNN.vtp and frames.pvd.")
    render: bool = Field(True, description="Render PNG frames, expression.gif and before_after.png.")
    size_px: int = Field(420, ge=100, le=2000, description="Width and height of the rendered frames.")
    view: str = Field("front", description="The view of the rendered frames (front, left, oblique, ...).")


def _moved_parts(model: HeadModel, motion: Trajectory, i: int) -> dict[str, Mesh]:
    out = {}
    for part, mats in motion.part_motion.items():
        m = model.skull[part]
        T = mats[i]
        out[part] = Mesh(m.vertices_mm @ T[:3, :3].T + T[:3, 3], m.faces, name=part)
    return out


@stage(
    name="write_expression",
    version="1",
    params=WriteExpressionParams,
    consumes={"motion": "expression_motion", "model": "head_model"},
    produces=("written.expression",),
    sink=True,
)
def write_expression(
    motion: Trajectory, model: HeadModel, params: WriteExpressionParams, out_dir: Path
) -> dict[str, Any]:
    """``simulation/expression-<name>/``: frames, final skin, landmark tracks, renders (module docstring)."""
    from stages.report.render import render_frames

    folder = out_dir / "simulation" / f"expression-{safe_name(motion.name)}"
    folder.mkdir(parents=True, exist_ok=True)
    files: list[str] = []
    n = len(motion.times_s)
    if params.frames:
        names = [f"frame_{i:04d}.vtp" for i in range(n)]
        for i, fn in enumerate(names):
            write_mesh(motion.frame(i), folder / fn)
        write_pvd(folder / "frames.pvd", names, motion.times_s)
        files += ["frames.pvd", *names]
    write_mesh(motion.frame(n - 1), folder / "final_skin.vtp")
    files.append("final_skin.vtp")
    for part, mesh in _moved_parts(model, motion, n - 1).items():
        fn = "final_" + mesh_filename(part)
        write_mesh(mesh, folder / fn)
        files.append(fn)
    with open(folder / "landmarks.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["name", "frame", "time_s", "x_mm", "y_mm", "z_mm", "dx_mm", "dy_mm", "dz_mm"])
        for name in sorted(motion.landmarks):
            track = motion.landmark_track_mm(name)
            for i in range(n):
                p, d = track[i], track[i] - track[0]
                w.writerow([name, i, f"{motion.times_s[i]:.4f}", *(f"{v:.4f}" for v in p), *(f"{v:.4f}" for v in d)])
    files.append("landmarks.csv")
    final = {
        k: [round(float(v), 3) for v in motion.landmark_track_mm(k)[-1] - motion.landmark_track_mm(k)[0]]
        for k in sorted(motion.landmarks)
    }
    doc = {"name": motion.name, "frames": n, **motion.info, "landmark_displacement_mm": final}
    (folder / "expression.json").write_text(json.dumps(doc, indent=1))
    files.append("expression.json")
    if params.render:
        size = (params.size_px, params.size_px)
        fps = float(motion.info.get("fps", 30))
        pngs = render_frames(motion.skin_faces, motion.skin_mm, folder / "png", view=params.view, size=size, fps=fps)
        files += [f"png/{p.name}" for p in pngs] + ["png/expression.gif"]
        _before_after(motion, folder / "before_after.png", params.size_px)
        files.append("before_after.png")
    log.info("expression %s: %d frames written to %s", motion.name, n, folder)
    return {"folder": str(folder.relative_to(out_dir)), "files": files}


def _before_after(motion: Trajectory, path: Path, size_px: int) -> None:
    """Rest and final face, front and left, in one image (top: rest, bottom: final)."""
    from PIL import Image

    from stages.report.render import render_frames

    pair = motion.skin_mm[[0, -1]]
    tiles = []
    tmp = Path(tempfile.mkdtemp(prefix="before-after-"))
    try:
        for view in ("front", "left"):
            pngs = render_frames(motion.skin_faces, pair, tmp / view, view=view, size=(size_px, size_px), gif=None)
            tiles.append([Image.open(p).copy() for p in pngs])
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    canvas = Image.new("RGB", (2 * size_px, 2 * size_px), "white")
    for col, (rest, final) in enumerate(tiles):
        canvas.paste(rest, (col * size_px, 0))
        canvas.paste(final, (col * size_px, size_px))
    canvas.save(path)
