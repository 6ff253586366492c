"""Linear and corotational elasticity on linear (P1) tetrahedra, for the surgery simulation.

Units: mm, N, tonne, s, so stresses and Young's moduli are in N/mm² (MPa);
a soft tissue's E of a few kPa is ~0.003 N/mm². A displacement-driven
problem (bone moves, skin free, no gravity) does not depend on E at all,
only on Poisson's ratio ν; gravity brings E in.

Arrays: ``nodes_mm`` (N, 3) LPS (x, y, z); ``tets`` (T, 4) node indices,
positive orientation (the signed volume of (p1−p0, p2−p0, p3−p0) > 0);
displacements (N, 3); degrees of freedom ordered node-major (3n + axis).

* :func:`stiffness_matrix` assembles K (3N × 3N, CSR) from per-tet
  gradients without a Python loop over tets, summed by 3 × 3 node blocks
  (a voxel mesh's six tet shapes' matrices computed once each);
* :func:`solve_linear` solves K u = f with prescribed displacements on some
  dofs (eliminated) and optional normal-only constraints (sliding), by
  Jacobi-preconditioned CG whose products run on the run's cores;
* :func:`solve_corotational` is the large-deformation option: stiffness
  warping with per-tet rotations from the polar decomposition of F,
  iterated to equilibrium with Anderson acceleration (exact for rigid motions,
  unlike the linear model, which stretches tissue that rotates).
"""

from __future__ import annotations

import itertools
import logging
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from stages.concurrency import thread_budget

__all__ = [
    "FemResult",
    "hanging_map",
    "lame",
    "shape_gradients",
    "solve_corotational",
    "solve_linear",
    "stiffness_matrix",
    "tet_quality",
    "tet_volumes_mm3",
]

log = logging.getLogger("headmodel.stages.physics")

#: CG's relative residual: far below a micrometre on a head (accepted up to 100x, else an error)
CG_RTOL = 1e-8
#: the corotational iterations' corrections need less: the next iteration corrects what CG leaves
#: (6 mm setback: 17.9 -> 14.2 s, the same 8 iterations, the skin within 1e-7 mm of the 1e-8 solves')
CORRECTION_RTOL = 1e-5
#: the direct sparse LU is used up to this many free dofs (small meshes, e.g. tests); above, the fill-in
#: of a 3D factorisation grows fast (scipy's spsolve: 184 s at 129 k dofs) and CG is used
DIRECT_MAX_DOF = 6_000


