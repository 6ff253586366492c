"""Execute a plan: content-addressed cache, provenance, progress, atomic output.

How a run goes
--------------
1. The plan is made (or given) and inputs are checked to exist.
2. The output is locked (:class:`pipeline.folders.FolderLock`: a second run into the same output
   refuses at once) and checked: an existing output is replaced only when it holds nothing but
   what its run wrote (its manifest, ``run.json``'s ``files``); a user's file in it, or a file the
   user changed, makes the run refuse, naming them. Staging folders left by runs that were killed
   are removed.
3. Everything is written into a staging folder beside the output
   (``.<name>.tmp-<pid>-XXXX``): ``log.txt`` from the first line, then the stages'
   outputs, then ``run.json`` with the manifest of every file written.
4. Each step's cache key is a digest of (stage, stage version, backend and its
   version, parameters, digests of its inputs). A hit is verified against the checksums recorded
   when it was stored (:mod:`pipeline.cache`) and serves the outputs without loading them until a
   later step that really runs needs them; so changing one parameter re-runs only the steps
   downstream of it.
5. On success the staging folder replaces the output folder atomically
   (``renameat2(RENAME_EXCHANGE)`` where the kernel has it). On failure or interruption (Ctrl-C,
   SIGTERM, SIGHUP: :mod:`pipeline.cli` turns them into ``KeyboardInterrupt``) the previous output
   stays untouched and ``<output>.failed/`` receives only ``log.txt``, ``run.json`` and
   ``report.html`` (never a half-written model).

Inputs are only ever read.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import platform
import shutil
import signal
import sys
import time
import traceback
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

from pipeline.atomic import write_json_atomic
from pipeline.cache import StageCache, default_cache_dir
from pipeline.config import RunConfigBase
from pipeline.data import InputPath, content_hash, hash_json
from pipeline.errors import HeadmodelError, InputError, StageError
from pipeline.folders import (
    FolderLock,
    make_staging,
    manifest,
    remove_stale_staging,
    replace_blockers,
    replace_dir,
    summarise_paths,
    unwritable_error,
)
from pipeline.memory import peak_rss_mib, reset_peak
from pipeline.planner import Plan, Step, make_plan
from pipeline.privacy import Redactor, config_paths
from pipeline.progress import Progress
from pipeline.report import write_report
from pipeline.stage import StageSpec, load_stages
from pipeline.toolkit_logs import install_toolkit_log_routing

__all__ = ["RunResult", "StageCache", "default_cache_dir", "execute", "failed_dir", "preflight"]

log = logging.getLogger("headmodel.runner")

# records with this extra go to the run's log file only, not to the console
# (the CLI prints the error itself, as one paragraph)
FILE_ONLY = {"file_only": True}

CORE_PACKAGES = (
    "headmodel",
    "SimpleITK",
    "vtk",
    "pymeshlab",
    "fast-simplification",
    "pytetwild",
    "numpy",
    "scipy",
    "pydantic",
    "PyYAML",
    "pydicom",
)


# ----------------------------------------------------------- artefact store


@dataclass
class _Entry:
    hash: str
    value: Any = None
    loader: Callable[[], Any] | None = None
    loaded: bool = False

    def get(self) -> Any:
        if not self.loaded:
            assert self.loader is not None
            self.value = self.loader()
            self.loaded = True
        return self.value


# ------------------------------------------------------------- measurement


class _PeakMemory:
    """Peak resident memory (MiB) of this process during a block (:mod:`pipeline.memory`).

    Linux lets us reset the high-water mark, which gives a true per-stage peak;
    elsewhere the process-wide maximum is used.
    """

    def __enter__(self) -> _PeakMemory:
        reset_peak()
        self.peak_mib = 0.0
        return self

    def __exit__(self, *exc: object) -> None:
        self.peak_mib = peak_rss_mib()


class _WarningCollector(logging.Handler):
    """Collects WARNING+ log records (ours, VTK's, ITK's, libraries') and Python warnings."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())

    @contextlib.contextmanager
    def collecting(self) -> Iterator[_WarningCollector]:
        root = logging.getLogger()
        root.addHandler(self)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                yield self
            finally:
                root.removeHandler(self)
                for w in caught:
                    text = f"{w.category.__name__}: {w.message}"
                    self.messages.append(text)
                    log.warning("%s", text)


# ------------------------------------------------------------------- output


#: the run folder's record of itself: never in its own manifest
RUN_RECORD = "run.json"


def _check_output_path(output: Path) -> None:
    """Refuse an output that cannot be a run folder of its own: the file system's root, a path
    through a file."""
    if output == Path(output.anchor) or not output.name:
        raise InputError(
            output,
            "is the root of the file system; a run replaces its output folder, so it needs one of its own.",
            "Choose a new folder for `output` (e.g. --set output=runs/new).",
        )
    for p in [output, *output.parents]:
        try:
            exists = p.exists()
        except OSError as exc:  # a name too long
            raise unwritable_error(output, exc) from None
        if exists:
            if not p.is_dir():
                what = "the output path is a file" if p == output else f"{p} is a file, not a folder"
                raise InputError(output, f"the output folder cannot be made: {what}.",
                                 "Choose a folder path for `output` (e.g. --set output=runs/new).")  # fmt: skip
            break


#: what a run folder holds at its top: a run folder whose run.json lists no files (written before run
#: folders listed them) is replaced only when it holds nothing else
RUN_LAYOUT = frozenset(
    {RUN_RECORD, "log.txt", "report.html", "model", "exports", "renders", "simulation", "truth_errors.json"}
)


def replaceable(folder: Path) -> list[str] | None:
    """What stops a run from replacing ``folder`` (a run folder or its ``.failed`` record): None when
    it may be replaced, else the foreign entries (empty: it is not a run folder at all); see
    :func:`pipeline.folders.replace_blockers`."""
    blockers = replace_blockers(folder, RUN_RECORD)
    if blockers == []:  # no list of files: a run folder by its record and its layout, or none
        try:
            doc = json.loads((folder / RUN_RECORD).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return []
        if not (isinstance(doc, dict) and "headmodel_run" in doc):
            return []
        return sorted(p.name for p in folder.iterdir() if p.name not in RUN_LAYOUT) or None
    return blockers


def record_added_folder(run_folder: Path, added: Path) -> bool:
    """Add the files of ``added`` (a folder inside ``run_folder`` that headmodel wrote after the run: an
    estimate) to the run's manifest, so that a re-run may replace them; False (nothing changed) when
    ``run_folder`` is not a run folder. The caller holds the run folder's lock."""
    doc_path = run_folder / RUN_RECORD
    try:
        doc = json.loads(doc_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    if not isinstance(doc, dict) or not isinstance(doc.get("files"), dict):
        return False
    prefix = added.relative_to(run_folder).as_posix()
    files = {k: v for k, v in doc["files"].items() if not (k == prefix + "/" or k.startswith(prefix + "/"))}
    files.update({f"{prefix}/{k}": v for k, v in manifest(added).items()})
    files.update({f"{p.as_posix()}/": {} for p in Path(prefix).parents if str(p) != "."})
    files[prefix + "/"] = {}
    write_json_atomic(doc_path, {**doc, "files": dict(sorted(files.items()))})
    return True


def _check_output(output: Path, inputs: dict[str, Path]) -> None:
    for name, p in inputs.items():
        rp = p.resolve()
        if rp == output or output in rp.parents:
            raise InputError(
                p,
                f"input '{name}' lies inside the output folder {output}, which a run replaces.",
                "Move the input or choose another `output`.",
            )
        if rp.is_dir() and rp in output.parents:
            # the run would add files to an input folder, and the next run would read them as part of it
            raise InputError(
                output,
                f"the output folder lies inside the folder of input '{name}' ({p}); inputs are only read.",
                "Choose an `output` outside it (e.g. --set output=runs/new).",
            )
    blockers = replaceable(output)
    if blockers is not None:
        if not blockers:
            raise InputError(
                output,
                "the output folder exists, is not empty and is not a headmodel run folder (no run.json with "
                "the list of the files its run wrote); headmodel will not replace it.",
                "Choose a new `output` folder (e.g. --set output=runs/new) or empty this one yourself.",
            )
        raise InputError(
            output,
            f"the output folder holds {len(blockers)} file(s) or folder(s) that its run did not write, or "
            f"that changed since: {summarise_paths(blockers)}. A re-run replaces the whole folder, so "
            "headmodel will not.",
            "Move them out of the folder, or choose another output (e.g. --set output=runs/new).",
        )


def _check_writable(output: Path) -> None:
    """Refuse at once (before any work) an output whose nearest existing folder cannot be written."""
    for p in [output, *output.parents]:
        if p.exists():
            if not os.access(p, os.W_OK | os.X_OK):
                ro = hasattr(os, "statvfs") and bool(os.statvfs(p).f_flag & os.ST_RDONLY)
                code = errno.EROFS if ro else errno.EACCES
                raise unwritable_error(output, OSError(code, os.strerror(code), str(p)))
            return


def _check_inputs(inputs: dict[str, Path]) -> None:
    from pipeline.planner import INPUT_LABELS

    for name, p in inputs.items():
        try:
            exists = p.exists()
        except OSError as exc:  # a name too long, a loop of links
            raise InputError(
                p, f"{INPUT_LABELS.get(name, name)} cannot be used as a path ({exc.strerror}).",
                "Check the path in the run file.",
            ) from None  # fmt: skip
        if not exists:
            raise InputError(
                p,
                f"{INPUT_LABELS.get(name, name)} does not exist.",
                "Check the path in the run file (relative paths are relative to the run file) or give one with --set.",
            )


def environment() -> dict[str, Any]:
    """Interpreter, platform and library versions, for provenance."""
    pkgs = {}
    for p in CORE_PACKAGES:
        try:
            pkgs[p] = version(p)
        except PackageNotFoundError:
            pkgs[p] = None
    commit = None
    here = Path(__file__).resolve().parent.parent
    head = here / ".git" / "HEAD"
    with contextlib.suppress(OSError, IndexError):
        ref = head.read_text().strip()
        commit = (here / ".git" / ref.split()[1]).read_text().strip() if ref.startswith("ref:") else ref
    return {
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "packages": pkgs,
        "headmodel_commit": commit,
    }


# ---------------------------------------------------------------------- run


@dataclass
class RunResult:
    output: Path
    plan: Plan
    provenance: list[dict[str, Any]] = field(default_factory=list)
    seconds: float = 0.0
    #: the model's checks in short (status, accuracy class, failed and warned names), when the route checks
    qc: dict[str, Any] | None = None

    @property
    def qc_failed(self) -> bool:
        """Whether the model was written but failed its checks (the CLI exits with 6)."""
        return self.qc is not None and self.qc["status"] == "fail"

    @property
    def cached_stages(self) -> list[str]:
        return [p["stage"] for p in self.provenance if p["cache"] == "hit"]

    @property
    def executed_stages(self) -> list[str]:
        return [p["stage"] for p in self.provenance if p["cache"] != "hit"]


class _LogFile:
    """Route headmodel, VTK and ITK logging into the run's log.txt for the run's duration."""

    def __init__(self, path: Path, redactor: Redactor | None = None):
        self.path = path
        self.handler = logging.FileHandler(path, encoding="utf-8")
        fmt = "%(asctime)s %(levelname)-7s %(name)s: %(message)s"
        self.handler.setFormatter(redactor.formatter(fmt) if redactor else logging.Formatter(fmt))
        self.handler.setLevel(logging.DEBUG)

    def __enter__(self) -> _LogFile:
        install_toolkit_log_routing()
        root = logging.getLogger()
        self._old_root = root.level
        if root.level > logging.INFO or root.level == logging.NOTSET:
            root.setLevel(logging.INFO)
        hm = logging.getLogger("headmodel")
        self._old_hm = hm.level
        hm.setLevel(logging.DEBUG)
        root.addHandler(self.handler)
        return self

    def __exit__(self, *exc: object) -> None:
        root = logging.getLogger()
        root.removeHandler(self.handler)
        root.setLevel(self._old_root)
        logging.getLogger("headmodel").setLevel(self._old_hm)
        self.handler.close()


def _step_record(step: Step, spec: StageSpec, store: dict[str, _Entry]) -> dict[str, Any]:
    """A step's provenance record before it runs: stage, version, backend, parameters, inputs' hashes
    and the cache key made of them."""
    params_json = step.params.model_dump(mode="json")
    in_hashes = {arg: store[art].hash for arg, art in step.inputs.items() if art}
    backend_version = spec.backend(step.backend).version() if step.backend else ""
    keyed = {
        "stage": spec.name,
        "version": spec.version,
        "backend": step.backend,
        "backend_version": backend_version,
        "params": params_json,
        "inputs": in_hashes,
    }
    return {
        **keyed,
        "inputs": {arg: {"artifact": art, "hash": in_hashes.get(arg)} for arg, art in step.inputs.items()},
        "key": hash_json(keyed),
    }


def _serve_hit(
    spec: StageSpec, key: str, meta: dict[str, Any], store: dict[str, _Entry], cache: StageCache
) -> dict[str, Any]:
    """Serve a step from its verified cache entry: its outputs loaded when a later step needs them, its
    warnings said again; returns what its record gains."""
    for out in spec.produces:
        store[out] = _Entry(meta["outputs"][out], loader=lambda o=out: cache.load(spec.name, key, o))
    for w in meta.get("warnings", []):
        log.warning("(cached %s) %s", spec.name, w)
    log.info("stage %s: served from cache (key %s)", spec.name, key[:12])
    return {
        "cache": "hit",
        "outputs": meta["outputs"],
        "compute_wall_s": meta.get("wall_s"),
        "peak_rss_mib": meta.get("peak_rss_mib"),
        "warnings": meta.get("warnings", []),
        "summary": meta.get("summary", {}),
    }


def _failure(spec: StageSpec, step: Step, args: dict[str, Any], exc: Exception) -> Exception:
    """The error a run stops with when a stage raises ``exc``: input and stage errors as they are; a
    reading stage's other errors as an input error naming the file; the rest a stage error."""
    if isinstance(exc, InputError | StageError):
        return exc
    if _is_reader(spec):  # VTK's, ITK's or a parser's error on an input: that input's
        return reader_failure(spec, args, exc)
    return StageError(spec.name, step.backend, exc)


def _outputs(spec: StageSpec, step: Step, result: Any) -> dict[str, Any]:
    """A stage's return value by the names it declares it produces."""
    outs = result if len(spec.produces) > 1 else (result,)
    if not isinstance(outs, tuple) or len(outs) != len(spec.produces):
        raise StageError(
            spec.name, step.backend, f"returned {type(result).__name__}, expected {len(spec.produces)} outputs"
        )
    return dict(zip(spec.produces, outs, strict=True))


def _run_step(
    index: int,
    step: Step,
    spec: StageSpec,
    store: dict[str, _Entry],
    cache: StageCache,
    staging: Path,
    progress: Progress,
    total: int,
    provenance: list[dict[str, Any]],
) -> dict[str, Any]:
    """Run one step (or serve it from the cache); its record is appended to ``provenance`` when it
    starts and completed when it ends (``cache: failed`` and ``error`` when it raises)."""
    record = _step_record(step, spec, store)
    key = record["key"]
    provenance.append(record)  # before it runs: a failed run's record names the stage that failed
    progress.stage_start(index, total, spec.name)
    t0 = time.perf_counter()
    cache_files = spec.sink and spec.cache_files
    meta = None if spec.sink and not cache_files else cache.lookup(spec.name, key)
    if meta is not None and cache_files and not cache.restore_files(spec.name, key, meta.get("files", []), staging):
        meta = None  # a damaged entry: make the files again
    damaged = cache.take_damaged()  # warnings of this run about this stage's entry, for its record
    if meta is not None and all(o in meta.get("outputs", {}) for o in spec.produces):
        record.update(_serve_hit(spec, key, meta, store, cache), wall_s=round(time.perf_counter() - t0, 4))
        progress.stage_end(index, total, spec.name, record["wall_s"], cached=True)
        return record

    log.info("stage %s: running (backend %s, key %s)", spec.name, step.backend or "-", key[:12])
    collector = _WarningCollector()
    before = _listing(staging) if cache_files else {}
    args: dict[str, Any] = {}
    try:
        with collector.collecting(), _PeakMemory() as mem:
            args = {arg: (store[art].get() if art else None) for arg, art in step.inputs.items()}
            kwargs: dict[str, Any] = {"params": step.params}
            if spec.backends:
                kwargs["backend"] = step.backend
            if spec.sink:
                kwargs["out_dir"] = staging
            result = spec.func(**args, **kwargs)
    except BaseException as exc:
        progress.stage_end(index, total, spec.name, time.perf_counter() - t0, cached=False, ok=False)
        text = exc.user_message() if isinstance(exc, HeadmodelError) else f"{type(exc).__name__}: {exc}"
        interrupted = not isinstance(exc, Exception)
        record.update(
            cache="failed", wall_s=round(time.perf_counter() - t0, 4), warnings=damaged + collector.messages,
            error="interrupted" if interrupted else text,
        )  # fmt: skip
        if interrupted:
            raise
        if isinstance(exc, HeadmodelError):
            log.error("stage %s failed: %s", spec.name, text, extra=FILE_ONLY)
        err = _failure(spec, step, args, exc)
        if err is exc:
            raise
        raise err from exc
    wall = time.perf_counter() - t0
    out_objs = _outputs(spec, step, result)
    out_hashes = {}
    for name, obj in out_objs.items():
        out_hashes[name] = content_hash(obj)
        store[name] = _Entry(out_hashes[name], value=obj, loaded=True)
    summary = _summary(out_objs)
    cache_state = "off" if ((spec.sink and not cache_files) or not cache.enabled) else "miss"
    if cache_state == "miss":
        written = None
        if cache_files:
            after = _listing(staging)
            written = (staging, sorted(r for r, stat in after.items() if before.get(r) != stat))
        meta = {"stage": spec.name, "outputs": out_hashes, "wall_s": round(wall, 4),
                "peak_rss_mib": round(mem.peak_mib, 1), "warnings": collector.messages, "summary": summary}  # fmt: skip
        cache.store(spec.name, key, out_objs, meta, files=written)
    record.update(
        cache=cache_state,
        outputs=out_hashes,
        wall_s=round(wall, 4),
        peak_rss_mib=round(mem.peak_mib, 1),
        warnings=damaged + collector.messages,  # the damaged entry is this run's news, not the new entry's
        summary=summary,
    )
    log.info("stage %s: done in %.2f s, peak %.0f MiB", spec.name, wall, mem.peak_mib)
    progress.stage_end(index, total, spec.name, wall, cached=False)
    return record


#: the run folder's own files, written by the runner while stages run (never a sink's)
_RUNNER_FILES = frozenset({"log.txt", "run.json", "report.html"})


def _listing(folder: Path) -> dict[str, tuple[int, int]]:
    """Every file under ``folder`` (relative POSIX path) with its size and modification time (ns), but
    the runner's own (``log.txt`` grows while a stage runs)."""
    out = {}
    for f in folder.rglob("*"):
        rel = f.relative_to(folder).as_posix()
        if rel not in _RUNNER_FILES and f.is_file():
            st = f.stat()
            out[rel] = (st.st_size, st.st_mtime_ns)
    return out


def _summary(outputs: dict[str, Any]) -> dict[str, Any]:
    """Small facts about outputs for run.json (face counts, sizes, stage reports)."""
    from pipeline.data import LabelMap, Mesh, Volume

    out: dict[str, Any] = {}
    for name, obj in outputs.items():
        if isinstance(obj, Mesh):
            out[name] = {"vertices": obj.n_vertices, "faces": obj.n_faces}
        elif isinstance(obj, Volume | LabelMap):
            out[name] = {"size_xyz": list(obj.image.GetSize()), "spacing_mm": list(obj.image.GetSpacing())}
            if isinstance(obj, Volume) and obj.info.selection:
                out[name]["series"] = list(obj.info.selection)
        elif isinstance(obj, dict) and obj and all(isinstance(v, Mesh) for v in obj.values()):
            out[name] = {k: {"vertices": v.n_vertices, "faces": v.n_faces} for k, v in obj.items()}
        elif isinstance(obj, dict) and name.startswith(("report.", "written.")):
            out[name] = obj
    return out


def execute(
    config: RunConfigBase,
    *,
    plan: Plan | None = None,
    progress: Progress | None = None,
    cache: StageCache | None = None,
) -> RunResult:
    """Run ``config``: plan (unless given), execute, write the run folder atomically.

    Raises
    ------
    InputError, PlanError, StageError : with user-facing messages; the run's
        ``log.txt`` (in ``<output>.failed/`` on failure) has the traceback.
    KeyboardInterrupt : interrupted (Ctrl-C, or SIGTERM / SIGHUP through :mod:`pipeline.cli`); the
        staging folder is removed and ``<output>.failed/`` says so.
    """
    t_start = time.perf_counter()
    progress = progress or Progress("quiet")
    specs = load_stages()
    plan = plan or make_plan(config)
    output = Path(config.output).expanduser().resolve()
    if cache is None:
        cache = StageCache(config.cache.dir, enabled=config.cache.enabled)
    _check_inputs(plan.inputs)
    _check_output_path(output)
    with FolderLock(output):
        _check_output(output, plan.inputs)
        for stale in remove_stale_staging(output.parent, output.name):
            log.info("removed %s, left by a run that was killed", stale)
        try:
            staging = make_staging(output)
        except OSError as exc:
            raise unwritable_error(output, exc) from None
        return _execute_locked(config, plan, specs, output, staging, cache, progress, t_start)


def _execute_locked(
    config: RunConfigBase,
    plan: Plan,
    specs: dict[str, StageSpec],
    output: Path,
    staging: Path,
    cache: StageCache,
    progress: Progress,
    t_start: float,
) -> RunResult:
    result = RunResult(output=output, plan=plan)
    # paths name patients (folders named after them): withheld from run.json, log.txt and the report
    paths = [(staging, "<output>"), *config_paths(config.model_dump(mode="json")), (cache.root, "<cache.dir>")]
    red = Redactor() if config.record_paths else Redactor(paths)
    run_doc: dict[str, Any] = {
        "headmodel_run": 1,
        "status": "running",
        "config": config.model_dump(mode="json"),
        "plan": plan.to_dict(),
        "environment": environment(),
        "cache_dir": str(cache.root) if cache.enabled else None,
        "inputs": {},
        "warnings": [],
        "stages": result.provenance,
    }
    try:
        with _LogFile(staging / "log.txt", red):
            log.info("headmodel run -> %s", output)
            cache.open()
            if cache.disabled_because:
                run_doc["warnings"].append(cache.disabled_because)
                run_doc["cache_dir"] = None
            log.info("route %s (%s)", plan.route.name, plan.route.title)
            for row in plan.table:
                log.info("  route %-10s %s %s", row.route.name, row.status, row.reason)
            progress.planned(plan.route.name, len(plan.steps), str(output))
            store: dict[str, _Entry] = {}
            for name, p in plan.inputs.items():
                ip = InputPath(p.resolve(), name)
                store[f"input.{name}"] = _Entry(ip.content_hash(), value=ip, loaded=True)
                # what the input was, without where: its content hash and size identify the data
                run_doc["inputs"][name] = {"content_hash": store[f"input.{name}"].hash, "files": len(ip.files())}
            _set_route(store, plan)
            # what to simulate, for the simulation stages (None when the run file asks for nothing)
            for key in ("expression", "surgery", "estimate"):
                spec_v = getattr(config.simulate, key, None)
                doc = None if spec_v is None else spec_v.model_dump(mode="json")
                store[f"plan.{key}"] = _Entry(hash_json(doc), value=doc, loaded=True)
            # the surgery's solver alone, so that the tissue mesh is cached across changes of the moves
            solver = None if config.simulate.surgery is None else config.simulate.surgery.solver
            store["plan.surgery_solver"] = _Entry(hash_json(solver), value=solver, loaded=True)
            unusable: dict[str, str] = {}
            while True:
                _warn_unused_stage_blocks(config, plan, run_doc)
                try:
                    for i, step in enumerate(plan.steps, 1):
                        _run_step(
                            i, step, specs[step.stage], store, cache, staging, progress, len(plan.steps),
                            result.provenance,
                        )  # fmt: skip
                    break
                except InputError as exc:
                    log.error("run failed:\n%s", traceback.format_exc(), extra=FILE_ONLY)
                    new_plan = _fallback_plan(config, plan, exc, unusable, run_doc)
                    if new_plan is None:
                        raise
                    entry = run_doc["fallback"][-1]
                    log.warning(
                        "FALLBACK: %s is unusable (%s): route '%s' abandoned, going on by route '%s' (accuracy %s)",
                        entry["input"], entry["reason"], entry["from_route"], entry["to_route"],
                        entry["to_accuracy_class"],
                    )  # fmt: skip
                    progress.fallback(entry["from_route"], entry["to_route"], entry["input"], entry["reason"])
                    plan = result.plan = new_plan
                    run_doc["plan"] = plan.to_dict()
                    result.provenance.clear()  # the abandoned route's stages are in the log, not the provenance
                    _set_route(store, plan)
                    progress.planned(plan.route.name, len(plan.steps), str(output))
                except BaseException:
                    log.error("run failed:\n%s", traceback.format_exc(), extra=FILE_ONLY)
                    raise
            result.seconds = time.perf_counter() - t_start
            result.qc = _qc_summary(store)
            if result.qc is not None:
                run_doc["qc"] = result.qc
            run_doc["status"] = "ok"
            run_doc["wall_s"] = round(result.seconds, 3)
            log.info("run finished in %.2f s", result.seconds)
            public = red.doc(run_doc)  # what run.json and the report may say (no paths)
            try:  # a report that cannot be written must not cost the run
                write_report(staging, public)
            except Exception as exc:
                log.warning("report.html not written: %s", exc)
        public["files"] = manifest(staging, exclude=(RUN_RECORD,))  # what a re-run may replace
        write_json_atomic(staging / RUN_RECORD, public)
        replace_dir(staging, output)
        stale = failed_dir(output)
        if replaceable(stale) is None:  # an earlier failure's record no longer describes this output
            shutil.rmtree(stale, ignore_errors=True)
        elif stale.exists():
            log.warning("%s is left as it is: it holds files its failed run did not write", stale.name)
    except BaseException as exc:
        run_doc["status"] = "interrupted" if isinstance(exc, KeyboardInterrupt) else "failed"
        run_doc["error"] = _error_doc(exc, result.provenance)
        kept = _keep_failure(staging, output, red.doc(run_doc))
        progress.finished(str(output), time.perf_counter() - t_start, ok=False, message=run_doc["error"]["message"])
        err = unwritable_error(output, exc) if isinstance(exc, OSError) else exc  # writing the run folder failed
        if isinstance(err, HeadmodelError) and kept is not None:
            err.log_path = kept / "log.txt"  # type: ignore[attr-defined]
        if err is not exc:
            raise err from exc
        raise
    progress.finished(
        str(output), result.seconds, ok=True, cached=len(result.cached_stages), stages=len(result.provenance),
        qc=result.qc,
    )  # fmt: skip
    return result


def _qc_summary(store: dict[str, _Entry]) -> dict[str, Any] | None:
    """The model's checks in short (``run.json``'s ``qc``): status, accuracy class, the checks not passed."""
    entry = store.get("report.qc")
    if entry is None:
        return None
    qc = entry.get()
    return {
        "status": qc["status"],
        "accuracy_class": qc["accuracy_class"],
        "failed": [c["name"] for c in qc["checks"] if c["status"] == "fail"],
        "warned": [c["name"] for c in qc["checks"] if c["status"] == "warn"],
    }


#: what each error class means, in a failed run's record and report
ERROR_KINDS = {
    "ConfigError": "the run file is invalid",
    "InputError": "an input is unusable",
    "PlanError": "no route can be built",
    "StageError": "a processing stage failed",
    "ToolkitError": "VTK or ITK reported an error",
}


def _error_doc(exc: BaseException, provenance: list[dict[str, Any]]) -> dict[str, Any]:
    """A failed run's ``error``: its class, what it means, the message, and the stage it failed in."""
    failed = next((r for r in reversed(provenance) if r.get("cache") == "failed"), None)
    if isinstance(exc, KeyboardInterrupt):
        kind, message = "interrupted", f"the run was interrupted{_signal_name(exc)}; nothing was kept but this record"
    elif isinstance(exc, InputError):  # the file apart, below: the message is what is wrong and what to do
        kind, message = ERROR_KINDS["InputError"], f"{exc.problem} {exc.fix}"
    elif isinstance(exc, HeadmodelError):
        kind, message = ERROR_KINDS.get(type(exc).__name__, "error"), exc.user_message()
    else:
        kind, message = "internal error", f"{type(exc).__name__}: {exc}"
    doc: dict[str, Any] = {"type": type(exc).__name__, "kind": kind, "message": message}
    doc["stage"] = failed.get("stage") if failed else None
    if isinstance(exc, InputError) and exc.file:
        doc["file"] = exc.file
    return doc


def _signal_name(exc: BaseException) -> str:
    signum = getattr(exc, "signum", None)
    if signum is None:
        return ""
    with contextlib.suppress(ValueError):
        return f" by {signal.Signals(signum).name}"
    return f" by signal {signum}"


def _warn_unused_stage_blocks(config: RunConfigBase, plan: Plan, run_doc: dict[str, Any]) -> None:
    """A warning for each ``stages.<name>`` block the run file sets for a stage no possible route runs
    (it has no effect); blocks for a stage of a route the run could fall back to are kept quietly."""
    for msg in plan.unused_stage_blocks(config):
        if msg not in run_doc["warnings"]:
            log.warning("%s", msg)
            run_doc["warnings"].append(msg)


@dataclass
class Preflight:
    """What :func:`preflight` found: the plan a run would take, the reading stages that checked the
    inputs, and the warnings a run would give before its first processing stage."""

    plan: Plan
    read_by: list[str]
    warnings: list[str]
    fallback: list[dict[str, Any]]

    def summary(self) -> str:
        p = self.plan
        text = f"Route {p.route.name} ({p.route.title}), accuracy class {p.accuracy_class}: {len(p.steps)} steps"
        text += f"; inputs read and checked by {', '.join(self.read_by)}." if self.read_by else "."
        for f in self.fallback:
            text += (f"\nA run falls back: {f['input']} is unusable ({f['reason']}), so route {f['from_route']} "
                     f"gives way to {f['to_route']} (accuracy {f['to_accuracy_class']}).")  # fmt: skip
        return text


def reader_failure(spec: StageSpec, args: dict[str, Any], exc: Exception) -> InputError:
    """A reading stage's unexpected error as what it is, an input it could not read: the input the
    error names (its path or file name in the message), else the stage's first."""
    files = [a.path for a in args.values() if isinstance(a, InputPath)]
    text = str(exc)
    named = next((f for f in files if str(f) in text or f.name in text), files[0] if files else None)
    return InputError(
        named,
        f"could not be read ({type(exc).__name__}: {text}).",
        "Check that the file is complete and of a format headmodel reads (README: 'Your own data'); the run's "
        "log has the details.",
    )


def _is_reader(spec: StageSpec) -> bool:
    """A stage that reads run inputs and nothing made by another stage (an input's own checks)."""
    needs = [need for _arg, need, _opt in spec.consumed_artifacts()]
    return not spec.sink and bool(needs) and all(n.startswith("input.") for n in needs)


def preflight(config: RunConfigBase) -> Preflight:
    """Everything a run of ``config`` checks before it processes anything, without writing anything:
    the plan, the inputs' existence, the output (writable, replaceable), and the inputs' own checks
    (the plan's reading stages run on them), with the run's fallback when a needed input is unusable.

    Raises
    ------
    PlanError, InputError, StageError : the errors a run would stop with, with the same messages.
    """
    plan = make_plan(config)
    output = Path(config.output).expanduser().resolve()
    _check_inputs(plan.inputs)
    _check_output_path(output)
    _check_output(output, plan.inputs)
    _check_writable(output)
    specs = load_stages()
    unusable: dict[str, str] = {}
    doc: dict[str, Any] = {}
    collector = _WarningCollector()
    with collector.collecting():
        while True:
            read_by: list[str] = []
            try:
                for step in plan.steps:
                    spec = specs[step.stage]
                    if not _is_reader(spec):
                        continue
                    args = {
                        arg: InputPath(plan.inputs[art[6:]].resolve(), art[6:]) if art else None
                        for arg, art in step.inputs.items()
                    }
                    kwargs: dict[str, Any] = {"params": step.params}
                    if spec.backends:
                        kwargs["backend"] = step.backend
                    try:
                        spec.func(**args, **kwargs)
                    except (InputError, StageError):
                        raise
                    except Exception as exc:  # as a run says it (_run_step)
                        raise reader_failure(spec, args, exc) from exc
                    read_by.append(spec.name)
                break
            except InputError as exc:
                new_plan = _fallback_plan(config, plan, exc, unusable, doc)
                if new_plan is None:
                    raise
                plan = new_plan
    warnings = list(dict.fromkeys([*plan.unused_stage_blocks(config), *collector.messages]))
    return Preflight(plan, read_by, warnings, doc.get("fallback", []))


def _set_route(store: dict[str, _Entry], plan: Plan) -> None:
    """The route the stages see (``plan.route``: the assembly records it and its accuracy class)."""
    route_info = {"name": plan.route.name, "accuracy_class": plan.accuracy_class, "title": plan.route.title}
    store["plan.route"] = _Entry(hash_json(route_info), value=route_info, loaded=True)


def _unusable_input(exc: InputError, plan: Plan) -> str | None:
    """Which of the plan's inputs the error is about (its file is the input or lies inside it)."""
    if exc.file is None:
        return None
    f = Path(exc.file).expanduser().resolve()
    for name, p in plan.inputs.items():
        q = Path(p).expanduser().resolve()
        if f == q or q in f.parents:
            return name
    return None


def _fallback_plan(
    config: RunConfigBase, plan: Plan, exc: InputError, unusable: dict[str, str], run_doc: dict[str, Any]
) -> Plan | None:
    """The next route's plan when an input the route needs is unusable (None: fail with ``exc``).

    Only the inputs a route *needs* fall back (an unusable optional input is an error the user should
    see); the run file can forbid it (``on_unusable_input: fail``) or force its route.
    """
    from pipeline.errors import PlanError
    from pipeline.planner import INPUT_LABELS

    name = _unusable_input(exc, plan)
    if config.on_unusable_input != "fallback" or config.route != "auto" or name not in plan.route.needs:
        return None
    unusable[name] = exc.problem.rstrip(".")
    try:
        new = make_plan(config, unusable=unusable)
    except PlanError as pe:
        log.error("no other route without %s:\n%s", INPUT_LABELS.get(name, name), pe.table)
        return None
    run_doc.setdefault("fallback", []).append(
        {
            "input": INPUT_LABELS.get(name, name),
            "reason": unusable[name],
            "from_route": plan.route.name,
            "from_accuracy_class": plan.accuracy_class,
            "to_route": new.route.name,
            "to_accuracy_class": new.accuracy_class,
        }
    )
    return new


def failed_dir(output: Path) -> Path:
    return output.with_name(output.name + ".failed")


def _keep_failure(staging: Path, output: Path, run_doc: dict[str, Any]) -> Path | None:
    """Keep only log.txt, run.json and report.html (what failed, and what ran before) of a failed run
    in <output>.failed/ (replacing an earlier one only when it holds nothing else); returns that
    folder, or None when it could not be kept."""
    kept = None
    with contextlib.suppress(OSError):
        for child in staging.iterdir():
            if child.name != "log.txt":
                shutil.rmtree(child) if child.is_dir() else child.unlink()
        try:  # the report of a failure must not hide the failure
            write_report(staging, run_doc)
        except Exception as exc:
            log.warning("report.html of the failed run not written: %s", exc)
        write_json_atomic(staging / RUN_RECORD, {**run_doc, "files": manifest(staging, exclude=(RUN_RECORD,))})
        dest = failed_dir(output)
        if replaceable(dest) is None:
            replace_dir(staging, dest)
            kept = dest
        else:
            log.warning("the failed run's record is not kept: %s holds files its run did not write", dest.name)
    if staging.exists():
        shutil.rmtree(staging, ignore_errors=True)
    return kept
