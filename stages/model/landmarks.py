"""The landmark vocabulary and the geometric rules that place each landmark on a surface.

One vocabulary serves every route: bony names follow cephalometry
(the 19 lateral-ceph landmarks keep their ISBI 2015 meanings), soft ones the
anthropometric conventions (N′ is written ``N'``), bilateral ones end in
``_L``/``_R`` (patient's left = +x in LPS).

Each landmark has a **rule**: a section plane through a seed point (head
frame, mm), a search box around the seed, and a criterion on the surface
contour in that plane — an extreme point along a direction (``Pog``: most
anterior point of the chin), the deepest point of a profile (``N``: deepest
point between glabella and nasal bones, the paper's profile-curvature idea), the
point farthest from a chord (``Gn``), the sharpest corner (mouth and eye
corners), the centroid of a bowl (``S``), or the nearest surface point to another
landmark. The same rules run on the phantom's exact surfaces (ground truth)
and on patient meshes (automatic landmarks), through the small
:class:`SurfaceQuery` interface; seeds come from the template or the phantom's
known deformation.

Head frame: x to the patient's left, y posterior, z superior; origin between
the porions; Frankfort horizontal (porions and orbitale) at z = 0.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

__all__ = [
    "ISBI_LATERAL",
    "LANDMARKS",
    "Rule",
    "SurfaceQuery",
    "head_frame",
    "locate_all",
]

Axis = Literal["x", "y", "z"]
_AXIS = {"x": 0, "y": 1, "z": 2}


class SurfaceQuery(Protocol):
    """What the rules need from a surface (an SDF, a mesh)."""

    def section(self, axis: Axis, offset_mm: float, lo: np.ndarray, hi: np.ndarray) -> list[np.ndarray]:
        """Contour polylines of the surface in the plane ``p[axis] = offset``, within the box.

        Parameters
        ----------
        axis : {'x', 'y', 'z'}
            The plane's normal axis.
        offset_mm : float
            The plane's position on it (mm).
        lo, hi : (3,) float ndarray
            The box's corners (mm).

        Returns
        -------
        list of (K, 3) float ndarray
            The contour pieces (mm).
        """
        ...

    def project(self, p: np.ndarray) -> np.ndarray:
        """The nearest surface point to ``p``.

        Parameters
        ----------
        p : (3,) float ndarray
            A point (mm).

        Returns
        -------
        (3,) float ndarray
            The surface point (mm).
        """
        ...


@dataclass(frozen=True)
class Rule:
    """Where and how to find one landmark (see module docstring).

    kind : ``extreme`` (max p·direction; with ``plateau_mm`` the middle of the
    near-maximal points), ``deepest`` (profile seen from ``facing``, binned
    along ``bin_axis``: the bin whose most-facing point lies deepest),
    ``chord`` (farthest from the chord between ``refs`` on the side of
    ``direction``), ``corner`` (sharpest turn of the contour), ``centre``
    (centroid of the bowl the contour forms in the box, closed by its chord),
    ``nearest`` (nearest point of ``part`` to landmark ``refs[0]``), ``ray``
    (first surface crossing from the seed along ``direction``, within the
    section plane).
    """

    name: str
    part: str
    kind: Literal["extreme", "deepest", "chord", "corner", "centre", "nearest", "ray"]
    seed: tuple[float, float, float]
    plane: Axis = "x"
    half_box: tuple[float, float, float] = (1.0, 12.0, 12.0)
    direction: tuple[float, float, float] = (0.0, -1.0, 0.0)
    facing: tuple[float, float, float] = (0.0, -1.0, 0.0)
    bin_axis: Axis = "z"
    refs: tuple[str, ...] = ()
    on_surface: bool = True
    description: str = ""
    isbi: int | None = None
    #: ``extreme`` only: the middle of the points within this (mm) of the extreme, not the extreme itself.
    #: The soft profile's "most anterior point" of a flat front (the prognathic phantom's upper lip is
    #: flat within 0.2 mm over 6 mm of height) is otherwise anywhere on it: its pick would lie 4 mm below
    #: the profile photo's. The profile tracer takes the same middle (``stages.photo.profile``).
    plateau_mm: float = 0.0


def _mirror_rule(r: Rule, **changes: object) -> list[Rule]:
    """Left (+x) and right (−x) copies of a rule given for the left side."""
    out = []
    for side, s in (("L", 1.0), ("R", -1.0)):
        seed = (s * r.seed[0], r.seed[1], r.seed[2])
        d = (s * r.direction[0], r.direction[1], r.direction[2])
        f = (s * r.facing[0], r.facing[1], r.facing[2])
        refs = tuple(x.replace("_L", f"_{side}") for x in r.refs)
        out.append(
            Rule(**{**r.__dict__, "name": f"{r.name}_{side}", "seed": seed, "direction": d, "facing": f, "refs": refs})
        )
    return out


_UP, _DOWN, _FRONT, _BACK = (0.0, 0.0, 1.0), (0.0, 0.0, -1.0), (0.0, -1.0, 0.0), (0.0, 1.0, 0.0)
#: the soft profile's extreme landmarks (G', Prn, Ls, Li, Pog'): the middle of their front within this
#: (see Rule.plateau_mm); on the normal, prognathic and retrognathic phantoms only the prognathic Ls
#: moves by more than 0.2 mm (3.5 mm, up to the middle of its flat front)
PROFILE_PLATEAU_MM = 0.25

# Seeds are positions on the generic (normal phantom) head; boxes are generous
# enough for ±10 % head size and the phantom variants once seeds are mapped.
LANDMARKS: list[Rule] = [
    # ---- cranium, mid-sagittal
    Rule(
        "G",
        "cranium",
        "extreme",
        (0, -86, 36),
        half_box=(1, 12, 10),
        description="glabella: most anterior point of the frontal bone",
    ),
    Rule(
        "N",
        "cranium",
        "deepest",
        (0, -84, 22),
        half_box=(1, 12, 9),
        description="nasion: deepest point of the frontonasal profile",
        isbi=2,
    ),
    Rule(
        "S",
        "cranium",
        "centre",
        (0, -22, 11),
        half_box=(1, 7.5, 4.5),  # the fossa between tuberculum and dorsum sellae, below their tops
        on_surface=False,
        description="sella: centre of the hypophyseal fossa (a construction point)",
        isbi=1,
    ),
    Rule(
        "Op",
        "cranium",
        "extreme",
        (0, 100, 30),
        half_box=(1, 12, 25),
        direction=_BACK,
        description="opisthocranion: most posterior point of the skull",
    ),
    # ---- cranium, bilateral
    *_mirror_rule(
        Rule(
            "Or",
            "cranium",
            "extreme",
            (33, -76, 0),
            plane="x",
            half_box=(1, 12, 8),
            direction=_UP,
            description="orbitale: lowest point of the infraorbital margin (top of the rim)",
            isbi=3,
        )
    ),
    *_mirror_rule(
        Rule(
            "Po",
            "cranium",
            "ray",
            (62, 0, -4),
            plane="y",
            half_box=(8, 1, 6),
            direction=_UP,
            description="porion: top of the external acoustic meatus (roof above the canal axis near its opening)",
            isbi=4,
        )
    ),
    *_mirror_rule(
        Rule(
            "Zy",
            "cranium",
            "extreme",
            (60, -28, -2),
            plane="z",
            half_box=(12, 20, 1),
            direction=(1, 0, 0),
            description="zygion: most lateral point of the zygomatic arch",
        )
    ),
    # ---- maxilla, mid-sagittal
    Rule(
        "ANS", "maxilla", "extreme", (0, -88, -29), half_box=(1, 8, 6), description="anterior nasal spine tip", isbi=18
    ),
    Rule(
        "PNS",
        "maxilla",
        "extreme",
        (0, -23, -37),
        half_box=(1, 10, 6),
        direction=_BACK,
        description="posterior nasal spine",
        isbi=17,
    ),
    Rule(
        "A",
        "maxilla",
        "deepest",
        (0, -82, -35),
        half_box=(1, 8, 5),
        description="subspinale: deepest point of the anterior maxilla",
        isbi=5,
    ),
    Rule(
        "Pr",
        "maxilla",
        "extreme",
        (0, -82, -46),
        half_box=(1, 8, 5),
        direction=(0, -0.5, -0.866),
        description="prosthion: anterior-inferior point of the upper alveolar crest",
    ),
    # ---- teeth
    Rule(
        "UIT",
        "teeth_upper",
        "extreme",
        (0, -78, -52),
        half_box=(1, 6, 6),
        direction=_DOWN,
        description="upper incisor tip (incisal edge, midline)",
        isbi=12,
    ),
    Rule(
        "LIT",
        "teeth_lower",
        "extreme",
        (0, -75, -52),
        half_box=(1, 6, 6),
        direction=_UP,
        description="lower incisor tip (incisal edge, midline)",
        isbi=11,
    ),
    *_mirror_rule(
        Rule(
            "U6",
            "teeth_upper",
            "extreme",
            (21.3, -50, -52),
            plane="x",
            half_box=(1, 4, 5),
            direction=_DOWN,
            description="upper first molar cusp",
        )
    ),
    *_mirror_rule(
        Rule(
            "L6",
            "teeth_lower",
            "extreme",
            (19.5, -50, -52),
            plane="x",
            half_box=(1, 4, 5),
            direction=_UP,
            description="lower first molar cusp",
        )
    ),
    # ---- mandible, mid-sagittal
    Rule(
        "Id",
        "mandible",
        "extreme",
        (0, -79, -60),
        half_box=(1, 6, 5),
        direction=(0, -0.5, 0.866),
        description="infradentale: anterior-superior point of the lower alveolar crest",
    ),
    Rule(
        "B",
        "mandible",
        "deepest",
        (0, -80, -70),
        half_box=(1, 7, 8),
        description="supramentale: deepest point of the anterior mandible",
        isbi=6,
    ),
    Rule(
        "Pog",
        "mandible",
        "extreme",
        (0, -85, -86),
        half_box=(1, 8, 8),
        description="pogonion: most anterior point of the chin",
        isbi=7,
    ),
    Rule(
        "Me",
        "mandible",
        "extreme",
        (0, -78, -98),
        half_box=(1, 12, 8),
        direction=_DOWN,
        description="menton: lowest point of the symphysis",
        isbi=8,
    ),
    Rule(
        "Gn",
        "mandible",
        "chord",
        (0, -83, -94),
        half_box=(1, 12, 12),
        direction=(0, -0.707, -0.707),
        refs=("Pog", "Me"),
        description="gnathion: point of the chin contour farthest from the Pog-Me chord",
        isbi=9,
    ),
    # ---- mandible, bilateral
    *_mirror_rule(
        Rule(
            "Go",
            "mandible",
            "extreme",
            (46, -2, -80),
            plane="x",
            half_box=(1, 12, 12),
            direction=(0, 0.707, -0.707),
            description="gonion: most posterior-inferior point of the mandibular angle",
            isbi=10,
        )
    ),
    *_mirror_rule(
        Rule(
            "Co",
            "mandible",
            "extreme",
            (50, -12, -3),
            plane="x",
            half_box=(1, 8, 6),
            direction=_UP,
            description="condylion: top of the condyle",
        )
    ),
    *_mirror_rule(
        Rule(
            "Ar",
            "mandible",
            "extreme",
            (50, -6, -18),
            plane="x",
            half_box=(1, 8, 4),
            direction=_BACK,
            description="articulare: posterior border of the condylar neck below the skull base",
            isbi=19,
        )
    ),
    *_mirror_rule(
        Rule(
            "Cor",
            "mandible",
            "extreme",
            (46, -33, -12),
            plane="x",
            half_box=(1, 8, 8),
            direction=_UP,
            description="coronoid process tip",
        )
    ),
    # ---- soft tissue, mid-sagittal
    Rule(
        "V'",
        "skin",
        "extreme",
        (0, 10, 128),
        half_box=(1, 30, 10),
        direction=_UP,
        description="vertex: highest point of the head",
    ),
    Rule(
        "G'",
        "skin",
        "extreme",
        (0, -92, 38),
        half_box=(1, 12, 12),
        plateau_mm=PROFILE_PLATEAU_MM,
        description="soft glabella: most anterior point of the forehead",
    ),
    Rule(
        "N'",
        "skin",
        "deepest",
        (0, -90, 20),
        half_box=(1, 12, 10),
        description="soft nasion: deepest point between forehead and nose",
    ),
    Rule(
        "Prn",
        "skin",
        "extreme",
        (0, -119, -14),
        half_box=(1, 12, 12),
        plateau_mm=PROFILE_PLATEAU_MM,
        description="pronasale: nose tip, most anterior point",
    ),
    Rule(
        "Sn",
        "skin",
        "deepest",
        (0, -97, -31),
        half_box=(1, 10, 6),
        description="subnasale: junction of columella and upper lip",
        isbi=15,
    ),
    Rule(
        "Ls",
        "skin",
        "extreme",
        (0, -100, -42),
        half_box=(1, 8, 5),
        plateau_mm=PROFILE_PLATEAU_MM,
        description="labrale superius: most anterior point of the upper lip",
        isbi=13,
    ),
    Rule(
        "Sto",
        "skin",
        "deepest",
        (0, -94, -48.5),
        half_box=(1, 10, 4),
        description="stomion: deepest point of the lip line",
    ),
    Rule(
        "Li",
        "skin",
        "extreme",
        (0, -99, -56),
        half_box=(1, 8, 5),
        plateau_mm=PROFILE_PLATEAU_MM,
        description="labrale inferius: most anterior point of the lower lip",
        isbi=14,
    ),
    Rule(
        "B'",
        "skin",
        "deepest",
        (0, -91, -70),
        half_box=(1, 8, 8),
        description="soft B: deepest point of the labiomental fold",
    ),
    Rule(
        "Pog'",
        "skin",
        "extreme",
        (0, -96, -87),
        half_box=(1, 8, 8),
        plateau_mm=PROFILE_PLATEAU_MM,
        description="soft pogonion: most anterior point of the soft chin",
        isbi=16,
    ),
    Rule(
        "Me'",
        "skin",
        "extreme",
        (0, -80, -106),
        half_box=(1, 14, 8),
        direction=_DOWN,
        description="soft menton: lowest point of the soft chin",
    ),
    Rule(
        "Gn'",
        "skin",
        "chord",
        (0, -92, -100),
        half_box=(1, 14, 14),
        direction=(0, -0.707, -0.707),
        refs=("Pog'", "Me'"),
        description="soft gnathion",
    ),
    # ---- soft tissue, bilateral
    *_mirror_rule(
        Rule(
            "Ch",
            "skin",
            "corner",
            (22, -92, -48.5),
            plane="z",
            half_box=(8, 8, 1),
            description="cheilion: mouth corner",
        )
    ),
    *_mirror_rule(
        Rule(
            "En",
            "skin",
            "corner",
            (19, -78, 16),
            plane="z",
            half_box=(5, 8, 1),
            description="endocanthion: inner eye corner",
        )
    ),
    *_mirror_rule(
        Rule(
            "Ex",
            "skin",
            "corner",
            (47, -70, 16),
            plane="z",
            half_box=(6, 9, 1),
            description="exocanthion: outer eye corner",
        )
    ),
    *_mirror_rule(
        Rule(
            "Al",
            "skin",
            "extreme",
            (20, -100, -21),
            plane="z",
            half_box=(8, 10, 1),
            direction=(1, 0, 0),
            description="alare: most lateral point of the ala",
        )
    ),
    *_mirror_rule(
        Rule(
            "Go'",
            "skin",
            "nearest",
            (50, 8, -88),
            refs=("Go_L",),
            description="soft gonion: skin point nearest to gonion",
        )
    ),
]

ISBI_LATERAL = {r.isbi: r.name for r in LANDMARKS if r.isbi is not None}

RULES: dict[str, Rule] = {r.name: r for r in LANDMARKS}


def _points(polys: Sequence[np.ndarray]) -> np.ndarray:
    return np.vstack(polys) if polys else np.zeros((0, 3))


def _in_box(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.all((p >= lo) & (p <= hi), axis=1)


@dataclass
class LocateResult:
    """Where a rule placed its landmark: the position (mm; NaN when not found), whether it was found, and why not."""

    position_mm: np.ndarray
    ok: bool
    why: str = ""


@dataclass
class _Ctx:
    queries: dict[str, SurfaceQuery]
    seeds: Callable[[Rule], np.ndarray]
    box_scale: np.ndarray = field(default_factory=lambda: np.ones(3))
    found: dict[str, np.ndarray] = field(default_factory=dict)


def _contours(rule: Rule, ctx: _Ctx) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
    seed = ctx.seeds(rule)
    hb = np.asarray(rule.half_box, float) * ctx.box_scale
    lo, hi = seed - hb, seed + hb
    ax = _AXIS[rule.plane]
    polys = ctx.queries[rule.part].section(rule.plane, float(seed[ax]), lo, hi)
    return polys, lo, hi, seed


def _locate(rule: Rule, ctx: _Ctx) -> LocateResult:
    q = ctx.queries.get(rule.part)
    if q is None:
        return LocateResult(np.full(3, np.nan), False, f"no {rule.part} surface")
    if rule.kind == "nearest":
        ref = ctx.found.get(rule.refs[0])
        if ref is None or not np.isfinite(ref).all():
            return LocateResult(np.full(3, np.nan), False, f"needs {rule.refs[0]}")
        return LocateResult(q.project(ref), True)
    polys, lo, hi, seed = _contours(rule, ctx)
    pts = _points(polys)
    inside = _in_box(pts, lo, hi) if len(pts) else np.zeros(0, bool)
    if not inside.any():
        return LocateResult(np.full(3, np.nan), False, "the surface does not pass through the search box")
    p = pts[inside]
    d = np.asarray(rule.direction, float)
    if rule.kind == "extreme":
        s_d = p @ d
        if rule.plateau_mm > 0:
            top = p[s_d >= s_d.max() - rule.plateau_mm]
            best = top[np.argmin(np.linalg.norm(top - top.mean(axis=0), axis=1))]
        else:
            best = p[np.argmax(s_d)]
    elif rule.kind == "deepest":
        front = _profile(polys, np.asarray(rule.facing, float), _AXIS[rule.bin_axis], lo, hi)
        if len(front) < 3:
            return LocateResult(np.full(3, np.nan), False, "no profile in the search box")
        f = np.asarray(rule.facing, float)
        depth = front @ f
        i = int(np.argmin(depth))
        if i in (0, len(front) - 1):
            # the profile is deepest at the box edge: no concavity here
            return LocateResult(np.full(3, np.nan), False, "no concavity in the search box")
        best = front[i]
    elif rule.kind == "ray":
        best = _ray_in_plane(polys, seed, d, _AXIS[rule.plane])
        if best is None:
            return LocateResult(np.full(3, np.nan), False, "the ray meets no surface in the box")
    elif rule.kind == "chord":
        a, c = (ctx.found.get(r) for r in rule.refs)
        if a is None or c is None or not (np.isfinite(a).all() and np.isfinite(c).all()):
            return LocateResult(np.full(3, np.nan), False, f"needs {', '.join(rule.refs)}")
        u = (c - a) / np.linalg.norm(c - a)
        t = (p - a) @ u
        between = (t > 0) & (t < np.linalg.norm(c - a))
        rel = p - a - np.outer(t, u)
        out = rel @ d > 0
        cand = between & out
        if not cand.any():
            return LocateResult(np.full(3, np.nan), False, "no contour between the chord ends")
        dist = np.linalg.norm(rel, axis=1)
        best = p[cand][np.argmax(dist[cand])]
    elif rule.kind == "corner":
        best = _sharpest(polys, lo, hi)
        if best is None:
            return LocateResult(np.full(3, np.nan), False, "no corner in the search box")
    elif rule.kind == "centre":
        best = _bowl_centroid(polys, lo, hi, _AXIS[rule.plane])
        if best is None:
            return LocateResult(np.full(3, np.nan), False, "no fossa contour in the search box")
    else:  # pragma: no cover - guarded by Literal
        raise ValueError(rule.kind)
    if rule.on_surface:
        best = q.project(best)
    return LocateResult(np.asarray(best, float), True)


def _segments(polys: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    a = [p[:-1] for p in polys if len(p) > 1]
    b = [p[1:] for p in polys if len(p) > 1]
    if not a:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.vstack(a), np.vstack(b)


def _profile(
    polys: Sequence[np.ndarray], facing: np.ndarray, axis: int, lo: np.ndarray, hi: np.ndarray, step: float = 0.05
) -> np.ndarray:
    """The profile seen from ``facing``: for lines at ``p[axis] = v`` (every ``step`` mm across the
    box), the crossing with the contour that lies furthest along ``facing``; ordered along ``axis``."""
    a, b = _segments(polys)
    if not len(a):
        return np.zeros((0, 3))
    vs = np.arange(lo[axis] + step, hi[axis] - step / 2, step)
    va, vb = a[:, axis], b[:, axis]
    out = []
    for v in vs:
        m = (np.minimum(va, vb) <= v) & (np.maximum(va, vb) > v)
        if not m.any():
            continue
        t = (v - va[m]) / (vb[m] - va[m])
        x = a[m] + t[:, None] * (b[m] - a[m])
        x = x[np.all((x >= lo - 1e-9) & (x <= hi + 1e-9), axis=1)]
        if len(x):
            out.append(x[np.argmax(x @ facing)])
    return np.array(out) if out else np.zeros((0, 3))


def _ray_in_plane(
    polys: Sequence[np.ndarray], origin: np.ndarray, direction: np.ndarray, axis: int
) -> np.ndarray | None:
    """First crossing of the contour by the ray origin + t·direction (t > 0), in the section plane ``axis``."""
    a, b = _segments(polys)
    if not len(a):
        return None
    uv = [i for i in range(3) if i != axis]
    o, d = origin[uv], direction[uv] / np.linalg.norm(direction[uv])
    A, E = a[:, uv] - o, (b - a)[:, uv]

    def cross(p: np.ndarray, q: np.ndarray) -> np.ndarray:
        return p[..., 0] * q[..., 1] - p[..., 1] * q[..., 0]

    den = cross(np.broadcast_to(d, E.shape), E)
    ok = np.abs(den) > 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        t = cross(A, E) / den
        s = cross(A, np.broadcast_to(d, A.shape)) / den
    hit = ok & (t > 0) & (s >= 0) & (s <= 1)
    if not hit.any():
        return None
    i = np.nonzero(hit)[0][np.argmin(t[hit])]
    return a[i] + s[i] * (b[i] - a[i])


def _sharpest(polys: Sequence[np.ndarray], lo: np.ndarray, hi: np.ndarray, arc_mm: float = 1.0) -> np.ndarray | None:
    """The contour point with the largest turning angle over ±``arc_mm`` of arc length."""
    best, best_turn = None, -1.0
    for poly in polys:
        if len(poly) < 5:
            continue
        seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
        s = np.r_[0.0, np.cumsum(seg)]
        for i in np.nonzero(_in_box(poly, lo, hi))[0]:
            j0 = np.searchsorted(s, s[i] - arc_mm)
            j1 = np.searchsorted(s, s[i] + arc_mm)
            if j0 >= i or j1 <= i or j1 >= len(poly):
                continue
            a = poly[i] - poly[j0]
            b = poly[min(j1, len(poly) - 1)] - poly[i]
            na, nb = np.linalg.norm(a), np.linalg.norm(b)
            if na == 0 or nb == 0:
                continue
            turn = float(np.arccos(np.clip(a @ b / (na * nb), -1, 1)))
            if turn > best_turn:
                best, best_turn = poly[i], turn
    return best


def _bowl_centroid(polys: Sequence[np.ndarray], lo: np.ndarray, hi: np.ndarray, plane_axis: int) -> np.ndarray | None:
    """Centroid of the area between a bowl-shaped contour and the chord across its ends.

    The longest run of contour inside the box is closed by the straight line
    between its ends and the centroid of that polygon is returned (shoelace
    formula). Straight contour beside the bowl lies on the chord and adds no
    area, so the result does not depend on how far the box reaches past the
    rim — unlike a circle fit, which an elliptic bowl and the roof around it
    pull about by millimetres.
    """
    axes = [a for a in range(3) if a != plane_axis]
    best, best_len = None, 0
    for poly in polys:
        inside = _in_box(poly, lo, hi)
        edges = np.flatnonzero(np.diff(np.r_[0, inside.astype(np.int8), 0]))
        for s0, e0 in zip(edges[::2], edges[1::2], strict=True):
            if e0 - s0 > best_len:
                best, best_len = poly[s0:e0], e0 - s0
    if best is None or best_len < 5:
        return None
    u, v = best[:, axes[0]], best[:, axes[1]]
    u2, v2 = np.roll(u, -1), np.roll(v, -1)  # the last point joins the first: the chord
    cross = u * v2 - u2 * v
    area = cross.sum() / 2
    if abs(area) < 1e-6:
        return None
    c = np.empty(3)
    c[axes[0]] = ((u + u2) * cross).sum() / (6 * area)
    c[axes[1]] = ((v + v2) * cross).sum() / (6 * area)
    c[plane_axis] = best[:, plane_axis].mean()
    return c


def locate_all(
    queries: dict[str, SurfaceQuery],
    seeds: Callable[[Rule], np.ndarray],
    names: Sequence[str] | None = None,
    box_scale: Sequence[float] | float = 1.0,
) -> dict[str, LocateResult]:
    """Place landmarks (all, or ``names``) on the given part surfaces.

    Rules that refer to other landmarks run after them (the table is ordered so); with ``names``,
    the landmarks they refer to run too.
    ``box_scale`` (per axis x, y, z) scales the search boxes with the head, as
    the seeds are: the boxes are sized for the generic head, and a rule whose
    box reaches a different part of a larger head's contour is a different
    rule (a 10 % larger head with the generic boxes moves the sella ~1 mm).

    Parameters
    ----------
    queries : dict of str to SurfaceQuery
        Part name (``skin``, ``cranium``, ...) -> its surface (a :class:`~stages.mesh.query.MeshQuery`
        or the phantom's exact SDF); a rule whose part is missing is not found.
    seeds : callable (Rule) -> (3,) ndarray
        Each rule's seed point in the surfaces' frame (mm).
    names : sequence of str, optional
        The landmarks wanted; default all of :data:`LANDMARKS`.
    box_scale : float or sequence of 3 float, optional
        Search-box scale per axis (x, y, z).

    Returns
    -------
    dict of str to LocateResult
        Landmark name -> its result, in the table's order.

    Examples
    --------
    >>> from stages.mesh.query import MeshQuery
    >>> found = locate_all({k: MeshQuery(m) for k, m in surfaces.items()},
    ...                    lambda r: np.asarray(r.seed, float))  # doctest: +SKIP
    >>> found["Pog"].ok, found["Pog"].position_mm  # doctest: +SKIP
    (True, array([  0.2, -96.1, -71.8]))
    """
    ctx = _Ctx(queries, seeds, np.broadcast_to(np.asarray(box_scale, float), (3,)).copy())
    out: dict[str, LocateResult] = {}
    for rule in LANDMARKS:
        if names is not None and rule.name not in names and not any(rule.name in RULES[n].refs for n in names):
            continue
        res = _locate(rule, ctx)
        out[rule.name] = res
        if res.ok:
            ctx.found[rule.name] = res.position_mm
    if names is not None:
        out = {k: v for k, v in out.items() if k in names}
    return out


def head_frame(po_l: np.ndarray, po_r: np.ndarray, or_l: np.ndarray, or_r: np.ndarray) -> dict[str, list[float]]:
    """The Frankfort head frame from porions and orbitales (LPS mm).

    Origin: mid-porion; x: from right to left porion; z: normal of the plane
    through the porions and the mid-orbitale, upward; y = z × x (posterior).

    Parameters
    ----------
    po_l, po_r : (3,) float ndarray
        Left and right porion (mm).
    or_l, or_r : (3,) float ndarray
        Left and right orbitale (mm).

    Returns
    -------
    dict of str to list of float
        ``origin_mm`` (3,) and the unit axes ``x``, ``y``, ``z`` (3,) in the points' frame.

    Examples
    --------
    >>> f = head_frame(np.array([70.0, 0, 0]), np.array([-70.0, 0, 0]), np.array([35.0, -80, 0]),
    ...                np.array([-35.0, -80, 0]))
    >>> np.array([f["x"], f["y"], f["z"]]) + 0.0
    array([[1., 0., 0.],
           [0., 1., 0.],
           [0., 0., 1.]])
    """
    origin = (po_l + po_r) / 2
    x = po_l - po_r
    x /= np.linalg.norm(x)
    orb = (or_l + or_r) / 2 - origin
    z = np.cross(orb, x)  # orbitale is anterior (-y): (-y) x (+x) = +z
    z /= np.linalg.norm(z)
    y = np.cross(z, x)
    return {"origin_mm": origin.tolist(), "x": x.tolist(), "y": y.tolist(), "z": z.tolist()}
