"""Time integration of eq. (1) and the static equilibrium, vectorised over springs.

* **explicit**: semi-implicit (symplectic) Euler, ``v += h/m (f − R v⁺)``,
  ``x += h v⁺`` with the viscous term taken at the new velocity (a diagonal,
  so still explicit and unconditionally stable in the damping); the step must
  stay below ``2/ω_max``, bounded by Gershgorin's theorem on ``M⁻¹K``
  (:func:`stable_step_s`).
* **implicit**: backward Euler, ``(M + hR + h²K) Δv = h (f − R v − h K v)``
  (the linearised step of Baraff & Witkin 1998; further Newton iterations on
  request), stable at any step, so one step per video frame.
* **static**: the equilibrium ``f(x) = 0`` by Newton's method with an
  energy line search.

Linear systems are solved by conjugate gradients on the exact tangent
(applied matrix-free, muscles included), preconditioned by a sparse LU
factorisation of the springs' part, factorised once per step size and
refreshed when CG slows down.

Kinematic (bone) nodes are placed by the loads at every step; the springs
tied to them carry the motion into the tissue.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from stages.physics.loads import Loads, node_positions
from stages.physics.network import Network, SpringState, assemble_tangent

__all__ = [
    "LinearSolver",
    "SolveStats",
    "energy",
    "explicit_step",
    "implicit_step",
    "run_dynamics",
    "stable_step_s",
    "static_equilibrium",
]

log = logging.getLogger("headmodel.stages.physics")

#: CG relative residual of static (Newton) solves; 1e-8 keeps the solve error far below 1 µm
CG_RTOL = 1e-8
#: ... and of a time step's velocity update: 1 % of one frame's update. The error does not
#: accumulate (every step recomputes the forces, so the motion settles where they balance):
#: measured on the phantom's smile, every frame within 0.012 mm of the solve at 1e-4 (final
#: frame 0.002 mm), at 25 instead of 34 ms per frame
DYNAMIC_CG_RTOL = 1e-2
#: static solves stop when the largest Newton update is below this: 10 µm, a tenth of the
#: smallest tolerance any check uses (0.1 mm), far below what a face can show
STATIC_TOL_MM = 0.01
#: a static solve has stalled (in folding modes) when three Newton iterations together lower the
#: energy by less than 1 µJ while moving nodes by less than 0.2 mm
STALL_ENERGY_MJ = 1e-3
STALL_MOVE_MM = 0.2
#: refactorise the preconditioner when CG needs more iterations than this
REFRESH_ITERATIONS = 8


@dataclass
class SolveStats:
    """Counters of the linear solves (for reports and benchmarks)."""

    solves: int = 0
    cg_iterations: int = 0
    factorisations: int = 0
    newton_iterations: int = 0
    steps: int = 0
    converged: bool = True
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, object]:
        """The counters as JSON-ready data.

        Returns
        -------
        dict
            ``steps``, ``linear_solves``, ``cg_iterations``, ``factorisations``, ``newton_iterations``,
            ``converged``.
        """
        return {
            "steps": self.steps,
            "linear_solves": self.solves,
            "cg_iterations": self.cg_iterations,
            "factorisations": self.factorisations,
            "newton_iterations": self.newton_iterations,
            "converged": self.converged,
        }


def _dofs(idx: np.ndarray) -> np.ndarray:
    return (3 * idx[:, None] + np.arange(3)[None]).ravel()


class LinearSolver:
    """Solves ``(a·M + b·R + K(x)) y = r`` on the free nodes (see module docstring).

    ``a``, ``b``: the mass and damping coefficients (1/h², 1/h for a step of
    ``h`` written per unit h²; 0, 0 for statics, where a tiny multiple of the
    stiffness diagonal keeps the preconditioner regular).

    Parameters
    ----------
    net : Network
        The network.
    a : float
        Mass coefficient (1/s²).
    b : float
        Damping coefficient (1/s).
    stats : SolveStats
        Counters to update.
    rtol : float, optional
        CG's relative residual.
    """

    def __init__(self, net: Network, a: float, b: float, stats: SolveStats, rtol: float = CG_RTOL):
        self.net, self.a, self.b, self.stats, self.rtol = net, a, b, stats, rtol
        self.free = net.free_index
        self.shift = a * net.mass_t[self.free] + b * net.damping_n_s_per_mm[self.free]  # (F,)
        self.lu: spla.SuperLU | None = None
        self.reg = 0.0
        self.last_dv: np.ndarray | None = None
        # only springs touching a free node enter the system; their free columns only
        self.rows = np.unique(net.G[:, self.free].nonzero()[0])
        self.Gf = net.G[self.rows][:, self.free].tocsr()
        self.Gft = self.Gf.T.tocsr()

    def factorise(self, s: SpringState) -> None:
        """Factorise the preconditioner: a sparse LU of the springs' tangent plus the mass and damping shift.

        Single precision when ``rtol`` is 1e-6 or looser (the dynamics), else double.

        Parameters
        ----------
        s : SpringState
            The configuration whose tangent is factorised.
        """
        r = self.rows
        Kff = assemble_tangent(self.Gf, s.u[r], s.k[r], s.geo[r]).tocsc()
        if self.a == 0.0 and self.b == 0.0:
            # statics: membrane nodes have (almost) no out-of-plane stiffness at rest; a
            # Levenberg shift of 1e-6 of the mean diagonal keeps the Newton step finite
            self.reg = 1e-6 * float(np.abs(Kff.diagonal()).mean() or 1.0)
        A0 = Kff + sp.diags(np.repeat(self.shift, 3) + self.reg)
        # minimum-degree ordering on AᵀA+A with symmetric pivoting: the matrix is SPD; ~4x less fill than COLAMD
        # the dynamics' preconditioner in single precision (CG stays in double): the triangular
        # solves are memory-bound, and a preconditioner needs no more than 7 digits
        dtype = np.float32 if self.rtol >= 1e-6 else np.float64
        self.lu = spla.splu(
            A0.astype(dtype).tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
        )
        self.stats.factorisations += 1

    def solve(self, s: SpringState, rhs_f: np.ndarray, x0: np.ndarray | None = None) -> np.ndarray:
        """Solve for free-node vectors given the right-hand side on the free nodes.

        Conjugate gradients on the exact tangent at ``s`` (matrix-free), preconditioned by the last
        factorisation (made now when there is none); a solve that needs more than
        :data:`REFRESH_ITERATIONS` iterations drops the factorisation so the next solve refreshes it.

        Parameters
        ----------
        s : SpringState
            The current configuration.
        rhs_f : (F, 3) float ndarray
            The right-hand side on the free nodes.
        x0 : (F, 3) float ndarray, optional
            A starting guess.

        Returns
        -------
        (F, 3) float64 ndarray
            The solution on the free nodes.
        """
        if self.lu is None:
            self.factorise(s)
        free = self.free
        shift3 = np.repeat(self.shift, 3) + self.reg
        r = self.rows
        u, geo = s.u[r], s.geo[r]
        axial = (s.k[r] - geo)[:, None]
        Gf, Gft = self.Gf, self.Gft

        def apply(y: np.ndarray) -> np.ndarray:
            dv = Gf @ y.reshape(-1, 3)
            a = np.einsum("ij,ij->i", u, dv)
            w = axial * (a[:, None] * u) + geo[:, None] * dv
            return (Gft @ w).ravel() + shift3 * y

        A = spla.LinearOperator((3 * len(free), 3 * len(free)), matvec=apply, dtype=float)
        assert self.lu is not None
        lu = self.lu
        if lu.L.dtype == np.float32:

            def precondition(r: np.ndarray) -> np.ndarray:
                return lu.solve(r.astype(np.float32)).astype(np.float64)

        else:
            precondition = lu.solve
        P = spla.LinearOperator(A.shape, matvec=precondition, dtype=float)
        it = [0]

        def count(_: np.ndarray) -> None:
            it[0] += 1

        b = rhs_f.ravel()
        y, info = spla.cg(A, b, x0=None if x0 is None else x0.ravel(), rtol=self.rtol, atol=0.0, M=P,
                          maxiter=400, callback=count)  # fmt: skip
        self.stats.solves += 1
        self.stats.cg_iterations += it[0]
        if info != 0:
            self.stats.notes.append(f"CG did not reach rtol {self.rtol} in {it[0]} iterations")
        if it[0] > REFRESH_ITERATIONS:
            self.lu = None  # the configuration drifted from the factorised one
        return y.reshape(-1, 3)


def energy(net: Network, x: np.ndarray, v: np.ndarray, loads: Loads) -> float:
    """Kinetic + elastic + gravitational energy.

    Parameters
    ----------
    net : Network
        The network.
    x : (N, 3) float ndarray
        Positions (LPS mm).
    v : (N, 3) float ndarray
        Velocities (mm/s).
    loads : Loads
        The loads (contractions and gravity).

    Returns
    -------
    float
        Energy (N·mm = mJ); gravity's relative to the rest positions.
    """
    s = net.state(x, loads.contractions)
    kinetic = 0.5 * float(np.sum(net.mass_t[:, None] * v**2))
    grav = -float(np.sum(net.mass_t[:, None] * (x - net.x0_mm) * loads.gravity_mm_s2[None]))
    return kinetic + net.elastic_energy(s) + grav


def _forces(net: Network, s: SpringState, loads: Loads) -> np.ndarray:
    return net.internal_forces(s) + net.mass_t[:, None] * loads.gravity_mm_s2[None]


def stable_step_s(net: Network, contractions: np.ndarray, safety: float = 0.9) -> float:
    """Largest stable explicit step: 2/ω_max with ω_max² bounded by Gershgorin on M⁻¹K.

    Parameters
    ----------
    net : Network
        The network.
    contractions : (M,) float ndarray
        C_r per muscle (the stiffness depends on them).
    safety : float, optional
        Factor below the bound.

    Returns
    -------
    float
        The step (s).
    """
    k = net.stiffness(contractions)
    absG = abs(net.G)
    row = np.asarray(absG.sum(axis=1)).ravel()
    # a spring's block has norm ≤ max(k, T/L); T/L ≤ k while the stretch stays below the rest length
    bound = absG.T @ (2.0 * k * row)
    m = net.mass_t[net.free]
    lam = float(np.max(bound[net.free] / np.maximum(m, 1e-30)))
    return safety * 2.0 / np.sqrt(lam)


def explicit_step(net: Network, x: np.ndarray, v: np.ndarray, loads: Loads, h: float) -> tuple[np.ndarray, np.ndarray]:
    """One semi-implicit Euler step of length ``h``; loads are those at the step's end.

    Parameters
    ----------
    net : Network
        The network.
    x : (N, 3) float ndarray
        Positions (LPS mm).
    v : (N, 3) float ndarray
        Velocities (mm/s).
    loads : Loads
        The loads at the step's end.
    h : float
        The step (s), below :func:`stable_step_s`.

    Returns
    -------
    x : (N, 3) float64 ndarray
        New positions, bone nodes placed by the loads.
    v : (N, 3) float64 ndarray
        New velocities (0 on kinematic nodes).
    """
    free = net.free
    s = net.state(x, loads.contractions)
    f = _forces(net, s, loads)
    m = np.maximum(net.mass_t, 1e-30)[:, None]
    r = net.damping_n_s_per_mm[:, None]
    v_new = np.where(free[:, None], (v + h * f / m) / (1.0 + h * r / m), 0.0)
    x_new = x + h * v_new
    return node_positions(net, x_new, loads), v_new


def implicit_step(
    net: Network,
    x: np.ndarray,
    v: np.ndarray,
    loads: Loads,
    h: float,
    solver: LinearSolver,
    newton_iterations: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """One backward-Euler step of length ``h``; ``solver`` must be made with a = 1/h², b = 1/h.

    Solves ``M (v⁺ − v) = h [f(x + h v⁺) − R v⁺]`` by Newton iterations on v⁺
    (one iteration is the linearised step).

    Parameters
    ----------
    net : Network
        The network.
    x : (N, 3) float ndarray
        Positions (LPS mm).
    v : (N, 3) float ndarray
        Velocities (mm/s).
    loads : Loads
        The loads at the step's end.
    h : float
        The step (s).
    solver : LinearSolver
        The step's linear solver (a = 1/h², b = 1/h).
    newton_iterations : int, optional
        At most this many Newton iterations (stops early when the position update is below 1 nm).

    Returns
    -------
    x : (N, 3) float64 ndarray
        New positions.
    v : (N, 3) float64 ndarray
        New velocities (0 on kinematic nodes).
    """
    free = net.free_index
    x_k = node_positions(net, x, loads)  # bones at the step's end
    m = net.mass_t[free, None]
    r = net.damping_n_s_per_mm[free, None]
    v_new = v[free].copy()
    # warm start: in smooth motion the velocity changes by about as much as in the last step
    dv = getattr(solver, "last_dv", None)
    dv = None if dv is None or dv.shape != v_new.shape else dv
    for it in range(max(1, newton_iterations)):
        x_trial = x_k.copy()
        x_trial[free] = x[free] + h * v_new
        s = net.state(x_trial, loads.contractions)
        f = _forces(net, s, loads)[free]
        # residual of M(v⁺ − v) − h f(x + h v⁺) + h R v⁺, divided by h² for the solver's scaling
        g = (m * (v_new - v[free]) - h * f + h * r * v_new) / h**2
        dv = solver.solve(s, -g, x0=dv if it == 0 else None)
        if it == 0:
            solver.last_dv = dv
        v_new = v_new + dv
        solver.stats.newton_iterations += 1
        if np.max(np.abs(dv)) * h < 1e-6:  # the position update changed by < 1 nm
            break
    x_new = x_k.copy()
    x_new[free] = x[free] + h * v_new
    v_out = np.zeros_like(v)
    v_out[free] = v_new
    solver.stats.steps += 1
    return x_new, v_out


def static_equilibrium(
    net: Network,
    x: np.ndarray,
    loads: Loads,
    *,
    tol_mm: float = STATIC_TOL_MM,
    max_iterations: int = 60,
    load_steps: int = 1,
    stats: SolveStats | None = None,
    solver: LinearSolver | None = None,
) -> tuple[np.ndarray, SolveStats]:
    """The static equilibrium under ``loads``, from the start ``x``, by damped Newton.

    ``load_steps`` > 1 applies the loads in equal increments (continuation),
    each solved to ``tol_mm``: large jaw motions converge far faster that way.
    Converged when the largest Newton update is below ``tol_mm``; an energy line search damps each
    update; a solve that stalls in folding modes stops with a note.

    Parameters
    ----------
    net : Network
        The network.
    x : (N, 3) float ndarray
        The start (LPS mm).
    loads : Loads
        The loads.
    tol_mm : float, optional
        Convergence tolerance on the largest update (mm).
    max_iterations : int, optional
        Newton iterations per load step.
    load_steps : int, optional
        Load increments.
    stats : SolveStats, optional
        Counters to add to; new ones by default.
    solver : LinearSolver, optional
        A static solver (a = b = 0) to reuse.

    Returns
    -------
    x : (N, 3) float64 ndarray
        The equilibrium positions (mm).
    stats : SolveStats
        The counters, with ``converged`` and notes.

    Examples
    --------
    >>> from stages.physics.loads import Loads
    >>> loads = Loads(net.contraction_vector({"zygomaticus_major_L": 1.0}))  # doctest: +SKIP
    >>> x, stats = static_equilibrium(net, net.x0_mm, loads)  # doctest: +SKIP
    >>> stats.converged  # doctest: +SKIP
    True
    """
    stats = stats or SolveStats()
    solver = solver or LinearSolver(net, 0.0, 0.0, stats)
    solver.stats = stats
    for i in range(1, load_steps):
        x, _ = _newton(net, x, loads.scaled(i / load_steps), tol_mm, max_iterations, stats, solver)
    return _newton(net, x, loads, tol_mm, max_iterations, stats, solver)


def _newton(
    net: Network, x: np.ndarray, loads: Loads, tol_mm: float, max_iterations: int, stats: SolveStats,
    solver: LinearSolver,
) -> tuple[np.ndarray, SolveStats]:  # fmt: skip
    free = net.free_index
    x = node_positions(net, x, loads)
    zero_v = np.zeros_like(x)
    e = energy(net, x, zero_v, loads)
    drops: list[float] = []
    for _ in range(max_iterations):
        s = net.state(x, loads.contractions)
        f = _forces(net, s, loads)[free]
        dx = solver.solve(s, f)
        stats.newton_iterations += 1
        step = 1.0
        while True:  # backtrack until the energy does not rise
            x_try = x.copy()
            x_try[free] += step * dx
            e_try = energy(net, x_try, zero_v, loads)
            if e_try <= e + 1e-12 * max(1.0, abs(e)) or step < 1e-3:
                break
            step *= 0.5
        drops.append(e - e_try)
        x, e = x_try, e_try
        moved = step * float(np.max(np.abs(dx)))
        if moved < tol_mm:
            return x, stats
        # compressed skin folds (under the chin when the jaw opens): its buckling modes cost almost
        # no energy, so Newton creeps along them; stop when three iterations gained < 1 µJ in all
        if len(drops) >= 3 and sum(drops[-3:]) < STALL_ENERGY_MJ and moved < STALL_MOVE_MM:
            stats.notes.append(f"static solve stalled in near-zero-energy folding modes (last update {moved:.3f} mm)")
            return x, stats
    stats.converged = False
    stats.notes.append(f"static solve stopped after {max_iterations} Newton iterations")
    return x, stats


def run_dynamics(
    net: Network,
    loads_at: Callable[[float], Loads],
    frame_times_s: np.ndarray,
    *,
    integrator: str = "implicit",
    dt_s: float | None = None,
    x_start: np.ndarray | None = None,
    newton_iterations: int = 1,
    on_frame: Callable[[int, np.ndarray, np.ndarray], None] | None = None,
) -> tuple[np.ndarray, SolveStats, float]:
    """Integrate from rest at ``x_start`` through ``frame_times_s``.

    Parameters
    ----------
    net : Network
        The network.
    loads_at : callable (float) -> Loads
        The loads at a time (s).
    frame_times_s : (F,) float ndarray
        The frames' times (s), increasing.
    integrator : {'implicit', 'explicit'}, optional
        Backward or semi-implicit Euler.
    dt_s : float, optional
        The step (s); default the frame interval for ``implicit`` and the stable step for
        ``explicit`` (never more than the frame interval).
    x_start : (N, 3) float ndarray, optional
        The start; default the rest positions.
    newton_iterations : int, optional
        Newton iterations per implicit step.
    on_frame : callable (int, ndarray, ndarray) -> None, optional
        Called with the frame index, positions and velocities at every frame.

    Returns
    -------
    frames : (F, N, 3) float64 ndarray
        Positions at the frames (LPS mm).
    stats : SolveStats
        The counters.
    step : float
        The step used (s).

    Raises
    ------
    ValueError
        An explicit step above the stable step.
    """
    stats = SolveStats()
    x = net.x0_mm.copy() if x_start is None else x_start.copy()
    v = np.zeros_like(x)
    frames = np.zeros((len(frame_times_s), net.n_nodes, 3))
    t = float(frame_times_s[0])
    x = node_positions(net, x, loads_at(t))
    frames[0] = x
    if on_frame:
        on_frame(0, x, v)
    interval = float(np.min(np.diff(frame_times_s))) if len(frame_times_s) > 1 else 1.0
    if integrator == "explicit":
        h_max = stable_step_s(net, np.ones(len(net.muscles)))
        h = min(dt_s or h_max, interval)
        if dt_s and dt_s > h_max:
            raise ValueError(f"explicit step {dt_s:.2e} s exceeds the stable step {h_max:.2e} s")
    else:
        h = min(dt_s or interval, interval)
    solver = LinearSolver(net, 1.0 / h**2, 1.0 / h, stats, DYNAMIC_CG_RTOL) if integrator == "implicit" else None
    for fi in range(1, len(frame_times_s)):
        t_end = float(frame_times_s[fi])
        while t < t_end - 1e-12:
            step = min(h, t_end - t)
            if solver is not None and abs(step - h) > 1e-12 * h:
                sub = LinearSolver(net, 1.0 / step**2, 1.0 / step, stats, DYNAMIC_CG_RTOL)
                x, v = implicit_step(net, x, v, loads_at(t + step), step, sub, newton_iterations)
            elif solver is not None:
                x, v = implicit_step(net, x, v, loads_at(t + step), step, solver, newton_iterations)
            else:
                x, v = explicit_step(net, x, v, loads_at(t + step), step)
                stats.steps += 1
            t += step
        frames[fi] = x
        if on_frame:
            on_frame(fi, x, v)
    return frames, stats, h
