"""Cohorts: a batch of phantom variants through the CT route, locally and on Dask.

Six phantom variants (none is another's copy) on a coarse grid (3 mm voxels, one sample per voxel:
a CT run takes ~12 s) plus one corrupt subject (a DICOM folder whose only file is noise); renders
off. The local batch computes everything (its own empty stage cache). The Dask batch runs the same
cohort on a ``LocalCluster`` started for it; to keep the suite's time, two of its subjects are
recomputed on the Dask workers (``cache.enabled=false`` for them: their models must come out
byte-identical to the local ones) and four are served from the local batch's stage cache (their
rows and files are compared all the same). The kill and memory tests reuse that cache too.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.batch import run_batch
from stages.model.qc import lowered_class

pytestmark = pytest.mark.xdist_group("batch")

VARIANTS = ("normal", "prognathic", "retrognathic", "asymmetric", "scaled-up", "thick-soft-tissue")
VOLATILE = {"wall_s", "peak_rss_mib", "log", "skipped"}  # differ between runs by nature
RECOMPUTED = ("prognathic", "asymmetric")  # recomputed by the Dask batch (module docstring)
#: clinics name folders after patients: the subjects' inputs lie in one, whose name no written file may hold
PATIENT = "DOE_JOHN_0042"


@pytest.fixture(scope="module")
def cohort_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from sample_volumes.phantom import make_phantom, write_phantom
    from sample_volumes.presets import preset_params
    from stages.io.landmark_files import write_landmarks_csv

    root = tmp_path_factory.mktemp("cohort")
    for v in VARIANTS:
        ph = make_phantom(preset_params(v, pixel_mm=3.0, slice_mm=3.0, supersample=1))
        write_phantom(ph, root / PATIENT / v, nrrd=False, truth=False, modalities=False)
        (root / PATIENT / v / "truth").mkdir()
        write_landmarks_csv(ph.truth_landmarks(), root / PATIENT / v / "truth" / "landmarks.csv")
    (root / "broken").mkdir()
    (root / "broken" / "IM0001.dcm").write_bytes(np.random.default_rng(0).bytes(4096))
    # renders off and small meshes: the batch machinery is under test, not the meshes (CI time)
    base = {"render_model": {"enabled": False}, "export_meshes": {"formats": []},
            "decimate": {"target_faces": 8000, "surface_target_faces": {}}}  # fmt: skip
    (root / "base.yaml").write_text(yaml.safe_dump({"stages": base}))
    subjects = [{"id": v, "inputs": {"ct": f"{PATIENT}/{v}/ct", "truth": f"{PATIENT}/{v}/truth"}} for v in VARIANTS]
    subjects.append({"id": "broken", "inputs": {"ct": "broken"}})
    recompute = [{**s, "set": ["cache.enabled=false"]} if s["id"] in RECOMPUTED else s for s in subjects]
    for name, kind, subs in (("local", "local", subjects), ("dask", "dask", recompute)):
        doc = {"base": "base.yaml", "output": f"runs/{name}", "subjects": subs,
               "executor": {"kind": kind, "jobs": 2}}  # fmt: skip
        (root / f"{name}.yaml").write_text(yaml.safe_dump(doc))
    return root


@pytest.fixture(scope="module")
def shared_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("cache-batch")


def _model_hashes(run: Path) -> dict[str, str]:
    return {f.name: hashlib.sha256(f.read_bytes()).hexdigest() for f in sorted((run / "model").glob("*.vtp"))}


@pytest.fixture(scope="module")
def local_rows(cohort_dir: Path, shared_cache: Path) -> list[dict]:
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HEADMODEL_CACHE", str(shared_cache))
        return run_batch(cohort_dir / "local.yaml")


def test_local_batch_runs_every_subject_and_the_corrupt_one_fails_alone(local_rows, cohort_dir: Path) -> None:
    rows = {r["subject"]: r for r in local_rows}
    assert set(rows) == {*VARIANTS, "broken"}
    for v in VARIANTS:
        r = rows[v]
        assert r["status"] == "ok" and r["route"] == "ct", r
        # the class the model may claim: the route's, one step lower per failed check (at these 3 mm voxels
        # the jaw's joint spaces are thinner than a voxel, and a model that split the jaw wrong says so)
        failed = r["checks_failed"].split(";") if r["checks_failed"] else []
        assert r["checks"] in ("pass", "warn", "fail") and (r["checks"] == "fail") == bool(failed), r
        assert r["accuracy_class"] == lowered_class("high", len(failed)), r
        assert 1000 < r["skin_faces"] <= 8000 and r["landmarks"] >= 40 and r["peak_rss_mib"] > 100
        # against the phantom's truth: landmarks within a few voxels (3 mm voxels, coarse rules)
        assert 0.0 < r["truth_landmark_mean_mm"] < 6.0, r
        assert (cohort_dir / "runs" / "local" / v / "model" / "skin.vtp").is_file()
        # the subject's peak is its whole run's: at least every stage it computed (the runner resets the
        # high-water mark per stage, so the last stage's alone would be too low)
        run = json.loads((cohort_dir / "runs" / "local" / v / "run.json").read_text())
        computed = [s["peak_rss_mib"] for s in run["stages"] if s["cache"] != "hit"]
        assert not computed or r["peak_rss_mib"] >= max(computed) - 0.1, (r["peak_rss_mib"], computed)
    b = rows["broken"]
    assert b["status"] == "failed" and b["error_class"] == "InputError" and "DICOM" in b["message"]
    # the log relative to the cohort's output folder; no input path in the message (paths name patients)
    assert b["log"] == "broken.failed/log.txt" and (cohort_dir / "runs" / "local" / b["log"]).is_file()
    assert str(cohort_dir) not in b["message"] and "<inputs.ct>" in b["message"], b["message"]
    summary = json.loads((cohort_dir / "runs" / "local" / "summary.json").read_text())
    assert [r["subject"] for r in summary["subjects"]] == [*VARIANTS, "broken"] and not summary["pending"]
    csv_rows = (cohort_dir / "runs" / "local" / "summary.csv").read_text().splitlines()
    assert csv_rows[0].startswith("subject,status,skipped,route") and len(csv_rows) == 8


def test_no_file_the_batch_wrote_holds_an_input_path(local_rows, cohort_dir: Path, shared_cache: Path) -> None:
    """Every file under the cohort's output (hidden ones: the subjects' state) and in the stage cache is
    free of the patient-named folder and of any absolute path of the test's (the inputs' parents)."""
    needles = [PATIENT.encode(), str(cohort_dir).encode()]
    written = [f for root in (cohort_dir / "runs" / "local", shared_cache) for f in root.rglob("*") if f.is_file()]
    assert any(f.name.endswith(".done.json") for f in written)  # the hidden state is among them
    for f in written:
        data = f.read_bytes()
        assert not any(n in data for n in needles), f


def test_dask_batch_gives_the_same_models_and_rows(local_rows, cohort_dir: Path, shared_cache, monkeypatch) -> None:
    monkeypatch.setenv("HEADMODEL_CACHE", str(shared_cache))
    dask_rows = run_batch(cohort_dir / "dask.yaml")
    runs = {r["subject"]: json.loads((cohort_dir / "runs" / "dask" / r["subject"] / "run.json").read_text())
            for r in dask_rows if r["status"] == "ok"}  # fmt: skip
    for v in VARIANTS:  # the two recomputed on the Dask workers, the others from the cache
        hits = {s["cache"] for s in runs[v]["stages"] if s["stage"] == "fit_template"}
        assert hits == ({"off"} if v in RECOMPUTED else {"hit"}), (v, hits)
    for a, b in zip(local_rows, dask_rows, strict=True):
        assert {k: v for k, v in a.items() if k not in VOLATILE} == {k: v for k, v in b.items() if k not in VOLATILE}
    for v in VARIANTS:
        assert _model_hashes(cohort_dir / "runs" / "local" / v) == _model_hashes(cohort_dir / "runs" / "dask" / v)


def test_a_rerun_skips_what_is_complete_and_current(local_rows, cohort_dir: Path, shared_cache, monkeypatch) -> None:
    monkeypatch.setenv("HEADMODEL_CACHE", str(shared_cache))
    t = {v: (cohort_dir / "runs" / "local" / v / "run.json").stat().st_mtime_ns for v in VARIANTS}
    rows = {r["subject"]: r for r in run_batch(cohort_dir / "local.yaml")}
    assert all(rows[v]["skipped"] and rows[v]["status"] == "ok" for v in VARIANTS)
    assert not rows["broken"]["skipped"] and rows["broken"]["status"] == "failed"  # failures are redone
    assert t == {v: (cohort_dir / "runs" / "local" / v / "run.json").stat().st_mtime_ns for v in VARIANTS}


def test_a_killed_worker_loses_only_its_subject_and_a_rerun_completes(
    local_rows, cohort_dir: Path, tmp_path: Path, shared_cache, monkeypatch
) -> None:
    subjects = [{"id": v, "inputs": {"ct": str(cohort_dir / PATIENT / v / "ct")}} for v in VARIANTS[:3]]
    doc = {"base": str(cohort_dir / "base.yaml"), "output": str(tmp_path / "runs"), "subjects": subjects,
           "executor": {"kind": "local", "jobs": 1}}  # fmt: skip
    (tmp_path / "kill.yaml").write_text(yaml.safe_dump(doc))
    monkeypatch.setenv("HEADMODEL_CACHE", str(shared_cache))  # the local batch's: the runs are short
    env = dict(os.environ)
    batch = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "batch", str(tmp_path / "kill.yaml")], env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)  # fmt: skip
    victim = VARIANTS[1]
    pid = None
    deadline = time.time() + 300
    while pid is None and time.time() < deadline:  # the second subject's worker, once it runs
        for d in Path("/proc").iterdir():
            if d.name.isdigit():
                try:
                    cmd = (d / "cmdline").read_bytes().split(b"\0")
                except OSError:
                    continue
                if b"pipeline.batch" in cmd and victim.encode() in cmd and b"worker" in cmd:
                    pid = int(d.name)
        time.sleep(0.2)
    assert pid is not None, "the second subject never started"
    time.sleep(0.5)  # mid-run (served from the cache, a run takes ~3 s)
    os.kill(pid, signal.SIGKILL)
    _, err = batch.communicate(timeout=600)
    assert batch.returncode == 4, err  # one subject failed
    rows = {r["subject"]: r for r in json.loads((tmp_path / "runs" / "summary.json").read_text())["subjects"]}
    assert rows[victim]["status"] == "killed" and "signal 9" in rows[victim]["message"]
    assert rows[VARIANTS[0]]["status"] == rows[VARIANTS[2]]["status"] == "ok"
    # the re-run redoes the killed subject only
    rows2 = {r["subject"]: r for r in run_batch(tmp_path / "kill.yaml")}
    assert rows2[victim]["status"] == "ok" and not rows2[victim]["skipped"]
    assert rows2[VARIANTS[0]]["skipped"] and rows2[VARIANTS[2]]["skipped"]


def test_memory_budget_bounds_the_subjects_at_once(local_rows, cohort_dir: Path, tmp_path: Path, shared_cache,
                                                   monkeypatch) -> None:  # fmt: skip
    """With a budget that fits one subject's estimate, two jobs still run one subject at a time."""
    import pipeline.batch as batch

    subjects = [{"id": v, "inputs": {"ct": str(cohort_dir / PATIENT / v / "ct")}} for v in VARIANTS[:2]]
    doc = {"base": str(cohort_dir / "base.yaml"), "output": str(tmp_path / "runs"), "subjects": subjects,
           "executor": {"kind": "local", "jobs": 2, "memory_gb": 1.0}}  # fmt: skip
    (tmp_path / "mem.yaml").write_text(yaml.safe_dump(doc))
    started: list[tuple[float, int]] = []
    real = batch._LocalLauncher.start

    def start(self, spec, row_path):
        started.append((time.time(), len([p for p in procs if p.poll() is None])))
        p = real(self, spec, row_path)
        procs.append(p)
        return p

    procs: list = []
    monkeypatch.setattr(batch._LocalLauncher, "start", start)
    monkeypatch.setenv("HEADMODEL_CACHE", str(shared_cache))
    rows = run_batch(tmp_path / "mem.yaml")
    assert [r["status"] for r in rows] == ["ok", "ok"]
    assert [n for _t, n in started] == [0, 0], started  # the second started when the first had finished


