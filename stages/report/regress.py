"""Phantom regression (``headmodel regress``): a run file on synthetic phantoms, checked against their truth.

For each phantom preset (``sample_volumes.presets``) the phantom is generated once into
``OUT/phantoms/<preset>/`` (CT as DICOM, exact labels, ``truth/`` surfaces and landmarks; made again
only when its parameters or the generator's version change), the run file is run on it as a cohort
(``headmodel batch``: one process per phantom, ``OUT/runs/<preset>/``, every phantom run again, its
unchanged stages from the stage cache) with
``inputs.truth``, so that every run writes ``truth_errors.json`` (``stages/report/truth.py``), and its
figures are checked against the accuracy targets the test suite holds the CT route to
(``stages/report/targets.py``):

* **Dice** of every label the preset's targets name (``accuracy_targets``: 0.98 soft tissue and 0.9
  per bony part, and the documented exceptions: teeth on the bundled grid, ...), against the
  phantom's labels on the CT grid;
* **surface distance**, mean and 95th percentile per surface the phantom has, at most the target in
  voxels times the CT's voxel size (the geometric mean of its spacing): the tests' symmetric figure (the
  model's vertices to the exact surface, the field of view's caps left out, and the exact surface's
  vertices where the CT sees them to the model), of the run's final, landmark-adaptively decimated
  model (the tests decimate by curvature);
* **landmarks**: mean and largest error of the automatic landmarks (``LANDMARK_TARGETS``: 1.5 mm
  mean, 4 mm at most), over those the model has.

The targets are those of the bundled grid (1.6 × 1.6 × 2.0 mm, the default here); on another grid
(``phantom_overrides``, e.g. ``pixel_mm``) they are the same numbers, which its documented exceptions
may not fit.

The other routes (the run file's ``route``, or ``--route``: ``ceph_photo``, ``photos``, ``scan_ceph``,
``scan``) run on the same phantoms' simulated films, photos and scan (made with the phantom, with its
own run files: ``ROUTE_RUN_FILES``; their inputs, and the photo route's camera distances, are each
phantom's), compared in each model's own frame (``truth_to_model_frame``) above
``CEPH.compare_above_z_mm`` of the head frame, and checked against the targets their tests hold
(:func:`route_targets`: skin and pooled skull for the films, skin and per-part skull for photos,
placement and landmarks for the scan). ``OUT/regress.json`` holds every
check; :func:`regress` returns them.
"""

from __future__ import annotations

import json
import logging
import tempfile
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from pipeline.data import SKULL_PART_NAMES
from pipeline.errors import ConfigError, ConfigProblem
from pipeline.planner import ROUTES as PLANNED_ROUTES

__all__ = [
    "DEFAULT_PRESETS",
    "DEFAULT_PRESETS_OTHER_ROUTES",
    "ROUTES",
    "Check",
    "checks_for",
    "ensure_phantom",
    "format_checks",
    "regress",
    "route_targets",
]

log = logging.getLogger("headmodel.stages.report.regress")

#: a smooth head, the prognathic one the surgery simulation plans on, and dental metal's streaks
DEFAULT_PRESETS = ("normal", "prognathic", "metal")

#: the run file used when none is given: the CT route with every stage's defaults
DEFAULT_RUN = {"output": "runs/regress", "route": "ct"}

#: presets for the routes from films, photos or a scan: the template's own head and one that is not it
#: (the CT presets' scanner artefacts — metal, table, noise, slices — do not reach them)
DEFAULT_PRESETS_OTHER_ROUTES = ("normal", "prognathic")

#: the phantom's own run file per route (``headmodel phantom`` writes them), whose inputs (and the photo
#: route's camera scales) each phantom's run takes
ROUTE_RUN_FILES = {"ceph_photo": "run_xray.yaml", "photos": "run_photos.yaml", "scan_ceph": "run_scan.yaml",
                   "scan": "run_scan.yaml"}  # fmt: skip
ROUTES = tuple(r.name for r in PLANNED_ROUTES)  # the planner's routes, each regressed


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


