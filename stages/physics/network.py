"""The mass-spring network of the paper's eq. (1): nodes, springs with two-stage stiffness, forces, energy.

Units throughout the physics: millimetres, seconds, tonnes and newtons
(1 t·mm/s² = 1 N), so stiffness is in N/mm, mass in t, gravity 9810 mm/s².

Every spring is a row of one sparse incidence matrix ``G`` (S × N): a plain
spring joining node i to node j has −1 at i and +1 at j; a muscle segment
joins two *weighted points* (the mean of its origin's bone nodes, the
Waters-weighted mean of its insertion zone's skin nodes) and has the weights
as entries. Then, for positions ``x`` (N, 3) in LPS mm:

* spring vectors ``d = G @ x`` (S, 3), lengths ``L``, directions ``u``;
* tension ``T = k(C_r) (L − L_r(C_r))``; energy ``Σ ½ k (L − L_r)²``;
  muscles pull but never push: below their rest length they are slack,
  joined to the taut law by a short C¹ ramp (``SLACK_BAND``);
* node forces ``f = −Gᵀ (T u)``, no Python loop over springs;
* springs of rest length 0 (the tissue's shear tethers) are isotropic:
  force ``−k d``, block ``k I``;
* the tangent stiffness applied to a vector, ``K v = Gᵀ B (G v)`` with the
  per-spring block ``B = k u uᵀ + max(0, T/L) (I − u uᵀ)`` (the geometric
  term kept only under tension, so ``K`` is positive semi-definite).

Eq. (1) writes the elastic force as ``−Σ k_ij(C_r)(r_i − r_j)``; we use the
rest-length form above (the captured shape is the rest state), whose
linearisation about the rest state is that expression.

The two-stage stiffness (the paper: "k_ij changes in two stages with C_r,
approximating the nonlinearity of skin and muscle"): each spring has a
stage-1 and a stage-2 stiffness and a *driver*, the muscle whose contraction
switches it (a muscle spring's own muscle; a skin spring inside a muscle's
zone of influence, the strongest such muscle; none elsewhere). Below its
switch contraction (``switch_cr``, per spring) the spring has ``k1``; above
it, ``k2``, reached linearly over ``switch_band`` so that a contraction ramp
does not jolt the face. Muscles switch from passive to active as soon as
they contract (a relaxed muscle stretched by its neighbours resists little;
a contracting one is stiff); skin switches to its stiffer, collagen-recruited
stage when a muscle contracts strongly.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

__all__ = [
    "GRAVITY_MM_S2",
    "KIND_MUSCLE",
    "KIND_SHEAR",
    "KIND_SKIN",
    "KIND_SUPPORT",
    "Network",
    "SpringState",
    "assemble_tangent",
]

#: standard gravity in mm/s²
GRAVITY_MM_S2 = 9806.65

KIND_SKIN, KIND_SUPPORT, KIND_MUSCLE, KIND_SHEAR = 0, 1, 2, 3

#: half-width of the slack-to-taut ramp of tension-only springs, relative to the rest length
#: (1 %: far below a contraction's 10-40 %, wide enough to keep Newton's tangent continuous)
SLACK_BAND = 0.01


@dataclass(frozen=True, eq=False)
class Network:
    """A mass-spring network (see module docstring). Arrays are per node (N) or per spring (S).

    x0_mm : (N, 3) rest positions, LPS; free : (N,) True for simulated nodes,
    False for kinematic (bone) nodes, whose positions the loads prescribe;
    mass_t, damping_n_s_per_mm : (N,) (0 on kinematic nodes); node_part : (N,)
    index into ``parts`` of a kinematic node's bone part, −1 for free nodes.
    G : (S, N) incidence; rest_mm : (S,) rest length at C_r = 0; shorten :
    (S,) fraction of the rest length a muscle shortens by at C_r = 1 (0 for
    passive springs); k1, k2 : (S,) stage stiffness, N/mm; driver : (S,)
    muscle index or −1; switch_cr : (S,) or scalar; tension_only : (S,); kind : (S,) ``KIND_*``;
    compression_ratio : (S,) stiffness factor when a spring is shorter than its
    rest length (skin wrinkles instead of carrying compression), or None (1).
    muscles : muscle names (the order of contraction vectors).
    """

    x0_mm: np.ndarray
    free: np.ndarray
    mass_t: np.ndarray
    damping_n_s_per_mm: np.ndarray
    node_part: np.ndarray
    parts: tuple[str, ...]
    G: sp.csr_matrix
    rest_mm: np.ndarray
    shorten: np.ndarray
    k1: np.ndarray
    k2: np.ndarray
    driver: np.ndarray
    tension_only: np.ndarray
    kind: np.ndarray
    muscles: tuple[str, ...]
    compression_ratio: np.ndarray | None = None
    switch_cr: np.ndarray | float = 0.5
    switch_band: float = 0.05
    _cache: dict[str, object] = field(default_factory=dict, repr=False)

    @property
    def n_nodes(self) -> int:
        return len(self.x0_mm)

    @property
    def n_springs(self) -> int:
        return len(self.rest_mm)

    @property
    def free_index(self) -> np.ndarray:
        """Indices of the free nodes (F,)."""
        if "free_index" not in self._cache:
            self._cache["free_index"] = np.flatnonzero(self.free)
        return self._cache["free_index"]  # type: ignore[return-value]

    @property
    def gt_csr(self) -> sp.csr_matrix:
        if "gt" not in self._cache:
            self._cache["gt"] = self.G.T.tocsr()
        return self._cache["gt"]  # type: ignore[return-value]

    def contraction_vector(self, contractions: dict[str, float] | np.ndarray | None) -> np.ndarray:
        """C_r per muscle from a name -> value map or an array.

        Values are clipped to 0..1.

        Parameters
        ----------
        contractions : dict of str to float, or (M,) ndarray, or None
            Muscle name -> C_r (unknown names are errors), an array in :attr:`muscles`' order, or None
            (all 0).

        Returns
        -------
        (M,) float64 ndarray
            The contractions in :attr:`muscles`' order.

        Raises
        ------
        ValueError
            An unknown muscle name, or an array of the wrong shape.
        """
        c = np.zeros(len(self.muscles))
        if contractions is None:
            return c
        if isinstance(contractions, np.ndarray):
            if contractions.shape != c.shape:
                raise ValueError(f"expected {len(c)} contractions, got shape {contractions.shape}")
            return np.clip(contractions.astype(float), 0.0, 1.0)
        index = {m: i for i, m in enumerate(self.muscles)}
        unknown = sorted(set(contractions) - set(index))
        if unknown:
            raise ValueError(f"unknown muscles {unknown}; the model has {list(self.muscles)}")
        for k, v in contractions.items():
            c[index[k]] = float(np.clip(v, 0.0, 1.0))
        return c

    # ------------------------------------------------------------ spring laws

    def stage_blend(self, c_muscle: np.ndarray) -> np.ndarray:
        """Each spring's stage: 0 at stage 1 .. 1 at stage 2, from its driver's contraction.

        Parameters
        ----------
        c_muscle : (M,) float ndarray
            C_r per muscle.

        Returns
        -------
        (S,) float64 ndarray
            ``clip((C_driver - switch_cr) / switch_band, 0, 1)``; 0 for springs without a driver.
        """
        c = np.where(self.driver >= 0, c_muscle[np.maximum(self.driver, 0)], 0.0)
        return np.clip((c - self.switch_cr) / max(self.switch_band, 1e-9), 0.0, 1.0)

    def stiffness(self, c_muscle: np.ndarray) -> np.ndarray:
        """k_ij(C_r) of every spring.

        Parameters
        ----------
        c_muscle : (M,) float ndarray
            C_r per muscle.

        Returns
        -------
        (S,) float64 ndarray
            Stiffness (N/mm), blended from ``k1`` to ``k2`` by :meth:`stage_blend`.
        """
        s = self.stage_blend(c_muscle)
        return self.k1 + s * (self.k2 - self.k1)

    def rest_length(self, c_muscle: np.ndarray) -> np.ndarray:
        """L_r(C_r) of every spring: muscles shorten by ``shorten · C_r`` of their rest length.

        Parameters
        ----------
        c_muscle : (M,) float ndarray
            C_r per muscle.

        Returns
        -------
        (S,) float64 ndarray
            Rest lengths (mm).
        """
        c = np.where(self.driver >= 0, c_muscle[np.maximum(self.driver, 0)], 0.0)
        return self.rest_mm * (1.0 - self.shorten * c)

    def state(self, x_mm: np.ndarray, c_muscle: np.ndarray) -> SpringState:
        """Spring vectors, lengths, tensions at positions ``x_mm``.

        Parameters
        ----------
        x_mm : (N, 3) float ndarray
            Node positions (LPS mm).
        c_muscle : (M,) float ndarray
            C_r per muscle.

        Returns
        -------
        SpringState
            Per spring: vector ``d`` (S, 3) mm, length ``L`` (mm), direction ``u``, tension ``T`` (N),
            effective stiffness ``k`` (N/mm), geometric stiffness ``geo`` (N/mm), stretch (mm), energy (mJ).
        """
        d = self.G @ x_mm
        L = np.sqrt(np.einsum("ij,ij->i", d, d))
        Ls = np.maximum(L, 1e-9)
        u = d / Ls[:, None]
        k = self.stiffness(c_muscle)
        rest = self.rest_length(c_muscle)
        stretch = L - rest
        # a spring's law blends a full spring (weight r) with a tension-only one (1 − r): r = 1
        # for plain springs, 0 for muscles (they pull but never push), ``compression_ratio`` for
        # skin (it wrinkles rather than carrying compression). The tension-only part goes slack
        # below the rest length through a C¹ ramp of width 2δ (δ = SLACK_BAND × rest), so Newton
        # does not cycle at the kink: T/k = δ t² with t = s/2δ in the ramp, s − δ beyond it.
        r = np.where(self.tension_only, 0.0, 1.0 if self.compression_ratio is None else self.compression_ratio)
        T = k * stretch
        k_eff = k.copy()
        e = 0.5 * k * stretch**2
        soft = r < 1.0
        if soft.any():
            s_t, rs, kt = stretch[soft], r[soft], k[soft]
            delta = np.maximum(SLACK_BAND * rest[soft], 1e-3)
            t = np.clip(s_t / (2.0 * delta), 0.0, 1.0)
            taut = s_t >= 2.0 * delta
            T_to = np.where(taut, s_t - delta, delta * t**2)
            e_to = np.where(taut, 0.5 * (s_t - delta) ** 2 + delta**2 / 6.0, np.maximum(s_t, 0.0) ** 3 / (12 * delta))
            T[soft] = kt * (rs * s_t + (1.0 - rs) * T_to)
            k_eff[soft] = kt * (rs + (1.0 - rs) * t)
            e[soft] = kt * (0.5 * rs * s_t**2 + (1.0 - rs) * e_to)
        geo = np.maximum(T / Ls, 0.0)
        # zero-length springs (shear tethers, rest length 0): force k·d, tangent k·I at any length
        zl = self.rest_mm == 0.0
        if zl.any():
            geo[zl] = k[zl]
        return SpringState(d, L, u, T, k_eff, geo, stretch, e)

    def internal_forces(self, s: SpringState) -> np.ndarray:
        """Elastic node forces, ``−Gᵀ (T u)``.

        Parameters
        ----------
        s : SpringState
            The springs' state (:meth:`state`).

        Returns
        -------
        (N, 3) float64 ndarray
            Forces (N).
        """
        return -(self.gt_csr @ (s.T[:, None] * s.u))

    def elastic_energy(self, s: SpringState) -> float:
        """Σ of the springs' energies (½ k (L − L_r)² for full springs).

        Parameters
        ----------
        s : SpringState
            The springs' state.

        Returns
        -------
        float
            Energy (N·mm = mJ).
        """
        return float(np.sum(s.energy))

    def tangent_apply(self, s: SpringState, v: np.ndarray) -> np.ndarray:
        """K v for node vectors ``v`` (the tangent stiffness, PSD), without assembling K.

        Parameters
        ----------
        s : SpringState
            The springs' state.
        v : (N, 3) float ndarray
            Node vectors (mm).

        Returns
        -------
        (N, 3) float64 ndarray
            ``Gᵀ B (G v)`` (N).
        """
        dv = self.G @ v
        a = np.einsum("ij,ij->i", s.u, dv)
        w = (s.k - s.geo)[:, None] * (a[:, None] * s.u) + s.geo[:, None] * dv
        return self.gt_csr @ w


def assemble_tangent(G: sp.csr_matrix, u: np.ndarray, k: np.ndarray, geo: np.ndarray) -> sp.csr_matrix:
    """Gᵀ B G for per-spring blocks ``B = (k − geo) u uᵀ + geo I``, as a sparse matrix.

    Parameters
    ----------
    G : (S, N) scipy.sparse.csr_matrix
        The incidence matrix.
    u : (S, 3) float ndarray
        Spring directions.
    k : (S,) float ndarray
        Axial stiffness (N/mm).
    geo : (S,) float ndarray
        Geometric (transverse) stiffness (N/mm).

    Returns
    -------
    (3N, 3N) scipy.sparse.csr_matrix
        The tangent stiffness, node-major (x, y, z of node 0, then node 1, ...).
    """
    n_s = G.shape[0]
    B = (k - geo)[:, None, None] * (u[:, :, None] * u[:, None, :]) + geo[:, None, None] * np.eye(3)[None]
    ii = np.repeat(np.arange(n_s) * 3, 9).reshape(n_s, 3, 3) + np.arange(3)[None, :, None]
    jj = np.repeat(np.arange(n_s) * 3, 9).reshape(n_s, 3, 3) + np.arange(3)[None, None, :]
    Bd = sp.csr_matrix((B.ravel(), (ii.ravel(), jj.ravel())), shape=(3 * n_s, 3 * n_s))
    G3 = sp.kron(G, sp.eye(3), format="csr")
    return (G3.T @ Bd @ G3).tocsr()


@dataclass(frozen=True)
class SpringState:
    """Per-spring quantities at one configuration (S rows).

    Attributes
    ----------
    d : (S, 3) ndarray
        Spring vectors ``G @ x`` (mm).
    L : (S,) ndarray
        Lengths (mm).
    u : (S, 3) ndarray
        Unit directions.
    T : (S,) ndarray
        Tensions (N).
    k : (S,) ndarray
        Effective axial stiffness (N/mm).
    geo : (S,) ndarray
        Transverse (geometric) stiffness, T / L under tension, k for zero-length springs (N/mm).
    stretch : (S,) ndarray
        L − L_r (mm).
    energy : (S,) ndarray
        Each spring's energy (mJ).
    """

    d: np.ndarray
    L: np.ndarray
    u: np.ndarray
    T: np.ndarray
    k: np.ndarray
    geo: np.ndarray
    stretch: np.ndarray
    energy: np.ndarray
