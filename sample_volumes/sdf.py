"""Signed distance functions (SDFs) for building the phantom from smooth solids.

Convention: ``d < 0`` inside, ``d > 0`` outside, in millimetres; points are
``(N, 3)`` float64 arrays ``(x, y, z)`` in the head frame (LPS mm).

Every node knows its bounding box, and composite nodes evaluate a child only
on the points inside the child's (padded) box; elsewhere they use the distance
to the box, which is a valid lower bound of the distance and has the right
sign. This keeps evaluation on a 512 × 512 × 300 grid affordable with dozens
of primitives.

Formulas for ellipsoids, round cones and quads follow Inigo Quilez's
well-known SDF notes (iquilezles.org/articles/distfunctions); the ellipsoid
is his "improved" bound, exact on the surface and smooth near it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "SDF",
    "Ellipsoid",
    "Intersection",
    "Offset",
    "Ribbon",
    "RoundCone",
    "Subtraction",
    "Transformed",
    "Union",
    "gradient",
    "project_to_surface",
    "rotation_matrix",
]

FAR = 1e6


def _box_distance(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Distance from points to an axis-aligned box (0 inside)."""
    q = np.maximum(lo - p, 0.0) + np.maximum(p - hi, 0.0)
    return np.sqrt(np.einsum("ij,ij->i", q, q))


def _inside_box(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    return (x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1]) & (z >= lo[2]) & (z <= hi[2])


def smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum with blend radius ``k`` mm (k = 0: hard min)."""
    if k <= 0:
        return np.minimum(a, b)
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b * (1 - h) + a * h - k * h * (1 - h)


def smax(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    return -smin(-a, -b, k)


class SDF:
    """Base node: subclasses implement :meth:`_eval` and set ``lo``/``hi`` (bounding box)."""

    lo: np.ndarray
    hi: np.ndarray

    def _eval(self, p: np.ndarray, pad: float = 0.0) -> np.ndarray:
        """Signed distance, exact where it is below ``pad`` and a lower bound elsewhere."""
        raise NotImplementedError

    def __call__(self, p: np.ndarray) -> np.ndarray:
        """Signed distance at ``p`` (N, 3); the result is (N,)."""
        p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
        return self.eval_bounded(p)

    def eval_bounded(self, p: np.ndarray, pad: float = 0.0) -> np.ndarray:
        """Evaluate inside the box padded by ``pad``; outside return the box distance.

        The box distance is a lower bound of the true distance, so callers that
        need exact values within some distance ``r`` of the surface (smooth
        blends over ``k``, offsets by ``t``) pass ``pad = r`` and it propagates
        down the tree, growing by each blend radius and offset on the way.
        """
        lo, hi = self.lo - pad, self.hi + pad
        inside = _inside_box(p, lo, hi)
        if inside.all():
            return self._eval(p, pad)
        out = np.empty(len(p))
        outside = ~inside
        # outside the (unpadded) box is outside the shape: the box distance is a lower bound
        out[outside] = np.maximum(_box_distance(p[outside], self.lo, self.hi), 1e-3)
        if inside.any():
            out[inside] = self._eval(p[inside], pad)
        return out


# ------------------------------------------------------------------ primitives


class Ellipsoid(SDF):
    """Axis-aligned ellipsoid (use :class:`Transformed` to rotate)."""

    def __init__(self, center: Sequence[float], radii: Sequence[float]):
        self.c = np.asarray(center, float)
        self.r = np.asarray(radii, float)
        self.lo, self.hi = self.c - self.r, self.c + self.r

    def _eval(self, p: np.ndarray, pad: float = 0.0) -> np.ndarray:
        q = p - self.c
        k0 = np.linalg.norm(q / self.r, axis=1)
        k1 = np.linalg.norm(q / (self.r * self.r), axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            d = k0 * (k0 - 1.0) / k1
        d[k1 == 0] = -self.r.min()
        return d


class RoundCone(SDF):
    """A capsule whose radius changes linearly from ``ra`` at ``a`` to ``rb`` at ``b``."""

    def __init__(self, a: Sequence[float], b: Sequence[float], ra: float, rb: float | None = None):
        self.a = np.asarray(a, float)
        self.b = np.asarray(b, float)
        self.ra = float(ra)
        self.rb = float(ra if rb is None else rb)
        r = max(self.ra, self.rb)
        self.lo = np.minimum(self.a, self.b) - r
        self.hi = np.maximum(self.a, self.b) + r

    def _eval(self, p: np.ndarray, pad: float = 0.0) -> np.ndarray:
        # exact for ra == rb; for tapered cones, the distance to the segment minus
        # the interpolated radius (smooth, slightly conservative on steep tapers)
        ba = self.b - self.a
        pa = p - self.a
        t = np.clip(pa @ ba / (ba @ ba), 0.0, 1.0)
        dist = np.linalg.norm(pa - t[:, None] * ba, axis=1)
        return dist - (self.ra + (self.rb - self.ra) * t)


class Ribbon(SDF):
    """A thick strip through a polyline pair: quads (top_i, top_i+1, bot_i+1, bot_i) inflated by ``radius``.

    Used for plate-like bones (mandibular body, rami): ``top`` and ``bottom``
    are (K, 3) points of the upper and lower edge.
    """

    def __init__(self, top: np.ndarray, bottom: np.ndarray, radius: float):
        self.top = np.asarray(top, float)
        self.bot = np.asarray(bottom, float)
        self.radius = float(radius)
        allp = np.vstack([self.top, self.bot])
        self.lo = allp.min(0) - radius
        self.hi = allp.max(0) + radius
        quads = []
        for i in range(len(self.top) - 1):
            a, b, c, d = self.top[i], self.top[i + 1], self.bot[i + 1], self.bot[i]
            # split each quad into two triangles (quads from curved edges are not planar)
            quads.append((a, b, c))
            quads.append((a, c, d))
        self.tris = np.array(quads)

    def _eval(self, p: np.ndarray, pad: float = 0.0) -> np.ndarray:
        d = np.full(len(p), FAR)
        for a, b, c in self.tris:
            d = np.minimum(d, _tri_distance(p, a, b, c))
        return d - self.radius


def _tri_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Unsigned distance from points to a triangle (Quilez's udTriangle)."""
    ba, pa = b - a, p - a
    cb, pb = c - b, p - b
    ac, pc = a - c, p - c
    nor = np.cross(ba, ac)

    def dot(u: np.ndarray, v: np.ndarray) -> np.ndarray:
        return np.einsum("ij,j->i", u, v) if u.ndim == 2 else float(u @ v)

    s = np.sign(dot(pa, np.cross(ba, nor))) + np.sign(dot(pb, np.cross(cb, nor))) + np.sign(dot(pc, np.cross(ac, nor)))

    def seg(pp: np.ndarray, e: np.ndarray) -> np.ndarray:
        t = np.clip(dot(pp, e) / (e @ e), 0.0, 1.0)
        q = t[:, None] * e - pp
        return np.einsum("ij,ij->i", q, q)

    edge = np.minimum(np.minimum(seg(pa, ba), seg(pb, cb)), seg(pc, ac))
    plane = dot(pa, nor) ** 2 / (nor @ nor)
    return np.sqrt(np.where(s < 2.0, edge, plane))


# ------------------------------------------------------------------ operators


class Transformed(SDF):
    """A child rotated by ``R`` about ``center`` and then moved by ``shift`` (rigid)."""

    def __init__(
        self,
        child: SDF,
        R: np.ndarray | None = None,
        center: Sequence[float] = (0, 0, 0),
        shift: Sequence[float] = (0, 0, 0),
    ):
        self.child = child
        self.R = np.eye(3) if R is None else np.asarray(R, float)
        self.center = np.asarray(center, float)
        self.shift = np.asarray(shift, float)
        corners = np.array(
            [
                [x, y, z]
                for x in (child.lo[0], child.hi[0])
                for y in (child.lo[1], child.hi[1])
                for z in (child.lo[2], child.hi[2])
            ]
        )
        world = (corners - self.center) @ self.R.T + self.center + self.shift
        self.lo, self.hi = world.min(0), world.max(0)

    def to_local(self, p: np.ndarray) -> np.ndarray:
        return (p - self.center - self.shift) @ self.R + self.center

    def _eval(self, p: np.ndarray, pad: float = 0.0) -> np.ndarray:
        return self.child.eval_bounded(self.to_local(p), pad)


