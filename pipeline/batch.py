"""Cohorts: one run per subject, locally or on a Dask cluster, resumable, with a summary table.

``headmodel batch cohort.yaml`` runs a base run file over many subjects::

    base: ct.yaml                  # the run file every subject starts from (relative to this file)
    output: runs/cohort            # one run folder per subject: runs/cohort/<id>/
    subjects:                      # an explicit list ...
      - id: s01
        inputs: {ct: data/s01/dicom}
        set: [stages.decimate.target_faces=20000]   # per-subject overrides, as `--set`
    pattern:                       # ... and/or every sub-folder of a directory
      root: data/ct                # each sub-folder is one subject (its name is the id) ...
      input: ct                    # ... given as this input (ct or scan)
      ids: folder                  # or hashed: pseudonyms (an id naming its patient is refused)
    executor:
      kind: local                  # local (a pool of worker processes) or dask (dask.distributed)
      jobs: 2
      scheduler: null              # dask: a scheduler address; null starts a LocalCluster for the batch
      memory_gb: null              # the memory the subjects may use at once; null: 80 % of what is free

Design (no scheduler of our own):

- **Isolation**: every subject runs in its own process (``python -m pipeline.batch worker``), which
  is handed its resolved run configuration on stdin (never written to disk: its input paths name
  patients) and writes its summary row; a subject that fails is recorded (error class, message, log path; no
  input path: see ``pipeline.privacy``) and
  the others go on; a worker killed mid-run (out of memory, a signal) loses that subject only,
  recorded as ``killed``. With ``dask`` the same worker process is launched from a Dask task, so the
  results are the same either way.
- **Resumable**: a subject whose run folder is complete (``run.json`` status ok), whose
  fingerprint — the hash of its resolved run configuration and of its inputs' content — matches the
  one recorded when it finished, and whose ``run.json`` was made by the code here (every stage's
  version and backend version, as the stage cache keys them) is
  skipped (``status: ok``, ``skipped: true``); the rest is redone.
- **Memory-aware**: a subject is started only while the running subjects' estimated peak memory
  (its last run's measured peak when known, else from its inputs' size) fits in the budget, so a
  24 GiB machine is not overrun; at least one subject always runs.
- **Progress** over the whole batch (done / failed / running, ETA) on stderr; per-subject logs
  are the runs' own ``log.txt`` (``<id>.failed/log.txt`` for failures); ``summary.csv`` and
  ``summary.json`` in the output root, written atomically after every subject.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import json
import logging
import os
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from pipeline.atomic import atomic_path, write_json_atomic
from pipeline.errors import ConfigError, ConfigProblem
from pipeline.memory import process_peak_rss_mib

__all__ = ["Cohort", "SubjectSpec", "load_cohort", "run_batch", "subject_specs"]

log = logging.getLogger("headmodel.batch")

SUMMARY_FIELDS = (
    "subject", "status", "skipped", "route", "accuracy_class", "checks", "checks_failed", "wall_s", "peak_rss_mib",
    "skin_faces", "skull_faces", "landmarks", "fallback", "error_class", "message", "log",
)  # fmt: skip
#: memory a subject needs beyond its data (the interpreter, VTK, the template), MiB; and per input MiB
BASE_MEMORY_MIB = 700.0
MEMORY_PER_INPUT_MIB = 14.0


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Subject(_Strict):
    """One subject of an explicit list."""

    id: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]*$", description="Folder name of its run (no paths).")
    inputs: dict[str, Any] = Field(
        default_factory=dict, description="Run-file `inputs` (paths relative to the cohort file)."
    )
    set: list[str] = Field(default_factory=list, description="Overrides as `--set KEY=VALUE` strings.")


class Pattern(_Strict):
    """Every sub-folder of ``root`` (matching ``glob``) is a subject; its name is the id (or a pseudonym)."""

    root: Path
    input: Literal["ct", "scan"] = "ct"
    glob: str = "*"
    ids: Literal["folder", "hashed"] = Field(
        "folder",
        description="'folder': the sub-folder's name is the subject id; 'hashed': 's-' and 10 hex digits of "
        "its SHA-256, for folders named after patients (ids name the run folders and the summary). A "
        "folder-name id holding the patient's name or ID from its DICOM header is refused.",
    )


class Executor(_Strict):
    """Where and how many subjects run at once: a local pool of worker processes or a Dask cluster."""

    kind: Literal["local", "dask"] = "local"
    jobs: int = Field(2, ge=1, description="Subjects at once (local) / Dask workers of a LocalCluster.")
    scheduler: str | None = Field(None, description="Dask scheduler address; none: a LocalCluster for the batch.")
    memory_gb: float | None = Field(None, gt=0, description="Memory budget of the running subjects (GB).")


class Cohort(_Strict):
    """A cohort file (module docstring)."""

    base: Path
    output: Path
    subjects: list[Subject] = Field(default_factory=list)
    pattern: Pattern | None = None
    executor: Executor = Field(default_factory=Executor)


@dataclass(frozen=True)
class SubjectSpec:
    """A subject ready to run: its id, resolved run configuration, run folder and state.

    The configuration has absolute paths; it is kept in memory and handed to its worker on stdin,
    never written (paths name patients). The batch keeps the subject's state in
    ``<output>/.subjects/<id>`` (``.row.json``, ``.done.json``).
    """

    id: str
    config: dict[str, Any]
    output: Path
    fingerprint: str
    memory_mib: float
    state: Path

    def state_file(self, suffix: str) -> Path:
        """A file of the batch's state for this subject.

        Parameters
        ----------
        suffix : str
            ``.row.json`` (the worker's summary row) or ``.done.json`` (the record of a complete subject).

        Returns
        -------
        pathlib.Path
            ``<output>/.subjects/<id><suffix>``.
        """
        return self.state.with_name(self.state.name + suffix)


def load_cohort(path: str | Path) -> tuple[Cohort, Path]:
    """Read and validate a cohort file.

    Parameters
    ----------
    path : str or pathlib.Path
        The cohort YAML file.

    Returns
    -------
    cohort : Cohort
        The validated cohort.
    folder : pathlib.Path
        The cohort file's folder, resolved (its relative paths are relative to it).

    Raises
    ------
    ConfigError
        Missing or unreadable file, not YAML, invalid keys (all listed), duplicate ids.

    Examples
    --------
    >>> cohort, folder = load_cohort("configs/cohort.yaml")  # doctest: +SKIP
    """
    from pipeline.config import load_yaml

    p = Path(path)
    if not p.is_file():
        raise ConfigError([ConfigProblem("", f"cohort file not found: {p}")], source=p)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError([ConfigProblem("", f"the cohort file cannot be read as text: {exc}")], source=p) from None
    data = load_yaml(text, p) or {}
    try:
        cohort = Cohort.model_validate(data)
    except ValidationError as exc:
        problems = [ConfigProblem(".".join(str(x) for x in e["loc"]), e["msg"]) for e in exc.errors()]
        raise ConfigError(problems, source=p) from None
    ids = [s.id for s in cohort.subjects]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise ConfigError([ConfigProblem("subjects", f"duplicate subject ids: {', '.join(dup)}")], source=p)
    return cohort, p.resolve().parent


def _absolute(value: Any, base: Path) -> Any:
    """Input paths (strings, nested in dicts) made absolute against ``base``."""
    if isinstance(value, dict):
        return {k: _absolute(v, base) for k, v in value.items()}
    if isinstance(value, str):
        q = Path(os.path.expanduser(value))
        return str(q if q.is_absolute() else (base / q).resolve())
    return value


def _input_bytes(paths: list[Path]) -> tuple[str, int]:
    """Content hash and total size of every file under the given inputs."""
    h = hashlib.sha256()
    size = 0
    for root in sorted(paths):
        files = [root] if root.is_file() else sorted(q for q in root.rglob("*") if q.is_file())
        for f in files:
            h.update(str(f.relative_to(root.parent)).encode())
            with open(f, "rb") as fh:
                for chunk in iter(lambda fh=fh: fh.read(1 << 20), b""):
                    h.update(chunk)
            size += f.stat().st_size
    return h.hexdigest(), size


def subject_specs(cohort: Cohort, folder: Path) -> list[SubjectSpec]:
    """Every subject's resolved run configuration with its fingerprint.

    The base run file is validated once; each subject (the explicit list, then the pattern's folders
    not already listed) gets the base with its own inputs (absolute paths), its run folder
    ``<output>/<id>`` and its overrides. The fingerprint hashes the resolved configuration and the
    content of its inputs; the memory estimate is :data:`BASE_MEMORY_MIB` plus
    :data:`MEMORY_PER_INPUT_MIB` per MiB of input.

    Parameters
    ----------
    cohort : Cohort
        The cohort.
    folder : pathlib.Path
        The cohort file's folder.

    Returns
    -------
    list of SubjectSpec
        One per subject, the explicit ones first.

    Raises
    ------
    ConfigError
        The base run file or a subject's run configuration is invalid (which subject, what), the pattern's
        root is not a folder or a folder name is not an id, the cohort has no subjects, or an id holds its
        patient's name or ID from the CT's DICOM header.
    """
    from pipeline.config import load_run_file, validate_run_dict

    base_path = (folder / cohort.base).resolve()
    base_cfg = load_run_file(base_path)  # validated once, paths absolute
    base = base_cfg.model_dump(mode="json", exclude={"stages"}, exclude_none=True)
    base["stages"] = base_cfg.stages.model_dump(mode="json", exclude_defaults=True)  # type: ignore[attr-defined]
    root = (folder / cohort.output).resolve()
    subjects = list(cohort.subjects)
    if cohort.pattern is not None:
        pr = (folder / cohort.pattern.root).resolve()
        if not pr.is_dir():
            raise ConfigError([ConfigProblem("pattern.root", f"not a folder: {pr}")])
        known = {s.id for s in subjects}
        hashed = cohort.pattern.ids == "hashed"
        for d in sorted(q for q in pr.glob(cohort.pattern.glob) if q.is_dir() and not q.name.startswith(".")):
            sid = "s-" + hashlib.sha256(d.name.encode()).hexdigest()[:10] if hashed else d.name
            if sid in known:
                continue
            try:
                subjects.append(Subject(id=sid, inputs={cohort.pattern.input: str(d)}))
            except ValidationError:
                raise ConfigError([ConfigProblem(
                    "pattern", f"the folder name '{d.name}' is not a subject id (letters, digits, '.', '_', '-'; "
                    "it names the run folder): rename the folder, or set pattern.ids: hashed",
                )]) from None  # fmt: skip
    if not subjects:
        raise ConfigError([ConfigProblem("subjects", "the cohort has no subjects (give `subjects` or `pattern`)")])
    _refuse_identifying_ids(subjects, folder)
    specs = []
    for s in subjects:
        data = dict(base)
        data["inputs"] = _absolute(s.inputs, folder)  # the subject's inputs, not the base's
        data["output"] = str(root / s.id)
        try:
            cfg = validate_run_dict(data, base_dir=folder, overrides=s.set, source=f"subject {s.id}")
        except ConfigError as exc:
            raise ConfigError([
                ConfigProblem(f"subjects.{s.id}.{p.path}", p.message, p.given_in) for p in exc.problems
            ]) from None  # fmt: skip
        present = [Path(p) for p in cfg.inputs.present().values()]
        missing = [str(p) for p in present if not p.exists()]
        ihash, size = _input_bytes([p for p in present if p.exists()])
        doc = cfg.model_dump(mode="json", exclude={"output", "cache"})
        fp = hashlib.sha256(json.dumps({"config": doc, "inputs": ihash, "missing": missing}, sort_keys=True,
                                       default=str).encode()).hexdigest()  # fmt: skip
        memory = BASE_MEMORY_MIB + MEMORY_PER_INPUT_MIB * size / 2**20
        resolved = cfg.model_dump(mode="json", exclude_unset=True)
        specs.append(SubjectSpec(s.id, resolved, root / s.id, fp, memory, root / ".subjects" / s.id))
    return specs


def _refuse_identifying_ids(subjects: list[Subject], folder: Path) -> None:
    """ConfigError for subjects whose id holds their patient's name or ID (from the DICOM header of their
    ``ct`` input): the id names the run folder and the summary's rows (``pipeline.privacy``)."""
    from pipeline.privacy import patient_identifier_in

    problems = []
    for s in subjects:
        ct = s.inputs.get("ct")
        if not isinstance(ct, str):
            continue
        what = patient_identifier_in(s.id, Path(_absolute(ct, folder)))
        if what:
            problems.append(ConfigProblem(
                f"subjects.{s.id}",
                f"the subject id holds the patient's {what} from its CT's DICOM header; ids name the run folders "
                "and the summary, which must not identify patients: give the subject an id that does not "
                "(subjects: [{id: ..., inputs: ...}]), or for a folder pattern set pattern.ids: hashed",
            ))  # fmt: skip
    if problems:
        raise ConfigError(problems)