def test_the_example_cohort_and_bad_cohorts(tmp_path: Path) -> None:
    """configs/cohort.yaml resolves (its subjects, overrides and fingerprints); bad files say what is wrong."""
    from pipeline.batch import load_cohort, subject_specs
    from pipeline.errors import ConfigError
    from tests.conftest import CONFIGS

    cohort, folder = load_cohort(CONFIGS / "cohort.yaml")
    cohort = cohort.model_copy(update={"output": tmp_path / "runs"})  # not into the repository
    specs = subject_specs(cohort, folder)
    assert [s.id for s in specs] == ["phantom", "phantom-coarse"]
    assert specs[0].fingerprint != specs[1].fingerprint  # same CT, different settings
    coarse = specs[1].config
    assert coarse["stages"]["decimate"]["target_faces"] == 10000 and coarse["output"].endswith("phantom-coarse")
    assert not (tmp_path / "runs" / ".subjects").exists()  # resolved run files are not written: paths name patients
    for doc, needle in (
        ({"base": "x.yaml", "output": "o", "subjects": [{"id": "a"}, {"id": "a"}]}, "duplicate subject ids: a"),
        ({"base": "x.yaml", "output": "o", "subjects": [{"id": "../etc"}]}, "subjects.0.id"),
        ({"output": "o"}, "base"),
    ):
        (tmp_path / "bad.yaml").write_text(yaml.safe_dump(doc))
        with pytest.raises(ConfigError) as ei:
            load_cohort(tmp_path / "bad.yaml")
        assert needle in ei.value.user_message(), ei.value.user_message()


