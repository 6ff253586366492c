"""3D cephalometry: 2D landmarks on a lateral (and PA) cephalogram -> 3D landmarks (the paper's X-ray route).

Two methods, one geometry (:mod:`stages.ceph.geometry`):

* ``paper`` — the paper's sequence. Lateral magnification correction
  (eq. 3) with each point's offset ``k`` from the mid-sagittal plane taken
  from the population (the generic model's landmark, 0 on the midline); the
  PA head rotation θ about the ear rods (eq. 4) from the ear-rod–orbitale
  line (orbitale's height on the PA against its lateral position); ``x``
  from the PA view de-magnified at the point's depth (eq. 5). Each step
  uses the previous one's estimate once.
* ``least_squares`` (default) — projective triangulation: every point's
  3D position and the PA rotation θ are the least-squares solution of all
  observations in both views at once (residuals in film millimetres), so each
  point's depth comes from the PA view instead of the population, and θ from
  every point seen in both views. Points seen in one view only keep their
  population depth through a weak prior (``prior_sigma_mm``) along their ray.

Lateral only: mid-sagittal points lie at k = 0 (exact, as far as the midline
is the mid-sagittal plane); bilateral points at the population offset. The
result says which points are single-view (lower confidence).

Points are in the cephalostat frame (x along the ear rods to the patient's
left, y posterior, z up, origin mid-ear-rods), then in the Frankfort head
frame derived from Po and Or (:func:`frankfort_frame`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import Field
from scipy.optimize import least_squares, minimize_scalar

from pipeline.data import Cephalogram, Landmark, Landmarks
from pipeline.errors import StageError
from pipeline.stage import Params, stage
from stages.ceph.geometry import CephView, rotation_x

__all__ = ["Observations", "Reconstruction", "frankfort_frame", "reconstruct"]

log = logging.getLogger("headmodel.stages.ceph")

Method = Literal["least_squares", "paper"]


@dataclass(frozen=True)
class Observations:
    """One cephalogram's geometry and its 2D landmarks (name -> (column, row) px)."""

    view: CephView
    points_px: dict[str, tuple[float, float]]


@dataclass
class Reconstruction:
    """3D landmarks in the cephalostat frame (mm) and how they were found.

    views : name -> the views the point was seen in (``lateral``, ``pa``).
    theta_deg : the PA head rotation used (None without a PA view).
    residual_px : name -> RMS reprojection residual over its views, px.
    """

    points_mm: dict[str, np.ndarray]
    views: dict[str, tuple[str, ...]]
    method: str
    theta_deg: float | None
    residual_px: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def report(self) -> dict[str, Any]:
        """The reconstruction's summary for ``report.cephalometry``.

        Returns
        -------
        dict
            ``method``, ``pa_rotation_deg`` (deg, or None), ``points``, ``two_view_points``,
            ``lateral_only`` and ``pa_only`` (names), ``reprojection_rms_px`` (px, or None) and ``notes``.
        """
        res = np.array(list(self.residual_px.values())) if self.residual_px else np.zeros(0)
        return {
            "method": self.method,
            "pa_rotation_deg": None if self.theta_deg is None else round(self.theta_deg, 3),
            "points": len(self.points_mm),
            "two_view_points": sum(len(v) == 2 for v in self.views.values()),
            "lateral_only": sorted(n for n, v in self.views.items() if v == ("lateral",)),
            "pa_only": sorted(n for n, v in self.views.items() if v == ("pa",)),
            "reprojection_rms_px": round(float(np.sqrt((res**2).mean())), 3) if len(res) else None,
            "notes": list(self.notes),
        }


def _theta_from_orbitale(lat3d: dict[str, np.ndarray], pa: Observations) -> float | None:
    """PA rotation (deg) from the orbitales: the θ that puts each lateral-estimated Or at its PA row."""
    thetas = []
    for n in ("Or_L", "Or_R"):
        if n not in lat3d or n not in pa.points_px:
            continue
        p, row = lat3d[n], pa.points_px[n][1]

        def err(t: float, p: np.ndarray = p, row: float = row) -> float:
            return float((pa.view.project(p[None], rotation_x(t))[0, 1] - row) ** 2)

        thetas.append(minimize_scalar(err, bounds=(-25.0, 25.0), method="bounded").x)
    return float(np.mean(thetas)) if thetas else None


