"""Atomic writes (pipeline.atomic): the destination is the old file or the new one, never a part."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from pipeline.atomic import atomic_path, write_json_atomic, write_text_atomic


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path: Path) -> None:
    dest = write_text_atomic(tmp_path / "run.json", '{"old": 1}')
    with pytest.raises(RuntimeError), atomic_path(dest) as tmp:
        tmp.write_text('{"new": ')  # half written, then the writer fails
        raise RuntimeError("disk full")
    assert dest.read_text() == '{"old": 1}'
    assert [p.name for p in tmp_path.iterdir()] == ["run.json"]


def test_a_completed_write_replaces_the_file_readably(tmp_path: Path) -> None:
    dest = tmp_path / "summary.json"
    dest.write_text("old")
    old = os.umask(0o002)  # a group-writable umask: the file follows it, not mkstemp's 0600
    try:
        write_json_atomic(dest, {"path": tmp_path, "n": 2})  # a Path is written as its str
    finally:
        os.umask(old)
    assert json.loads(dest.read_text()) == {"path": str(tmp_path), "n": 2}
    assert dest.stat().st_mode & 0o777 == 0o664
    assert [p.name for p in tmp_path.iterdir()] == ["summary.json"]


def test_the_temporary_keeps_the_suffix_for_writers_that_choose_by_it(tmp_path: Path) -> None:
    import SimpleITK as sitk

    with atomic_path(tmp_path / "labels.nrrd") as tmp:
        assert tmp.suffix == ".nrrd" and tmp.name.startswith(".") and tmp.parent == tmp_path
        sitk.WriteImage(sitk.Image(4, 4, 4, sitk.sitkUInt8), str(tmp))
    assert sitk.ReadImage(str(tmp_path / "labels.nrrd")).GetSize() == (4, 4, 4)


def test_csv_text_keeps_its_line_ends(tmp_path: Path) -> None:
    dest = write_text_atomic(tmp_path / "m.csv", "a,b\r\n1,2\r\n", newline="")
    assert dest.read_bytes() == b"a,b\r\n1,2\r\n"
