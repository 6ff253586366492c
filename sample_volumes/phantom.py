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

from pipeline.data import TISSUE_LABELS, Landmarks
from sample_volumes.anatomy import Anatomy, AnatomyShape, Scaled, Warped, _arch, _mandible_warp, build_anatomy
from sample_volumes.raster import HU, LABEL_OF, Raster, rasterize
from sample_volumes.sdf import SDF, Ellipsoid, Grid, RoundCone, Shell, Subtraction, Union, rotation_matrix

__all__ = ["Phantom", "PhantomParams", "make_phantom", "write_phantom"]

# written into phantom.json: a phantom made by another version of the generator is made again
# (``headmodel regress``, the benchmarks' cached phantoms)
GENERATOR_VERSION = "3"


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
    metal: bool = Field(False, description="dental metal (>= 3000 HU) on two molars, with streak artefacts")
    braces: bool = Field(
        False, description="fixed orthodontic braces: a metal bracket on every crown and an archwire, with streaks"
    )
    streak_hu: float = Field(450.0, ge=0, description="amplitude of the metal streaks")
    table: bool = Field(False, description="a CT head-rest (300 HU) under the occiput, 3 mm from the skin")
    holder: bool = Field(
        False, description="a head-holder's two side plates (300 HU, 3 mm thick) pressed against the temples"
    )
    neck_bones: bool = Field(False, description="cervical vertebrae C1-C6 and the hyoid (truth label 10)")
    edentulous: bool = Field(False, description="no teeth (no crowns, no sockets; the jaws where they were)")
    ridge_resorption_mm: float = Field(
        0.0, ge=0, le=15, description="edentulous: the alveolar ridges' loss of height (mandible; maxilla 0.6 of it)"
    )
    trabecular_hu: float = Field(
        0.0,
        ge=0,
        le=500,
        description="standard deviation (HU, before the voxel's averaging) of a trabecular texture in the "
        "cancellous bone (diploe, jaws); 0: uniform cancellous HU",
    )
    trabecular_mm: float = Field(2.0, gt=0.5, le=10.0, description="mean wavelength of the trabecular texture")
    supersample: int = Field(2, ge=1, le=5, description="sub-samples per axis for partial volume (2: 8 per voxel)")

    def anatomy_shape(self) -> AnatomyShape:
        return AnatomyShape(
            scale=self.scale,
            width=self.width,
            height=self.height,
            depth=self.depth,
            prognathism_mm=self.prognathism_mm,
            asymmetry_mm=self.asymmetry_mm,
            soft_tissue_scale=self.soft_tissue_scale,
            teeth=not self.edentulous,
            ridge_resorption_mm=self.ridge_resorption_mm,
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

    def truth_landmarks(self) -> Landmarks:
        """The exact landmarks in scanner LPS (all of them, also those outside the CT's field of view)."""
        from sample_volumes.truth_landmarks import phantom_landmarks, transform_landmarks

        lms_head, _ = phantom_landmarks(self.anatomy)
        return transform_landmarks(lms_head, self.params.head_rotation(), np.zeros(3))

    def to_dict(self) -> dict[str, Any]:
        return {
            "generator": "headmodel.sample_volumes",
            "generator_version": GENERATOR_VERSION,
            "params": self.params.model_dump(mode="json"),
            "anatomy_shape": asdict(self.anatomy.shape),
            "hu": asdict(HU()),
            "grid": asdict(self.raster.grid),
            # the truth's labels: the pipeline's table, for the values the raster writes
            "labels": {str(k): v for k, v in TISSUE_LABELS.items() if k == 0 or k in LABEL_OF.values()},
        }


def _head_scaled(anatomy: Anatomy, sdf: SDF) -> SDF:
    """An extra solid built in the generic head's frame, scaled with the head (as the anatomy's parts)."""
    shape = anatomy.shape
    f = shape.scale * np.array([shape.width, shape.depth, shape.height])
    return sdf if np.allclose(f, 1.0) else Scaled(sdf, f)


def metal_fillings(anatomy: Anatomy) -> SDF:
    """Amalgam fillings in the upper right and lower left first molars (occlusal, 2 mm deep); the lower one
    follows the mandible's warp (prognathism, asymmetry) as its crown does."""
    shape = anatomy.shape
    lower = Ellipsoid((19.5, -47.8, -52.5), (2.6, 2.6, 2.0))
    if shape.prognathism_mm or shape.asymmetry_mm:
        lower = Warped(lower, _mandible_warp(shape), abs(shape.prognathism_mm) + abs(shape.asymmetry_mm) + 1)
    return _head_scaled(anatomy, Union([Ellipsoid((-21.3, -49.4, -51.5), (2.6, 2.6, 2.0)), lower]))


def braces(anatomy: Anatomy) -> SDF:
    """Fixed orthodontic appliances, as pre-surgical orthodontic patients wear them: a 3 mm steel bracket
    on the labial face of each of the 28 crowns (on the lower ones they follow the mandible's warp) and a
    0.8 mm archwire through each arch's brackets; metal (3500 HU), with the metal streaks.

    The crowns' positions are the anatomy's (``build_anatomy``: upper arch ``_arch(25, -78, -38)`` at
    z -47.5, lower ``_arch(23, -75, -37)`` at z -57.5, 14 each, crowns 4.0-4.2 mm in radius).
    """

    def arch_appliance(x_half: float, y_front: float, y_back: float, z: float) -> SDF:
        c = _arch(x_half, y_front, y_back, z, n=14)
        a = (y_back - y_front) / x_half**2
        n = np.stack([2 * a * c[:, 0], -np.ones(len(c)), np.zeros(len(c))], axis=1)
        n /= np.linalg.norm(n, axis=1, keepdims=True)  # labial: out of the arch
        b = c + 5.0 * n  # on the crown's face (its radius 4.1 mm), standing 0.9 mm proud
        w = c + 5.6 * n
        return Union(
            [Ellipsoid(p, (1.5, 1.5, 1.5)) for p in b] + [RoundCone(w[i], w[i + 1], 0.4) for i in range(len(w) - 1)],
            k=0,
        )

    shape = anatomy.shape
    upper = arch_appliance(25, -78, -38, -47.5)
    pad = abs(shape.prognathism_mm) + abs(shape.asymmetry_mm) + 1
    lower = Warped(arch_appliance(23, -75, -37, -57.5), _mandible_warp(shape), pad)
    return _head_scaled(anatomy, Union([upper, lower], k=0))


def neck_bones(anatomy: Anatomy) -> SDF:
    """Cervical vertebrae C1-C6 (in the field of view) and the hyoid, as a head CT shows them.

    The atlas is a ring 1.8 mm under the skull base (the atlanto-occipital joint space) around the
    foramen magnum, the axis' dens rising into it; C3 and below every 17 mm (13 mm bodies, 4 mm
    discs), each with its arch and spinous process, behind the pharynx; the hyoid a U-shaped bar
    below the floor of the mouth, 20 mm from the mandible. Not a model part: its truth label is
    ``neck_bones`` (10) and it has no exact surface. Scaled with the head.
    """

    def ring(c: tuple[float, float, float], outer: tuple, inner: tuple) -> SDF:
        return Subtraction(Ellipsoid(c, outer), Ellipsoid(np.asarray(c, float) + (0, 2, 0), inner), k=1.0)

    parts: list[SDF] = [ring((0, 34, -40), (36, 22, 5), (16, 15, 12))]  # C1, the atlas
    parts += [  # C2: body and dens, posterior arch, spinous process
        Union([Ellipsoid((0, 30, -63), (9, 8, 9)), RoundCone((0, 28, -56), (0, 26, -42), 5, 4)], k=2),
        ring((0, 42, -62), (21, 19, 4), (12, 12, 10)),
        RoundCone((0, 58, -62), (0, 70, -67), 4, 3),
    ]
    for z in (-82.0, -99.0, -116.0, -133.0):
        parts += [
            Union([Ellipsoid((0, 30, z), (10, 8, 6.5)), ring((0, 42, z + 1), (20, 18, 3.5), (11, 11, 10))], k=2),
            RoundCone((0, 58, z + 1), (0, 68, z - 4), 3.5, 2.5),
        ]
    parts.append(
        Union(
            [RoundCone((-11, -24, -106), (11, -24, -106), 3.5)]
            + [RoundCone((s * 11, -24, -106), (s * 22, -6, -102), 2.5, 1.5) for s in (1, -1)],
            k=2,
        )
    )
    return _head_scaled(anatomy, Union(parts, k=0))


def head_rest(anatomy: Anatomy) -> SDF:
    """A curved carbon-fibre head-rest under the back of the head (supine: +y), separate from the skin."""
    r_in = 108.0 * anatomy.shape.scale
    cradle = Shell(RoundCone((0, 0, -150), (0, 0, 140), r_in + 8.0), 8.0)
    # keep only the posterior part of the cylinder shell
    return Subtraction(cradle, Ellipsoid((0, -60, 0), (400, 140, 400)), k=0)


#: the head-holder's side plates: half-thickness, half-height and half-depth (mm), and where on the head
#: they press (head frame: the temple, in front of and above the ear canal)
HOLDER_PLATE_MM = (1.5, 30.0, 35.0)
HOLDER_AT_YZ_MM = (0.0, 5.0)


def side_plates(anatomy: Anatomy) -> SDF:
    """A head-holder's two side plates (flat discs, plastic) pressed against the temples: each touches the
    skin, so that partial volume joins it to the head as a real holder's plates do."""
    skin = anatomy.sdf("skin")
    y, z = HOLDER_AT_YZ_MM
    xs = np.linspace(0.0, 150.0, 1501)
    d = skin(np.column_stack([xs, np.full_like(xs, y), np.full_like(xs, z)]))
    x_skin = float(xs[np.nonzero(d < 0)[0].max()])  # the skin's lateral surface there
    t, h, w = HOLDER_PLATE_MM
    plates = [Ellipsoid((side * (x_skin + t - 0.5), y, z), (t, w, h)) for side in (-1.0, 1.0)]
    return Union(plates, k=0)


def metal_streaks(raster: Raster, amplitude_hu: float) -> np.ndarray:
    """Streak artefacts radiating in-plane from metal (a common CT look-alike, not a reconstruction).

    In every slice with metal, HU change by ``amplitude · cos(12 θ) · exp(−r / 40 mm)`` around
    the metal's centroid, inside the body; alternating bright and dark rays as filtered
    back-projection of photon-starved rays gives them.
    """
    lab = raster.labels_zyx
    out = np.zeros(lab.shape, np.float32)
    g = raster.grid
    ys = g.origin_mm[1] + np.arange(g.size_xyz[1]) * g.spacing_mm[1]
    xs = g.origin_mm[0] + np.arange(g.size_xyz[0]) * g.spacing_mm[0]
    Y, X = np.meshgrid(ys, xs, indexing="ij")
    for k in np.nonzero((lab == 8).any(axis=(1, 2)))[0]:
        m = lab[k] == 8
        cy, cx = Y[m].mean(), X[m].mean()
        r = np.hypot(Y - cy, X - cx)
        th = np.arctan2(Y - cy, X - cx)
        field = amplitude_hu * np.cos(12 * th) * np.exp(-r / 40.0)
        body = (lab[k] > 0) & (lab[k] != 8)
        out[k][body] = field[body]
    return out


def trabecular_texture(raster: Raster, params: PhantomParams, to_scan: np.ndarray) -> np.ndarray:
    """HU to add (z, y, x) to the interior cancellous voxels: a trabecular texture.

    A sum of 48 random plane waves in the head frame (wavelengths 0.6-1.6 x
    ``trabecular_mm``, random directions and phases; nearly Gaussian, standard deviation
    ``trabecular_hu``), each damped by the voxel's box average (the sinc of its wave number
    times the spacing, per scanner axis), so coarse grids see it smoothed as a CT would. With
    350 HU cancellous bone and 250 HU of texture, at 0.47 mm voxels (averaged spread 205 HU)
    27 % of the cancellous voxels fall below a 226 HU bone threshold (bundled 1.6 mm grid: 8 %):
    the marrow spaces that make a real CT's thresholded bone a sponge of internal surfaces.
    Interior cancellous voxels only (those rasterised at exactly ``HU.cancellous``): cortex and
    partial-volume surfaces are unchanged.
    """
    rng = np.random.default_rng(params.seed + 7919)
    n_waves = 48
    dirs = rng.normal(size=(n_waves, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    k_head = dirs / (params.trabecular_mm * rng.uniform(0.6, 1.6, n_waves))[:, None]  # cycles per mm
    phase = rng.uniform(0.0, 2 * np.pi, n_waves)
    g = raster.grid
    sp = np.asarray(g.spacing_mm, float)
    k_scan = k_head @ to_scan.T  # the waves' vectors in scanner axes (the voxels' box is there)
    damp = np.prod(np.sinc(k_scan * sp), axis=1)  # box average of cos over one voxel, per axis
    amp = params.trabecular_hu * np.sqrt(2.0 / n_waves) * damp
    out = np.zeros(raster.hu_zyx.shape, np.float32)
    zz, yy, xx = np.nonzero(raster.hu_zyx == np.float32(HU().cancellous))
    for lo in range(0, len(zz), 2_000_000):  # in chunks: (points x waves) stays small
        sl = slice(lo, lo + 2_000_000)
        p_scan = np.asarray(g.origin_mm) + np.stack([xx[sl], yy[sl], zz[sl]], axis=1) * sp
        p_head = p_scan @ to_scan  # rows: R^T p (the head sits at the scanner origin)
        out[zz[sl], yy[sl], xx[sl]] = (np.cos(2 * np.pi * p_head @ k_head.T + phase) @ amp).astype(np.float32)
    return out


def make_phantom(params: PhantomParams | None = None) -> Phantom:
    """Generate a phantom (deterministic for given parameters)."""
    params = params or PhantomParams()
    anatomy = build_anatomy(params.anatomy_shape())
    to_scan = params.head_rotation()
    extra: dict[str, SDF] = {}
    metal = ([metal_fillings(anatomy)] if params.metal else []) + ([braces(anatomy)] if params.braces else [])
    if metal:
        extra["metal"] = metal[0] if len(metal) == 1 else Union(metal, k=0)
    devices = ([head_rest(anatomy)] if params.table else []) + ([side_plates(anatomy)] if params.holder else [])
    if devices:  # objects that are not the patient, at the head-rest's HU
        extra["table"] = devices[0] if len(devices) == 1 else Union(devices, k=0)
    if params.neck_bones:
        extra["neck_bones"] = neck_bones(anatomy)
    raster = rasterize(anatomy, params.grid(), to_head=to_scan, supersample=params.supersample, extra_parts=extra)
    hu = raster.hu_zyx
    if params.trabecular_hu > 0:
        hu = hu + trabecular_texture(raster, params, to_scan)
    if metal:
        hu = hu + metal_streaks(raster, params.streak_hu)
    rng = np.random.default_rng(params.seed)
    noisy = hu + rng.normal(0.0, params.noise_hu, hu.shape).astype(np.float32)
    ct = np.clip(np.rint(noisy), -1024, 3071 + 1024).astype(np.int16)
    return Phantom(params, anatomy, raster, ct)


#: an annotator's error on a phantom's marked points (σ of Gaussian noise per coordinate, px): the
#: cephalometric landmarks 1 px (0.5 mm at the film), the frontal photo's points 2 px (~0.7 mm at the
#: face); the phantom writes the exact ones, which would favour the routes that use them
ANNOTATOR_SIGMA_PX = {"ceph": 1.0, "photo": 2.0}


def jitter_marks(src: Path, dst: Path, sigma_px: float, seed: int) -> None:
    """2D marks with Gaussian noise (σ px) added, as an annotator's error, written (atomically) to
    ``dst`` (may be ``src``): a CSV ``name,x_px,y_px`` or a JSON with ``points_px`` (name -> [x, y];
    its other keys kept)."""
    import csv
    import io

    from pipeline.atomic import write_text_atomic

    rng = np.random.default_rng(seed)
    if src.suffix.lower() == ".json":
        doc = json.loads(src.read_text())
        doc["points_px"] = {k: [float(v) + rng.normal(0.0, sigma_px) for v in xy] for k, xy in doc["points_px"].items()}
        text = json.dumps(doc, indent=1)
    else:
        with open(src, newline="") as f:
            rows = list(csv.reader(f))
        for r in rows[1:]:
            r[1], r[2] = (f"{float(v) + rng.normal(0.0, sigma_px):.3f}" for v in r[1:3])
        buf = io.StringIO(newline="")
        csv.writer(buf).writerows(rows)
        text = buf.getvalue()
    dst.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(dst, text, newline="")


#: the phantom folder's record of itself (parameters, truth, and the manifest of what it holds)
PHANTOM_RECORD = "phantom.json"
#: what the generator writes at a phantom folder's top (a folder whose record lists no files is
#: replaced only when it holds nothing else)
GENERATED_NAMES = frozenset({
    "ct", "ct.nrrd", "labels.nrrd", PHANTOM_RECORD, "truth", "ceph", "photos", "scan", "renders",
    "run_xray.yaml", "run_photos.yaml", "run_scan.yaml", "run_all.yaml",
})  # fmt: skip


def check_phantom_destination(out: str | Path) -> None:
    """Refuse a destination :func:`write_phantom` may not replace: a file, or a folder that is neither
    empty nor a phantom folder holding only what its generator wrote (``phantom.json``'s manifest).

    Raises
    ------
    InputError : naming the folder and what in it is not the generator's.
    """
    from pipeline.errors import InputError
    from pipeline.folders import foreign_entries, summarise_paths

    dest = Path(out)
    if not dest.exists():
        return
    if not dest.is_dir():
        raise InputError(dest, "exists and is a file, not a folder.", "Name a new or empty folder.")
    if not any(dest.iterdir()):
        return
    try:
        doc = json.loads((dest / PHANTOM_RECORD).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        doc = None
    if not isinstance(doc, dict) or doc.get("generator") != "headmodel.sample_volumes":
        raise InputError(
            dest,
            "exists and is not a phantom folder (no phantom.json): writing the phantom would replace what it holds.",
            "Name a new or empty folder.",
        )
    files = doc.get("files")
    if isinstance(files, dict):
        foreign = foreign_entries(dest, files, own=(PHANTOM_RECORD,))
    else:  # a folder whose record lists no files: the generator's names only
        foreign = sorted(p.name for p in dest.iterdir() if p.name not in GENERATED_NAMES)
    if foreign:
        raise InputError(
            dest,
            f"is a phantom folder that also holds {len(foreign)} file(s) or folder(s) its generator did not write, "
            f"or that changed since: {summarise_paths(foreign)}. Writing the phantom replaces the whole folder.",
            "Move them out of the folder, or name a new or empty folder.",
        )


def record_phantom_files(folder: Path) -> None:
    """Write the manifest of everything ``folder`` holds into its ``phantom.json`` (atomically)."""
    from pipeline.atomic import write_json_atomic
    from pipeline.folders import manifest

    doc = json.loads((folder / PHANTOM_RECORD).read_text(encoding="utf-8"))
    doc["files"] = manifest(folder, exclude=(PHANTOM_RECORD,))
    write_json_atomic(folder / PHANTOM_RECORD, doc)


def write_phantom(
    phantom: Phantom,
    out: str | Path,
    *,
    dicom: bool = True,
    nrrd: bool = True,
    truth: bool = True,
    modalities: bool = True,
    surface_step_mm: float = 1.0,
    **dicom_kw: Any,
) -> Path:
    """Write a phantom folder (see ``sample_volumes/README.md`` for the layout).

    ``ct/`` DICOM series, ``ct.nrrd``, ``labels.nrrd``, ``phantom.json``;
    with ``truth``: ``truth/`` landmarks (.mrk.json, .csv, head frame), exact
    part surfaces (VTP) and soft-tissue depths; with ``modalities``: ``ceph/``
    (lateral and PA DRR + sidecars), ``photos/`` (frontal and profile + sidecars),
    ``scan/`` (PLY surface scan + pose).

    The folder is written whole beside ``out`` and renamed into place, so a failed or interrupted
    write leaves no half phantom; an empty folder, or a phantom folder holding only what its
    generator wrote (``phantom.json`` lists it), is replaced.

    Raises
    ------
    InputError : ``out`` may not be replaced (:func:`check_phantom_destination`: its files are not
        ours to delete), or cannot be written.
    """
    import shutil

    from pipeline.folders import make_staging, replace_dir, unwritable_error
    from sample_volumes.dicom_out import write_ct_series

    dest = Path(out)
    check_phantom_destination(dest)
    try:
        out = make_staging(dest)
    except OSError as exc:
        raise unwritable_error(dest, exc, "the phantom folder") from None
    try:
        if dicom:
            write_ct_series(
                phantom.ct_image(), out / "ct", seed=phantom.params.seed, name=phantom.params.name, **dicom_kw
            )
        if nrrd:
            sitk.WriteImage(phantom.ct_image(), str(out / "ct.nrrd"), useCompression=True)
            sitk.WriteImage(phantom.label_image(), str(out / "labels.nrrd"), useCompression=True)
        doc = phantom.to_dict()
        if truth or modalities:
            doc["truth"] = write_truth(phantom, out, surface_step_mm=surface_step_mm, modalities=modalities)
        (out / PHANTOM_RECORD).write_text(json.dumps(doc, indent=2))
        record_phantom_files(out)
        replace_dir(out, dest)  # replaced only now that the new one is complete
    except BaseException:
        shutil.rmtree(out, ignore_errors=True)
        raise
    return dest


def write_truth(phantom: Phantom, out: Path, surface_step_mm: float = 1.0, modalities: bool = True) -> dict[str, Any]:
    """Ground truth and simulated modalities; returns what was written (for phantom.json)."""
    from pipeline.data import Mesh
    from sample_volumes.scan import ScanParams, simulate_scan, write_scan
    from sample_volumes.surfaces import exact_part_surface
    from sample_volumes.truth_landmarks import frame_of, phantom_landmarks, transform_landmarks
    from stages.io.landmark_files import write_landmarks_csv, write_markups_json
    from stages.io.meshes import write_mesh
    from stages.mesh.topology import keep_large_pieces
    from stages.model.landmarks import RULES

    an = phantom.anatomy
    R = phantom.params.head_rotation()
    t = np.zeros(3)
    tdir = out / "truth"
    tdir.mkdir(exist_ok=True)
    lms_head, missing = phantom_landmarks(an)
    lms = transform_landmarks(lms_head, R, t)
    extra = {
        p.name: {"part": p.source, "on_surface": RULES[p.name].on_surface, "description": RULES[p.name].description}
        for p in lms.points
    }
    write_markups_json(lms, tdir / "landmarks.mrk.json", {k: v["description"] for k, v in extra.items()})
    write_landmarks_csv(lms, tdir / "landmarks.csv", extra)
    write_landmarks_csv(lms_head, tdir / "landmarks_head_frame.csv", extra)
    frame = frame_of(lms)
    (tdir / "head_frame.json").write_text(
        json.dumps({"frame": "Frankfort head frame in scanner LPS", **frame}, indent=2)
    )
    meshes_head = {}
    for part in ("skin", "cranium", "maxilla", "mandible", "teeth_upper", "teeth_lower", "air_cavity"):
        if part not in an.parts:  # no teeth in an edentulous head
            continue
        m = exact_part_surface(an, part, step_mm=surface_step_mm)
        # sub-millimetre bridges sample into specks of a few faces: not anatomy
        m, _ = keep_large_pieces(m, min_faces=50)
        meshes_head[part] = m
        write_mesh(Mesh(m.vertices_mm @ R.T + t, m.faces, name=part), tdir / f"{part}.vtp")
    meshes = meshes_head
    written: dict[str, Any] = {
        "landmarks": len(lms.points),
        "missing_landmarks": missing,
        "surfaces": sorted(meshes),
        "surface_step_mm": surface_step_mm,
        "head_frame": frame,
    }
    if not modalities:
        return written
    write_cephalograms(phantom, out, lms_head)
    photo_run = write_photos(phantom, out, lms_head, meshes_head["skin"])
    skin_head = meshes_head["skin"]
    # surface scan
    sdir = out / "scan"
    sdir.mkdir(exist_ok=True)
    scan, pose = simulate_scan(skin_head, an, ScanParams(seed=phantom.params.seed))
    write_scan(sdir / "scan.ply", scan, pose)
    written.update(ceph=["lateral", "pa"], photos=["frontal", "profile"], scan="scan/scan.ply")
    (out / "run_xray.yaml").write_text(RUN_XRAY)
    (out / "run_photos.yaml").write_text(photo_run)
    (out / "run_scan.yaml").write_text(RUN_SCAN)
    (out / "run_all.yaml").write_text(run_all_text(photo_run))
    written["run_files"] = ["run_xray.yaml", "run_photos.yaml", "run_scan.yaml", "run_all.yaml"]
    return written


def write_cephalograms(phantom: Phantom, out: Path, lms_head: Landmarks, pixel_mm: float = 0.5) -> None:
    """``ceph/``: lateral and PA DRRs from the simulated CT, held in the cephalostat by the head frame,
    with sidecars and landmark files (``pixel_mm`` at the film; the film stays 300 x 320 mm)."""
    from sample_volumes.ceph import CephGeometry, drr, project_points, write_ceph, write_landmark_files
    from stages.model.landmarks import RULES

    cdir = out / "ceph"
    cdir.mkdir(parents=True, exist_ok=True)
    img = phantom.ct_image()
    names = [p.name for p in lms_head.points]
    head_xyz = lms_head.as_array_mm()
    w, h = round(300.0 / pixel_mm), round(320.0 / pixel_mm)
    film = {"pixel_mm": pixel_mm, "width_px": w, "height_px": h, "center_px": (w / 2.0, h / 2.0)}
    for geom in (CephGeometry("lateral", **film), CephGeometry("pa", center_offset_mm=(0.0, -20.0), **film)):
        image = drr(
            geom,
            phantom.ct_hu_zyx,
            np.array(img.GetOrigin()),
            np.array(img.GetSpacing()),
            head_to_scan=phantom.params.head_rotation(),
        )
        px = project_points(geom, head_xyz)
        pts = {n: tuple(p) for n, p in zip(names, px, strict=True)}
        write_ceph(cdir / f"{geom.view}.png", image, geom, pts)
        write_landmark_files(cdir, geom, pts, {n for n in names if RULES[n].part != "skin"})


def write_photos(phantom: Phantom, out: Path, lms_head: Landmarks, skin_head: Any) -> str:
    """``photos/``: frontal and profile renders of the skin with their feature points, and
    ``profile_landmarks.csv`` / ``frontal_points.csv`` (the exact points); returns the text of
    ``run_photos.yaml`` (its camera distances are this phantom's: to the eye corners' plane, to the midline)."""
    from sample_volumes.photos import Camera, frontal_feature_points, render_photo, skin_colors, write_photo

    an = phantom.anatomy
    pdir = out / "photos"
    pdir.mkdir(parents=True, exist_ok=True)
    colors = skin_colors(an, skin_head)
    for cam in (Camera.frontal(), Camera.profile()):
        image, _mask = render_photo(skin_head, cam, colors)
        if cam.view == "frontal":
            pts = frontal_feature_points(an, lms_head, skin_head, cam)
        else:
            prof = ("G'", "N'", "Prn", "Sn", "Ls", "Sto", "Li", "B'", "Pog'", "Me'", "Gn'")
            pts = {n: tuple(float(v) for v in cam.project(np.array([lms_head[n].position_mm]))[0]) for n in prof}
        write_photo(pdir / f"{cam.view}.png", image, cam, pts)
        with open(pdir / f"{cam.view}_{'points' if cam.view == 'frontal' else 'landmarks'}.csv", "w") as f:
            f.write("name,x_px,y_px\n" + "".join(f"{k},{x:.3f},{y:.3f}\n" for k, (x, y) in pts.items()))
    eyes_y = np.mean([lms_head[n].position_mm[1] for n in ("En_R", "En_L", "Ex_R", "Ex_L")])
    frontal, profile = Camera.frontal(), Camera.profile()
    return RUN_PHOTOS.format(
        frontal_mm=round(float(eyes_y - frontal.position_mm[1]), 1),
        profile_mm=round(float(0.0 - profile.position_mm[0]), 1),
        focal_mm=frontal.focal_mm,
        sensor_mm=frontal.sensor_height_mm,
    )


RUN_PHOTOS = """\
# The photo route on this phantom's rendered frontal and profile photos:
#   headmodel run run_photos.yaml
# The frontal photo's 63 points are the exact ones (photos/frontal_points.csv); delete that line to
# detect them with MediaPipe (pip install 'headmodel[photo]'). The profile's landmarks are traced
# on the silhouette by curvature. The scale: the camera (distance to the photographed plane, focal
# length); without it the frontal photo is scaled by the population interpupillary distance.
inputs:
  photos:
    frontal: photos/frontal.png
    frontal_points: photos/frontal_points.csv
    profile: photos/profile.png
output: runs/photos
route: photos
stages:
  read_frontal_photo:
    scale: {{camera_distance_mm: {frontal_mm}, focal_length_mm: {focal_mm}, sensor_height_mm: {sensor_mm}}}
  detect_frontal_photo:
    scale: {{camera_distance_mm: {frontal_mm}, focal_length_mm: {focal_mm}, sensor_height_mm: {sensor_mm}}}
  read_profile_photo:
    scale: {{camera_distance_mm: {profile_mm}, focal_length_mm: {focal_mm}, sensor_height_mm: {sensor_mm}}}
"""


RUN_SCAN = """\
# The scan route on this phantom's simulated surface scan and cephalograms:
#   headmodel run run_scan.yaml
# The scan (scan/scan.ply: noise, holes, cut neck, an arbitrary scanner pose, vertex colours) is
# the model's skin; the skull comes from the cephalograms, registered to the scan by the lateral
# soft-tissue profile. Without the cephalograms the route is `scan` (skull by soft-tissue depths).
inputs:
  scan: scan/scan.ply
  cephalograms:
    lateral: ceph/lateral.png
    lateral_landmarks: ceph/lateral_landmarks.csv
    lateral_geometry: ceph/lateral.json
    pa: ceph/pa.png
    pa_landmarks: ceph/pa_landmarks.csv
    pa_geometry: ceph/pa.json
output: runs/scan
"""


def run_all_text(photo_run: str) -> str:
    """``run_all.yaml``: every input of this phantom at once (the planner picks the CT route; if the CT
    turns out unusable the run falls back to the scan route, and so on), with the photos' scale."""
    stages = photo_run[photo_run.index("stages:") :]
    return f"""\
# Every input of this phantom at once: CT, surface scan, cephalograms and photos.
#   headmodel plan run_all.yaml     (the route table: CT chosen, the others possible)
#   headmodel run run_all.yaml
# When the chosen route's input is unusable at run time the run falls back to the next route the
# inputs allow (on_unusable_input: fallback) and says so in run.json and report.html.
inputs:
  ct: ct
  scan: scan/scan.ply
  cephalograms:
    lateral: ceph/lateral.png
    lateral_landmarks: ceph/lateral_landmarks.csv
    lateral_geometry: ceph/lateral.json
    pa: ceph/pa.png
    pa_landmarks: ceph/pa_landmarks.csv
    pa_geometry: ceph/pa.json
  photos:
    frontal: photos/frontal.png
    frontal_points: photos/frontal_points.csv
    profile: photos/profile.png
output: runs/all
{stages}"""


RUN_XRAY = """\
# The X-ray route on this phantom's simulated cephalograms and frontal photo:
#   headmodel run run_xray.yaml
# Relative paths are relative to this file.
inputs:
  cephalograms:
    lateral: ceph/lateral.png
    lateral_landmarks: ceph/lateral_landmarks.csv   # or ceph/lateral_isbi.txt (the 19 ISBI 2015 points)
    lateral_geometry: ceph/lateral.json
    pa: ceph/pa.png
    pa_landmarks: ceph/pa_landmarks.csv
    pa_geometry: ceph/pa.json
  photos:
    frontal: photos/frontal.png
    frontal_points: photos/frontal.json
output: runs/xray
route: ceph_photo
"""
