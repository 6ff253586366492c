"""The ``headmodel`` command line.

``headmodel run | plan | validate | schema | stages | phantom | estimate | batch | regress | cache``

Every command that reads a run file accepts ``--set KEY=VALUE`` (repeatable)
to override any key, e.g. ``--set inputs.ct=DIR --set output=runs/x
--set stages.decimate.target_faces=20000``.

Errors print one paragraph, no traceback, and exit non-zero (2 bad input or
run file, 3 planning, 4 a stage failed, 5 a regression check failed, 1 internal
error, 128 + the signal's number when interrupted: 130 Ctrl-C, 129 SIGHUP, 143
SIGTERM); the traceback goes to the run's log (or, for errors outside a run, to
a file named in the message). SIGTERM and SIGHUP end a command as Ctrl-C does:
a run's temporary files are removed and the previous output is kept.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
import traceback
from pathlib import Path
from typing import Any

from pipeline import __version__
from pipeline.errors import QC_FAILED_EXIT, HeadmodelError, interrupt_exit_code, signals_as_interrupts
from pipeline.planner import ROUTES

__all__ = ["main"]

log = logging.getLogger("headmodel.cli")


def _add_overrides(p: argparse.ArgumentParser, help: str, flag: str = "--set", dest: str = "overrides") -> None:
    """A repeatable ``KEY=VALUE`` option (``pipeline.config.parse_overrides`` reads them)."""
    p.add_argument(flag, dest=dest, action="append", default=[], metavar="KEY=VALUE", help=help)


def _add_run_file(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_file", help="YAML run file (e.g. configs/ct.yaml)")
    p.add_argument(
        "-i", "--input", metavar="PATH",
        help="the route's main input instead of the run file's: the CT folder (ct route), the scan (scan "
        "routes), the lateral cephalogram (ceph_photo), the frontal photo (photos)",
    )  # fmt: skip
    p.add_argument("-o", "--output", metavar="FOLDER", help="the run folder (same as --set output=FOLDER)")
    _add_overrides(p, "override a run-file key (repeatable), e.g. --set inputs.ct=DIR")


#: what a main input given with -i can be, by its name: a mesh is a scan, a folder or a volume file a CT
_MESH_SUFFIXES = (".ply", ".obj", ".stl", ".vtp", ".vtk")
_VOLUME_SUFFIXES = (".nrrd", ".nii", ".gz", ".mha", ".mhd")


def _run_overrides(args: argparse.Namespace) -> list[str]:
    """The ``--set`` overrides with ``-o`` and ``-i`` made into theirs. ``-i`` replaces the main input of
    the route the run file takes (the first input that route needs).

    Raises
    ------
    ConfigError : ``-i`` names a file of another kind than the route's main input (a mesh for a CT).
    """
    from pipeline.config import load_run_file
    from pipeline.errors import ConfigError, ConfigProblem, PlanError
    from pipeline.planner import INPUT_LABELS, make_plan

    overrides = list(args.overrides)
    if getattr(args, "output", None):
        overrides.append(f"output={args.output}")
    path = getattr(args, "input", None)
    if not path:
        return overrides
    p = Path(path)
    is_mesh = p.suffix.lower() in _MESH_SUFFIXES
    try:
        needs = make_plan(load_run_file(args.run_file, overrides)).route.needs[0]
    except PlanError:  # the run file gives no input: the kind of the path decides
        needs = "scan" if is_mesh else "ct" if (p.is_dir() or p.suffix.lower() in _VOLUME_SUFFIXES) else ""
    key = INPUT_LABELS.get(needs)
    wrong = (needs == "ct" and is_mesh) or (needs == "scan" and p.is_dir())
    if key is None or wrong:
        what = f"its route's main input is {key}" if key else "no route's main input is of this kind"
        raise ConfigError([ConfigProblem(
            "", f"{what}; give the input with --set inputs.<key>=PATH and a run file of its route (configs/ "
            "and docs/cli.md list them)", f"-i {path}",
        )])  # fmt: skip
    return [*overrides, f"{key}={path}"]


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="headmodel",
        description="Build patient-specific layered head models and simulate expressions and jaw surgery.",
    )
    ap.add_argument("--version", action="version", version=f"headmodel {__version__}")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("run", help="plan and execute a run file")
    _add_run_file(p)
    out = p.add_mutually_exclusive_group()
    out.add_argument("--quiet", "-q", action="store_true", help="print nothing but errors")
    out.add_argument("--json", action="store_true", help="print progress and result as JSON lines on stdout")
    p.add_argument("--no-cache", action="store_true", help="recompute every stage (same as --set cache.enabled=false)")

    p = sub.add_parser("plan", help="show the route and steps a run file would take")
    _add_run_file(p)
    p.add_argument("--json", action="store_true", help="print the plan as JSON")

    p = sub.add_parser("validate", help="check a run file and report every problem")
    _add_run_file(p)

    p = sub.add_parser("schema", help="print or write the JSON schema of run files (for editors)")
    p.add_argument("-o", "--output", type=Path, help="write to this file instead of stdout")

    p = sub.add_parser("stages", help="list the registered stages and their parameters")
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("phantom", help="generate the synthetic head phantom (CT as DICOM + NRRD, ground truth)")
    p.add_argument("out", type=Path, help="output folder")
    p.add_argument("--variant", default="normal", help="named preset (default: normal)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--ct-only", action="store_true", help="write only the CT (DICOM, NRRD) and labels, no truth or modalities"
    )
    p.add_argument(
        "--renders", action="store_true", help="also write renders/*.png (slice, parts, cephalograms, photos)"
    )
    _add_overrides(p, "override a phantom parameter, e.g. --set pixel_mm=1.0")

    p = sub.add_parser(
        "estimate", help="estimate muscle contractions and the jaw of a built model from observed points"
    )
    p.add_argument("model", type=Path, help="a model folder (<run>/model) written by headmodel run")
    p.add_argument("targets", type=Path, help="CSV name,x_mm,y_mm,z_mm (LPS) or name,u_px,v_px (with --camera)")
    p.add_argument("-o", "--out", type=Path, default=None, help="output folder (default: beside the model)")
    p.add_argument("--camera", type=Path, help="JSON with position_mm, look_at_mm, focal_px, principal_px[, up]")
    p.add_argument("--muscles", help="comma-separated muscles to estimate (default: all)")
    p.add_argument("--jaw", default="opening_deg", help="comma-separated jaw parameters ('' for none)")
    p.add_argument("--name", default="observed", help="output folder suffix")

    p = sub.add_parser("batch", help="run a cohort: one run per subject, locally or on Dask, resumable")
    p.add_argument("cohort", type=Path, help="cohort YAML (base run file, subjects or a folder pattern, output)")
    p.add_argument("--jobs", "-j", type=int, default=None, help="subjects at once (default: the cohort file's)")
    p.add_argument("--executor", choices=["local", "dask"], default=None, help="default: the cohort file's")
    p.add_argument("--scheduler", default=None, help="Dask scheduler address (default: a LocalCluster)")

    p = sub.add_parser(
        "regress", help="run a run file on synthetic phantoms and check the models against their ground truth"
    )
    p.add_argument("out", type=Path, help="folder for the phantoms, the runs and regress.json (reused when re-run)")
    p.add_argument(
        "--run", dest="run_file", type=Path, default=None, help="run file (default: the CT route's defaults)"
    )
    p.add_argument(
        "--route",
        choices=[r.name for r in ROUTES],
        default=None,
        help="the route to check on the phantoms' CT, films and photo, photos, or scan (default: the run file's; "
        "its defaults: ct)",
    )
    p.add_argument(
        "--presets",
        default=None,
        help="comma-separated phantom presets (default: normal,prognathic,metal for ct, normal,prognathic otherwise)",
    )
    _add_overrides(p, "override a run-file key in every run (repeatable), e.g. --set stages.segment_ct.bone_min_hu=300")
    _add_overrides(p, "override a phantom parameter of every preset, e.g. --phantom-set noise_hu=40",
                   "--phantom-set", "phantom_overrides")  # fmt: skip
    p.add_argument("--jobs", "-j", type=int, default=1, help="phantoms run at once (default 1)")
    p.add_argument(
        "--annotator-noise",
        action="store_true",
        help="an annotator's error on the films' landmarks (σ 0.5 mm) and the photo's points (σ ~0.7 mm)",
    )
    out = p.add_mutually_exclusive_group()
    out.add_argument("--json", action="store_true", help="print the checks as JSON on stdout")
    out.add_argument(
        "--markdown", action="store_true", help="print the checks as a Markdown table (for docs/validation.md)"
    )

    p = sub.add_parser("cache", help="show or clear the stage cache")
    p.add_argument("action", choices=["info", "clear"])
    p.add_argument("--dir", type=Path, help="cache folder (default: $HEADMODEL_CACHE or ~/.cache/headmodel/stages)")
    return ap


def _setup_console_logging(quiet: bool) -> logging.Handler:
    """A stderr handler on the ``headmodel`` logger for one command (removed when it returns)."""
    from pipeline.toolkit_logs import install_toolkit_log_routing

    install_toolkit_log_routing()
    h = logging.StreamHandler(sys.stderr)
    h.setLevel(logging.ERROR if quiet else logging.WARNING)
    h.setFormatter(logging.Formatter("%(levelname)s: %(message)s"))
    h.addFilter(lambda record: not getattr(record, "file_only", False))
    logging.getLogger("headmodel").addHandler(h)
    logging.getLogger("headmodel").propagate = True
    return h


def _cmd_run(args: argparse.Namespace) -> int:
    from pipeline.config import load_run_file
    from pipeline.planner import make_plan
    from pipeline.progress import Progress
    from pipeline.runner import execute

    overrides = _run_overrides(args)
    if args.no_cache:
        overrides.append("cache.enabled=false")
    config = load_run_file(args.run_file, overrides)
    mode = "json" if args.json else ("quiet" if args.quiet else "auto")
    progress = Progress(mode)
    plan = make_plan(config)
    result = execute(config, plan=plan, progress=progress)  # a failure's error names its log (log_path)
    if args.json:
        sys.stdout.write(
            json.dumps(
                {
                    "event": "result",
                    "output": str(result.output),
                    "route": result.plan.route.name,
                    "seconds": round(result.seconds, 3),
                    "cached": result.cached_stages,
                    "executed": result.executed_stages,
                    "qc": result.qc,
                }
            )
            + "\n"
        )
    return QC_FAILED_EXIT if result.qc_failed else 0


def _cmd_plan(args: argparse.Namespace) -> int:
    from pipeline.config import load_run_file
    from pipeline.planner import make_plan

    config = load_run_file(args.run_file, _run_overrides(args))
    plan = make_plan(config)
    unused = plan.unused_stage_blocks(config)
    if args.json:
        print(json.dumps({**plan.to_dict(), "warnings": unused}, indent=2, default=str))
    else:
        print(plan.format())
        for w in unused:
            print(f"Warning: {w}", file=sys.stderr)
    return 0


def _cmd_validate(args: argparse.Namespace) -> int:
    from pipeline.config import load_run_file
    from pipeline.runner import preflight

    config = load_run_file(args.run_file, _run_overrides(args))
    check = preflight(config)
    print(f"{args.run_file}: valid. {check.summary()}")
    for w in check.warnings:
        print(f"Warning: {w}")
    return 0


def _cmd_schema(args: argparse.Namespace) -> int:
    from pipeline.atomic import write_text_atomic
    from pipeline.config import run_schema

    text = json.dumps(run_schema(), indent=2) + "\n"
    if args.output:
        write_text_atomic(args.output, text)
        print(f"wrote {args.output}")
    else:
        sys.stdout.write(text)
    return 0


def _cmd_stages(args: argparse.Namespace) -> int:
    from pipeline.stage import load_stages

    specs = load_stages()
    if args.json:
        out = []
        for s in specs.values():
            d = s.describe()
            d["params"] = s.params.model_json_schema()
            out.append(d)
        print(json.dumps(out, indent=2))
        return 0
    for name, s in sorted(specs.items(), key=lambda kv: (kv[1].domain, kv[0])):
        route = f" [route {s.route}]" if s.route else ""
        print(f"{s.domain}/{name} v{s.version}{route}: {s.summary}")
        print(f"    consumes {', '.join(s.consumes.values()) or '-'} -> produces {', '.join(s.produces)}")
        if s.backends:
            print(f"    backends: {', '.join(b.name for b in s.backends)}")
        for key, default, description in _param_rows(s.params, f"stages.{name}"):
            print(f"    {key} = {default!r}  {description}")
    return 0


def _param_rows(model: type[Any], prefix: str) -> list[tuple[str, Any, str]]:
    """(dotted key, default, description) of every parameter of a Params model; a nested settings model
    (``stages.fit_template.registration``) by each of its own parameters."""
    from pydantic import BaseModel

    rows = []
    for fname, f in model.model_fields.items():
        key = f"{prefix}.{fname}"
        if isinstance(f.annotation, type) and issubclass(f.annotation, BaseModel):
            rows += _param_rows(f.annotation, key)
            continue
        default = f.default_factory() if f.default_factory is not None else f.default  # type: ignore[call-arg]
        rows.append((key, default, f.description or ""))
    return rows


def _cmd_phantom(args: argparse.Namespace) -> int:
    from pipeline.config import parse_overrides
    from sample_volumes.phantom import check_phantom_destination, make_phantom, write_phantom
    from sample_volumes.presets import preset_params

    extra: dict[str, Any] = {".".join(k): v for k, v, _raw in parse_overrides(args.overrides)}
    check_phantom_destination(args.out)  # before a minute of work, not after
    params = preset_params(args.variant, seed=args.seed, **extra)
    print(f"generating phantom '{args.variant}' (seed {args.seed}) -> {args.out}", file=sys.stderr)
    ph = make_phantom(params)
    write_phantom(ph, args.out, truth=not args.ct_only, modalities=not args.ct_only)
    if args.renders:
        from sample_volumes.renders import render_phantom_folder

        for f in render_phantom_folder(args.out):
            print(f"  {f}", file=sys.stderr)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


def _cmd_estimate(args: argparse.Namespace) -> int:
    from stages.io.model_files import read_model
    from stages.simulate.estimate import EstimateParams, write_estimate

    model = read_model(args.model)
    spec: dict[str, Any] = {
        "name": args.name,
        "targets": str(args.targets),
        "jaw": [j for j in args.jaw.split(",") if j],
        "muscles": [m for m in args.muscles.split(",") if m] if args.muscles else None,
    }
    if args.camera:
        spec["camera"] = json.loads(Path(args.camera).read_text())
    from pipeline.folders import FolderLock
    from pipeline.runner import RUN_RECORD, record_added_folder

    root = Path(args.out or (Path(args.model).resolve().parent / "simulation")).resolve()
    # an estimate written into a run folder becomes part of it (its manifest): a re-run may replace it
    run = next((p for p in (root, *root.parents) if (p / RUN_RECORD).is_file()), None)
    with FolderLock(run if run is not None else root / "estimate", "the run folder" if run else "the estimate"):
        out = write_estimate(model, spec, EstimateParams(), root)
        if run is not None:
            record_added_folder(run, Path(out["folder"]))
    print(f"rms residual {out['rms_residual']} {out['units']}; wrote {out['folder']}")
    return 0


def _cmd_cache(args: argparse.Namespace) -> int:
    from pipeline.cache import CACHE_TAG, StageCache

    cache = StageCache(args.dir)
    if args.action == "info":
        if not cache.root.exists():
            print(f"cache: {cache.root} (not made yet)")
        elif not cache.is_marked():
            print(f"{cache.root} is not a headmodel cache (no {CACHE_TAG}); a run does not use it")
        else:
            print(f"cache: {cache.root} ({cache.entries()} entries, {cache.size_bytes() / 1e6:.1f} MB)")
        return 0
    freed, left = cache.clear()
    print(f"cleared {cache.root} ({freed / 1e6:.1f} MB)")
    if left:
        from pipeline.folders import summarise_paths

        print(f"left in it, as the cache did not make them: {summarise_paths(left)}", file=sys.stderr)
    return 0


def _cmd_batch(args: argparse.Namespace) -> int:
    from pipeline.batch import run_batch

    rows = run_batch(args.cohort, jobs=args.jobs, executor=args.executor, scheduler=args.scheduler)
    return 0 if all(r["status"] == "ok" for r in rows) else 4


def _cmd_regress(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from pipeline.config import parse_overrides
    from stages.report.regress import format_checks, regress

    presets = [p.strip() for p in args.presets.split(",") if p.strip()] if args.presets else None
    phantom = {".".join(k): v for k, v, _raw in parse_overrides(args.phantom_overrides)}
    overrides = [*([f"route={args.route}"] if args.route else []), *args.overrides]
    checks = regress(
        args.out,
        args.run_file,
        presets=presets,
        overrides=overrides,
        phantom_overrides=phantom,
        jobs=args.jobs,
        annotator_noise=args.annotator_noise,
    )
    if args.json:
        print(json.dumps({"passed": all(c.ok for c in checks), "checks": [asdict(c) for c in checks]}))
    elif args.markdown:
        from stages.report.regress import markdown_checks

        shown = [a for a in (argv_of_regress(args)) if a]
        print(markdown_checks(checks, "headmodel regress " + " ".join(shown)), end="")
    else:
        print(format_checks(checks))
        print(f"wrote {Path(args.out) / 'regress.json'}", file=sys.stderr)
    return 0 if all(c.ok for c in checks) else 5


def argv_of_regress(args: argparse.Namespace) -> list[str]:
    """The ``headmodel regress`` options that decide its figures, for a table's heading (no paths)."""
    out = []
    if args.route:
        out.append(f"--route {args.route}")
    if args.presets:
        out.append(f"--presets {args.presets}")
    out += [f"--set {o}" for o in args.overrides if not o.startswith(("output=", "inputs."))]
    out += [f"--phantom-set {o}" for o in args.phantom_overrides]
    if args.annotator_noise:
        out.append("--annotator-noise")
    return ["OUT", *out]


