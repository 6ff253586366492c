"""Benchmark: the CT route against a 3D-Slicer-style reference chain on a 512 × 512 × 300 phantom CT.

Run on demand (not part of the test suite)::

    python tests/bench/bench_ct.py [--variant normal|trabecular] [--out DIR] [--skip-reference]

It generates (once, cached in ``$HEADMODEL_BENCH_DIR`` or ``~/.cache/headmodel/bench``)
the ``normal`` phantom (or ``trabecular``: the same head, its cancellous bone
with marrow spaces, as a real CT's; the exact surfaces are the same) on a
512 × 512 × 300 grid (0.469 × 0.469 × 0.9 mm) as DICOM, reads its files once (so
that both chains find them in the page cache), then, each in a fresh
subprocess so that wall time and peak memory are its own:

* **ours**: ``read_dicom -> segment_ct -> extract_surfaces -> smooth_surfaces ->
  decimate`` (DICOM folder to decimated skin and every skull part); then, timed
  apart, the layered model on top (``fit_template``, ``locate_landmarks``,
  landmark-adaptive ``decimate``, ``assemble_model``: its target ≤ 15 s);
* **reference**, as 3D Slicer's Segment Editor exports segmentations: bone and
  skin thresholds, keep largest island, vtkDiscreteFlyingEdges3D on the label
  map, 20 windowed-sinc iterations (pass band 0.01 = smoothing factor 0.5),
  vtkQuadricDecimation to the same face counts.

Library imports are outside both timers (the reference's SimpleITK and VTK; our stage modules and
pydicom, which read_dicom imports lazily; printed apart). Both are compared with the phantom's exact surfaces (mean / 95th percentile
surface distance, in voxels of the geometric-mean voxel size) and checked for
closed manifold output. The skull is compared as one surface, the exact bone
union's outer surface, for both (``envelope_errors``: the reference makes one
bone surface; our parts' shared faces inside the bone are left out); our
parts are also compared one by one with their own exact surfaces. Prints both times, both errors, the ratios, and
whether the CT route's targets hold (≤ 10 s, ≤ 2.5 GB, ≥ 10× faster, error not
worse, closed manifold).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from pipeline.data import SKULL_PART_NAMES  # noqa: E402  (after the path)

GRID = {"pixel_mm": 0.46875, "slice_mm": 0.9, "z_from_mm": -140.0, "z_to_mm": 129.1}


def bench_dir() -> Path:
    d = Path(os.environ.get("HEADMODEL_BENCH_DIR", Path.home() / ".cache" / "headmodel" / "bench"))
    d.mkdir(parents=True, exist_ok=True)
    return d


#: presets whose anatomy (and so exact surfaces) is the normal head's: only their HU differ
VARIANTS = ("normal", "trabecular")
BONE_PARTS = SKULL_PART_NAMES


def ensure_phantom(variant: str = "normal") -> Path:
    """The cached 512 phantom, regenerated when the generator's version changed since it was made."""
    from sample_volumes.phantom import GENERATOR_VERSION, make_phantom, write_phantom
    from sample_volumes.presets import preset_params

    out = bench_dir() / f"{variant}_512x512x300"
    if (out / "ct").is_dir() and (out / "phantom.json").exists():
        made_by = json.loads((out / "phantom.json").read_text()).get("generator_version")
        if made_by == GENERATOR_VERSION:
            return out
        print(f"cached phantom is from generator version {made_by}, now {GENERATOR_VERSION}: regenerating")
        import shutil

        shutil.rmtree(out)
    print(f"generating the 512 x 512 x 300 {variant} phantom (once; cached) ...", flush=True)
    t = time.perf_counter()
    ph = make_phantom(preset_params(variant, **GRID))
    write_phantom(ph, out, truth=False, modalities=False)
    print(f"  {time.perf_counter() - t:.0f} s -> {out}", flush=True)
    return out


