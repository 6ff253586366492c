"""Choose a producer for every artefact a run needs, from the inputs present.

Artefacts have ranked producers (``StageSpec.rank``, lower is more accurate).
For the artefacts a run needs, the planner picks the most accurate producer
whose inputs exist and whose backend is available, recursively, and records
every rejected producer with its reason. Producers that define a route
(``StageSpec.route``, e.g. the CT skin extractor) tie the plan to one of the
routes of Table 1 of the paper the project implements, *3D Head Model
Construction According to Available Data and Its Applications* (restated in
docs/method.md); shared stages (``route=None``) serve all.

Routes are tried from most to least accurate (or only the one the run file
forces); the first that resolves is the plan. Each route's row in the table
says what it needs, what is missing and why it was or was not chosen.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.config import RunConfigBase
from pipeline.errors import PlanError
from pipeline.stage import Params, StageSpec, load_stages

__all__ = ["ROUTES", "Plan", "Route", "Step", "make_plan", "run_targets"]


@dataclass(frozen=True)
class Route:
    """One row of the paper's Table 1."""

    name: str
    title: str
    needs: tuple[str, ...]
    optional: tuple[str, ...]
    accuracy_class: str
    skin_from: str
    skull_from: str
    reduced: tuple[tuple[str, str], ...] = ()  # (optional input, accuracy class when it is absent)

    def accuracy_for(self, present: set[str] | dict[str, Any]) -> str:
        """The accuracy class with the inputs given (lower when an optional input it uses is absent).

        Parameters
        ----------
        present : set of str or dict
            The input names given (``ct``, ``ceph_pa``, ...), or a mapping keyed by them.

        Returns
        -------
        str
            One of ``low``, ``medium-low``, ``medium``, ``medium-high``, ``high``.

        Examples
        --------
        >>> route_by_name("ceph_photo").accuracy_for({"ceph_lateral", "ceph_pa"})
        'medium-low'
        """
        order = ("low", "medium-low", "medium", "medium-high", "high")
        cls = self.accuracy_class
        for name, lower in self.reduced:
            if name not in present and order.index(lower) < order.index(cls):
                cls = lower
        return cls


# Most accurate first (the paper's Table 1; docs/design.md).
ROUTES: tuple[Route, ...] = (
    Route("ct", "3D CT", ("ct",), ("landmarks",), "high", "CT surface", "CT surface"),
    Route(
        "scan_ceph",
        "surface scan + cephalograms",
        ("scan", "ceph_lateral"),
        ("ceph_pa", "photo_frontal", "landmarks"),
        "medium-high",
        "scan surface",
        "template fitted to 3D ceph landmarks",
        # a lateral view alone measures no skull widths (the scan measures the skin's)
        reduced=(("ceph_pa", "medium"),),
    ),
    Route(
        "ceph_photo",
        "cephalograms (+ frontal photo)",
        ("ceph_lateral",),
        ("ceph_pa", "photo_frontal", "landmarks"),
        "medium",
        "template fitted to ceph soft profile + photo points",
        "template fitted to 3D ceph landmarks",
        # a lateral view alone measures no depth; without the photo the eyes, nose and mouth are the template's
        reduced=(("ceph_pa", "medium-low"), ("photo_frontal", "medium-low")),
    ),
    Route(
        "scan",
        "surface scan (no cephalograms)",
        ("scan",),
        ("landmarks",),
        "medium-low",
        "scan surface",
        "template placed by soft-tissue depths",
    ),
    Route(
        "photos",
        "frontal + profile photos",
        ("photo_frontal", "photo_profile"),
        ("landmarks",),
        "low",
        "template fitted to photo points",
        "template placed by soft-tissue depths",
    ),
)

INPUT_LABELS = {
    "ct": "inputs.ct",
    "scan": "inputs.scan",
    "ceph_lateral": "inputs.cephalograms.lateral",
    "ceph_pa": "inputs.cephalograms.pa",
    "ceph_lateral_landmarks": "inputs.cephalograms.lateral_landmarks",
    "ceph_pa_landmarks": "inputs.cephalograms.pa_landmarks",
    "ceph_lateral_geometry": "inputs.cephalograms.lateral_geometry",
    "ceph_pa_geometry": "inputs.cephalograms.pa_geometry",
    "photo_frontal_points": "inputs.photos.frontal_points",
    "photo_frontal": "inputs.photos.frontal",
    "photo_profile": "inputs.photos.profile",
    "photo_profile_points": "inputs.photos.profile_points",
    "photo_mask": "inputs.photos.mask",
    "landmarks": "inputs.landmarks",
    "truth": "inputs.truth",
}


