"""A head CT to a layered head model, one stage at a time.

The CT route without the run-file machinery: each stage is a plain function that takes data objects
and keyword parameters (unknown or invalid ones are a ``ConfigError`` naming them), as SimpleITK's
procedural filters do. ``headmodel run configs/ct.yaml`` runs the same stages, with the cache,
provenance and the atomic run folder.

    python docs/examples/ct_to_model.py sample_volumes/normal/ct runs/example
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.data import InputPath
from stages.ct.decimate import decimate
from stages.ct.segment import segment_ct
from stages.ct.surface import extract_surfaces, smooth_surfaces
from stages.io.dicom import read_dicom
from stages.io.model_files import write_model
from stages.model.assemble import assemble_model
from stages.model.fit import fit_template, locate_landmarks


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dicom", type=Path, help="a folder holding one head CT series")
    ap.add_argument("out", type=Path, help="where model/ goes")
    ap.add_argument("--faces", type=int, default=20000, help="faces per surface after decimation")
    args = ap.parse_args()

    volume = read_dicom(InputPath(args.dicom, "ct"))  # HU, LPS millimetres
    labels = segment_ct(volume, bone_min_hu=226)  # soft tissue, cranium, maxilla, mandible, teeth, ...
    surfaces = smooth_surfaces(extract_surfaces(volume, labels))
    fit, fit_report = fit_template(surfaces, labels=labels)  # the generic head moved onto this one
    landmarks = locate_landmarks(surfaces, fit, fit_report, labels=labels)
    small, _report = decimate(surfaces, landmarks=landmarks, target_faces=args.faces)
    route = {"name": "ct", "accuracy_class": "high", "title": "3D CT"}
    model, assembly = assemble_model(small, route, landmarks=landmarks, fit_report=fit_report)
    write_model(model, labels, out_dir=args.out, assembly=assembly)
    print(f"{len(model.landmarks)} landmarks, {len(model.muscles)} muscles -> {args.out / 'model'}")


if __name__ == "__main__":
    main()