OURS = r"""
import json, sys, time
t0 = time.perf_counter()
from pipeline.data import InputPath
from pipeline.memory import peak_rss_mib
from pipeline.toolkit_logs import install_toolkit_log_routing
from stages.io.dicom import read_dicom
from stages.ct.segment import segment_ct
from stages.ct.surface import extract_surfaces, smooth_surfaces
from stages.ct.decimate import decimate
from stages.io.meshes import write_mesh
import pydicom  # the reader's header library, imported lazily by read_dicom: untimed, as the reference's SimpleITK
install_toolkit_log_routing()
t_import = time.perf_counter() - t0
times = {}
t = time.perf_counter(); vol = read_dicom(InputPath(sys.argv[1], "ct")); times["read_dicom"] = time.perf_counter() - t
t = time.perf_counter(); lab = segment_ct(vol); times["segment_ct"] = time.perf_counter() - t
t = time.perf_counter(); raw = extract_surfaces(vol, lab); times["extract_surfaces"] = time.perf_counter() - t
t = time.perf_counter(); sm = smooth_surfaces(raw); times["smooth_surfaces"] = time.perf_counter() - t
t = time.perf_counter(); dec, rep = decimate(sm); times["decimate"] = time.perf_counter() - t
wall = sum(times.values())
for k, m in dec.items():
    write_mesh(m, f"{sys.argv[2]}/ours_{k}.vtp")
# the layered model on top (fit, landmarks, landmark-adaptive decimation, assembly)
from stages.model.fit import fit_template, locate_landmarks
from stages.model.assemble import assemble_model
model_s = {}
t = time.perf_counter(); fit, frep = fit_template(sm, labels=lab); model_s["fit_template"] = time.perf_counter() - t
t = time.perf_counter(); lms = locate_landmarks(sm, fit, frep, labels=lab); model_s["locate_landmarks"] = time.perf_counter() - t
t = time.perf_counter(); dec2, _ = decimate(sm, landmarks=lms); model_s["decimate_landmarks"] = time.perf_counter() - t
t = time.perf_counter(); model, arep = assemble_model(dec2, {"name": "ct", "accuracy_class": "high"}, landmarks=lms, fit_report=frep); model_s["assemble_model"] = time.perf_counter() - t
model_added = model_s["fit_template"] + model_s["locate_landmarks"] + model_s["assemble_model"] + max(0.0, model_s["decimate_landmarks"] - times["decimate"])
model_info = {"stages_s": model_s, "added_s": model_added, "landmarks": len(lms.points), "missing": sorted(lms.missing), "muscles": len(model.muscles), "springs": len(model.springs) if model.springs else 0}
faces = {k: m.n_faces for k, m in dec.items()}
raw_faces = {k: m.n_faces for k, m in raw.items()}
peak = peak_rss_mib()  # its own: ru_maxrss would carry the driver's (pipeline/memory.py)
print(json.dumps({"wall_s": wall, "import_s": t_import, "stages_s": times, "faces": faces, "raw_faces": raw_faces, "peak_mib": peak, "model": model_info}))
"""

REFERENCE = r"""
import json, sys, time
import numpy as np
import SimpleITK as sitk
from pipeline.memory import peak_rss_mib
from vtkmodules.util import numpy_support as ns
from vtkmodules.vtkCommonDataModel import vtkImageData
from vtkmodules.vtkFiltersCore import vtkQuadricDecimation, vtkWindowedSincPolyDataFilter
from vtkmodules.vtkFiltersGeneral import vtkDiscreteFlyingEdges3D
from vtkmodules.vtkIOXML import vtkXMLPolyDataWriter
from vtkmodules.vtkCommonCore import vtkOutputWindow, vtkStringOutputWindow
vtkOutputWindow.SetInstance(vtkStringOutputWindow())
targets = json.loads(sys.argv[3])
t0 = time.perf_counter()
r = sitk.ImageSeriesReader()
r.SetFileNames(r.GetGDCMSeriesFileNames(sys.argv[1]))
r.SetOutputPixelType(sitk.sitkInt16)
img = r.Execute()
out = {}
for name, lo in (("skin", -500), ("skull", 226)):
    m = sitk.BinaryThreshold(img, lo, 32767, 1, 0)
    cc = sitk.RelabelComponent(sitk.ConnectedComponent(m), sortByObjectSize=True)
    m = sitk.Equal(cc, 1)  # keep largest island
    a = sitk.GetArrayFromImage(m).astype(np.uint8)
    vi = vtkImageData(); nz, ny, nx = a.shape
    vi.SetDimensions(nx, ny, nz); vi.SetSpacing(img.GetSpacing()); vi.SetOrigin(img.GetOrigin())
    vi.GetPointData().SetScalars(ns.numpy_to_vtk(a.ravel(), deep=True))
    fe = vtkDiscreteFlyingEdges3D(); fe.SetInputData(vi); fe.SetValue(0, 1); fe.ComputeNormalsOff(); fe.Update()
    sm = vtkWindowedSincPolyDataFilter(); sm.SetInputConnection(fe.GetOutputPort()); sm.SetNumberOfIterations(20)
    sm.SetPassBand(0.01); sm.NormalizeCoordinatesOn(); sm.BoundarySmoothingOff(); sm.FeatureEdgeSmoothingOff(); sm.NonManifoldSmoothingOn(); sm.Update()
    n = sm.GetOutput().GetNumberOfCells()
    dec = vtkQuadricDecimation(); dec.SetInputConnection(sm.GetOutputPort()); dec.SetTargetReduction(max(0.0, 1 - targets[name] / n)); dec.VolumePreservationOn(); dec.Update()
    w = vtkXMLPolyDataWriter(); w.SetFileName(f"{sys.argv[2]}/ref_{name}.vtp"); w.SetInputConnection(dec.GetOutputPort()); w.Write()
    out[name] = dec.GetOutput().GetNumberOfCells()
wall = time.perf_counter() - t0
print(json.dumps({"wall_s": wall, "faces": out, "peak_mib": peak_rss_mib()}))
"""


