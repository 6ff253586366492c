"""Contraction estimation, the inverse of an expression (an application in the paper: "from an observed
expression, infer how much each muscle contracted").

Given where skin points are in an observed expression — 3D positions
(``name,x_mm,y_mm,z_mm``, LPS, in the model's frame) or 2D pixels of a
frontal photo (``name,u_px,v_px``) with a known pinhole camera — find the
contraction rates C_r ∈ [0, 1] of the muscles and the jaw parameters that
make the model's static equilibrium match them, by bounded nonlinear least
squares (``scipy.optimize.least_squares``, trust-region reflective).

Points are named by the model's skin landmarks (``Ch_L``, ``Ls``, ...) or as
``vertex:<i>``, a vertex of the model's skin (markers stuck on the face).

The forward model is the static equilibrium of eq. (1) under the loads
(:func:`stages.physics.integrate.static_equilibrium`), warm-started from the
previous solve. Its Jacobian is exact, not by finite differences: at the
equilibrium ``f(x, p) = 0``, so ``dx/dp = K⁻¹ ∂f/∂p`` with the tangent ``K``
factorised once per iteration; ``∂f/∂C_r`` is analytic (the muscles' rest
length and stage stiffness), ``∂f/∂jaw`` comes through the springs tied to
the moving mandible.

Uncertainty: the covariance ``s² (JᵀJ)⁻¹`` at the solution (``s²`` the
residual variance, or the given noise level), its square-root diagonal as
the standard error of each parameter, plus the Jacobian's condition
number; a muscle the points cannot see (no target near its zone) shows up
as a large standard error, not as a confident number.
"""

from __future__ import annotations

import csv
import hashlib
import json
import logging
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field
from scipy.optimize import least_squares

from pipeline.data import HeadModel
from pipeline.errors import ConfigError, ConfigProblem, InputError
from pipeline.folders import make_staging, manifest, replace_blockers, replace_dir, summarise_paths, unwritable_error
from pipeline.stage import Params, stage
from stages.physics.build import PhysicsParams, SimModel, build_network, restrict_to_active
from stages.physics.integrate import LinearSolver, SolveStats, static_equilibrium
from stages.physics.loads import JAW_PARTS, Loads, jaw_transform, node_positions
from stages.physics.network import Network

__all__ = [
    "JAW_PARAMETERS",
    "Camera",
    "EstimateParams",
    "EstimateResult",
    "Forward",
    "estimate_contractions",
    "read_targets",
]

log = logging.getLogger("headmodel.stages.simulate")

#: jaw parameters the estimator can solve for, with their bounds
JAW_PARAMETERS: dict[str, tuple[float, float]] = {
    "opening_deg": (-2.0, 40.0),
    "protrusion_mm": (-8.0, 10.0),  # head −y (anterior) is positive protrusion
    "lateral_mm": (-8.0, 8.0),  # head +x (to the left)
}


@dataclass(frozen=True)
class Camera:
    """A pinhole camera in the model's frame (LPS mm): image x to the right, y down."""

    position_mm: tuple[float, float, float]
    look_at_mm: tuple[float, float, float]
    focal_px: float
    principal_px: tuple[float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)

    def axes(self) -> np.ndarray:
        """The camera's axes.

        Returns
        -------
        (3, 3) float64 ndarray
            Rows: image-right, image-down, forward (unit vectors, LPS).
        """
        f = np.asarray(self.look_at_mm, float) - np.asarray(self.position_mm, float)
        f /= np.linalg.norm(f)
        r = np.cross(f, np.asarray(self.up, float))
        r /= np.linalg.norm(r)
        return np.array([r, np.cross(f, r), f])

    def project(self, p_mm: np.ndarray) -> np.ndarray:
        """Pinhole projection of points to pixels.

        Parameters
        ----------
        p_mm : (K, 3) float ndarray
            Points (LPS mm), in front of the camera.

        Returns
        -------
        (K, 2) float64 ndarray
            (x right, y down) px.

        Examples
        --------
        >>> cam = Camera((0.0, -1000.0, 0.0), (0.0, 0.0, 0.0), 2000.0, (500.0, 500.0))
        >>> cam.project(np.array([[10.0, 0.0, 0.0]]))
        array([[520., 500.]])
        """
        q = (np.asarray(p_mm) - np.asarray(self.position_mm)) @ self.axes().T
        return np.asarray(self.principal_px) + self.focal_px * q[:, :2] / q[:, 2:3]

    def project_jacobian(self, p_mm: np.ndarray) -> np.ndarray:
        """The projection's derivative at points.

        Parameters
        ----------
        p_mm : (K, 3) float ndarray
            Points (LPS mm).

        Returns
        -------
        (K, 2, 3) float64 ndarray
            d(pixel)/d(point) (px/mm).
        """
        A = self.axes()
        q = (np.asarray(p_mm) - np.asarray(self.position_mm)) @ A.T
        z = q[:, 2]
        J = np.zeros((len(q), 2, 3))
        for i in range(2):
            J[:, i] = self.focal_px * (A[i][None] / z[:, None] - (q[:, i] / z**2)[:, None] * A[2][None])
        return J


