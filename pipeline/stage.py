"""The stage contract and the registry.

A stage is a plain typed function plus a declaration (:class:`StageSpec`):

* it takes data objects and a ``Params`` model and returns data objects;
* it does no file I/O unless it is an I/O stage (``sink=True`` stages write
  into the run folder they are given; source stages read a run input);
* the declaration names the stage, its version, the artefacts it consumes and
  produces, its parameters and its backends with availability checks.

Users call stage functions directly, SimpleITK style, with keyword
parameters::

    from stages.ct.decimate import decimate
    small = decimate(surfaces, target_faces=5000)

Unknown or invalid keywords raise :class:`~pipeline.errors.ConfigError`
naming them. The runner calls the same functions.

Artefact names are plain strings (``ct_volume``, ``labels``, ``surfaces``).
Run inputs are artefacts too, named ``input.<name>`` (``input.ct``), present
when the run file gives them. A consumed artefact ending in ``?`` is optional:
the stage receives ``None`` when no producer can make it.
"""

from __future__ import annotations

import functools
import importlib
import inspect
import logging
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any, TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError

from pipeline.errors import ConfigError

__all__ = [
    "Backend",
    "Params",
    "StageSpec",
    "get_stage",
    "load_stages",
    "registry",
    "stage",
]

log = logging.getLogger("headmodel.pipeline")


class Params(BaseModel):
    """Base of every stage's parameters: unknown keys are errors, values frozen.

    Field names carry units (``bone_min_hu``, ``target_edge_mm``); each field
    has a description, which ``headmodel schema`` and the docs show.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


def _always() -> str | None:
    return None


def _no_version() -> str:
    return ""


@dataclass(frozen=True)
class Backend:
    """One implementation of a stage.

    Parameters
    ----------
    name : str
        E.g. ``fast-simplification``, ``vtk``, ``pymeshlab``.
    check : callable () -> str or None, optional
        Returns ``None`` when usable, else the reason it is not
        (``"pymeshlab is not installed: pip install pymeshlab"``).
    version : callable () -> str, optional
        Returns the library version, for provenance.
    """

    name: str
    check: Callable[[], str | None] = _always
    version: Callable[[], str] = _no_version

    def unavailable_reason(self) -> str | None:
        """Why the backend cannot be used, or None when it can.

        Returns
        -------
        str or None
            :attr:`check`'s answer; an exception raised by the check (a broken import) is an answer too,
            as ``<type>: <message>``.
        """
        try:
            return self.check()
        except Exception as exc:  # a broken import is "unavailable", with why
            return f"{type(exc).__name__}: {exc}"


def module_backend(name: str, module: str, hint: str = "") -> Backend:
    """A backend that is available when ``module`` imports; version from ``__version__``.

    Parameters
    ----------
    name : str
        The backend's name, also the distribution whose installed version is recorded.
    module : str
        The module to import (``pymeshlab``).
    hint : str, optional
        What to do when it cannot be imported (``pip install pymeshlab``), added to the reason.

    Returns
    -------
    Backend
        The backend; its version is the distribution's, else the module's ``__version__``.

    Examples
    --------
    >>> b = module_backend("numpy", "numpy")
    >>> b.unavailable_reason() is None
    True
    """

    def check() -> str | None:
        try:
            importlib.import_module(module)
        except ImportError as exc:
            return f"{module} cannot be imported ({exc}){'; ' + hint if hint else ''}"
        return None

    def version() -> str:
        try:
            from importlib.metadata import version as v

            return v(name)
        except Exception:
            mod = importlib.import_module(module)
            return str(getattr(mod, "__version__", ""))

    return Backend(name, check, version)


@dataclass(frozen=True)
class StageSpec:
    """The declaration of a stage (see module docstring)."""

    name: str
    version: str
    func: Callable[..., Any]
    params: type[Params]
    consumes: dict[str, str]
    produces: tuple[str, ...]
    backends: tuple[Backend, ...] = ()
    rank: int = 0
    route: str | None = None
    sink: bool = False
    #: a sink whose files follow from its inputs and parameters alone (renders): they are cached with its
    #: result and copied into the run folder on a hit instead of being made again
    cache_files: bool = False
    domain: str = ""
    summary: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def consumed_artifacts(self) -> list[tuple[str, str, bool]]:
        """The stage's consumed artefacts, with optional ones marked.

        Returns
        -------
        list of tuple of (str, str, bool)
            (argument, artefact, optional) triples; the artefact without its ``?``.
        """
        out = []
        for arg, art in self.consumes.items():
            opt = art.endswith("?")
            out.append((arg, art.rstrip("?"), opt))
        return out

    def default_backend(self) -> str | None:
        """The backend used when the run file names none.

        Returns
        -------
        str or None
            The first backend's name; None for a stage without backends.
        """
        return self.backends[0].name if self.backends else None

    def backend(self, name: str) -> Backend:
        """The backend of that name.

        Parameters
        ----------
        name : str
            A backend name.

        Returns
        -------
        Backend
            The stage's backend.

        Raises
        ------
        KeyError
            The stage has no backend of that name.
        """
        for b in self.backends:
            if b.name == name:
                return b
        raise KeyError(name)

    def describe(self) -> dict[str, Any]:
        """The declaration as JSON-ready data (``headmodel stages --json``, provenance).

        Returns
        -------
        dict
            Name, version, domain, summary, consumes, produces, backend names, rank, route, sink, cache_files.
        """
        return {
            "name": self.name,
            "version": self.version,
            "domain": self.domain,
            "summary": self.summary,
            "consumes": dict(self.consumes),
            "produces": list(self.produces),
            "backends": [b.name for b in self.backends],
            "rank": self.rank,
            "route": self.route,
            "sink": self.sink,
            "cache_files": self.cache_files,
        }


registry: dict[str, StageSpec] = {}


def _summary(doc: str) -> str:
    """A stage's one-line summary: the first sentence of its docstring's first paragraph, without
    pointers to the module's docstring."""
    para = " ".join(doc.split("\n\n")[0].split())
    first = re.split(r"(?<=[.!?])\s+(?=[A-Z`])", para, maxsplit=1)[0]
    return re.sub(r"\s*\((see )?(the )?module docstring\)", "", first).strip()


