"""Seeded mutation fuzzing of every kind of input a user gives headmodel.

Kinds of input, each mutated from a good one (the bundled phantom's CT; a coarse phantom's films,
photos and scan):

- ``yaml``: run files (text edits, and edits of the parsed document: keys dropped, renamed, retyped);
- ``dicom``: the bundled CT series (pydicom edits of headers and pixel data, slices removed, doubled,
  foreign files);
- ``landmarks``: the lateral cephalogram's landmark file as CSV, labelme JSON and ISBI txt, the
  frontal photo's points, and 3D user landmarks (.mrk.json, .fcsv, CSV);
- ``image``: the cephalogram and the photos (PNG bytes, and valid images of odd sizes and modes);
- ``mesh``: the face scan as PLY, OBJ and STL (bytes, and meshes with NaNs, bad indices, no faces).

Each case copies the good inputs, mutates one, and runs the command line on it in this process:
``headmodel validate`` (the planner and the inputs' own checks) for every case, and for a sample of
them ``headmodel run`` (a shared stage cache keeps unchanged stages cheap). The outcome must be one of:

- exit 0, and after ``run`` a complete run folder (``run.json`` ok, every file of its manifest there
  and unchanged, ``model/model.json`` and the meshes it lists);
- exit 2, 3 or 4 with one clear message (a known lead, no traceback, no "internal error"; a reading
  stage's failure is an input error that names the file), no output folder, nothing beside it but
  ``<output>.failed/`` holding its log, run.json and report.

Never exit 1, never a crash, and the inputs untouched. Cases run in a worker process
(``python -m tests.fuzz worker``) that reports each case before and after it runs, so that a case
that kills or hangs the process is recorded as such and the campaign goes on in a new worker.

A campaign: ``python -m tests.fuzz --cases 200`` (every kind; ``--kinds dicom,yaml``; ``--seed``);
it prints the table of cases and findings per kind that ``docs/reliability.md`` holds.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import hashlib
import io
import json
import os
import random
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

KINDS = ("yaml", "dicom", "landmarks", "image", "mesh")
#: the first line of a clear error (pipeline.errors' messages)
CLEAR_LEADS = ("Input error:", "The run file", "The --set", "Planning failed:", "Stage '", "VTK error", "ITK error")
#: stages that read the run's inputs: their failures are the inputs' (an input error naming the file)
READERS = ("read_dicom", "read_cephalograms", "read_frontal_photo", "detect_frontal_photo", "read_profile_photo",
           "read_scan")  # fmt: skip
#: a case that runs longer than this in its worker is a hang (the coarse inputs take a few seconds)
CASE_TIMEOUT_S = 240.0
#: values that break assumptions: none, wrong types, signs, sizes, non-finite, paths
ODD_VALUES: tuple[Any, ...] = (None, "", "x", "NaN", "inf", -1, 0, 1e308, -1e308, 2**63, [], {}, [[]], True,
                               "../../etc/passwd", "é" * 300, 3.5, [1, 2], {"a": 1})  # fmt: skip


@dataclass
class Case:
    """One mutated input: which kind, which file, what was done, and what to run on it."""

    kind: str
    index: int
    target: str  # the input mutated (its run-file key)
    op: str  # what the mutation did
    action: str = "validate"  # validate, or run

    @property
    def name(self) -> str:
        return f"{self.kind}-{self.index:04d}"


@dataclass
class Outcome:
    case: Case
    code: int | None
    lead: str
    seconds: float
    findings: list[str] = field(default_factory=list)


# ------------------------------------------------------------------------------------ the good inputs


def make_bases(root: Path) -> Path:
    """The good inputs and a run file per route, into ``root/bases``: the bundled phantom's CT series,
    and a coarse normal phantom's (3 mm voxels) films, photos, scan and landmark files; made once (a
    marker file says it is complete)."""
    base = root / "bases"
    if (base / "complete").is_file():
        return base
    shutil.rmtree(base, ignore_errors=True)
    import numpy as np
    import yaml

    from sample_volumes.phantom import make_phantom, write_cephalograms, write_photos
    from sample_volumes.presets import preset_params
    from sample_volumes.scan import ScanParams, simulate_scan, write_scan
    from sample_volumes.surfaces import exact_part_surface
    from sample_volumes.truth_landmarks import phantom_landmarks
    from stages.io.landmark_files import write_landmarks_csv, write_markups_json
    from stages.io.meshes import write_mesh

    ph = make_phantom(preset_params("normal", pixel_mm=3.0, slice_mm=3.0, supersample=1))
    # the CT: the bundled phantom's series (the series users run first)
    shutil.copytree(Path(__file__).resolve().parent.parent / "sample_volumes" / "normal" / "ct", base / "ct")
    lms, _ = phantom_landmarks(ph.anatomy)
    write_cephalograms(ph, base, lms, pixel_mm=2.0)
    skin = exact_part_surface(ph.anatomy, "skin", step_mm=2.0)
    photo_run = yaml.safe_load(write_photos(ph, base, lms, skin))
    (base / "scan").mkdir()
    scan, pose = simulate_scan(skin, ph.anatomy, ScanParams(seed=1))
    write_scan(base / "scan" / "scan.ply", scan, pose)
    write_mesh(scan, base / "scan" / "scan.obj")
    write_mesh(scan, base / "scan" / "scan.stl")
    truth = ph.truth_landmarks()
    write_markups_json(truth, base / "landmarks.mrk.json")
    write_landmarks_csv(truth, base / "landmarks.csv")
    with open(base / "landmarks.fcsv", "w") as f:
        f.write("# Markups fiducial file version = 4.11\n# CoordinateSystem = LPS\n")
        f.write("# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID\n")
        for i, p in enumerate(truth.points):
            x, y, z = p.position_mm
            f.write(f"vtkMRMLMarkupsFiducialNode_{i},{x},{y},{z},0,0,0,1,1,1,0,{p.name},,\n")
    # the lateral landmarks as labelme JSON too (the ISBI txt is written by the phantom)
    rows = [r.split(",") for r in (base / "ceph" / "lateral_landmarks.csv").read_text().splitlines()[1:] if r]
    shapes = [{"label": n, "points": [[float(x), float(y)]], "shape_type": "point", "group_id": None, "flags": {}}
              for n, x, y in (r[:3] for r in rows)]  # fmt: skip
    (base / "ceph" / "lateral_labelme.json").write_text(json.dumps({"version": "5.2.1", "shapes": shapes}))
    cephs = {"lateral": "ceph/lateral.png", "lateral_landmarks": "ceph/lateral_landmarks.csv",
             "lateral_geometry": "ceph/lateral.json"}  # fmt: skip
    photos = {"frontal": "photos/frontal.png", "frontal_points": "photos/frontal_points.csv",
              "profile": "photos/profile.png"}  # fmt: skip
    light = {"render_model": {"enabled": False}, "export_meshes": {"formats": []}}
    runs = {
        "ct": {"inputs": {"ct": "ct"}, "stages": {**light, "decimate": {"target_faces": 6000}}},
        "ct_landmarks": {"inputs": {"ct": "ct", "landmarks": "landmarks.mrk.json"}, "stages": light},
        "ceph": {
            "inputs": {"cephalograms": cephs, "photos": {k: photos[k] for k in ("frontal", "frontal_points")}},
            "stages": light,
        },
        "photos": {
            "inputs": {"photos": photos},
            "stages": {**light, **{k: v for k, v in photo_run["stages"].items() if k != "detect_frontal_photo"}},
        },
        "scan": {"inputs": {"scan": "scan/scan.ply"}, "stages": light},
    }
    for name, doc in runs.items():
        (base / f"run_{name}.yaml").write_text(yaml.safe_dump({**doc, "output": "out"}, sort_keys=False))
    np.save(base / "ok.npy", np.zeros(1))
    (base / "complete").write_text("ok")
    return base


# ------------------------------------------------------------------------------------- mutations


def _bytes_op(rng: random.Random, data: bytes) -> tuple[bytes, str]:
    """A byte-level edit: flips, a cut, a zeroed block, garbage inserted, a block doubled, emptied."""
    n = len(data)
    op = rng.choice(("flip", "flip", "truncate", "zero", "insert", "duplicate", "empty"))
    b = bytearray(data)
    if op == "flip" and n:
        k = rng.randint(1, 16)
        for i in (rng.randrange(n) for _ in range(k)):
            b[i] ^= rng.randint(1, 255)
        return bytes(b), f"{k} bytes flipped"
    if op == "truncate":
        cut = rng.randrange(max(1, n))
        return bytes(b[:cut]), f"truncated to {cut} of {n} bytes"
    if op == "zero" and n:
        i, k = rng.randrange(n), rng.randint(1, max(1, n // 8))
        b[i : i + k] = bytes(len(b[i : i + k]))
        return bytes(b), f"{len(b[i : i + k])} bytes zeroed at {i}"
    if op == "insert":
        i = rng.randrange(n + 1)
        junk = bytes(rng.randrange(256) for _ in range(rng.randint(1, 64)))
        return bytes(b[:i]) + junk + bytes(b[i:]), f"{len(junk)} random bytes inserted at {i}"
    if op == "duplicate" and n:
        i = rng.randrange(n)
        k = rng.randint(1, max(1, (n - i) // 4))
        return bytes(b[: i + k]) + bytes(b[i : i + k]) + bytes(b[i + k :]), f"{k} bytes doubled at {i}"
    return b"", "emptied"


def _text_op(rng: random.Random, text: str) -> tuple[str, str]:
    """A line- or token-level edit of a text file."""
    lines = text.splitlines()
    op = rng.choice(("del", "dup", "swap", "number", "junk", "bom", "tabs"))
    if op == "del" and lines:
        i = rng.randrange(len(lines))
        return "\n".join(lines[:i] + lines[i + 1 :]) + "\n", f"line {i + 1} deleted"
    if op == "dup" and lines:
        i = rng.randrange(len(lines))
        return "\n".join(lines[: i + 1] + lines[i:]) + "\n", f"line {i + 1} doubled"
    if op == "swap" and len(lines) > 1:
        i, j = rng.sample(range(len(lines)), 2)
        lines[i], lines[j] = lines[j], lines[i]
        return "\n".join(lines) + "\n", f"lines {i + 1} and {j + 1} swapped"
    if op == "number":
        nums = list(re.finditer(r"-?\d+(\.\d+)?(e-?\d+)?", text))
        if nums:
            m = rng.choice(nums)
            new = rng.choice(("nan", "inf", "-inf", "1e400", "-0", "", "abc", "1,5", "99999999999999999999"))
            return text[: m.start()] + new + text[m.end() :], f"number {m.group()} -> {new!r}"
    if op == "junk":
        return text + rng.choice(("\n\x00\x01\x02", "\n;;;,,,\n", "\n" + "9" * 5000, "\n{[\n")), "junk appended"
    if op == "bom":
        return "\ufeff" + text, "a byte-order mark added"
    if op == "tabs":
        return text.replace(",", "\t", rng.randint(1, 5)), "commas made tabs"
    return text, "unchanged (nothing to edit)"


def _doc_op(rng: random.Random, doc: Any) -> tuple[Any, str]:
    """An edit of a parsed document (JSON, YAML): a key dropped, renamed or added, a value retyped,
    a list item doubled or dropped."""
    doc = copy.deepcopy(doc)
    nodes: list[tuple[Any, Any, str]] = []  # (container, key, dotted path)

    def walk(x: Any, path: str) -> None:
        if isinstance(x, dict):
            for k, v in x.items():
                nodes.append((x, k, f"{path}.{k}" if path else str(k)))
                walk(v, f"{path}.{k}" if path else str(k))
        elif isinstance(x, list):
            for i, v in enumerate(x[:30]):
                nodes.append((x, i, f"{path}[{i}]"))
                walk(v, f"{path}[{i}]")

    walk(doc, "")
    if not nodes:
        return rng.choice(ODD_VALUES), "the whole document replaced"
    parent, key, path = rng.choice(nodes)
    op = rng.choice(("retype", "retype", "retype", "drop", "rename", "add", "dup"))
    if op == "drop":
        del parent[key]
        return doc, f"{path} removed"
    if op == "rename" and isinstance(parent, dict):
        new = str(key)[:-1] or "k"
        parent[new] = parent.pop(key)
        return doc, f"{path} renamed {new!r}"
    if op == "add" and isinstance(parent, dict):
        parent["unexpected_key"] = rng.choice(ODD_VALUES)
        return doc, f"a key added beside {path}"
    if op == "dup" and isinstance(parent, list):
        parent.insert(key, copy.deepcopy(parent[key]))
        return doc, f"{path} doubled"
    value = rng.choice(ODD_VALUES)
    parent[key] = value
    return doc, f"{path} = {value!r:.40}"


def _mutate_text_file(rng: random.Random, f: Path, parse: Callable[[str], Any] | None,
                      dump: Callable[[Any], str] | None) -> str:  # fmt: skip
    """Mutate a text file in place: bytes (1 in 4), text edits, or edits of its parsed document."""
    data = f.read_bytes()
    r = rng.random()
    if r < 0.25:
        new, what = _bytes_op(rng, data)
        f.write_bytes(new)
        return what
    text = data.decode("utf-8", "replace")
    if parse is not None and dump is not None and r < 0.7:
        try:
            doc = parse(text)
        except Exception:
            doc = None
        if doc is not None:
            new_doc, what = _doc_op(rng, doc)
            f.write_text(dump(new_doc))
            return what
    new_text, what = _text_op(rng, text)
    f.write_text(new_text, encoding="utf-8", errors="surrogateescape")
    return what


def _yaml_case(rng: random.Random, work: Path) -> tuple[str, str, str]:
    import yaml

    run = rng.choice(sorted(work.glob("run_*.yaml")))
    what = _mutate_text_file(rng, run, yaml.safe_load, lambda d: yaml.safe_dump(d, allow_unicode=True))
    return run.name, f"{run.name}: {what}", run.name


def _dicom_case(rng: random.Random, work: Path) -> tuple[str, str, str]:
    import pydicom

    ct = work / "ct"
    files = sorted(ct.iterdir())
    f = rng.choice(files)
    op = rng.choice(("tag", "tag", "tag", "pixels", "bytes", "remove", "double", "foreign", "position", "series"))
    what = ""
    if op == "bytes":
        new, w = _bytes_op(rng, f.read_bytes())
        f.write_bytes(new)
        what = f"{f.name}: {w}"
    elif op == "remove":
        f.unlink()
        what = f"{f.name} removed"
    elif op == "double":
        shutil.copy2(f, ct / f"copy_{f.name}")
        what = f"{f.name} doubled"
    elif op == "foreign":
        (ct / rng.choice(("notes.txt", "DICOMDIR", "IM9999", "thumbs.db"))).write_bytes(
            bytes(rng.randrange(256) for _ in range(rng.randint(0, 4000)))
        )
        what = "a foreign file added"
    else:
        ds = pydicom.dcmread(f, force=True)
        if op == "pixels":
            raw = bytearray(ds.PixelData)
            k = rng.choice((len(raw) // 2, len(raw) - 2, 7, 0))
            ds.PixelData = bytes(raw[:k]) if rng.random() < 0.5 else bytes(rng.randrange(256) for _ in range(len(raw)))
            what = f"{f.name}: pixel data cut or randomised"
        elif op == "position":
            other = pydicom.dcmread(rng.choice(files), force=True)
            ds.ImagePositionPatient = other.ImagePositionPatient
            what = f"{f.name}: ImagePositionPatient of another slice"
        elif op == "series":
            ds.SeriesInstanceUID = pydicom.uid.generate_uid()
            what = f"{f.name}: a series of its own"
        else:
            tags = ("ImagePositionPatient", "ImageOrientationPatient", "PixelSpacing", "Rows", "Columns",
                    "BitsAllocated", "BitsStored", "PixelRepresentation", "RescaleSlope", "RescaleIntercept",
                    "SeriesInstanceUID", "Modality", "SliceThickness", "SamplesPerPixel",
                    "PhotometricInterpretation", "GantryDetectorTilt", "InstanceNumber", "SOPClassUID")  # fmt: skip
            tag = rng.choice(tags)
            if rng.random() < 0.4 and tag in ds:
                delattr(ds, tag)
                what = f"{f.name}: {tag} removed"
            else:
                value = rng.choice(("", "nan", "0", "-1", "1e30", "abc", "1\\2\\3\\4\\5\\6\\7", "0\\0", "MR", "16"))
                try:
                    setattr(ds, tag, value)
                    what = f"{f.name}: {tag} = {value!r}"
                except Exception:
                    delattr(ds, tag) if tag in ds else None
                    what = f"{f.name}: {tag} removed"
        try:
            ds.save_as(f, enforce_file_format=False)
        except TypeError:  # pydicom < 3
            ds.save_as(f)
        except Exception as exc:  # a value pydicom will not write: the bytes edit instead
            new, w = _bytes_op(rng, f.read_bytes())
            f.write_bytes(new)
            what = f"{f.name}: {w} ({type(exc).__name__} writing the edit)"
    return "inputs.ct", what, "run_ct.yaml"


def _landmarks_case(rng: random.Random, work: Path) -> tuple[str, str, str]:
    import yaml

    choice = rng.choice(("ceph_csv", "ceph_labelme", "ceph_isbi", "frontal", "mrk", "fcsv", "csv3d"))
    if choice.startswith("ceph"):
        f = work / "ceph" / {"ceph_csv": "lateral_landmarks.csv", "ceph_labelme": "lateral_labelme.json",
                             "ceph_isbi": "lateral_isbi.txt"}[choice]  # fmt: skip
        run = work / "run_ceph.yaml"
        doc = yaml.safe_load(run.read_text())
        doc["inputs"]["cephalograms"]["lateral_landmarks"] = str(f.relative_to(work))
        run.write_text(yaml.safe_dump(doc))
        target = "inputs.cephalograms.lateral_landmarks"
    elif choice == "frontal":
        f, run = work / "photos" / "frontal_points.csv", work / "run_photos.yaml"
        target = "inputs.photos.frontal_points"
    else:
        f = work / {"mrk": "landmarks.mrk.json", "fcsv": "landmarks.fcsv", "csv3d": "landmarks.csv"}[choice]
        run = work / "run_ct_landmarks.yaml"
        doc = yaml.safe_load(run.read_text())
        doc["inputs"]["landmarks"] = f.name
        run.write_text(yaml.safe_dump(doc))
        target = "inputs.landmarks"
    is_json = f.suffix == ".json"
    what = _mutate_text_file(rng, f, json.loads if is_json else None, json.dumps if is_json else None)
    return target, f"{f.name}: {what}", run.name


def _image_case(rng: random.Random, work: Path) -> tuple[str, str, str]:
    import numpy as np
    from PIL import Image

    f, run, target = rng.choice((
        (work / "ceph" / "lateral.png", "run_ceph.yaml", "inputs.cephalograms.lateral"),
        (work / "photos" / "frontal.png", "run_photos.yaml", "inputs.photos.frontal"),
        (work / "photos" / "profile.png", "run_photos.yaml", "inputs.photos.profile"),
    ))  # fmt: skip
    if rng.random() < 0.5:
        new, what = _bytes_op(rng, f.read_bytes())
        f.write_bytes(new)
        return target, f"{f.name}: {what}", run
    with Image.open(f) as im:
        arr = np.asarray(im)
    op = rng.choice(("tiny", "strip", "black", "rgba", "8bit", "crop", "upscale", "float"))
    if op == "tiny":
        out = Image.fromarray(arr[:1, :1].copy())
    elif op == "strip":
        out = Image.fromarray(arr[:, : max(1, arr.shape[1] // 20)].copy())
    elif op == "black":
        out = Image.fromarray(np.zeros_like(arr))
    elif op == "rgba":
        out = Image.fromarray(arr).convert("RGBA")
    elif op == "8bit":
        out = Image.fromarray((arr / max(1, arr.max()) * 255).astype(np.uint8))
    elif op == "crop":
        out = Image.fromarray(arr[arr.shape[0] // 3 :, arr.shape[1] // 3 :].copy())
    elif op == "upscale":
        out = Image.fromarray(arr).resize((arr.shape[1] * 2, arr.shape[0] // 2))
    else:
        out = Image.fromarray(arr.astype(np.float32).mean(axis=-1) if arr.ndim == 3 else arr.astype(np.float32))
        f = f.with_suffix(".tif")
        import yaml

        doc = yaml.safe_load((work / run).read_text())
        key = target.split(".")
        node = doc["inputs"]
        for k in key[1:-1]:
            node = node[k]
        node[key[-1]] = str(f.relative_to(work))
        (work / run).write_text(yaml.safe_dump(doc))
    out.save(f)
    return target, f"{f.name}: {op} image", run


def _mesh_case(rng: random.Random, work: Path) -> tuple[str, str, str]:
    import numpy as np
    import yaml

    suffix = rng.choice((".ply", ".obj", ".stl"))
    f = work / "scan" / f"scan{suffix}"
    run = work / "run_scan.yaml"
    doc = yaml.safe_load(run.read_text())
    doc["inputs"]["scan"] = f"scan/scan{suffix}"
    run.write_text(yaml.safe_dump(doc))
    if rng.random() < 0.5:
        new, what = _bytes_op(rng, f.read_bytes())
        f.write_bytes(new)
        return "inputs.scan", f"{f.name}: {what}", run.name
    from pipeline.data import Mesh
    from stages.io.meshes import read_mesh, write_mesh

    m = read_mesh(f)
    v, t = np.array(m.vertices_mm), np.array(m.faces)
    op = rng.choice(("nan", "index", "nofaces", "one", "dup", "huge", "flat", "half"))
    if op == "nan":
        v[rng.sample(range(len(v)), 10)] = np.nan
    elif op == "index" and suffix == ".obj":
        text = f.read_text().replace("f ", f"f {len(v) + 10} ", 3)
        f.write_text(text)
        return "inputs.scan", f"{f.name}: faces point past the vertices", run.name
    elif op == "nofaces":
        f.write_text(
            "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
            "element face 0\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n"
        )
        return "inputs.scan", f"{f.name}: no faces (an ASCII PLY)", run.name  # fmt: skip
    elif op == "one":
        t = t[:1]
    elif op == "dup":
        t = np.concatenate([t, t])
    elif op == "huge":
        v = v * 1e6
    elif op == "flat":
        v[:, 2] = 0.0
    else:
        t = t[: len(t) // 2]
    write_mesh(Mesh(v, t, name="scan"), f) if op != "index" else None
    return "inputs.scan", f"{f.name}: {op} mesh", run.name


MUTATORS: dict[str, Callable[[random.Random, Path], tuple[str, str, str]]] = {
    "yaml": _yaml_case, "dicom": _dicom_case, "landmarks": _landmarks_case, "image": _image_case, "mesh": _mesh_case,
}  # fmt: skip


# ---------------------------------------------------------------------------------------- oracle


def _digest(folder: Path) -> dict[str, str]:
    """The inputs' files and their hashes (what a run writes, ``out*``, aside)."""
    out = {}
    for p in sorted(folder.rglob("*")):
        rel = p.relative_to(folder).as_posix()
        if p.is_file() and not rel.startswith(("out/", "out.failed/", ".out.")):
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def check_run_folder(out: Path) -> list[str]:
    """What makes ``out`` not a complete run folder (empty: complete)."""
    from stages.io.model_files import read_model

    problems = []
    try:
        doc = json.loads((out / "run.json").read_text())
    except (OSError, ValueError) as exc:
        return [f"run.json unreadable ({exc})"]
    if doc.get("status") != "ok":
        problems.append(f"run.json status {doc.get('status')!r}")
    for rel, rec in (doc.get("files") or {}).items():
        p = out / rel
        if rel.endswith("/"):
            if not p.is_dir():
                problems.append(f"{rel} missing")
        elif not p.is_file() or hashlib.sha256(p.read_bytes()).hexdigest() != rec.get("sha256"):
            problems.append(f"{rel} missing or not as its manifest says")
    if not doc.get("files"):
        problems.append("run.json has no manifest")
    try:
        model = read_model(out / "model")
        if model.skin.n_faces == 0:
            problems.append("the skin has no faces")
    except Exception as exc:
        problems.append(f"the model does not load back ({type(exc).__name__}: {exc})")
    return problems


