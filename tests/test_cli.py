"""The command line: exit codes, one-paragraph errors (no tracebacks), JSON output."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import BUNDLED, CONFIGS


def hm(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    return subprocess.run(
        [sys.executable, "-m", "pipeline.cli", *args], capture_output=True, text=True, cwd=cwd, env=env, timeout=600
    )


def _no_traceback(p: subprocess.CompletedProcess[str]) -> None:
    assert "Traceback" not in p.stderr and "Traceback" not in p.stdout, p.stderr


def test_plan_names_the_ct_route() -> None:
    p = hm("plan", str(CONFIGS / "ct.yaml"))
    assert p.returncode == 0, p.stderr
    assert "Route: ct" in p.stdout and "CHOSEN" in p.stdout


def test_plan_without_inputs_exits_3_with_the_table(tmp_path: Path) -> None:
    f = tmp_path / "empty.yaml"
    f.write_text("output: out\n")
    p = hm("plan", str(f))
    assert p.returncode == 3
    _no_traceback(p)
    for r in ("ct", "scan_ceph", "ceph_photo", "scan", "photos"):
        assert r in p.stderr


def test_validate_typo_exits_2_naming_the_key(tmp_path: Path) -> None:
    f = tmp_path / "typo.yaml"
    f.write_text("inputs: {ct: x}\nstages: {decimate: {target_face: 3}}\n")
    p = hm("validate", str(f))
    assert p.returncode == 2
    _no_traceback(p)
    assert "stages.decimate.target_face" in p.stderr and "target_faces" in p.stderr
    assert hm("validate", str(CONFIGS / "ct.yaml")).returncode == 0


@pytest.mark.parametrize("case", ["empty", "not_dicom", "missing", "file"])
def test_bad_ct_input_exits_2_with_a_clear_message(tmp_path: Path, case: str) -> None:
    target = tmp_path / "ct"
    if case == "empty":
        target.mkdir()
    elif case == "not_dicom":
        target.mkdir()
        (target / "notes.txt").write_text("not an image")
        (target / "scan.dcm").write_bytes(b"\x00" * 300)
    elif case == "file":
        target.write_text("x")
    p = hm("run", str(CONFIGS / "ct.yaml"), "--set", f"inputs.ct={target}", "--set", f"output={tmp_path / 'out'}", "-q")
    assert p.returncode == 2, (p.returncode, p.stderr)
    _no_traceback(p)
    assert str(target) in p.stderr
    assert {
        "empty": "is empty",
        "not_dicom": "none is a readable DICOM image",
        "missing": "does not exist",
        "file": "not this kind of file",
    }[case] in p.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.real_data
def test_ge_tilted_series_is_refused_in_strict_mode_and_read_otherwise(tmp_path: Path, real_data: Path) -> None:
    ge = real_data / "ge_tilted_head_ct"
    p = hm(
        "run", str(CONFIGS / "ct.yaml"), "--set", f"inputs.ct={ge}", "--set", f"output={tmp_path / 'out'}",
        "--set", "stages.read_dicom.irregular=refuse", "-q",
    )  # fmt: skip
    assert p.returncode == 2
    _no_traceback(p)
    assert "gantry is tilted" in p.stderr and "18.5" in p.stderr
    assert "spacing is uneven" in p.stderr and "7.00 mm" in p.stderr


def test_run_json_mode_prints_json_lines(tmp_path: Path, ct_run, session_cache: Path, monkeypatch) -> None:
    # on the shared stage cache (session_cache), which ct_run filled: the stages are served from it (the events and the
    # model folder are the same; the stages' work has its own tests)
    monkeypatch.setenv("HEADMODEL_CACHE", str(session_cache))
    p = hm("run", str(CONFIGS / "ct.yaml"), "--set", f"output={tmp_path / 'out'}", "--json")
    assert p.returncode == 0, p.stderr
    events = [json.loads(line) for line in p.stdout.splitlines()]
    kinds = [e["event"] for e in events]
    assert kinds[0] == "planned" and kinds[-1] == "result"
    assert kinds.count("stage_end") == events[0]["steps"] == kinds.count("stage_start")
    assert events[-1]["route"] == "ct"
    # the complete model folder: meshes, muscles, landmarks, index, renders
    model = tmp_path / "out" / "model"
    for f in ("skin.vtp", "skull_mandible.vtp", "muscles.vtp", "landmarks.mrk.json", "landmarks.csv", "model.json"):
        assert (model / f).is_file(), f
    index = json.loads((model / "model.json").read_text())
    assert len(index["landmarks"]) == 55 and len(index["muscles"]) == 29 and not index["missing"]
    assert (tmp_path / "out" / "renders" / "model.png").is_file()


def test_schema_and_stages_commands(tmp_path: Path) -> None:
    p = hm("schema", "-o", str(tmp_path / "s.json"))
    assert p.returncode == 0
    assert json.loads((tmp_path / "s.json").read_text())["title"] == "headmodel run file"
    p = hm("stages")
    assert p.returncode == 0 and "stages.decimate.target_faces" in p.stdout


def test_internal_errors_are_one_paragraph_too(tmp_path: Path) -> None:
    # a run file whose output is an existing *file* is an input error, not a crash
    f = tmp_path / "out"
    f.write_text("x")
    p = hm("run", str(CONFIGS / "ct.yaml"), "--set", f"output={f}", "-q")
    assert p.returncode == 2
    _no_traceback(p)
    assert BUNDLED.exists()
