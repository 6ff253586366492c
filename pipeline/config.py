"""Pydantic models of the YAML run file.

A run file says what data exists (``inputs``), where the run goes
(``output``), which route to take (``route``: ``auto`` or a named route),
per-stage parameters (``stages.<stage>.<param>``) and what to simulate
(``simulate``). Unknown keys are errors everywhere; all problems are reported
at once, each with its dotted path.

Paths
-----
Relative paths **inside a run file** are relative to the run file's folder (a
run file travels with its data); relative paths given with ``--set`` on the
command line are relative to the current directory. ``~`` is expanded.

The ``stages`` section is built from the stage registry: every registered
stage contributes its ``Params`` model, so the schema always matches the code.
"""

from __future__ import annotations

import difflib
import functools
import os
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model, model_validator

from pipeline.errors import ConfigError, ConfigProblem

__all__ = [
    "ROUTE_NAMES",
    "RunConfig",
    "load_run_file",
    "load_yaml",
    "parse_overrides",
    "problems_from_validation",
    "run_config_model",
    "validate_run_dict",
]

ROUTE_NAMES = ("ct", "scan_ceph", "ceph_photo", "scan", "photos")


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


# ---------------------------------------------------------------------- inputs


class Cephalograms(Strict):
    """Lateral and PA cephalograms with their 2D landmark files and geometry."""

    lateral: Path | None = Field(None, description="Lateral cephalogram (DICOM, 16-bit PNG or TIFF).")
    pa: Path | None = Field(None, description="Postero-anterior (frontal) cephalogram.")
    lateral_landmarks: Path | None = Field(
        None, description="2D landmarks on the lateral image (ISBI txt, labelme JSON, CSV)."
    )
    pa_landmarks: Path | None = Field(None, description="2D landmarks on the PA image.")
    lateral_geometry: Path | None = Field(
        None,
        description="Sidecar JSON of the lateral view's geometry (pixel_mm, source distances, ear_rod_px, "
        "or a full source/film description); default: the DICOM header and the stage's parameters.",
    )
    pa_geometry: Path | None = Field(None, description="Sidecar JSON of the PA view's geometry.")


class Photos(Strict):
    """Frontal and profile face photographs with optional feature-point files."""

    frontal: Path | None = Field(None, description="Frontal face photo.")
    profile: Path | None = Field(None, description="Profile (side) face photo.")
    frontal_points: Path | None = Field(
        None,
        description="The 63 feature points on the frontal photo (CSV name,x_px,y_px / JSON / labelme / iBUG 68 "
        ".pts); without them MediaPipe detects them (the 'photo' extra).",
    )
    profile_points: Path | None = Field(
        None, description="Profile landmarks on the profile photo (CSV/JSON); without them, traced by curvature."
    )
    mask: Path | None = Field(None, description="Head mask for the profile photo (PNG, non-zero = head).")


class Inputs(Strict):
    """What data exists for this subject. All optional; the planner picks the route."""

    ct: Path | None = Field(
        None, description="Folder with a head CT DICOM series, or one CT volume file in HU (.nrrd, .nii.gz, .mha)."
    )
    scan: Path | None = Field(None, description="Surface scan of the face/head (PLY, OBJ, STL, VTP).")
    cephalograms: Cephalograms = Field(default_factory=Cephalograms)
    photos: Photos = Field(default_factory=Photos)
    landmarks: Path | None = Field(
        None, description="User landmarks (3D Slicer .mrk.json or .fcsv, or CSV) overriding automatic ones, by name."
    )
    truth: Path | None = Field(
        None,
        description="A synthetic phantom's truth/ folder (from `headmodel phantom`): the run also writes "
        "truth_errors.json (the model against the exact surfaces and landmarks), for regression and cohorts.",
    )

    def present(self) -> dict[str, Path]:
        """The inputs given, by input artefact name.

        Returns
        -------
        dict of str to pathlib.Path
            Input artefact name without ``input.`` (``ct``, ``ceph_lateral``, ``photo_frontal_points``, ...)
            to its path, for the inputs that are not None.
        """
        out: dict[str, Path] = {}
        for name, p in (
            ("ct", self.ct),
            ("scan", self.scan),
            ("ceph_lateral", self.cephalograms.lateral),
            ("ceph_pa", self.cephalograms.pa),
            ("ceph_lateral_landmarks", self.cephalograms.lateral_landmarks),
            ("ceph_pa_landmarks", self.cephalograms.pa_landmarks),
            ("ceph_lateral_geometry", self.cephalograms.lateral_geometry),
            ("ceph_pa_geometry", self.cephalograms.pa_geometry),
            ("photo_frontal", self.photos.frontal),
            ("photo_frontal_points", self.photos.frontal_points),
            ("photo_profile", self.photos.profile),
            ("photo_profile_points", self.photos.profile_points),
            ("photo_mask", self.photos.mask),
            ("landmarks", self.landmarks),
            ("truth", self.truth),
        ):
            if p is not None:
                out[name] = p
        return out