def judge(case: Case, code: int, text: str, work: Path, before: dict[str, str]) -> list[str]:
    """The findings of one case (empty: the outcome is one the rules allow)."""
    findings = []
    first = next((ln for ln in text.splitlines() if ln.strip() and not ln.startswith(("WARNING", "ERROR",
                  "headmodel:", "[", "Routes", "  ", "Note:", "Warning:", "("))), "")  # fmt: skip
    if "Traceback (most recent call last)" in text:
        findings.append("a traceback on the console")
    if code == 1 or "Internal error" in text:
        findings.append(f"an internal error: {first[:200]}")
    elif code not in (0, 2, 3, 4):
        findings.append(f"exit code {code}")
    elif code != 0 and not any(text.lstrip().startswith(lead) or f"\n{lead}" in text for lead in CLEAR_LEADS):
        findings.append(f"no clear message: {first[:200]}")
    reader_crash = re.search(r"Stage '(\w+)'[^:]* failed: (\w+Error|\w+Exception):", text)
    if code == 4 and reader_crash and reader_crash.group(1) in READERS:
        findings.append(f"a reading stage's bare {reader_crash.group(2)} (not an input error naming the file)")
    if _digest(work) != before:
        findings.append("an input was modified")
    out = work / "out"
    if case.action == "run":
        if code == 0:
            findings += [f"incomplete run folder: {p}" for p in check_run_folder(out)]
        else:
            if out.exists() and any(out.iterdir()):
                findings.append("a failed run left an output folder")
            failed = work / "out.failed"
            if failed.exists() and sorted(p.name for p in failed.iterdir()) != ["log.txt", "report.html", "run.json"]:
                findings.append("the failure record is not log.txt, run.json and report.html")
        left = [p.name for p in work.iterdir() if p.name.startswith(".out.")]
        if left:
            findings.append(f"temporaries left: {left}")
    return findings