class EstimateParams(Params):
    """How contractions are estimated."""

    noise_mm: float = Field(0.5, gt=0, description="Expected error of a 3D target (or, for 2D targets, in px).")
    max_iterations: int = Field(30, ge=1, le=200, description="Least-squares iterations (Jacobian evaluations).")
    active_margin_mm: float | None = Field(
        30.0, gt=0, description="Region of interest around the estimated muscles' zones (see the expression stage)."
    )
    physics: PhysicsParams = Field(
        default_factory=PhysicsParams, description="How the model becomes a mass-spring network (stages/physics)."
    )


@dataclass
class EstimateResult:
    """Estimated C_r per muscle and jaw parameters, with residuals and standard errors."""

    contractions: dict[str, float]
    jaw: dict[str, float]
    std_error: dict[str, float]
    residual_mm: dict[str, float]
    rms_residual: float
    units: str
    condition_number: float
    iterations: int
    wall_s: float
    poorly_determined: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    fitted_skin_mm: np.ndarray | None = field(default=None, repr=False)
    fitted_skin_faces: np.ndarray | None = field(default=None, repr=False)

    def to_dict(self) -> dict[str, Any]:
        """The result as JSON-ready data (``estimate.json``), without the fitted skin's arrays.

        Returns
        -------
        dict
            Every field but ``fitted_skin_mm`` and ``fitted_skin_faces``.
        """
        return {k: v for k, v in self.__dict__.items() if not k.startswith("fitted_")}