# -------------------------------------------------------------------- simulate

Vec3 = tuple[float, float, float]
Fraction = Annotated[float, Field(ge=0.0, le=1.0)]
EXPRESSION_PRESETS = ("smile", "anger", "sadness", "surprise")


class Jaw(Strict):
    """Mandible motion in the head frame: rotation about the condylar axis and translation."""

    opening_deg: float = Field(0.0, ge=-5.0, le=45.0, description="Rotation about the condylar axis (opening +).")
    rotation_deg: Vec3 = Field((0.0, 0.0, 0.0), description="Extra rotation about head-frame x, y, z.")
    translation_mm: Vec3 = Field((0.0, 0.0, 0.0), description="Translation along head-frame x, y, z.")


class Expression(Strict):
    """An expression to simulate: a preset and/or explicit muscle contraction rates."""

    name: str | None = Field(None, description="Output folder suffix; defaults to the preset name.")
    preset: Literal["smile", "anger", "sadness", "surprise"] | None = None
    contractions: dict[str, Fraction] = Field(default_factory=dict, description="Muscle name -> C_r in 0..1.")
    action_units: dict[str, Fraction] = Field(
        default_factory=dict, description="FACS AU (e.g. AU12) -> intensity 0..1."
    )
    jaw: Jaw = Field(default_factory=Jaw)
    duration_s: float = Field(2.0, gt=0, le=60)
    fps: float = Field(30.0, gt=0, le=240)

    @model_validator(mode="before")
    @classmethod
    def _shorthand(cls, v: Any) -> Any:
        # `expression: smile` is shorthand for `expression: {preset: smile}`
        if isinstance(v, str):
            return {"preset": v}
        return v

    @model_validator(mode="after")
    def _something(self) -> Expression:
        if self.preset is None and not self.contractions and not self.action_units and self.jaw == Jaw():
            raise ValueError("give a preset, contractions, action_units or a jaw motion")
        return self

    def label(self) -> str:
        """The expression's name for its output folder.

        Returns
        -------
        str
            :attr:`name`, else the preset's name, else ``custom``.
        """
        return self.name or self.preset or "custom"


class SegmentMove(Strict):
    """A rigid move of one bone segment, in the head frame, about a pivot."""

    segment: Literal["mandible", "mandible_distal", "chin", "maxilla"]
    translation_mm: Vec3 = Field((0.0, 0.0, 0.0), description="x: left, y: posterior, z: superior (head frame).")
    rotation_deg: Vec3 = (0.0, 0.0, 0.0)
    pivot: Literal["condyles", "centroid", "incisors"] | Vec3 = "condyles"


class Surgery(Strict):
    """A surgical plan: named procedure with its moves, and the solver to predict the face."""

    name: str = "plan"
    procedure: Literal["mandibular_setback", "mandibular_advancement", "bsso", "genioplasty", "le_fort_1", "custom"] = (
        "custom"
    )
    setback_mm: float | None = Field(
        None,
        description="Shorthand: move the mandible's distal segment (BSSO) back by this much (mm, head frame); "
        "negative advances it.",
    )
    moves: list[SegmentMove] = Field(default_factory=list)
    solver: Literal["mass-spring", "fem", "both"] = Field(
        "fem", description="'both': the FEM prediction, with the mass-spring answer and their agreement beside it."
    )

    @model_validator(mode="after")
    def _has_move(self) -> Surgery:
        if self.setback_mm is None and not self.moves:
            raise ValueError("give setback_mm or at least one entry in moves")
        return self


