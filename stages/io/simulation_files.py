"""Write simulation results into the run folder (``simulation/<kind>-<name>/``)."""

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
from stages.physics.loads import apply_rigid, head_coords

__all__ = ["WriteExpressionParams", "WriteSurgeryParams", "safe_name", "write_expression", "write_pvd", "write_surgery"]

log = logging.getLogger("headmodel.stages.io")


def safe_name(name: str) -> str:
    """A folder-safe version of a user-given name (letters, digits, '-', '_').

    Every other character becomes ``-``; leading and trailing ``-`` are removed.

    Parameters
    ----------
    name : str
        A user-given name (an expression's or a plan's).

    Returns
    -------
    str
        The safe name; ``custom`` when nothing is left.

    Examples
    --------
    >>> safe_name("setback 6 mm"), safe_name("//")
    ('setback-6-mm', 'custom')
    """
    out = "".join(c if c.isalnum() or c in "-_" else "-" for c in name.strip())
    return out.strip("-") or "custom"


def write_pvd(path: Path, files: list[str], times_s: np.ndarray) -> Path:
    """A ParaView collection file listing ``files`` (relative to ``path``) at ``times_s``.

    Parameters
    ----------
    path : pathlib.Path
        The ``.pvd`` file to write.
    files : list of str
        The frames' file names, relative to ``path``'s folder.
    times_s : (T,) float ndarray
        Each frame's time (s).

    Returns
    -------
    pathlib.Path
        ``path``.
    """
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
        out[part] = Mesh(apply_rigid(mats[i], m.vertices_mm), m.faces, name=part)
    return out


@stage(
    name="write_expression",
    version="3",
    params=WriteExpressionParams,
    consumes={"motion": "expression_motion", "model": "head_model"},
    produces=("written.expression",),
    sink=True,
    cache_files=True,
)
def write_expression(
    motion: Trajectory, model: HeadModel, params: WriteExpressionParams, out_dir: Path
) -> dict[str, Any]:
    """Write ``simulation/expression-<name>/``: frames, final skin, landmark tracks, renders.

    The folder holds ``frame_NNNN.vtp`` and ``frames.pvd`` (with ``frames``), ``final_skin.vtp``
    (point arrays ``displacement_mm``, ``displacement_magnitude_mm``), each moved skull part at the
    last frame (``final_skull_mandible.vtp``), ``landmarks.csv`` (every skin landmark's position and
    displacement per frame, LPS mm), ``expression.json`` (the motion's facts and each landmark's final
    displacement) and, with ``render``, ``png/`` frames, ``png/expression.gif`` and
    ``before_after.png`` drawn in the head frame.

    Parameters
    ----------
    motion : Trajectory
        The simulated expression (``expression_motion``).
    model : HeadModel
        The model it was simulated on (``head_model``).
    params : WriteExpressionParams
        What to write: ``frames``, ``render``, ``size_px``, ``view``.
    out_dir : pathlib.Path
        The (staging) run folder.

    Returns
    -------
    dict
        ``folder``: the expression folder relative to ``out_dir``; ``files``: the files written,
        relative to it.

    Examples
    --------
    >>> from stages.io.simulation_files import write_expression
    >>> write_expression(motion, model, out_dir=Path("runs/ct"), render=False)["folder"]  # doctest: +SKIP
    'simulation/expression-smile'
    """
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
        # drawn in the head frame, as the model's renders: a model in a scanner's frame (a rotated CT) upright
        skin_h = head_coords(model, motion.skin_mm)
        pngs = render_frames(motion.skin_faces, skin_h, folder / "png", view=params.view, size=size, fps=fps)
        files += [f"png/{p.name}" for p in pngs] + ["png/expression.gif"]
        _before_after(motion.skin_faces, skin_h[[0, -1]], folder / "before_after.png", params.size_px)
        files.append("before_after.png")
    log.info("expression %s: %d frames written to %s", motion.name, n, folder)
    return {"folder": str(folder.relative_to(out_dir)), "files": files}


