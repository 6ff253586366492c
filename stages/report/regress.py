"""Phantom regression (``headmodel regress``): a run file on synthetic phantoms, checked against their truth.

For each phantom preset (``sample_volumes.presets``) the phantom is generated once into
``OUT/phantoms/<preset>/`` (CT as DICOM, exact labels, ``truth/`` surfaces and landmarks; made again
only when its parameters or the generator's version change), the run file is run on it as a cohort
(``headmodel batch``: one process per phantom, ``OUT/runs/<preset>/``, every phantom run again, its
unchanged stages from the stage cache) with
``inputs.truth``, so that every run writes ``truth_errors.json`` (``stages/report/truth.py``), and its
figures are checked against the accuracy targets the test suite holds the CT route to
(``stages/tolerances.py``):

* **Dice** of every label the preset's targets name (``accuracy_targets``: issue 4's 0.98 soft tissue
  and 0.9 per bony part, and the documented exceptions: teeth on the bundled grid, ...), against the
  phantom's labels on the CT grid;
* **surface distance**, mean and 95th percentile per surface the phantom has, at most the target in
  voxels times the CT's voxel size (the geometric mean of its spacing): the tests' symmetric figure (the
  model's vertices to the exact surface, the field of view's caps left out, and the exact surface's
  vertices where the CT sees them to the model), of the run's final, landmark-adaptively decimated
  model (the tests decimate by curvature);
* **landmarks**: mean and largest error of the automatic landmarks (``LANDMARK_TARGETS``: issue 5's
  1.5 mm mean, 4 mm at most), over those the model has.

The targets are those of the bundled grid (1.6 × 1.6 × 2.0 mm, the default here); on another grid
(``phantom_overrides``, e.g. ``pixel_mm``) they are the same numbers, which its documented exceptions
may not fit. ``OUT/regress.json`` holds every check; :func:`regress` returns them.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from pipeline.errors import ConfigError, ConfigProblem

__all__ = ["DEFAULT_PRESETS", "Check", "checks_for", "ensure_phantom", "format_checks", "regress"]

log = logging.getLogger("headmodel.stages.report.regress")

#: a smooth head, the prognathic one the surgery issue plans on, and dental metal's streaks
DEFAULT_PRESETS = ("normal", "prognathic", "metal")

#: the run file used when none is given: the CT route with every stage's defaults
DEFAULT_RUN = {"output": "runs/regress", "route": "ct"}


@dataclass(frozen=True)
class Check:
    """One figure of one phantom against its limit (``value op limit`` holds when ``ok``)."""

    preset: str
    metric: str
    value: float | None
    op: str
    limit: float
    ok: bool
    note: str = ""


def ensure_phantom(preset: str, root: Path, overrides: dict[str, Any] | None = None) -> Path:
    """``root/<preset>``: the phantom with its truth, made (atomically) unless it is there and current."""
    from sample_volumes.phantom import GENERATOR_VERSION, make_phantom, write_phantom
    from sample_volumes.presets import preset_params

    params = preset_params(preset, **(overrides or {}))
    want = params.model_dump(mode="json")
    folder = root / preset
    meta = folder / "phantom.json"
    if meta.is_file() and (folder / "truth" / "skin.vtp").is_file():
        doc = json.loads(meta.read_text())
        if doc.get("generator_version") == GENERATOR_VERSION and doc.get("params") == want:
            return folder
    log.info("generating the '%s' phantom -> %s", preset, folder)
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{preset}-", dir=root))
    try:
        write_phantom(make_phantom(params), tmp, truth=True, modalities=False)
        if folder.exists():
            shutil.rmtree(folder)
        os.replace(tmp, folder)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return folder


def checks_for(preset: str, errors: dict[str, Any]) -> list[Check]:
    """The checks of one phantom's ``truth_errors.json`` document (see module docstring)."""
    from stages.tolerances import LANDMARK_TARGETS, accuracy_targets

    targets = accuracy_targets(preset)
    out: list[Check] = []

    def check(metric: str, value: float | None, op: str, limit: float, note: str = "") -> None:
        ok = value is not None and (value >= limit if op == ">=" else value <= limit)
        out.append(Check(preset, metric, None if value is None else round(float(value), 4), op, limit, ok, note))

    dice = errors.get("dice")
    for name, limit in targets["dice"].items():
        if dice is None:
            check(f"dice.{name}", None, ">=", float(limit), "no Dice: not a CT-route run on a phantom folder")
        else:
            check(f"dice.{name}", dice.get(name), ">=", float(limit), "" if name in dice else "label absent")
    voxel = errors.get("voxel_mm")
    voxel_mm = float(np.prod(voxel)) ** (1 / 3) if voxel else None
    surfaces = errors.get("surfaces", {})
    in_truth = set(errors.get("truth_surfaces", surfaces))
    for name, (mean_vox, p95_vox) in targets["surface"].items():
        if voxel_mm is None or name not in in_truth:
            continue  # the limits are in voxels of a CT grid; a part the phantom lacks (teeth, edentulous)
        got = surfaces.get(name) or {}
        note = "" if got else "surface absent"
        for stat, limit in (("mean", mean_vox), ("p95", p95_vox)):
            # the tests' figure (both ways) where the run has it, else the model's side alone
            key = f"symmetric_{stat}_mm" if f"symmetric_{stat}_mm" in got else f"{stat}_mm"
            check(f"surface.{name}.{key}", got.get(key), "<=", round(limit * voxel_mm, 4), note)
    lms = list(errors.get("landmarks", {}).values())
    note = f"{len(lms)} landmarks"
    check("landmarks.mean_mm", float(np.mean(lms)) if lms else None, "<=", LANDMARK_TARGETS.mean_mm, note)
    check("landmarks.max_mm", float(np.max(lms)) if lms else None, "<=", LANDMARK_TARGETS.max_mm, note)
    return out