class CameraSpec(Strict):
    """A pinhole camera in the model's frame (LPS mm), for 2D targets: image x right, y down."""

    position_mm: Vec3
    look_at_mm: Vec3
    focal_px: float = Field(gt=0)
    principal_px: tuple[float, float]
    up: Vec3 = (0.0, 0.0, 1.0)


class Estimate(Strict):
    """Estimate muscle contractions and the jaw from an observed expression (the inverse)."""

    name: str = Field("observed", description="Output folder suffix: simulation/estimate-<name>/.")
    targets: Path = Field(
        description="CSV of observed points: name,x_mm,y_mm,z_mm (LPS) or name,u_px,v_px (with camera); names "
        "are the model's skin landmarks or vertex:<i>."
    )
    camera: CameraSpec | None = None
    muscles: list[str] | None = Field(None, description="Muscles to estimate (default: all of the model's).")
    jaw: list[Literal["opening_deg", "protrusion_mm", "lateral_mm"]] = Field(
        default_factory=lambda: ["opening_deg"], description="Jaw parameters to estimate."
    )


class Simulate(Strict):
    """What to simulate on the built model (run by later stages)."""

    expression: Expression | None = None
    surgery: Surgery | None = None
    estimate: Estimate | None = None


class Cache(Strict):
    """The content-addressed stage cache."""

    enabled: bool = True
    dir: Path | None = Field(None, description="Default: $HEADMODEL_CACHE or ~/.cache/headmodel/stages.")


class RunConfigBase(Strict):
    """A headmodel run."""

    inputs: Inputs = Field(default_factory=Inputs)
    output: Path = Field(
        Path("runs/run"),
        description="Run folder, replaced atomically when the run succeeds; default runs/<run-file name> "
        "under the current directory.",
    )
    route: Literal["auto", "ct", "scan_ceph", "ceph_photo", "scan", "photos"] = Field(
        "auto", description="`auto` picks the most accurate route the inputs allow."
    )
    on_unusable_input: Literal["fallback", "fail"] = Field(
        "fallback",
        description="When the chosen route's input turns out unusable at run time (a corrupt or non-CT DICOM "
        "series, a scan that is not a face): `fallback` goes on by the next route the other inputs allow "
        "(recorded in run.json and the report, with the lower accuracy class); `fail` stops with the error.",
    )
    simulate: Simulate = Field(default_factory=Simulate)
    cache: Cache = Field(default_factory=Cache)
    record_paths: bool = Field(
        False,
        description="Write the inputs' and the run folder's paths into run.json and log.txt (the report never "
        "shows them). By default they are withheld (<inputs.ct>, <output>): clinics name folders after "
        "patients. run.json records each input's content hash and file count instead.",
    )


# The concrete model adds `stages` from the registry.
RunConfig = RunConfigBase


@functools.cache
def run_config_model() -> type[RunConfigBase]:
    """The run-file model with a ``stages`` section built from the registry.

    Every registered stage contributes a field ``stages.<stage>`` of its ``Params`` model, described
    by its summary; the model is built once per process (the registry is loaded on the first call).

    Returns
    -------
    type of RunConfigBase
        The pydantic model class ``RunConfig``.
    """
    from pipeline.stage import load_stages

    specs = load_stages()
    fields: dict[str, Any] = {
        name: (spec.params, Field(default_factory=spec.params, description=spec.summary))
        for name, spec in sorted(specs.items())
    }
    stages_model = create_model("Stages", __config__=ConfigDict(extra="forbid"), **fields)  # type: ignore[call-overload]
    stages_model.__doc__ = "Per-stage parameters: stages.<stage>.<param>."
    return create_model(  # type: ignore[call-overload, no-any-return]
        "RunConfig",
        __base__=RunConfigBase,
        stages=(stages_model, Field(default_factory=stages_model)),
    )


# ---------------------------------------------------------------- error text


