"""VTK errors become exceptions; VTK and ITK warnings go to logging, not stderr."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from pipeline.errors import ToolkitError
from pipeline.toolkit_logs import install_toolkit_log_routing, vtk_errors_raise
from sample_volumes.dicom_out import write_ct_series


def test_vtk_error_is_raised(tmp_path: Path) -> None:
    from vtkmodules.vtkIOXML import vtkXMLPolyDataReader

    r = vtkXMLPolyDataReader()
    r.SetFileName(str(tmp_path / "missing.vtp"))
    with pytest.raises(ToolkitError, match="Error opening file"), vtk_errors_raise("reading"):
        r.Update()


@pytest.mark.parametrize(
    ("name", "text", "says"),
    [
        ("empty.ply", "", "the mesh file is empty (0 bytes)"),
        ("cut.ply", "ply\nformat ascii 1.0\nelement vertex 3\n", "not a valid PLY file (line 4: early end-of-file)"),
        ("cut.stl", "solid x\nfacet normal 0 0 1\n", "vtkSTLReader: STLReader error reading file"),
    ],
)
def test_an_unreadable_mesh_is_named_in_the_readers_own_words(tmp_path: Path, name: str, text: str, says: str) -> None:
    """The reader's message comes first, without VTK's source lines and object addresses; the
    pipeline's generic "returned failure" and its request dump only in the log. (PLY files are read
    by plyfile, whose message names the line.)"""
    from pipeline.errors import InputError
    from stages.io.meshes import read_mesh

    (tmp_path / name).write_text(text)
    with pytest.raises(InputError) as err:
        read_mesh(tmp_path / name)
    msg = str(err.value)
    assert says in msg and name in msg
    assert "0x" not in msg and ".cxx" not in msg and "vtkInformation" not in msg


def test_vtk_and_itk_warnings_reach_logging_not_stderr(tmp_path: Path, capfd, caplog) -> None:
    from vtkmodules.vtkIOXML import vtkXMLPolyDataReader

    # a series with a missing slice: ITK only warns ("non uniform sampling")
    img = sitk.GetImageFromArray(np.zeros((6, 8, 8), np.int16))
    files = write_ct_series(img, tmp_path / "gap")
    files[3].unlink()
    del files[3]
    install_toolkit_log_routing()
    with caplog.at_level(logging.WARNING):
        r = vtkXMLPolyDataReader()
        r.SetFileName("/nonexistent/x.vtp")
        r.Update()
        reader = sitk.ImageSeriesReader()
        reader.SetFileNames([str(f) for f in files])
        reader.Execute()
    err = capfd.readouterr().err
    assert "vtkXMLPolyDataReader" not in err and "sampling" not in err.lower()
    assert any(rec.name == "headmodel.vtk" for rec in caplog.records)
    assert any(rec.name == "headmodel.itk" and "sampling" in rec.getMessage().lower() for rec in caplog.records)


def test_vtk_errors_still_raise_after_another_library_replaces_the_output_window(tmp_path: Path) -> None:
    """``import pyvista`` puts its own VTK output window in ours' place (it then logs VTK's errors to the
    root logger): ours is put back at the next vtk_errors_raise, so errors raise and warnings are ours."""
    from vtkmodules.vtkCommonCore import vtkOutputWindow
    from vtkmodules.vtkIOXML import vtkXMLPolyDataReader

    install_toolkit_log_routing()
    other = vtkOutputWindow()
    other.SetDisplayModeToNever()
    vtkOutputWindow.SetInstance(other)  # as pyvista does on import
    r = vtkXMLPolyDataReader()
    r.SetFileName(str(tmp_path / "missing.vtp"))
    with pytest.raises(ToolkitError, match="Error opening file"), vtk_errors_raise("reading"):
        r.Update()
    import pyvista  # noqa: F401  (the real thing, wherever it is first imported in this process)

    r = vtkXMLPolyDataReader()
    r.SetFileName(str(tmp_path / "missing2.vtp"))
    with pytest.raises(ToolkitError, match="Error opening file"), vtk_errors_raise("reading"):
        r.Update()