def read_targets(path: str | Path) -> tuple[dict[str, np.ndarray], str]:
    """Target points from a CSV: ``name,x_mm,y_mm,z_mm`` (3D, LPS) or ``name,u_px,v_px`` (2D).

    Rows with an empty name are skipped.

    Parameters
    ----------
    path : str or pathlib.Path
        The targets CSV.

    Returns
    -------
    targets : dict of str to ndarray
        Name -> (3,) LPS mm or (2,) px.
    units : {'mm', 'px'}
        Which kind the header says.

    Raises
    ------
    InputError
        The file is missing, empty, has another header, a malformed row (named) or no points.

    Examples
    --------
    >>> targets, units = read_targets("configs/expression_targets_smile.csv")  # doctest: +SKIP
    >>> units, sorted(targets)[:3]  # doctest: +SKIP
    ('mm', ['Ch_L', 'Ch_R', 'Li'])
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "the targets file does not exist.", "Give simulate.estimate.targets as a CSV file.")
    with open(p, newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        raise InputError(p, "the targets file is empty.", "Write a header 'name,x_mm,y_mm,z_mm' and one row per point.")
    head = [h.strip().lower() for h in rows[0]]
    if head[:4] == ["name", "x_mm", "y_mm", "z_mm"]:
        dim, units = 3, "mm"
    elif head[:3] == ["name", "u_px", "v_px"]:
        dim, units = 2, "px"
    else:
        raise InputError(
            p, f"the header is {rows[0]}.", "Use 'name,x_mm,y_mm,z_mm' (3D, LPS mm) or 'name,u_px,v_px' (photo pixels)."
        )
    out: dict[str, np.ndarray] = {}
    for i, row in enumerate(rows[1:], start=2):
        if not row or not row[0].strip():
            continue
        try:
            out[row[0].strip()] = np.array([float(v) for v in row[1 : 1 + dim]], float)
        except (ValueError, IndexError):
            raise InputError(p, f"row {i} ({row}) is not a name and {dim} numbers.", "Fix or remove the row.") from None
        if len(out[row[0].strip()]) != dim:
            raise InputError(p, f"row {i} has fewer than {dim} coordinates.", "Fix or remove the row.")
    if not out:
        raise InputError(p, "the targets file has no points.", "Add one row per observed point.")
    return out, units


class Forward:
    """The forward model p -> observed point positions, with its exact Jacobian (module docstring).

    ``p`` holds the estimated muscles' C_r, then the jaw parameters (:data:`JAW_PARAMETERS`' units:
    deg, mm). Each solve is warm-started from the previous equilibrium.

    Parameters
    ----------
    model : HeadModel
        The model.
    sim : SimModel
        Its whole network and node maps (:func:`stages.physics.build.build_network`).
    net : Network
        The network solved (the whole one, or its active part).
    node_map : (N',) int ndarray
        ``net``'s nodes as nodes of ``sim``'s network.
    muscles : list of str
        The muscles estimated.
    jaw_params : list of str
        The jaw parameters estimated.
    obs_nodes : (K,) int ndarray
        The observed points' nodes in ``sim``'s network.
    """

    def __init__(
        self,
        model: HeadModel,
        sim: SimModel,
        net: Network,
        node_map: np.ndarray,
        muscles: list[str],
        jaw_params: list[str],
        obs_nodes: np.ndarray,
    ):
        self.model, self.sim, self.net = model, sim, net
        self.muscles, self.jaw_params = muscles, jaw_params
        full_to_sub = {int(n): i for i, n in enumerate(node_map)}
        self.obs = np.array([full_to_sub.get(int(n), -1) for n in obs_nodes])
        self.obs_fixed = sim.network.x0_mm[obs_nodes]
        self.m_index = np.array([net.muscles.index(m) for m in muscles], int)
        self.x = net.x0_mm.copy()
        self.stats = SolveStats()
        self.free_pos = {int(n): i for i, n in enumerate(net.free_index)}
        self.n_solves = 0
        self.last_p: np.ndarray | None = None

    @property
    def n_params(self) -> int:
        return len(self.muscles) + len(self.jaw_params)

    def loads(self, p: np.ndarray) -> Loads:
        """The loads of parameters ``p``: the muscles' contractions and the jaw's motion.

        Parameters
        ----------
        p : (P,) float ndarray
            C_r of the estimated muscles, then the jaw parameters.

        Returns
        -------
        Loads
            Contractions (M,) and, when a jaw parameter is non-zero, the mandible's and lower teeth's motion.
        """
        c = np.zeros(len(self.net.muscles))
        c[self.m_index] = p[: len(self.muscles)]
        jp = dict(zip(self.jaw_params, p[len(self.muscles) :], strict=True))
        motion = {}
        if any(jp.values()):
            T = jaw_transform(
                self.model, jp.get("opening_deg", 0.0), (0.0, 0.0, 0.0),
                (jp.get("lateral_mm", 0.0), -jp.get("protrusion_mm", 0.0), 0.0),
            )  # fmt: skip
            motion = {part: T for part in JAW_PARTS}
        return Loads(c, motion)

    def solve(self, p: np.ndarray) -> np.ndarray:
        """Equilibrium positions of the observed points for parameters ``p``.

        Parameters
        ----------
        p : (P,) float ndarray
            The parameters.

        Returns
        -------
        (K, 3) float64 ndarray
            The observed points (LPS mm); those outside the solved network stay at rest.
        """
        self.x, _ = static_equilibrium(self.net, self.x, self.loads(p), stats=self.stats)
        self.n_solves += 1
        self.last_p = np.array(p, float)
        return self.observed(self.x)

    def observed(self, x: np.ndarray) -> np.ndarray:
        """The observed points in positions ``x`` of the solved network.

        Parameters
        ----------
        x : (N', 3) float ndarray
            Node positions of ``net`` (LPS mm).

        Returns
        -------
        (K, 3) float64 ndarray
            The observed points (those outside ``net`` at rest).
        """
        out = self.obs_fixed.copy()
        ok = self.obs >= 0
        out[ok] = x[self.obs[ok]]
        return out

    def jacobian(self, p: np.ndarray) -> np.ndarray:
        """d(observed)/dp at the equilibrium of the last :meth:`solve` (of ``p``; solved again otherwise).

        Muscle columns are analytic (rest length and stage stiffness); jaw columns come through the
        springs tied to the moving bone (its motion differentiated centrally).

        Parameters
        ----------
        p : (P,) float ndarray
            The parameters.

        Returns
        -------
        (K, 3, P) float64 ndarray
            mm per unit of each parameter (0 for observed points outside the solved network).
        """
        if self.last_p is None or not np.array_equal(self.last_p, p):
            self.solve(p)  # least squares may ask at a point other than its last trial
        net = self.net
        loads = self.loads(p)
        s = net.state(self.x, loads.contractions)
        solver = LinearSolver(net, 0.0, 0.0, self.stats)
        solver.factorise(s)
        assert solver.lu is not None
        free = net.free_index
        cols = []
        c = loads.contractions
        k = net.stiffness(c)
        band = max(net.switch_band, 1e-9)
        cd = np.where(net.driver >= 0, c[np.maximum(net.driver, 0)], 0.0)
        in_band = (cd > net.switch_cr) & (cd < net.switch_cr + band)
        dk = np.where(in_band, (net.k2 - net.k1) / band, 0.0)
        g = np.where(k > 0, s.T / np.maximum(k, 1e-30), 0.0)
        for mi in self.m_index:
            rows = net.driver == mi
            dT = np.where(rows, dk * g + s.k * net.rest_mm * net.shorten, 0.0)
            df = -(net.gt_csr @ (dT[:, None] * s.u))[free]
            cols.append(solver.lu.solve(df.ravel()).reshape(-1, 3))
        for j in range(len(self.jaw_params)):
            eps = 1e-3
            dp = np.zeros_like(p)
            dp[len(self.muscles) + j] = eps
            xa = node_positions(net, self.x, self.loads(p + dp))
            xb = node_positions(net, self.x, self.loads(p - dp))
            dxb = (xa - xb) / (2 * eps)
            dxb[free] = 0.0
            df = -net.tangent_apply(s, dxb)[free]
            cols.append(solver.lu.solve(df.ravel()).reshape(-1, 3))
        J = np.zeros((len(self.obs), 3, self.n_params))
        pos = np.array([self.free_pos.get(int(o), -1) if o >= 0 else -1 for o in self.obs])
        for q, col in enumerate(cols):
            ok = pos >= 0
            J[ok, :, q] = col[pos[ok]]
        return J


def _is_vertex_name(name: str, n_vertices: int) -> bool:
    head, _, tail = name.partition(":")
    return head == "vertex" and tail.isdigit() and int(tail) < n_vertices


def _observation_nodes(model: HeadModel, sim: SimModel, names: list[str]) -> tuple[np.ndarray, list[str]]:
    nodes, unknown = [], []
    for n in names:
        if n.startswith("vertex:"):
            v = int(n.split(":", 1)[1])
            if not 0 <= v < model.skin.n_vertices:
                unknown.append(n)
                continue
            nodes.append(sim.skin_node(v))
        elif n in model.landmarks and model.landmarks[n].mesh == "skin":
            nodes.append(sim.skin_node(model.landmarks[n].vertex))
        else:
            unknown.append(n)
    return np.asarray(nodes, np.int64), unknown


def _full_skin(sim: SimModel, fw: Forward, node_map: np.ndarray) -> np.ndarray:
    x = sim.network.x0_mm.copy()
    x[node_map] = fw.x
    return x[: sim.n_skin]


def estimate_contractions(
    model: HeadModel,
    targets: dict[str, np.ndarray],
    *,
    camera: Camera | None = None,
    muscles: list[str] | None = None,
    jaw: list[str] = ("opening_deg",),  # type: ignore[assignment]
    params: EstimateParams | None = None,
) -> EstimateResult:
    """Estimate C_r per muscle and the jaw from target points (module docstring).

    Parameters
    ----------
    model : HeadModel
        The model, with muscles.
    targets : dict of str to ndarray
        Skin landmark name or ``vertex:<i>`` -> (3,) LPS mm, or (2,) pixels with ``camera``.
    camera : Camera, optional
        The pinhole camera of 2D targets.
    muscles : list of str, optional
        The muscles to estimate (default all).
    jaw : list of str, optional
        Jaw parameters to estimate (``JAW_PARAMETERS``).
    params : EstimateParams, optional
        Noise level, iterations, active margin and the network's parameters.

    Returns
    -------
    EstimateResult
        Contractions and jaw, standard errors, residual per target (mm or px), RMS residual, the
        Jacobian's condition number, iterations, wall time (s), the poorly determined muscles (standard
        error > 0.1), notes and the fitted skin.

    Raises
    ------
    ConfigError
        An unknown muscle, jaw parameter or target name, or 2D targets without a camera (3D with one).

    Examples
    --------
    >>> from stages.simulate.estimate import estimate_contractions, read_targets
    >>> targets, _ = read_targets("configs/expression_targets_smile.csv")  # doctest: +SKIP
    >>> res = estimate_contractions(model, targets,
    ...                             muscles=["zygomaticus_major_L", "zygomaticus_major_R"])  # doctest: +SKIP
    >>> res.contractions, res.rms_residual  # doctest: +SKIP
    ({'zygomaticus_major_L': 0.79, 'zygomaticus_major_R': 0.81}, 0.21)
    """
    t0 = time.perf_counter()
    params = params or EstimateParams()
    all_muscles = [m.name for m in model.muscles]
    muscles = list(all_muscles if muscles is None else muscles)
    problems = [
        ConfigProblem("simulate.estimate.muscles", f"unknown muscle '{m}'") for m in muscles if m not in all_muscles
    ]
    problems += [
        ConfigProblem("simulate.estimate.jaw", f"unknown jaw parameter '{j}'; use {list(JAW_PARAMETERS)}")
        for j in jaw
        if j not in JAW_PARAMETERS
    ]
    if problems:
        raise ConfigError(problems)
    sim = build_network(model, params.physics, jaw_moves=bool(jaw))
    names = sorted(targets)
    obs_nodes, unknown = _observation_nodes(model, sim, names)
    if unknown:
        raise ConfigError(
            [
                ConfigProblem("simulate.estimate.targets", f"'{n}' is no skin landmark or vertex:<i> of the model")
                for n in unknown
            ]
        )
    units = "px" if camera is not None else "mm"
    target = np.array([targets[n] for n in names], float)
    if target.shape[1] != (2 if camera is not None else 3):
        raise ConfigError(
            [ConfigProblem("simulate.estimate.targets", "2D targets need a camera; 3D targets need none")]
        )
    net, node_map = sim.network, np.arange(sim.network.n_nodes)
    if params.active_margin_mm is not None:
        net, node_map = restrict_to_active(
            sim, sim.network.x0_mm, muscles, JAW_PARTS if jaw else (), params.active_margin_mm
        )
    fw = Forward(model, sim, net, node_map, muscles, list(jaw), obs_nodes)
    sigma = params.noise_mm

    def predict(p: np.ndarray) -> np.ndarray:
        x = fw.solve(p)
        return camera.project(x) if camera is not None else x

    def residual(p: np.ndarray) -> np.ndarray:
        return ((predict(p) - target) / sigma).ravel()

    def jac(p: np.ndarray) -> np.ndarray:
        J = fw.jacobian(p)  # (K, 3, P)
        if camera is not None:
            J = np.einsum("kij,kjp->kip", camera.project_jacobian(fw.observed(fw.x)), J)
        return J.reshape(-1, fw.n_params) / sigma

    lo = np.r_[np.zeros(len(muscles)), [JAW_PARAMETERS[j][0] for j in jaw]]
    hi = np.r_[np.ones(len(muscles)), [JAW_PARAMETERS[j][1] for j in jaw]]
    p0 = np.clip(np.r_[np.full(len(muscles), 0.05), np.zeros(len(jaw))], lo, hi)
    sol = least_squares(residual, p0, jac=jac, bounds=(lo, hi), method="trf", x_scale="jac",
                        max_nfev=params.max_iterations, ftol=1e-8, xtol=1e-6, gtol=1e-8)  # fmt: skip
    p = sol.x
    fw.solve(p)
    r = predict(p) - target
    per_point = np.linalg.norm(r, axis=1)
    J = jac(p)
    m, n = J.shape
    dof = max(m - n, 1)
    s2 = float(np.sum((r / sigma) ** 2)) / dof
    sv = np.linalg.svd(J, compute_uv=False)
    cond = float(sv[0] / max(sv[-1], 1e-300))
    # a parameter the points cannot see has a (near) zero Jacobian column: its standard error
    # must come out large, so invert JᵀJ with a tiny ridge instead of a pseudo-inverse (which
    # would report 0 for exactly the unobservable ones)
    JtJ = J.T @ J
    ridge = 1e-10 * float(np.trace(JtJ) / n or 1.0)
    cov = np.linalg.inv(JtJ + ridge * np.eye(n)) * max(s2, 1.0)
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    labels = muscles + list(jaw)
    poorly = [labels[i] for i in range(len(muscles)) if std[i] > 0.1]
    res = EstimateResult(
        contractions={mu: round(float(p[i]), 4) for i, mu in enumerate(muscles)},
        jaw={j: round(float(p[len(muscles) + i]), 4) for i, j in enumerate(jaw)},
        std_error={labels[i]: round(float(std[i] * 1.0), 4) for i in range(n)},
        residual_mm={nm: round(float(v), 4) for nm, v in zip(names, per_point, strict=True)},
        rms_residual=round(float(np.sqrt(np.mean(per_point**2))), 4),
        units=units,
        condition_number=cond,
        iterations=int(sol.njev or 0),
        wall_s=round(time.perf_counter() - t0, 2),
        poorly_determined=poorly,
        fitted_skin_mm=_full_skin(sim, fw, node_map),
        fitted_skin_faces=sim.skin_faces,
        notes=sorted(set(fw.stats.notes)) + ([] if sol.success else [f"least squares: {sol.message}"]),
    )
    log.info(
        "estimated %d muscles + %d jaw parameters from %d points: rms residual %.3f %s, %d iterations, %.1f s",
        len(muscles), len(jaw), len(names), res.rms_residual, units, res.iterations, res.wall_s,
    )  # fmt: skip
    return res


@stage(
    name="estimate_expression",
    version="2",
    params=EstimateParams,
    consumes={"model": "head_model", "spec": "plan.estimate"},
    produces=("written.estimate",),
    sink=True,
)
def estimate_expression(
    model: HeadModel, spec: dict[str, Any], params: EstimateParams, out_dir: Path
) -> dict[str, Any]:
    """Write ``simulation/estimate-<name>/``: the estimated contractions and jaw, residuals and fitted face.

    The folder holds ``estimate.json`` (the estimate, the targets' SHA-256 and the folder's
    manifest), ``residuals.csv`` (the residual per target) and ``fitted_skin.vtp`` (the model's face
    at the estimate), written by :func:`write_estimate`.

    Parameters
    ----------
    model : HeadModel
        The model (``head_model``).
    spec : dict
        The run file's ``simulate.estimate`` (``plan.estimate``): ``targets``, ``camera``,
        ``muscles``, ``jaw``, ``name``.
    params : EstimateParams
        Noise level, iterations, active margin and the network's parameters.
    out_dir : pathlib.Path
        The (staging) run folder.

    Returns
    -------
    dict
        ``folder`` (the estimate folder, relative to the run folder), ``files``, ``rms_residual`` and
        ``units``.

    Raises
    ------
    InputError
        The targets cannot be read, name no skin landmark, disagree with the camera, or the estimate's
        folder cannot be replaced or written.
    ConfigError
        An unknown muscle or jaw parameter.

    Examples
    --------
    >>> from stages.simulate.estimate import estimate_expression
    >>> spec = {"targets": "configs/expression_targets_smile.csv", "name": "observed"}
    >>> estimate_expression(model, spec, out_dir=Path("runs/ct"), noise_mm=1.0)["files"]  # doctest: +SKIP
    ['estimate.json', 'residuals.csv', 'fitted_skin.vtp']
    """
    out = write_estimate(model, spec, params, out_dir / "simulation")
    # relative to the run folder, as the other writers' (the staging folder's absolute path is no output)
    return {**out, "folder": Path(out["folder"]).relative_to(out_dir).as_posix()}


def write_estimate(model: HeadModel, spec: dict[str, Any], params: EstimateParams, folder_root: Path) -> dict[str, Any]:
    """Read an ``Estimate`` spec's (dict) targets, estimate, write ``estimate-<name>/`` under ``folder_root``.

    The folder is staged and replaces an earlier estimate of the same name only when that holds
    nothing but what its estimate wrote.

    Parameters
    ----------
    model : HeadModel
        The model.
    spec : dict
        ``targets`` (CSV path), ``camera`` (for pixel targets), ``muscles``, ``jaw``, ``name``.
    params : EstimateParams
        The estimate's parameters.
    folder_root : pathlib.Path
        The folder to write ``estimate-<name>/`` into (a run's ``simulation/``).

    Returns
    -------
    dict
        ``folder`` (the estimate folder's path), ``files``, ``rms_residual`` and ``units``.

    Raises
    ------
    InputError
        The targets cannot be read, name no skin landmark, disagree with the camera, or the destination
        holds files the estimate did not write or cannot be written.
    ConfigError
        An unknown muscle or jaw parameter.
    """
    from pipeline.data import Mesh
    from stages.io.meshes import write_mesh
    from stages.io.simulation_files import safe_name

    targets, units = read_targets(spec["targets"])
    skin_lms = {k for k, v in model.landmarks.items() if v.mesh == "skin"}
    unknown = [n for n in targets if n not in skin_lms and not _is_vertex_name(n, model.skin.n_vertices)]
    if unknown:
        raise InputError(
            spec["targets"], f"these names are no skin landmark of the model: {', '.join(unknown)}.",
            f"Use the model's skin landmarks ({', '.join(sorted(skin_lms))}) or vertex:<i> for a skin vertex.",
        )  # fmt: skip
    cam = spec.get("camera")
    camera = None if cam is None else Camera(
        tuple(cam["position_mm"]), tuple(cam["look_at_mm"]), float(cam["focal_px"]), tuple(cam["principal_px"]),
        tuple(cam.get("up", (0.0, 0.0, 1.0))),
    )  # fmt: skip
    if (units == "px") != (camera is not None):
        raise InputError(
            spec["targets"], f"the targets are in {units} but a camera is {'' if camera else 'not '}given.",
            "Give simulate.estimate.camera for pixel targets, and none for 3D (mm) targets.",
        )  # fmt: skip
    res = estimate_contractions(
        model, targets, camera=camera, muscles=spec.get("muscles"), jaw=list(spec.get("jaw", ["opening_deg"])),
        params=params,
    )  # fmt: skip
    final = Path(folder_root) / f"estimate-{safe_name(str(spec.get('name', 'observed')))}"
    _check_estimate_destination(final)
    try:
        folder = make_staging(final)  # written, then renamed
    except OSError as exc:
        raise unwritable_error(final, exc, "the estimate's folder") from None
    try:
        with open(folder / "residuals.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["name", f"residual_{res.units}"])
            for k, v in res.residual_mm.items():
                w.writerow([k, f"{v:.4f}"])
        files = ["estimate.json", "residuals.csv"]
        if res.fitted_skin_mm is not None:
            write_mesh(Mesh(res.fitted_skin_mm, res.fitted_skin_faces, name="skin"), folder / "fitted_skin.vtp")
            files.append("fitted_skin.vtp")
        # provenance: which targets, by content (the stage reads the file itself and is not cached); the
        # manifest: what a later estimate of the same name may replace
        digest = hashlib.sha256(Path(spec["targets"]).read_bytes()).hexdigest()
        doc = {"targets_file": "simulate.estimate.targets", "targets_sha256": digest, **res.to_dict()}
        doc["files"] = manifest(folder)
        (folder / ESTIMATE_RECORD).write_text(json.dumps(doc, indent=1))
        replace_dir(folder, final)
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    return {"folder": str(final), "files": files, "rms_residual": res.rms_residual, "units": res.units}


#: an estimate folder's record of itself (results, provenance and the manifest of its files)
ESTIMATE_RECORD = "estimate.json"


def _check_estimate_destination(final: Path) -> None:
    """Refuse to replace an estimate folder that holds what its estimate did not write (or is none)."""
    blockers = replace_blockers(final, ESTIMATE_RECORD)
    if blockers is None:
        return
    what = (
        "it is not an estimate folder (no estimate.json listing its files)"
        if not blockers
        else f"it holds files its estimate did not write, or that changed since: {summarise_paths(blockers)}"
    )
    raise InputError(
        final,
        f"an estimate of this name exists, and {what}; writing the estimate replaces the whole folder.",
        "Move those files out, give the estimate another name (--name), or write it elsewhere (-o).",
    )