def _short_message(err: dict[str, Any]) -> str:
    t = err["type"]
    ctx = err.get("ctx") or {}
    inp = err.get("input")
    if t == "greater_than":
        return f"must be > {ctx['gt']}"
    if t == "greater_than_equal":
        return f"must be >= {ctx['ge']}"
    if t == "less_than":
        return f"must be < {ctx['lt']}"
    if t == "less_than_equal":
        return f"must be <= {ctx['le']}"
    if t == "missing":
        return "required key is missing"
    if t == "literal_error":
        return f"must be one of {ctx.get('expected')} (got {inp!r})"
    if t in ("int_parsing", "int_type", "int_from_float"):
        return f"must be an integer (got {inp!r})"
    if t in ("float_parsing", "float_type"):
        return f"must be a number (got {inp!r})"
    if t in ("bool_parsing", "bool_type"):
        return f"must be true or false (got {inp!r})"
    if t == "model_type" or t == "dict_type":
        return f"must be a mapping of keys (got {type(inp).__name__})"
    if t == "value_error":
        return str(ctx.get("error", err["msg"]))
    msg = err["msg"]
    return msg[0].lower() + msg[1:] if msg else t


def _model_at(model: type[BaseModel] | None, loc: tuple[Any, ...]) -> type[BaseModel] | None:
    """The pydantic model class that owns the last key of ``loc``."""
    cur: Any = model
    for key in loc[:-1]:
        if cur is None or not (isinstance(cur, type) and issubclass(cur, BaseModel)):
            return None
        f = cur.model_fields.get(str(key))
        if f is None:
            return None
        cur = _submodel(f.annotation)
    return cur if isinstance(cur, type) and issubclass(cur, BaseModel) else None


def problems_from_validation(
    exc: ValidationError, prefix: str = "", model: type[BaseModel] | None = None
) -> list[ConfigProblem]:
    """Turn a pydantic ``ValidationError`` into dotted-path problems.

    Pydantic's union and function tags are dropped from the paths; an unknown key gets the closest
    allowed key ("did you mean ...") or the list of allowed keys when ``model`` is given.

    Parameters
    ----------
    exc : pydantic.ValidationError
        The validation error.
    prefix : str, optional
        A dotted path to put before every problem's path (a stage's name).
    model : type of pydantic.BaseModel, optional
        The model that was validated, to suggest keys for unknown ones.

    Returns
    -------
    list of ConfigProblem
        One problem per pydantic error, in pydantic's order.
    """
    out = []
    for err in exc.errors():
        # drop pydantic's union/function tags ("function-after[...]", "Expression") from the path
        loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and ("[" in p or p[:1].isupper())))
        path = ".".join(str(p) for p in ((prefix,) if prefix else ()) + loc)
        msg = _short_message(err)
        if err["type"] == "extra_forbidden":
            owner = _model_at(model, loc)
            msg = "unknown key"
            if owner is not None:
                near = difflib.get_close_matches(str(loc[-1]), list(owner.model_fields), n=1)
                if near:
                    msg += f" (did you mean '{near[0]}'?)"
                else:
                    msg += f" (allowed: {', '.join(owner.model_fields)})"
        out.append(ConfigProblem(path, msg))
    return out


# ------------------------------------------------------------- path handling


def _unwrap(ann: Any) -> list[Any]:
    origin = typing.get_origin(ann)
    if origin in (Union, types.UnionType):
        return [a for a in typing.get_args(ann) if a is not type(None)]
    if origin is Annotated:
        return _unwrap(typing.get_args(ann)[0])
    return [ann]


def _submodel(ann: Any) -> type[BaseModel] | None:
    for a in _unwrap(ann):
        if isinstance(a, type) and issubclass(a, BaseModel):
            return a
    return None


def _is_path(ann: Any) -> bool:
    return any(a is Path for a in _unwrap(ann))


def _resolve_paths(data: Any, model: type[BaseModel], base: Path) -> Any:
    """Make relative path values absolute against ``base``, for path-typed fields only."""
    if not isinstance(data, dict):
        return data
    out = dict(data)
    for key, value in data.items():
        f = model.model_fields.get(key)
        if f is None or value is None:
            continue
        if _is_path(f.annotation) and isinstance(value, str | Path):
            p = Path(os.path.expanduser(str(value)))
            out[key] = os.path.abspath(p if p.is_absolute() else (base / p))
        else:
            sub = _submodel(f.annotation)
            if sub is not None:
                out[key] = _resolve_paths(value, sub, base)
    return out


def _field_at(model: type[BaseModel], keys: list[str]) -> Any:
    cur: type[BaseModel] | None = model
    ann: Any = None
    for k in keys:
        if cur is None:
            return None
        f = cur.model_fields.get(k)
        if f is None:
            return None
        ann = f.annotation
        cur = _submodel(ann)
    return ann