def ensure_phantom(preset: str, root: Path, overrides: dict[str, Any] | None = None, modalities: bool = False) -> Path:
    """``root/<preset>``: the phantom with its truth, made (atomically) unless it is there and current;
    ``modalities``: also its cephalograms, photos and scan (and their run files), for the other routes."""
    from sample_volumes.phantom import GENERATOR_VERSION, check_phantom_destination, make_phantom, write_phantom
    from sample_volumes.presets import preset_params

    params = preset_params(preset, **(overrides or {}))
    want = params.model_dump(mode="json")
    folder = root / preset
    meta = folder / "phantom.json"
    have = meta.is_file() and (folder / "truth" / "skin.vtp").is_file()
    if have and (not modalities or (folder / ROUTE_RUN_FILES["photos"]).is_file()):
        doc = json.loads(meta.read_text())
        if doc.get("generator_version") == GENERATOR_VERSION and doc.get("params") == want:
            return folder
    check_phantom_destination(folder)  # refused before the work, not after
    log.info("generating the '%s' phantom -> %s", preset, folder)
    write_phantom(make_phantom(params), folder, truth=True, modalities=modalities)  # built beside, swapped in
    return folder


def route_targets(route: str) -> list[tuple[str, float]]:
    """The surface targets (``truth_errors.json`` key, limit in mm) of a route other than the CT's, as
    its tests hold it on a phantom that is not the template (``stages/report/targets.py``)."""
    from stages.report.targets import CEPH, PHOTO, SCAN

    parts = SKULL_PART_NAMES
    if route == "ceph_photo":  # skin and the pooled skull mean <= 2, p95 <= 5; the mandible as its own part
        return [("skin.symmetric_mean_mm", CEPH.surface_mean_mm), ("skin.symmetric_p95_mm", CEPH.surface_p95_mm),
                ("skull_pooled.symmetric_mean_mm", CEPH.surface_mean_mm),
                ("skull_pooled.symmetric_p95_mm", CEPH.surface_p95_mm),
                ("mandible.symmetric_mean_mm", CEPH.surface_mean_mm)]  # fmt: skip
    if route == "photos":  # skin mean <= 2.5, each skull part's mean <= 4
        return [("skin.symmetric_mean_mm", PHOTO.skin_mean_mm)] + [
            (f"{p}.symmetric_mean_mm", PHOTO.skull_mean_mm) for p in parts
        ]
    if route == "scan_ceph":  # skin and skull placed within 2 mm (mean), the mandible too
        return [("skin.symmetric_mean_mm", SCAN.skull_placement_mm),
                ("skull_pooled.symmetric_mean_mm", SCAN.skull_placement_mm),
                ("mandible.symmetric_mean_mm", SCAN.skull_placement_mm)]  # fmt: skip
    if route == "scan":  # without films: the skull by soft-tissue depths, the photo route's bound
        return [("skin.symmetric_mean_mm", SCAN.skull_placement_mm),
                ("skull_pooled.symmetric_mean_mm", PHOTO.skull_mean_mm)]  # fmt: skip
    raise ValueError(f"no targets for route {route!r}")


def checks_for(preset: str, errors: dict[str, Any], route: str = "ct") -> list[Check]:
    """The checks of one phantom's ``truth_errors.json`` document for a route (see module docstring)."""
    from stages.report.targets import LANDMARK_TARGETS, SCAN, accuracy_targets

    out: list[Check] = []

    def check(metric: str, value: float | None, op: str, limit: float, note: str = "") -> None:
        ok = value is not None and (value >= limit if op == ">=" else value <= limit)
        out.append(Check(preset, metric, None if value is None else round(float(value), 4), op, limit, ok, note))

    if route != "ct":
        in_truth = set(errors.get("truth_surfaces", []))
        for key, limit in route_targets(route):
            name, stat = key.split(".")
            if name in ("skin", "skull_pooled") or name in in_truth:  # no teeth in an edentulous head
                got = errors.get("skull_pooled", {}) if name == "skull_pooled" else errors["surfaces"].get(name, {})
                check(f"surface.{key}", got.get(stat), "<=", limit, "" if got else "surface absent")
        if route == "scan_ceph":
            lms = list(errors.get("landmarks", {}).values())
            mean = float(np.mean(lms)) if lms else None
            check("landmarks.mean_mm", mean, "<=", SCAN.landmark_mean_mm, f"{len(lms)} landmarks")
        return out
    targets = accuracy_targets(preset)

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


#: the marked points an annotator's noise goes on (``annotator_noise``): input key, kind, seed
MARKED_INPUTS = (("cephalograms.lateral_landmarks", "ceph", 11), ("cephalograms.pa_landmarks", "ceph", 12),
                 ("photos.frontal_points", "photo", 13))  # fmt: skip