def route_by_name(name: str) -> Route:
    """The route of that name.

    Parameters
    ----------
    name : str
        A route name (one of :data:`~pipeline.config.ROUTE_NAMES`).

    Returns
    -------
    Route
        The row of :data:`ROUTES`.

    Raises
    ------
    KeyError
        No route has that name.
    """
    for r in ROUTES:
        if r.name == name:
            return r
    raise KeyError(name)


@dataclass(frozen=True)
class Step:
    """One stage to run: which backend, which artefact feeds each argument."""

    stage: str
    backend: str | None
    inputs: dict[str, str | None]
    outputs: tuple[str, ...]
    params: Params
    sink: bool = False

    def to_dict(self) -> dict[str, Any]:
        """The step as JSON-ready data (``run.json``'s plan).

        Returns
        -------
        dict
            Stage, backend, argument -> artefact inputs, outputs, parameters (JSON mode) and sink.
        """
        return {
            "stage": self.stage,
            "backend": self.backend,
            "inputs": self.inputs,
            "outputs": list(self.outputs),
            "params": self.params.model_dump(mode="json"),
            "sink": self.sink,
        }


@dataclass(frozen=True)
class Rejection:
    """A producer the planner did not choose for an artefact, and why."""

    artifact: str
    stage: str
    reason: str


@dataclass
class RouteRow:
    """One route's row of the planner's table: what it lacks, its status and why."""

    route: Route
    missing: list[str]
    status: str
    reason: str = ""
    #: the stages the route would run (routes that are possible with these inputs)
    stages: tuple[str, ...] = ()


@dataclass
class Plan:
    """A planned run: the route, the ordered steps, the inputs, the targets and the planner's reasons.

    ``rejected`` lists every producer not chosen with its reason; ``table`` has one row per route, most
    accurate first.
    """

    route: Route
    steps: list[Step]
    inputs: dict[str, Path]
    targets: list[str]
    rejected: list[Rejection] = field(default_factory=list)
    table: list[RouteRow] = field(default_factory=list)

    @property
    def accuracy_class(self) -> str:
        """The route's accuracy class with the inputs this run has."""
        return self.route.accuracy_for(self.inputs)

    def to_dict(self) -> dict[str, Any]:
        """The plan as JSON-ready data (``run.json``'s ``plan``).

        Returns
        -------
        dict
            Route, its title and accuracy class, targets, input paths (as strings), steps, rejected
            producers and the route table (inputs named as run-file keys).
        """
        return {
            "route": self.route.name,
            "route_title": self.route.title,
            "accuracy_class": self.accuracy_class,
            "targets": self.targets,
            "inputs": {k: str(v) for k, v in self.inputs.items()},
            "steps": [s.to_dict() for s in self.steps],
            "rejected": [vars(r) for r in self.rejected],
            "routes": [
                {
                    "route": row.route.name,
                    "needs": [INPUT_LABELS[n] for n in row.route.needs],
                    "missing": [INPUT_LABELS[n] for n in row.missing],
                    "status": row.status,
                    "reason": row.reason,
                }
                for row in self.table
            ],
        }

    def unused_stage_blocks(self, config: RunConfigBase) -> list[str]:
        """A warning for each ``stages.<name>`` block that has no effect with these inputs.

        Such a block is one the run file sets for a stage that no route these inputs allow runs or could
        run. Not reported: a stage of a route the run could fall back to, and a stage whose inputs are
        all there but which lost to a better producer of the same artefact (MediaPipe's points when a
        points file is given): the block takes effect when the inputs change.

        Parameters
        ----------
        config : RunConfigBase
            The run's configuration (its ``stages`` blocks as set in the file or by ``--set``).

        Returns
        -------
        list of str
            One warning per such block, sorted by stage name.
        """
        given = getattr(config, "stages", None)
        names = sorted(getattr(given, "model_fields_set", ()) or ())
        routes = [self.route]
        runnable = {s.stage for s in self.steps}
        if config.route == "auto" and config.on_unusable_input == "fallback":
            runnable |= {st for row in self.table for st in row.stages}
            routes += [row.route for row in self.table if row.stages and row.route is not self.route]
        specs = load_stages()
        present = set(self.inputs)

        def could_run(name: str) -> bool:
            spec = specs.get(name)
            if spec is None:
                return False
            for route in routes:
                if spec.route not in (None, route.name):
                    continue
                res = _Resolver(specs, route, present, config)
                if res.pick_backend(spec)[1] is None and all(
                    res.resolve(need) or optional for _arg, need, optional in spec.consumed_artifacts()
                ):
                    return True
            return False

        mine = ", ".join(dict.fromkeys(s.stage for s in self.steps))
        return [
            f"stages.{n} is set, but no route these inputs allow runs stage {n} (the {self.route.name} route "
            f"runs {mine}): the block has no effect."
            for n in names
            if n not in runnable and not could_run(n)
        ]

    def format(self) -> str:
        """The plan as text for ``headmodel plan``.

        Returns
        -------
        str
            The route and its accuracy class, the numbered steps with backends and artefacts, the route table
            and the rejected producers.
        """
        lines = [
            f"Route: {self.route.name} ({self.route.title}), accuracy class {self.accuracy_class}",
            f"  skin from {self.route.skin_from}; skull from {self.route.skull_from}",
            "",
            "Steps:",
        ]
        for i, s in enumerate(self.steps, 1):
            via = f" [{s.backend}]" if s.backend else ""
            ins = ", ".join(v for v in s.inputs.values() if v) or "-"
            lines.append(f"  {i:2d}. {s.stage}{via}: {ins} -> {', '.join(s.outputs)}")
        lines += ["", format_route_table(self.table)]
        if self.rejected:
            lines += ["", "Rejected producers:"]
            lines += [f"  - {r.stage} for '{r.artifact}': {r.reason}" for r in self.rejected]
        return "\n".join(lines)