def run_child(code: str, *args: str) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT), VTK_DEFAULT_OPENGL_WINDOW="vtkEGLRenderWindow")
    p = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, env=env, cwd=ROOT)
    if p.returncode != 0:
        raise SystemExit(f"child failed:\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


#: the exact surfaces are compared inside the CT's field of view, 2 mm in from its faces (head frame, mm)
FOV_BOX_MM = (np.array([-119.8, -124.8, -140.0]) + 2, np.array([119.8, 114.8, 129.1]) - 2)


def _exact_cached(name: str, make: Callable[[], Any]) -> Any:
    """An exact surface from ``bench_dir()/exact/<name>.npz``, made by ``make`` (and saved) the first time."""
    from pipeline.data import Mesh

    f = bench_dir() / "exact" / f"{name}.npz"
    if f.exists():
        z = np.load(f)
        return Mesh(z["v"], z["f"], name=name)
    m = make()
    f.parent.mkdir(exist_ok=True)
    np.savez(f, v=m.vertices_mm, f=m.faces)
    return m


def errors(mesh_files: dict[str, Path], voxel_mm: float) -> dict[str, dict]:
    """Surface distance of each mesh to the exact surface(s) it stands for, in voxels."""
    from pipeline.data import Mesh
    from sample_volumes.anatomy import build_anatomy
    from sample_volumes.surfaces import exact_surface
    from stages.io.meshes import read_mesh
    from stages.mesh.distance import point_to_surface_mm
    from stages.mesh.topology import mesh_report

    an = build_anatomy()
    exact: dict[str, Mesh] = {}

    def truth(part: str) -> Mesh:
        if part not in exact:
            exact[part] = _exact_cached(part, lambda: exact_surface(an.parts[part], part, step_mm=0.5))
        return exact[part]

    lo, hi = FOV_BOX_MM
    out = {}
    for name, path in mesh_files.items():
        m = read_mesh(path)
        parts = BONE_PARTS if name == "skull" else (name,)
        d_mesh = np.min([point_to_surface_mm(m.vertices_mm, truth(p)) for p in parts], axis=0)
        t_pts = np.vstack([truth(p).vertices_mm for p in parts])
        t_pts = t_pts[np.all((t_pts > lo) & (t_pts < hi), axis=1)][::4]
        d_truth = point_to_surface_mm(t_pts, m)
        d = np.concatenate([d_mesh, d_truth])
        rep = mesh_report(m)
        out[name] = {
            "mean_vox": float(d.mean() / voxel_mm),
            "p95_vox": float(np.percentile(d, 95) / voxel_mm),
            "faces": m.n_faces,
            "closed": bool(rep.closed),
            "manifold": bool(rep.manifold),
            "pieces": rep.n_components,
            "boundary_edges": rep.boundary_edges,
            "nonmanifold_edges": rep.nonmanifold_edges,
        }
    return out


def envelope_errors(meshes: dict[str, list[Path]], voxel_mm: float) -> dict[str, dict]:
    """Each output's bone as one surface against the exact skull's outer surface, in voxels.

    The reference chain makes one bone surface; ours makes one per part, whose
    faces where two parts meet (the maxilla's border with the cranium, a
    convention) lie inside the bone. So the two are compared on what both
    stand for, the bone's outer surface: the exact union of the bone parts
    (``Union`` of their SDFs, no interfaces), against every vertex of an
    output except those within one voxel of another of its own parts (the
    interfaces; the reference has none), and the union's vertices in the
    field of view against the nearest of the output's meshes. Symmetric mean
    and p95, as ``errors``.
    """
    from sample_volumes.anatomy import build_anatomy
    from sample_volumes.sdf import Union
    from sample_volumes.surfaces import exact_surface
    from stages.io.meshes import read_mesh
    from stages.mesh.distance import point_to_surface_mm

    def union() -> Any:
        an = build_anatomy()
        return exact_surface(Union([an.parts[p] for p in BONE_PARTS]), "bone", step_mm=0.5)

    env = _exact_cached("bone_envelope", union)
    lo, hi = FOV_BOX_MM
    t_pts = env.vertices_mm[np.all((env.vertices_mm > lo) & (env.vertices_mm < hi), axis=1)][::4]
    out = {}
    for name, paths in meshes.items():
        ms = [read_mesh(p) for p in paths]
        d_mesh, n_interface = [], 0
        for i, m in enumerate(ms):
            others = [point_to_surface_mm(m.vertices_mm, o) for j, o in enumerate(ms) if j != i]
            outer = np.min(others, axis=0) > voxel_mm if others else np.ones(m.n_vertices, bool)
            n_interface += int((~outer).sum())
            d_mesh.append(point_to_surface_mm(m.vertices_mm[outer], env))
        d_truth = np.min([point_to_surface_mm(t_pts, m) for m in ms], axis=0)
        d = np.concatenate([*d_mesh, d_truth])
        out[name] = {
            "mean_vox": float(d.mean() / voxel_mm),
            "p95_vox": float(np.percentile(d, 95) / voxel_mm),
            "interface_vertices_left_out": n_interface,
        }
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None, help="folder for the meshes and bench.json")
    ap.add_argument("--skip-reference", action="store_true")
    ap.add_argument("--variant", choices=VARIANTS, default="normal", help="the phantom (default: normal)")
    ap.add_argument("--markdown", action="store_true", help="also print the tables in Markdown (docs/validation.md)")
    args = ap.parse_args()
    ph = ensure_phantom(args.variant)
    out = args.out or Path(tempfile.mkdtemp(prefix="bench-ct-"))
    out.mkdir(parents=True, exist_ok=True)
    voxel = float(np.prod([GRID["pixel_mm"], GRID["pixel_mm"], GRID["slice_mm"]]) ** (1 / 3))
    print(f"phantom: {ph} (512 x 512 x 300, voxel {voxel:.3f} mm geometric mean)")
    # both chains read the files from the page cache: the first to run would otherwise pay the disk
    # (a trabecular run cold read its DICOM in 4.6 s instead of 0.9, then the reference read it warm)
    t = time.perf_counter()
    n_bytes = sum(len(p.read_bytes()) for p in sorted((ph / "ct").iterdir()) if p.is_file())
    print(f"page cache warmed: {n_bytes / 2**20:.0f} MiB of DICOM read in {time.perf_counter() - t:.1f} s")
    ours = run_child(OURS, str(ph / "ct"), str(out))
    print(
        f"ours: {ours['wall_s']:.1f} s wall (+{ours['import_s']:.1f} s imports), peak {ours['peak_mib'] / 1024:.2f} GiB"
    )
    for k, v in ours["stages_s"].items():
        print(f"  {k:18s} {v:6.2f} s")
    mi = ours["model"]
    print(f"layered model: adds {mi['added_s']:.1f} s to the CT route (target <= 15 s)")
    for k, v in mi["stages_s"].items():
        print(f"  {k:18s} {v:6.2f} s")
    print(
        f"  {mi['landmarks']} landmarks (missing: {mi['missing'] or 'none'}), {mi['muscles']} muscles, {mi['springs']} springs"
    )
    ours_err = errors({k: out / f"ours_{k}.vtp" for k in ours["faces"]}, voxel)
    result = {"ours": ours, "ours_error": ours_err}
    if not args.skip_reference:
        bone_faces = sum(v for k, v in ours["faces"].items() if k != "skin")
        targets = {"skin": ours["faces"]["skin"], "skull": bone_faces}
        ref = run_child(REFERENCE, str(ph / "ct"), str(out), json.dumps(targets))
        print(f"reference (Slicer-style): {ref['wall_s']:.1f} s wall, peak {ref['peak_mib'] / 1024:.2f} GiB")
        ref_err = errors({k: out / f"ref_{k}.vtp" for k in ref["faces"]}, voxel)
        result.update(reference=ref, reference_error=ref_err, speedup=ref["wall_s"] / ours["wall_s"])
        bones = {"ours": [out / f"ours_{k}.vtp" for k in BONE_PARTS if k in ours["faces"]],
                 "reference": [out / "ref_skull.vtp"]}  # fmt: skip
        result["bone_envelope_error"] = envelope_errors(bones, voxel)
    print("\nsurface error (voxels) and topology")
    print(f"  {'surface':14s} {'mean':>6s} {'p95':>6s} {'faces':>7s} closed manifold pieces")
    for tag, errs in (("ours", ours_err), ("reference", result.get("reference_error", {}))):
        for k, e in errs.items():
            print(
                f"  {tag + ' ' + k:24s} {e['mean_vox']:6.3f} {e['p95_vox']:6.3f} {e['faces']:7d} {e['closed']!s:6s} {e['manifold']!s:8s} {e['pieces']}"
            )
    if "bone_envelope_error" in result:
        print("\nbone as one surface (the exact union's outer surface; our parts' interfaces left out), voxels")
        for k, e in result["bone_envelope_error"].items():
            print(f"  {k:14s} mean {e['mean_vox']:.3f}  p95 {e['p95_vox']:.3f}  "
                  f"({e['interface_vertices_left_out']} interface vertices left out)")  # fmt: skip
    if "speedup" in result:
        print(f"\nspeed-up ours vs reference: {result['speedup']:.1f}x")
        ours_skull = result["bone_envelope_error"]["ours"]["mean_vox"]
        checks = {
            "ours <= 10 s": ours["wall_s"] <= 10,
            "ours <= 2.5 GB": ours["peak_mib"] <= 2.5 * 1024,
            ">= 10x faster": result["speedup"] >= 10,
            "skin error <= reference": ours_err["skin"]["mean_vox"] <= result["reference_error"]["skin"]["mean_vox"],
            "skull error <= reference": ours_skull <= result["bone_envelope_error"]["reference"]["mean_vox"],
            "ours closed manifold": all(e["closed"] and e["manifold"] for e in ours_err.values()),
            "model adds <= 15 s": ours["model"]["added_s"] <= 15,
        }
        for k, ok in checks.items():
            print(f"  {'PASS' if ok else 'FAIL'}  {k}")
        result["checks"] = {k: bool(v) for k, v in checks.items()}
    (out / "bench.json").write_text(json.dumps(result, indent=2))
    print(f"\nwrote {out / 'bench.json'}")
    if args.markdown:
        print("\n" + markdown(result, args))
    return 0