def test_a_folder_pattern_makes_one_subject_per_sub_folder(tmp_path: Path) -> None:
    """``pattern``: each sub-folder of ``root`` is a subject's DICOM folder, named by the folder; an explicit
    subject of the same id keeps its own entry; hidden folders and files are not subjects."""
    from pipeline.batch import load_cohort, subject_specs
    from tests.conftest import BUNDLED, CONFIGS

    for name in ("p1", "p2", ".hidden"):
        (tmp_path / "dicoms" / name).mkdir(parents=True)
        for f in sorted((BUNDLED / "ct").iterdir())[:3]:
            (tmp_path / "dicoms" / name / f.name).write_bytes(f.read_bytes())
    (tmp_path / "dicoms" / "notes.txt").write_text("not a subject")
    p2 = {"id": "p2", "inputs": {"ct": "dicoms/p2"}, "set": ["stages.decimate.target_faces=5000"]}
    doc = {"base": str(CONFIGS / "ct.yaml"), "output": "runs", "pattern": {"root": "dicoms", "input": "ct"},
           "subjects": [p2]}  # fmt: skip
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(doc))
    specs = {s.id: s for s in subject_specs(*load_cohort(tmp_path / "c.yaml"))}
    assert sorted(specs) == ["p1", "p2"]
    assert specs["p1"].config["inputs"]["ct"] == str((tmp_path / "dicoms" / "p1").resolve())
    assert specs["p2"].config["stages"]["decimate"]["target_faces"] == 5000