def _before_after(faces: np.ndarray, pair_mm: np.ndarray, path: Path, size_px: int) -> None:
    """Rest and final face (``pair_mm`` (2, N, 3), head frame), front and left, in one image (top: rest,
    bottom: final)."""
    from PIL import Image

    from stages.report.render import render_frames

    tiles = []
    tmp = Path(tempfile.mkdtemp(prefix="before-after-"))
    try:
        for view in ("front", "left"):
            pngs = render_frames(faces, pair_mm, tmp / view, view=view, size=(size_px, size_px), gif=None)
            tiles.append([Image.open(p).copy() for p in pngs])
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    canvas = Image.new("RGB", (2 * size_px, 2 * size_px), "white")
    for col, (rest, final) in enumerate(tiles):
        canvas.paste(rest, (col * size_px, 0))
        canvas.paste(final, (col * size_px, size_px))
    canvas.save(path)


class WriteSurgeryParams(Params):
    """What to write for a surgery simulation."""

    render: bool = Field(True, description="Render profile_overlay.png and displacement_map.png.")
    size_px: int = Field(480, ge=100, le=2000, description="Tile size of the renders.")


def _profile(mesh: Mesh, model: HeadModel) -> list[np.ndarray]:
    """The mid-sagittal section (x = 0 in the head frame) of a surface, as (y, z) head-frame polylines."""
    from stages.mesh.query import MeshQuery

    h = Mesh(head_coords(model, mesh.vertices_mm), mesh.faces)
    lo, hi = h.vertices_mm.min(0), h.vertices_mm.max(0)
    if not lo[0] <= 0.0 <= hi[0]:
        return []
    return [p[:, 1:] for p in MeshQuery(h).section("x", 0.0, lo, hi)]


def _profile_overlay(model: HeadModel, meshes: dict[str, Mesh], path: Path, size_px: int) -> bool:
    """Pre (black) and post-operative (red) mid-sagittal profiles of skin and moved bone (the paper's Fig. 17)."""
    from PIL import Image, ImageDraw

    pre_bone = [model.skull[p] for p in ("mandible", "maxilla", "teeth_upper", "teeth_lower") if p in model.skull]
    post_bone = [m for k, m in meshes.items() if k.startswith("bone:")]
    groups = [
        ([model.skin], (0, 0, 0), 3),
        ([meshes["postop_skin"]], (220, 30, 30), 3),
        (pre_bone, (150, 150, 150), 1),
        (post_bone, (40, 90, 220), 1),
    ]
    lines = [(poly, col, w) for ms, col, w in groups for m in ms for poly in _profile(m, model) if len(poly) > 1]
    if not lines:  # no profile crosses the mid-sagittal plane: no overlay
        return False
    # frame the lower face: from the nose down, front half of the head
    allp = np.vstack([p for p, _, _ in lines])
    skin_p = np.vstack([p for p, c, _ in lines if c == (0, 0, 0)])
    y0 = float(skin_p[:, 0].min()) - 10
    z1 = float(np.quantile(skin_p[:, 1], 0.75))
    z0 = float(allp[:, 1].min()) - 5
    span = max(z1 - z0, 1.0)
    W = H = size_px * 2
    scale = H / span

    def px(p: np.ndarray) -> list[tuple[float, float]]:
        # the face looks left in the image (−y to the left), up is +z
        return [(float((q[0] - y0) * scale), float((z1 - q[1]) * scale)) for q in p]

    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img)
    for poly, col, w in lines:
        d.line(px(poly), fill=col, width=w)
    d.text((10, 10), "pre-op skin (black), post-op skin (red), bone pre (grey) / post (blue)", fill=(0, 0, 0))
    img.save(path)
    return True