def parse_overrides(overrides: list[str]) -> list[tuple[list[str], Any, str]]:
    """Parse ``key.path=value`` strings; values are YAML scalars/lists (``5``, ``true``, ``[a, b]``).

    A value that is not valid YAML is kept as the raw string; an empty value is None.

    Parameters
    ----------
    overrides : list of str
        The ``--set`` options' arguments.

    Returns
    -------
    list of tuple of (list of str, object, str)
        Per override: its key split at the dots, its parsed value and its raw text.

    Raises
    ------
    ConfigError
        An override has no ``=`` or an empty key (all such overrides listed).

    Examples
    --------
    >>> parse_overrides(["stages.decimate.target_faces=20000", "route=ct"])
    [(['stages', 'decimate', 'target_faces'], 20000, '20000'), (['route'], 'ct', 'ct')]
    """
    out = []
    problems = []
    for item in overrides:
        if "=" not in item:
            problems.append(ConfigProblem(
                "", "an override must be KEY=VALUE, e.g. stages.decimate.target_faces=20000", f"--set {item}"
            ))  # fmt: skip
            continue
        key, raw = item.split("=", 1)
        keys = [k for k in key.strip().split(".") if k]
        if not keys:
            problems.append(ConfigProblem("", "the key is empty", f"--set {item}"))
            continue
        try:
            value = yaml.safe_load(raw) if raw.strip() else None
        except yaml.YAMLError:
            value = raw
        out.append((keys, value, raw))
    if problems:
        raise ConfigError(problems, source="--set")
    return out


def _apply_override(data: dict[str, Any], keys: list[str], value: Any, model: type[BaseModel]) -> None:
    ann = _field_at(model, keys)
    if ann is not None and _is_path(ann) and isinstance(value, str | int | float):
        p = Path(os.path.expanduser(str(value)))
        value = os.path.abspath(p if p.is_absolute() else (Path.cwd() / p))
    cur = data
    for i, k in enumerate(keys[:-1]):
        nxt = cur.get(k)
        if not isinstance(nxt, dict):
            # a string shorthand being refined: `expression: smile`, then
            # --set simulate.expression.fps=10 keeps the preset
            shorthand = isinstance(nxt, str) and i == len(keys) - 2
            nxt = {"preset": nxt} if shorthand else {}
            cur[k] = nxt
        cur = nxt
    cur[keys[-1]] = value


def validate_run_dict(
    data: Any, *, base_dir: Path, overrides: list[str] = (), source: str | None = None
) -> RunConfigBase:  # type: ignore[assignment]
    """Validate a run-file mapping (paths relative to ``base_dir``) plus CLI overrides.

    Relative paths in ``data`` are made absolute against ``base_dir``, relative paths in overrides
    against the current directory; without an ``output`` key the run folder is ``runs/<source stem>``
    under the current directory.

    Parameters
    ----------
    data : object
        The parsed run file (a mapping; None is an empty run file).
    base_dir : pathlib.Path
        The run file's folder.
    overrides : list of str, optional
        ``KEY=VALUE`` overrides (``--set``), applied in order after the file.
    source : str, optional
        The run file's path, for messages and the default output.

    Returns
    -------
    RunConfigBase
        The validated configuration, an instance of :func:`run_config_model`'s model.

    Raises
    ------
    ConfigError
        ``data`` is not a mapping, an override is malformed, or keys are invalid (all listed, each problem
        from an override naming its ``--set`` option).
    """
    model = run_config_model()
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(
            [ConfigProblem("", f"the run file must be a mapping of keys, not {type(data).__name__}")], source
        )
    data = _resolve_paths(data, model, base_dir)
    if "output" not in data and source is not None:
        # no output in the file: runs/<run-file name> under the current directory
        data["output"] = os.path.abspath(Path("runs") / Path(source).stem)
    given: list[tuple[str, str]] = []  # (dotted key, the option) of each --set
    for keys, value, raw in parse_overrides(list(overrides)):
        _apply_override(data, keys, value, model)
        given.append((".".join(keys), f"--set {'.'.join(keys)}={raw}"))
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        problems = [_attribute(p, given) for p in problems_from_validation(exc, model=model)]
        raise ConfigError(problems, source) from None


