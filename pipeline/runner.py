"""Execute a plan: content-addressed cache, provenance, progress, atomic output.

How a run goes
--------------
1. The plan is made (or given) and inputs are checked to exist.
2. Everything is written into a staging folder beside the output
   (``.<name>.tmp-XXXX``): ``log.txt`` from the first line, then the stages'
   outputs, then ``run.json``.
3. Each step's cache key is a digest of (stage, stage version, backend and its
   version, parameters, digests of its inputs). A hit serves the outputs from
   the cache without loading them until a later step that really runs needs
   them; so changing one parameter re-runs only the steps downstream of it.
4. On success the staging folder replaces the output folder atomically
   (``renameat2(RENAME_EXCHANGE)`` where the kernel has it). On failure the
   previous output stays untouched and ``<output>.failed/`` receives only
   ``log.txt``, ``run.json`` and ``report.html`` (never a half-written model).

Inputs are only ever read. An output folder that exists but is not a headmodel
run folder is refused rather than replaced.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import json
import logging
import os
import platform
import shutil
import sys
import tempfile
import time
import traceback
import uuid
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

from pipeline.artifacts import load_artifact, save_artifact
from pipeline.atomic import write_json_atomic
from pipeline.config import RunConfigBase
from pipeline.data import InputPath, content_hash, hash_json
from pipeline.errors import HeadmodelError, InputError, StageError
from pipeline.memory import peak_rss_mib, reset_peak
from pipeline.planner import Plan, Step, make_plan
from pipeline.privacy import Redactor, config_paths
from pipeline.progress import Progress
from pipeline.report import write_report
from pipeline.stage import StageSpec, load_stages
from pipeline.toolkit_logs import install_toolkit_log_routing

__all__ = ["RunResult", "StageCache", "default_cache_dir", "execute"]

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


def default_cache_dir() -> Path:
    env = os.environ.get("HEADMODEL_CACHE")
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "headmodel"


# --------------------------------------------------------------------- cache


class StageCache:
    """Stage results stored by key under ``root/<stage>/<key>/``.

    An entry is complete when its ``meta.json`` exists; entries are written to
    a temporary folder and renamed, so a crash never leaves a half entry that
    looks complete.
    """

    def __init__(self, root: Path | None, enabled: bool = True):
        self.root = Path(root) if root is not None else default_cache_dir()
        self.enabled = enabled

    def _dir(self, stage: str, key: str) -> Path:
        return self.root / stage / key

    def lookup(self, stage: str, key: str) -> dict[str, Any] | None:
        if not self.enabled:
            return None
        meta = self._dir(stage, key) / "meta.json"
        try:
            return json.loads(meta.read_text())  # type: ignore[no-any-return]
        except (OSError, ValueError):
            return None

    def load(self, stage: str, key: str, artifact: str) -> Any:
        return load_artifact(self._dir(stage, key) / artifact)

    def store(
        self,
        stage: str,
        key: str,
        outputs: dict[str, Any],
        meta: dict[str, Any],
        files: tuple[Path, list[str]] | None = None,
    ) -> None:
        """Store a stage's outputs and meta; ``files`` (a folder, paths relative to it): a sink's files."""
        if not self.enabled:
            return
        final = self._dir(stage, key)
        if final.exists():
            return
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".tmp-", dir=final.parent))
        try:
            for name, obj in outputs.items():
                save_artifact(obj, tmp / name)
            if files is not None:
                src, rel = files
                for r in rel:
                    (tmp / "files" / r).parent.mkdir(parents=True, exist_ok=True)
                    shutil.copy2(src / r, tmp / "files" / r)
                meta = {**meta, "files": rel}
            (tmp / "meta.json").write_text(json.dumps(meta, indent=1, default=str))
            os.rename(tmp, final)
        except OSError as exc:
            # a full disk or a race with another run: the result is still valid, only not cached
            log.warning("could not cache %s (%s); continuing without caching it", stage, exc)
            shutil.rmtree(tmp, ignore_errors=True)

    def restore_files(self, stage: str, key: str, rel: list[str], dest: Path) -> bool:
        """Copy a sink's cached files into ``dest``; False (nothing copied, the entry dropped) when one is
        missing."""
        src = self._dir(stage, key) / "files"
        if not all((src / r).is_file() for r in rel):
            shutil.rmtree(self._dir(stage, key), ignore_errors=True)  # so that the next run stores it anew
            return False
        for r in rel:
            (dest / r).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src / r, dest / r)
        return True

    def clear(self) -> int:
        """Delete every cache entry; returns the number of bytes freed."""
        freed = self.size_bytes()
        if self.root.exists():
            shutil.rmtree(self.root)
        return freed

    def size_bytes(self) -> int:
        if not self.root.exists():
            return 0
        return sum(f.stat().st_size for f in self.root.rglob("*") if f.is_file())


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


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux renameat2 RENAME_EXCHANGE); False if unsupported."""
    if sys.platform != "linux":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    rc = fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange)
    return rc == 0