# ------------------------------------------------------------------------------------ the worker


def run_one(config_doc: dict[str, Any], row_path: Path, subject: str) -> dict[str, Any]:
    """Run one subject in this process; write and return its summary row.

    A :class:`~pipeline.errors.HeadmodelError` is recorded in the row (class and first line of its
    message, redacted), an interruption as ``killed``; neither is raised.

    Parameters
    ----------
    config_doc : dict
        The subject's resolved run configuration (JSON form, absolute paths).
    row_path : pathlib.Path
        Where to write the row (JSON, atomically).
    subject : str
        The subject's id.

    Returns
    -------
    dict
        The row: ``subject``, ``status`` (``ok``, ``failed``, ``killed``), ``skipped``, ``wall_s``,
        ``peak_rss_mib`` (MiB), ``log`` and, for a run that finished, route, accuracy class, face and
        landmark counts, fallbacks and the truth summary; for a failure ``error_class`` and ``message``.
    """
    from pipeline.config import validate_run_dict
    from pipeline.errors import HeadmodelError
    from pipeline.privacy import Redactor, config_paths
    from pipeline.progress import Progress
    from pipeline.runner import execute, failed_dir

    t0 = time.perf_counter()
    row: dict[str, Any] = {"subject": subject, "status": "failed", "skipped": False}
    out = None
    red = Redactor(config_paths(config_doc))
    try:
        cfg = validate_run_dict(config_doc, base_dir=Path.cwd(), source=f"subject {subject}")
        out = Path(cfg.output)
        red = Redactor() if cfg.record_paths else Redactor(config_paths(cfg.model_dump(mode="json")))
        execute(cfg, progress=Progress("quiet"))
        row.update(_row_from_run(out))
        row["status"] = "ok"
        row["log"] = f"{out.name}/log.txt"  # relative to the cohort's output folder (paths name patients)
    except HeadmodelError as exc:
        row.update(error_class=type(exc).__name__, message=red.text(exc.user_message().splitlines()[0]))
        if out is not None:
            row["log"] = f"{failed_dir(out).name}/log.txt"
    except KeyboardInterrupt as exc:  # SIGTERM from the batch (it is stopping): recorded, the run cleaned up
        row.update(status="killed", error_class="Interrupted", message=f"stopped ({type(exc).__name__})")
    row["wall_s"] = round(time.perf_counter() - t0, 2)
    # the whole run's (the runner resets the high-water mark per stage), and not the driver's it was started
    # by, which ru_maxrss would report
    row["peak_rss_mib"] = round(process_peak_rss_mib(), 1)
    write_json_atomic(row_path, row)
    return row


