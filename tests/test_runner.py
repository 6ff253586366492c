"""The runner on the bundled phantom: outputs, provenance, cache, atomic output, privacy."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pipeline.config import load_run_file
from pipeline.data import InputPath
from pipeline.errors import InputError, StageError
from pipeline.runner import StageCache, execute
from pipeline.stage import get_stage, registry
from stages.io.meshes import read_mesh
from stages.mesh.topology import mesh_report
from stages.report.targets import MIN_DECIMATION_FACTOR
from tests.conftest import BUNDLED, CONFIGS


def _config(out: Path, *extra: str):
    return load_run_file(CONFIGS / "ct.yaml", [f"output={out}", *extra])


SURFACE_FILES = {
    "skin": "skin.vtp",
    "cranium": "skull_cranium.vtp",
    "maxilla": "skull_maxilla.vtp",
    "mandible": "skull_mandible.vtp",
    "teeth_upper": "teeth_upper.vtp",
    "teeth_lower": "teeth_lower.vtp",
}


def test_ct_run_writes_closed_manifold_decimated_meshes(ct_run) -> None:
    out = ct_run.output
    raw_all = next(p for p in ct_run.provenance if p["stage"] == "extract_surfaces")["summary"]["surfaces_raw"]
    for name, fname in SURFACE_FILES.items():
        mesh = read_mesh(out / "model" / fname)
        rep = mesh_report(mesh)
        assert rep.closed and rep.manifold and rep.outward and rep.misoriented_edges == 0, (name, rep)
        if name in ("skin", "cranium", "mandible"):
            assert rep.n_components == 1, name  # the mandible is its own closed surface
        if name in ("skin", "cranium"):
            assert raw_all[name]["faces"] >= MIN_DECIMATION_FACTOR * mesh.n_faces, (name, raw_all[name], mesh.n_faces)
        stl = read_mesh(out / "exports" / fname.replace(".vtp", ".stl"))
        assert stl.n_faces == mesh.n_faces
    assert (out / "model" / "labels.nrrd").is_file()
    index = json.loads((out / "model" / "model.json").read_text())
    assert index["route"] == "ct" and index["accuracy_class"] == "high" and index["units"] == "mm"
    assert all(m["ok"] for m in index["meshes"].values())
    assert set(index["meshes"]) == set(SURFACE_FILES)


def test_decimation_report_is_in_run_json(ct_run) -> None:
    doc = json.loads((ct_run.output / "run.json").read_text())
    rep = next(s for s in doc["stages"] if s["stage"] == "decimate")["summary"]["report.decimation"]
    skin = rep["skin"]
    # the run has landmarks: the skin is dense around eyes, nose, lips and ears
    assert skin["regions"].startswith("landmarks: eyes, nose, lips")
    ratio = skin["detail_density_faces_per_cm2"] / skin["smooth_density_faces_per_cm2"]
    assert 3.0 < ratio < 5.0  # detail_density 4
    assert skin["error"]["p95_mm"] < 0.5 and skin["error"]["detail_p95_mm"] < 0.5


def test_run_json_has_config_plan_environment_and_per_stage_provenance(ct_run, session_cache: Path) -> None:
    doc = json.loads((ct_run.output / "run.json").read_text())
    assert doc["status"] == "ok"
    # the input's path is withheld (pipeline.privacy); its content hash and size stand for it
    assert doc["config"]["inputs"]["ct"] == "<inputs.ct>" and doc["config"]["output"] == "<output>"
    # so is the cache's (one kept beside a patient's data is named as its folder is)
    assert doc["cache_dir"] == "<cache.dir>" and str(session_cache) not in json.dumps(doc)
    assert doc["inputs"]["ct"]["files"] > 10 and len(doc["inputs"]["ct"]["content_hash"]) >= 32
    assert doc["plan"]["route"] == "ct"
    assert doc["environment"]["packages"]["SimpleITK"] and doc["environment"]["python"]
    stages = {s["stage"]: s for s in doc["stages"]}
    for s in stages.values():
        for key in ("params", "inputs", "outputs", "backend", "wall_s", "peak_rss_mib", "warnings", "cache", "key"):
            assert key in s, (s["stage"], key)
    dec = stages["decimate"]
    assert dec["backend"] == "fast-simplification" and dec["backend_version"]
    assert dec["params"]["target_faces"] == 40000
    assert dec["inputs"]["surfaces"]["hash"] == stages["smooth_surfaces"]["outputs"]["surfaces_smooth"]
    assert stages["read_dicom"]["peak_rss_mib"] > 0
    log = (ct_run.output / "log.txt").read_text()
    assert "stage decimate" in log and "route ct" in log


def test_second_identical_run_is_served_from_cache(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    cache = StageCache(tmp_path / "cache")
    first = execute(_config(tmp_path / "a"), cache=cache)
    assert first.cached_stages == []
    renders = {p.name: p.read_bytes() for p in (tmp_path / "a" / "renders").glob("*.png")}
    assert len(renders) >= 3
    second = execute(_config(tmp_path / "a"), cache=cache)
    cacheable = [p["stage"] for p in second.provenance if p["cache"] != "off"]
    sinks = {"write_model", "export_meshes"}  # render_model's files are cached (cache_files)
    assert second.cached_stages == cacheable and set(cacheable) == {p["stage"] for p in second.provenance} - sinks
    assert "render_model" in second.cached_stages
    log = (tmp_path / "a" / "log.txt").read_text()
    assert "served from cache" in log and "stage render_model: served from cache" in log
    # the cached run rebuilds identical outputs, the renders copied from the cache
    assert (tmp_path / "a" / "model" / "skin.vtp").read_bytes() == _bytes_of_first(first)
    assert {p.name: p.read_bytes() for p in (tmp_path / "a" / "renders").glob("*.png")} == renders
    # the cache holds the sink's files only, not the runner's own (the growing log)
    meta = json.loads(next((tmp_path / "cache" / "render_model").glob("*/meta.json")).read_text())
    assert sorted(meta["files"]) == sorted(f"renders/{n}" for n in renders)
    # a damaged entry (a file gone) is not served: the renders are made again
    next((tmp_path / "cache" / "render_model").glob("*/files/renders/model.png")).unlink()
    third = execute(_config(tmp_path / "a"), cache=cache)
    assert "render_model" in third.executed_stages
    assert {p.name: p.read_bytes() for p in (tmp_path / "a" / "renders").glob("*.png")}.keys() == renders.keys()
    assert "render_model" in execute(_config(tmp_path / "a"), cache=cache).cached_stages  # and stored anew


def test_cache_files_is_only_for_sinks() -> None:
    from pipeline.stage import Params, stage

    with pytest.raises(TypeError, match="cache_files is for sinks"):

        @stage(name="t_not_a_sink", version="1", params=Params, consumes={}, produces=("x",), cache_files=True)
        def _t(params: Params) -> int:
            return 1


def _bytes_of_first(result) -> bytes:
    return (result.output / "model" / "skin.vtp").read_bytes()


def test_changing_a_decimation_parameter_reruns_only_decimation_onward(tmp_path: Path) -> None:
    cache = StageCache(tmp_path / "cache")
    execute(_config(tmp_path / "a"), cache=cache)
    again = execute(_config(tmp_path / "a", "stages.decimate.target_faces=20000"), cache=cache)
    upstream = ["read_dicom", "segment_ct", "extract_surfaces", "smooth_surfaces", "fit_template", "locate_landmarks"]
    assert again.cached_stages == upstream
    assert again.executed_stages == [
        "decimate", "assemble_model", "check_model", "write_model", "export_meshes", "render_model"
    ]  # fmt: skip
    skin = read_mesh(tmp_path / "a" / "model" / "skin.vtp")
    assert abs(skin.n_faces - 20000) <= 0.05 * 20000
    # and changing segmentation re-runs segmentation onward but not the reader
    third = execute(_config(tmp_path / "a", "stages.segment_ct.bone_min_hu=300"), cache=cache)
    assert third.cached_stages == ["read_dicom"]


def test_failed_run_keeps_the_last_good_output_and_leaves_no_half_model(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, ct_run, session_cache: Path
) -> None:
    # on the shared stage cache (session_cache) (the stages' work is not under test here: the output's atomicity is)
    monkeypatch.setenv("HEADMODEL_CACHE", str(session_cache))
    out = tmp_path / "run"
    execute(_config(out))
    good = (out / "model" / "skin.vtp").read_bytes()

    spec = get_stage("write_model")

    def exploding(model, labels, params, out_dir, assembly=None, qc=None):
        (out_dir / "model").mkdir(exist_ok=True)
        (out_dir / "model" / "skin.vtp").write_bytes(b"half")
        raise RuntimeError("disk on fire")

    with pytest.MonkeyPatch.context() as mp, pytest.raises(StageError, match="disk on fire"):
        mp.setitem(registry, "write_model", type(spec)(**{**spec.__dict__, "func": exploding}))
        execute(_config(out, "stages.decimate.target_faces=30000"))
    assert (out / "model" / "skin.vtp").read_bytes() == good
    failed = tmp_path / "run.failed"
    assert sorted(p.name for p in failed.iterdir()) == ["log.txt", "report.html", "run.json"]
    assert "disk on fire" in (failed / "log.txt").read_text()
    report = (failed / "report.html").read_text()
    assert "This run failed in stage <b>write_model</b>" in report and "A processing stage failed" in report
    assert "disk on fire" in report
    assert json.loads((failed / "run.json").read_text())["status"] == "failed"
    leftovers = [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]
    assert leftovers == []
    # a later successful run (the stage restored) clears the stale failure record
    execute(_config(out))
    assert not failed.exists()


def test_inputs_are_never_modified(ct_run, bundled_ct_before) -> None:
    """The shared CT run (ct_run, and whatever else ran on this worker since) left the bundled CT as it was."""
    before, mtimes = bundled_ct_before
    assert ct_run.output.is_dir()
    assert InputPath(BUNDLED / "ct", "ct").content_hash() == before
    assert {p: p.stat().st_mtime_ns for p in (BUNDLED / "ct").iterdir()} == mtimes


def test_output_that_is_not_a_run_folder_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.docx").write_text("precious")
    with pytest.raises(InputError, match="not a headmodel run folder"):
        execute(_config(out))
    assert (out / "thesis.docx").read_text() == "precious"


def test_input_inside_output_is_refused(tmp_path: Path) -> None:
    import shutil

    out = tmp_path / "run"
    shutil.copytree(BUNDLED / "ct", out / "ct")
    (out / "run.json").write_text("{}")
    with pytest.raises(InputError, match="inside the output folder"):
        execute(load_run_file(CONFIGS / "ct.yaml", [f"output={out}", f"inputs.ct={out / 'ct'}"]))


def test_output_inside_an_input_folder_is_refused(tmp_path: Path) -> None:
    import shutil

    from pipeline.data import InputPath

    ct = tmp_path / "ct"
    shutil.copytree(BUNDLED / "ct", ct)
    before = InputPath(ct, "ct").content_hash()
    with pytest.raises(InputError, match="inside the folder of input 'ct'"):
        execute(load_run_file(CONFIGS / "ct.yaml", [f"output={ct / 'run'}", f"inputs.ct={ct}"]))
    assert InputPath(ct, "ct").content_hash() == before and not (ct / "run").exists()


def test_no_patient_identifier_reaches_outputs_or_logs(tmp_path: Path) -> None:
    """A CT carrying (fake) identifiers: none of them appears in any file of the run or the cache."""
    import SimpleITK as sitk

    from sample_volumes.dicom_out import write_ct_series

    img = sitk.ReadImage(str(BUNDLED / "ct.nrrd")) if (BUNDLED / "ct.nrrd").exists() else None
    if img is None:
        reader = sitk.ImageSeriesReader()
        reader.SetFileNames(reader.GetGDCMSeriesFileNames(str(BUNDLED / "ct")))
        reader.SetOutputPixelType(sitk.sitkInt16)
        img = reader.Execute()
    ident = {
        "PatientName": "DOE^JANE^Q",
        "PatientID": "MRN-99887766",
        "PatientBirthDate": "19710203",
        "AccessionNumber": "ACC-5544332",
        "InstitutionName": "St Example Hospital",
        "ReferringPhysicianName": "HOUSE^GREGORY",
    }
    # clinics name folders after patients: the input's and the run's folder carry the name too
    dicom = tmp_path / "DOE_JANE_MRN-99887766" / "CT"
    write_ct_series(img, dicom, identity=ident, series_description="HEAD", uid_salt="ident")
    cache = StageCache(tmp_path / "cache")
    out = tmp_path / "runs" / "DOE_JANE_MRN-99887766"
    execute(load_run_file(CONFIGS / "ct.yaml", [f"output={out}", f"inputs.ct={dicom}"]), cache=cache)
    # a failing run (a file that is not DICOM in a patient's folder) keeps its log and run.json
    bad = tmp_path / "DOE_JANE_MRN-99887766" / "CT2"
    bad.mkdir()
    (bad / "IM0001.dcm").write_bytes(b"not a DICOM file" * 64)
    bad_out = tmp_path / "runs" / "DOE_JANE_MRN-99887766_2"
    with pytest.raises(InputError, match="DOE_JANE_MRN"):  # the console's error names the file to fix
        execute(load_run_file(CONFIGS / "ct.yaml", [f"output={bad_out}", f"inputs.ct={bad}"]), cache=cache)
    failed = bad_out.with_name(bad_out.name + ".failed")
    assert "<inputs.ct>" in (failed / "log.txt").read_text()
    # whole values only: 3-byte fragments occur by chance in binary mesh files
    needles = [v.encode() for v in ident.values()] + [b"99887766", b"DOE^JANE", b"DOE_JANE"]
    for root in (out, failed, tmp_path / "cache"):
        for f in root.rglob("*"):
            if f.is_file():
                data = f.read_bytes()
                for n in needles:
                    assert n not in data, (f, n)


def test_record_paths_keeps_the_paths(tmp_path: Path, ct_run, session_cache: Path) -> None:
    """``record_paths: true`` (anonymised research data) writes the paths as given."""
    out = tmp_path / "run"
    config = load_run_file(CONFIGS / "ct.yaml", [f"output={out}", "record_paths=true"])
    execute(config, cache=StageCache(session_cache))
    doc = json.loads((out / "run.json").read_text())
    assert doc["config"]["inputs"]["ct"] == str(config.inputs.ct) and str(out) in (out / "log.txt").read_text()


def test_redactor_replaces_paths_and_keeps_what_lies_inside_them(tmp_path: Path) -> None:
    import logging

    from pipeline.privacy import Redactor

    ct = tmp_path / "SMITH_J" / "ct"
    red = Redactor([(ct, "<inputs.ct>"), (tmp_path / "runs" / "SMITH_J", "<output>")])
    msg = f"{ct / 'IM0005.dcm'}: truncated; output {tmp_path / 'runs' / 'SMITH_J'}"
    assert red.text(msg) == "<inputs.ct>/IM0005.dcm: truncated; output <output>"
    assert red.doc({"a": [str(ct), 3, {"b": ct}]}) == {"a": ["<inputs.ct>", 3, {"b": "<inputs.ct>"}]}
    # a run file's cache folder is one of the paths withheld
    from pipeline.privacy import config_paths

    cache = str(tmp_path / "SMITH_J" / "cache")
    assert (cache, "<cache.dir>") in config_paths({"inputs": {}, "cache": {"dir": cache}})
    rec = logging.LogRecord("x", logging.ERROR, __file__, 1, "reading %s", (ct,), None)
    assert red.formatter("%(message)s").format(rec) == "reading <inputs.ct>"
    assert rec.getMessage() == f"reading {ct}"  # the console's handler still sees the path


def test_peak_memory_is_the_process_own_and_survives_a_reset() -> None:
    """``pipeline.memory``: a child started by a large process reports its own peak, not its parent's
    (``ru_maxrss`` survives ``execve``: a CT benchmark child read 2.29 GiB that way, its own being 1.23),
    and the process's peak holds across the runner's per-stage resets."""
    import subprocess
    import sys

    import numpy as np

    from pipeline.memory import peak_rss_mib, process_peak_rss_mib, reset_peak

    if not Path("/proc/self/status").exists():
        pytest.skip("VmHWM is Linux's; elsewhere the process-wide ru_maxrss is all there is")
    big = np.ones(400 * 2**20 // 8)  # 400 MiB, every page touched
    with_big = peak_rss_mib()
    code = "from pipeline.memory import peak_rss_mib; print(peak_rss_mib())"
    child = float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    assert child < with_big - 300, (child, with_big)  # a bare interpreter, not this process's 400+ MiB
    del big
    if reset_peak():  # /proc/self/clear_refs writable: the block's peak is measured from here
        assert peak_rss_mib() < with_big - 300
    # the kernel updates its high-water mark lazily (at unmaps): a reading may lag by a few pages
    assert process_peak_rss_mib() >= with_big - 2.0