class Union(SDF):
    """Union of children; ``k`` > 0 blends them smoothly over ``k`` mm."""

    def __init__(self, children: Sequence[SDF], k: float = 0.0):
        self.children = list(children)
        self.k = float(k)
        # a smooth blend bulges up to k/4 beyond the plain union
        self.lo = np.min([c.lo for c in self.children], axis=0) - self.k / 4
        self.hi = np.max([c.hi for c in self.children], axis=0) + self.k / 4

    def _eval(self, p: np.ndarray, pad: float = 0.0) -> np.ndarray:
        r = pad + self.k
        d = self.children[0].eval_bounded(p, r)
        for c in self.children[1:]:
            d = smin(d, c.eval_bounded(p, r), self.k)
        return d


class Intersection(SDF):
    def __init__(self, a: SDF, b: SDF, k: float = 0.0):
        self.a, self.b, self.k = a, b, float(k)
        self.lo = np.maximum(a.lo, b.lo)
        self.hi = np.minimum(a.hi, b.hi)

    def _eval(self, p: np.ndarray, pad: float = 0.0) -> np.ndarray:
        r = pad + self.k
        return smax(self.a.eval_bounded(p, r), self.b.eval_bounded(p, r), self.k)


class Subtraction(SDF):
    """``a`` with ``b`` carved out (smoothly over ``k`` mm)."""

    def __init__(self, a: SDF, b: SDF, k: float = 0.0):
        self.a, self.b, self.k = a, b, float(k)
        self.lo, self.hi = a.lo, a.hi

    def _eval(self, p: np.ndarray, pad: float = 0.0) -> np.ndarray:
        r = pad + self.k
        return smax(self.a.eval_bounded(p, r), -self.b.eval_bounded(p, r), self.k)


class Offset(SDF):
    """Grow a child outward by a thickness that may vary in space: ``d - t(p)``.

    ``thickness`` is a callable (N, 3) -> (N,) in mm, with ``max_thickness`` its upper bound.
    """

    def __init__(
        self, child: SDF, thickness: Callable[[np.ndarray], np.ndarray] | float, max_thickness: float | None = None
    ):
        self.child = child
        self.thickness = thickness
        tmax = float(thickness) if not callable(thickness) else float(max_thickness or 0.0)
        self.tmax = tmax
        self.lo, self.hi = child.lo - tmax, child.hi + tmax

    def _eval(self, p: np.ndarray, pad: float = 0.0) -> np.ndarray:
        t = self.thickness(p) if callable(self.thickness) else self.thickness
        return self.child.eval_bounded(p, pad + self.tmax) - t


class Shell(SDF):
    """A shell of thickness ``t`` mm inside the surface of a child (outer surface kept)."""

    def __init__(self, child: SDF, t: float):
        self.child, self.t = child, float(t)
        self.lo, self.hi = child.lo, child.hi

    def _eval(self, p: np.ndarray, pad: float = 0.0) -> np.ndarray:
        d = self.child._eval(p, pad + self.t)
        return np.maximum(d, -(d + self.t))


class HalfSpace(SDF):
    """Points with ``n . p <= offset`` (n normalised), clipped to a large box."""

    def __init__(self, normal: Sequence[float], offset: float, extent: float = 400.0):
        n = np.asarray(normal, float)
        self.n = n / np.linalg.norm(n)
        self.offset = float(offset)
        self.lo, self.hi = np.full(3, -extent), np.full(3, extent)

    def _eval(self, p: np.ndarray, pad: float = 0.0) -> np.ndarray:
        return p @ self.n - self.offset