def _row_from_run(out: Path) -> dict[str, Any]:
    """Route, class and key figures of a finished run folder (its run.json and model.json)."""
    run = json.loads((out / "run.json").read_text())
    model = json.loads((out / "model" / "model.json").read_text())
    meshes = model.get("meshes", {})

    def faces(name: str) -> int | None:
        n = (meshes.get(name) or {}).get("n_faces")
        return int(n) if n is not None else None

    skull = [faces(k) for k in meshes if k != "skin" and k != "muscles"]
    qc = run.get("qc") or {}
    row: dict[str, Any] = {
        "route": run["plan"]["route"],
        # the class the model may claim: the route's, lowered by its failed checks
        "accuracy_class": qc.get("accuracy_class", run["plan"]["accuracy_class"]),
        "checks": qc.get("status"),
        "checks_failed": ";".join(qc.get("failed", [])) or None,
        "skin_faces": faces("skin"),
        "skull_faces": sum(f for f in skull if f) or None,
        "landmarks": len(model.get("landmarks", {})),
        "fallback": ";".join(f"{f['from_route']}->{f['to_route']}" for f in run.get("fallback", [])) or None,
    }
    truth = out / "truth_errors.json"
    if truth.is_file():
        row.update(json.loads(truth.read_text()).get("summary", {}))
    return row