def _named_dicoms(folder: Path, name: str, pid: str, n: int = 3) -> Path:
    """``n`` of the bundled phantom's slices with a patient name and ID in their headers."""
    import pydicom

    from tests.conftest import BUNDLED

    folder.mkdir(parents=True)
    for f in sorted((BUNDLED / "ct").iterdir())[:n]:
        ds = pydicom.dcmread(f)
        ds.PatientName, ds.PatientID = name, pid
        ds.save_as(folder / f.name)
    return folder


def test_subject_ids_holding_the_patients_name_or_id_are_refused(tmp_path: Path) -> None:
    """A folder pattern over folders named after patients (``DOE_JOHN``) would put the names in the run
    folders and the summary: refused, naming the subject and the fix; ``pattern.ids: hashed`` runs them
    under pseudonyms with no trace of the name in the plan; an explicit id holding the patient ID is
    refused too; a folder name that is no id at all (a space) is a clear error, not a traceback."""
    from pipeline.batch import load_cohort, subject_specs
    from pipeline.errors import ConfigError
    from tests.conftest import CONFIGS

    _named_dicoms(tmp_path / "dicoms" / "DOE_JOHN", "Doe^John", "QX-771")
    _named_dicoms(tmp_path / "dicoms" / "case7", "Roe^Jane", "QX-772")
    doc = {"base": str(CONFIGS / "ct.yaml"), "output": "runs", "pattern": {"root": "dicoms", "input": "ct"}}
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError) as ei:
        subject_specs(*load_cohort(tmp_path / "c.yaml"))
    msg = ei.value.user_message()
    assert "subjects.DOE_JOHN" in msg and "patient's name" in msg and "pattern.ids: hashed" in msg, msg
    assert "case7" not in msg  # only the subject that names its patient
    doc["pattern"]["ids"] = "hashed"
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(doc))
    specs = subject_specs(*load_cohort(tmp_path / "c.yaml"))
    assert len(specs) == 2 and all(s.id.startswith("s-") and len(s.id) == 12 for s in specs)
    assert not any("DOE" in s.id.upper() or "DOE" in s.output.name.upper() for s in specs)
    explicit = {**doc, "pattern": None, "subjects": [{"id": "qx771", "inputs": {"ct": "dicoms/DOE_JOHN"}}]}
    (tmp_path / "e.yaml").write_text(yaml.safe_dump(explicit))
    with pytest.raises(ConfigError) as ei:
        subject_specs(*load_cohort(tmp_path / "e.yaml"))
    assert "patient's ID" in ei.value.user_message()
    (tmp_path / "dicoms" / "DOE_JOHN").rename(tmp_path / "dicoms" / "Doe John")
    doc["pattern"]["ids"] = "folder"
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError) as ei:
        subject_specs(*load_cohort(tmp_path / "c.yaml"))
    assert "'Doe John' is not a subject id" in ei.value.user_message()


