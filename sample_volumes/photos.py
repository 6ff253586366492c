"""Simulated face photographs: frontal and profile colour renders of the phantom's skin.

A perspective camera (pinhole) at a known distance with a known focal length
looks at the head (head frame: x left, y posterior, z up) against a plain
background; the skin has a skin colour and redder lips. The intrinsics and
extrinsics go into the sidecar, and every feature point's 2D position is the
exact pinhole projection of its 3D point (checked against VTK's own
world-to-display transform in the tests).

Frontal feature points (the paper's, 63 in all): 12 on each eye contour (the
lid line of the closed eyes, upper and lower lid), 5 on the lower nose (alae,
alar bases, subnasale), 17 on the mouth contour (the vermilion border), 17 on
the face outline (silhouette from ear level around the chin).
Profile points: the soft-tissue profile landmarks.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from pipeline.data import Landmarks, Mesh

__all__ = ["Camera", "frontal_feature_points", "frontal_feature_points_3d", "render_photo", "write_photo"]

SKIN_RGB = (0.87, 0.68, 0.56)
LIP_RGB = (0.72, 0.36, 0.36)
BACKGROUND_RGB = (0.93, 0.95, 0.97)


@dataclass(frozen=True)
class Camera:
    """A pinhole camera in the head frame (mm); ``focal_mm`` on a 24 mm-high sensor."""

    view: str
    position_mm: tuple[float, float, float]
    target_mm: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    focal_mm: float = 85.0
    sensor_height_mm: float = 24.0
    width_px: int = 800
    height_px: int = 800

    @classmethod
    def frontal(cls, distance_mm: float = 1000.0) -> Camera:
        return cls("frontal", (0.0, -distance_mm, -10.0), (0.0, 0.0, -10.0))

    @classmethod
    def profile(cls, distance_mm: float = 1000.0) -> Camera:
        # from the patient's right: the face looks to the image's right
        return cls("profile", (-distance_mm, -40.0, -10.0), (0.0, -40.0, -10.0))

    @property
    def view_angle_deg(self) -> float:
        return float(np.degrees(2 * np.arctan(self.sensor_height_mm / (2 * self.focal_mm))))

    @property
    def focal_px(self) -> float:
        return (self.height_px / 2) / np.tan(np.radians(self.view_angle_deg) / 2)

    def axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(right, down, forward) unit vectors of the image in the head frame."""
        fwd = np.subtract(self.target_mm, self.position_mm).astype(float)
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, self.up)
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        return right, down, fwd

    def project(self, points_mm: np.ndarray) -> np.ndarray:
        """Pixel (col, row) of head-frame points (N, 3); row 0 at the top."""
        right, down, fwd = self.axes()
        d = np.asarray(points_mm, float).reshape(-1, 3) - np.asarray(self.position_mm)
        z = d @ fwd
        cx, cy = self.width_px / 2.0, self.height_px / 2.0
        return np.stack([cx + self.focal_px * (d @ right) / z, cy + self.focal_px * (d @ down) / z], axis=1)

    def mm_per_px_at(self, distance_mm: float) -> float:
        return distance_mm / self.focal_px

    def to_dict(self) -> dict:
        d = asdict(self)
        right, down, fwd = self.axes()
        d.update(
            view_angle_deg=self.view_angle_deg,
            focal_px=self.focal_px,
            principal_point_px=[self.width_px / 2.0, self.height_px / 2.0],
            axes_right_down_forward=[right.tolist(), down.tolist(), fwd.tolist()],
            frame="head (origin mid-porion, x left, y posterior, z up), mm",
        )
        return d


def lip_weight(anatomy, points_mm: np.ndarray) -> np.ndarray:
    """0..1 per skin point: how much the lips stand out of the face there (1 = vermilion).

    The vermilion is where the lip solids rise above the face without them; the
    border (weight 0.5) is where they rise by 0.5 mm. Values are exact within
    20 mm of the lips (``eval_bounded`` pad), far more than the ramp needs.
    """
    lips = anatomy.features["lips"].eval_bounded(points_mm, 20.0)
    face = anatomy.features["face_without_lips"].eval_bounded(points_mm, 20.0)
    return np.clip(face - lips, 0.0, 1.0)


def skin_colors(anatomy, mesh: Mesh) -> np.ndarray:
    """Per-vertex RGB (uint8): skin colour, lips redder."""
    w = lip_weight(anatomy, mesh.vertices_mm)[:, None]
    rgb = (1 - w) * np.array(SKIN_RGB) + w * np.array(LIP_RGB)
    return np.clip(np.rint(rgb * 255), 0, 255).astype(np.uint8)