# ------------------------------------------------------------------- helpers


def rotation_matrix(axis: Sequence[float], angle_deg: float) -> np.ndarray:
    """Right-handed rotation about ``axis`` by ``angle_deg`` (Rodrigues)."""
    a = np.asarray(axis, float)
    a = a / np.linalg.norm(a)
    th = np.radians(angle_deg)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def gradient(sdf: SDF, p: np.ndarray, h: float = 1e-3) -> np.ndarray:
    """Central-difference gradient (N, 3) of an SDF."""
    p = np.asarray(p, float).reshape(-1, 3)
    g = np.empty_like(p)
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        g[:, i] = (sdf(p + e) - sdf(p - e)) / (2 * h)
    return g


def project_to_surface(sdf: SDF, p: np.ndarray, iterations: int = 30, tol: float = 1e-6) -> np.ndarray:
    """Move points onto the zero level set by Newton steps along the gradient."""
    q = np.array(p, float).reshape(-1, 3)
    for _ in range(iterations):
        d = sdf(q)
        if np.abs(d).max() < tol:
            break
        g = gradient(sdf, q)
        gg = np.einsum("ij,ij->i", g, g)
        q = q - (d / np.maximum(gg, 1e-12))[:, None] * g
    return q


@dataclass(frozen=True)
class Grid:
    """A regular grid in the head frame: ``origin_mm`` is voxel (0, 0, 0)'s centre, axes along x, y, z."""

    origin_mm: tuple[float, float, float]
    spacing_mm: tuple[float, float, float]
    size_xyz: tuple[int, int, int]

    def points(self, z_index: int | slice = slice(None)) -> np.ndarray:
        """Voxel centres (N, 3) of the given z slab, in (z, y, x) raster order."""
        nx, ny, nz = self.size_xyz
        zs = np.arange(nz)[z_index]
        zs = np.atleast_1d(zs)
        z = self.origin_mm[2] + zs * self.spacing_mm[2]
        y = self.origin_mm[1] + np.arange(ny) * self.spacing_mm[1]
        x = self.origin_mm[0] + np.arange(nx) * self.spacing_mm[0]
        zz, yy, xx = np.meshgrid(z, y, x, indexing="ij")
        return np.stack([xx.ravel(), yy.ravel(), zz.ravel()], axis=1)


def ray_hit(
    sdf: SDF, origins: np.ndarray, directions: np.ndarray, max_mm: float = 100.0, step_mm: float = 0.1
) -> np.ndarray:
    """First sign change of the SDF along each ray (N, 3), by fixed steps then bisection; NaN rows if none.

    Fixed steps (not sphere tracing) because blended SDFs are not exact
    distances inside; ``step_mm`` bounds the thinnest feature a ray may skip.
    """
    o = np.asarray(origins, float).reshape(-1, 3)
    d = np.asarray(directions, float).reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    n = len(o)
    out = np.full((n, 3), np.nan)
    t = np.arange(0.0, max_mm + step_mm, step_mm)
    a, b, va = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    for i in range(n):  # the march, one ray at a time (its samples are one batch)
        v = sdf(o[i] + t[:, None] * d[i])
        s = np.sign(v)
        ch = np.nonzero(s[1:] != s[:-1])[0]
        if len(ch):
            a[i], b[i], va[i] = t[ch[0]], t[ch[0] + 1], v[ch[0]]
    hit = np.flatnonzero(np.isfinite(a))
    if not len(hit):
        return out
    a, b, va, oh, dh = a[hit], b[hit], va[hit], o[hit], d[hit]
    for _ in range(40):  # bisection, every ray together (one SDF call per step, not per ray and step)
        m = 0.5 * (a + b)
        vm = sdf(oh + m[:, None] * dh)
        same = np.sign(vm) == np.sign(va)
        a, va, b = np.where(same, m, a), np.where(same, vm, va), np.where(same, b, m)
    out[hit] = oh + (0.5 * (a + b))[:, None] * dh
    return out
