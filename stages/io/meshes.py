"""Read and write surface files: VTP (default), STL, PLY, OBJ, VTK legacy.

Writers go through VTK and raise on VTK errors; the format follows the suffix.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.atomic import atomic_path
from pipeline.data import Mesh
from pipeline.errors import InputError
from pipeline.toolkit_logs import vtk_errors_raise

__all__ = ["MESH_SUFFIXES", "read_mesh", "write_mesh"]

MESH_SUFFIXES = (".vtp", ".stl", ".ply", ".obj", ".vtk")


def write_mesh(mesh: Mesh, path: str | Path) -> Path:
    """Write ``mesh`` to ``path``; the format follows the suffix (binary where the format has it)."""
    from vtkmodules.vtkIOGeometry import vtkOBJWriter, vtkSTLWriter
    from vtkmodules.vtkIOLegacy import vtkPolyDataWriter
    from vtkmodules.vtkIOPLY import vtkPLYWriter
    from vtkmodules.vtkIOXML import vtkXMLPolyDataWriter

    p = Path(path)
    suffix = p.suffix.lower()
    pd = mesh.to_vtk()
    if suffix == ".vtp":
        w = vtkXMLPolyDataWriter()
        w.SetDataModeToAppended()
        w.EncodeAppendedDataOff()
        w.SetCompressorTypeToZLib()
    elif suffix == ".stl":
        w = vtkSTLWriter()
        w.SetFileTypeToBinary()
    elif suffix == ".ply":
        w = vtkPLYWriter()
        w.SetFileTypeToBinary()
    elif suffix == ".obj":
        w = vtkOBJWriter()
    elif suffix == ".vtk":
        w = vtkPolyDataWriter()
        w.SetFileTypeToBinary()
    else:
        raise ValueError(f"unsupported mesh format '{suffix}' (use one of {', '.join(MESH_SUFFIXES)})")
    p.parent.mkdir(parents=True, exist_ok=True)
    w.SetInputData(pd)
    with atomic_path(p) as tmp, vtk_errors_raise(f"writing {p.name}"):
        w.SetFileName(str(tmp))
        if w.Write() != 1:
            raise OSError(f"VTK could not write {p}")
    return p


def read_mesh(path: str | Path, name: str = "") -> Mesh:
    """Read a triangle surface; polygons are triangulated.

    Raises
    ------
    InputError : the file is missing, empty, of an unknown format, unreadable, or holds no triangles.
    """
    from vtkmodules.vtkFiltersCore import vtkTriangleFilter
    from vtkmodules.vtkIOGeometry import vtkOBJReader, vtkSTLReader
    from vtkmodules.vtkIOLegacy import vtkPolyDataReader
    from vtkmodules.vtkIOPLY import vtkPLYReader
    from vtkmodules.vtkIOXML import vtkXMLPolyDataReader

    p = Path(path)
    if not p.is_file():
        raise InputError(p, "the mesh file does not exist.", "Check the path.")
    if p.stat().st_size == 0:  # VTK's readers only say that their pipeline failed
        raise InputError(p, "the mesh file is empty (0 bytes).", "Export or copy the mesh again.")
    readers = {
        ".vtp": vtkXMLPolyDataReader,
        ".stl": vtkSTLReader,
        ".ply": vtkPLYReader,
        ".obj": vtkOBJReader,
        ".vtk": vtkPolyDataReader,
    }
    cls = readers.get(p.suffix.lower())
    if cls is None:
        raise InputError(p, f"unknown mesh format '{p.suffix}'.", f"Use one of {', '.join(MESH_SUFFIXES)}.")
    r = cls()
    r.SetFileName(str(p))
    tri = vtkTriangleFilter()
    tri.SetInputConnection(r.GetOutputPort())
    tri.PassLinesOff()
    tri.PassVertsOff()
    try:
        with vtk_errors_raise(f"reading {p.name}"):
            tri.Update()
    except Exception as exc:
        raise InputError(p, f"VTK could not read the file ({exc}).", "Check that it is a valid mesh file.") from None
    out = tri.GetOutput()
    if out.GetNumberOfCells() == 0:
        raise InputError(p, "the file holds no triangles.", "Give a surface mesh.")
    return Mesh.from_vtk(out, name or p.stem)
