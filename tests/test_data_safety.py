"""Data safety under faults and mistakes: nothing a user owns is deleted, nothing corrupt is served,
every failure is one clear message with its exit code.

Each test is one mistake or fault a user meets (a mistyped cache variable, a note left in a run
folder, a damaged cache, a read-only disk, a killed run, two runs at once, ...), checked through the
command line (``pipeline.cli.main``, in this process unless the test needs a real signal).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk
import yaml

from pipeline.cli import main
from pipeline.data import InputPath
from tests.conftest import BUNDLED, CONFIGS


def _run_cli(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    """``headmodel ARGS`` in this process: (exit code, stdout + stderr)."""
    code = main(list(args))
    out = capsys.readouterr()
    text = out.out + out.err
    assert "Traceback" not in text, text
    return code, text


def _ct(out: Path, *sets: str) -> list[str]:
    return ["run", str(CONFIGS / "ct.yaml"), "--set", f"output={out}", *(a for s in sets for a in ("--set", s))]


#: for runs that compute every stage (no usable cache): the model without its renders and exports
LIGHT = ("stages.render_model.enabled=false", "stages.export_meshes.formats=[]")


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@contextlib.contextmanager
def read_only_folder(path: Path) -> Iterator[Path]:
    """A folder nobody can write in: a read-only tmpfs where this process may mount one (root, as CI
    runs), else a folder without write permission (which root would ignore)."""
    path.mkdir(parents=True)
    if os.geteuid() != 0:
        path.chmod(0o555)
        try:
            yield path
        finally:
            path.chmod(0o755)
        return
    if shutil.which("mount") is None:
        pytest.skip("no mount(8) to make a read-only file system for root")
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(path)], capture_output=True)
    if p.returncode != 0:
        pytest.skip(f"cannot mount a read-only tmpfs here: {p.stderr.decode().strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", str(path)], check=False)


# ------------------------------------------------------------------------------------ the cache


def test_cache_clear_refuses_a_folder_that_is_not_a_cache(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """HEADMODEL_CACHE mistyped onto a patient's folder, or --dir given any folder: nothing is deleted,
    exit 2, the folder named; a run does not use it as its cache."""
    patient = tmp_path / "DOE_JOHN"
    (patient / "CT").mkdir(parents=True)
    (patient / "CT" / "IM0001.dcm").write_bytes(b"\0" * 2048)
    (patient / "notes.txt").write_text("the patient's")
    before = _snapshot(patient)
    monkeypatch.setenv("HEADMODEL_CACHE", str(patient))
    code, text = _run_cli(capsys, "cache", "clear")
    assert code == 2 and str(patient) in text and "not a headmodel stage cache" in text and "CACHEDIR.TAG" in text
    assert _snapshot(patient) == before
    code, text = _run_cli(capsys, "cache", "clear", "--dir", str(patient / "CT"))
    assert code == 2 and _snapshot(patient) == before
    # a run does not use such a folder as its cache either (a warning), and writes nothing into it
    from pipeline.cache import StageCache

    unused = StageCache(patient)
    unused.open()
    assert not unused.enabled and "is not a headmodel cache" in (unused.disabled_because or "")
    assert _snapshot(patient) == before


def test_cache_clear_empties_a_cache_of_its_entries_only(
    tmp_path: Path, ct_run, session_cache: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A cache made by a run carries the marker; clear removes its entries and leaves a stranger's file."""
    cache = tmp_path / "cache"
    _ct_cache_copy(ct_run, session_cache, cache)
    assert (cache / "CACHEDIR.TAG").read_text().startswith("Signature: 8a477f597d28d172")
    (cache / "someone_elses.txt").write_text("keep me")
    code, text = _run_cli(capsys, "cache", "clear", "--dir", str(cache))
    assert code == 0 and "cleared" in text and "someone_elses.txt" in text
    assert sorted(p.name for p in cache.iterdir()) == ["CACHEDIR.TAG", "someone_elses.txt"]


def _ct_cache_copy(ct_run, session_cache: Path, dest: Path) -> dict[str, Path]:
    """The entries the shared CT run (conftest's ct_run) used, copied into a cache of their own: stage ->
    entry folder."""
    dest.mkdir()
    shutil.copy2(session_cache / "CACHEDIR.TAG", dest / "CACHEDIR.TAG")
    entries = {}
    for rec in ct_run.provenance:
        src = session_cache / rec["stage"] / rec["key"]
        if src.is_dir():
            entries[rec["stage"]] = shutil.copytree(src, dest / rec["stage"] / rec["key"])
    return entries