def _no_path(override: str) -> str:
    """``KEY=VALUE`` with a value that names a file or folder replaced (paths name patients)."""
    key, _, value = override.partition("=")
    return f"{key}=<path>" if ("/" in value or "\\" in value or Path(value).exists()) else override


def regress(
    out: str | Path,
    run_file: str | Path | None = None,
    *,
    presets: Sequence[str] = DEFAULT_PRESETS,
    overrides: Sequence[str] = (),
    phantom_overrides: dict[str, Any] | None = None,
    jobs: int = 1,
) -> list[Check]:
    """Run ``run_file`` (default: the CT route's defaults) on each preset's phantom and check it.

    Parameters
    ----------
    out : folder for the phantoms, the runs, the cohort file and ``regress.json``.
    run_file : the run file to check (the CT route: ``route`` auto or ct); its ``inputs`` and ``output``
        are replaced per phantom.
    presets : phantom presets (``headmodel phantom --variant`` names).
    overrides : ``KEY=VALUE`` strings applied to every run, as ``--set``.
    phantom_overrides : phantom parameters for every preset, e.g. ``{"pixel_mm": 1.0}``.
    jobs : phantoms run at once.

    Returns
    -------
    list of :class:`Check`, in preset order; a failed run is one failing ``run`` check.

    Raises
    ------
    ConfigError : an unknown preset, a bad phantom parameter, an invalid run file or override, a run file
        for another route, or ``jobs`` < 1 (before any phantom is made).
    """
    from pipeline.batch import run_batch
    from pipeline.config import load_run_file
    from pipeline.runner import _write_json  # the atomic JSON write (temporary file, then rename)
    from sample_volumes.presets import PRESETS, preset_params

    unknown = [p for p in presets if p not in PRESETS]
    if unknown or not presets:
        raise ConfigError([ConfigProblem("--presets", f"unknown phantom presets: {', '.join(unknown) or '(none)'} "
                                                      f"(known: {', '.join(PRESETS)})")])  # fmt: skip
    if jobs < 1:
        raise ConfigError([ConfigProblem("--jobs", f"{jobs}: at least 1 phantom runs at a time")])
    for p in presets:  # bad phantom parameters before any phantom is made
        preset_params(p, **(phantom_overrides or {}))
    out = Path(out).resolve()
    if run_file is None:
        out.mkdir(parents=True, exist_ok=True)
        base = out / "base.yaml"
        base.write_text(yaml.safe_dump(DEFAULT_RUN))
    else:
        base = Path(run_file).resolve()
    route = load_run_file(base, list(overrides)).route  # invalid files and keys: a ConfigError, before anything
    if route not in ("auto", "ct"):
        raise ConfigError([ConfigProblem("route", f"'{route}': the regression runs the CT route on the phantoms' "
                                         "CT (set route: auto or ct, or leave it out)")], source=base)  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)  # (already there for the default run file)
    folders = {p: ensure_phantom(p, out / "phantoms", phantom_overrides) for p in presets}
    cohort = {
        "base": str(base),
        "output": "runs",
        "subjects": [
            {"id": p, "inputs": {"ct": str(f / "ct"), "truth": str(f / "truth")}, "set": list(overrides)}
            for p, f in folders.items()
        ],
        "executor": {"kind": "local", "jobs": int(jobs)},
    }
    cohort_file = out / "cohort.yaml"
    cohort_file.write_text(yaml.safe_dump(cohort, sort_keys=False))
    # every phantom runs again (its unchanged stages from the stage cache): a run done by older code is
    # not this code's answer
    rows = {r["subject"]: r for r in run_batch(cohort_file, resume=False)}
    checks: list[Check] = []
    for p in presets:
        row = rows[p]
        errors_file = out / "runs" / p / "truth_errors.json"
        if row["status"] != "ok" or not errors_file.is_file():
            msg = row.get("message") or "no truth_errors.json"
            checks.append(Check(p, "run", None, "==", 0.0, False, f"{row['status']}: {msg}"))
            continue
        checks.extend(checks_for(p, json.loads(errors_file.read_text())))
    _write_json(
        out / "regress.json",
        {
            "run_file": "<run file>" if run_file is not None else "the CT route's defaults",
            "presets": list(presets),
            "overrides": [_no_path(o) for o in overrides],
            "phantom_overrides": phantom_overrides or {},
            "passed": all(c.ok for c in checks),
            "checks": [asdict(c) for c in checks],
        },
    )
    return checks


def format_checks(checks: Sequence[Check]) -> str:
    """A plain-text table of the checks, failures marked."""
    lines = [f"{'':4} {'phantom':14} {'check':32} {'value':>9}    limit"]
    for c in checks:
        v = "-" if c.value is None else f"{c.value:.3f}"
        mark = "ok" if c.ok else "FAIL"
        lines.append(f"{mark:4} {c.preset:14} {c.metric:32} {v:>9} {c.op} {c.limit:g}{'  ' + c.note if c.note else ''}")
    n_bad = sum(not c.ok for c in checks)
    lines.append(f"{len(checks) - n_bad} of {len(checks)} checks passed" + (f", {n_bad} failed" if n_bad else ""))
    return "\n".join(lines)
