"""Expressions by physics (the paper's equation of motion): contractions and jaw motion in, a moving face out.

``simulate: {expression: smile}`` (or contractions, FACS action units, a
jaw motion, a duration and a frame rate) runs two stages:

* ``simulate_expression``: resolves what contracts (a preset of
  ``stages/model/tables.py``, then action units, then named contractions,
  each overriding the one before), ramps the contractions and the jaw from
  rest to their targets over the first ``ramp_fraction`` of the duration
  (a smoothstep, so the face starts and stops without a jerk), and
  integrates eq. (1) (``stages/physics``), one implicit step per frame by
  default;
* ``write_expression``: ``simulation/expression-<name>/`` with
  ``frames.pvd`` + ``frame_NNNN.vtp`` (skin with ``displacement_mm``),
  ``final_skin.vtp`` (and the moved mandible), ``landmarks.csv`` (every skin
  landmark in every frame), ``expression.json`` (what contracted, solver
  figures), PNG frames and ``expression.gif``, and ``before_after.png``.

Contraction names may be a muscle of the model (``zygomaticus_major_L``) or
a muscle kind (``zygomaticus_major``: both sides).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any, Literal

import numpy as np
from pydantic import Field

from pipeline.data import HeadModel, Trajectory
from pipeline.errors import ConfigError, ConfigProblem
from pipeline.stage import Params, stage
from stages.model.tables import EXPRESSIONS
from stages.physics.build import PhysicsParams, build_network, restrict_to_active
from stages.physics.integrate import energy, run_dynamics, static_equilibrium
from stages.physics.loads import JAW_PARTS, Loads, gravity_lps, jaw_transform

__all__ = [
    "ExpressionParams",
    "resolve_contractions",
    "simulate_expression",
    "smoothstep",
]

log = logging.getLogger("headmodel.stages.simulate")


#: the face's sag into the simulated posture is solved to 0.05 mm (it is up to 0.5 mm on the phantom)
SETTLE_TOL_MM = 0.05


class ExpressionParams(Params):
    """How an expression is simulated (what to simulate is ``simulate.expression`` of the run file)."""

    integrator: Literal["implicit", "explicit"] = Field(
        "implicit", description="Backward Euler (stable at any step) or semi-implicit Euler (small steps)."
    )
    step_s: float | None = Field(
        None, gt=0, description="Time step; default one frame (implicit) or the stable step (explicit)."
    )
    newton_iterations: int = Field(1, ge=1, le=20, description="Newton iterations per implicit step.")
    posture: Literal["capture", "upright", "supine", "prone", "none"] = Field(
        "capture",
        description="Gravity's direction in the head frame. 'capture': the posture the shape was captured in "
        "(its gravity is already in the shape, so no settling is needed; a CT is supine); 'upright' "
        "settles the face into the upright posture first (a static solve: 3 Newton iterations, ≤ 0.5 mm of "
        "sag on the phantom); 'none': no gravity.",
    )
    capture_posture: Literal["auto", "upright", "supine", "prone"] = Field(
        "auto", description="The posture the model's shape was captured in (auto: supine for CT, else upright)."
    )
    ramp_fraction: float = Field(
        0.5, gt=0, le=1, description="Fraction of the duration over which contractions and jaw reach their targets."
    )
    active_margin_mm: float | None = Field(
        30.0,
        gt=0,
        description="Simulate only the skin within this distance of a contracting muscle's zone or of tissue "
        "on a moving bone (the rest is held at rest); None simulates the whole skin. At 30 mm a smile's final "
        "face differs from the whole-skin solve by ≤ 0.05 mm (99 % of nodes ≤ 0.006 mm) and is solved ~3× "
        "faster (the tissue's shear ties distant skin to the bone); at 20 mm by ≤ 0.12 mm.",
    )
    physics: PhysicsParams = Field(
        default_factory=PhysicsParams, description="How the model becomes a mass-spring network (stages/physics)."
    )


def smoothstep(t: np.ndarray | float) -> np.ndarray | float:
    """0 → 1 with zero slope at both ends (3t² − 2t³), t clipped to [0, 1].

    Parameters
    ----------
    t : float or ndarray
        The ramp's parameter (time over ramp duration).

    Returns
    -------
    float or ndarray
        The eased value, same shape.

    Examples
    --------
    >>> float(smoothstep(0.5)), float(smoothstep(2.0))
    (0.5, 1.0)
    """
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _kind(name: str) -> str:
    return name[:-2] if name.endswith(("_L", "_R")) else name


def resolve_contractions(model: HeadModel, expression: dict[str, Any]) -> tuple[dict[str, float], dict[str, Any]]:
    """Muscle name -> C_r for an expression spec, and the jaw.

    The preset's contractions come first (a muscle kind means both sides; the preset's jaw opening
    unless the spec gives one), then action units (AU26 and AU27 open the jaw by 12 and 25 deg at
    full intensity; other AUs contract the muscles that serve them), then named contractions, each
    overriding the one before. A preset some of whose muscles the model lacks is a warning.

    Parameters
    ----------
    model : HeadModel
        The model (its muscles and their action units).
    expression : dict
        The run file's ``simulate.expression`` as data: ``preset``, ``action_units``,
        ``contractions``, ``jaw``.

    Returns
    -------
    contractions : dict of str to float
        Muscle name -> C_r in 0..1, only those above 0.
    jaw : dict
        ``opening_deg`` (deg), ``rotation_deg`` (3, deg) and ``translation_mm`` (3, mm, head frame).

    Raises
    ------
    ConfigError
        A contraction names no muscle of the model, an action unit no muscle serves, or the model has
        none of the preset's muscles.

    Examples
    --------
    >>> c, jaw = resolve_contractions(model, {"preset": "smile", "contractions": {"risorius": 0.2}})  # doctest: +SKIP
    >>> c["zygomaticus_major_L"], jaw["opening_deg"]  # doctest: +SKIP
    (0.8, 0.0)
    """
    names = [m.name for m in model.muscles]
    kinds: dict[str, list[str]] = {}
    for n in names:
        kinds.setdefault(_kind(n), []).append(n)
    out: dict[str, float] = {}
    problems: list[ConfigProblem] = []
    jaw = dict(expression.get("jaw") or {})
    jaw.setdefault("opening_deg", 0.0)
    jaw.setdefault("rotation_deg", (0.0, 0.0, 0.0))
    jaw.setdefault("translation_mm", (0.0, 0.0, 0.0))
    preset = expression.get("preset")
    if preset:
        spec = EXPRESSIONS[preset]
        wanted: dict[str, float] = spec["contractions"]  # type: ignore[assignment]
        for kind, c in wanted.items():
            for n in kinds.get(kind, []):
                out[n] = float(c)
        # a model of part of the head (a brain-only CT) lacks the muscles outside it
        present = sorted(k for k in wanted if k in kinds)
        absent = sorted(k for k in wanted if k not in kinds)
        if not present:
            problems.append(
                ConfigProblem(
                    "simulate.expression.preset",
                    f"the model has none of the muscles of '{preset}' ({', '.join(absent)}; a model of part of "
                    "the head: see model.json 'missing')",
                )
            )
        elif absent:
            log.warning("%s without %s (not in the model): only %s contract", preset, ", ".join(absent),
                        ", ".join(present))  # fmt: skip
        if not jaw["opening_deg"]:
            jaw["opening_deg"] = float(spec.get("jaw_opening_deg", 0.0))  # type: ignore[arg-type]
    for au, c in (expression.get("action_units") or {}).items():
        digits = str(au).upper().removeprefix("AU")
        if not digits.isdigit():
            problems.append(ConfigProblem(f"simulate.expression.action_units.{au}", "not an action unit (AU<n>)"))
            continue
        num = int(digits)
        served = [m.name for m in model.muscles if num in m.action_units]
        if num == 26 or num == 27:  # jaw drop / mouth stretch: the jaw, not a facial muscle
            jaw["opening_deg"] = max(float(jaw["opening_deg"]), float(c) * (12.0 if num == 26 else 25.0))
            continue
        if not served:
            problems.append(
                ConfigProblem(f"simulate.expression.action_units.{au}", f"no muscle of the model serves AU{num}")
            )
        for n in served:
            out[n] = max(out.get(n, 0.0), float(c))
    for key, c in (expression.get("contractions") or {}).items():
        targets = [key] if key in names else kinds.get(key, [])
        if not targets:
            problems.append(
                ConfigProblem(
                    f"simulate.expression.contractions.{key}",
                    f"the model has no muscle '{key}'; muscles: {', '.join(sorted(kinds))} (a kind means both sides)",
                )
            )
        for n in targets:
            out[n] = float(c)
    if problems:
        raise ConfigError(problems)
    return {k: v for k, v in out.items() if v > 0}, jaw


def _loads_at(
    model: HeadModel, c_target: np.ndarray, jaw: dict[str, Any], jaw_moves: bool, g: np.ndarray, ramp_s: float
) -> Callable[[float], Loads]:
    """The loads at time t (s): contractions and jaw eased in over ``ramp_s``, gravity constant."""

    def loads(t: float) -> Loads:
        s = float(smoothstep(t / ramp_s))
        motion = {}
        if jaw_moves:
            T = jaw_transform(
                model,
                float(jaw["opening_deg"]) * s,
                tuple(s * float(v) for v in jaw["rotation_deg"]),  # type: ignore[arg-type]
                tuple(s * float(v) for v in jaw["translation_mm"]),  # type: ignore[arg-type]
            )
            motion = {p: T for p in JAW_PARTS}
        return Loads(c_target * s, motion, g)

    return loads


#: More skin faces than this fraction turned over by an expression is warned about (a crease turns a few).
FOLDED_WARN_FRACTION = 0.01


def _folded_report(faces: np.ndarray, skin_mm: np.ndarray, model: HeadModel) -> dict[str, Any]:
    """Skin faces turned over by the motion (:func:`stages.mesh.geometry.folded_faces`) in the final
    frame and at worst, with the skin landmarks nearest to the worst frame's (at most five): where
    the simulated skin folds over, a crease on this coarse mesh or the skin folding through itself."""
    from scipy.spatial import cKDTree

    from stages.mesh.geometry import folded_faces

    counts = folded_faces(faces, skin_mm[0], skin_mm)  # (T, M)
    worst = int(np.argmax(counts.sum(axis=1)))
    near: list[str] = []
    if counts[worst].any():
        names = [k for k, v in model.landmarks.items() if v.mesh == "skin"]
        if names:
            tree = cKDTree(np.array([model.landmarks[k].position_mm for k in names]))
            centres = skin_mm[0][faces[counts[worst]]].mean(axis=1)
            hit, n = np.unique(tree.query(centres)[1], return_counts=True)
            near = [names[i] for i in hit[np.argsort(-n)][:5]]
    return {
        "final_faces": int(counts[-1].sum()),
        "max_faces": int(counts[worst].sum()),
        "worst_frame": worst,
        "of_faces": len(faces),
        "near_landmarks": near,
    }


@stage(
    name="simulate_expression",
    version="5",
    params=ExpressionParams,
    consumes={"model": "head_model", "expression": "plan.expression"},
    produces=("expression_motion",),
)
def simulate_expression(model: HeadModel, expression: dict[str, Any], params: ExpressionParams) -> Trajectory:
    """Integrate eq. (1) for an expression: contractions and jaw ramped in, the skin's motion out.

    The model becomes a mass-spring network; with a posture other than the capture one, the face
    first settles under the gravity difference (a static solve, frame 0); the network is restricted
    to the skin near what moves (``active_margin_mm``); the contractions and the jaw are eased in by
    :func:`smoothstep` over ``ramp_fraction`` of the duration and integrated frame by frame. Skin
    faces turned over by the motion are reported (a warning above 1 % of the skin).

    Parameters
    ----------
    model : HeadModel
        The model (``head_model``), with muscles.
    expression : dict
        The run file's ``simulate.expression`` (``plan.expression``): preset, action units,
        contractions, jaw, ``duration_s`` (s), ``fps``, ``name``.
    params : ExpressionParams
        Integrator, step (s), posture, ramp, active margin (mm) and the network's parameters.

    Returns
    -------
    Trajectory
        Times (T,) s, skin node positions (T, N, 3) LPS mm with the opened skin's faces, the mandible's
        and lower teeth's motion (T, 4, 4) when the jaw moves, skin landmark nodes and ``info``
        (contractions, jaw, solver figures, energies, maximal displacement, folded faces, wall times).

    Raises
    ------
    ConfigError
        The model has no muscles, or the expression names muscles or action units it lacks.

    Examples
    --------
    >>> from stages.simulate.expression import simulate_expression
    >>> motion = simulate_expression(model, {"preset": "smile", "duration_s": 1.0, "fps": 10},
    ...                              posture="upright")  # doctest: +SKIP
    >>> motion.skin_mm.shape[0], motion.info["max_displacement_mm"]  # doctest: +SKIP
    (11, 9.84)
    """
    t0 = time.perf_counter()
    if not model.muscles:
        raise ConfigError([ConfigProblem("simulate.expression", "the model has no muscles (see model.json 'missing')")])
    contractions, jaw = resolve_contractions(model, expression)
    jaw_moves = bool(float(jaw["opening_deg"]) or any(jaw["rotation_deg"]) or any(jaw["translation_mm"]))
    sim = build_network(model, params.physics, jaw_moves=jaw_moves)
    net = sim.network
    t_build = time.perf_counter() - t0
    duration = float(expression.get("duration_s", 2.0))
    fps = float(expression.get("fps", 30.0))
    n_frames = round(duration * fps) + 1
    times = np.linspace(0.0, duration, n_frames)
    ref = params.capture_posture
    g = np.zeros(3) if params.posture == "capture" else gravity_lps(model, params.posture, ref)
    c_target = net.contraction_vector(contractions)
    loads_at = _loads_at(model, c_target, jaw, jaw_moves, g, params.ramp_fraction * duration)
    x_start = net.x0_mm
    settle = {}
    if np.any(g):  # the face at rest in the simulated posture is frame 0
        x_start, st = static_equilibrium(net, net.x0_mm, Loads(np.zeros(len(net.muscles)), {}, g), tol_mm=SETTLE_TOL_MM)
        sag = np.linalg.norm(x_start[: sim.n_skin] - net.x0_mm[: sim.n_skin], axis=1)
        settle = {"max_sag_mm": round(float(sag.max()), 3), **st.to_dict()}
    node_map = np.arange(net.n_nodes)
    if params.active_margin_mm is not None:
        net, node_map = restrict_to_active(
            sim, x_start, list(contractions), JAW_PARTS if jaw_moves else (), params.active_margin_mm
        )
    n_free = int(net.free.sum())
    energies: list[float] = []

    def on_frame(i: int, x: np.ndarray, v: np.ndarray) -> None:
        energies.append(energy(net, x, v, loads_at(float(times[i]))))

    t1 = time.perf_counter()
    frames_sub, stats, h = run_dynamics(
        net, loads_at, times, integrator=params.integrator, dt_s=params.step_s, x_start=x_start[node_map],
        newton_iterations=params.newton_iterations, on_frame=on_frame,
    )  # fmt: skip
    t_dyn = time.perf_counter() - t1
    frames = np.broadcast_to(x_start, (len(times), *x_start.shape)).copy()
    frames[:, node_map] = frames_sub
    motion = {}
    if jaw_moves:
        mats = np.stack([loads_at(float(t)).part_motion["mandible"] for t in times])
        motion = {p: mats for p in JAW_PARTS if p in model.skull}
    landmarks = {k: sim.skin_node(v.vertex) for k, v in model.landmarks.items() if v.mesh == "skin"}
    skin = frames[:, : sim.n_skin]
    disp = np.linalg.norm(skin[-1] - skin[0], axis=1)
    folded = _folded_report(sim.skin_faces, skin, model)
    info = {
        "contractions": {k: round(v, 4) for k, v in sorted(contractions.items())},
        "jaw": {k: (list(v) if isinstance(v, tuple | list) else v) for k, v in jaw.items()},
        "preset": expression.get("preset"),
        "duration_s": duration,
        "fps": fps,
        "integrator": params.integrator,
        "step_s": h,
        "posture": params.posture,
        "gravity_lps_mm_s2": [round(float(v), 3) for v in g],
        "settle": settle,
        "solver": stats.to_dict(),
        "solver_notes": sorted(set(stats.notes)),
        "network": {**sim.report, "free_nodes_simulated": n_free},
        "energy_mj": [round(e, 6) for e in energies],
        "max_displacement_mm": round(float(disp.max()), 3),
        "skin_folded": folded,
        "wall_s": {"build": round(t_build, 3), "dynamics": round(t_dyn, 3)},
    }
    if folded["max_faces"]:
        # creases fold a few faces: at the mouth corners in a smile (24 of 10 000 on the bundled model),
        # at the jaw's angle and chin when it opens (62, surprise); more is the skin folding through itself
        many = folded["max_faces"] > FOLDED_WARN_FRACTION * len(sim.skin_faces)
        log.log(
            logging.WARNING if many else logging.INFO,
            "expression: %d skin face(s) turned over at worst (frame %d), near %s%s",
            folded["max_faces"], folded["worst_frame"], ", ".join(folded["near_landmarks"]),
            f": over {FOLDED_WARN_FRACTION:.0%} of the skin, check the contractions" if many else "",
        )  # fmt: skip
    log.info(
        "expression %s: %d frames, %s, step %.4f s, max displacement %.1f mm, dynamics %.1f s",
        expression.get("name") or expression.get("preset") or "custom", n_frames, params.integrator, h,
        disp.max(), t_dyn,
    )  # fmt: skip
    name = expression.get("name") or expression.get("preset") or "custom"
    return Trajectory(str(name), times, skin, sim.skin_faces, sim.skin_vertex, motion, landmarks, info)