def tet_volumes_mm3(nodes_mm: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volumes of the tets; positive for positively oriented tets.

    Parameters
    ----------
    nodes_mm : (N, 3) float ndarray
        Node positions (mm).
    tets : (T, 4) int ndarray
        Node indices.

    Returns
    -------
    (T,) float64 ndarray
        Volumes (mm³).

    Examples
    --------
    >>> nodes = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    >>> tets = np.array([[0, 1, 2, 3]])
    >>> tet_volumes_mm3(nodes, tets)
    array([0.16666667])
    """
    p = nodes_mm[tets]
    return np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0]) / 6.0


def tet_quality(nodes_mm: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Mean-ratio quality: 1 for a regular tet, → 0 for a sliver, negative when inverted.

    q = 12 (3|V|)^(2/3) / Σ l² (Liu & Joe 1994), signed by the volume.

    Parameters
    ----------
    nodes_mm : (N, 3) float ndarray
        Node positions (mm).
    tets : (T, 4) int ndarray
        Node indices.

    Returns
    -------
    (T,) float64 ndarray
        The quality of each tet.

    Examples
    --------
    >>> nodes = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    >>> tets = np.array([[0, 1, 2, 3]])
    >>> tet_quality(nodes, tets).round(4)
    array([0.8399])
    """
    p = nodes_mm[tets]
    v = tet_volumes_mm3(nodes_mm, tets)
    pairs = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
    l2 = sum(np.einsum("ij,ij->i", p[:, a] - p[:, b], p[:, a] - p[:, b]) for a, b in pairs)
    return np.sign(v) * 12.0 * np.cbrt(3.0 * np.abs(v)) ** 2 / np.maximum(l2, 1e-300)


def shape_gradients(nodes_mm: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gradients of the four barycentric functions of every tet, and the volumes.

    Parameters
    ----------
    nodes_mm : (N, 3) float ndarray
        Node positions (mm).
    tets : (T, 4) int ndarray
        Positively oriented tets.

    Returns
    -------
    gradients : (T, 4, 3) float64 ndarray
        ∇φ (1/mm).
    volumes : (T,) float64 ndarray
        Volumes (mm³).

    Raises
    ------
    ValueError
        A tet has zero or negative volume.
    """
    p = nodes_mm[tets]
    D = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]], axis=2)  # columns: edges
    vol = np.linalg.det(D) / 6.0
    if np.any(vol <= 0):
        raise ValueError(f"{int((vol <= 0).sum())} tetrahedra have zero or negative volume")
    Dinv = np.linalg.inv(D)  # rows: ∇φ1, ∇φ2, ∇φ3
    g = np.empty((len(tets), 4, 3))
    g[:, 1:] = Dinv
    g[:, 0] = -Dinv.sum(axis=1)
    return g, vol


def lame(youngs_mpa: float, poisson: float) -> tuple[float, float]:
    """Lamé's parameters from Young's modulus and Poisson's ratio.

    Parameters
    ----------
    youngs_mpa : float
        E (N/mm² = MPa).
    poisson : float
        ν, in [0, 0.5).

    Returns
    -------
    lam : float
        λ (N/mm²).
    mu : float
        μ, the shear modulus (N/mm²).

    Raises
    ------
    ValueError
        ν outside [0, 0.5).

    Examples
    --------
    >>> lam, mu = lame(1.0, 0.25)
    >>> round(lam, 6), mu
    (0.4, 0.4)
    """
    if not 0.0 <= poisson < 0.5:
        raise ValueError(f"Poisson's ratio {poisson} must be in [0, 0.5)")
    lam = youngs_mpa * poisson / ((1 + poisson) * (1 - 2 * poisson))
    mu = youngs_mpa / (2 * (1 + poisson))
    return lam, mu


#: below this many tets the element matrices are computed directly (the shape search would not pay)
SHAPES_MIN_TETS = 1000


def tet_shapes(g: np.ndarray, vol: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The distinct tet shapes of a mesh, when it has few (a voxel mesh has six: the Kuhn cut of one cube).

    Shapes are equal when their gradients and volumes agree to 1e-9 of the gradients' size; rows are
    grouped by one random projection (a sort of T numbers, not of T rows), then checked exactly.
    Meshes of at most :data:`SHAPES_MIN_TETS` tets, or with more than a quarter as many shapes as
    tets, give None.

    Parameters
    ----------
    g : (T, 4, 3) float ndarray
        Shape gradients (:func:`shape_gradients`).
    vol : (T,) float ndarray
        Volumes (mm³).

    Returns
    -------
    tuple of ((S,) ndarray, (T,) ndarray) or None
        The index of one tet of each shape, and each tet's shape; None when the mesh has many shapes.
    """
    T = len(vol)
    if T <= SHAPES_MIN_TETS:
        return None
    key = np.round(np.column_stack([g.reshape(T, 12), vol]) / max(np.abs(g).max(), 1e-300), 9)
    proj = key @ np.random.default_rng(0).standard_normal(key.shape[1])
    _, first, which = np.unique(proj, return_index=True, return_inverse=True)
    if len(first) <= T // 4 and np.array_equal(key[first][which], key):
        return first, which
    return None


def element_matrices(g: np.ndarray, vol: np.ndarray, lam: float, mu: float) -> np.ndarray:
    """Element stiffness matrices, dof order (node a, axis i) -> 3a + i.

    K[a i, b j] = V (λ g_ai g_bj + μ g_aj g_bi + μ δ_ij g_a·g_b). A mesh of few shapes
    (:func:`tet_shapes`) has each distinct one's matrix computed once (312 k tets: 2.4 -> 0.12 s).

    Parameters
    ----------
    g : (T, 4, 3) float ndarray
        Shape gradients (1/mm).
    vol : (T,) float ndarray
        Volumes (mm³).
    lam, mu : float
        Lamé's parameters (N/mm²).

    Returns
    -------
    (T, 12, 12) float64 ndarray
        The matrices (N/mm).
    """
    shapes = tet_shapes(g, vol)
    if shapes is not None:
        first, which = shapes
        return _element_matrices(g[first], vol[first], lam, mu)[which]
    return _element_matrices(g, vol, lam, mu)


def _element_matrices(g: np.ndarray, vol: np.ndarray, lam: float, mu: float) -> np.ndarray:
    T = len(vol)
    gg = np.einsum("tak,tbk->tab", g, g)  # g_a · g_b
    Ke = lam * np.einsum("tai,tbj->taibj", g, g) + mu * np.einsum("taj,tbi->taibj", g, g)
    Ke += mu * np.einsum("tab,ij->taibj", gg, np.eye(3))
    return (Ke * vol[:, None, None, None, None]).reshape(T, 12, 12)


# the 16 (a, b) node pairs of a tet, a-major
_PAIR_A, _PAIR_B = np.repeat(np.arange(4), 4), np.tile(np.arange(4), 4)


@dataclass
class _Pattern:
    """A tet mesh's stiffness pattern by 3 x 3 node blocks: the distinct node pairs (row-major), which
    pair each tet's 16 (a, b) pairs add to, and the block rows' pointers."""

    n_nodes: int
    pair_of: np.ndarray  # (T * 16,) index into the pairs
    cols: np.ndarray  # (P,) the pairs' column nodes
    indptr: np.ndarray  # (N + 1,)

    @classmethod
    def of(cls, tets: np.ndarray, n_nodes: int) -> _Pattern:
        key = (tets[:, _PAIR_A].astype(np.int64) * n_nodes + tets[:, _PAIR_B]).ravel()
        pairs, pair_of = np.unique(key, return_inverse=True)
        indptr = np.zeros(n_nodes + 1, np.int64)
        np.cumsum(np.bincount(pairs // n_nodes, minlength=n_nodes), out=indptr[1:])
        return cls(n_nodes, pair_of.astype(np.intp, copy=False), (pairs % n_nodes).astype(np.int32), indptr)


def _pair_blocks(Ke: np.ndarray) -> np.ndarray:
    """Element matrices (X, 12, 12) as their 3 x 3 blocks per node pair (X, 16, 3, 3), a-major."""
    X = len(Ke)
    return np.ascontiguousarray(Ke.reshape(X, 4, 3, 4, 3).transpose(0, 1, 3, 2, 4)).reshape(X, 16, 3, 3)


def _assemble(pattern: _Pattern, blocks: np.ndarray, which: np.ndarray | None = None) -> sp.csr_matrix:
    """K (3N x 3N CSR) from the element matrices' node-pair blocks (:func:`_pair_blocks`): one per tet
    (T, 16, 3, 3), or one per shape (S, 16, 3, 3) and each tet's shape ``which`` (T,) without expanding
    them per tet.

    Summed by 3 x 3 node blocks (16 pairs per tet, one weighted count per block entry) instead of a
    COO of 144 entries per tet: its 45 M entries at 312 k tets would be ~1 GB of temporaries, and that
    assembly takes 5.2 s in a fresh process against 0.9 s by blocks (the same matrix to rounding).
    """
    n_pairs = len(pattern.cols)
    out = np.empty((n_pairs, 3, 3))
    for i in range(3):
        for j in range(3):
            w = blocks[:, :, i, j]  # (T or S, 16)
            w = (w if which is None else w[which]).ravel()  # tet-major, as pair_of
            out[:, i, j] = np.bincount(pattern.pair_of, weights=w, minlength=n_pairs)
    n3 = 3 * pattern.n_nodes
    return sp.bsr_matrix((out, pattern.cols, pattern.indptr), shape=(n3, n3)).tocsr()


def stiffness_matrix(nodes_mm: np.ndarray, tets: np.ndarray, youngs_mpa: float, poisson: float) -> sp.csr_matrix:
    """The global linear-elastic stiffness K, symmetric positive semi-definite.

    Parameters
    ----------
    nodes_mm : (N, 3) float ndarray
        Node positions (mm).
    tets : (T, 4) int ndarray
        Positively oriented tets.
    youngs_mpa : float
        E (N/mm²).
    poisson : float
        ν.

    Returns
    -------
    (3N, 3N) scipy.sparse.csr_matrix
        K (N/mm), node-major dofs.

    Raises
    ------
    ValueError
        A tet of zero or negative volume, or ν outside [0, 0.5).

    Examples
    --------
    >>> nodes = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    >>> tets = np.array([[0, 1, 2, 3]])
    >>> stiffness_matrix(nodes, tets, 0.003, 0.45).shape
    (12, 12)
    """
    g, vol = shape_gradients(nodes_mm, tets)
    lam, mu = lame(youngs_mpa, poisson)
    pattern = _Pattern.of(tets, len(nodes_mm))
    shapes = tet_shapes(g, vol)
    if shapes is None:
        return _assemble(pattern, _pair_blocks(_element_matrices(g, vol, lam, mu)))
    first, which = shapes
    return _assemble(pattern, _pair_blocks(_element_matrices(g[first], vol[first], lam, mu)), which)


def lumped_body_force(
    nodes_mm: np.ndarray, tets: np.ndarray, density_t_mm3: float, accel_mm_s2: np.ndarray
) -> np.ndarray:
    """Nodal forces of a uniform body acceleration (gravity), a quarter of each tet's weight per node.

    Parameters
    ----------
    nodes_mm : (N, 3) float ndarray
        Node positions (mm).
    tets : (T, 4) int ndarray
        Tets.
    density_t_mm3 : float
        Density (t/mm³; soft tissue ~1.05e-9).
    accel_mm_s2 : (3,) float array_like
        The acceleration (mm/s²).

    Returns
    -------
    (N, 3) float64 ndarray
        Forces (N).
    """
    vol = np.abs(tet_volumes_mm3(nodes_mm, tets))
    w = np.bincount(tets.ravel(), weights=np.repeat(vol / 4.0, 4), minlength=len(nodes_mm))
    return density_t_mm3 * w[:, None] * np.asarray(accel_mm_s2, float)[None, :]


@dataclass
class FemResult:
    """Displacements (N, 3) mm and what the solve took.

    ``residual`` is the relative residual of a linear solve, or the last update (mm) of the
    corotational iterations.
    """

    u_mm: np.ndarray
    solver: str
    iterations: int
    residual: float
    wall_s: float
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, object]:
        """The solve's facts as JSON-ready data.

        Returns
        -------
        dict
            ``solver``, ``iterations``, ``relative_residual`` (or ``last_update_mm`` for the
            corotational solver), ``wall_s`` and ``notes``.
        """
        return {
            "solver": self.solver,
            "iterations": self.iterations,
            ("last_update_mm" if self.solver == "corotational" else "relative_residual"): float(f"{self.residual:.3g}"),
            "wall_s": round(self.wall_s, 3),
            "notes": self.notes,
        }


def _sliding_penalty(
    n_nodes: int, slide_nodes: np.ndarray, normals: np.ndarray, target_mm: np.ndarray, k: float
) -> tuple[sp.csr_matrix, np.ndarray]:
    """Penalty k n nᵀ on each sliding node and its load k n (n · u_target): only the normal is held."""
    rows, cols, vals = [], [], []
    f = np.zeros(3 * n_nodes)
    for i in range(3):
        for j in range(3):
            rows.append(3 * slide_nodes + i)
            cols.append(3 * slide_nodes + j)
            vals.append(k * normals[:, i] * normals[:, j])
    un = np.einsum("ij,ij->i", normals, target_mm)
    for i in range(3):
        f[3 * slide_nodes + i] = k * normals[:, i] * un
    P = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), (3 * n_nodes, 3 * n_nodes))
    return P, f


#: CG's products run on the run's cores from this many stored entries (below, threads do not pay)
THREADED_MATVEC_MIN_NNZ = 2_000_000


@contextmanager
def _threaded_matvec(A: sp.csr_matrix) -> Iterator[sp.csr_matrix | spla.LinearOperator]:
    """A, or an operator whose product runs its row blocks on the run's cores (``thread_budget``).

    scipy's CSR product runs in one thread and releases the GIL: on 2 cores a 3 mm head mesh's
    product (191 k rows, 7.8 M entries) took 12.2 ms in one thread and 8.4 ms in two. BLAS is held
    to one thread meanwhile. The rows are cut
    where the entries are shared out evenly; each block's product is the same sum as the whole's, so
    the answer does not change with the thread count.
    """
    k = min(thread_budget(), 8)
    if k < 2 or A.nnz < THREADED_MATVEC_MIN_NNZ:
        yield A
        return
    from threadpoolctl import threadpool_limits

    cuts = np.searchsorted(A.indptr, np.linspace(0, A.nnz, k + 1)[1:-1])
    bounds = [0, *map(int, cuts), A.shape[0]]
    blocks = [A[a:b] for a, b in itertools.pairwise(bounds)]
    # BLAS (CG's dot products) in one thread: OpenBLAS's idle threads spin, and beside the product's
    # threads they make CG slower than no threads at all (3 mm mesh: 4.8-6.6 s with them, all on one
    # thread 4.3 s, BLAS held to one 3.2-3.6 s)
    with ThreadPoolExecutor(max_workers=k) as ex, threadpool_limits(1, user_api="blas"):

        def matvec(x: np.ndarray) -> np.ndarray:
            return np.concatenate(list(ex.map(lambda B: B @ x, blocks)))

        yield spla.LinearOperator(A.shape, matvec=matvec, dtype=A.dtype)


def _solve_free(
    A: sp.csr_matrix, b: np.ndarray, x0: np.ndarray | None, rtol: float = CG_RTOL
) -> tuple[np.ndarray, str, int, float]:
    """Solve the SPD system A x = b: sparse LU when small, else Jacobi-preconditioned CG.

    (Not single-precision CG: 0.7-0.8 s against 1.1-1.5 s on a 132 k-tet head, the same accuracy only
    after a refinement pass, no gain worth the second pass; nor AMG (pyamg): 4.4-4.7 s.)
    """
    n = A.shape[0]
    if n == 0:
        return np.zeros(0), "none", 0, 0.0
    nb = float(np.linalg.norm(b)) or 1.0
    if n <= DIRECT_MAX_DOF:
        lu = spla.splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A")
        x = lu.solve(b)
        return x, "superlu", 1, float(np.linalg.norm(A @ x - b)) / nb
    its = 0

    def count(_xk: np.ndarray) -> None:
        nonlocal its
        its += 1

    d = A.diagonal()
    M = sp.diags(1.0 / np.where(d > 0, d, 1.0))
    with _threaded_matvec(A) as op:
        x, _ = spla.cg(op, b, x0=x0, rtol=rtol, maxiter=20 * int(np.sqrt(n)) + 2000, M=M, callback=count)
    res = float(np.linalg.norm(A @ x - b)) / nb
    if res > 100 * rtol:
        raise RuntimeError(f"CG did not converge ({its} iterations, relative residual {res:.2g})")
    return x, "cg-jacobi", its, res


def hanging_map(n_nodes: int, hanging: np.ndarray) -> sp.csr_matrix:
    """The map that gives each hanging node the mean of its edge's ends.

    ``u = T u'`` gives each hanging node (``hanging`` rows (node, a, b)) the mean of a and b and every
    other node its own value; the hanging nodes' columns are empty.

    Parameters
    ----------
    n_nodes : int
        The number of nodes N.
    hanging : (H, 3) int ndarray
        Rows (node, a, b).

    Returns
    -------
    (3N, 3N) scipy.sparse.csr_matrix
        T, node-major dofs.
    """
    H = np.asarray(hanging, np.int64).reshape(-1, 3)
    free = np.ones(n_nodes, bool)
    free[H[:, 0]] = False
    keep = np.flatnonzero(free)
    rows = np.r_[keep, H[:, 0], H[:, 0]]
    cols = np.r_[keep, H[:, 1], H[:, 2]]
    vals = np.r_[np.ones(len(keep)), np.full(2 * len(H), 0.5)]
    T1 = sp.csr_matrix((vals, (rows, cols)), shape=(n_nodes, n_nodes))
    return sp.kron(T1, sp.identity(3), format="csr")


def solve_linear(
    K: sp.csr_matrix,
    fixed_nodes: np.ndarray,
    fixed_u_mm: np.ndarray,
    force_n: np.ndarray | None = None,
    *,
    slide_nodes: np.ndarray | None = None,
    slide_normals: np.ndarray | None = None,
    slide_u_mm: np.ndarray | None = None,
    x0: np.ndarray | None = None,
    rtol: float = CG_RTOL,
    hanging: np.ndarray | None = None,
) -> FemResult:
    """Solve K u = f with u prescribed on ``fixed_nodes`` and normal-only on ``slide_nodes``.

    The fixed dofs are eliminated; sliding nodes get a penalty of 1000 times K's largest diagonal
    term on their normal. The free system is solved by sparse LU up to :data:`DIRECT_MAX_DOF` dofs,
    else by Jacobi-preconditioned CG.

    Parameters
    ----------
    K : (3N, 3N) scipy.sparse.csr_matrix
        Stiffness (N/mm).
    fixed_nodes : (K,) int ndarray
        Node indices whose displacement is ``fixed_u_mm``.
    fixed_u_mm : (K, 3) float ndarray
        Their displacements (mm).
    force_n : (N, 3) float ndarray, optional
        Nodal loads in N (gravity), or None.
    slide_nodes : (S,) int ndarray, optional
        Nodes that follow a surface's normal motion and slide freely along it.
    slide_normals : (S, 3) float ndarray, optional
        The surface's unit normals at them.
    slide_u_mm : (S, 3) float ndarray, optional
        The surface's displacement at them (mm).
    x0 : (N, 3) float ndarray, optional
        A starting guess for the iterative solver.
    rtol : float, optional
        CG's relative residual (``CG_RTOL``; the corotational corrections use ``CORRECTION_RTOL``).
    hanging : (H, 3) int ndarray, optional
        Rows (node, a, b) of a locally refined mesh (:class:`pipeline.data.TetMesh`):
        each such node takes the mean of a and b (K and f become Tᵀ K T and Tᵀ f, :func:`hanging_map`);
        a hanging node among ``fixed_nodes`` or ``slide_nodes`` follows its edge instead.

    Returns
    -------
    FemResult
        Displacements (N, 3) mm, the solver used (``superlu`` or ``cg-jacobi``), iterations, the
        relative residual and the wall time (s).

    Raises
    ------
    RuntimeError
        CG did not reach 100 times ``rtol``.

    Examples
    --------
    >>> nodes = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    >>> tets = np.array([[0, 1, 2, 3]])
    >>> res = solve_linear(stiffness_matrix(nodes, tets, 1.0, 0.3), np.array([0, 1, 2]), np.zeros((3, 3)))
    >>> res.solver, res.u_mm[3]
    ('superlu', array([0., 0., 0.]))
    """
    t0 = time.perf_counter()
    n = K.shape[0] // 3
    fixed_nodes = np.asarray(fixed_nodes, np.int64)
    fixed_u_mm = np.asarray(fixed_u_mm, float).reshape(-1, 3)
    hang = np.zeros((0, 3), np.int64) if hanging is None else np.asarray(hanging, np.int64).reshape(-1, 3)
    if len(hang):
        keep = ~np.isin(fixed_nodes, hang[:, 0])
        fixed_nodes, fixed_u_mm = fixed_nodes[keep], fixed_u_mm[keep]
        if slide_nodes is not None and len(slide_nodes):
            keep = ~np.isin(slide_nodes, hang[:, 0])
            slide_nodes, slide_normals, slide_u_mm = slide_nodes[keep], slide_normals[keep], slide_u_mm[keep]
    u = np.zeros((n, 3))
    u[fixed_nodes] = fixed_u_mm
    f = np.zeros(3 * n) if force_n is None else np.asarray(force_n, float).reshape(-1).copy()
    A_full = K
    if slide_nodes is not None and len(slide_nodes):
        # penalty 1000× the largest diagonal term: the normal gap is < 1e-3 of the motion
        kp = 1e3 * float(K.diagonal().max())
        P, fp = _sliding_penalty(n, slide_nodes, slide_normals, slide_u_mm, kp)
        A_full = K + P
        f = f + fp
    fixed_dof = np.zeros(3 * n, bool)
    fixed_dof[(3 * fixed_nodes[:, None] + np.arange(3)).ravel()] = True
    T = None
    if len(hang):
        # the hanging dofs leave the system (held at 0 in it) and come back as their edges' means
        T = hanging_map(n, hang)
        Tt = T.T.tocsr()  # (CSR: a CSC left factor is converted inside every product)
        A_full, f = (Tt @ A_full @ T).tocsr(), Tt @ f
        fixed_dof[(3 * hang[:, :1] + np.arange(3)).ravel()] = True
    free = np.flatnonzero(~fixed_dof)
    uc = u.reshape(-1)
    b = f[free] - A_full[free][:, fixed_dof] @ uc[fixed_dof]
    A = A_full[free][:, free]
    guess = None if x0 is None else np.asarray(x0, float).reshape(-1)[free]
    xf, name, its, res = _solve_free(A.tocsr(), b, guess, rtol)
    uc = uc.copy()
    uc[free] = xf
    if T is not None:
        uc = T @ uc
    return FemResult(uc.reshape(n, 3), name, its, res, time.perf_counter() - t0)


#: the polar decomposition's Newton iterations: at most this many, to this largest change
POLAR_ITERATIONS = 12
POLAR_TOL = 1e-13


def _polar_rotations(F: np.ndarray) -> np.ndarray:
    """The rotation of each deformation gradient (T, 3, 3): the orthogonal factor of its polar decomposition.

    By Higham's scaled Newton iteration R <- (g R + R^-T / g) / 2 (inverse by cofactors, no LAPACK call),
    which converges quadratically from a deformation gradient (5 iterations for strains of ~10 %; 0.21 s
    against 0.39 s by SVD for 131 k tets); a tet inverted (det F <= 0) or not converged takes the SVD's
    rotation (:func:`_polar_rotations_svd`), whose reflection is removed.
    """
    R = np.array(F, dtype=np.float64, copy=True)
    change = np.full(len(R), np.inf)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # det F ~ 0: the SVD below
        for _ in range(POLAR_ITERATIONS):
            c0 = np.cross(R[:, :, 1], R[:, :, 2])
            c1 = np.cross(R[:, :, 2], R[:, :, 0])
            c2 = np.cross(R[:, :, 0], R[:, :, 1])
            det = np.einsum("ti,ti->t", R[:, :, 0], c0)
            inv_t = np.stack([c0, c1, c2], axis=2) / det[:, None, None]  # R^-T: the cofactors over det
            g = np.sqrt(np.sqrt((inv_t**2).sum(axis=(1, 2)) / (R**2).sum(axis=(1, 2))))[:, None, None]
            Rn = 0.5 * (g * R + inv_t / g)
            change = np.abs(Rn - R).max(axis=(1, 2))
            R = Rn
            if not np.any(change >= POLAR_TOL):  # the finite ones converged (NaN: degenerate, SVD below)
                break
    bad = ~(change < POLAR_TOL) | (np.linalg.det(F) <= 0)
    if bad.any():
        R[bad] = _polar_rotations_svd(F[bad])
    return R


def _polar_rotations_svd(F: np.ndarray) -> np.ndarray:
    """The rotation of each deformation gradient (T, 3, 3), from its SVD (reflections removed)."""
    U, _, Vt = np.linalg.svd(F)
    R = U @ Vt
    bad = np.linalg.det(R) < 0
    if bad.any():
        U[bad, :, 2] *= -1
        R[bad] = U[bad] @ Vt[bad]
    return R


#: Anderson acceleration keeps this many past updates (the usual 3-10)
ANDERSON_DEPTH = 5
#: plain steps whose update shrinks faster than this (ratio to the last) are not mixed
FAST_CONTRACTION = 0.5


class _Anderson:
    """Anderson acceleration (type II) of the fixed-point iteration u -> u + du(u).

    The next iterate mixes the last ``depth`` plain steps so that their updates cancel in the
    least-squares sense — where the plain steps converge slowly (a 6 mm setback's updates each ~0.8 of
    the last: 12 iterations to 0.01 mm, 8 mixed; 20 to 1e-5 mm, 52 plain). When an update grows the
    history is dropped and the plain step taken (a safeguard). ``depth`` 0: plain steps.
    """

    def __init__(self, depth: int):
        self.depth = depth
        self.g: list[np.ndarray] = []  # u + du of the past steps
        self.f: list[np.ndarray] = []  # their du
        self.last = np.inf

    def next(self, u: np.ndarray, du: np.ndarray) -> np.ndarray:
        g = (u + du).ravel()
        f = du.ravel()
        size = float(np.linalg.norm(f))
        ratio, self.last = size / self.last, size
        if ratio > 1.0:  # diverging: restart from the plain step
            self.g, self.f = [], []
        self.g.append(g)
        self.f.append(f)
        # where the plain steps already converge fast (each update < half the last, as for a rigid
        # rotation: 5 plain iterations, 6 mixed), mixing only slows them
        if self.depth == 0 or len(self.f) < 2 or ratio < FAST_CONTRACTION:
            return g.reshape(u.shape)
        del self.g[: -self.depth - 1], self.f[: -self.depth - 1]
        dF = np.diff(np.array(self.f), axis=0).T  # (n, k)
        dG = np.diff(np.array(self.g), axis=0).T
        gamma, *_ = np.linalg.lstsq(dF, f, rcond=None)
        return (g - dG @ gamma).reshape(u.shape)


def solve_corotational(
    nodes_mm: np.ndarray,
    tets: np.ndarray,
    youngs_mpa: float,
    poisson: float,
    fixed_nodes: np.ndarray,
    fixed_u_mm: np.ndarray,
    force_n: np.ndarray | None = None,
    *,
    tol_mm: float = 1e-2,
    max_iterations: int = 20,
    u_start: np.ndarray | None = None,
    accelerate: bool = True,
    hanging: np.ndarray | None = None,
) -> FemResult:
    """Large-deformation (corotational) elasticity: iterate stiffness warping to equilibrium.

    Each tet's rotation R comes from the polar decomposition of its
    deformation gradient; its forces are R Kₑ (Rᵀ x − X) and its stiffness
    R Kₑ Rᵀ (the derivative of R is neglected, the usual quasi-Newton
    corotational scheme). Iterates until the largest update is below
    ``tol_mm``; a rigid motion of the whole mesh gives zero stress exactly.
    The plain scheme converges linearly (each update ~0.8 of the last on a 6 mm setback: 12 iterations
    to 0.01 mm, whose skin lies within 0.003 mm of the converged one); ``accelerate`` (Anderson
    mixing, :class:`_Anderson`) takes 8 there (131 k tets: 14.8 s against 21.1 s, the corrections solved to
    ``CORRECTION_RTOL``).

    Parameters
    ----------
    nodes_mm : (N, 3) float ndarray
        Rest node positions (mm).
    tets : (T, 4) int ndarray
        Positively oriented tets.
    youngs_mpa : float
        E (N/mm²).
    poisson : float
        ν.
    fixed_nodes : (K,) int ndarray
        Nodes with prescribed displacement.
    fixed_u_mm : (K, 3) float ndarray
        Their displacements (mm).
    force_n : (N, 3) float ndarray, optional
        Nodal loads (N).
    tol_mm : float, optional
        Convergence tolerance on the largest update (mm).
    max_iterations : int, optional
        At most this many iterations (a note when reached).
    u_start : (N, 3) float ndarray, optional
        A starting displacement; default the linear solution.
    accelerate : bool, optional
        Anderson mixing of the updates.
    hanging : (H, 3) int ndarray, optional
        Hanging nodes (node, a, b) of a locally refined mesh.

    Returns
    -------
    FemResult
        Displacements (N, 3) mm, ``corotational``, the iterations, the last update (mm), the wall
        time (s) and notes.

    Raises
    ------
    ValueError
        A tet of zero or negative volume, or ν outside [0, 0.5).
    """
    t0 = time.perf_counter()
    n = len(nodes_mm)
    g, vol = shape_gradients(nodes_mm, tets)
    lam, mu = lame(youngs_mpa, poisson)
    pattern = _Pattern.of(tets, n)  # the same for every iteration
    blocks = _pair_blocks(element_matrices(g, vol, lam, mu))  # Kₑ by node pairs (T, 16, 3, 3)
    K0 = _assemble(pattern, blocks)
    if u_start is None:
        u = solve_linear(K0, fixed_nodes, fixed_u_mm, force_n, hanging=hanging).u_mm
    else:
        u = np.asarray(u_start, float).copy()
        u[fixed_nodes] = fixed_u_mm
        if hanging is not None and len(hanging):  # (the hanging nodes follow their edges)
            u = (hanging_map(n, hanging) @ u.reshape(-1)).reshape(n, 3)
    f_ext = np.zeros(3 * n) if force_n is None else np.asarray(force_n, float).reshape(-1)
    X = nodes_mm[tets]  # (T, 4, 3)
    step = np.inf
    it = 0
    notes: list[str] = []
    zero = np.zeros((len(fixed_nodes), 3))
    anderson = _Anderson(ANDERSON_DEPTH if accelerate else 0)
    for it in range(1, max_iterations + 1):  # noqa: B007 (the count is reported)
        x = nodes_mm + u
        F = np.einsum("tai,taj->tij", x[tets], g)  # F = Σ x_a ⊗ ∇φ_a
        R = _polar_rotations(F)
        # element forces f = R Kₑ (Rᵀ x − X), per node
        xr = np.einsum("tji,taj->tai", R, x[tets]) - X  # Rᵀ x − X per node
        fe = np.einsum("tabij,tbj->tai", blocks.reshape(-1, 4, 4, 3, 3), xr)
        fe = np.einsum("tij,taj->tai", R, fe)
        f_int = np.zeros((n, 3))
        np.add.at(f_int, tets, fe)
        # rotated element stiffness blockdiag(R) Kₑ blockdiag(R)ᵀ: R B Rᵀ for each node pair's block B
        # (a 12 x 12 block-diagonal product per tet does 4x the work on zeros)
        Rt = R[:, None]
        Kr = Rt @ blocks @ Rt.transpose(0, 1, 3, 2)
        K = _assemble(pattern, Kr)
        residual = (f_ext - f_int.reshape(-1)).reshape(n, 3)
        du = solve_linear(K, fixed_nodes, zero, residual, rtol=CORRECTION_RTOL, hanging=hanging).u_mm
        step = float(np.abs(du).max())
        if step < tol_mm:
            u = u + du
            break
        u = anderson.next(u, du)
    else:
        notes.append(f"corotational iterations stopped at {max_iterations} with an update of {step:.3g} mm")
    return FemResult(u, "corotational", it, step, time.perf_counter() - t0, notes)