def render_photo(mesh: Mesh, camera: Camera, colors_rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Render the skin; returns (image (H, W, 3) uint8, face mask (H, W) bool)."""
    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    import vtkmodules.vtkRenderingOpenGL2  # noqa: F401
    from vtkmodules.util import numpy_support as ns
    from vtkmodules.vtkFiltersCore import vtkPolyDataNormals
    from vtkmodules.vtkRenderingCore import (
        vtkActor,
        vtkLight,
        vtkPolyDataMapper,
        vtkRenderer,
        vtkRenderWindow,
        vtkWindowToImageFilter,
    )

    pd = mesh.to_vtk()
    c = ns.numpy_to_vtk(colors_rgb, deep=True)
    c.SetName("rgb")
    pd.GetPointData().SetScalars(c)
    normals = vtkPolyDataNormals()
    normals.SetInputData(pd)
    normals.SplittingOff()
    mapper = vtkPolyDataMapper()
    mapper.SetInputConnection(normals.GetOutputPort())
    mapper.SetColorModeToDirectScalars()
    actor = vtkActor()
    actor.SetMapper(mapper)
    actor.GetProperty().SetSpecular(0.1)
    actor.GetProperty().SetDiffuse(0.85)
    actor.GetProperty().SetAmbient(0.25)
    ren = vtkRenderer()
    ren.SetBackground(*BACKGROUND_RGB)
    ren.AddActor(actor)
    ren.AutomaticLightCreationOff()
    light = vtkLight()
    light.SetLightTypeToCameraLight()
    light.SetPosition(0.3, 0.4, 1.0)
    light.SetFocalPoint(0, 0, 0)
    ren.AddLight(light)
    cam = ren.GetActiveCamera()
    cam.SetPosition(*camera.position_mm)
    cam.SetFocalPoint(*camera.target_mm)
    cam.SetViewUp(*camera.up)
    cam.SetViewAngle(camera.view_angle_deg)
    ren.ResetCameraClippingRange()
    win = vtkRenderWindow()
    win.SetOffScreenRendering(True)
    win.SetSize(camera.width_px, camera.height_px)
    win.AddRenderer(ren)
    win.Render()
    grab = vtkWindowToImageFilter()
    grab.SetInput(win)
    grab.SetInputBufferTypeToRGB()
    grab.Update()
    img = grab.GetOutput()
    arr = ns.vtk_to_numpy(img.GetPointData().GetScalars()).reshape(camera.height_px, camera.width_px, 3)[::-1]
    # the mask: a second pass would cost a render; the plain background is exact
    bg = np.rint(np.array(BACKGROUND_RGB) * 255).astype(int)
    mask = np.any(np.abs(arr.astype(int) - bg) > 2, axis=2)
    win.Finalize()
    return np.ascontiguousarray(arr), mask


def _lid_points(anatomy, skin_sdf, side: float) -> np.ndarray:
    """12 points along one closed eye's lid line (6 upper, 6 lower lid), on the skin."""
    from sample_volumes.sdf import project_to_surface

    f = anatomy.shape.scale * np.array([anatomy.shape.width, anatomy.shape.depth, anatomy.shape.height])
    c = np.array([33.0 * side, -80.0, 16.0]) * f
    rx = 14.0 * f[0]
    t = np.linspace(-0.92, 0.92, 6)
    pts = []
    for dz in (0.7, -0.7):  # the lid margins just above and below the fissure
        line = np.stack([c[0] + side * t * rx, np.full(6, c[1] + 4.0), np.full(6, c[2] + dz)], axis=1)
        pts.append(project_to_surface(skin_sdf, line))
    return np.vstack(pts)


def frontal_feature_points(anatomy, landmarks: Landmarks, skin: Mesh, camera: Camera) -> dict[str, tuple[float, float]]:
    """The 63 frontal feature points (name -> pixel), see the module docstring."""
    pts = frontal_feature_points_3d(anatomy, landmarks, skin, camera)
    return {k: tuple(float(x) for x in camera.project(p[None])[0]) for k, p in pts.items()}


def frontal_feature_points_3d(anatomy, landmarks: Landmarks, skin: Mesh, camera: Camera) -> dict[str, np.ndarray]:
    """The 63 frontal feature points as 3D skin points (head frame, mm); the mouth's and the
    outline's depend on the view (``camera``)."""
    from sample_volumes.sdf import project_to_surface

    skin_sdf = anatomy.parts["skin"]
    pts: dict[str, np.ndarray] = {}
    for side, tag in ((-1.0, "R"), (1.0, "L")):
        for i, p in enumerate(_lid_points(anatomy, skin_sdf, side)):
            pts[f"eye_{tag}_{i + 1:02d}"] = p
    al_r, al_l, sn = (np.array(landmarks[n].position_mm) for n in ("Al_R", "Al_L", "Sn"))
    base = project_to_surface(skin_sdf, np.stack([(al_r + sn) / 2, (al_l + sn) / 2]))
    for i, p in enumerate([al_r, base[0], sn, base[1], al_l]):
        pts[f"nose_{i + 1:02d}"] = p
    # mouth: the vermilion border (the lip weight's 0.5 contour on the skin), where 17 rays from the
    # ring's centroid meet it in the image (stages.photo.features' definition)
    for i, p in enumerate(_mouth_points(anatomy, skin, camera)):
        pts[f"mouth_{i + 1:02d}"] = p
    for i, p in enumerate(jaw_outline(anatomy, landmarks)):
        pts[f"outline_{i + 1:02d}"] = p
    return pts


def _mouth_points(anatomy, skin: Mesh, camera: Camera) -> np.ndarray:
    """17 3D points on the vermilion border (see :func:`frontal_feature_points`)."""
    from vtkmodules.util import numpy_support as ns

    from stages.mesh.geometry import iso_polylines
    from stages.photo.features import MOUTH_ANGLES_RAD, centroid, ray_hits

    pd = skin.to_vtk()
    w = np.zeros(skin.n_vertices)
    front = skin.vertices_mm[:, 1] < -75.0  # the lips' weight is only evaluated in front of the face
    w[front] = lip_weight(anatomy, skin.vertices_mm[front])
    arr = ns.numpy_to_vtk(w, deep=True)
    arr.SetName("lip")
    pd.GetPointData().SetScalars(arr)
    ring3 = iso_polylines(pd, 0.5, "vermilion border")[0]  # the outer border
    ring = camera.project(ring3)
    nxt = np.roll(ring3, -1, axis=0)
    return np.array(
        [ring3[k] + u * (nxt[k] - ring3[k]) for k, u, _p in ray_hits(centroid(ring), ring, MOUTH_ANGLES_RAD)]
    )


def jaw_outline(anatomy, landmarks: Landmarks, n: int = 17) -> np.ndarray:
    """3D face-outline points on the skin: from below the right ear down the ramus, along the
    jaw's lower border round the chin, and up to below the left ear (``n`` points)."""
    from sample_volumes.sdf import ray_hit

    mand, skin = anatomy.parts["mandible"], anatomy.parts["skin"]
    L = {k: np.array(landmarks[k].position_mm) for k in ("Ar_R", "Go_R", "Me", "Go_L", "Ar_L")}
    border = []
    for a, b in ((L["Go_R"], L["Me"]), (L["Me"], L["Go_L"])):
        for t in np.linspace(0, 1, 5)[1:-1]:
            q = a + t * (b - a) + np.array([0, 0, 8.0])
            hit = ray_hit(mand, q[None], np.array([[0, 0, -1.0]]), max_mm=30)[0]
            border.append(hit if np.isfinite(hit).all() else q)
    ctrl = np.array([L["Ar_R"], L["Go_R"], *border[:3], L["Me"], *border[3:], L["Go_L"], L["Ar_L"]])
    from stages.mesh.geometry import resample_polyline

    bone = resample_polyline(ctrl, n=n)
    # push each bony point out to the skin, away from the head's long axis
    centre = np.column_stack([np.zeros(n), bone[:, 1] * 0.6, np.maximum(bone[:, 2], -45.0)])
    dirs = bone - centre
    return ray_hit(skin, bone, dirs, max_mm=60)


def write_photo(path: Path, image: np.ndarray, camera: Camera, points_px: dict[str, tuple[float, float]]) -> None:
    """PNG + ``<name>.json`` with the camera and the exact 2D points."""
    from PIL import Image

    Image.fromarray(image).save(path)
    side = {"camera": camera.to_dict(), "points_px": {k: [a, b] for k, (a, b) in points_px.items()}}
    path.with_suffix(".json").write_text(json.dumps(side, indent=2))