# ------------------------------------------------------------------------------------- the cases


def plan_cases(kinds: list[str], n: int, run_every: int, seed: int) -> list[Case]:
    """``n`` cases of each kind (every ``run_every``-th one also runs; 0: none), reproducible by seed."""
    cases = []
    for kind in kinds:
        for i in range(n):
            action = "run" if run_every and i % run_every == run_every - 1 else "validate"
            cases.append(Case(kind, i, "", "", action))
    return cases


def prepare_case(case: Case, bases: Path, scratch: Path, seed: int) -> tuple[Path, str, dict[str, str]]:
    """Copy the good inputs and mutate one (reproducible from the seed and the case); returns the
    case's folder, its run file and the inputs' hashes."""
    rng = random.Random(f"{seed}-{case.kind}-{case.index}")
    work = scratch / case.name
    shutil.rmtree(work, ignore_errors=True)
    shutil.copytree(bases, work, ignore=shutil.ignore_patterns("complete", "ok.npy"))
    case.target, case.op, run_file = MUTATORS[case.kind](rng, work)
    return work, run_file, _digest(work)


def run_case(case: Case, work: Path, run_file: str, before: dict[str, str], cache: Path) -> Outcome:
    """Run the command line on a prepared case (in this process) and judge the outcome."""
    from pipeline.cli import main

    os.environ["HEADMODEL_CACHE"] = str(cache)
    out, err = io.StringIO(), io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        args = [case.action, str(work / run_file)] + (["-q"] if case.action == "run" else [])
        try:
            code = main(args)
        except SystemExit as exc:  # argparse
            code = int(exc.code or 0)
    seconds = time.perf_counter() - t0
    text = out.getvalue() + err.getvalue()
    findings = judge(case, code, text, work, before)
    lead = next((ln for ln in reversed(text.strip().splitlines()) if ln.strip()), "")[:300]
    if not findings:
        shutil.rmtree(work, ignore_errors=True)
    return Outcome(case, code, lead, round(seconds, 2), findings)