def _paper(lat: Observations, pa: Observations | None, prior: dict[str, np.ndarray]) -> Reconstruction:
    names = sorted(set(lat.points_px) | (set(pa.points_px) if pa else set()))
    pts: dict[str, np.ndarray] = {}
    views: dict[str, tuple[str, ...]] = {}
    notes: list[str] = []
    # eq. 3: de-magnify the lateral view at the population offset k from the mid-sagittal plane
    for n in lat.points_px:
        k = float(prior[n][0]) if n in prior else 0.0
        pts[n] = lat.view.point_at_depth(np.array([lat.points_px[n]]), 0, k)[0]
        views[n] = ("lateral",)
    theta = None
    if pa is not None:
        theta = _theta_from_orbitale(pts, pa)
        if theta is None:
            theta = 0.0
            notes.append("no orbitale on both views: PA rotation θ assumed 0")
        R = rotation_x(theta)
        for n in pa.points_px:
            # depth (y in the rotated head) from the lateral estimate, else from the population
            base = pts.get(n, prior.get(n, np.zeros(3)))  # no prior: the coronal plane of the ear rods
            depth = (R @ base)[1]
            q = R.T @ pa.view.point_at_depth(np.array([pa.points_px[n]]), 1, depth)[0]
            if n in pts:  # eq. 5: x from the PA view, y and z from the lateral
                pts[n] = np.array([q[0], pts[n][1], pts[n][2]])
                views[n] = ("lateral", "pa")
            else:
                pts[n] = q
                views[n] = ("pa",)
    rec = Reconstruction(pts, views, "paper", theta, notes=notes)
    rec.residual_px = _residuals(rec, lat, pa, names)
    return rec


def _residuals(rec: Reconstruction, lat: Observations, pa: Observations | None, names: list[str]) -> dict[str, float]:
    out = {}
    for n in names:
        if n not in rec.points_mm:
            continue
        r = []
        for obs, R in ((lat, None), (pa, None if rec.theta_deg is None else rotation_x(rec.theta_deg))):
            if obs is not None and n in obs.points_px:
                r.append(obs.view.project(rec.points_mm[n][None], R)[0] - np.asarray(obs.points_px[n]))
        out[n] = float(np.sqrt(np.mean(np.square(r))))
    return out


def _least_squares(
    lat: Observations, pa: Observations | None, prior: dict[str, np.ndarray], prior_sigma_mm: float
) -> Reconstruction:
    start = _paper(lat, pa, prior)
    # this head's width against the population's, from the bilateral points both views measure:
    # lateral-only bilateral points then sit at the scaled population offset (not the raw one)
    pairs = [
        (abs(start.points_mm[n][0]), abs(prior[n][0]))
        for n, v in start.views.items()
        if len(v) == 2 and n in prior and abs(prior[n][0]) > 10.0
    ]
    width = float(np.median([a / b for a, b in pairs])) if len(pairs) >= 2 else 1.0
    if width != 1.0:
        for n, v in start.views.items():
            if v == ("lateral",) and n in prior:
                k = width * float(prior[n][0])
                start.points_mm[n] = lat.view.point_at_depth(np.array([lat.points_px[n]]), 0, k)[0]
    names = sorted(start.points_mm)
    x0 = np.concatenate([[start.theta_deg or 0.0], np.concatenate([start.points_mm[n] for n in names])])
    idx = {n: i for i, n in enumerate(names)}
    # residuals in film millimetres: the 2D landmark error is what the user's σ describes
    obs = []
    for o in (lat, pa):
        if o is None:
            continue
        ii = np.array([idx[n] for n in o.points_px if n in idx], int)
        px = np.array([o.points_px[n] for n in o.points_px if n in idx], float)
        obs.append((o, ii, px, np.asarray(o.view.pixel_mm)))
    single = np.array([len(start.views[n]) == 1 for n in names])
    anchor = x0[1:].reshape(-1, 3)

    def fun(x: np.ndarray) -> np.ndarray:
        P = x[1:].reshape(-1, 3)
        out = []
        for o, ii, px, spacing in obs:
            R = rotation_x(x[0]) if o.view.view == "pa" else None
            out.append(((o.view.project(P[ii], R) - px) * spacing).ravel())
        # single-view points: the population depth along the ray, weakly
        out.append(((P[single] - anchor[single]) / prior_sigma_mm).ravel())
        return np.concatenate(out)

    fit_theta = pa is not None and any(len(v) == 2 for v in start.views.values())
    if not fit_theta:  # nothing constrains θ: hold it
        f_full = fun

        def fun(x: np.ndarray) -> np.ndarray:  # type: ignore[no-redef]
            return f_full(np.concatenate([[x0[0]], x]))

        sol = least_squares(fun, x0[1:], method="lm")
        x = np.concatenate([[x0[0]], sol.x])
    else:
        sol = least_squares(fun, x0, method="lm")
        x = sol.x
    P = x[1:].reshape(-1, 3)
    rec = Reconstruction(
        {n: P[idx[n]] for n in names},
        dict(start.views),
        "least_squares",
        float(x[0]) if pa is not None else None,
        notes=list(start.notes) if not fit_theta else [],
    )
    rec.residual_px = _residuals(rec, lat, pa, names)
    return rec


