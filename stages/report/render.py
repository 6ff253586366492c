"""Off-screen VTK renders of meshes to PNG (EGL, no display needed).

``render_meshes`` draws surfaces with colours and opacities from a named view
of the head frame (LPS: the face looks toward −y, up is +z).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field

from pipeline.atomic import atomic_path
from pipeline.data import HeadModel, Mesh
from pipeline.stage import Params, stage
from pipeline.toolkit_logs import vtk_errors_raise
from stages.model.assemble import muscle_lines

__all__ = ["VIEWS", "Layer", "render_frames", "render_meshes", "render_model", "render_scalar_map"]

# camera direction (from the focal point toward the camera) and view-up, head frame
VIEWS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "front": ((0.0, -1.0, 0.0), (0.0, 0.0, 1.0)),
    "left": ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),  # the patient's left side
    "right": ((-1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    "oblique": ((0.55, -0.8, 0.25), (0.0, 0.0, 1.0)),
    "top": ((0.0, 0.0, 1.0), (0.0, -1.0, 0.0)),
    "bottom": ((0.0, 0.0, -1.0), (0.0, -1.0, 0.0)),
}

COLORS = {
    "skin": (0.93, 0.76, 0.65),
    "cranium": (0.95, 0.93, 0.85),
    "skull": (0.95, 0.93, 0.85),
    "maxilla": (0.85, 0.90, 0.75),
    "mandible": (0.75, 0.85, 0.95),
    "teeth_upper": (1.0, 1.0, 1.0),
    "teeth_lower": (1.0, 1.0, 0.9),
    "air_cavity": (0.5, 0.7, 1.0),
    "muscle": (0.8, 0.2, 0.2),
}


@dataclass(frozen=True)
class Layer:
    """One mesh to draw: colour (RGB 0..1) and opacity, or its own ``rgb`` point colours."""

    mesh: Mesh
    color: tuple[float, float, float] | None = None
    opacity: float = 1.0
    use_rgb: bool = False


def _setup_offscreen() -> None:
    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")


def _surface_actor(
    polydata: Any, color: tuple[float, float, float], opacity: float = 1.0, use_rgb: bool = False
) -> Any:
    """A lit, smooth-shaded actor of a surface (normals computed on the fly, so it follows point edits);
    ``use_rgb``: coloured by its ``rgb`` point array (uint8, e.g. a scan's colours) instead of ``color``."""
    from vtkmodules.vtkFiltersCore import vtkPolyDataNormals
    from vtkmodules.vtkRenderingCore import vtkActor, vtkPolyDataMapper

    normals = vtkPolyDataNormals()
    normals.SetInputData(polydata)
    normals.SplittingOff()
    mapper = vtkPolyDataMapper()
    mapper.SetInputConnection(normals.GetOutputPort())
    if use_rgb and polydata.GetPointData().GetArray("rgb") is not None:
        mapper.ScalarVisibilityOn()
        mapper.SetScalarModeToUsePointFieldData()
        mapper.SelectColorArray("rgb")
        mapper.SetColorModeToDirectScalars()
    else:
        mapper.ScalarVisibilityOff()
    actor = vtkActor()
    actor.SetMapper(mapper)
    actor.GetProperty().SetColor(*color)
    actor.GetProperty().SetOpacity(opacity)
    actor.GetProperty().SetSpecular(0.2)
    return actor


def _aim_camera(ren: Any, lo: np.ndarray, hi: np.ndarray, view: str, zoom: float, parallel: bool = True) -> None:
    """Look at the box [lo, hi] from the named view, the whole box in the picture at zoom 1."""
    centre = (lo + hi) / 2
    radius = float(np.linalg.norm(hi - lo) / 2)
    direction, up = VIEWS[view]
    cam = ren.GetActiveCamera()
    cam.SetFocalPoint(*centre)
    cam.SetPosition(*(centre + np.asarray(direction) * radius * 4))
    cam.SetViewUp(*up)
    if parallel:
        cam.ParallelProjectionOn()
        cam.SetParallelScale(radius / zoom)
    ren.ResetCameraClippingRange()


def _aim_at_face(ren: Any, vertices_mm: np.ndarray, view: str, zoom: float, keep_mm: np.ndarray | None = None) -> None:
    """Frame the face: the front third of the head from the front, the front half from the side and
    obliquely (views whose horizontal extent is the head's depth, shown 15 % wider).

    ``keep_mm`` (K, 3): points that must be in the picture too (what moves: a chin the zoom would
    cut off); the view then widens about the same centre just enough to hold them (10 % margin).
    """
    v = vertices_mm
    front = v[v[:, 1] <= np.quantile(v[:, 1], 0.35 if view == "front" else 0.5)]
    lo, hi = front.min(0), front.max(0)
    _aim_camera(ren, lo, hi, view, zoom if view == "front" else zoom / 1.15)
    if keep_mm is None or not len(keep_mm):
        return
    cam = ren.GetActiveCamera()
    cam.OrthogonalizeViewUp()  # the picture's axes, as the camera holds them
    up, direction = np.array(cam.GetViewUp()), np.array(cam.GetDirectionOfProjection())
    q = np.asarray(keep_mm, float).reshape(-1, 3) - np.array(cam.GetFocalPoint())
    need = 1.1 * float(max(np.abs(q @ up).max(), np.abs(q @ np.cross(up, direction)).max()))
    if need > cam.GetParallelScale():  # the window is square: the scale is half its height and width
        cam.SetParallelScale(need)
        ren.ResetCameraClippingRange()


def _grab_rgb(grab: Any) -> Any:
    """The window's current picture as a PIL RGB image (``grab``: a vtkWindowToImageFilter on it)."""
    from PIL import Image
    from vtkmodules.util.numpy_support import vtk_to_numpy

    grab.Modified()
    grab.Update()
    img = grab.GetOutput()
    w, h, _ = img.GetDimensions()
    arr = vtk_to_numpy(img.GetPointData().GetScalars()).reshape(h, w, -1)[::-1]
    return Image.fromarray(np.ascontiguousarray(arr[:, :, :3]))


def render_meshes(
    layers: Sequence[Layer | Mesh],
    path: str | Path,
    *,
    view: str = "oblique",
    size: tuple[int, int] = (800, 800),
    background: tuple[float, float, float] = (1.0, 1.0, 1.0),
    parallel: bool = True,
    zoom: float = 1.0,
    points_mm: np.ndarray | None = None,
    point_radius_mm: float = 1.5,
    point_color: tuple[float, float, float] = (0.85, 0.1, 0.1),
    lines: Sequence[np.ndarray] = (),
    line_radius_mm: float = 0.8,
    line_color: tuple[float, float, float] = (0.8, 0.15, 0.15),
) -> Path:
    """Render meshes to a PNG from a named view.

    Optional marker spheres at ``points_mm`` and tubes along polylines ``lines`` (e.g. muscles).
    Rendering is off-screen (EGL), translucency by depth peeling; the PNG is written atomically and
    its folder made if missing.

    Parameters
    ----------
    layers : sequence of Layer or Mesh
        The surfaces; a bare mesh is drawn opaque in its part's colour (:data:`COLORS`).
    path : str or pathlib.Path
        The PNG to write.
    view : str, optional
        A key of :data:`VIEWS` (head frame: the face looks toward −y, up is +z).
    size : tuple of 2 int, optional
        Width and height (px).
    background : tuple of 3 float, optional
        RGB 0..1.
    parallel : bool, optional
        Parallel (orthographic) projection.
    zoom : float, optional
        Camera zoom.
    points_mm : (K, 3) float ndarray, optional
        Marker positions (mm, the meshes' frame).
    point_radius_mm : float, optional
        Marker radius (mm).
    point_color : tuple of 3 float, optional
        Marker colour.
    lines : sequence of (K, 3) ndarray, optional
        Polylines drawn as tubes (mm).
    line_radius_mm : float, optional
        Tube radius (mm).
    line_color : tuple of 3 float, optional
        Tube colour.

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    ValueError
        Every mesh is empty.
    ToolkitError
        VTK reported an error while rendering.

    Examples
    --------
    >>> from stages.report.render import Layer, render_meshes
    >>> render_meshes([Layer(model.skull["mandible"]), Layer(model.skin, opacity=0.3)],
    ...               "out/jaw.png", view="left", size=(600, 600))  # doctest: +SKIP
    PosixPath('out/jaw.png')
    """
    _setup_offscreen()
    import vtkmodules.vtkRenderingOpenGL2  # noqa: F401  (registers the OpenGL backend)
    from vtkmodules.vtkIOImage import vtkPNGWriter
    from vtkmodules.vtkRenderingCore import (
        vtkActor,
        vtkPolyDataMapper,
        vtkRenderer,
        vtkRenderWindow,
        vtkWindowToImageFilter,
    )

    ren = vtkRenderer()
    ren.SetBackground(*background)
    ren.SetUseDepthPeeling(True)
    ren.SetMaximumNumberOfPeels(24)
    ren.SetOcclusionRatio(0.0)
    win = vtkRenderWindow()
    win.SetMultiSamples(0)  # depth peeling needs it off
    win.SetOffScreenRendering(True)
    win.SetSize(*size)
    win.SetAlphaBitPlanes(True)
    win.AddRenderer(ren)
    bounds = []
    for item in layers:
        layer = item if isinstance(item, Layer) else Layer(item)
        if layer.mesh.n_faces == 0:
            continue
        color = layer.color or COLORS.get(layer.mesh.name, (0.8, 0.8, 0.8))
        ren.AddActor(_surface_actor(layer.mesh.to_vtk(), color, layer.opacity, layer.use_rgb))
        bounds.append((layer.mesh.vertices_mm.min(0), layer.mesh.vertices_mm.max(0)))
    if points_mm is not None and len(points_mm):
        from vtkmodules.vtkFiltersSources import vtkSphereSource

        for p in np.asarray(points_mm, float).reshape(-1, 3):
            sph = vtkSphereSource()
            sph.SetCenter(*p)
            sph.SetRadius(point_radius_mm)
            sph.SetThetaResolution(12)
            sph.SetPhiResolution(12)
            m = vtkPolyDataMapper()
            m.SetInputConnection(sph.GetOutputPort())
            a = vtkActor()
            a.SetMapper(m)
            a.GetProperty().SetColor(*point_color)
            ren.AddActor(a)
    if lines:
        from vtkmodules.vtkCommonCore import vtkPoints
        from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData
        from vtkmodules.vtkFiltersCore import vtkTubeFilter

        pts, cells = vtkPoints(), vtkCellArray()
        for poly in lines:
            poly = np.asarray(poly, float).reshape(-1, 3)
            cells.InsertNextCell(len(poly))
            for p in poly:
                cells.InsertCellPoint(pts.InsertNextPoint(*p))
        pd = vtkPolyData()
        pd.SetPoints(pts)
        pd.SetLines(cells)
        tube = vtkTubeFilter()
        tube.SetInputData(pd)
        tube.SetRadius(line_radius_mm)
        tube.SetNumberOfSides(10)
        m = vtkPolyDataMapper()
        m.SetInputConnection(tube.GetOutputPort())
        a = vtkActor()
        a.SetMapper(m)
        a.GetProperty().SetColor(*line_color)
        ren.AddActor(a)
    if not bounds:
        raise ValueError("nothing to render: every mesh is empty")
    lo = np.min([b[0] for b in bounds], axis=0)
    hi = np.max([b[1] for b in bounds], axis=0)
    _aim_camera(ren, lo, hi, view, zoom, parallel)
    grab = vtkWindowToImageFilter()
    grab.SetInput(win)
    grab.SetInputBufferTypeToRGB()
    writer = vtkPNGWriter()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    writer.SetInputConnection(grab.GetOutputPort())
    with atomic_path(out) as tmp, vtk_errors_raise(f"rendering {out.name}"):
        writer.SetFileName(str(tmp))
        win.Render()
        grab.Update()
        writer.Write()
    win.Finalize()
    return out


def render_frames(
    faces: np.ndarray,
    frames_mm: np.ndarray,
    out_dir: str | Path,
    *,
    layers: Sequence[Layer] = (),
    view: str = "front",
    size: tuple[int, int] = (480, 480),
    zoom: float = 1.6,
    gif: str | None = "expression.gif",
    fps: float = 30.0,
    color: tuple[float, float, float] = COLORS["skin"],
) -> list[Path]:
    """Render a moving surface, frame by frame, to ``frame_NNNN.png`` (and an animated GIF).

    The scene is built once and only the points change, so a frame costs one render; the camera
    frames the face and keeps in view what moves along its whole path.
    ``layers``: static meshes drawn with it (e.g. the skull), or pass moving
    bones as extra frames yourself.

    Parameters
    ----------
    faces : (F, 3) int ndarray
        The surface's triangles.
    frames_mm : (T, N, 3) float ndarray
        Vertex positions per frame (mm, the head frame for the named views).
    out_dir : str or pathlib.Path
        The folder for the PNGs (made if missing).
    layers : sequence of Layer, optional
        Static meshes drawn with it.
    view : str, optional
        A key of :data:`VIEWS`.
    size : tuple of 2 int, optional
        Width and height (px).
    zoom : float, optional
        Camera zoom.
    gif : str or None, optional
        The animated GIF's file name in ``out_dir``; None for none.
    fps : float, optional
        The GIF's frame rate.
    color : tuple of 3 float, optional
        The surface's colour.

    Returns
    -------
    list of pathlib.Path
        The PNG paths, in frame order.

    Raises
    ------
    ToolkitError
        VTK reported an error while rendering.

    Examples
    --------
    >>> pngs = render_frames(motion.skin_faces, skin_head_mm, "out/png", view="front", fps=30)  # doctest: +SKIP
    """
    _setup_offscreen()
    import vtkmodules.vtkRenderingOpenGL2  # noqa: F401
    from vtkmodules.util.numpy_support import numpy_to_vtk
    from vtkmodules.vtkRenderingCore import (
        vtkRenderer,
        vtkRenderWindow,
        vtkWindowToImageFilter,
    )

    from pipeline.data import Mesh

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ren = vtkRenderer()
    ren.SetBackground(1.0, 1.0, 1.0)
    win = vtkRenderWindow()
    win.SetOffScreenRendering(True)
    win.SetSize(*size)
    win.AddRenderer(ren)
    pd = Mesh(frames_mm[0], faces).to_vtk()
    ren.AddActor(_surface_actor(pd, color))
    for layer in layers:
        ren.AddActor(_surface_actor(layer.mesh.to_vtk(), layer.color or COLORS.get(layer.mesh.name, (0.8, 0.8, 0.8)),
                                    layer.opacity))  # fmt: skip
    travel = np.linalg.norm(frames_mm - frames_mm[0], axis=2).max(axis=0)  # (N,) mm over the motion
    moving = travel >= max(0.1 * float(travel.max()), 0.5)  # what moves, along its whole path
    _aim_at_face(ren, frames_mm[0], view, zoom, keep_mm=frames_mm[:, moving].reshape(-1, 3))
    grab = vtkWindowToImageFilter()
    grab.SetInput(win)
    grab.SetInputBufferTypeToRGB()
    grab.ReadFrontBufferOff()
    images, paths = [], []
    pts = pd.GetPoints()
    with vtk_errors_raise("rendering expression frames"):
        for i, x in enumerate(frames_mm):
            pts.SetData(numpy_to_vtk(np.ascontiguousarray(x, dtype=np.float64), deep=True))
            pts.Modified()
            pd.Modified()
            win.Render()
            im = _grab_rgb(grab)
            p = out / f"frame_{i:04d}.png"
            im.save(p, optimize=False, compress_level=1)
            paths.append(p)
            images.append(im)
    win.Finalize()
    if gif and images:
        # palette per frame, ms per frame from the frame rate; loop forever
        images[0].save(out / gif, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)
    return paths


class RenderParams(Params):
    """Which model renders to write to ``renders/``."""

    enabled: bool = Field(
        True,
        description="Write renders/model.png, renders/landmarks_front.png, renders/landmarks_left.png and, for a "
        "coloured scan, renders/skin_colour.png.",
    )
    size_px: int = Field(700, ge=200, le=4000, description="Width and height of each render.")


@stage(
    name="render_model",
    version="2",
    params=RenderParams,
    consumes={"model": "head_model"},
    produces=("written.renders",),
    sink=True,
    cache_files=True,
)
def render_model(model: HeadModel, params: RenderParams, out_dir: Path) -> dict[str, Any]:
    """Write the model's renders to ``renders/``: the layered model and its landmarks.

    ``renders/model.png``: translucent skin over the skull parts with the muscles drawn (the paper's
    Fig. 1(d)); ``renders/skin_colour.png`` when the skin carries a scan's ``rgb`` colours;
    ``renders/landmarks_front.png`` and ``renders/landmarks_left.png``: the skull and skin with every
    landmark. Everything is drawn in the head frame, so a model in a scanner's frame is upright.

    Parameters
    ----------
    model : HeadModel
        The model (``head_model``).
    params : RenderParams
        ``enabled`` and ``size_px``.
    out_dir : pathlib.Path
        The (staging) run folder.

    Returns
    -------
    dict
        ``files``: the PNGs written, relative to ``out_dir`` (empty when disabled).

    Examples
    --------
    >>> from stages.report.render import render_model
    >>> render_model(model, out_dir=Path("runs/ct"), size_px=400)["files"]  # doctest: +SKIP
    ['renders/model.png', 'renders/landmarks_front.png', 'renders/landmarks_left.png']
    """
    if not params.enabled:
        return {"files": []}
    from stages.physics.loads import frame_axes

    rdir = out_dir / "renders"
    size = (params.size_px, params.size_px)
    # the views are the head frame's: a model in a scanner's frame (a rotated CT, a surface scan) is drawn in it
    o, R = frame_axes(model)

    def head(m: Mesh) -> Mesh:
        return Mesh((m.vertices_mm - o) @ R.T, m.faces, m.point_arrays, name=m.name)

    skin = head(model.skin)
    skull = [Layer(head(m)) for m in model.skull.values()]
    files = []
    render_meshes(
        [*skull, Layer(skin, opacity=0.35)], rdir / "model.png", view="oblique", size=size,
        lines=[(ln - o) @ R.T for ln in muscle_lines(model)],
    )  # fmt: skip
    files.append("renders/model.png")
    if "rgb" in skin.point_arrays:  # the scan's colours on the skin
        render_meshes([Layer(skin, use_rgb=True)], rdir / "skin_colour.png", view="oblique", size=size)
        files.append("renders/skin_colour.png")
    if model.landmarks:
        pts = (np.array([v.position_mm for v in model.landmarks.values()]) - o) @ R.T
        for view in ("front", "left"):
            render_meshes(
                [*skull, Layer(skin, opacity=0.25)], rdir / f"landmarks_{view}.png", view=view, size=size,
                points_mm=pts, point_radius_mm=1.8,
            )  # fmt: skip
            files.append(f"renders/landmarks_{view}.png")
    return {"files": files}


def render_scalar_map(
    mesh: Mesh,
    scalars: np.ndarray,
    path: str | Path,
    *,
    title: str = "displacement (mm)",
    views: Sequence[str] = ("front", "left"),
    size_px: int = 480,
    range_: tuple[float, float] | None = None,
) -> Path:
    """A surface coloured by a point scalar (blue → red), one tile per view side by side, and the colour bar.

    The colour bar sits in a strip of its own at the right (so that it hides none of the surface).
    Each tile frames the face (:func:`_aim_at_face`) and keeps in the picture every vertex whose value
    is at least a tenth of the way up the range: what moves (the chin, the skin under it).

    Parameters
    ----------
    mesh : Mesh
        The surface (mm, the head frame for the named views).
    scalars : (N,) float ndarray
        The value per vertex.
    path : str or pathlib.Path
        The PNG to write (atomically; its folder must exist).
    title : str, optional
        The colour bar's title.
    views : sequence of str, optional
        Keys of :data:`VIEWS`, one tile each.
    size_px : int, optional
        Each tile's width and height (px).
    range_ : tuple of 2 float, optional
        The colour range; default the values'.

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    ToolkitError
        VTK reported an error while rendering.
    """
    _setup_offscreen()
    import vtkmodules.vtkRenderingOpenGL2  # noqa: F401
    from PIL import Image
    from vtkmodules.util.numpy_support import numpy_to_vtk
    from vtkmodules.vtkRenderingAnnotation import vtkScalarBarActor
    from vtkmodules.vtkRenderingCore import vtkRenderer, vtkRenderWindow, vtkWindowToImageFilter

    values = np.ascontiguousarray(scalars, dtype=np.float64)
    pd = mesh.to_vtk()
    arr = numpy_to_vtk(values, deep=True)
    arr.SetName("value")
    pd.GetPointData().SetScalars(arr)
    lo, hi = range_ or (float(np.min(values)), float(max(np.max(values), np.min(values) + 1e-6)))
    ren = vtkRenderer()
    ren.SetBackground(1.0, 1.0, 1.0)
    win = vtkRenderWindow()
    win.SetOffScreenRendering(True)
    win.SetSize(size_px, size_px)
    win.AddRenderer(ren)
    actor = _surface_actor(pd, (1.0, 1.0, 1.0))
    mapper = actor.GetMapper()
    mapper.ScalarVisibilityOn()
    mapper.SetScalarModeToUsePointData()
    mapper.SetScalarRange(lo, hi)
    lut = mapper.GetLookupTable()
    lut.SetHueRange(0.667, 0.0)  # blue (small) to red (large)
    lut.Build()
    ren.AddActor(actor)
    grab = vtkWindowToImageFilter()
    grab.SetInput(win)
    grab.SetInputBufferTypeToRGB()
    grab.ReadFrontBufferOff()
    moving = mesh.vertices_mm[values >= lo + 0.1 * (hi - lo)]
    tiles = []
    with vtk_errors_raise("rendering a colour map"):
        for view in views:
            _aim_at_face(ren, mesh.vertices_mm, view, 1.5, keep_mm=moving)
            win.Render()
            tiles.append(_grab_rgb(grab))
        # the colour bar alone, in a strip a third of a tile wide, its text at a fixed readable size
        ren.RemoveActor(actor)
        bar = vtkScalarBarActor()
        bar.SetLookupTable(lut)
        bar.SetTitle(title)
        bar.SetNumberOfLabels(5)
        bar.SetLabelFormat("%.1f")
        bar.UnconstrainedFontSizeOn()
        for prop, pt in ((bar.GetTitleTextProperty(), 15), (bar.GetLabelTextProperty(), 13)):
            prop.SetColor(0, 0, 0)
            prop.SetFontSize(pt)
            prop.BoldOff()
            prop.ItalicOff()
            prop.ShadowOff()
        bar.GetPositionCoordinate().SetValue(0.05, 0.08)  # the title is centred over bar and labels
        bar.SetWidth(0.9)
        bar.SetHeight(0.8)
        bar.SetBarRatio(0.3)
        ren.AddViewProp(bar)
        strip_px = max(size_px // 3, 160)  # "displacement (mm)" at 15 pt is ~130 px wide
        win.SetSize(strip_px, size_px)
        win.Render()
        strip = _grab_rgb(grab)
    win.Finalize()
    canvas = Image.new("RGB", (size_px * len(tiles) + strip.width, size_px), "white")
    for i, t in enumerate(tiles):
        canvas.paste(t, (i * size_px, 0))
    canvas.paste(strip, (size_px * len(tiles), 0))
    out = Path(path)
    with atomic_path(out) as tmp:
        canvas.save(tmp)
    return out
