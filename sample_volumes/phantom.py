"""The synthetic head phantom: parameters, CT volume and label map, files.

``make_phantom(PhantomParams(...))`` gives the ground-truth label map and a
simulated CT in HU (partial volume, noise) on the requested grid, in scanner
LPS millimetres. ``write_phantom(phantom, out)`` writes the DICOM series, NRRD
volumes and ``phantom.json`` (the parameters that made it).

Deterministic: the same parameters and seed give byte-identical volumes.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import SimpleITK as sitk
from pydantic import BaseModel, ConfigDict, Field

from sample_volumes.anatomy import Anatomy, AnatomyShape, build_anatomy
from sample_volumes.raster import HU, Raster, rasterize
from sample_volumes.sdf import Grid, rotation_matrix

__all__ = ["Phantom", "PhantomParams", "make_phantom", "write_phantom"]

GENERATOR_VERSION = "1"


class PhantomParams(BaseModel):
    """Everything that defines a phantom; ``phantom.json`` stores it."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = "normal"
    seed: int = 0
    scale: float = Field(1.0, gt=0.5, lt=1.5)
    width: float = Field(1.0, gt=0.7, lt=1.3)
    height: float = Field(1.0, gt=0.7, lt=1.3)
    depth: float = Field(1.0, gt=0.7, lt=1.3)
    prognathism_mm: float = Field(0.0, ge=-10, le=12, description="+ mandible forward, - backward")
    asymmetry_mm: float = Field(0.0, ge=-8, le=8, description="chin shift to the patient's left (+x)")
    soft_tissue_scale: float = Field(1.0, gt=0.5, lt=2.0)
    pixel_mm: float = Field(1.6, gt=0.1, le=4.0)
    slice_mm: float = Field(2.0, gt=0.1, le=8.0)
    fov_mm: float = Field(240.0, gt=100, le=500)
    z_from_mm: float = Field(-140.0, description="lowest slice, head frame z")
    z_to_mm: float = Field(134.0, description="highest slice, head frame z")
    noise_hu: float = Field(15.0, ge=0)
    pose_deg: tuple[float, float, float] = Field((0.0, 0.0, 0.0), description="head rotation about x, y, z")
    supersample: int = Field(3, ge=1, le=5)

    def anatomy_shape(self) -> AnatomyShape:
        return AnatomyShape(
            scale=self.scale,
            width=self.width,
            height=self.height,
            depth=self.depth,
            prognathism_mm=self.prognathism_mm,
            asymmetry_mm=self.asymmetry_mm,
            soft_tissue_scale=self.soft_tissue_scale,
        )

    def grid(self) -> Grid:
        n_xy = round(self.fov_mm / self.pixel_mm)
        n_z = int(np.floor((self.z_to_mm - self.z_from_mm) / self.slice_mm)) + 1
        half = (n_xy - 1) * self.pixel_mm / 2.0
        # the face is at -y: centre the field of view a little anterior of the porions
        return Grid(
            origin_mm=(-half, -half - 5.0, self.z_from_mm),
            spacing_mm=(self.pixel_mm, self.pixel_mm, self.slice_mm),
            size_xyz=(n_xy, n_xy, n_z),
        )

    def head_rotation(self) -> np.ndarray:
        """Rotation taking head-frame vectors to scanner LPS (head pose)."""
        rx, ry, rz = self.pose_deg
        return rotation_matrix((0, 0, 1), rz) @ rotation_matrix((0, 1, 0), ry) @ rotation_matrix((1, 0, 0), rx)


@dataclass
class Phantom:
    """A generated phantom: parameters, anatomy, and the rasterised ground truth + CT."""

    params: PhantomParams
    anatomy: Anatomy
    raster: Raster
    ct_hu_zyx: np.ndarray  # int16, with noise

    def _image(self, arr: np.ndarray) -> sitk.Image:
        g = self.raster.grid
        img = sitk.GetImageFromArray(arr)
        img.SetSpacing(g.spacing_mm)
        img.SetOrigin(g.origin_mm)
        img.SetDirection((1, 0, 0, 0, 1, 0, 0, 0, 1))
        return img

    def ct_image(self) -> sitk.Image:
        """The simulated CT, int16 HU, scanner LPS."""
        return self._image(self.ct_hu_zyx)

    def label_image(self) -> sitk.Image:
        """The ground-truth label map (pipeline.data.TISSUE_LABELS values), uint8."""
        return self._image(self.raster.labels_zyx)

    def to_dict(self) -> dict[str, Any]:
        return {
            "generator": "headmodel.sample_volumes",
            "generator_version": GENERATOR_VERSION,
            "params": self.params.model_dump(mode="json"),
            "anatomy_shape": asdict(self.anatomy.shape),
            "hu": asdict(HU()),
            "grid": asdict(self.raster.grid),
            "labels": {
                "0": "background",
                "1": "soft_tissue",
                "2": "cranium",
                "3": "maxilla",
                "4": "mandible",
                "5": "teeth_upper",
                "6": "teeth_lower",
                "7": "air_cavity",
                "8": "metal",
            },
        }


def make_phantom(params: PhantomParams | None = None) -> Phantom:
    """Generate a phantom (deterministic for given parameters)."""
    params = params or PhantomParams()
    anatomy = build_anatomy(params.anatomy_shape())
    to_scan = params.head_rotation()
    raster = rasterize(anatomy, params.grid(), to_head=to_scan, supersample=params.supersample)
    rng = np.random.default_rng(params.seed)
    noisy = raster.hu_zyx + rng.normal(0.0, params.noise_hu, raster.hu_zyx.shape).astype(np.float32)
    ct = np.clip(np.rint(noisy), -1024, 3071 + 1024).astype(np.int16)
    return Phantom(params, anatomy, raster, ct)


def write_phantom(phantom: Phantom, out: str | Path, *, dicom: bool = True, nrrd: bool = True, **dicom_kw: Any) -> Path:
    """Write ``out/ct/`` (DICOM series), ``out/ct.nrrd``, ``out/labels.nrrd``, ``out/phantom.json``."""
    from sample_volumes.dicom_out import write_ct_series

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if dicom:
        write_ct_series(phantom.ct_image(), out / "ct", seed=phantom.params.seed, name=phantom.params.name, **dicom_kw)
    if nrrd:
        sitk.WriteImage(phantom.ct_image(), str(out / "ct.nrrd"), useCompression=True)
        sitk.WriteImage(phantom.label_image(), str(out / "labels.nrrd"), useCompression=True)
    (out / "phantom.json").write_text(json.dumps(phantom.to_dict(), indent=2))
    return out