@stage(
    name="write_surgery",
    version="5",
    params=WriteSurgeryParams,
    consumes={"meshes": "surgery_meshes", "report": "surgery_report", "model": "head_model"},
    produces=("written.surgery",),
    sink=True,
    cache_files=True,
)
def write_surgery(
    meshes: dict[str, Mesh], report: dict[str, Any], model: HeadModel, params: WriteSurgeryParams, out_dir: Path
) -> dict[str, Any]:
    """Write ``simulation/surgery-<name>/``: the post-operative skin and bones, landmarks and renders.

    The folder holds ``postop_skin.vtp`` (point arrays ``displacement_mm``,
    ``displacement_magnitude_mm``), each moved bone piece (``postop_<piece>.vtp``) and the other
    surgery meshes by key, ``landmarks.csv`` (pre- and post-operative positions in LPS mm, the move in
    the head frame and the soft-to-hard-tissue ratio), ``surgery.json`` (the report) and, with
    ``render``, ``profile_overlay.png`` (pre- and post-operative mid-sagittal profiles) and
    ``displacement_map.png``.

    Parameters
    ----------
    meshes : dict of str to Mesh
        The surgery's meshes (``surgery_meshes``): ``postop_skin`` and ``bone:<piece>`` entries.
    report : dict
        The surgery report (``surgery_report``): its ``name`` and per-landmark ``landmarks`` rows.
    model : HeadModel
        The pre-operative model (``head_model``).
    params : WriteSurgeryParams
        ``render`` and ``size_px``.
    out_dir : pathlib.Path
        The (staging) run folder.

    Returns
    -------
    dict
        ``folder``: the surgery folder relative to ``out_dir``; ``files``: the files listed as written,
        relative to it.

    Examples
    --------
    >>> from stages.io.simulation_files import write_surgery
    >>> write_surgery(meshes, report, model, out_dir=Path("runs/ct"))["folder"]  # doctest: +SKIP
    'simulation/surgery-setback'
    """
    folder = out_dir / "simulation" / f"surgery-{safe_name(str(report['name']))}"
    folder.mkdir(parents=True, exist_ok=True)
    files = []
    for key, mesh in meshes.items():
        fn = f"postop_{key.removeprefix('bone:')}.vtp" if key.startswith("bone:") else f"{key}.vtp"
        write_mesh(mesh, folder / fn)
        files.append(fn)
    with open(folder / "landmarks.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(
            ["name", "kind", "pre_x_mm", "pre_y_mm", "pre_z_mm", "post_x_mm", "post_y_mm", "post_z_mm",
             "move_left_mm", "move_posterior_mm", "move_up_mm", "move_mm", "ratio_to", "soft_hard_ratio"]
        )  # fmt: skip
        for r in report["landmarks"]:
            mv = r["move_head_mm"]
            w.writerow(
                [r["name"], r["kind"], *r["pre_mm"], *r["post_mm"], *mv, round(float(np.linalg.norm(mv)), 4),
                 r["ratio_to"], "" if r["ratio"] is None else r["ratio"]]
            )  # fmt: skip
    files.append("landmarks.csv")
    (folder / "surgery.json").write_text(json.dumps(report, indent=1))
    files.append("surgery.json")
    if params.render:
        from stages.report.render import render_scalar_map

        skin = meshes["postop_skin"]
        skin_h = Mesh(head_coords(model, skin.vertices_mm), skin.faces, name=skin.name)  # upright, as above
        render_scalar_map(
            skin_h, np.asarray(skin.point_arrays["displacement_magnitude_mm"]), folder / "displacement_map.png",
            size_px=params.size_px, views=("front", "left", "oblique"),
        )  # fmt: skip
        files.append("displacement_map.png")
        if _profile_overlay(model, meshes, folder / "profile_overlay.png", params.size_px):
            files.append("profile_overlay.png")
    log.info("surgery %s written to %s", report["name"], folder)
    return {"folder": str(folder.relative_to(out_dir)), "files": files}
