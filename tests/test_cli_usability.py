"""The command line for a newcomer: one's own input with -i/-o, the report named last, progress that
shows a long stage is alive, stage summaries and defaults as they are, a registry loaded only when
needed."""

from __future__ import annotations

import io
import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline.cli import main
from tests.conftest import BUNDLED, CONFIGS


def test_i_and_o_give_the_main_input_and_the_output(
    tmp_path: Path, ct_run, session_cache: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """``-i`` replaces the main input of the route the run file takes, ``-o`` the output; the last line
    names the report."""
    import shutil

    monkeypatch.setenv("HEADMODEL_CACHE", str(session_cache))
    mine = shutil.copytree(BUNDLED / "ct", tmp_path / "my_ct")
    code = main(["run", str(CONFIGS / "ct.yaml"), "-i", str(mine), "-o", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 0, err
    doc = json.loads((tmp_path / "out" / "run.json").read_text())
    assert doc["config"]["inputs"]["ct"] == "<inputs.ct>" and doc["plan"]["route"] == "ct"
    assert err.strip().splitlines()[-1] == f"headmodel: open {tmp_path / 'out'}/report.html"
    # a surface scan given to a CT run file: refused, naming the route's main input and the fix
    (tmp_path / "face.ply").write_text("ply\n")
    code = main(["plan", str(CONFIGS / "ct.yaml"), "-i", str(tmp_path / "face.ply")])
    err = capsys.readouterr().err
    assert code == 2 and "inputs.ct" in err and "given by -i" in err and "--set inputs.<key>=PATH" in err


def test_plain_progress_says_a_long_stage_is_alive(monkeypatch: pytest.MonkeyPatch) -> None:
    """Piped (CI, nohup, tee), a stage longer than the heartbeat prints a line while it runs."""
    import pipeline.progress as progress

    monkeypatch.setattr(progress, "HEARTBEAT_S", 0.05)
    out = io.StringIO()
    p = progress.Progress("auto", stream=out)  # a StringIO is no terminal: plain lines
    assert p.mode == "plain"
    p.stage_start(2, 11, "segment_ct")
    time.sleep(0.3)
    p.stage_end(2, 11, "segment_ct", 0.3, cached=False)
    lines = out.getvalue().splitlines()
    assert any(ln.startswith("[2/11] segment_ct still running") for ln in lines[:-1]), lines
    assert lines[-1].startswith("[2/11] segment_ct") and "ok" in lines[-1]


def test_stages_lists_real_defaults_and_one_sentence_summaries(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["stages"]) == 0
    out = capsys.readouterr().out
    assert "PydanticUndefined" not in out and "module docstring" not in out
    # a default from a default_factory is shown as its value
    assert "stages.decimate.surface_target_faces = {'mandible': 20000" in out
    summaries = [ln.split(": ", 1)[1] for ln in out.splitlines() if ln and not ln.startswith(" ") and ": " in ln]
    assert len(summaries) >= 28 and all(s.endswith((".", ")")) for s in summaries), summaries


def test_a_helper_module_loads_without_the_stage_registry() -> None:
    """``import stages.model.landmarks`` (numpy only) does not import every stage module: the registry is
    loaded by ``load_stages`` when the engine first needs it, from ``BUILTIN_STAGE_MODULES``."""
    code = (
        "import sys, stages.model.landmarks\n"
        "heavy = ('stages.ct.segment', 'stages.simulate.surgery', 'vtk', 'SimpleITK')\n"
        "print([m for m in heavy if m in sys.modules])"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and p.stdout.strip() == "[]", p.stdout + p.stderr


def test_every_stage_module_is_listed_for_the_registry() -> None:
    """A module that declares a stage (``@stage(``) and is not in BUILTIN_STAGE_MODULES would never
    register: every such module is listed, and loading the list registers every stage they declare."""
    import re

    from pipeline.stage import BUILTIN_STAGE_MODULES, load_stages

    root = Path(__file__).resolve().parent.parent
    declaring = sorted(
        ".".join(p.relative_to(root).with_suffix("").parts)
        for p in (root / "stages").rglob("*.py")
        if re.search(r"^@stage\(", p.read_text(encoding="utf-8"), re.M)
    )
    assert declaring == sorted(BUILTIN_STAGE_MODULES)
    modules = {spec.func.__module__ for spec in load_stages().values()}
    assert modules == set(BUILTIN_STAGE_MODULES)


def test_algorithm_settings_are_stage_parameters() -> None:
    """The template fit's, the landmarks', the assembly's and the scan reader's settings are parameters:
    settable with --set (nested ones by their dotted key), recorded in the stage's parameters (the cache
    key and run.json), and no processing stage reads the acceptance targets."""
    import re

    from pipeline.config import load_run_file
    from pipeline.planner import make_plan
    from tests.conftest import ROOT

    sets = [
        "stages.fit_template.registration.trim_factor=3.0",
        "stages.locate_landmarks.transfer_only=[PNS]",
        "stages.assemble_model.max_snap_mm=1.0",
        "stages.read_scan.head_search.min_explained_fraction=0.4",
    ]
    cfg = load_run_file(CONFIGS / "ct.yaml", sets)
    assert cfg.stages.fit_template.registration.trim_factor == 3.0
    assert cfg.stages.locate_landmarks.transfer_only == ("PNS",)
    assert cfg.stages.read_scan.head_search.min_explained_fraction == 0.4
    step = next(s for s in make_plan(cfg).steps if s.stage == "fit_template")
    assert step.to_dict()["params"]["registration"]["trim_factor"] == 3.0  # what run.json and the cache key see
    readers = [
        p.relative_to(ROOT).as_posix()
        for p in (ROOT / "stages").rglob("*.py")
        if re.search(r"stages\.report\.targets", p.read_text(encoding="utf-8"))
    ]
    assert sorted(readers) == ["stages/report/regress.py", "stages/report/truth.py"]
