"""Simulated cephalograms: digitally reconstructed radiographs (DRR) with cephalostat geometry.

Geometry (the paper's cephalostat), in the head frame (origin mid-porion, x left, y
posterior, z up): the head is held by ear rods along the porion axis; the
point source lies ``L1`` from the mid-sagittal plane (lateral view) or from
the coronal plane through the porions (PA view), the film ``L2 = L1 + 150``
mm from the source.

* lateral: source at x = −L1 (patient's right), film the plane x = L2 − L1;
  image columns run anterior (face on the right), rows downward;
* PA: source behind the head at y = +L1, film the plane y = −(L2 − L1) in
  front of the face; columns run toward the patient's left (as seen facing the
  patient), rows downward; an optional head rotation θ about the ear-rod axis
  (x) models a tilted head (eq. 4).

Each pixel is the line integral of linear attenuation, μ = μ_water (1 + HU/1000)
clamped at 0, sampled through the CT volume (a log-converted radiograph: bone
bright). Saved as 16-bit PNG with a JSON sidecar; landmark projections are
exact (the same central projection applied to the 3D landmarks).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.ndimage import map_coordinates

from sample_volumes.sdf import rotation_matrix

__all__ = ["CephGeometry", "drr", "project_points", "write_ceph"]

MU_WATER_PER_MM = 0.02  # ~70 keV


@dataclass(frozen=True)
class CephGeometry:
    """Where source, subject and film are (head frame, mm) and how the film is sampled."""

    view: str  # "lateral" or "pa"
    source_midsagittal_mm: float = 1524.0  # L1
    source_film_mm: float = 1674.0  # L2 = L1 + 150
    pixel_mm: float = 0.5  # at the film
    width_px: int = 600
    height_px: int = 640
    center_px: tuple[float, float] = (300.0, 320.0)  # where the central ray meets the film (col, row)
    center_offset_mm: tuple[float, float] = (-25.0, -20.0)  # central-ray point in the subject: (y or x, z)
    rotation_deg: float = 0.0  # PA head rotation about the ear-rod (x) axis, eq. 4

    def frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(source, film origin = central point on the film, film u axis, film v axis), head frame."""
        L1, L2 = self.source_midsagittal_mm, self.source_film_mm
        a, b = self.center_offset_mm
        if self.view == "lateral":
            src = np.array([-L1, 0.0, 0.0])
            # the central ray passes the mid-sagittal plane at (0, a, b): extend it to the film
            through = np.array([0.0, a, b])
            film0 = src + (through - src) * (L2 / L1)
            u = np.array([0.0, -1.0, 0.0])  # columns: toward anterior
            v = np.array([0.0, 0.0, -1.0])  # rows: downward
        elif self.view == "pa":
            src = np.array([0.0, L1, 0.0])
            through = np.array([a, 0.0, b])
            film0 = src + (through - src) * (L2 / L1)
            u = np.array([1.0, 0.0, 0.0])  # columns: toward the patient's left
            v = np.array([0.0, 0.0, -1.0])
        else:
            raise ValueError(f"unknown view {self.view}")
        return src, film0, u, v

    def head_rotation(self) -> np.ndarray:
        """Rotation of the head in the cephalostat (PA θ about x)."""
        return rotation_matrix((1, 0, 0), self.rotation_deg)

    def as_view(self):  # -> stages.ceph.geometry.CephView
        """The same projection as the pipeline's :class:`stages.ceph.geometry.CephView` (without θ)."""
        from stages.ceph.geometry import CephView

        src, film0, u, v = self.frame()
        return CephView(
            self.view, tuple(src), tuple(film0), tuple(u), tuple(v), (self.pixel_mm, self.pixel_mm), self.center_px
        )

    def to_dict(self) -> dict:
        src, film0, u, v = self.frame()
        d = asdict(self)
        d.update(
            {
                "frame": "head (origin mid-porion, x left, y posterior, z up), mm",
                "source_mm": src.tolist(),
                "film_point_mm": film0.tolist(),
                "film_u_axis": u.tolist(),
                "film_v_axis": v.tolist(),
                "ear_rod_axis": [1.0, 0.0, 0.0],
                "image": "16-bit PNG, value = 4000 x line integral of attenuation (log image), bone bright",
            }
        )
        return d


def project_points(geom: CephGeometry, points_head_mm: np.ndarray) -> np.ndarray:
    """Central projection of head-frame points (N, 3) to pixel (col, row) on the film."""
    src, film0, u, v = geom.frame()
    n = np.cross(u, v)
    p = np.asarray(points_head_mm, float).reshape(-1, 3) @ geom.head_rotation().T
    d = p - src
    t = ((film0 - src) @ n) / (d @ n)
    hit = src + d * t[:, None]
    col = geom.center_px[0] + ((hit - film0) @ u) / geom.pixel_mm
    row = geom.center_px[1] + ((hit - film0) @ v) / geom.pixel_mm
    return np.stack([col, row], axis=1)