def _replace_dir(staging: Path, output: Path) -> None:
    """Move ``staging`` to ``output``, replacing it; the old content is removed after."""
    if output.exists():
        if _exchange(staging, output):
            shutil.rmtree(staging)  # staging now holds the old run
            return
        old = output.with_name(f".{output.name}.old-{uuid.uuid4().hex[:8]}")
        os.rename(output, old)
        os.rename(staging, output)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(staging, output)


def _check_output(output: Path, inputs: dict[str, Path]) -> None:
    if output.exists():
        if not output.is_dir():
            raise InputError(output, "the output path exists and is a file.", "Choose a folder path for `output`.")
        if any(output.iterdir()) and not (output / "run.json").exists():
            raise InputError(
                output,
                "the output folder exists, is not empty and is not a headmodel run folder (no run.json); "
                "headmodel will not replace it.",
                "Choose a new `output` folder (e.g. --set output=runs/new) or empty this one yourself.",
            )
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


def _check_inputs(inputs: dict[str, Path]) -> None:
    from pipeline.planner import INPUT_LABELS

    for name, p in inputs.items():
        if not p.exists():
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


def _run_step(
    index: int,
    step: Step,
    spec: StageSpec,
    store: dict[str, _Entry],
    cache: StageCache,
    staging: Path,
    progress: Progress,
    total: int,
) -> dict[str, Any]:
    params_json = step.params.model_dump(mode="json")
    in_hashes = {arg: store[art].hash for arg, art in step.inputs.items() if art}
    backend_version = spec.backend(step.backend).version() if step.backend else ""
    key = hash_json(
        {
            "stage": spec.name,
            "version": spec.version,
            "backend": step.backend,
            "backend_version": backend_version,
            "params": params_json,
            "inputs": in_hashes,
        }
    )
    record: dict[str, Any] = {
        "stage": spec.name,
        "version": spec.version,
        "backend": step.backend,
        "backend_version": backend_version,
        "params": params_json,
        "inputs": {arg: {"artifact": art, "hash": in_hashes.get(arg)} for arg, art in step.inputs.items()},
        "key": key,
    }
    progress.stage_start(index, total, spec.name)
    t0 = time.perf_counter()
    cache_files = spec.sink and spec.cache_files
    meta = None if spec.sink and not cache_files else cache.lookup(spec.name, key)
    if meta is not None and cache_files and not cache.restore_files(spec.name, key, meta.get("files", []), staging):
        meta = None  # a damaged entry: make the files again
    if meta is not None and all(o in meta["outputs"] for o in spec.produces):
        for out in spec.produces:
            store[out] = _Entry(meta["outputs"][out], loader=lambda o=out: cache.load(spec.name, key, o))
        for w in meta.get("warnings", []):
            log.warning("(cached %s) %s", spec.name, w)
        log.info("stage %s: served from cache (key %s)", spec.name, key[:12])
        record.update(
            cache="hit",
            outputs=meta["outputs"],
            wall_s=round(time.perf_counter() - t0, 4),
            compute_wall_s=meta.get("wall_s"),
            peak_rss_mib=meta.get("peak_rss_mib"),
            warnings=meta.get("warnings", []),
            summary=meta.get("summary", {}),
        )
        progress.stage_end(index, total, spec.name, record["wall_s"], cached=True)
        return record

    log.info("stage %s: running (backend %s, key %s)", spec.name, step.backend or "-", key[:12])
    collector = _WarningCollector()
    before = _listing(staging) if cache_files else {}
    try:
        with collector.collecting(), _PeakMemory() as mem:
            args = {arg: (store[art].get() if art else None) for arg, art in step.inputs.items()}
            kwargs: dict[str, Any] = {"params": step.params}
            if spec.backends:
                kwargs["backend"] = step.backend
            if spec.sink:
                kwargs["out_dir"] = staging
            result = spec.func(**args, **kwargs)
    except HeadmodelError as exc:
        progress.stage_end(index, total, spec.name, time.perf_counter() - t0, cached=False, ok=False)
        log.error("stage %s failed: %s", spec.name, exc.user_message(), extra=FILE_ONLY)
        if isinstance(exc, InputError | StageError):
            raise
        raise StageError(spec.name, step.backend, exc) from exc
    except Exception as exc:
        progress.stage_end(index, total, spec.name, time.perf_counter() - t0, cached=False, ok=False)
        raise StageError(spec.name, step.backend, exc) from exc
    wall = time.perf_counter() - t0
    outs = result if len(spec.produces) > 1 else (result,)
    if not isinstance(outs, tuple) or len(outs) != len(spec.produces):
        raise StageError(
            spec.name, step.backend, f"returned {type(result).__name__}, expected {len(spec.produces)} outputs"
        )
    out_objs = dict(zip(spec.produces, outs, strict=True))
    out_hashes = {}
    for name, obj in out_objs.items():
        h = content_hash(obj)
        out_hashes[name] = h
        store[name] = _Entry(h, value=obj, loaded=True)
    summary = _summary(out_objs)
    cache_state = "off" if ((spec.sink and not cache_files) or not cache.enabled) else "miss"
    if cache_state == "miss":
        written = None
        if cache_files:
            after = _listing(staging)
            written = (staging, sorted(r for r, stat in after.items() if before.get(r) != stat))
        cache.store(
            spec.name,
            key,
            out_objs,
            {
                "stage": spec.name,
                "outputs": out_hashes,
                "wall_s": round(wall, 4),
                "peak_rss_mib": round(mem.peak_mib, 1),
                "warnings": collector.messages,
                "summary": summary,
            },
            files=written,
        )
    record.update(
        cache=cache_state,
        outputs=out_hashes,
        wall_s=round(wall, 4),
        peak_rss_mib=round(mem.peak_mib, 1),
        warnings=collector.messages,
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
    """
    t_start = time.perf_counter()
    progress = progress or Progress("quiet")
    specs = load_stages()
    plan = plan or make_plan(config)
    output = Path(config.output).expanduser().resolve()
    if cache is None:
        cache = StageCache(config.cache.dir, enabled=config.cache.enabled)
    _check_inputs(plan.inputs)
    _check_output(output, plan.inputs)
    output.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{output.name}.tmp-", dir=output.parent))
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
        "stages": result.provenance,
    }
    try:
        with _LogFile(staging / "log.txt", red):
            log.info("headmodel run -> %s", output)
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
                try:
                    for i, step in enumerate(plan.steps, 1):
                        rec = _run_step(i, step, specs[step.stage], store, cache, staging, progress, len(plan.steps))
                        result.provenance.append(rec)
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
            run_doc["status"] = "ok"
            run_doc["wall_s"] = round(result.seconds, 3)
            log.info("run finished in %.2f s", result.seconds)
            public = red.doc(run_doc)  # what run.json and the report may say (no paths)
            try:  # a report that cannot be written must not cost the run
                write_report(staging, public)
            except Exception as exc:
                log.warning("report.html not written: %s", exc)
        write_json_atomic(staging / "run.json", public)
        _replace_dir(staging, output)
        stale = failed_dir(output)
        if stale.exists():  # an earlier failure's log no longer describes this output
            shutil.rmtree(stale, ignore_errors=True)
    except BaseException as exc:
        run_doc["status"] = "failed"
        run_doc["error"] = {
            "type": type(exc).__name__,
            "message": exc.user_message() if isinstance(exc, HeadmodelError) else str(exc),
        }
        _keep_failure(staging, output, red.doc(run_doc))
        progress.finished(str(output), time.perf_counter() - t_start, ok=False, message=run_doc["error"]["message"])
        raise
    progress.finished(str(output), result.seconds, ok=True)
    return result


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


def _keep_failure(staging: Path, output: Path, run_doc: dict[str, Any]) -> None:
    """Keep only log.txt, run.json and report.html (what failed, and what ran before) of a failed run
    in <output>.failed/."""
    with contextlib.suppress(OSError):
        for child in staging.iterdir():
            if child.name != "log.txt":
                shutil.rmtree(child) if child.is_dir() else child.unlink()
        write_json_atomic(staging / "run.json", run_doc)
        try:  # the report of a failure must not hide the failure
            write_report(staging, run_doc)
        except Exception as exc:
            log.warning("report.html of the failed run not written: %s", exc)
        dest = failed_dir(output)
        if dest.exists():
            shutil.rmtree(dest)
        os.rename(staging, dest)
    if staging.exists():
        shutil.rmtree(staging, ignore_errors=True)