def test_subjects_at_once_share_the_cores_for_every_thread_pool(monkeypatch) -> None:
    """Each of ``jobs`` subjects gets ``cores // jobs`` threads in our loops, VTK's SMP filters and BLAS
    (OpenBLAS's spinning threads make two FEM solves at once 2.5-3.5x slower), at least one."""
    import os

    from pipeline.batch import _thread_env

    monkeypatch.setattr(os, "cpu_count", lambda: 8)
    env = _thread_env(2)
    assert set(env) == {"HEADMODEL_THREADS", "VTK_SMP_MAX_THREADS", "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS",
                        "MKL_NUM_THREADS"}  # fmt: skip
    assert set(env.values()) == {"4"} and set(_thread_env(16).values()) == {"1"}


def test_a_subject_made_by_another_version_of_a_stage_runs_again(tmp_path: Path) -> None:
    """Resume skips a complete subject only when its run.json records the stage (and backend) versions
    installed now (the stage cache's key besides parameters and inputs, which the fingerprint holds)
    and a plan that made every artefact the plan for its run file makes now (a stage added to a route)."""
    from pipeline.batch import SubjectSpec, _done
    from pipeline.config import validate_run_dict
    from pipeline.planner import make_plan
    from pipeline.stage import load_stages

    reg = load_stages()
    out, state = tmp_path / "s1", tmp_path / ".subjects" / "s1"
    out.mkdir()
    state.parent.mkdir()
    bundled = Path(__file__).resolve().parent.parent / "sample_volumes" / "normal" / "ct"
    config = {"inputs": {"ct": str(bundled)}, "output": str(out)}
    plan = make_plan(validate_run_dict(config, base_dir=tmp_path)).to_dict()
    dec, vtk_version = reg["decimate"], reg["decimate"].backend("vtk").version()
    steps = [
        {"stage": "read_dicom", "version": reg["read_dicom"].version, "backend": None, "backend_version": ""},
        {"stage": "decimate", "version": dec.version, "backend": "vtk", "backend_version": vtk_version},
    ]
    spec = SubjectSpec("s1", config, out, "f0", 700.0, state)
    spec.state_file(".done.json").write_text(json.dumps({"fingerprint": "f0", "row": {"subject": "s1"}}))

    def done_with(record: list[dict], status: str = "ok", made: dict = plan) -> tuple[dict | None, list[str]]:
        (out / "run.json").write_text(json.dumps({"status": status, "stages": record, "plan": made}))
        said: list[str] = []
        return _done(spec, said.append), said

    assert done_with(steps) == ({"subject": "s1", "skipped": True}, [])
    row, said = done_with([{**steps[0], "version": "0"}, steps[1]])
    assert row is None and f"read_dicom version 0 -> {reg['read_dicom'].version}" in said[0]
    row, said = done_with([steps[0], {**steps[1], "backend_version": "0.0.1"}])
    assert row is None and "decimate's backend vtk 0.0.1 ->" in said[0]
    row, said = done_with([*steps, {"stage": "no_such_stage", "version": "1"}])
    assert row is None and "no_such_stage no longer exists" in said[0]
    assert done_with(steps, status="failed")[0] is None
    # a route given a new stage since (its last step missing from the recorded plan): the outputs are short
    shorter = {**plan, "steps": plan["steps"][:-1]}
    row, said = done_with(steps, made=shorter)
    last = plan["steps"][-1]["outputs"][0]
    assert row is None and "the plan now also makes" in said[0] and last in said[0], said
    row, said = done_with(steps, made={**plan, "route": "photos"})
    assert row is None and "route photos -> ct" in said[0]
    assert done_with(steps, made={})[0] is None  # no plan record: not known to be current
    assert _done(SubjectSpec("s1", config, out, "f1", 700.0, state)) is None  # another configuration or input
