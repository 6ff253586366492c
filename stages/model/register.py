"""Fitting the generic model to a patient's surfaces: similarity, then a regularised non-rigid fit.

1. **Similarity** (scale, rotation, translation) of the whole template — skin
   and every skull part, each matched to the same part of the patient — by a
   trimmed, symmetric ICP (point-to-plane targets, pairs whose normals
   disagree or whose distance is an outlier are dropped, so a field of view
   that misses the vault or the chin does not pull the fit). Several starting
   orientations (head tilts on the head-rest of up to ±30°) are tried and the
   best kept: robust to pose, scale and field of view. LPS is a patient frame,
   so prone and feet-first scans need no extra start.
2. **Per part**, a similarity refinement (the mandible of a prognathic
   patient sits forward of the template's).
3. **Non-rigid**: a regularised non-rigid ICP (membrane energy on the
   displacement field, stiff to soft, see :func:`_nonrigid`), which keeps
   neighbouring vertices moving together (it cannot fold at the stiffness
   schedule used here; the fitted meshes are checked for flipped faces and
   the count is reported).

Everything is expressed as vertex positions of the template's meshes in the
patient frame (LPS mm); :func:`warp_points` carries any other point of the
generic frame (a landmark rule's seed) along by the displacement of the
template vertices around it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from pydantic import Field
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from pipeline.data import Mesh
from pipeline.stage import Params
from stages.concurrency import kdtree_workers
from stages.mesh.geometry import face_normals, grid_subsample, vertex_normals

__all__ = ["DEFAULT_REGISTRATION", "FitResult", "RegistrationSettings", "Similarity", "fit_template",
           "similarity_icp", "warp_points"]  # fmt: skip

log = logging.getLogger("headmodel.stages.model.register")


class RegistrationSettings(Params):
    """How the generic model is fitted to a patient's surfaces: samplings, the trimmed ICP and its
    multi-start search, the per-part rounds and the non-rigid membrane (``stages.model.register``).
    The defaults are tuned on the phantom presets; each description says why."""

    target_sample_mm: float = Field(
        1.0, gt=0, description="Patient surfaces are sampled on this grid (mm) for closest-point queries: the accuracy "
        "aimed at; denser costs time and gains nothing with point-to-plane targets.",
    )  # fmt: skip
    icp_sample_mm: float = Field(4.0, gt=0, description="Template samples for the similarity ICP (mm; a few thousand "
                                 "points per part).")  # fmt: skip
    icp_coarse_sample_mm: float = Field(7.0, gt=0, description="Template samples for the multi-start search (mm).")
    icp_converged_mm: float = Field(0.01, gt=0, description="The ICP stops when a step moves less than this (mm).")
    retry_start_score: float = Field(
        3.0, gt=0, description="A multi-start search whose best start scores worse than this (mean pair distance / "
        "matched fraction after 8 coarse iterations, mm) searches again around it: upright and 20 deg-nodded phantom "
        "CTs score 0.3-1.5, a 40 deg nod with a 25 deg turn 9.9.",
    )  # fmt: skip
    poor_global_mean_mm: float = Field(
        1.0, gt=0, description="A global fit farther than this (mean pair distance, mm) is reported as poor (a "
        "warning): well-fitted phantom CTs and scans end at 0.16-0.4 mm. The matched fraction is no measure: a face "
        "scan matches about 60 % of the template.",
    )  # fmt: skip
    fov_cap_mm: float = Field(2.0, ge=0, description="Patient surface within this of the field-of-view box is the "
                              "cap closing the cut (mm), not anatomy.")  # fmt: skip
    normal_agreement: float = Field(
        0.35, ge=-1, le=1, description="Pairs whose normals' dot product is below this (about 70 deg apart) are not "
        "the same side of a thin plate (the vault's two tables, a lip's two faces).",
    )  # fmt: skip
    trim_factor: float = Field(2.5, gt=0, description="A pair farther than this times the median pair distance (and "
                               "than trim_floor_mm) is an outlier: field-of-view cuts, caps, a tongue the template "
                               "lacks.")  # fmt: skip
    trim_floor_mm: float = Field(3.0, ge=0, description="The outlier distance is at least this (mm).")
    icp_min_reach_mm: float = Field(6.0, gt=0, description="The ICP's search radius shrinks with the fit, never "
                                    "below this (mm).")  # fmt: skip
    min_part_overlap: float = Field(0.4, ge=0, le=1, description="A part with a smaller matched fraction than this "
                                    "keeps the global pose (it is mostly outside the field of view).")  # fmt: skip
    stiffness_scale: float = Field(1.0, gt=0, description="Scales every membrane stiffness of the non-rigid fit.")
    stiffness_schedule: tuple[float, ...] = Field(
        (100.0, 25.0, 6.0), min_length=1, description="Membrane stiffness per non-rigid round, stiff to soft (times "
        "the mean edge length squared, so it does not depend on the template's resolution); softer rounds than the "
        "last fit the patient's sampling noise and let the lips' faces cross.",
    )  # fmt: skip
    reference_voxel_mm: float = Field(
        2.0, gt=0, description="The voxel size the stiffness schedule is for (mm); coarser scans stop at a stiffer "
        "round (stiffness_schedule).",
    )  # fmt: skip
    nricp_iterations: int = Field(3, ge=1, description="Pairings and solves per stiffness round.")
    nricp_reach_mm: float = Field(10.0, gt=0, description="How far a non-rigid match reaches in the first round (mm); "
                                  "it shrinks by a quarter each round.")  # fmt: skip
    cg_rtol: float = Field(1e-5, gt=0, description="Relative residual of the membrane's conjugate-gradient solve "
                           "(1e-5 moves vertices by < 0.01 mm).")  # fmt: skip
    cg_maxiter: int = Field(300, ge=1, description="Iteration cap of the membrane's conjugate-gradient solve.")
    backward_sample_mm: float = Field(2.0, gt=0, description="Patient samples for backward pairs (patient -> "
                                      "template, mm), coarser than the targets.")  # fmt: skip
    backward_weight: float = Field(0.5, ge=0, description="Weight of a vertex's backward target against a forward "
                                   "pair.")  # fmt: skip


#: the settings a fit takes unless its stage's parameters give others
DEFAULT_REGISTRATION = RegistrationSettings()


@dataclass(frozen=True)
class Similarity:
    """p -> scale · R p + t (mm); R (3, 3) a rotation."""

    scale: float
    rotation: np.ndarray
    translation_mm: np.ndarray

    @staticmethod
    def identity() -> Similarity:
        """The identity similarity.

        Returns
        -------
        Similarity
            Scale 1, no rotation, no translation.
        """
        return Similarity(1.0, np.eye(3), np.zeros(3))

    def apply(self, p: np.ndarray) -> np.ndarray:
        """Map points: ``scale · R p + t``.

        Parameters
        ----------
        p : (N, 3) or (3,) float array_like
            Points (mm).

        Returns
        -------
        ndarray
            The mapped points (mm), same shape.

        Examples
        --------
        >>> Similarity(2.0, np.eye(3), np.array([10.0, 0.0, 0.0])).apply(np.array([[1.0, 1.0, 1.0]]))
        array([[12.,  2.,  2.]])
        """
        return self.scale * np.asarray(p, float) @ self.rotation.T + self.translation_mm

    def after(self, other: Similarity) -> Similarity:
        """``self ∘ other``: p -> self(other(p)).

        Parameters
        ----------
        other : Similarity
            The similarity applied first.

        Returns
        -------
        Similarity
            The composition.
        """
        R = self.rotation @ other.rotation
        return Similarity(self.scale * other.scale, R, self.scale * self.rotation @ other.translation_mm
                          + self.translation_mm)  # fmt: skip

    def inverse(self) -> Similarity:
        """The inverse map.

        Returns
        -------
        Similarity
            p -> R^T (p - t) / scale.
        """
        Ri = self.rotation.T
        return Similarity(1.0 / self.scale, Ri, -(Ri @ self.translation_mm) / self.scale)

    def to_dict(self) -> dict[str, Any]:
        """The similarity as JSON-ready data (for reports).

        Returns
        -------
        dict
            ``scale``, ``rotation`` (3 x 3 list), ``translation_mm`` and ``rotation_deg_xyz`` (Euler angles,
            deg, extrinsic x-y-z).
        """
        return {
            "scale": float(self.scale),
            "rotation": np.asarray(self.rotation).round(8).tolist(),
            "translation_mm": np.asarray(self.translation_mm).round(5).tolist(),
            "rotation_deg_xyz": Rotation.from_matrix(self.rotation).as_euler("xyz", degrees=True).round(3).tolist(),
        }

    @staticmethod
    def from_dict(d: dict[str, Any]) -> Similarity:
        """Read back :meth:`to_dict`'s data.

        Parameters
        ----------
        d : dict
            With ``scale``, ``rotation`` and ``translation_mm``.

        Returns
        -------
        Similarity
            The similarity.
        """
        return Similarity(float(d["scale"]), np.array(d["rotation"]), np.array(d["translation_mm"]))


def umeyama(src: np.ndarray, dst: np.ndarray, w: np.ndarray | None = None, scale: bool = True) -> Similarity:
    """Least-squares similarity mapping ``src`` onto ``dst`` (Umeyama 1991), weighted.

    Parameters
    ----------
    src : (N, 3) float ndarray
        Source points (mm).
    dst : (N, 3) float ndarray
        Their targets (mm).
    w : (N,) float ndarray, optional
        Weights (normalised here); default equal.
    scale : bool, optional
        Fit the scale; False gives a rigid transform.

    Returns
    -------
    Similarity
        The map minimising the weighted squared distances (a proper rotation, no reflection).

    Examples
    --------
    >>> src = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    >>> S = umeyama(src, 2 * src + [10.0, 0, 0])
    >>> round(S.scale, 6), S.translation_mm.round(6)
    (2.0, array([10.,  0.,  0.]))
    """
    w = np.ones(len(src)) if w is None else np.asarray(w, float)
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    xs, xd = src - mu_s, dst - mu_d
    cov = (xd * w[:, None]).T @ xs
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var_s = float(w @ (xs**2).sum(axis=1))
    s = float(np.trace(np.diag(S) @ D) / var_s) if scale else 1.0
    return Similarity(s, R, mu_d - s * R @ mu_s)


@dataclass
class _Target:
    """A patient surface ready for closest-point queries: sampled points, normals and their tree."""

    points: np.ndarray
    normals: np.ndarray
    tree: cKDTree
    fov: tuple[np.ndarray, np.ndarray] | None = None
    #: indices of a coarser subset (backward pairs: every patient sample would cost 4× more)
    coarse: np.ndarray | None = None
    #: how far inside the field of view a point must lie to be seen (mm)
    cap_mm: float = DEFAULT_REGISTRATION.fov_cap_mm

    @staticmethod
    def of(
        mesh: Mesh,
        cell_mm: float,
        fov: tuple[np.ndarray, np.ndarray] | None = None,
        settings: RegistrationSettings = DEFAULT_REGISTRATION,
    ) -> _Target:
        """Samples of a patient surface; with a field of view (LPS box), the caps that close the
        surface where the scan cuts it are left out (they are not anatomy)."""
        n = vertex_normals(mesh)
        idx = grid_subsample(mesh.vertices_mm, cell_mm)
        p = mesh.vertices_mm[idx]
        if fov is not None:
            lo, hi = fov
            m = settings.fov_cap_mm
            keep = np.all((p > lo + m) & (p < hi - m), axis=1)
            p, idx = p[keep], idx[keep]
        coarse = grid_subsample(p, settings.backward_sample_mm)
        return _Target(p, n[idx], cKDTree(p), fov, coarse, settings.fov_cap_mm)

    def sees(self, x: np.ndarray) -> np.ndarray:
        """Which points (N, 3) lie inside the field of view (all, without one)."""
        if self.fov is None:
            return np.ones(len(x), bool)
        lo, hi = self.fov
        return np.all((x > lo + self.cap_mm) & (x < hi - self.cap_mm), axis=1)


def _pairs(
    src: np.ndarray,
    src_n: np.ndarray,
    tgt: _Target,
    max_mm: float,
    settings: RegistrationSettings = DEFAULT_REGISTRATION,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Trimmed point-to-plane pairs from ``src`` to ``tgt``: (source index, target point, distance)."""
    d, j = tgt.tree.query(src, distance_upper_bound=max_mm, workers=kdtree_workers(len(src)))
    # template points outside the scan's field of view have no partner (the membrane carries them)
    ok = np.isfinite(d) & tgt.sees(src)
    i = np.nonzero(ok)[0]
    j = j[ok]
    agree = np.einsum("ij,ij->i", src_n[i], tgt.normals[j]) > settings.normal_agreement
    i, j = i[agree], j[agree]
    # the target on the patient's tangent plane (point-to-plane), so sparse samples do not bias
    q, n = tgt.points[j], tgt.normals[j]
    x = src[i]
    y = x - np.einsum("ij,ij->i", x - q, n)[:, None] * n
    dist = np.linalg.norm(y - x, axis=1)
    if len(dist) > 10:
        keep = dist <= max(settings.trim_factor * np.median(dist), settings.trim_floor_mm)
        i, y, dist = i[keep], y[keep], dist[keep]
    return i, y, dist


