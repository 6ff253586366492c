"""Every registered stage honours the stage contract (``pipeline.stage``; docs/design.md)."""

from __future__ import annotations

import inspect
from pathlib import Path

import numpy as np
import pytest

from pipeline.artifacts import load_artifact, save_artifact
from pipeline.config import load_run_file
from pipeline.data import Mesh, content_hash
from pipeline.errors import ConfigError
from pipeline.runner import StageCache, execute
from pipeline.stage import Params, load_stages
from tests.conftest import CONFIGS

SPECS = load_stages()


@pytest.mark.parametrize("name", sorted(SPECS))
def test_declaration_is_complete(name: str) -> None:
    spec = SPECS[name]
    assert spec.name == name and spec.version and spec.summary, "name, version and a docstring summary"
    assert spec.produces, "a stage produces something"
    assert issubclass(spec.params, Params)
    sig = inspect.signature(spec.func)
    for arg in spec.consumes:
        assert arg in sig.parameters
    for fname, f in spec.params.model_fields.items():
        assert f.description, f"stages.{name}.{fname} needs a description (shown by `headmodel schema`)"
    for b in spec.backends:
        assert b.name and (b.unavailable_reason() is None or isinstance(b.unavailable_reason(), str))
    if spec.backends:
        assert "backend" in sig.parameters
    if spec.sink:
        assert "out_dir" in sig.parameters and all(p.startswith("written.") for p in spec.produces)
    assert inspect.getdoc(spec.func), "numpydoc docstring"


def test_stage_functions_take_keyword_params_and_reject_bad_ones() -> None:
    from stages.ct.decimate import decimate

    sphere = _sphere()
    out, report = decimate({"s": sphere}, target_faces=200)
    assert abs(out["s"].n_faces - 200) <= 20 and report["s"]["faces_out"] == out["s"].n_faces
    with pytest.raises(ConfigError, match="target_faces"):
        decimate({"s": sphere}, target_faces=-1)
    with pytest.raises(ConfigError, match="unknown key"):
        decimate({"s": sphere}, target_facez=10)


def _sphere() -> Mesh:
    from vtkmodules.vtkFiltersSources import vtkSphereSource

    s = vtkSphereSource()
    s.SetThetaResolution(60)
    s.SetPhiResolution(60)
    s.SetRadius(10)
    s.Update()
    return Mesh.from_vtk(s.GetOutput(), "sphere")


def test_ct_stages_are_deterministic_and_outputs_finite(tmp_path: Path) -> None:
    """Two uncached runs give the same content hash for every artefact of every stage."""
    runs = []
    for i in range(2):
        cfg = load_run_file(CONFIGS / "ct.yaml", [f"output={tmp_path / str(i)}", "cache.enabled=false"])
        runs.append(execute(cfg, cache=StageCache(tmp_path / "c", enabled=False)))
    for a, b in zip(runs[0].provenance, runs[1].provenance, strict=True):
        assert a["stage"] == b["stage"]
        if not a["stage"].startswith(("write_", "export_")):
            assert a["outputs"] == b["outputs"], a["stage"]
    for name in ("skin.vtp", "skull_cranium.vtp", "skull_mandible.vtp"):
        assert (tmp_path / "0" / "model" / name).read_bytes() == (tmp_path / "1" / "model" / name).read_bytes()
    from stages.io.meshes import read_mesh

    for name in ("skin", "skull_cranium", "teeth_upper"):
        m = read_mesh(tmp_path / "0" / "model" / f"{name}.vtp")
        assert np.isfinite(m.vertices_mm).all()


def test_artifacts_round_trip_through_the_cache_format(tmp_path: Path) -> None:
    m = _sphere()
    m2 = Mesh(m.vertices_mm, m.faces, {"w": np.arange(m.n_vertices, dtype=float)}, {}, "sphere")
    from pipeline.data import TetMesh

    nodes = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0], [0, 0, 2], [1, 0, 0]], float)
    tets = np.array([[0, 4, 2, 3], [4, 1, 2, 3]])
    refined = TetMesh(nodes, tets, np.zeros(2), {"skin": np.array([1, 2])}, np.array([[4, 0, 1]]))
    plain = TetMesh(nodes, tets, np.zeros(2), {"skin": np.array([1, 2])})
    assert content_hash(refined) != content_hash(plain)  # (the hanging nodes are part of the mesh)
    for i, obj in enumerate([m2, {"a": m2, "b": m}, {"files": ["x"], "n": 3}, refined, plain]):
        save_artifact(obj, tmp_path / str(i))
        back = load_artifact(tmp_path / str(i))
        assert content_hash(back) == content_hash(obj)
    np.testing.assert_array_equal(load_artifact(tmp_path / "3").hanging, [[4, 0, 1]])


def test_a_volumes_and_a_label_maps_arrays_outlive_the_object() -> None:
    """``array_zyx()`` of an object nobody holds (``segment_ct(v).array_zyx()``) keeps its image alive.

    SimpleITK's array view does not: once the image is collected, the next allocations of its size
    overwrite the 'labels' (a Dice test on them then reads 0).
    """
    import gc

    import SimpleITK as sitk

    from pipeline.data import LabelMap, Volume

    labels = LabelMap(sitk.GetImageFromArray(np.full((40, 100, 100), 7, np.uint8)), {0: "air", 7: "x"}).array_zyx()
    hu = Volume(sitk.GetImageFromArray(np.full((40, 100, 100), -1000, np.int16))).array_zyx()
    gc.collect()
    overwrite = [np.full((40, 100, 100), 3, np.uint8) for _ in range(20)] + [
        np.full((40, 100, 100), 5, np.int16) for _ in range(20)
    ]
    assert np.all(labels == 7) and np.all(hu == -1000), len(overwrite)
    assert not labels.flags.writeable and not hu.flags.writeable