def _worker(argv: list[str]) -> int:
    """``worker BASES SCRATCH CACHE SEED``: cases as JSON lines on stdin; on stdout a ``start`` line
    before each and its outcome after."""
    bases, scratch, cache, seed = Path(argv[0]), Path(argv[1]), Path(argv[2]), int(argv[3])
    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    # the protocol on a descriptor of its own: libraries (GDCM, VTK) write to descriptor 1 directly
    proto = os.fdopen(os.dup(1), "w")
    os.dup2(os.open(os.devnull, os.O_WRONLY), 1)
    for line in sys.stdin:
        case = Case(**json.loads(line))
        work, run_file, before = prepare_case(case, bases, scratch, seed)
        proto.write(json.dumps({"start": asdict(case)}) + "\n")
        proto.flush()
        res = run_case(case, work, run_file, before, cache)
        proto.write(json.dumps({"done": asdict(res)}) + "\n")
        proto.flush()
    return 0


def campaign(kinds: list[str], n: int, seed: int, root: Path, run_every: int = 10,
             echo: Callable[[str], None] = lambda s: None) -> list[Outcome]:  # fmt: skip
    """Every case in worker processes (a new one after a crash or hang); the outcomes in case order."""
    bases = make_bases(root)
    scratch, cache = root / "cases", root / "cache"
    scratch.mkdir(exist_ok=True)
    todo = plan_cases(kinds, n, run_every, seed)
    outcomes: list[Outcome] = []
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}
    while todo:
        proc = subprocess.Popen(
            [sys.executable, "-m", "tests.fuzz", "worker", str(bases), str(scratch), str(cache), str(seed)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env,
        )  # fmt: skip
        assert proc.stdin is not None and proc.stdout is not None
        for c in todo:
            proc.stdin.write(json.dumps(asdict(c)) + "\n")
        proc.stdin.close()
        current = None
        started = time.monotonic()
        import selectors

        sel = selectors.DefaultSelector()
        sel.register(proc.stdout, selectors.EVENT_READ)
        while True:
            if not sel.select(timeout=5.0):
                if current is not None and time.monotonic() - started > CASE_TIMEOUT_S:
                    proc.kill()
                    outcomes.append(Outcome(current, None, "", CASE_TIMEOUT_S, [f"hung (> {CASE_TIMEOUT_S:.0f} s)"]))
                    todo = todo[1:]
                    break
                continue
            line = proc.stdout.readline()
            if not line:  # the worker died (a crash in a library) or finished
                proc.wait()
                if current is not None:
                    outcomes.append(Outcome(current, proc.returncode, "", 0.0,
                                            [f"the process died (exit {proc.returncode})"]))  # fmt: skip
                    todo = todo[1:]
                else:
                    todo = []
                break
            try:
                msg = json.loads(line)
            except ValueError:  # not the protocol's
                continue
            if "start" in msg:
                current, started = Case(**msg["start"]), time.monotonic()
                continue
            res = msg["done"]
            done = Outcome(Case(**res["case"]), res["code"], res["lead"], res["seconds"], res["findings"])
            outcomes.append(done)
            echo(f"{done.case.name} {done.case.action:8s} exit {done.code} {done.seconds:6.2f} s  "
                 f"{done.case.op[:70]}" + (f"  FINDING: {done.findings}" if done.findings else ""))  # fmt: skip
            todo, current = todo[1:], None
    return outcomes


def table(outcomes: list[Outcome], command: str | None = None) -> str:
    """Markdown: per kind, the cases tried (validated, run), their exit codes, and the findings; headed by
    ``command`` (the campaign's command line, with the machine, day and commit) when given."""
    from stages.report.markdown import markdown_table

    rows = []
    for kind in KINDS:
        mine = [o for o in outcomes if o.case.kind == kind]
        if mine:
            codes = [o.code for o in mine]
            rows.append((kind, len(mine), sum(o.case.action == "run" for o in mine),
                         *(codes.count(c) for c in (0, 2, 3, 4)), sum(bool(o.findings) for o in mine)))  # fmt: skip
    header = ("kind", "cases", "of them run", "exit 0", "exit 2", "exit 3", "exit 4", "findings")
    return markdown_table(header, rows, command=command)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["worker"]:
        return _worker(argv[1:])
    ap = argparse.ArgumentParser(prog="python -m tests.fuzz", description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=50, help="cases per kind")
    ap.add_argument("--kinds", default=",".join(KINDS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--run-every", type=int, default=10, help="every N-th case also runs end to end")
    ap.add_argument("--root", type=Path, default=Path("/tmp/headmodel-fuzz"))
    ap.add_argument("--json", type=Path, help="write every outcome here")
    a = ap.parse_args(argv)
    a.root.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    outs = campaign([k for k in a.kinds.split(",") if k], a.cases, a.seed, a.root, a.run_every, echo=print)
    print(table(outs, f"python -m tests.fuzz --cases {a.cases} --kinds {a.kinds} --seed {a.seed} --run-every "
                      f"{a.run_every}"), end="")  # fmt: skip
    print(f"{len(outs)} cases in {time.perf_counter() - t0:.0f} s; findings: {sum(bool(o.findings) for o in outs)}")
    for o in outs:
        if o.findings:
            print(f"  {o.case.name} ({o.case.action}, {o.case.op}): {'; '.join(o.findings)} [{o.lead[:160]}]")
    if a.json:
        a.json.write_text(json.dumps([asdict(o) for o in outs], indent=1))
    return 0 if not any(o.findings for o in outs) else 1


if __name__ == "__main__":
    sys.exit(main())