F = TypeVar("F", bound=Callable[..., Any])


def params_from_kwargs(spec: StageSpec, params: Params | None, kwargs: dict[str, Any]) -> Params:
    """Build a stage's Params from an instance and/or keywords, with clear errors.

    Parameters
    ----------
    spec : StageSpec
        The stage.
    params : Params or None
        A parameters instance to start from (its values are overridden by ``kwargs``).
    kwargs : dict
        Parameter keywords.

    Returns
    -------
    Params
        A validated instance of ``spec.params``.

    Raises
    ------
    ConfigError
        Unknown or invalid keywords, each named as ``<stage>.<param>``.
    """
    base = params.model_dump() if params is not None else {}
    base.update(kwargs)
    try:
        return spec.params.model_validate(base)
    except ValidationError as exc:
        from pipeline.config import problems_from_validation

        raise ConfigError(problems_from_validation(exc, prefix=f"{spec.name}", model=spec.params)) from None


def stage(
    *,
    name: str,
    version: str,
    params: type[Params],
    consumes: dict[str, str],
    produces: tuple[str, ...] | list[str],
    backends: tuple[Backend, ...] | list[Backend] = (),
    rank: int = 0,
    route: str | None = None,
    sink: bool = False,
    cache_files: bool = False,
) -> Callable[[F], F]:
    """Declare and register a stage function.

    The decorated function keeps its signature; in addition it accepts its
    parameters as keywords (``decimate(surfaces, target_faces=5000)``) or as a ``params`` instance.
    Its summary (``headmodel stages``) is the first sentence of its docstring.

    Parameters
    ----------
    name : str
        The stage's unique name (``decimate``).
    version : str
        The stage's version; a new version invalidates its cached results.
    params : type of Params
        The stage's parameters model.
    consumes : dict of str to str
        Function argument to consumed artefact (``{"surfaces": "surfaces"}``); a trailing ``?``
        marks an optional artefact (None when nothing can make it).
    produces : tuple or list of str
        The artefacts it returns, in order.
    backends : tuple or list of Backend, optional
        Its implementations, the default first.
    rank : int, optional
        Preference among stages producing the same artefact.
    route : str, optional
        The route the stage belongs to, when only one.
    sink : bool, optional
        The stage writes files into the run folder it is given.
    cache_files : bool, optional
        Sinks only: the files the sink writes depend on nothing but its inputs and
        parameters, so the runner caches them and copies them on a hit.

    Returns
    -------
    callable
        The decorator; it registers a :class:`StageSpec` and returns the wrapped function (with
        attribute ``spec``).

    Raises
    ------
    TypeError
        ``cache_files`` without ``sink``, a function lacking a consumed argument or ``params``, or the
        name registered twice by different modules.

    Examples
    --------
    >>> class ScaleParams(Params):  # doctest: +SKIP
    ...     factor: float = Field(1.0, gt=0, description="Scale factor about the centroid.")
    >>> @stage(name="scale_skin", version="1", params=ScaleParams, consumes={"skin": "skin"},
    ...        produces=("skin",))  # doctest: +SKIP
    ... def scale_skin(skin, params):
    ...     c = skin.vertices_mm.mean(axis=0)
    ...     return Mesh(c + params.factor * (skin.vertices_mm - c), skin.faces, name="skin")
    """
    if cache_files and not sink:
        raise TypeError(f"stage '{name}': cache_files is for sinks (stages that write files)")

    def deco(func: F) -> F:
        sig = inspect.signature(func)
        own = set(sig.parameters)
        missing = [a for a in consumes if a not in own]
        if missing or "params" not in own:
            raise TypeError(f"stage '{name}': function must take {missing or ''} and 'params'")
        module = func.__module__
        domain = module.split(".")[1] if module.startswith("stages.") and module.count(".") >= 1 else ""
        doc = inspect.getdoc(func) or ""
        spec = StageSpec(
            name=name,
            version=version,
            func=func,
            params=params,
            consumes=dict(consumes),
            produces=tuple(produces),
            backends=tuple(backends),
            rank=rank,
            route=route,
            sink=sink,
            cache_files=cache_files,
            domain=domain,
            summary=_summary(doc),
        )

        @functools.wraps(func)
        def wrapper(*args: Any, params: Params | None = None, **kwargs: Any) -> Any:
            extra = {k: kwargs.pop(k) for k in list(kwargs) if k not in own}
            if extra or params is None or not isinstance(params, spec.params):
                params = params_from_kwargs(spec, params, extra)
            return func(*args, params=params, **kwargs)

        wrapper.spec = spec  # type: ignore[attr-defined]
        if name in registry and registry[name].func.__module__ != module:
            raise ValueError(f"stage name '{name}' registered twice ({registry[name].func.__module__}, {module})")
        registry[name] = spec
        return wrapper  # type: ignore[return-value]

    return deco