def reconstruct(
    lateral: Observations,
    pa: Observations | None = None,
    prior_mm: dict[str, np.ndarray] | None = None,
    method: Method = "least_squares",
    prior_sigma_mm: float = 10.0,
) -> Reconstruction:
    """3D landmarks (cephalostat frame, mm) from the lateral and optional PA observations.

    Parameters
    ----------
    lateral : Observations
        The lateral view's geometry and 2D points (vocabulary names, px).
    pa : Observations, optional
        The PA view's.
    prior_mm : dict of str to (3,) ndarray, optional
        Name -> a population position (cephalostat frame, mm), e.g. the
        generic model's landmarks; gives ``k`` of eq. 3 and the depth of
        single-view points. Missing names are taken on the mid-sagittal plane.
    method : {'least_squares', 'paper'}, optional
        ``least_squares`` (joint triangulation and θ) or ``paper`` (eqs. 3-5).
    prior_sigma_mm : float, optional
        How strongly a single-view point keeps its prior depth (mm).

    Returns
    -------
    Reconstruction
        Each point (3,) mm in the cephalostat frame, the views it was seen in, the PA rotation θ (deg;
        None without a PA view) and the reprojection residuals (px).

    Raises
    ------
    ValueError
        An unknown method.

    Examples
    --------
    >>> lat = observations(cephs["lateral"])  # doctest: +SKIP
    >>> rec = reconstruct(lat, observations(cephs["pa"]), prior)  # doctest: +SKIP
    >>> rec.report()["reprojection_rms_px"]  # doctest: +SKIP
    0.61
    """
    prior = dict(prior_mm or {})
    if method == "paper":
        return _paper(lateral, pa, prior)
    if method == "least_squares":
        return _least_squares(lateral, pa, prior, prior_sigma_mm)
    raise ValueError(f"unknown cephalometry method {method!r} (least_squares or paper)")


def frankfort_frame(points_mm: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, str]:
    """The head frame from Po and Or: ``head = R @ (p - origin)``.

    Both porions and at least one orbitale: the Frankfort frame of
    :func:`stages.model.landmarks.head_frame` (a missing orbitale mirrored
    across the mid-sagittal plane). Otherwise the cephalostat frame itself
    (ear rods as the x axis, origin at the porions' mean in y and z), pitched so that the available
    porion–orbitale line is horizontal; without an orbitale, unrotated.

    Parameters
    ----------
    points_mm : dict of str to (3,) ndarray
        Landmarks in the cephalostat frame (mm).

    Returns
    -------
    R : (3, 3) float64 ndarray
        Rows: the head frame's x, y, z axes in the cephalostat frame.
    origin : (3,) float64 ndarray
        The head frame's origin (mm, cephalostat frame).
    how : str
        Which frame it is.
    """
    from stages.model.landmarks import head_frame

    p = points_mm
    if "Po_L" in p and "Po_R" in p and ("Or_L" in p or "Or_R" in p):
        mirror = np.array([-1.0, 1.0, 1.0])
        or_l = p["Or_L"] if "Or_L" in p else p["Or_R"] * mirror
        or_r = p["Or_R"] if "Or_R" in p else p["Or_L"] * mirror
        f = head_frame(p["Po_L"], p["Po_R"], or_l, or_r)
        R = np.array([f["x"], f["y"], f["z"]])
        return R, np.asarray(f["origin_mm"]), "Frankfort frame from Po_L, Po_R and the orbitale(s)"
    po = [p[n] for n in ("Po_L", "Po_R") if n in p]
    orb = [p[n] for n in ("Or_L", "Or_R") if n in p]
    origin = np.zeros(3)
    if po:
        origin = np.array([0.0, *np.mean(po, axis=0)[1:]])
    if not orb:
        return np.eye(3), origin, "cephalostat frame (no orbitale: Frankfort plane not measured)"
    d = np.mean(orb, axis=0) - origin
    pitch = np.arctan2(d[2], -d[1])  # orbitale above the ear rods: head tipped up by this angle
    return rotation_x(np.degrees(pitch)), origin, "cephalostat ear-rod axis, pitched to the porion–orbitale line"


# ------------------------------------------------------------------------------------ stage