def format_route_table(rows: list[RouteRow]) -> str:
    """The route table as aligned text: route, accuracy, needs, missing, status (and why).

    Parameters
    ----------
    rows : list of RouteRow
        The planner's rows, most accurate route first.

    Returns
    -------
    str
        The table, headed ``Routes (most accurate first):``.
    """
    head = ("route", "accuracy", "needs", "missing", "status")
    body = [
        (
            r.route.name,
            r.route.accuracy_class,
            " + ".join(INPUT_LABELS[n] for n in r.route.needs),
            ", ".join(INPUT_LABELS[n] for n in r.missing) or "-",
            r.status + (f": {r.reason}" if r.reason else ""),
        )
        for r in rows
    ]
    widths = [max(len(x) for x in col) for col in zip(head, *body, strict=False)]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths[:-1]) + "  {}"
    out = ["Routes (most accurate first):", "  " + fmt.format(*head)]
    out += ["  " + fmt.format(*row) for row in body]
    return "\n".join(out)


def run_targets(config: RunConfigBase) -> list[str]:
    """The artefacts a run must produce, from its config.

    Parameters
    ----------
    config : RunConfigBase
        The run's configuration.

    Returns
    -------
    list of str
        ``written.model``, ``written.exports`` and ``written.renders``, plus ``written.expression``,
        ``written.surgery``, ``written.estimate`` and ``written.truth`` when the configuration asks for
        them.
    """
    targets = ["written.model", "written.exports", "written.renders"]
    if config.simulate.expression is not None:
        targets.append("written.expression")
    if config.simulate.surgery is not None:
        targets.append("written.surgery")
    if config.simulate.estimate is not None:
        targets.append("written.estimate")
    if config.inputs.truth is not None:
        targets.append("written.truth")
    return targets


class _Resolver:
    def __init__(self, specs: dict[str, StageSpec], route: Route, present: set[str], config: RunConfigBase):
        self.specs = specs
        self.route = route
        self.present = present
        self.config = config
        self.chosen: dict[str, tuple[StageSpec, str | None] | None] = {}
        self.failed: dict[str, str] = {}
        self.rejected: list[Rejection] = []
        self._busy: set[str] = set()

    def params_of(self, spec: StageSpec) -> Params:
        return getattr(self.config.stages, spec.name)  # type: ignore[attr-defined, no-any-return]

    def pick_backend(self, spec: StageSpec) -> tuple[str | None, str | None]:
        """(backend, None) or (None, reason)."""
        if not spec.backends:
            return None, None
        wanted = getattr(self.params_of(spec), "backend", "auto")
        if wanted != "auto":
            b = spec.backend(wanted)
            why = b.unavailable_reason()
            return (None, f"backend '{wanted}' unavailable: {why}") if why else (wanted, None)
        reasons = []
        for b in spec.backends:
            why = b.unavailable_reason()
            if why is None:
                return b.name, None
            reasons.append(f"{b.name}: {why}")
        return None, "no backend available (" + "; ".join(reasons) + ")"

    def resolve(self, art: str) -> bool:
        if art in self.chosen:
            return True
        if art in self.failed:
            return False
        if art.startswith("plan."):  # supplied by the runner (e.g. plan.route)
            self.chosen[art] = None
            return True
        if art.startswith("input."):
            name = art[len("input.") :]
            if name in self.present:
                self.chosen[art] = None
                return True
            self.failed[art] = f"{INPUT_LABELS.get(name, art)} not given"
            return False
        if art in self._busy:
            self.failed[art] = "circular dependency"
            return False
        self._busy.add(art)
        producers = sorted(
            (s for s in self.specs.values() if art in s.produces and s.route in (None, self.route.name)),
            key=lambda s: (s.rank, s.name),
        )
        ok = False
        reasons = []
        for spec in producers:
            backend, why = self.pick_backend(spec)
            if why is None:
                for _arg, need, optional in spec.consumed_artifacts():
                    if not self.resolve(need) and not optional:
                        # keep the root cause, not the whole chain of stages above it
                        why = self.failed.get(need, f"'{need}' unavailable")
                        break
            if why is None:
                for a in spec.produces:
                    self.chosen.setdefault(a, (spec, backend))
                ok = True
                break
            self.rejected.append(Rejection(art, spec.name, why))
            reasons.append(f"{spec.name}: {why}")
        self._busy.discard(art)
        if not ok:
            if not producers:
                self.failed[art] = f"no stage makes '{art}' for the {self.route.name} route in this version"
            else:
                # the route's own producer is what the route means: its reasons, not the generic ones'
                own = [r for spec, r in zip(producers, reasons, strict=True) if spec.route == self.route.name]
                self.failed[art] = "; ".join(dict.fromkeys(r.split(": ", 1)[1] for r in (own or reasons)))
        return ok

    def steps(self, targets: list[str]) -> list[Step]:
        order: list[Step] = []
        seen: set[str] = set()

        def visit(art: str) -> None:
            entry = self.chosen.get(art)
            if entry is None:
                return
            spec, backend = entry
            if spec.name in seen:
                return
            seen.add(spec.name)
            inputs: dict[str, str | None] = {}
            for arg, need, _opt in spec.consumed_artifacts():
                visit(need)
                inputs[arg] = need if need in self.chosen else None
            order.append(Step(spec.name, backend, inputs, spec.produces, self.params_of(spec), spec.sink))

        for t in targets:
            visit(t)
        return order


