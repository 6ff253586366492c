"""report.html: content and privacy on a fake run folder, the real CT run's report, and how Chromium draws it."""

from __future__ import annotations

import base64
import csv
import json
import re
import shutil
import struct
import subprocess
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pipeline.report import write_report

CHROMIUM = "/usr/bin/chromium" if Path("/usr/bin/chromium").is_file() else shutil.which("chromium")
PATIENT = "DOE_JOHN"  # a patient's name in the input and output paths; must never reach the report


def _png(path: Path, width: int = 24, height: int = 16) -> bytes:
    """Write a small valid RGB PNG (a colour gradient) and return its bytes."""
    raw = b"".join(b"\x00" + b"".join(bytes((200, 20 + 9 * x, 10 * y)) for x in range(width)) for y in range(height))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    data = (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
        + chunk(b"IDAT", zlib.compress(raw))
        + chunk(b"IEND", b"")
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return data


def _write_csv(path: Path, header: list[str], rows: list[list[Any]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)


def _fake_run(root: Path) -> tuple[Path, dict[str, Any], bytes]:
    """A run folder as the photo route with a fallback would leave it, and its run document."""
    run = root / "run"
    png = _png(run / "renders" / "x.png")
    (run / "model").mkdir(parents=True)
    (run / "model" / "model.json").write_text(
        json.dumps(
            {
                "route": "photos",
                "accuracy_class": "low",
                "landmarks": {"G": {"position_mm": [0, -88, 32]}, "Prn": {"position_mm": [0, -110, -5]}},
                "muscles": [{"name": "frontalis_L"}, {"name": "frontalis_R"}, {"name": "orbicularis_oris"}],
                "missing": {"teeth": "photos show no teeth"},
            }
        )
    )
    _write_csv(
        run / "model" / "landmarks.csv",
        ["name", "x_mm", "y_mm", "z_mm"],
        [["G", "0.0000", "-88.1360", "32.0026"], ["Prn", "0.1000", "-110.2000", "-5.3000"]],
    )
    sim = run / "simulation" / "expression-smile"
    _png(sim / "before_after.png")
    for i in range(4):
        _png(sim / "png" / f"frame_{i:04d}.png")
    _write_csv(
        sim / "landmarks.csv",
        ["name", "frame", "x_mm", "y_mm", "z_mm"],
        [["Ch_L", i, f"{30.25 + i:.2f}", -80.0, -40.0] for i in range(4)],
    )
    surgery = run / "simulation" / "surgery-setback_6mm"
    _png(surgery / "profile_overlay.png")
    _write_csv(surgery / "landmarks.csv", ["name", "kind", "move_mm"], [["Pog_s", "soft", "5.1"]])
    (run / "simulation" / ".estimate-x.tmp-1234").mkdir()  # a staging folder: not a simulation

    frontal = f"/data/{PATIENT}/photos/front.jpg"
    profile = f"/data/{PATIENT}/photos/side.jpg"
    scan = f"/data/{PATIENT}/scan.ply"
    run_doc = {
        "headmodel_run": 1,
        "status": "ok",
        "wall_s": 12.345,
        "config": {
            "inputs": {"scan": scan, "photos": {"frontal": frontal, "profile": profile, "mask": None}},
            "output": f"/runs/{PATIENT}",
        },
        "plan": {
            "route": "photos",
            "route_title": "frontal + profile photos",
            "accuracy_class": "low",
            "inputs": {"scan": scan, "photo_frontal": frontal, "photo_profile": profile},
            "routes": [
                {
                    "route": "scan_ceph",
                    "needs": ["inputs.scan", "inputs.cephalograms.lateral"],
                    "missing": ["inputs.cephalograms.lateral"],
                    "status": "lacks input",
                    "reason": "",
                },
                {
                    "route": "photos",
                    "needs": ["inputs.photos.frontal", "inputs.photos.profile"],
                    "missing": [],
                    "status": "CHOSEN",
                    "reason": "",
                },
            ],
        },
        "fallback": [
            {
                "from_route": "scan_ceph",
                "to_route": "photos",
                "input": scan,
                "reason": f"{scan} has no faces <empty mesh>",
            }
        ],
        "stages": [
            {
                "stage": "read_photos",
                "backend": "",
                "cache": "miss",
                "wall_s": 0.1234,
                "peak_rss_mib": 120.5,
                "warnings": [f"{frontal}: no EXIF scale, using the ruler", "profile is dark"],
            },
            {
                "stage": "fit_photo_template",
                "backend": "rbf",
                "cache": "hit",
                "wall_s": 0.0012,
                "compute_wall_s": 3.5,
                "peak_rss_mib": 300.0,
                "warnings": ["profile is dark"],
            },
            {"stage": "render_model", "backend": "", "cache": "off", "wall_s": 1.5, "peak_rss_mib": 400.0},
        ],
    }
    return run, run_doc, png


def test_report_shows_route_stages_fallback_images_and_no_paths(tmp_path: Path) -> None:
    run, run_doc, png = _fake_run(tmp_path)
    path = write_report(run, run_doc)
    assert path == run / "report.html"
    text = path.read_text(encoding="utf-8")
    # written atomically: no temporary file left beside it
    assert sorted(p.name for p in run.iterdir() if p.is_file()) == ["report.html"]

    assert text.startswith("<!DOCTYPE html>")
    assert "photos" in text and "frontal + profile photos" in text and "low" in text
    assert 'class="chosen"' in text
    for stage in ("read_photos", "fit_photo_template", "render_model"):
        assert stage in text
    assert "rbf" in text and ">hit<" in text and ">miss<" in text and ">off<" in text
    assert "12.3 s" in text  # the run's total wall time
    # the fallback box with every key of its entries
    assert 'class="fallback"' in text
    for key in ("from_route", "to_route", "input", "reason", "scan_ceph"):
        assert key in text
    assert "&lt;empty mesh&gt;" in text and "<empty mesh>" not in text  # escaped
    # warnings: the union over stages, each once
    assert text.count("profile is dark") == 1
    assert "no EXIF scale" in text
    # renders embedded, decodable to the very PNG bytes, named by their file
    uris = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', text)
    assert base64.b64decode(uris[0]) == png
    assert "x.png" in text
    # model summary and landmarks
    assert "Missing from the model" in text and "photos show no teeth" in text
    assert "frontalis_L" in text and "-110.2000" in text and "<details>" in text
    # simulations: every folder, its PNGs, a frame sequence by its first and last frame, its CSV tables
    assert "expression-smile" in text and "surgery-setback_6mm" in text and ".estimate-x" not in text
    assert "before_after.png" in text and "profile_overlay.png" in text
    assert "png/frame_0000.png (first of 4 frames)" in text and "png/frame_0003.png (last of 4 frames)" in text
    assert "frame_0001.png" not in text
    assert "last frame (3) of 4" in text and "33.25" in text and "30.25" not in text
    assert "Pog_s" in text
    assert len(uris) == 1 + 1 + 2 + 1  # x.png, before_after, first and last frame, profile_overlay
    # self-contained and private
    assert "<script" not in text and "http://" not in text and "https://" not in text and "<link" not in text
    assert PATIENT not in text
    assert "/data/" not in text and "/runs/" not in text and str(tmp_path) not in text
    assert "&lt;inputs.scan&gt;" in text  # the path in the fallback and its reason, by its kind
    assert "&lt;inputs.photos.frontal&gt;: no EXIF scale" in text


def test_report_of_a_minimal_run_document(tmp_path: Path) -> None:
    """A run with no model, renders or simulations (e.g. an export-only plan) still gets a report."""
    text = write_report(tmp_path, {"status": "ok", "plan": {"route": "ct"}, "stages": []}).read_text()
    assert "ct" in text and "No stage ran" in text and "no model/model.json" in text
    assert 'class="fallback"' not in text and "data:image" not in text


def test_a_failing_report_does_not_cost_the_run(
    ct_run, session_cache: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every stage served from the warm shared cache (session_cache, from the CT run above), the sinks
    rerun without renders."""
    import pipeline.runner as runner
    from pipeline.config import load_run_file
    from tests.conftest import CONFIGS

    def broken(run_dir: Path, run_doc: dict[str, Any]) -> Path:
        raise OSError("disk full")

    monkeypatch.setattr(runner, "write_report", broken)
    out = tmp_path / "run"
    config = load_run_file(CONFIGS / "ct.yaml", [f"output={out}", "stages.render_model.enabled=false"])
    result = runner.execute(config, cache=runner.StageCache(session_cache))
    assert json.loads((out / "run.json").read_text())["status"] == "ok"
    assert (out / "model" / "model.json").is_file() and not (out / "report.html").exists()
    assert "report.html not written: disk full" in (out / "log.txt").read_text()
    assert "decimate" in result.cached_stages


def test_ct_run_has_a_report(ct_run) -> None:
    text = (ct_run.output / "report.html").read_text(encoding="utf-8")
    run_doc = json.loads((ct_run.output / "run.json").read_text())
    assert run_doc["plan"]["route"] == "ct" and "3D CT" in text and "CHOSEN" in text
    for rec in run_doc["stages"]:
        assert rec["stage"] in text
    pngs = sorted(p.name for p in (ct_run.output / "renders").glob("*.png"))
    assert pngs and text.count("data:image/png;base64,") == len(pngs)
    for name in pngs:
        assert name in text
    assert str(ct_run.output) not in text and "sample_volumes" not in text  # no input or output path


def _screenshot(report: Path, tmp_path: Path) -> np.ndarray:
    """Chromium's headless screenshot (1280 × 2000) of ``report`` as an (H, W, 3) array."""
    import SimpleITK as sitk

    shot = tmp_path / "shot.png"
    profile = tmp_path / "chromium-profile"
    profile.mkdir()
    cmd = [
        str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        f"--user-data-dir={profile}", f"--screenshot={shot}", "--window-size=1280,2000", report.as_uri(),
    ]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert shot.is_file(), f"chromium wrote no screenshot (exit {proc.returncode}):\n{proc.stderr[-2000:]}"
    img = sitk.GetArrayFromImage(sitk.ReadImage(str(shot)))
    return np.asarray(img, dtype=float)[..., :3]


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (.ci/run installs it)")
def test_chromium_draws_the_report(ct_run, tmp_path: Path) -> None:
    """The report opens from file:// with no server; the page is drawn, with its tables and the renders."""
    img = _screenshot(ct_run.output / "report.html", tmp_path)
    assert img.shape[:2] == (2000, 1280)
    assert img.std() > 10, "blank page"
    inked = float((img.min(axis=-1) < 235).mean())  # text, table lines, the renders
    assert inked > 0.03, inked
    # the renders: coloured (skin, bone) pixels, which neither the text nor the tables have
    coloured = float(((img.max(axis=-1) - img.min(axis=-1)) > 30).mean())
    assert coloured > 0.005, coloured


def _head_sphere(resolution: int):
    """A head-sized sphere (radius 80 mm, centred at the origin, LPS) as the skin, for the renders."""
    from vtkmodules.vtkFiltersSources import vtkSphereSource

    from pipeline.data import Mesh

    s = vtkSphereSource()
    s.SetRadius(80.0)
    s.SetThetaResolution(resolution)
    s.SetPhiResolution(resolution)
    s.Update()
    return Mesh.from_vtk(s.GetOutput(), "skin")


def test_a_colour_map_frames_what_moves_and_keeps_its_bar_apart(tmp_path: Path) -> None:
    """``render_scalar_map`` (the surgery's displacement map): a head-sized sphere and, below it and
    behind its front third (outside the face's framing at zoom 1.5: cut off without ``keep_mm``), a
    "chin" that alone has values. Every tile shows the chin's colours; the colour bar is in a strip
    of its own right of the tiles and holds both ends of the ramp."""
    from pipeline.data import Mesh
    from stages.report.render import render_scalar_map

    skull, chin = _head_sphere(60), _head_sphere(30)
    chin_mm = chin.vertices_mm * 0.25 + (0.0, 20.0, -125.0)  # r 20 mm, its centre 125 mm below
    head = Mesh(np.vstack([skull.vertices_mm, chin_mm]), np.vstack([skull.faces, chin.faces + skull.n_vertices]))
    values = np.r_[np.zeros(skull.n_vertices), np.full(chin.n_vertices, 10.0)]
    out = render_scalar_map(head, values, tmp_path / "map.png", views=("front", "left"), size_px=240)
    from PIL import Image

    img = np.asarray(Image.open(out).convert("RGB")).astype(int)
    assert img.shape == (240, 2 * 240 + 160, 3)
    red = (img[..., 0] > 200) & (img[..., 1] < 90) & (img[..., 2] < 90)
    blue = (img[..., 2] > 200) & (img[..., 0] < 90) & (img[..., 1] < 90)
    # the chin's colours (green to red: not blue, not white, not grey), darker where lit obliquely
    warm = (img[..., 2] < 110) & ((img[..., 0] > 120) | (img[..., 1] > 120))
    for i in range(2):
        assert warm[:, i * 240 : (i + 1) * 240].sum() > 300, f"tile {i}: the moving chin is out of the picture"
    strip = slice(480, 640)
    assert red[:, strip].any() and blue[:, strip].any()  # the ramp's two ends
    assert [p.name for p in tmp_path.iterdir()] == ["map.png"]  # written atomically, no temporary left


def test_expression_frames_keep_what_moves_in_the_picture(tmp_path: Path) -> None:
    """``render_frames`` frames the face at its zoom (1.6: eyes to mouth) and widens only as far as
    what moves needs: a head-sized sphere whose bottom cap drops 60 mm (a jaw opened far) stays
    whole in the last frame, with white below it; a still sphere keeps the face's zoom."""
    from PIL import Image

    from stages.report.render import render_frames

    head = _head_sphere(48)
    drop = head.vertices_mm.copy()
    drop[drop[:, 2] < -50.0, 2] -= 60.0

    def last_frame(frames: np.ndarray, name: str) -> np.ndarray:
        pngs = render_frames(head.faces, frames, tmp_path / name, view="front", size=(200, 200), gif=None)
        return np.asarray(Image.open(pngs[-1]).convert("L"), int)

    moved = last_frame(np.stack([head.vertices_mm, drop]), "moved")
    still = last_frame(np.stack([head.vertices_mm, head.vertices_mm]), "still")
    rows_with_skin = np.flatnonzero((moved < 250).any(axis=1))
    assert rows_with_skin.max() < 199, "the dropped cap is cut off at the bottom"
    assert (still < 250).any(axis=1).all(), "a still face keeps the face's zoom (the sphere fills the height)"