def drr(
    geom: CephGeometry,
    hu_zyx: np.ndarray,
    origin_mm: np.ndarray,
    spacing_mm: np.ndarray,
    head_to_scan: np.ndarray | None = None,
    step_mm: float | None = None,
    extent_mm: float = 120.0,
) -> np.ndarray:
    """Line integrals of attenuation (rows, cols) through the CT for every film pixel.

    ``head_to_scan`` maps head-frame vectors into the CT's (scanner LPS) frame,
    when the CT has a head pose. Only the part of each ray within
    ``extent_mm`` of the head-frame origin is sampled (the head is there), every
    ``step_mm`` (default: the CT's smallest voxel spacing), trilinearly.
    """
    if step_mm is None:  # sampling finer than the CT's voxels adds nothing
        step_mm = float(np.min(spacing_mm))
    src, film0, u, v = geom.frame()
    R_ceph = geom.head_rotation()
    R_scan = np.eye(3) if head_to_scan is None else np.asarray(head_to_scan, float)
    mu = np.clip(MU_WATER_PER_MM * (1.0 + hu_zyx.astype(np.float32) / 1000.0), 0.0, None)
    # the whole transform from a point on the ray (ceph frame) to CT voxel indices (x, y, z):
    # head = R_ceph^T p; scan = R_scan head; ijk = (scan - origin) / spacing
    M = (R_scan @ R_ceph.T) / np.asarray(spacing_mm, float)[:, None]
    off = -np.asarray(origin_mm, float) / np.asarray(spacing_mm, float)
    cols = np.arange(geom.width_px)
    out = np.zeros((geom.height_px, geom.width_px), np.float32)
    dist_src = np.linalg.norm(src)
    ts = np.arange(dist_src - extent_mm, dist_src + extent_mm, step_mm)
    rows_per_chunk = 16
    for r0 in range(0, geom.height_px, rows_per_chunk):
        rows = np.arange(r0, min(geom.height_px, r0 + rows_per_chunk))
        C, Rr = np.meshgrid(cols, rows)
        film = (
            film0
            + ((C.ravel() - geom.center_px[0]) * geom.pixel_mm)[:, None] * u
            + ((Rr.ravel() - geom.center_px[1]) * geom.pixel_mm)[:, None] * v
        )
        dirs = film - src
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        pts = src[None, None, :] + ts[None, :, None] * dirs[:, None, :]
        ijk = pts.reshape(-1, 3) @ M.T + off
        vals = map_coordinates(
            mu, [ijk[:, 2], ijk[:, 1], ijk[:, 0]], order=1, mode="constant", cval=0.0, prefilter=False
        )
        out[rows] = vals.reshape(len(rows), len(cols), len(ts)).sum(2) * step_mm
    return out


def write_ceph(path: Path, image: np.ndarray, geom: CephGeometry, points_px: dict[str, tuple[float, float]]) -> None:
    """16-bit PNG + ``<name>.json`` sidecar with geometry and exact landmark pixels."""
    from PIL import Image

    scaled = np.clip(np.rint(image * 4000.0), 0, 65535).astype(np.uint16)
    Image.fromarray(scaled).save(path)
    side = {"geometry": geom.to_dict(), "landmarks_px": {k: [float(a), float(b)] for k, (a, b) in points_px.items()}}
    path.with_suffix(".json").write_text(json.dumps(side, indent=2))


# What a clinician marks on each view (the paper's X-ray route): the lateral shows the midline skeleton, both
# sides' bilateral points as two images, and the soft-tissue profile; the PA shows bilateral and
# midline skeletal points and the ear rods, but neither sella, the profile nor the posterior midline.
LATERAL_SOFT = ("V'", "G'", "N'", "Prn", "Sn", "Ls", "Sto", "Li", "B'", "Pog'", "Gn'", "Me'")
PA_VISIBLE = (
    "N", "ANS", "Or_L", "Or_R", "Po_L", "Po_R", "Zy_L", "Zy_R", "Co_L", "Co_R", "Go_L", "Go_R",
    "Me", "UIT", "LIT", "U6_L", "U6_R", "L6_L", "L6_R",
)  # fmt: skip


def write_landmark_files(
    cdir: Path, geom: CephGeometry, points_px: dict[str, tuple[float, float]], bony: set[str]
) -> None:
    """``<view>_landmarks.csv`` (name,x_px,y_px) with what a clinician marks on the view (and is on
    the film); for the lateral view also ``lateral_isbi.txt``, the 19 ISBI 2015 landmarks in the
    challenge's format (when the head has all 19)."""
    import csv

    from stages.model.landmarks import ISBI_LATERAL

    view = geom.view
    if view == "lateral":
        keep = [n for n in points_px if n in bony or n in LATERAL_SOFT]
    else:
        keep = [n for n in PA_VISIBLE if n in points_px]  # an edentulous head has no incisal tips or molars
    keep = [n for n in keep if 0 <= points_px[n][0] <= geom.width_px - 1 and 0 <= points_px[n][1] <= geom.height_px - 1]
    with open(cdir / f"{view}_landmarks.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["name", "x_px", "y_px"])
        for n in keep:
            w.writerow([n, f"{points_px[n][0]:.3f}", f"{points_px[n][1]:.3f}"])
    # the ISBI file has exactly 19 lines: without all 19 points (an edentulous head has no incisal tips,
    # a resorbed ridge no B point) it is not written; the CSV holds the rest
    if view == "lateral" and all(ISBI_LATERAL[i] in points_px for i in range(1, 20)):
        lines = [f"{points_px[ISBI_LATERAL[i]][0]:.0f},{points_px[ISBI_LATERAL[i]][1]:.0f}" for i in range(1, 20)]
        (cdir / "lateral_isbi.txt").write_text("\n".join(lines) + "\n")
