"""Shared fixtures: an isolated stage cache, the bundled phantom, real data."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"
BUNDLED = ROOT / "sample_volumes" / "normal"
REAL_DATA = Path(os.environ.get("HEADMODEL_REAL_DATA", ROOT.parent / "shared" / "real_data"))


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Every test gets its own stage cache unless it asks for the shared one."""
    d = tmp_path_factory.mktemp("cache")
    monkeypatch.setenv("HEADMODEL_CACHE", str(d))
    return d


@pytest.fixture(scope="session")
def session_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("session-cache")


@pytest.fixture(scope="session")
def ct_run(tmp_path_factory: pytest.TempPathFactory, session_cache: Path):
    """One run of configs/ct.yaml on the bundled phantom, shared by read-only tests."""
    from pipeline.config import load_run_file
    from pipeline.runner import StageCache, execute

    out = tmp_path_factory.mktemp("runs") / "ct"
    config = load_run_file(CONFIGS / "ct.yaml", [f"output={out}"])
    result = execute(config, cache=StageCache(session_cache))
    return result


@pytest.fixture
def real_data() -> Path:
    if not REAL_DATA.is_dir():
        pytest.skip(f"real data folder {REAL_DATA} is absent")
    return REAL_DATA


def copy_tree(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst
