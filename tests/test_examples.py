"""The example scripts in docs/examples run as a user runs them, one after another on the bundled CT:
a model stage by stage, a smile on it, a setback on it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from tests.conftest import BUNDLED, ROOT

EXAMPLES = ROOT / "docs" / "examples"


def _run(script: str, *args: str) -> str:
    p = subprocess.run([sys.executable, str(EXAMPLES / script), *args], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    return p.stdout


def test_the_examples_build_a_model_smile_and_set_the_jaw_back(tmp_path: Path) -> None:
    # a coarse model (6 000 faces per surface): the physics of the next two runs in seconds
    out = _run("ct_to_model.py", str(BUNDLED / "ct"), str(tmp_path / "ct"), "--faces", "6000")
    assert "55 landmarks, 29 muscles" in out
    index = json.loads((tmp_path / "ct" / "model" / "model.json").read_text())
    assert index["route"] == "ct" and not index["missing"]
    out = _run("smile.py", str(tmp_path / "ct" / "model"), str(tmp_path / "smile"), "--duration", "0.5", "--fps", "10")
    left, right = (float(v) for v in out.split("moved ")[1].split(" mm")[0].split(" / "))
    assert 2.0 < left < 20.0 and 2.0 < right < 20.0  # a smile moves the mouth's corners by millimetres
    assert (tmp_path / "smile" / "simulation" / "expression-smile" / "frames.pvd").is_file()
    out = _run("setback.py", str(tmp_path / "ct" / "model"), str(tmp_path / "setback"), "--mm", "5")
    moved = {ln.split()[0]: float(ln.split()[2]) for ln in out.splitlines() if " moved " in ln}
    assert abs(moved["Pog"] - 5.0) < 0.05  # the bony chin goes with the distal segment
    assert 2.0 < moved["Pog'"] <= 5.5 and 1.0 < moved["Li"] <= 5.5  # the soft tissue follows, less or as much
    assert (tmp_path / "setback" / "simulation" / "surgery-setback" / "postop_skin.vtp").is_file()