def similarity_icp(
    template: dict[str, Mesh],
    targets: dict[str, _Target],
    init: Similarity,
    iterations: int = 30,
    max_mm: float = 20.0,
    scale: bool = True,
    sample_mm: float | None = None,
    settings: RegistrationSettings = DEFAULT_REGISTRATION,
) -> tuple[Similarity, float, float]:
    """Trimmed symmetric ICP of the template parts onto the patient parts (same names).

    Each iteration pairs template samples with the patient surface (point-to-plane, trimmed, normals
    agreeing) and patient samples with the template, and solves :func:`umeyama` on all pairs; the
    search radius shrinks with the fit.

    Parameters
    ----------
    template : dict of str to Mesh
        Template parts (generic frame, mm); parts without a target are ignored.
    targets : dict of str to _Target
        The patient parts, sampled for closest-point queries.
    init : Similarity
        The starting similarity (template -> patient).
    iterations : int, optional
        The most iterations.
    max_mm : float, optional
        The first search radius (mm).
    scale : bool, optional
        Fit the scale.
    sample_mm : float, optional
        Template sampling (mm); default ``settings.icp_sample_mm``.
    settings : RegistrationSettings, optional
        Trims, thresholds and convergence.

    Returns
    -------
    similarity : Similarity
        Template -> patient.
    mean_distance : float
        The mean pair distance (mm) of the last iteration.
    matched_fraction : float
        The fraction of template samples that found a partner.
    """
    srcs = {}
    for k, m in template.items():
        if k not in targets:
            continue
        idx = grid_subsample(m.vertices_mm, sample_mm or settings.icp_sample_mm)
        srcs[k] = (m.vertices_mm[idx], vertex_normals(m)[idx])
    T = init
    mean_d, frac = np.inf, 0.0
    for it in range(iterations):
        A, B = [], []
        n_src = n_pair = 0
        dists = []
        for k, (p, n) in srcs.items():
            x = T.apply(p)
            xn = n @ T.rotation.T
            i, y, d = _pairs(x, xn, targets[k], max_mm, settings)
            A.append(p[i])
            B.append(y)
            dists.append(d)
            n_src += len(p)
            n_pair += len(i)
            # backward pairs: patient samples to the template (keeps the fit from shrinking into part)
            tgt = targets[k]
            back = _Target(x, xn, cKDTree(x))
            sub = np.arange(0, len(tgt.points), max(1, len(tgt.points) // len(p)))
            jb, _, db = _pairs(tgt.points[sub], tgt.normals[sub], back, max_mm, settings)
            # the template point nearest each patient sample should move onto it
            _, ib = back.tree.query(tgt.points[sub][jb])
            A.append(p[ib])
            B.append(tgt.points[sub][jb])
            dists.append(db)
        a, b = np.vstack(A), np.vstack(B)
        if len(a) < 20:
            break
        new = umeyama(a, b, scale=scale)
        d_all = np.concatenate(dists)
        mean_d, frac = float(d_all.mean()), n_pair / max(n_src, 1)
        step = np.abs(new.scale - T.scale) + np.linalg.norm(new.translation_mm - T.translation_mm)
        T = new
        if it > 3 and step < settings.icp_converged_mm:
            break
        max_mm = max(settings.icp_min_reach_mm, min(max_mm, 4.0 * mean_d + 2.0))
    return T, mean_d, frac


def _turned(T: Similarity, R: np.ndarray, c: np.ndarray) -> Similarity:
    """``T`` after turning the template by ``R`` about its point ``c`` (mm): p -> T(R (p - c) + c)."""
    return Similarity(T.scale, T.rotation @ R, T.apply((c - R @ c).reshape(1, 3))[0])


def _initial_guesses(template: dict[str, Mesh], patient: dict[str, Mesh]) -> list[Similarity]:
    """Centroid-aligned starts with head tilts about x (nodding) and z (turning) and y (rolling)."""
    common = [k for k in template if k in patient]
    tp = np.vstack([template[k].vertices_mm for k in common])
    pp = np.vstack([patient[k].vertices_mm for k in common])
    # scale from the skin's extent across (x) and front-back (y): the height varies with the field of view
    ts = np.ptp(template.get("skin", template[common[0]]).vertices_mm[:, :2], axis=0).mean()
    ps = np.ptp(patient.get("skin", patient[common[0]]).vertices_mm[:, :2], axis=0).mean()
    s = float(ps / ts)
    # centroids: the height of the whole depends on the field of view, so the teeth's
    # centroids are matched when both have teeth
    ct, cp = tp.mean(axis=0), pp.mean(axis=0)
    if "teeth_upper" in template and "teeth_upper" in patient:
        ct = template["teeth_upper"].vertices_mm.mean(axis=0)
        cp = patient["teeth_upper"].vertices_mm.mean(axis=0)
    out = []
    for axis, angles in (("x", (0, -25, 25)), ("z", (-20, 20))):
        for a in angles:
            R = Rotation.from_euler(axis, a, degrees=True).as_matrix()
            out.append(Similarity(s, R, cp - s * R @ ct))
    return out


def warp_points(p: np.ndarray, rest: np.ndarray, moved: np.ndarray, sigma_mm: float = 6.0, k: int = 16) -> np.ndarray:
    """Carry points of the template frame along with template vertices ``rest`` -> ``moved``.

    Each point takes the Gaussian-weighted mean displacement of its ``k``
    nearest template vertices (σ = ``sigma_mm``, never less than the nearest
    distance), i.e. the fit's deformation field read off at that point.

    Parameters
    ----------
    p : (N, 3) or (3,) float ndarray
        Points in the template's frame (mm).
    rest : (V, 3) float ndarray
        Template vertices before the fit (mm).
    moved : (V, 3) float ndarray
        The same vertices after it (mm).
    sigma_mm : float, optional
        The Gaussian's σ (mm).
    k : int, optional
        Vertices averaged per point.

    Returns
    -------
    (N, 3) float64 ndarray
        The carried points (mm).

    Examples
    --------
    >>> rest = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    >>> warp_points(np.array([0.5, 0.0, 0.0]), rest, rest + [1.0, 0.0, 0.0])
    array([[1.5, 0. , 0. ]])
    """
    p = np.asarray(p, float).reshape(-1, 3)
    tree = cKDTree(rest)
    d, j = tree.query(p, k=min(k, len(rest)))
    s = np.maximum(sigma_mm, d[:, :1])
    w = np.exp(-0.5 * (d / s) ** 2)
    w /= w.sum(axis=1, keepdims=True)
    disp = moved - rest
    return p + np.einsum("nk,nkd->nd", w, disp[j])


@dataclass(frozen=True, eq=False)
class FitResult:
    """The template fitted to a patient.

    Attributes
    ----------
    global_similarity : Similarity
        Generic frame -> patient LPS.
    part_similarity : dict of str to Similarity
        Each part's refined similarity (the global one where the part overlaps too little).
    surfaces : dict of str to Mesh
        The template's meshes moved onto the patient (same faces as the generic), LPS mm.
    similar : dict of str to Mesh
        The template's meshes after the similarity stages only (global and per part).
    report : dict
        Residual distances (mm) per surface, flipped faces, the stiffness schedule.
    """

    global_similarity: Similarity
    part_similarity: dict[str, Similarity]
    surfaces: dict[str, Mesh]
    similar: dict[str, Mesh]
    report: dict[str, Any]


def _flipped(rest: Mesh, moved: Mesh) -> int:
    """Faces whose normal turned by more than 90° (folds); degenerate faces do not count."""
    a, b = face_normals(rest), face_normals(moved)
    size = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)
    return int(((np.einsum("ij,ij->i", a, b) < 0) & (size > 1e-12)).sum())


def _edge_laplacian(faces: np.ndarray, n: int) -> sp.csr_matrix:
    """Graph Laplacian (N, N) of the mesh's edges, each edge once: Σ_edges |u_i - u_j|² = uᵀ L u."""
    e = np.vstack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    A = (A + A.T).tocsr()
    return (sp.diags(np.asarray(A.sum(axis=1)).ravel()) - A).tocsr()


def stiffness_schedule(voxel_mm: float, settings: RegistrationSettings = DEFAULT_REGISTRATION) -> list[float]:
    """The membrane stiffnesses of the non-rigid fit for a scan of this (largest) voxel size.

    A coarse scan is trusted less in detail: no round is softer than
    ``stiffness_schedule[-1] × (voxel / reference_voxel_mm)²`` (the
    membrane's length scale grows with the voxel), so 5 mm slices keep the
    template's shape where they cannot show it. Rounds that the floor makes equal are merged.

    Parameters
    ----------
    voxel_mm : float
        The scan's largest voxel size (mm).
    settings : RegistrationSettings, optional
        ``stiffness_schedule`` and ``reference_voxel_mm``.

    Returns
    -------
    list of float
        Decreasing stiffnesses (times the mean edge length squared).

    Examples
    --------
    >>> stiffness_schedule(2.0), stiffness_schedule(5.0)
    ([100.0, 25.0, 6.0], [100.0, 37.5])
    """
    floor = settings.stiffness_schedule[-1] * max(1.0, voxel_mm / settings.reference_voxel_mm) ** 2
    out: list[float] = []
    for a in settings.stiffness_schedule:
        a = max(a, floor)
        if not out or a < out[-1]:
            out.append(a)
    return out


def _nonrigid(
    src: Mesh, tgt: _Target, voxel_mm: float = 2.0, settings: RegistrationSettings = DEFAULT_REGISTRATION
) -> np.ndarray:
    """Regularised non-rigid ICP of ``src`` onto the patient surface; returns the moved vertices (N, 3).

    Each round pairs template vertices with the patient surface (point-to-plane,
    trimmed, normals agreeing) and patient samples with the template, then
    solves for the displacement field U that minimises
    ``Σ w_i |x_i + u_i - y_i|² + α Σ_edges |u_i - u_j|²`` — a sparse (N × N)
    SPD system per round — with α decreasing from stiff to soft
    (``settings.stiffness_schedule``, × mean edge length² so it does not depend on
    the template's resolution). The membrane term keeps neighbours moving
    together, so the surface cannot fold at these stiffnesses (flipped faces
    are counted in the report).

    Why not ``trimesh.registration.nricp_amberg``: it solves a 4N × 4N system
    per iteration, 1.1 s for our 8 k-vertex skin on this machine (40 s for a
    head); this 3 × N × N formulation takes ~0.05 s.
    """
    x0 = src.vertices_mm
    n = len(x0)
    L = _edge_laplacian(src.faces, n)
    edge = np.linalg.norm(x0[src.faces[:, 0]] - x0[src.faces[:, 1]], axis=1).mean()
    u = np.zeros_like(x0)
    reach = settings.nricp_reach_mm
    for alpha in stiffness_schedule(voxel_mm, settings):
        a = alpha * settings.stiffness_scale / max(edge**2, 1e-9)
        for _ in range(settings.nricp_iterations):
            x = x0 + u
            xn = vertex_normals(Mesh(x, src.faces))
            i, y, _ = _pairs(x, xn, tgt, reach, settings)
            w = np.zeros(n)
            rhs = np.zeros_like(x0)
            w[i] += 1.0
            rhs[i] += y - x0[i]
            # backward: each patient sample pulls its nearest template vertex (covers what the
            # forward pairs miss: a template too small, a chin the template lacks)
            back = cKDTree(x)
            bp, bn = tgt.points[tgt.coarse], tgt.normals[tgt.coarse]
            db, ib = back.query(bp, distance_upper_bound=reach, workers=kdtree_workers(len(bp)))
            ok = np.isfinite(db)
            ib, q = ib[ok], bp[ok]
            if len(ib):
                agree = np.einsum("ij,ij->i", xn[ib], bn[ok]) > settings.normal_agreement
                ib, q = ib[agree], q[agree]
                dist = np.linalg.norm(q - x[ib], axis=1)
                outlier_mm = max(settings.trim_factor * np.median(dist), settings.trim_floor_mm)
                keep = dist <= outlier_mm if len(dist) > 10 else dist >= 0
                ib, q = ib[keep], q[keep]
                cnt = np.bincount(ib, minlength=n).astype(float)
                dq = q - x0[ib]
                acc = np.column_stack([np.bincount(ib, weights=dq[:, k], minlength=n) for k in range(3)])
                has = cnt > 0
                # a vertex's backward target is the mean of its samples, weighted like one pair
                w[has] += settings.backward_weight
                rhs[has] += settings.backward_weight * acc[has] / cnt[has, None]
            A = (sp.diags(w) + a * L).tocsr()
            # conjugate gradients from the last field (Jacobi-preconditioned): the field changes
            # little per round, so a few dozen iterations replace a sparse LU each round
            M = sp.diags(1.0 / np.maximum(A.diagonal(), 1e-12))
            u_new = np.column_stack(
                [
                    spla.cg(A, rhs[:, k], x0=u[:, k], rtol=settings.cg_rtol, maxiter=settings.cg_maxiter, M=M)[0]
                    for k in range(3)
                ]
            )
            step = float(np.abs(u_new - u).max())
            u = u_new
            if step < 0.02:
                break
        reach = max(settings.icp_min_reach_mm / 2, reach * 0.75)
    return x0 + u


def _plane_distance(x: np.ndarray, tgt: _Target) -> np.ndarray:
    """Point-to-plane distance (mm) of points to the nearest patient sample's tangent plane."""
    _, j = tgt.tree.query(x)
    return np.abs(np.einsum("ij,ij->i", x - tgt.points[j], tgt.normals[j]))


def fit_template(
    template: dict[str, Mesh],
    patient: dict[str, Mesh],
    fov: tuple[np.ndarray, np.ndarray] | None = None,
    voxel_mm: float = 2.0,
    init: Similarity | None = None,
    settings: RegistrationSettings = DEFAULT_REGISTRATION,
) -> FitResult:
    """Fit the template's surfaces (generic frame) to the patient's (same names, LPS mm).

    A global similarity from several starting poses (a second search around the best when none
    comes close), a similarity per part, then a regularised non-rigid ICP per part (module
    docstring). A poor global fit is a warning.

    Parameters
    ----------
    template : dict of str to Mesh
        The generic model's surfaces (generic frame, mm).
    patient : dict of str to Mesh
        The patient's surfaces by the same names (LPS mm); must include ``skin``.
    fov : tuple of ((3,) ndarray, (3,) ndarray), optional
        The scan's field of view as an LPS box (lo, hi), when it cuts the head.
    voxel_mm : float, optional
        The scan's largest voxel size (mm), which sets how soft the fit may get.
    init : Similarity, optional
        A known approximate similarity (template -> patient), tried first among the starts
        (a surface scan's face-only coverage moves its centroid, which the other starts align on).
    settings : RegistrationSettings, optional
        The samplings, trims and stiffnesses of the fit.

    Returns
    -------
    FitResult
        The similarities, the fitted and the similarity-only surfaces, and the report.

    Raises
    ------
    ValueError
        The patient has no skin surface.

    Examples
    --------
    >>> from stages.model.generic import load_generic
    >>> fit = fit_template(load_generic().surfaces, surfaces, voxel_mm=1.0)  # doctest: +SKIP
    >>> fit.report["parts"]["skin"]["residual_p95_mm"]  # doctest: +SKIP
    0.62
    """
    import time

    t0 = time.perf_counter()
    targets = {k: _Target.of(patient[k], settings.target_sample_mm, fov, settings) for k in template if k in patient}
    if "skin" not in targets:
        raise ValueError("the patient has no skin surface to fit the template to")
    # 1. global similarity, several starts
    coarse = {k: m for k, m in template.items() if k in ("skin", "cranium", "maxilla", "mandible")}
    starts = _initial_guesses(template, patient)
    c = template["skin"].vertices_mm.mean(axis=0) if "skin" in template else np.zeros(3)
    if init is not None:  # and nods about it: a face-only surface leaves the nod least determined
        for a in (0.0, -4.0, 4.0, -8.0, 8.0):
            starts.insert(0, _turned(init, Rotation.from_euler("x", a, degrees=True).as_matrix(), c))

    def search(cands: list[Similarity], best: tuple | None) -> tuple:
        for g in cands:
            T, d, frac = similarity_icp(
                coarse, targets, g, iterations=8, sample_mm=settings.icp_coarse_sample_mm, settings=settings
            )
            score = d / max(frac, 1e-3)
            if best is None or score < best[0]:
                best = (score, T, d, frac)
        assert best is not None
        return best

    best = search(starts, None)
    log.info("global fit: best of %d starts scores %.2f (mean distance / matched fraction, mm)", len(starts), best[0])
    if best[0] > settings.retry_start_score:
        # no start came close (a head turned and nodded together, beyond the single-axis starts): search
        # again around the best, turned about each axis (a CT at 40 deg nod and 25 deg turn ended 11 deg
        # off, 2 mm mean distance, without this)
        around = [
            _turned(best[1], Rotation.from_euler(ax, a, degrees=True).as_matrix(), c)
            for ax, angles in (("x", (-25, 25)), ("z", (-25, 25)), ("y", (-20, 20)))
            for a in angles
        ]
        best = search(around, best)
        log.info("global fit: %d more starts around the best: %.2f", len(around), best[0])
    T, d, frac = similarity_icp(template, targets, best[1], iterations=25, settings=settings)
    report: dict[str, Any] = {
        "global": {**T.to_dict(), "mean_distance_mm": round(d, 3), "matched_fraction": round(frac, 3)}
    }
    if d > settings.poor_global_mean_mm:  # not by the matched fraction: a face scan matches 60 % of the template
        log.warning(
            "the template's global fit is poor (mean distance %.1f mm, %.0f %% of it matched): the head may be "
            "turned far from upright, cut by the field of view, or not a head; landmarks and muscles may be off",
            d, 100 * frac,
        )  # fmt: skip
    t1 = time.perf_counter()
    # 2. per part, in the patient frame
    part_sim, similar, fitted = {}, {}, {}
    per_part: dict[str, Any] = {}
    for k, m in template.items():
        if k not in targets:
            continue
        Tk, dk, fk = similarity_icp({k: m}, {k: targets[k]}, T, iterations=15, max_mm=8.0, settings=settings)
        # a part with too little overlap (cut by the field of view) keeps the global pose
        if fk < settings.min_part_overlap:
            Tk, dk = T, d
        part_sim[k] = Tk
        moved = Mesh(Tk.apply(m.vertices_mm), m.faces, name=k)
        similar[k] = moved
        v = _nonrigid(moved, targets[k], voxel_mm, settings)
        fitted[k] = Mesh(v, m.faces, name=k)
        seen = targets[k].sees(v)  # residuals where the scan has surface, not over the cut-off rest
        dist = _plane_distance(v[seen], targets[k]) if seen.any() else np.zeros(1)
        per_part[k] = {
            "similarity": Tk.to_dict(),
            "similarity_mean_distance_mm": round(float(dk), 3),
            "matched_fraction": round(float(fk), 3),
            "residual_mean_mm": round(float(np.mean(dist)), 3),
            "residual_p95_mm": round(float(np.percentile(dist, 95)), 3),
            "flipped_faces": _flipped(moved, fitted[k]),
        }
    report["parts"] = per_part
    report["stiffness_schedule"] = stiffness_schedule(voxel_mm, settings)
    report["voxel_mm"] = voxel_mm
    # timings go to the log, not the report: a stage's outputs must not depend on the clock
    log.info("fit: similarity %.1f s, parts and non-rigid %.1f s", t1 - t0, time.perf_counter() - t1)
    return FitResult(T, part_sim, fitted, similar, report)
