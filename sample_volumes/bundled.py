"""The bundled default phantom: ``sample_volumes/normal/`` (DICOM series, labels, landmarks).

It is the ``normal`` variant at a grid small enough for the README run and CI
(1.6 × 1.6 × 2.0 mm, 150 × 150 × 138 voxels). Regenerate it after changing the
generator with ``python -m sample_volumes.bundled``; a test checks that the
committed files are what the generator makes.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from pipeline.folders import replace_dir
from sample_volumes.phantom import check_phantom_destination, make_phantom, record_phantom_files, write_phantom
from sample_volumes.presets import preset_params

__all__ = ["BUNDLED_DIR", "bundled_params", "regenerate"]

BUNDLED_DIR = Path(__file__).resolve().parent / "normal"


def bundled_params():
    return preset_params("normal", seed=0)


def regenerate(dest: Path = BUNDLED_DIR) -> Path:
    """Rebuild the bundled phantom into ``dest`` (atomically replaced)."""
    import SimpleITK as sitk

    check_phantom_destination(dest)
    ph = make_phantom(bundled_params())
    tmp = Path(tempfile.mkdtemp(prefix=".normal-", dir=dest.parent))
    write_phantom(ph, tmp, nrrd=False, truth=True, modalities=False)
    sitk.WriteImage(ph.label_image(), str(tmp / "labels.nrrd"), useCompression=True)
    for f in (tmp / "truth").glob("*.vtp"):  # exact surfaces are big: tests rebuild them from the SDF
        f.unlink()
    record_phantom_files(tmp)
    replace_dir(tmp, dest)
    return dest


if __name__ == "__main__":
    out = regenerate(Path(sys.argv[1]) if len(sys.argv) > 1 else BUNDLED_DIR)
    print(f"wrote {out}")