def markdown(result: dict[str, Any], args: argparse.Namespace) -> str:
    """The bench's tables for docs/validation.md: time and memory of each chain, then each surface's
    error and topology, headed by the command, machine, day and commit."""
    from stages.report.markdown import markdown_table

    command = "python tests/bench/bench_ct.py" + (f" --variant {args.variant}" if args.variant != "normal" else "")
    ours = result["ours"]
    rows = [("ours: DICOM to decimated parts", ours["wall_s"], ours["peak_mib"] / 1024, sum(ours["faces"].values())),
            ("ours: + the layered model", ours["wall_s"] + ours["model"]["added_s"], None, None)]  # fmt: skip
    if "reference" in result:
        ref = result["reference"]
        rows.append(("reference (Slicer-style)", ref["wall_s"], ref["peak_mib"] / 1024, sum(ref["faces"].values())))
    text = markdown_table(("chain", "wall s", "peak GiB", "faces"), rows, command=command, digits=2)
    if "speedup" in result:
        text += f"\nSpeed-up: {result['speedup']:.1f}×.\n"
    errs = [(f"{tag} {k}", e["mean_vox"], e["p95_vox"], e["faces"], e["closed"] and e["manifold"], e["pieces"])
            for tag, errors_ in (("ours", result["ours_error"]), ("reference", result.get("reference_error", {})))
            for k, e in errors_.items()]  # fmt: skip
    text += "\n" + markdown_table(("surface", "mean (voxels)", "p95 (voxels)", "faces", "closed manifold", "pieces"),
                                   errs)  # fmt: skip
    return text


if __name__ == "__main__":
    raise SystemExit(main())
