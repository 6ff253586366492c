"""Run-file validation: paths, unknown keys, all problems at once, overrides, schema."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pipeline.config import load_run_file, run_schema, validate_run_dict
from pipeline.errors import ConfigError
from tests.conftest import CONFIGS


def _write(tmp_path: Path, text: str, name: str = "run.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_bundled_config_is_valid_and_resolves_paths_against_the_file() -> None:
    cfg = load_run_file(CONFIGS / "ct.yaml")
    assert cfg.inputs.ct == (CONFIGS.parent / "sample_volumes" / "normal" / "ct").resolve()
    assert cfg.route == "auto"
    assert cfg.stages.decimate.target_faces == 40000


def test_set_overrides_any_key_and_cli_paths_are_relative_to_cwd(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    cfg = load_run_file(
        CONFIGS / "ct.yaml",
        ["inputs.ct=some/dir", "output=out/x", "stages.decimate.target_faces=1234", "route=ct", "cache.enabled=false"],
    )
    assert cfg.inputs.ct == tmp_path / "some" / "dir"
    assert cfg.output == tmp_path / "out" / "x"
    assert cfg.stages.decimate.target_faces == 1234
    assert cfg.route == "ct"
    assert cfg.cache.enabled is False


def test_all_problems_are_reported_at_once_with_paths(tmp_path: Path) -> None:
    p = _write(
        tmp_path,
        """
inputs:
  cephalogram: {lateral: a.png}
stages:
  decimate: {target_faces: 0, aggressiveness: 20}
  segment_ct: {bone_min_hu: abc}
  no_such_stage: {x: 1}
route: ctt
""",
    )
    with pytest.raises(ConfigError) as ei:
        load_run_file(p)
    problems = {pr.path: pr.message for pr in ei.value.problems}
    assert problems["stages.decimate.target_faces"] == "must be > 0"
    assert problems["stages.decimate.aggressiveness"] == "must be <= 10.0"
    assert "did you mean 'cephalograms'" in problems["inputs.cephalogram"]
    assert problems["stages.segment_ct.bone_min_hu"].startswith("must be an integer")
    assert problems["stages.no_such_stage"].startswith("unknown key")
    assert "route" in problems
    assert len(ei.value.problems) == 6
    text = ei.value.user_message()
    assert "stages.decimate.target_faces: must be > 0" in text and str(p) in text


def test_typo_in_a_key_is_named_with_a_suggestion(tmp_path: Path) -> None:
    p = _write(tmp_path, "inputs: {ct: x}\nstages:\n  decimate:\n    target_face: 10\n")
    with pytest.raises(ConfigError) as ei:
        load_run_file(p)
    (prob,) = ei.value.problems
    assert prob.path == "stages.decimate.target_face"
    assert "did you mean 'target_faces'" in prob.message


def test_yaml_syntax_error_names_the_line(tmp_path: Path) -> None:
    p = _write(tmp_path, "inputs:\n  ct: [unclosed\nroute: ct\n")
    with pytest.raises(ConfigError) as ei:
        load_run_file(p)
    assert "line" in ei.value.user_message()


def test_missing_run_file_and_non_mapping(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_run_file(tmp_path / "nope.yaml")
    with pytest.raises(ConfigError, match="mapping"):
        load_run_file(_write(tmp_path, "- a\n- b\n"))


def test_bad_override_syntax() -> None:
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        load_run_file(CONFIGS / "ct.yaml", ["stages.decimate.target_faces"])


def test_simulate_sections_are_validated_now() -> None:
    base = Path.cwd()
    cfg = validate_run_dict({"simulate": {"expression": "smile"}}, base_dir=base)
    assert cfg.simulate.expression.preset == "smile" and cfg.simulate.expression.fps == 30
    with pytest.raises(ConfigError) as ei:
        validate_run_dict({"simulate": {"expression": "grin"}}, base_dir=base)
    assert ei.value.problems[0].path.startswith("simulate.expression")
    with pytest.raises(ConfigError) as ei:
        validate_run_dict({"simulate": {"expression": {"contractions": {"zygomaticus_major_L": 1.5}}}}, base_dir=base)
    assert ei.value.problems[0].message == "must be <= 1.0"
    with pytest.raises(ConfigError, match="setback_mm or at least one"):
        validate_run_dict({"simulate": {"surgery": {"name": "x"}}}, base_dir=base)
    cfg = validate_run_dict(
        {"simulate": {"surgery": {"procedure": "mandibular_setback", "setback_mm": 6}}}, base_dir=base
    )
    assert cfg.simulate.surgery.setback_mm == 6


def test_override_into_shorthand_expression() -> None:
    cfg = validate_run_dict(
        {"simulate": {"expression": "smile"}}, base_dir=Path.cwd(), overrides=["simulate.expression.fps=10"]
    )
    assert cfg.simulate.expression.preset == "smile" and cfg.simulate.expression.fps == 10


def test_committed_schema_is_current() -> None:
    """configs/run.schema.json is what `headmodel schema` exports (regenerate with it)."""
    committed = json.loads((CONFIGS / "run.schema.json").read_text())
    assert committed == run_schema(), "run `headmodel schema -o configs/run.schema.json`"


def test_schema_lists_every_stage_and_forbids_extra_keys() -> None:
    schema = run_schema()
    assert schema["additionalProperties"] is False
    stages = schema["$defs"]["Stages"]["properties"]
    assert {"read_dicom", "segment_ct", "decimate"} <= set(stages)