COMMANDS = {
    "run": _cmd_run,
    "plan": _cmd_plan,
    "validate": _cmd_validate,
    "schema": _cmd_schema,
    "stages": _cmd_stages,
    "phantom": _cmd_phantom,
    "estimate": _cmd_estimate,
    "batch": _cmd_batch,
    "regress": _cmd_regress,
    "cache": _cmd_cache,
}


def _error_log(text: str) -> Path:
    fd, name = tempfile.mkstemp(prefix="headmodel-error-", suffix=".log")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    return Path(name)


def _signal_text(code: int) -> str:
    import signal

    try:
        return signal.Signals(code - 128).name
    except ValueError:
        return f"signal {code - 128}"


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``headmodel`` console script; returns the exit code."""
    args = _parser().parse_args(argv)
    quiet = bool(getattr(args, "quiet", False))
    as_json = bool(getattr(args, "json", False))
    handler = _setup_console_logging(quiet)
    try:
        with signals_as_interrupts():
            return COMMANDS[args.command](args)
    except HeadmodelError as exc:
        msg = exc.user_message()
        lp = getattr(exc, "log_path", None)
        if lp is not None:
            msg += f"\nThe run's log (with details) is {lp}"
            if (Path(lp).parent / "report.html").is_file():
                msg += f", its report {Path(lp).parent / 'report.html'}"
        if as_json:
            print(
                json.dumps({"event": "error", "type": type(exc).__name__, "exit_code": exc.exit_code, "message": msg})
            )
        print(msg, file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt as exc:
        code = interrupt_exit_code(exc)
        print(f"interrupted ({_signal_text(code)}): the run's temporary files were removed; an earlier output is "
              "left as it was", file=sys.stderr)  # fmt: skip
        return code
    except Exception as exc:
        path = _error_log(traceback.format_exc())
        msg = (
            f"Internal error: {type(exc).__name__}: {exc}. This is a bug in headmodel; "
            f"please report it with the traceback in {path}."
        )
        if as_json:
            print(json.dumps({"event": "error", "type": "InternalError", "exit_code": 1, "message": msg}))
        print(msg, file=sys.stderr)
        return 1
    finally:  # main() may be called from Python (tests, notebooks): leave the logging as it was
        logging.getLogger("headmodel").removeHandler(handler)


if __name__ == "__main__":
    sys.exit(main())
