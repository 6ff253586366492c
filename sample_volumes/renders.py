"""Renders of a written phantom folder: a mid-sagittal CT slice, the skull parts, the cephalograms, the photos.

``headmodel phantom OUT --renders`` calls :func:`render_phantom_folder`; the
PNGs land in ``OUT/renders/``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from pipeline.data import SKULL_PART_NAMES, image_view_zyx

__all__ = ["render_phantom_folder"]


def _save_gray(a: np.ndarray, path: Path, lo: float, hi: float) -> None:
    from PIL import Image

    g = np.clip((a - lo) / (hi - lo) * 255.0, 0, 255).astype(np.uint8)
    Image.fromarray(g).save(path)


def _mark(path_in: Path, points: dict[str, list[float]], path_out: Path, color: tuple[int, int, int]) -> None:
    from PIL import Image, ImageDraw

    im = Image.open(path_in)
    if im.mode == "I;16":
        a = np.array(im).astype(np.float64)
        a = np.clip(a / max(a.max(), 1) * 255 * 1.2, 0, 255).astype(np.uint8)
        im = Image.fromarray(a)
    im = im.convert("RGB")
    d = ImageDraw.Draw(im)
    for x, y in points.values():
        d.ellipse([x - 3, y - 3, x + 3, y + 3], outline=color, width=2)
    im.save(path_out)


def render_phantom_folder(folder: str | Path) -> list[Path]:
    """Write ``renders/*.png`` for a phantom folder made by ``write_phantom``; returns the files."""
    from stages.io.meshes import read_mesh
    from stages.report.render import Layer, render_meshes

    folder = Path(folder)
    out = folder / "renders"
    out.mkdir(exist_ok=True)
    files = []
    ct = sitk.ReadImage(str(folder / "ct.nrrd"))
    a = image_view_zyx(ct)
    sp = ct.GetSpacing()
    sag = a[::-1, :, a.shape[2] // 2]
    # resample rows so pixels are square (slices may be thicker than pixels)
    rows = np.linspace(0, sag.shape[0] - 1, round(sag.shape[0] * sp[2] / sp[1]))
    sag = sag[np.rint(rows).astype(int)]
    reps = max(1, 600 // sag.shape[1])  # enlarge small grids for viewing (nearest neighbour)
    sag = np.repeat(np.repeat(sag, reps, axis=0), reps, axis=1)
    p = out / "ct_midsagittal.png"
    _save_gray(sag, p, -600, 1600)
    files.append(p)
    truth = folder / "truth"
    if truth.is_dir():
        meshes = {
            k: read_mesh(truth / f"{k}.vtp", k)
            for k in SKULL_PART_NAMES
            if (truth / f"{k}.vtp").exists()  # no teeth in an edentulous head
        }
        import csv

        with open(truth / "landmarks.csv") as f:
            rows = [r for r in csv.DictReader(f) if r["part"] != "skin"]  # bony landmarks on the skull
        lms = np.array([[float(r["x_mm"]), float(r["y_mm"]), float(r["z_mm"])] for r in rows])
        for view in ("left", "front"):
            p = out / f"skull_parts_{view}.png"
            render_meshes(
                list(meshes.values()), p, view=view, size=(700, 700), zoom=1.25, points_mm=lms, point_radius_mm=1.2
            )
            files.append(p)
        skin = read_mesh(truth / "skin.vtp", "skin")
        from stages.mesh.topology import compact

        head = skin.vertices_mm[skin.faces].mean(1)[:, 2] > lms[:, 2].min() - 35  # drop the long neck
        skin = compact(skin, head)
        p = out / "layers_oblique.png"
        render_meshes(
            [Layer(skin, opacity=0.35), *[Layer(m) for m in meshes.values()]],
            p,
            view="oblique",
            size=(700, 700),
            zoom=1.25,
        )
        files.append(p)
    for sub, key, color in (("ceph", "landmarks_px", (255, 40, 40)), ("photos", "points_px", (30, 30, 220))):
        d = folder / sub
        if not d.is_dir():
            continue
        for img in sorted(d.glob("*.png")):
            side = json.loads(img.with_suffix(".json").read_text())
            p = out / f"{sub}_{img.stem}.png"
            _mark(img, side[key], p, color)
            files.append(p)
    from sample_volumes.phantom import PHANTOM_RECORD, record_phantom_files

    if (folder / PHANTOM_RECORD).is_file():  # the renders are the generator's too: listed as its files
        record_phantom_files(folder)
    return files