def _worker_command(spec: SubjectSpec, row_path: Path) -> list[str]:
    """The worker process's command line; its run configuration goes on stdin (:func:`_worker_input`)."""
    return [sys.executable, "-m", "pipeline.batch", "worker", "-", str(row_path), spec.id]


def _worker_input(spec: SubjectSpec) -> bytes:
    return json.dumps(spec.config).encode()


def _thread_env(jobs: int) -> dict[str, str]:
    """The cores shared out between the subjects at once: each run's own thread pools (per-part loops,
    VTK's SMP filters, BLAS and OpenMP) get ``cores // jobs`` threads, so that two subjects do not fight
    over two cores. BLAS matters most: OpenBLAS's idle threads spin, so two FEM surgery solves at once
    took 8.7 s (linear) and 32 s (corotational) each with its default threads, 3.4 and 9.3 s with one
    each (on 2 cores). Our loops and VTK's SMP filters here do not change results with the
    thread count; BLAS's changes the last bits (the FEM answer by ~5e-9 mm), the same for every subject
    of a cohort."""
    n = str(max(1, (os.cpu_count() or 1) // max(1, jobs)))
    blas = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
    return {"HEADMODEL_THREADS": n, "VTK_SMP_MAX_THREADS": n, **dict.fromkeys(blas, n)}


def _run_subprocess(cmd: list[str], env: dict[str, str] | None = None, stdin: bytes = b"") -> int:
    """Run a worker process to the end (for a Dask task); its return code."""
    full = {**os.environ, **(env or {})}
    return subprocess.run(
        cmd, input=stdin, env=full, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=False
    ).returncode


# ------------------------------------------------------------------------------------ the batch


def _done(spec: SubjectSpec, echo: Callable[[str], None] | None = None) -> dict[str, Any] | None:
    """The recorded row of a subject whose outputs are complete and current, else None (``echo``: says
    why a complete subject is not current when its code changed)."""
    mark = spec.state_file(".done.json")
    run = spec.output / "run.json"
    if not (mark.is_file() and run.is_file()):
        return None
    try:
        doc = json.loads(mark.read_text())
        record = json.loads(run.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if doc.get("fingerprint") != spec.fingerprint or record.get("status") != "ok":
        return None
    changed = _code_changes(record) or _plan_changes(spec.config, record)
    if changed:
        (echo or log.info)(f"  {spec.id}: made by other code ({'; '.join(changed)}); it runs again")
        return None
    return dict(doc["row"], skipped=True)


def _code_changes(record: dict[str, Any]) -> list[str]:
    """What differs between the code that made a run (its ``run.json``, parsed) and the code here.

    A stage whose version, or whose backend's version, differs from the one
    recorded: what the stage cache keys on besides parameters and inputs (the
    fingerprint's part), so a redone subject gets what the cache would give a
    fresh run. Empty when the run is current; an unreadable record counts as
    changed. Loads the stage registry (~2 s of imports, once per batch).
    """
    from pipeline.stage import load_stages

    try:
        steps = list(record["stages"])
    except (KeyError, TypeError):
        return ["its run.json has no stage record"]
    registry = load_stages()
    out = []
    for step in steps:
        spec = registry.get(step.get("stage"))
        if spec is None:
            out.append(f"stage {step.get('stage')} no longer exists")
        elif spec.version != step.get("version"):
            out.append(f"{spec.name} version {step.get('version')} -> {spec.version}")
        elif step.get("backend"):
            now = next((b.version() for b in spec.backends if b.name == step["backend"]), None)
            if now != step.get("backend_version"):
                out.append(f"{spec.name}'s backend {step['backend']} {step.get('backend_version')} -> {now}")
    return out


def _plan_changes(config_doc: dict[str, Any], record: dict[str, Any]) -> list[str]:
    """What the plan for ``config_doc`` makes now that the recorded run's plan (its ``run.json``) did not.

    A route given a new stage, or a new target, leaves the stage versions as they were but the
    subject's outputs short of what a fresh run makes. Compared by artefact, not by stage, so that a
    run that fell back to another stage for the same artefact (a failed backend) is still current.
    """
    from pipeline.config import validate_run_dict
    from pipeline.errors import HeadmodelError
    from pipeline.planner import make_plan

    before = record.get("plan") or {}
    made = {o for step in before.get("steps", []) for o in step.get("outputs", [])}
    if not made:
        return ["its run.json has no plan record"]
    try:
        plan = make_plan(validate_run_dict(config_doc, base_dir=Path.cwd()))
    except HeadmodelError as exc:
        return [f"its run file does not plan now ({exc.user_message().splitlines()[0]})"]
    out = []
    if before.get("route") and before["route"] != plan.route.name:
        out.append(f"route {before['route']} -> {plan.route.name}")
    new = sorted({o for step in plan.steps for o in step.outputs} - made)
    if new:
        out.append(f"the plan now also makes {', '.join(new)}")
    return out


def _memory_budget_mib(executor: Executor) -> float:
    if executor.memory_gb is not None:
        return executor.memory_gb * 1024.0
    try:
        with open("/proc/meminfo") as f:
            info = {ln.split(":")[0]: float(ln.split()[1]) for ln in f if ":" in ln}
        return 0.8 * info["MemAvailable"] / 1024.0
    except (OSError, KeyError, ValueError):
        return 8 * 1024.0


def _eta(done: int, total: int, elapsed: float) -> str:
    if not done or done >= total:
        return "-"
    s = elapsed / done * (total - done)
    return f"{int(s // 60)}m{int(s % 60):02d}s"


def run_batch(
    cohort_path: str | Path,
    *,
    jobs: int | None = None,
    executor: Literal["local", "dask"] | None = None,
    scheduler: str | None = None,
    echo: Callable[[str], None] | None = None,
    resume: bool = True,
) -> list[dict[str, Any]]:
    """Run a cohort; returns the summary rows (also written to ``summary.csv``/``summary.json``).

    ``jobs``, ``executor``, ``scheduler`` override the cohort file's ``executor`` section. With
    ``resume`` False every subject runs again, complete or not (its stages still come from the stage
    cache where nothing changed): what a regression wants, whose point is the code's current answer.
    The cohort's output folder is locked (:class:`~pipeline.folders.FolderLock`) while the batch runs.

    Parameters
    ----------
    cohort_path : str or pathlib.Path
        The cohort YAML file.
    jobs : int, optional
        Subjects at once.
    executor : {'local', 'dask'}, optional
        Worker processes started here, or Dask tasks.
    scheduler : str, optional
        A Dask scheduler's address (``dask`` only; none starts a LocalCluster).
    echo : callable (str) -> None, optional
        Where progress lines go (stderr by default).
    resume : bool, optional
        Skip subjects whose run folder is complete and current.

    Returns
    -------
    list of dict
        The summary rows of the subjects run or skipped, in the cohort's order (see :func:`run_one`).

    Raises
    ------
    ConfigError
        An invalid cohort file or subject configuration (before anything runs), or ``dask`` without
        the ``cluster`` extra.
    InputError
        Another batch holds the cohort's output folder.

    Examples
    --------
    >>> rows = run_batch("configs/cohort.yaml", jobs=2)  # doctest: +SKIP
    >>> [r["status"] for r in rows]  # doctest: +SKIP
    ['ok', 'ok', 'failed']
    """
    cohort, folder = load_cohort(cohort_path)
    ex = cohort.executor.model_copy(
        update={k: v for k, v in {"jobs": jobs, "kind": executor, "scheduler": scheduler}.items() if v is not None}
    )
    echo = echo or (lambda msg: print(msg, file=sys.stderr, flush=True))
    specs = subject_specs(cohort, folder)
    root = specs[0].output.parent
    from pipeline.folders import FolderLock

    with FolderLock(root, "the cohort's output folder"):
        return _run_locked(specs, ex, root, echo, resume)


def _run_locked(
    specs: list[SubjectSpec], ex: Executor, root: Path, echo: Callable[[str], None], resume: bool
) -> list[dict[str, Any]]:
    rows: dict[str, dict[str, Any]] = {}
    todo: list[SubjectSpec] = []
    root.mkdir(parents=True, exist_ok=True)
    for s in specs:
        # a subject's resolved run file names its inputs' paths: none is kept here (one left over is removed)
        s.state_file(".yaml").unlink(missing_ok=True)
        prev = _done(s, echo) if resume else None
        if prev is not None:
            rows[s.id] = prev
        else:
            todo.append(s)
    echo(f"headmodel batch: {len(specs)} subjects, {len(rows)} complete and current, {len(todo)} to run "
         f"({ex.kind}, {ex.jobs} at once) -> {root}")  # fmt: skip
    _write_summary(root, specs, rows)
    if todo:
        launch = _DaskLauncher(ex) if ex.kind == "dask" else _LocalLauncher(ex)
        try:
            _schedule(todo, ex, launch, rows, root, specs, echo)
        finally:
            launch.close()
    failed = [r["subject"] for r in rows.values() if r["status"] != "ok"]
    echo(f"headmodel batch: {len(rows) - len(failed)} ok, {len(failed)} failed"
         + (f" ({', '.join(failed)})" if failed else "") + f"; summary: {root / 'summary.csv'}")  # fmt: skip
    return [rows[s.id] for s in specs if s.id in rows]


def _schedule(
    todo: list[SubjectSpec],
    ex: Executor,
    launch: Any,
    rows: dict[str, dict[str, Any]],
    root: Path,
    specs: list[SubjectSpec],
    echo: Callable[[str], None],
) -> None:
    budget = _memory_budget_mib(ex)
    previous = _previous_peaks(root)
    pending = list(todo)
    running: dict[str, tuple[SubjectSpec, Any, float]] = {}
    t0 = time.perf_counter()
    total, finished = len(todo), 0
    while pending or running:
        # start what fits: the running subjects' estimated peaks within the budget (at least one runs)
        while pending and len(running) < ex.jobs:
            spec = pending[0]
            need = previous.get(spec.id, spec.memory_mib)
            used = sum(m for _s, _h, m in running.values())
            if running and used + need > budget:
                break
            pending.pop(0)
            row_path = spec.state_file(".row.json")
            row_path.parent.mkdir(parents=True, exist_ok=True)
            row_path.unlink(missing_ok=True)
            running[spec.id] = (spec, launch.start(spec, row_path), need)
            echo(f"  start {spec.id} (est. {need:.0f} MiB)")
        for sid, (spec, handle, _need) in list(running.items()):
            code = launch.poll(handle)
            if code is None:
                continue
            del running[sid]
            finished += 1
            row = _read_row(spec, code)
            rows[sid] = row
            if row["status"] == "ok":
                done = {"fingerprint": spec.fingerprint, "row": row}
                write_json_atomic(spec.state_file(".done.json"), done)
            _write_summary(root, specs, rows)
            n_fail = sum(1 for r in rows.values() if r["status"] != "ok" and not r.get("skipped"))
            echo(f"  {row['status']:<6} {sid} ({row.get('wall_s', '-')} s"
                 + (f": {row.get('error_class')}: {row.get('message')}" if row["status"] != "ok" else "")
                 + f") [{finished}/{total} done, {n_fail} failed, {len(running)} running, "
                 f"ETA {_eta(finished, total, time.perf_counter() - t0)}]")  # fmt: skip
        time.sleep(0.2)


def _read_row(spec: SubjectSpec, code: int) -> dict[str, Any]:
    row_path = spec.state_file(".row.json")
    if row_path.is_file():
        try:
            return dict(json.loads(row_path.read_text()))
        except json.JSONDecodeError:
            pass
    how = f"killed by signal {-code}" if code < 0 else f"exited with code {code} before writing its result"
    return {
        "subject": spec.id, "status": "killed" if code < 0 else "failed", "skipped": False,
        "error_class": "WorkerDied", "message": f"the worker process {how}; a re-run redoes this subject",
        "log": f"{spec.output.name}.failed/log.txt",  # relative to the cohort's output (paths name patients)
    }  # fmt: skip


def _previous_peaks(root: Path) -> dict[str, float]:
    """Measured peak memory (MiB, + 20 %) per subject from the last summary, for the memory estimate."""
    try:
        rows = json.loads((root / "summary.json").read_text())["subjects"]
    except (OSError, json.JSONDecodeError, KeyError):
        return {}
    return {r["subject"]: 1.2 * float(r["peak_rss_mib"]) for r in rows if r.get("peak_rss_mib")}


def _write_summary(root: Path, specs: list[SubjectSpec], rows: dict[str, dict[str, Any]]) -> None:
    ordered = [rows[s.id] for s in specs if s.id in rows]
    extra = sorted({k for r in ordered for k in r} - set(SUMMARY_FIELDS))
    fields = [*SUMMARY_FIELDS, *extra]
    write_json_atomic(root / "summary.json", {"headmodel_batch": 1, "subjects": ordered, "pending": [
        s.id for s in specs if s.id not in rows]})  # fmt: skip
    with atomic_path(root / "summary.csv") as tmp, open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        w.writeheader()
        for r in ordered:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in fields})


class _LocalLauncher:
    """Worker processes started directly (a killed one is that subject's loss only)."""

    def __init__(self, ex: Executor):
        self.env = {**os.environ, **_thread_env(ex.jobs)}
        self.running: list[subprocess.Popen[bytes]] = []

    def start(self, spec: SubjectSpec, row_path: Path) -> subprocess.Popen[bytes]:
        cmd = _worker_command(spec, row_path)
        proc = subprocess.Popen(
            cmd, env=self.env, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        assert proc.stdin is not None
        with contextlib.suppress(BrokenPipeError):
            proc.stdin.write(_worker_input(spec))
        proc.stdin.close()
        self.running.append(proc)
        return proc

    def poll(self, handle: subprocess.Popen[bytes]) -> int | None:
        return handle.poll()

    def close(self) -> None:
        """Stop the workers still running (the batch itself is stopping): SIGTERM, which each handles
        as an interrupt (its run's temporary files removed), then SIGKILL after 30 s."""
        alive = [p for p in self.running if p.poll() is None]
        for p in alive:
            p.terminate()
        for p in alive:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()


class _DaskLauncher:
    """Each subject a Dask task that runs the same worker process on a Dask worker."""

    def __init__(self, ex: Executor):
        try:
            import dask
            from dask.distributed import Client, LocalCluster
        except ImportError:
            raise ConfigError(
                [ConfigProblem("executor.kind", "dask needs the `cluster` extra: pip install 'headmodel[cluster]'")]
            ) from None
        # a task whose worker dies is not retried elsewhere: that subject is lost, the batch goes on
        dask.config.set({"distributed.scheduler.allowed-failures": 0})
        # Dask's nannies pin OMP/MKL/OpenBLAS to one thread in their workers; a subject's process is a
        # whole run, threaded as it would be locally (and with the same round-off as the local executor)
        dask.config.set({"distributed.nanny.pre-spawn-environ": {}})
        self.env = _thread_env(ex.jobs)
        self.cluster = None
        if ex.scheduler:
            self.client = Client(ex.scheduler)
        else:
            self.cluster = LocalCluster(
                n_workers=ex.jobs, threads_per_worker=1, processes=True, dashboard_address=None, memory_limit=0
            )
            self.client = Client(self.cluster)

    def start(self, spec: SubjectSpec, row_path: Path) -> Any:
        return self.client.submit(_run_subprocess, _worker_command(spec, row_path), self.env, _worker_input(spec),
                                  key=f"subject-{spec.id}-{time.time_ns()}", pure=False)  # fmt: skip

    def poll(self, fut: Any) -> int | None:
        if not fut.done():
            return None
        try:
            return int(fut.result())
        except Exception:  # the Dask worker died (KilledWorker) or the task failed to start
            return -9

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def _main(argv: list[str]) -> int:
    from pipeline.errors import signals_as_interrupts

    if len(argv) == 4 and argv[0] == "worker" and argv[1] == "-":
        with signals_as_interrupts():
            run_one(json.loads(sys.stdin.buffer.read()), Path(argv[2]), argv[3])
        return 0
    print("usage: python -m pipeline.batch worker - ROW_JSON SUBJECT  (the run configuration as JSON on stdin)",
          file=sys.stderr)  # fmt: skip
    return 2


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