#: the modules that declare the built-in stages, imported by :func:`load_stages` (the registry is
#: loaded lazily: importing ``stages`` or one of its helper modules registers nothing)
BUILTIN_STAGE_MODULES = (
    "stages.io.dicom",
    "stages.io.ceph_files",
    "stages.io.photo_files",
    "stages.io.scan_files",
    "stages.io.model_files",
    "stages.io.simulation_files",
    "stages.ct.segment",
    "stages.ct.surface",
    "stages.ct.decimate",
    "stages.ceph.cephalometry",
    "stages.ceph.fit",
    "stages.photo.fit",
    "stages.scan.fit",
    "stages.model.fit",
    "stages.model.assemble",
    "stages.model.qc",
    "stages.simulate.expression",
    "stages.simulate.estimate",
    "stages.simulate.surgery",
    "stages.report.render",
    "stages.report.truth",
)

_loaded = False


def load_stages() -> dict[str, StageSpec]:
    """The stage registry, imported on the first call.

    The built-in stages are those of :data:`BUILTIN_STAGE_MODULES`; plugins are the entry point group
    ``headmodel.stages`` (a plugin that fails to load is a warning).

    Returns
    -------
    dict of str to StageSpec
        Stage name to declaration (the module-level :data:`registry`).

    Examples
    --------
    >>> specs = load_stages()
    >>> specs["decimate"].produces
    ('surfaces', 'report.decimation')
    """
    global _loaded
    if not _loaded:
        for module in BUILTIN_STAGE_MODULES:
            importlib.import_module(module)
        for ep in entry_points(group="headmodel.stages"):
            try:
                ep.load()
            except Exception as exc:  # a broken plugin must not break the tool
                log.warning("stage plugin %s failed to load: %s", ep.name, exc)
        _loaded = True
    return registry


def get_stage(name: str) -> StageSpec:
    """The declaration of a registered stage.

    Parameters
    ----------
    name : str
        The stage's name.

    Returns
    -------
    StageSpec
        The stage's declaration.

    Raises
    ------
    KeyError
        No stage of that name is registered.
    """
    load_stages()
    return registry[name]