def _attribute(problem: ConfigProblem, given: list[tuple[str, str]]) -> ConfigProblem:
    """The problem marked with the ``--set`` option that set its key (the last such option wins, as
    its value does), when one did: the key itself, one inside it, or one above it."""
    for key, option in reversed(given):
        a, b = problem.path, key
        if a == b or a.startswith(b + ".") or b.startswith(a + "."):
            return ConfigProblem(problem.path, problem.message, option)
    return problem


class _UniqueKeyLoader(yaml.SafeLoader):
    """A safe YAML loader that records every key given twice in one mapping (plain YAML keeps the last
    silently, so a run file's `decimate:` written twice would lose its first block unseen)."""

    def __init__(self, stream: Any) -> None:
        super().__init__(stream)
        self.duplicates: list[tuple[Any, int, int]] = []


def _unique_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode, deep: bool = False) -> Any:
    seen: dict[Any, int] = {}
    for key_node, _value in node.value:
        if key_node.tag == "tag:yaml.org,2002:merge":
            continue
        key = loader.construct_object(key_node, deep=True)
        try:
            first = seen.setdefault(key, key_node.start_mark.line + 1)
        except TypeError:  # an unhashable key: the constructor below reports it
            continue
        if first != key_node.start_mark.line + 1:
            loader.duplicates.append((key, first, key_node.start_mark.line + 1))
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _unique_mapping)


def load_yaml(text: str, source: str | Path) -> Any:
    """Parse YAML ``text`` (a run or cohort file) safely, refusing keys given twice in one mapping.

    Parameters
    ----------
    text : str
        The file's text.
    source : str or pathlib.Path
        The file, named in the errors.

    Returns
    -------
    object
        The parsed document (a mapping for a valid run file).

    Raises
    ------
    ConfigError
        Not valid YAML (with the line and column), or a key given twice (the key and both
        lines, for every such key).
    """
    loader = None
    try:
        loader = _UniqueKeyLoader(text)  # its reader checks the characters already
        data = loader.get_single_data()
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        problem = getattr(exc, "problem", None) or getattr(exc, "reason", None) or str(exc)
        raise ConfigError([ConfigProblem("", f"not valid YAML: {where}{problem}")], source=source) from None
    finally:
        if loader is not None:
            loader.dispose()
    if loader.duplicates:
        raise ConfigError(
            [
                ConfigProblem(
                    "",
                    f"the key '{key}' is given twice in one block (lines {a} and {b}); YAML would keep only "
                    "the second, silently: keep one",
                )
                for key, a, b in loader.duplicates
            ],
            source=source,
        )
    return data


def load_run_file(path: str | Path, overrides: list[str] = ()) -> RunConfigBase:  # type: ignore[assignment]
    """Read and validate a YAML run file.

    Parameters
    ----------
    path : str or pathlib.Path
        The run file; relative paths inside it are relative to its folder.
    overrides : list of str, optional
        ``KEY=VALUE`` overrides (``--set``), relative paths in them relative to the current directory.

    Returns
    -------
    RunConfigBase
        The validated configuration.

    Raises
    ------
    ConfigError
        The file is missing, unreadable, not UTF-8 text, not YAML, or has invalid keys (all listed).

    Examples
    --------
    >>> config = load_run_file("configs/ct.yaml", ["stages.decimate.target_faces=20000"])  # doctest: +SKIP
    >>> config.route  # doctest: +SKIP
    'auto'
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigError(
            [ConfigProblem("", f"run file not found: {p} (give the path to a .yaml run file, e.g. configs/ct.yaml)")],
            source=p,
        )
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ConfigError([ConfigProblem("", "not a text file (expected UTF-8 YAML)")], source=p) from None
    except OSError as exc:
        raise ConfigError([ConfigProblem("", f"the run file cannot be read: {exc.strerror}")], source=p) from None
    data = load_yaml(text, p)
    return validate_run_dict(data, base_dir=p.resolve().parent, overrides=overrides, source=str(p))


def run_schema() -> dict[str, Any]:
    """The JSON schema of the run file, for editors (yaml-language-server).

    Returns
    -------
    dict
        The JSON schema (draft 2020-12), titled ``headmodel run file``.
    """
    schema = run_config_model().model_json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = "headmodel run file"
    return schema