def _route_inputs(route: str, folder: Path, annotator_noise: bool = False) -> tuple[dict[str, Any], list[str]]:
    """A phantom's inputs for ``route`` (absolute paths) and the per-phantom settings its own run file
    makes (the photo route's camera distances), as ``KEY=VALUE`` overrides. With ``annotator_noise``
    the marked points (``MARKED_INPUTS``) are copies with an annotator's error
    (``ANNOTATOR_SIGMA_PX``, fixed seeds: the same copies every time) in ``folder/noisy_marks/``; the
    phantom's exact files are left as they are."""
    from pipeline.batch import _absolute  # the cohort's own: input paths (nested) made absolute
    from sample_volumes.phantom import ANNOTATOR_SIGMA_PX, jitter_marks

    if route == "ct":
        return {"ct": str(folder / "ct")}, []
    doc = yaml.safe_load((folder / ROUTE_RUN_FILES[route]).read_text())
    inputs = _absolute(doc["inputs"], folder)
    if route == "scan":  # the scan alone: its skull by soft-tissue depths
        inputs = {"scan": inputs["scan"]}
    for key, kind, seed in MARKED_INPUTS if annotator_noise else ():
        group, name = key.split(".")
        src = inputs.get(group, {}).get(name)
        if src is None or Path(src).suffix.lower() not in (".csv", ".json"):
            continue  # (an ISBI .txt or a 68-point .pts: given as it is)
        dst = folder / "noisy_marks" / Path(src).relative_to(folder.resolve())
        jitter_marks(Path(src), dst, ANNOTATOR_SIGMA_PX[kind], seed)
        inputs[group][name] = str(dst)
    sets = [
        f"stages.{stage}.{key}={yaml.safe_dump(value, default_flow_style=True).strip()}"
        for stage, values in (doc.get("stages") or {}).items()
        for key, value in values.items()
    ]
    return inputs, sets


def regress(
    out: str | Path,
    run_file: str | Path | None = None,
    *,
    presets: Sequence[str] | None = None,
    overrides: Sequence[str] = (),
    phantom_overrides: dict[str, Any] | None = None,
    jobs: int = 1,
    annotator_noise: bool = False,
) -> list[Check]:
    """Run ``run_file`` (default: the CT route's defaults) on each preset's phantom and check it.

    Parameters
    ----------
    out : folder for the phantoms, the runs, the cohort file and ``regress.json``.
    run_file : the run file to check; its ``route`` (auto: the CT's, or ``ceph_photo``, ``photos``,
        ``scan_ceph``, ``scan``; also by ``--set route=...``) picks the phantom's inputs; its ``inputs`` and
        ``output`` are replaced per phantom.
    presets : phantom presets (``headmodel phantom --variant`` names); default ``DEFAULT_PRESETS`` for
        the CT route, ``DEFAULT_PRESETS_OTHER_ROUTES`` for the others.
    overrides : ``KEY=VALUE`` strings applied to every run, as ``--set``.
    phantom_overrides : phantom parameters for every preset, e.g. ``{"pixel_mm": 1.0}``.
    jobs : phantoms run at once.
    annotator_noise : the films' landmarks and the frontal photo's points with an annotator's error
        (σ 1 px = 0.5 mm on the films, 2 px ≈ 0.7 mm on the photo, as the route tests and
        ``bench_routes``) instead of the phantom's exact ones.

    Returns
    -------
    list of :class:`Check`, in preset order; a failed run is one failing ``run`` check.

    Raises
    ------
    ConfigError : an unknown preset, a bad phantom parameter, an invalid run file or override, an unknown
        route, or ``jobs`` < 1 (before any phantom is made).
    """
    from pipeline.atomic import write_json_atomic, write_text_atomic
    from pipeline.batch import run_batch
    from pipeline.config import load_run_file
    from sample_volumes.presets import PRESETS, preset_params

    out = Path(out).resolve()
    # invalid files and keys: a ConfigError, before anything is written (the default run file is
    # validated from a temporary copy, and written into OUT once every argument is known good)
    if run_file is None:
        with tempfile.TemporaryDirectory() as td:
            (Path(td) / "base.yaml").write_text(yaml.safe_dump(DEFAULT_RUN))
            route = load_run_file(Path(td) / "base.yaml", list(overrides)).route
        base = out / "base.yaml"
    else:
        base = Path(run_file).resolve()
        route = load_run_file(base, list(overrides)).route
    route = "ct" if route == "auto" else route
    if route not in ROUTES:
        raise ConfigError([ConfigProblem("route", f"'{route}': the regression runs one of {', '.join(ROUTES)} "
                                         "(auto: the CT's)")], source=base)  # fmt: skip
    if presets is None:
        presets = DEFAULT_PRESETS if route == "ct" else DEFAULT_PRESETS_OTHER_ROUTES
    unknown = [p for p in presets if p not in PRESETS]
    if unknown or not presets:
        raise ConfigError([ConfigProblem("--presets", f"unknown phantom presets: {', '.join(unknown) or '(none)'} "
                                                      f"(known: {', '.join(PRESETS)})")])  # fmt: skip
    if jobs < 1:
        raise ConfigError([ConfigProblem("--jobs", f"{jobs}: at least 1 phantom runs at a time")])
    for p in presets:  # bad phantom parameters before any phantom is made
        preset_params(p, **(phantom_overrides or {}))
    out.mkdir(parents=True, exist_ok=True)
    if run_file is None:
        write_text_atomic(base, yaml.safe_dump(DEFAULT_RUN))
    folders = {p: ensure_phantom(p, out / "phantoms", phantom_overrides, modalities=route != "ct") for p in presets}
    subjects = []
    for p, f in folders.items():
        inputs, sets = _route_inputs(route, f, annotator_noise)
        # the phantom's own settings first, the user's overrides after them (they win)
        subjects.append({"id": p, "inputs": {**inputs, "truth": str(f / "truth")}, "set": [*sets, *overrides]})
    cohort = {"base": str(base), "output": "runs", "subjects": subjects,
              "executor": {"kind": "local", "jobs": int(jobs)}}  # fmt: skip
    cohort_file = out / "cohort.yaml"
    write_text_atomic(cohort_file, yaml.safe_dump(cohort, sort_keys=False))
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
        checks.extend(checks_for(p, json.loads(errors_file.read_text()), route))
        checks.append(_model_checks(p, out / "runs" / p))
    write_json_atomic(
        out / "regress.json",
        {
            "run_file": "<run file>" if run_file is not None else "the CT route's defaults",
            "route": route,
            "annotator_noise": annotator_noise,
            "presets": list(presets),
            "overrides": [_no_path(o) for o in overrides],
            "phantom_overrides": phantom_overrides or {},
            "passed": all(c.ok for c in checks),
            "checks": [asdict(c) for c in checks],
        },
    )
    return checks


