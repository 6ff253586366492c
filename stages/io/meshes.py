"""Read and write surface files: VTP (default), STL, PLY, OBJ, VTK legacy.

Writers go through VTK and raise on VTK errors; the format follows the suffix. PLY files are read
by plyfile, which checks what it reads against the header; VTK's PLY reader trusts the header and
crashes the process on a damaged binary file (a block of bytes doubled or cut). Every reader's
result is checked: triangles, indices within the vertices, finite coordinates.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.atomic import atomic_path
from pipeline.data import Mesh
from pipeline.errors import InputError
from pipeline.toolkit_logs import vtk_errors_raise

__all__ = ["MESH_SUFFIXES", "read_mesh", "write_mesh"]

MESH_SUFFIXES = (".vtp", ".stl", ".ply", ".obj", ".vtk")


def write_mesh(mesh: Mesh, path: str | Path) -> Path:
    """Write ``mesh`` to ``path``; the format follows the suffix (binary where the format has it).

    VTP is written zlib-compressed with appended raw data; STL, PLY and legacy VTK binary; OBJ as
    text. The named point and cell arrays go where the format holds them. The file is written
    atomically; its folder is made if missing.

    Parameters
    ----------
    mesh : Mesh
        The surface (mm).
    path : str or pathlib.Path
        The destination; suffix one of :data:`MESH_SUFFIXES` (any case).

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    ValueError
        An unsupported suffix.
    ToolkitError
        VTK reported an error while writing.
    OSError
        VTK could not write the file.

    Examples
    --------
    >>> from stages.io.meshes import read_mesh, write_mesh
    >>> write_mesh(model.skin, "out/skin.stl")  # doctest: +SKIP
    PosixPath('out/skin.stl')
    """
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

    PLY files are read by plyfile (vertex colours kept as ``RGB`` or ``RGBA``), the others by VTK
    (lines and vertices dropped). The result is checked: triangles, indices within the vertices, finite
    coordinates.

    Parameters
    ----------
    path : str or pathlib.Path
        A ``.vtp``, ``.stl``, ``.ply``, ``.obj`` or ``.vtk`` file.
    name : str, optional
        The mesh's name; default the file's stem.

    Returns
    -------
    Mesh
        Vertices (N, 3) float64 in the file's units and frame (mm for headmodel's files), faces
        (M, 3) int32, and the file's named arrays.

    Raises
    ------
    InputError
        The file is missing, empty, of an unknown format, unreadable, damaged, or holds no triangles.

    Examples
    --------
    >>> skin = read_mesh("runs/ct/model/skin.vtp")  # doctest: +SKIP
    >>> skin.name, skin.vertices_mm.shape  # doctest: +SKIP
    ('skin', (51234, 3))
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
    if p.suffix.lower() == ".ply":
        return _checked(_read_ply(p, name or p.stem), p)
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
    try:
        mesh = Mesh.from_vtk(out, name or p.stem)
    except ValueError as exc:  # indices out of range: what a damaged file gives VTK's reader
        raise InputError(p, f"holds a damaged mesh ({exc}).", "Export or copy the mesh again.") from None
    return _checked(mesh, p)


def _checked(mesh: Mesh, p: Path) -> Mesh:
    """The mesh, once it is known to have triangles on finite vertices of its own."""
    if mesh.n_faces == 0:
        raise InputError(p, "the file holds no triangles.", "Give a surface mesh.")
    if mesh.faces.min() < 0 or mesh.faces.max() >= mesh.n_vertices:
        raise InputError(
            p,
            f"its faces refer to vertex {int(mesh.faces.max())} of {mesh.n_vertices} (or below 0): the file is "
            "damaged.",
            "Export or copy the mesh again.",
        )
    bad = ~np.isfinite(mesh.vertices_mm).all(axis=1)
    if bad.any():
        raise InputError(
            p, f"{int(bad.sum())} of its {mesh.n_vertices} vertices have no finite coordinates (NaN or infinite).",
            "Export the mesh again, or remove those vertices (MeshLab: Cleaning and Repairing).",
        )  # fmt: skip
    return mesh


def _read_ply(p: Path, name: str) -> Mesh:
    """A PLY file (ASCII or binary) by plyfile: vertices, faces (polygons split into fans) and vertex
    colours (``RGB``, or ``RGBA`` with alpha, as VTK names them)."""
    import plyfile

    try:
        ply = plyfile.PlyData.read(str(p))
        vert, face = ply["vertex"].data, ply["face"].data
    except KeyError as exc:
        raise InputError(
            p, f"the PLY file has no {exc} element.", "Give a surface mesh with vertices and faces."
        ) from None
    except Exception as exc:  # plyfile's PlyParseError, and what a damaged file raises in numpy
        raise InputError(p, f"is not a valid PLY file ({exc}).", "Export or copy the mesh again.") from None
    fields = vert.dtype.names or ()
    if not {"x", "y", "z"} <= set(fields):
        raise InputError(p, "its vertices have no x, y, z.", "Give a surface mesh.")
    xyz = np.column_stack([vert["x"], vert["y"], vert["z"]]).astype(np.float64)
    key = next((k for k in ("vertex_indices", "vertex_index") if k in (face.dtype.names or ())), None)
    if key is None:
        raise InputError(p, "its faces have no vertex_indices.", "Give a surface mesh.")
    lists = face[key]
    counts = np.fromiter((len(f) for f in lists), np.int64, len(lists))
    if len(lists) and (counts == 3).all():
        tris = np.stack(lists).astype(np.int64)
    else:  # polygons: fans (a0, ai, ai+1); fewer than 3 corners: no triangle
        tris = np.array([(f[0], f[i], f[i + 1]) for f in lists for i in range(1, len(f) - 1)], np.int64).reshape(-1, 3)
    arrays = {}
    if {"red", "green", "blue"} <= set(fields):
        rgb = [vert[c] for c in ("red", "green", "blue", "alpha") if c in fields]
        arrays["RGBA" if len(rgb) == 4 else "RGB"] = np.column_stack(rgb).astype(np.uint8)
    if len(tris) and (tris.min() < 0 or tris.max() >= len(xyz)):
        raise InputError(
            p, f"its faces refer to vertex {int(tris.max())} of {len(xyz)} (or below 0): the file is damaged.",
            "Export or copy the mesh again.",
        )  # fmt: skip
    return Mesh(xyz, tris.astype(np.int32), arrays, name=name)