def test_a_damaged_cache_entry_is_dropped_and_recomputed(
    tmp_path: Path, ct_run, session_cache: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """5,000 bytes of a cached label image overwritten (same size), a cached mesh truncated, another's
    file deleted: each is a warning naming the stage, the stage runs again, the model is right (its
    labels are the table's), and run.json records the recomputed results."""
    cache = tmp_path / "cache"
    entries = _ct_cache_copy(ct_run, session_cache, cache)
    labels = entries["segment_ct"] / "labels" / "image.mha"
    raw = bytearray(labels.read_bytes())
    raw[-6000:-1000] = b"\x63" * 5000  # label 99, which does not exist
    labels.write_bytes(bytes(raw))
    mesh = next((entries["smooth_surfaces"]).rglob("mesh.npz"))
    mesh.write_bytes(mesh.read_bytes()[:1000])
    next(entries["fit_template"].rglob("*.npz")).unlink()
    monkeypatch.setenv("HEADMODEL_CACHE", str(cache))
    out = tmp_path / "run"
    code, text = _run_cli(capsys, *_ct(out))
    assert code == 0, text
    for stage in ("segment_ct", "smooth_surfaces", "fit_template"):
        assert f"the cached result of stage {stage} is damaged" in text, text
    doc = json.loads((out / "run.json").read_text())
    rec = {s["stage"]: s for s in doc["stages"]}
    for stage in ("segment_ct", "smooth_surfaces", "fit_template"):
        assert rec[stage]["cache"] == "miss" and any("damaged" in w for w in rec[stage]["warnings"]), rec[stage]
    assert rec["read_dicom"]["cache"] == "hit"
    # recomputed, the results are the shared CT run's: the labels exactly (integers); the meshes to the
    # last bits of the floating point (the template fit's sums follow BLAS's thread count, which other
    # tests of this worker may have set otherwise: 1e-6 mm is far below any figure the model reports)
    first = {s["stage"]: s for s in json.loads((ct_run.output / "run.json").read_text())["stages"]}
    assert rec["segment_ct"]["outputs"] == first["segment_ct"]["outputs"]
    from stages.io.meshes import read_mesh

    for name in ("skin.vtp", "skull_mandible.vtp", "skull_cranium.vtp"):
        mine, theirs = read_mesh(out / "model" / name), read_mesh(ct_run.output / "model" / name)
        np.testing.assert_array_equal(mine.faces, theirs.faces)
        np.testing.assert_allclose(mine.vertices_mm, theirs.vertices_mm, rtol=0, atol=1e-6)
    lab = sitk.GetArrayFromImage(sitk.ReadImage(str(out / "model" / "labels.nrrd")))
    assert 99 not in lab  # the overwritten bytes reached no output
    np.testing.assert_array_equal(
        lab, sitk.GetArrayFromImage(sitk.ReadImage(str(ct_run.output / "model" / "labels.nrrd")))
    )
    # the damaged entries were replaced by good ones: a third run is served whole from the cache
    code, text = _run_cli(capsys, *_ct(tmp_path / "run3"))
    assert code == 0 and "is damaged" not in text, text


# ------------------------------------------------------------------------------- the run folder


def test_a_rerun_never_deletes_what_the_user_added_to_the_run_folder(
    tmp_path: Path, ct_run, session_cache: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("HEADMODEL_CACHE", str(session_cache))
    out = tmp_path / "ct"
    assert _run_cli(capsys, *_ct(out), "-q")[0] == 0
    manifest = json.loads((out / "run.json").read_text())["files"]
    assert "model/skin.vtp" in manifest and "run.json" not in manifest
    (out / "my_notes.txt").write_text("to remember")
    (out / "Scene" / "Data").mkdir(parents=True)
    (out / "Scene" / "scene.mrml").write_text("<MRML/>")
    before = _snapshot(out)
    code, text = _run_cli(capsys, *_ct(out), "-q")
    assert code == 2, text
    assert "my_notes.txt" in text and "Scene/" in text and "Move them out" in text and "another output" in text
    assert _snapshot(out) == before
    # a file the run wrote and the user changed is the user's now
    shutil.rmtree(out / "Scene")
    (out / "my_notes.txt").unlink()
    (out / "model" / "landmarks.csv").write_text("name,x_mm,y_mm,z_mm\nN,1,2,3\n")
    code, text = _run_cli(capsys, *_ct(out), "-q")
    assert code == 2 and "model/landmarks.csv (changed)" in text
    assert (out / "model" / "landmarks.csv").read_text().startswith("name,x_mm")
    # a run folder holding only what its run wrote is replaced
    (out / "model" / "landmarks.csv").write_bytes(before["model/landmarks.csv"])
    assert _run_cli(capsys, *_ct(out), "-q")[0] == 0


def test_an_output_that_cannot_be_written_is_one_clear_line(
    tmp_path: Path, ct_run, session_cache: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("HEADMODEL_CACHE", str(session_cache))
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    for output, needle in (
        (a_file / "sub", f"{a_file} is a file, not a folder"),
        (Path("/"), "root of the file system"),
        (a_file, "the output path is a file"),
    ):
        code, text = _run_cli(capsys, *_ct(output), "-q")
        assert code == 2 and needle in text and "Internal error" not in text, text
    with read_only_folder(tmp_path / "ro") as ro:
        code, text = _run_cli(capsys, *_ct(ro / "run"), "-q")
        assert code == 2 and f"{ro}" in text and ("read-only" in text or "permission denied" in text), text
        assert len(text.strip().splitlines()) == 1
        # a cache there is a warning, and the run goes on without it (and says so in run.json)
        monkeypatch.setenv("HEADMODEL_CACHE", str(ro / "cache"))
        code, text = _run_cli(capsys, *_ct(tmp_path / "run", *LIGHT))
        assert code == 0 and "is not used: it cannot be written" in text, text
        doc = json.loads((tmp_path / "run" / "run.json").read_text())
        assert doc["cache_dir"] is None and any("is not used" in w for w in doc["warnings"])


def test_two_runs_into_one_output_the_second_refuses_at_once(
    tmp_path: Path, ct_run, session_cache: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from pipeline.folders import FolderLock

    monkeypatch.setenv("HEADMODEL_CACHE", str(session_cache))
    out = tmp_path / "ct"
    with FolderLock(out):  # a run in progress holds the output's lock
        t0 = time.perf_counter()
        code, text = _run_cli(capsys, *_ct(out), "-q")
        assert code == 2 and "another headmodel run is writing" in text and f"process {os.getpid()}" in text
        assert time.perf_counter() - t0 < 10 and not out.exists()
    assert _run_cli(capsys, *_ct(out), "-q")[0] == 0  # released: the next run goes
    assert not (tmp_path / ".ct.lock").exists()


def test_run_folders_follow_the_umask(
    tmp_path: Path, ct_run, session_cache: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("HEADMODEL_CACHE", str(session_cache))
    old = os.umask(0o002)
    try:
        assert _run_cli(capsys, *_ct(tmp_path / "ct"), "-q")[0] == 0
    finally:
        os.umask(old)
    out = tmp_path / "ct"
    for folder in (out, out / "model", out / "renders"):
        assert folder.stat().st_mode & 0o777 == 0o775, folder
    for f in (out / "run.json", out / "model" / "skin.vtp", out / "model" / "model.json"):
        assert f.stat().st_mode & 0o777 == 0o664, f


def _start_cli(args: list[str], env: dict[str, str]) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "pipeline.cli", *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP], ids=["SIGTERM", "SIGHUP"])
def test_a_terminated_run_cleans_up_like_ctrl_c(tmp_path: Path, sig: signal.Signals) -> None:
    """``timeout`` or a closed terminal: the run's temporaries are removed, the exit code is 128 + the
    signal's, the failure is recorded; a staging folder left by a killed process is removed by the next
    run, one of a living process is not."""
    env = {**os.environ, "HEADMODEL_CACHE": str(tmp_path / "cache")}
    out = tmp_path / "ct"
    proc = _start_cli([*_ct(out)], env)
    assert proc.stderr is not None
    for line in proc.stderr:  # a stage is running: the signal arrives mid-run
        if "[2/" in line or "segment_ct" in line:
            break
    proc.send_signal(sig)
    _stdout, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + sig, err
    assert "Traceback" not in err and f"interrupted ({sig.name})" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache", "ct.failed"]
    assert json.loads((tmp_path / "ct.failed" / "run.json").read_text())["status"] == "interrupted"
    # staging folders: one of a process that has gone, one of this (living) process
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = tmp_path / f".ct.tmp-{dead.stdout.strip()}-abc123"
    alive = tmp_path / f".ct.tmp-{os.getpid()}-def456"
    for d in (stale, alive):
        d.mkdir()
        (d / "log.txt").write_text("left")
    from pipeline.folders import remove_stale_staging

    assert remove_stale_staging(tmp_path, "ct") == [stale.name]
    assert alive.is_dir() and not stale.exists()


# ------------------------------------------------------------------------------- the run file


def test_a_key_given_twice_is_refused_with_both_lines(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "run.yaml"
    f.write_text(
        f"inputs:\n  ct: {BUNDLED / 'ct'}\nstages:\n  decimate:\n    target_faces: 1000\n"
        "  export_meshes:\n    formats: [stl]\n  decimate:\n    target_faces: 2000\n"
    )
    for cmd in ("validate", "run"):
        code, text = _run_cli(capsys, cmd, str(f))
        assert code == 2 and "'decimate' is given twice" in text and "lines 4 and 8" in text, text


def test_validate_reads_the_inputs_as_run_does(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A lateral cephalogram without its pixel spacing: `validate` says what `run` says, and is not valid."""
    from PIL import Image

    Image.fromarray(np.full((320, 300), 20000, np.uint16)).save(tmp_path / "lateral.png")
    (tmp_path / "lateral.csv").write_text("name,x_px,y_px\nS,100,100\nN,200,90\nOr,180,120\nPo,60,125\n")
    doc = {"inputs": {"cephalograms": {"lateral": "lateral.png", "lateral_landmarks": "lateral.csv"}}, "output": "o"}
    (tmp_path / "run.yaml").write_text(yaml.safe_dump(doc))
    code, checked = _run_cli(capsys, "validate", str(tmp_path / "run.yaml"))
    assert code == 2 and "pixel spacing is unknown" in checked and "valid." not in checked
    code, ran = _run_cli(capsys, "run", str(tmp_path / "run.yaml"), "-q")
    assert code == 2 and checked.strip().splitlines()[-1] in ran
    assert not (tmp_path / "o").exists()  # validate wrote nothing
    code, text = _run_cli(capsys, "validate", str(CONFIGS / "ct.yaml"))
    assert code == 0 and "valid." in text and "read_dicom" in text


def test_a_stage_block_the_route_never_runs_is_a_warning(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from pipeline.config import validate_run_dict
    from pipeline.planner import make_plan

    for name in ("f.png", "p.png", "f.csv"):
        (tmp_path / name).write_bytes(b"")
    photos = {"frontal": "f.png", "profile": "p.png", "frontal_points": "f.csv"}
    stages = {"decimate": {"target_faces": 5000}, "read_profile_photo": {"facing": "left"}}
    doc = {"inputs": {"photos": photos}, "output": "o", "stages": stages}
    cfg = validate_run_dict(doc, base_dir=tmp_path)
    plan = make_plan(cfg)
    (msg,) = plan.unused_stage_blocks(cfg)
    assert msg.startswith("stages.decimate is set, but no route these inputs allow runs stage decimate")
    assert "read_profile_photo" in msg  # the route's stages are listed
    (tmp_path / "run.yaml").write_text(yaml.safe_dump(doc))
    code, text = _run_cli(capsys, "plan", str(tmp_path / "run.yaml"))
    assert code == 0 and "Warning: stages.decimate is set" in text
    # a block for a stage of a route the run could fall back to is no warning
    doc["inputs"]["ct"] = str(BUNDLED / "ct")
    cfg = validate_run_dict(doc, base_dir=tmp_path)
    assert make_plan(cfg).unused_stage_blocks(cfg) == []


def test_a_bad_set_key_names_set_as_its_source(capsys: pytest.CaptureFixture[str]) -> None:
    code, text = _run_cli(capsys, "validate", str(CONFIGS / "ct.yaml"), "--set", "stages.decimat.target_faces=1")
    assert code == 2 and "--set stages.decimat.target_faces=1" in text and "did you mean 'decimate'" in text
    assert "invalid in" not in text  # not blamed on the run file
    code, text = _run_cli(capsys, "validate", str(CONFIGS / "ct.yaml"), "--set", "nonsense")
    assert code == 2 and "--set nonsense" in text


def test_a_given_target_faces_applies_to_every_part() -> None:
    """``target_faces`` given alone wins over the small parts' built-in targets; named parts win over it."""
    from stages.ct.decimate import PART_TARGET_FACES, DecimateParams

    assert DecimateParams().target_for("mandible") == PART_TARGET_FACES["mandible"] == 20000
    assert DecimateParams().target_for("skin") == 40000
    given = DecimateParams(target_faces=1_000_000_000)
    assert {given.target_for(p) for p in ("skin", "cranium", "mandible", "maxilla", "teeth_upper")} == {1_000_000_000}
    both = DecimateParams(target_faces=9000, surface_target_faces={"mandible": 15000})
    assert both.target_for("mandible") == 15000 and both.target_for("maxilla") == 9000
    # the resolved targets are the parameters (the cache key and run.json record them)
    assert given.model_dump()["surface_target_faces"] == {}


def test_phantom_into_a_non_empty_folder_is_refused_at_once(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import sample_volumes.phantom as phantom

    def never(*_a, **_k):
        raise AssertionError("the phantom was generated before the destination was checked")

    monkeypatch.setattr(phantom, "make_phantom", never)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "thesis.docx").write_text("precious")
    code, text = _run_cli(capsys, "phantom", str(tmp_path / "mine"))
    assert code == 2 and "not a phantom folder" in text
    assert (tmp_path / "mine" / "thesis.docx").read_text() == "precious"


def test_the_failed_run_report_says_what_failed_where_and_what_ran(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "ct"
    bad.mkdir()
    (bad / "IM0001.dcm").write_bytes((BUNDLED / "ct" / "slice_0000.dcm").read_bytes()[:3000])
    out = tmp_path / "run"
    code, text = _run_cli(capsys, *_ct(out, f"inputs.ct={bad}"), "-q")
    assert code == 2 and "none is a readable DICOM image" in text
    doc = json.loads((tmp_path / "run.failed" / "run.json").read_text())
    assert doc["error"]["stage"] == "read_dicom" and doc["error"]["kind"] == "an input is unusable"
    assert [(s["stage"], s["cache"]) for s in doc["stages"]] == [("read_dicom", "failed")]
    report = (tmp_path / "run.failed" / "report.html").read_text()
    assert "This run failed in stage <b>read_dicom</b>" in report and "Stages that ran before it: none" in report
    assert "InputError: Input error" not in report and "No stage ran" not in report and ">CHOSEN<" not in report
    assert "chosen; the run failed in stage read_dicom" in report
    assert "none is a readable DICOM image" in report and str(bad) not in report
    assert InputPath(bad, "ct").files() == [bad / "IM0001.dcm"]  # the input untouched


# ---------------------------------------------------------------------------------- privacy

#: a patient's name, as clinics name folders and files: no file any route writes may hold it
PATIENT = "DOE_JOHN_0042"


@pytest.mark.xdist_group("fuzz")  # the fuzz suite's inputs (a coarse phantom's films, photos, scan) are made once there
def test_no_route_writes_an_input_path_anywhere(tmp_path: Path, fuzz_root: Path) -> None:
    """The films, photos and scan of a coarse phantom (the fuzz suite's good inputs) in a patient-named
    folder, in files named after the patient; every route but the CT's (whose own test writes
    identifiers into the DICOM headers too) runs on a fresh cache of its own. Nothing in the run
    folders, their hidden files and the cache holds the name, or any absolute path of the inputs."""
    from pipeline.config import validate_run_dict
    from pipeline.runner import StageCache, execute

    data = tmp_path / PATIENT
    bases = fuzz_root / "bases"
    for sub in ("ceph", "photos", "scan"):
        shutil.copytree(bases / sub, data / sub)
    photo_stages = yaml.safe_load((bases / "run_photos.yaml").read_text())["stages"]
    for f in [p for p in data.rglob("*") if p.is_file()]:
        f.rename(f.with_name(f"{PATIENT}_{f.name}"))  # the files named after the patient too
    named = {f.name.split("_", 3)[-1]: str(f) for f in data.rglob(f"{PATIENT}_*")}
    cephs = {"lateral": named["lateral.png"], "lateral_landmarks": named["lateral_landmarks.csv"],
             "lateral_geometry": named["lateral.json"], "pa": named["pa.png"],
             "pa_landmarks": named["pa_landmarks.csv"], "pa_geometry": named["pa.json"]}  # fmt: skip
    photos = {"frontal": named["frontal.png"], "frontal_points": named["frontal_points.csv"],
              "profile": named["profile.png"]}  # fmt: skip
    routes = {
        "scan_ceph": {"scan": named["scan.ply"], "cephalograms": cephs},
        "ceph_photo": {"cephalograms": cephs, "photos": {k: photos[k] for k in ("frontal", "frontal_points")}},
        "scan": {"scan": named["scan.ply"]},
        "photos": {"photos": photos},
    }
    before = _snapshot(data)
    cache = tmp_path / "cache"
    for route, inputs in routes.items():
        doc = {"inputs": inputs, "output": str(tmp_path / "runs" / route), "stages": photo_stages}
        result = execute(validate_run_dict(doc, base_dir=tmp_path), cache=StageCache(cache))
        assert result.plan.route.name == route
    assert _snapshot(data) == before
    needles = [PATIENT.encode(), str(data).encode(), str(tmp_path).encode()]
    written = [f for root in (tmp_path / "runs", cache) for f in root.rglob("*") if f.is_file()]
    assert len(written) > 100
    leaks = sorted(
        {f"{f.relative_to(tmp_path)}: {n.decode()}" for f in written for n in needles if n in f.read_bytes()}
    )
    assert not leaks, leaks