class CephalometryParams(Params):
    """How the 3D landmarks are computed from the cephalograms."""

    method: Method = Field(
        "least_squares",
        description="least_squares: joint projective triangulation with the PA rotation θ (default, more "
        "accurate); paper: the paper's eqs. 3-5 with population depths.",
    )
    prior_sigma_mm: float = Field(
        10.0, gt=0, description="How strongly a point seen in one view keeps its population depth (mm)."
    )
    suspect_residual_px: float = Field(
        8.0, gt=0, description="A landmark whose two views disagree by more than this (px) is reported as suspect."
    )


def observations(ceph: Cephalogram) -> Observations:
    """The :class:`Observations` of a read cephalogram.

    Parameters
    ----------
    ceph : Cephalogram
        A cephalogram with its geometry and landmarks.

    Returns
    -------
    Observations
        Its :class:`~stages.ceph.geometry.CephView` and landmarks (px).

    Raises
    ------
    ValueError
        The cephalogram has no geometry or no landmarks.
    """
    if ceph.geometry is None or ceph.points is None:
        raise ValueError(f"{ceph.view} cephalogram has no geometry or landmarks")
    return Observations(CephView.from_dict(ceph.geometry), dict(ceph.points.points_px))


@stage(
    name="cephalometry",
    version="1",
    params=CephalometryParams,
    consumes={"cephalograms": "cephalograms"},
    produces=("ceph_landmarks", "report.cephalometry"),
)
def cephalometry(cephalograms: dict[str, Cephalogram], params: CephalometryParams) -> tuple[Landmarks, dict]:
    """3D landmarks (head frame, mm) from the 2D cephalogram landmarks.

    The landmarks are reconstructed in the cephalostat frame (:func:`reconstruct`, the generic
    model's landmarks as the population prior) and moved into the Frankfort head frame
    (:func:`frankfort_frame`). Points seen in both views get confidence 1, single-view points 0.6
    (their depth is the population's); landmarks whose views disagree by more than
    ``suspect_residual_px`` are reported.

    Parameters
    ----------
    cephalograms : dict of str to Cephalogram
        ``lateral`` and optionally ``pa`` (``cephalograms``).
    params : CephalometryParams
        ``method``, ``prior_sigma_mm`` (mm) and ``suspect_residual_px`` (px).

    Returns
    -------
    landmarks : Landmarks
        The 3D landmarks, head frame (mm), sorted by name; ``source`` says the views.
    report : dict
        :meth:`Reconstruction.report` with ``head_frame``, ``cephalostat_to_head`` (rotation and
        origin, mm) and ``suspect`` (name -> residual px).

    Raises
    ------
    StageError
        A PA view shares fewer than 3 landmarks with the lateral view.

    Examples
    --------
    >>> from stages.ceph.cephalometry import cephalometry
    >>> landmarks, report = cephalometry(cephs, method="paper")  # doctest: +SKIP
    >>> report["pa_rotation_deg"], landmarks["Me"].source  # doctest: +SKIP
    (1.87, 'ceph lateral+pa')
    """
    from stages.model.generic import load_generic

    g = load_generic()
    prior = {p.name: np.asarray(p.position_mm) for p in g.landmarks.points}
    lat = observations(cephalograms["lateral"])
    pa = observations(cephalograms["pa"]) if "pa" in cephalograms else None
    if pa is not None and len(set(lat.points_px) & set(pa.points_px)) < 3:
        raise StageError(
            "cephalometry",
            None,
            "fewer than 3 landmarks are marked on both the lateral and the PA cephalogram; "
            "mark the same landmarks (e.g. N, ANS, Me, Or, Go) on both",
        )
    rec = reconstruct(lat, pa, prior, method=params.method, prior_sigma_mm=params.prior_sigma_mm)
    R, origin, how = frankfort_frame(rec.points_mm)
    pts = []
    for n in sorted(rec.points_mm):
        two = len(rec.views[n]) == 2
        src = "ceph " + "+".join(rec.views[n]) + ("" if two else " (population depth)")
        pts.append(Landmark(n, tuple(float(a) for a in R @ (rec.points_mm[n] - origin)), src, 1.0 if two else 0.6))
    suspect = {n: round(r, 2) for n, r in rec.residual_px.items() if r > params.suspect_residual_px}
    if suspect:
        log.warning("landmarks whose views disagree (reprojection residual, px): %s", suspect)
    if pa is None:
        log.warning(
            "lateral cephalogram only: the bilateral bony landmarks' widths come from the population (template), "
            "which lowers the route's accuracy class"
        )
    rep = rec.report()
    rep.update(
        head_frame=how,
        cephalostat_to_head={"rotation": R.round(8).tolist(), "origin_mm": origin.round(5).tolist()},
        suspect=suspect,
    )
    log.info("cephalometry (%s): %d points, PA rotation %s deg", params.method, len(pts), rep["pa_rotation_deg"])
    return Landmarks(tuple(pts)), rep
