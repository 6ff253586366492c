"""InVesalius projects (``.inv3``): the CT they hold, as a volume in HU and LPS millimetres.

An InVesalius 3 project is a gzipped tar of property lists and raw arrays: ``main.plist`` describes
the volume (``matrix``: its file, dtype and shape in (z, y, x) order; ``spacing`` in (x, y, z)
order, mm; ``orientation``; ``modality``) and ``matrix.dat`` holds its voxels, C order, in HU for a
CT. The project also holds masks and surfaces, which are not read, and the patient's name, which
is not read either. Members are read from the archive in memory: nothing is extracted to disk.

Geometry. A project keeps no origin or direction cosines. InVesalius stores an axial project
(``orientation`` 1) with its slices from the feet up and its rows from the back of the head to the
front, as its real example project shows (the face is at the rows' high end, the vault at the
slices' high end); columns are taken to run to the patient's left, DICOM's convention. In LPS that
is the direction ``diag(1, -1, 1)``, with the origin at the first voxel. Other orientations are
refused.
"""

from __future__ import annotations

import plistlib
import tarfile
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
import SimpleITK as sitk

from pipeline.errors import InputError

__all__ = ["INV3_SUFFIX", "read_inv3"]

INV3_SUFFIX = ".inv3"
#: InVesalius's code for an axial project (its constants: 1 axial, 2 coronal, 3 sagittal)
AXIAL = 1
#: an axial project's voxel axes in LPS: columns to the left, rows to the front, slices upwards
AXIAL_DIRECTION_LPS = (1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0)
_DTYPES = {"int16": "<i2", "uint16": "<u2", "int32": "<i4", "float32": "<f4", "float64": "<f8", "uint8": "u1"}
_FIX = "Save the project again in InVesalius, or export its CT (File > Export > NIfTI) and give that file."


def _member(tar: tarfile.TarFile, name: str, path: Path) -> bytes:
    """A member's bytes by its file name (projects keep them in one folder of a random name)."""
    for m in tar.getmembers():
        if m.isfile() and PurePosixPath(m.name).name == name:
            f = tar.extractfile(m)
            if f is not None:
                return f.read()
    raise InputError(path, f"the InVesalius project holds no {name}.", _FIX)


def read_inv3(path: str | Path) -> sitk.Image:
    """The CT of an InVesalius project as an image in HU, LPS millimetres, in its stored pixel type.

    Parameters
    ----------
    path : an ``.inv3`` file.

    Returns
    -------
    SimpleITK.Image
        3-D, the project's pixel type (int16 for InVesalius's CTs), spacing from the project (mm),
        direction :data:`AXIAL_DIRECTION_LPS`, origin 0.

    Raises
    ------
    InputError : not a gzipped tar, no ``main.plist`` or volume, a volume that is not a CT, a shape
        that does not match its bytes, or an orientation other than axial.

    Examples
    --------
    >>> img = read_inv3("/usr/share/doc/invesalius-examples/examples/Cranium.inv3")  # doctest: +SKIP
    >>> img.GetSize(), img.GetSpacing()  # doctest: +SKIP
    ((256, 256, 108), (0.957, 0.957, 1.5))
    """
    p = Path(path)
    try:
        with tarfile.open(p, "r:gz") as tar:
            try:
                main: dict[str, Any] = plistlib.loads(_member(tar, "main.plist", p))
            except plistlib.InvalidFileException as exc:
                raise InputError(p, f"its main.plist is not a property list ({exc}).", _FIX) from None
            matrix = main.get("matrix") if isinstance(main, dict) else None
            if not isinstance(matrix, dict):
                raise InputError(p, "its main.plist describes no volume (no 'matrix').", _FIX)
            raw = _member(tar, str(matrix.get("filename", "matrix.dat")), p)
    except (tarfile.TarError, EOFError, OSError) as exc:
        raise InputError(p, f"is not a readable InVesalius project (a gzipped tar): {exc}.", _FIX) from None
    modality = str(main.get("modality", "CT"))
    if modality != "CT":
        raise InputError(p, f"the project holds a {modality} volume, not a CT.", "Give a CT project.")
    orientation = main.get("orientation", AXIAL)
    if orientation != AXIAL:
        raise InputError(
            p, f"the project's volume is not axial (InVesalius orientation {orientation}).",
            "Export its CT from InVesalius (File > Export > NIfTI) and give that file.",
        )  # fmt: skip
    dtype = _DTYPES.get(str(matrix.get("dtype")))
    shape = tuple(int(n) for n in matrix.get("shape", ()))
    spacing = tuple(float(s) for s in main.get("spacing", ()))
    if dtype is None or len(shape) != 3 or len(spacing) != 3 or min(shape) < 1 or min(spacing) <= 0:
        raise InputError(
            p, f"its volume is described as dtype {matrix.get('dtype')!r}, shape {shape}, spacing {spacing}: not a "
            "3-D scalar volume.", _FIX,
        )  # fmt: skip
    count = int(np.prod(shape))
    if len(raw) != count * np.dtype(dtype).itemsize:
        raise InputError(
            p, f"its volume holds {len(raw)} bytes, not the {count * np.dtype(dtype).itemsize} of a {shape} "
            f"{matrix.get('dtype')} array (truncated).", _FIX,
        )  # fmt: skip
    img = sitk.GetImageFromArray(np.frombuffer(raw, dtype=dtype).reshape(shape))  # the caller checks the HU
    img.SetSpacing(spacing)
    img.SetDirection(AXIAL_DIRECTION_LPS)
    return img