def make_plan(config: RunConfigBase, unusable: dict[str, str] | None = None) -> Plan:
    """Plan a run: the route, the ordered steps, the rejected producers, the route table.

    Routes are tried most accurate first (only the forced one is chosen when the run file forces one);
    the first whose inputs are given and whose targets all resolve is the plan.

    Parameters
    ----------
    config : RunConfigBase
        The run's configuration.
    unusable : dict of str to str, optional
        Input name (``ct``, ``scan``, ...) -> why, for inputs found unusable at run time;
        they count as absent (the runner's fallback re-plans with them).

    Returns
    -------
    Plan
        The plan of the chosen route.

    Raises
    ------
    PlanError
        No route (or not the forced one) can be built; the message
        carries the table of what each route lacks.

    Examples
    --------
    >>> plan = make_plan(load_run_file("configs/ct.yaml"))  # doctest: +SKIP
    >>> print(plan.format())  # doctest: +SKIP
    """
    specs = load_stages()
    unusable = unusable or {}
    present_paths = {k: v for k, v in config.inputs.present().items() if k not in unusable}
    present = set(present_paths)
    targets = run_targets(config)
    rows: list[RouteRow] = []
    chosen: tuple[Route, _Resolver] | None = None
    for route in ROUTES:
        missing = [n for n in route.needs if n not in present]
        forced_out = config.route != "auto" and config.route != route.name
        bad = [n for n in missing if n in unusable]
        if bad:
            rows.append(RouteRow(route, missing, "input unusable", "; ".join(unusable[n] for n in bad)))
            continue
        if missing:
            rows.append(RouteRow(route, missing, "lacks input"))
            continue
        res = _Resolver(specs, route, present, config)
        failed = [t for t in targets if not res.resolve(t)]
        if failed:
            why = "; ".join(dict.fromkeys(res.failed[t] for t in failed))
            rows.append(RouteRow(route, [], "not possible", why))
            continue
        runs = tuple(st.stage for st in res.steps(targets))
        if forced_out:
            reason = f"not chosen: run file forces route '{config.route}'"
            rows.append(RouteRow(route, [], "possible", reason, runs))
        elif chosen is None:
            chosen = (route, res)
            rows.append(RouteRow(route, [], "CHOSEN", "", runs))
        else:
            reason = f"not chosen: '{chosen[0].name}' is more accurate"
            rows.append(RouteRow(route, [], "possible", reason, runs))
    if chosen is None:
        table = format_route_table(rows)
        if config.route != "auto":
            summary = f"the forced route '{config.route}' cannot be built from the inputs given."
        elif not present:
            summary = "the run file gives no inputs; add at least one route's inputs (see table)."
        else:
            summary = "no route can be built from the inputs given; each route lacks what the table says."
        raise PlanError(summary, table)
    route, res = chosen
    steps = res.steps(targets)
    return Plan(route, steps, {k: v for k, v in present_paths.items()}, targets, res.rejected, rows)