def _model_checks(preset: str, run_dir: Path) -> Check:
    """The phantom's model passes its own checks (``run.json``'s ``qc``): none of them fails."""
    qc = json.loads((run_dir / "run.json").read_text()).get("qc") or {"failed": [], "warned": []}
    failed, warned = qc["failed"], qc["warned"]
    note = "; ".join(x for x in (f"failed: {', '.join(failed)}" if failed else "",
                                 f"warned: {', '.join(warned)}" if warned else "") if x)  # fmt: skip
    return Check(preset, "model_checks.failed", float(len(failed)), "<=", 0.0, not failed, note)


def markdown_checks(checks: Sequence[Check], command: str) -> str:
    """The checks as a Markdown table for ``docs/validation.md``, headed by the command that ran them,
    the machine, the day and the commit (:func:`stages.report.markdown.markdown_table`)."""
    from stages.report.markdown import markdown_table

    rows = [(c.preset, c.metric, c.value, f"{c.op} {c.limit:g}", "ok" if c.ok else "FAIL", c.note) for c in checks]
    n_bad = sum(not c.ok for c in checks)
    table = markdown_table(("phantom", "check", "value", "limit", "status", "note"), rows, command=command)
    return table + f"\n{len(checks) - n_bad} of {len(checks)} checks passed.\n"


def format_checks(checks: Sequence[Check]) -> str:
    """A plain-text table of the checks, failures marked."""
    lines = [f"{'':4} {'phantom':14} {'check':40} {'value':>9}    limit"]
    for c in checks:
        v = "-" if c.value is None else f"{c.value:.3f}"
        mark = "ok" if c.ok else "FAIL"
        lines.append(f"{mark:4} {c.preset:14} {c.metric:40} {v:>9} {c.op} {c.limit:g}{'  ' + c.note if c.note else ''}")
    n_bad = sum(not c.ok for c in checks)
    lines.append(f"{len(checks) - n_bad} of {len(checks)} checks passed" + (f", {n_bad} failed" if n_bad else ""))
    return "\n".join(lines)
