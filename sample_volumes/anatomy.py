"""The anatomy of the synthetic head phantom, as signed distance functions.

Frame: the **head frame** in LPS millimetres — x to the patient's left, y
posterior, z superior — with the origin half-way between the porions and the
Frankfort horizontal (porions, orbitale) at z = 0. The face looks toward −y.

Dimensions are those of an average adult (head length ≈ 195 mm, breadth
≈ 150 mm, nasion–menton ≈ 125 mm) and soft-tissue depths follow published
facial tissue-depth tables for adults (e.g. nasion ≈ 6 mm, soft pogonion
≈ 11 mm, mid-cheek ≈ 20 mm; Stephan & Simpson 2008; De Greef et al. 2006).
They are plausible, not a particular person.

Every part is its own solid: cranium (vault shell with diploe, orbits,
nasal aperture, zygomatic arches, mastoids, glenoid fossae, foramen
magnum), maxilla (with alveolar ridge, palate and maxillary sinuses), upper
and lower tooth crowns, mandible (condyles in the fossae with a joint gap,
coronoid processes, rami, gonial angles, body, chin), air cavities, and the
skin, built as an offset of the bones by a smooth soft-tissue depth field plus
nose, lips, eyes and neck.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from sample_volumes.sdf import (
    SDF,
    Ellipsoid,
    HalfSpace,
    Intersection,
    Offset,
    Ribbon,
    RoundCone,
    Shell,
    Subtraction,
    Union,
)

__all__ = ["Anatomy", "AnatomyShape", "build_anatomy"]


@dataclass(frozen=True)
class AnatomyShape:
    """Shape parameters of the anatomy (sizes in mm, factors unitless)."""

    scale: float = 1.0
    width: float = 1.0
    height: float = 1.0
    depth: float = 1.0
    prognathism_mm: float = 0.0
    asymmetry_mm: float = 0.0
    soft_tissue_scale: float = 1.0
    joint_gap_mm: float = 2.0
    cortical_mm: float = 1.8
    teeth: bool = True  # False: an edentulous head (no crowns, no sockets; the jaws where they were)
    #: without teeth, the alveolar ridges' loss of height (the mandible's; the maxilla's 0.6 of it:
    #: the mandible resorbs faster, Tallgren 1972), mm; 0: the ridges stand where the sockets were
    ridge_resorption_mm: float = 0.0


class Warped(SDF):
    """A child seen through a smooth space warp ``p -> p + u(p)`` (small displacements)."""

    def __init__(self, child: SDF, warp: Callable[[np.ndarray], np.ndarray], pad: float):
        self.child, self.warp = child, warp
        self.lo, self.hi = child.lo - pad, child.hi + pad

    def _eval(self, p: np.ndarray, pad: float = 0.0) -> np.ndarray:
        return self.child.eval_bounded(p - self.warp(p), pad)


class Scaled(SDF):
    """A child scaled by factors ``f`` (x, y, z) about the origin; distances scaled by min(f)."""

    def __init__(self, child: SDF, f: np.ndarray):
        self.child, self.f = child, np.asarray(f, float)
        self.lo, self.hi = child.lo * self.f, child.hi * self.f

    def _eval(self, p: np.ndarray, pad: float = 0.0) -> np.ndarray:
        return self.child.eval_bounded(p / self.f, pad / float(self.f.min())) * float(self.f.min())


def _mirror(x: float, *rest: float) -> list[tuple[float, ...]]:
    return [(x, *rest), (-x, *rest)]


def _arch(x_half: float, y_front: float, y_back: float, z: float, n: int = 13) -> np.ndarray:
    """Points (n, 3) of a parabolic dental/mandibular arch from right (−x) to left (+x)."""
    x = np.linspace(-x_half, x_half, n)
    a = (y_back - y_front) / x_half**2
    return np.stack([x, y_front + a * x**2, np.full(n, z)], axis=1)


@dataclass
class Anatomy:
    """The phantom's parts as SDFs in the head frame, plus named construction points."""

    parts: dict[str, SDF]
    points: dict[str, np.ndarray]
    shape: AnatomyShape
    features: dict[str, SDF] = field(default_factory=dict)  # sub-shapes of the skin (lips, nose, slits)
    # results derived from the parts once (truth landmarks, exact surfaces), by key: see derive()
    derived: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    def sdf(self, part: str) -> SDF:
        return self.parts[part]

    def derive(self, key: str, make: Callable[[], Any]) -> Any:
        """``make()``, computed once per anatomy and key (shared by every caller: treat as read-only)."""
        if key not in self.derived:
            self.derived[key] = make()
        return self.derived[key]


def _mandible_warp(shape: AnatomyShape) -> Callable[[np.ndarray], np.ndarray]:
    """Prognathism and asymmetry: the mandibular body moves, the condyles stay in their fossae."""
    progn = shape.prognathism_mm
    asym = shape.asymmetry_mm

    def warp(p: np.ndarray) -> np.ndarray:
        # weight 0 at the ramus (y > -15), 1 in front of the molars (y < -45)
        w = np.clip((-15.0 - p[:, 1]) / 30.0, 0.0, 1.0)
        w = w * w * (3 - 2 * w)  # smoothstep
        u = np.zeros_like(p)
        u[:, 1] = -progn * w
        u[:, 0] = asym * w
        return u

    return warp


# ------------------------------------------------------------------ construction constants
# Each solid's own centre, semi-axes and blend radius stay at the solid, named by its variable;
# the values here are shared between parts or carry a reason of their own. Head frame, mm.

#: the vault's outer ellipsoid (centre; semi-axes): also the brain's, less the shell, and the skin's envelope
VAULT_CENTRE_MM = (0, 10, 32)
VAULT_RADII_MM = (70, 91, 90)
#: the vault's bone (both tables and the diploe between them): an adult's 5-7 mm
VAULT_THICKNESS_MM = 6.5
#: the skull base plane's normal, down and a little forward: the base is higher in front than behind
SKULL_BASE_NORMAL = (0, -0.25, -1)
#: the vault stops at the skull base plane, this far along its normal
SKULL_BASE_OFFSET_MM = 22.0
#: the brain's floor along the same normal: above the base plate, which stays bone
BRAIN_FLOOR_OFFSET_MM = 8.0
#: the sphenoid body (centre; semi-axes), which carries the sella turcica; the brain stops at it
SPHENOID_CENTRE_MM = (0, -22, -2)
SPHENOID_RADII_MM = (16, 16, 16)
#: the left condyle's centre (the right one mirrored in x) and semi-axes: the fossae are shaped on them
CONDYLE_CENTRE_MM = (50.0, -12.0, -9.0)
CONDYLE_RADII_MM = (10.0, 5.0, 6.0)
#: the glenoid fossa sits this much above its condyle: the joint space is widest on top
FOSSA_RAISE_MM = 1.0

#: the maxilla's top: it lies below the orbits' floors
MAXILLA_TOP_Z_MM = -4.0
#: the upper alveolar ridge's radius about its arch (its crest is where a resorbed ridge is measured from)
UPPER_ALVEOLAR_RADIUS_MM = 7.0
#: the occlusal plane's height: the upper crowns stand above it, the lower ones below
OCCLUSAL_Z_MM = -52.0
#: a crown's semi-axes (x, y, z)
CROWN_RADII_MM = (4.2, 4.0, 5.5)
#: the upper incisors overlap the lower ones by this much (overbite)
OVERBITE_MM = 1.0
#: crowns per arch: no third molars
TEETH_PER_ARCH = 14
#: the sockets' rounding: no crease sharper than the truth mesh can follow
SOCKET_ROUNDING_MM = 0.8
#: a resorbed ridge is lowered in front of this y only: the rami keep their height
RIDGE_FRONT_Y_MM = -36.0
#: the maxilla's ridge loss as a fraction of the mandible's (the mandible resorbs faster, Tallgren 1972)
MAXILLA_RESORPTION_FRACTION = 0.6

#: points along each edge arch of the mandibular body (its ribbons' quads)
MANDIBLE_ARCH_POINTS = 15
#: the mandibular body's half-thickness about its ribbons (also where its alveolar crest lies)
MANDIBLE_BODY_RADIUS_MM = 5.5
#: the body's middle and lower edges rise toward the gonial angles by these at the arch's ends
MID_BODY_RISE_MM = 6.0
LOWER_BORDER_RISE_MM = 12.0
#: a warped solid's box grows by the warp's largest displacement plus this margin
WARP_PAD_MARGIN_MM = 1.0

#: the soft tissue's base depth over the bone envelope, before the local bumps
BASE_SOFT_TISSUE_DEPTH_MM = 5.0
#: the depth field's local bumps over the base: unnormalised Gaussians, so that the field has no plateaus
#: or ridges between anchors; (x, y, z, extra depth over the base, radius), mm
SOFT_TISSUE_BUMPS_MM = np.array(
    [
        (33, -74, 16, -1.5, 12),  # eyelids over the eyeballs
        (-33, -74, 16, -1.5, 12),
        (45, -70, -5, 3.0, 14),  # infraorbital and zygoma (~6 mm)
        (-45, -70, -5, 3.0, 14),
        (62, -22, -2, 7.0, 14),  # over the zygomatic arch (~7 mm)
        (-62, -22, -2, 7.0, 14),
        (40, -70, -32, 12.0, 20),  # mid-cheek (~20 mm)
        (-40, -70, -32, 12.0, 20),
        (0, -88, -35, 2.0, 10),  # philtrum over A point (~11 mm)
        (0, -90, -42, 3.0, 12),  # upper lip
        (0, -88, -60, 3.0, 12),  # lower lip
        (0, -86, -70, 2.5, 9),  # labiomental fold over B point (~11 mm)
        (0, -86, -86, 7.0, 12),  # chin (~11 mm)
        (46, -4, -70, 4.0, 18),  # masseter over the ramus
        (-46, -4, -70, 4.0, 18),
        (60, 0, 25, 2.0, 25),  # temporalis
        (-60, 0, 25, 2.0, 25),
    ],
    dtype=float,
)
SOFT_TISSUE_BUMPS_MM.setflags(write=False)
#: the chin's soft tissue follows the moved mandible below the mouth, not above it: a smoothstep from
#: this height down over the blend; a hard switch would leave a 1.0-1.6 mm step in the skin across the
#: cheeks of every variant whose mandible moves
CHIN_TISSUE_TOP_Z_MM = -47.0
CHIN_TISSUE_BLEND_MM = 6.0
#: the depth field's bound: its peak (at a bump centre) with 10 % margin for bumps that overlap off-centre
DEPTH_BOUND_FACTOR = 1.1
DEPTH_BOUND_PAD_MM = 1.0
#: the share of the mandible's displacement the lower lip follows: it rides on the lower incisors
LOWER_LIP_JAW_SHARE = 0.9
#: the share the mouth's slit follows: half-way between the lips
MOUTH_SLIT_JAW_SHARE = 0.5


def build_anatomy(shape: AnatomyShape = AnatomyShape()) -> Anatomy:
    """The parts of the phantom for a shape (see module docstring).

    Built once per shape and shared (variants that differ only in imaging share their
    anatomy, and with it what is derived from it once, such as the truth landmarks):
    treat the result as read-only.
    """
    return _build_anatomy(shape)


@functools.lru_cache(maxsize=16)
def _build_anatomy(shape: AnatomyShape) -> Anatomy:
    """The phantom's parts for a shape, built at the average size and then scaled (``build_anatomy``).

    Parameters
    ----------
    shape : AnatomyShape
        The shape parameters.

    Returns
    -------
    Anatomy
        The parts and skin features as SDFs in the head frame (mm), and the condyles' centres.
    """
    cranium = _cranium(shape.joint_gap_mm)
    teeth_upper, teeth_lower_raw = _teeth()
    resorb = 0.0 if shape.teeth else shape.ridge_resorption_mm
    maxilla, sinuses = _maxilla(cranium, teeth_upper if shape.teeth else None, resorb)
    mandible_raw, body_top, body_bot = _mandible(cranium.condyles, teeth_lower_raw if shape.teeth else None, resorb)
    # prognathism and asymmetry move the mandible's body and the lower teeth
    warp = _mandible_warp(shape)
    pad = abs(shape.prognathism_mm) + abs(shape.asymmetry_mm) + WARP_PAD_MARGIN_MM
    mandible = Warped(mandible_raw, warp, pad)
    teeth_lower = Warped(teeth_lower_raw, warp, pad)
    # bones never interpenetrate: the cranium (temporal bone) and maxilla keep at least
    # the joint gap from the mandible wherever their simple solids would overlap it
    clearance = Offset(mandible, shape.joint_gap_mm)
    cranium_solid = Subtraction(cranium.solid, clearance, k=1.0)
    maxilla = Subtraction(maxilla, clearance, k=1.0)
    teeth = {"teeth_upper": teeth_upper, "teeth_lower": teeth_lower} if shape.teeth else {}
    air = _air(cranium.nasal_cavity, sinuses, [cranium_solid, maxilla, mandible, *teeth.values()])
    skin, features = _skin(cranium, body_top, body_bot, shape.soft_tissue_scale, warp, pad)
    parts: dict[str, SDF] = {
        "skin": skin,
        "cranium": cranium_solid,
        "maxilla": maxilla,
        "mandible": mandible,
        **teeth,
        "air_cavity": air,
    }
    return _sized(shape, parts, features, cranium.condyles)


# ------------------------------------------------------------------ cranium


class _Cranium(NamedTuple):
    """The cranium and those of its solids that other parts are built on (head frame, mm)."""

    solid: SDF  # the cranium, before the mandible's clearance is carved out of it
    vault_outer: SDF  # the vault's outer ellipsoid
    brow: SDF  # the frontal bone over the orbits
    zygoma: SDF  # the cheekbones
    orbit_floor: SDF  # the infraorbital rims
    orbits: SDF  # the orbits' cavities
    nasal_cavity: SDF  # behind and in the piriform aperture
    condyles: list[np.ndarray]  # the condyles' centres (3,), left then right


def _cranium(joint_gap_mm: float) -> _Cranium:
    """The cranium: vault, skull base, upper facial bones and temporal bones, less their cavities.

    Parameters
    ----------
    joint_gap_mm : float
        The temporomandibular joint's gap between condyle and fossa (mm).

    Returns
    -------
    _Cranium
        The cranium's solid and the sub-solids the maxilla, air and skin are built on.
    """
    vault, vault_outer = _vault()
    base_plate = Ellipsoid((0, 12, -24), (58, 70, 9))
    sphenoid, sella_fossa = _sphenoid()
    foramen = RoundCone((0, 32, -45), (0, 32, -5), 15)  # foramen magnum
    brow = Ellipsoid((0, -64, 32), (55, 24, 20))  # frontal bone over the orbits: glabella, supraorbital rims
    orbits = Union([Ellipsoid(c, (17, 24, 16)) for c in _mirror(33, -66, 16)])
    nasal_bones = RoundCone((0, -78, 19), (0, -93, 0), 4.5, 3.5)
    zygoma = Union([Ellipsoid(c, (12, 12, 11)) for c in _mirror(50, -54, -6)], k=3)
    orbit_floor = Union([Ellipsoid(c, (18, 14, 6)) for c in _mirror(33, -68, -4)])  # infraorbital rims
    arches = Union([RoundCone((s * 50, -48, -4), (s * 58, -8, -1), 4.5) for s in (1, -1)])  # zygomatic
    temporal = Union([Ellipsoid(c, (13, 20, 15)) for c in _mirror(54, 2, -4)])
    mastoid = Union([RoundCone((s * 52, 12, -4), (s * 50, 16, -26), 8, 6) for s in (1, -1)])
    condyles = _condyle_centres()
    fossae = Union([Ellipsoid(c + (0, 0, FOSSA_RAISE_MM), np.add(CONDYLE_RADII_MM, joint_gap_mm)) for c in condyles])
    ear_canals = Union([RoundCone((s * 44, 0, -4), (s * 80, 0, -4), 4.0) for s in (1, -1)])
    cranium = Union(
        [vault, base_plate, sphenoid, brow, nasal_bones, zygoma, orbit_floor, arches, temporal, mastoid], k=6
    )
    cranium = Subtraction(cranium, _brain(), k=2)
    cranium = Subtraction(cranium, Union([orbits, foramen, fossae, ear_canals, sella_fossa]), k=1.5)
    nasal_cavity = _nasal_cavity()
    cranium = Subtraction(cranium, nasal_cavity, k=1.5)
    return _Cranium(cranium, vault_outer, brow, zygoma, orbit_floor, orbits, nasal_cavity, condyles)


def _vault() -> tuple[SDF, SDF]:
    """The cranial vault: a bone shell inside an ellipsoid, cut off at the skull base.

    Returns
    -------
    vault : SDF
        The vault's shell above the skull base plane (head frame, mm).
    vault_outer : SDF
        The shell's outer ellipsoid.
    """
    vault_outer = Ellipsoid(VAULT_CENTRE_MM, VAULT_RADII_MM)
    vault = Shell(vault_outer, VAULT_THICKNESS_MM)
    # the vault stops at the skull base, which is higher in front than behind
    vault = Intersection(vault, HalfSpace(SKULL_BASE_NORMAL, SKULL_BASE_OFFSET_MM), k=2)
    return vault, vault_outer


def _sphenoid() -> tuple[SDF, SDF]:
    """The sphenoid body with the sella turcica's rims, and the sella's fossa (to be carved out).

    Returns
    -------
    sphenoid : SDF
        The sphenoid body with the tuberculum (front) and the dorsum sellae (back) on its roof (mm).
    sella_fossa : SDF
        The fossa between them, ~6 mm deep.
    """
    body = Ellipsoid(SPHENOID_CENTRE_MM, SPHENOID_RADII_MM)
    sella_fossa = Ellipsoid((0, -22, 12.5), (6.5, 5.5, 5.0))
    tuberculum = Ellipsoid((0, -29.0, 13.5), (6, 2.5, 2.5))
    dorsum = Ellipsoid((0, -15.0, 14.5), (5, 2.2, 4.0))
    return Union([body, tuberculum, dorsum], k=1.5), sella_fossa


def _condyle_centres() -> list[np.ndarray]:
    """The mandibular condyles' centres, left (+x) then right: two (3,) arrays in the head frame (mm)."""
    x, y, z = CONDYLE_CENTRE_MM
    return [np.array((s * x, y, z)) for s in (1, -1)]


def _brain() -> SDF:
    """The inside of the vault above the skull base: nothing else may fill it.

    Returns
    -------
    SDF
        The vault's inner ellipsoid above the brain's floor, less the sphenoid body (head frame, mm).
    """
    inner = Ellipsoid(VAULT_CENTRE_MM, np.subtract(VAULT_RADII_MM, VAULT_THICKNESS_MM))
    brain = Intersection(inner, HalfSpace(SKULL_BASE_NORMAL, BRAIN_FLOOR_OFFSET_MM), k=3)
    return Subtraction(brain, Ellipsoid(SPHENOID_CENTRE_MM, SPHENOID_RADII_MM), k=3)


def _nasal_cavity() -> SDF:
    """The nasal cavity behind the piriform aperture and the aperture itself, open to the face (mm)."""
    return Union(
        [
            Ellipsoid((0, -60, -12), (12, 28, 20)),  # behind the piriform aperture
            Ellipsoid((0, -84, -10), (10, 12, 15)),  # the aperture itself, open to the face
        ],
        k=4,
    )


# ------------------------------------------------------------------ jaws and teeth


def _crowns(arch: np.ndarray, z_mm: float) -> SDF:
    """Tooth crowns, one ellipsoid per arch point.

    Parameters
    ----------
    arch : (n, 3) ndarray
        The arch's points (head frame, mm); their z is replaced.
    z_mm : float
        The crowns' centres' height (mm).

    Returns
    -------
    SDF
        The crowns' union.
    """
    return Union([Ellipsoid((p[0], p[1], z_mm), CROWN_RADII_MM) for p in arch])


def _teeth() -> tuple[SDF, SDF]:
    """The upper and lower crowns about the occlusal plane, the upper ones in overbite.

    Returns
    -------
    teeth_upper : SDF
        The upper crowns (head frame, mm).
    teeth_lower : SDF
        The lower crowns where an unmoved mandible holds them.
    """
    upper_arch = _arch(25, -78, -38, 0.0, n=TEETH_PER_ARCH)
    teeth_upper = _crowns(upper_arch, OCCLUSAL_Z_MM + CROWN_RADII_MM[2] - OVERBITE_MM)
    lower_arch = _arch(23, -75, -37, 0.0, n=TEETH_PER_ARCH)
    teeth_lower = _crowns(lower_arch, OCCLUSAL_Z_MM - CROWN_RADII_MM[2])
    return teeth_upper, teeth_lower


def _ridge_loss(normal: tuple[float, float, float], offset_mm: float) -> SDF:
    """What a resorbed alveolar ridge loses: the half-space ``normal . p <= offset_mm`` in front of the rami.

    Parameters
    ----------
    normal : (3,) tuple
        The half-space's normal, vertical: (0, 0, 1) for the maxilla (loses what lies below a
        height), (0, 0, -1) for the mandible (what lies above one).
    offset_mm : float
        The half-space's offset along the normal (mm).

    Returns
    -------
    SDF
        The half-space's part with y < ``RIDGE_FRONT_Y_MM`` (head frame, mm).
    """
    return Intersection(HalfSpace(normal, offset_mm), HalfSpace((0, 1, 0), RIDGE_FRONT_Y_MM))


def _maxilla(cranium: _Cranium, sockets: SDF | None, resorb_mm: float) -> tuple[SDF, SDF]:
    """The maxilla: body, alveolar ridge, palate and anterior nasal spine, less the sinuses and cavities.

    Parameters
    ----------
    cranium : _Cranium
        The cranium, whose solid and cavities the maxilla leaves out.
    sockets : SDF or None
        The upper crowns, carved out as sockets; None for an edentulous head.
    resorb_mm : float
        The mandible's ridge loss (mm); the maxilla loses ``MAXILLA_RESORPTION_FRACTION`` of it. 0: none.

    Returns
    -------
    maxilla : SDF
        The maxilla (head frame, mm), before the mandible's clearance is carved out of it.
    sinuses : SDF
        The maxillary sinuses.
    """
    block = Ellipsoid((0, -58, -27), (36, 24, 18))
    arch = _arch(26, -77, -36, -40)
    alveolar = Union([RoundCone(arch[i], arch[i + 1], UPPER_ALVEOLAR_RADIUS_MM) for i in range(len(arch) - 1)], k=3)
    palate = Ellipsoid((0, -50, -37), (22, 28, 4))
    ans = RoundCone((0, -78, -28), (0, -89, -29), 3.0, 1.2)  # anterior nasal spine
    maxilla = Union([block, alveolar, palate, ans], k=4)
    sinuses = Union([Ellipsoid(c, (12, 14, 12)) for c in _mirror(20, -58, -20)])
    # the maxilla lies below the orbits and in front of the skull base
    maxilla = Intersection(maxilla, HalfSpace((0, 0, 1), MAXILLA_TOP_Z_MM), k=2)
    maxilla = Subtraction(maxilla, Union([sinuses, cranium.nasal_cavity, cranium.orbits], k=0), k=1.5)
    maxilla = Subtraction(maxilla, cranium.solid, k=0)
    if sockets is not None:
        maxilla = Subtraction(maxilla, sockets, k=SOCKET_ROUNDING_MM)
    if resorb_mm > 0:
        crest_z = arch[:, 2].min() - UPPER_ALVEOLAR_RADIUS_MM  # the alveolar arch's lowest point
        loss = _ridge_loss((0, 0, 1), crest_z + MAXILLA_RESORPTION_FRACTION * resorb_mm)
        maxilla = Subtraction(maxilla, loss, k=1.5)
    return maxilla, sinuses


def _mandible(condyles: list[np.ndarray], sockets: SDF | None, resorb_mm: float) -> tuple[SDF, np.ndarray, np.ndarray]:
    """The mandible, unmoved: body, chin, rami with their notches, condyles and their necks.

    Parameters
    ----------
    condyles : list of (3,) ndarray
        The condyles' centres (head frame, mm).
    sockets : SDF or None
        The lower crowns (unmoved), carved out as sockets; None for an edentulous head.
    resorb_mm : float
        The alveolar ridge's loss of height in front of the rami (mm); 0: none.

    Returns
    -------
    mandible : SDF
        The mandible before prognathism and asymmetry move it (mm).
    body_top, body_bot : (MANDIBLE_ARCH_POINTS, 3) ndarray
        The body's upper and lower edge arches (mm), on which the skin's envelope is built.
    """
    body, body_top, body_bot = _mandible_body()
    chin = Ellipsoid((0, -80, -86), (14, 7, 9))
    rami = [_ramus(s) for s in (1, -1)]
    heads = [Ellipsoid(c, CONDYLE_RADII_MM) for c in condyles]
    necks = [RoundCone(c - (0, 0, 4), c + (0, -2, -20), 5, 6) for c in condyles]
    mandible = Union([body, chin, *rami, *heads, *necks], k=4)
    if sockets is not None:
        mandible = Subtraction(mandible, sockets, k=SOCKET_ROUNDING_MM)
    if resorb_mm > 0:
        crest_z = body_top[:, 2].max() + MANDIBLE_BODY_RADIUS_MM  # the body's top ribbon's highest point
        mandible = Subtraction(mandible, _ridge_loss((0, 0, -1), -(crest_z - resorb_mm)), k=1.5)
    return mandible, body_top, body_bot


def _mandible_body() -> tuple[SDF, np.ndarray, np.ndarray]:
    """The mandibular body: two ribbons through three parabolic arches, set back at B point.

    The alveolar crest lies ~4.5 mm above the crowns' base (cervical line): crowns stand
    ~6.5 mm clear of the bone, as in life, not wrapped in it.

    Returns
    -------
    body : SDF
        The body (head frame, mm).
    body_top, body_bot : (MANDIBLE_ARCH_POINTS, 3) ndarray
        Its upper (alveolar) and lower edge arches, right to left (mm).
    """
    top_half, mid_half, bot_half = 44, 45, 46  # the arches' half-widths (mm)
    body_top = _arch(top_half, -75, 2, -64, n=MANDIBLE_ARCH_POINTS)
    body_mid = _arch(mid_half, -73, 2, -73, n=MANDIBLE_ARCH_POINTS)  # set back: the concavity of B point
    body_bot = _arch(bot_half, -78, 2, -94, n=MANDIBLE_ARCH_POINTS)
    body_mid[:, 2] += np.abs(body_mid[:, 0]) / mid_half * MID_BODY_RISE_MM
    body_bot[:, 2] += np.abs(body_bot[:, 0]) / bot_half * LOWER_BORDER_RISE_MM  # the border rises toward the angle
    r = MANDIBLE_BODY_RADIUS_MM
    body = Union([Ribbon(body_top, body_mid, r), Ribbon(body_mid, body_bot, r)], k=2)
    return body, body_top, body_bot


def _ramus(side: int) -> SDF:
    """One mandibular ramus, a plate with the sigmoid notch carved out of its top.

    Parameters
    ----------
    side : int
        1 for the left ramus (+x), -1 for the right.

    Returns
    -------
    SDF
        The ramus (head frame, mm).
    """
    top = np.array([(side * 46, -33, -12), (side * 49, -14, -14)])
    bot = np.array([(side * 44, -30, -62), (side * 46, -2, -80)])
    notch = Ellipsoid((side * 48, -23, -6), (10, 7, 8))
    return Subtraction(Ribbon(top, bot, 4.0), notch, k=2)


# ------------------------------------------------------------------ cavities


def _air(nasal_cavity: SDF, sinuses: SDF, solids: list[SDF]) -> SDF:
    """The air cavities: nasal cavity, sinuses, pharynx down the neck and the oral slit, outside the solids.

    Parameters
    ----------
    nasal_cavity, sinuses : SDF
        The cranium's nasal cavity and the maxillary sinuses (head frame, mm).
    solids : list of SDF
        The bones and teeth, which the air leaves out.

    Returns
    -------
    SDF
        The air cavity (mm).
    """
    airway = Union(
        [
            RoundCone((0, -36, -10), (0, -10, -22), 9),  # nasopharynx, behind the nasal cavity
            RoundCone((0, -10, -22), (0, 6, -70), 8),  # oro- and laryngopharynx
            RoundCone((0, 6, -70), (0, 12, -220), 8),  # down the neck
        ],
        k=4,
    )
    oral = Ellipsoid((0, -52, -55), (20, 22, 2.5))
    air = Union([nasal_cavity, sinuses, airway], k=0)
    return Subtraction(Union([air, oral]), Union(solids), k=0)


# ------------------------------------------------------------------ skin


def _skin(
    cranium: _Cranium,
    body_top: np.ndarray,
    body_bot: np.ndarray,
    tissue_scale: float,
    warp: Callable[[np.ndarray], np.ndarray],
    pad: float,
) -> tuple[SDF, dict[str, SDF]]:
    """The skin: the bone envelope offset by the soft-tissue depth, with nose, lips, neck and slits.

    The offset is of a smooth envelope of the skeleton, not of the bones themselves, whose
    ridges would show through.

    Parameters
    ----------
    cranium : _Cranium
        The cranium's sub-solids the envelope is built on.
    body_top, body_bot : (n, 3) ndarray
        The mandibular body's edge arches, unmoved (head frame, mm).
    tissue_scale : float
        The soft-tissue depth's factor (unitless).
    warp : callable
        The mandible's displacement field, (N, 3) points -> (N, 3) mm.
    pad : float
        The warped solids' box pad (mm).

    Returns
    -------
    skin : SDF
        The skin (mm).
    features : dict of str to SDF
        Its sub-shapes: lips, face_without_lips, nose, nostrils, mouth_slit, eye_slits.
    """
    envelope = _bone_envelope(cranium, body_top, body_bot, warp, pad)
    depth = _soft_tissue_depth(tissue_scale, warp)
    max_depth = DEPTH_BOUND_FACTOR * float(depth(SOFT_TISSUE_BUMPS_MM[:, :3]).max()) + DEPTH_BOUND_PAD_MM
    soft = Offset(envelope, depth, max_thickness=max_depth)
    nose, nostrils = _nose()
    lips = _lips(warp, pad)
    neck = RoundCone((0, 18, -70), (0, 28, -240), 56, 58)
    face_without_lips = Union([soft, nose, neck], k=8)
    skin = Union([soft, nose, lips, neck], k=8)
    mouth_slit = Ellipsoid((0, -95, -48.5), (30, 4.5, 1.4))
    skin = Subtraction(skin, Warped(mouth_slit, lambda p: warp(p) * MOUTH_SLIT_JAW_SHARE, pad), k=0.4)
    # palpebral fissures: closed eyes, but with the lid line and its corners
    eye_slits = Union([Ellipsoid(c, (14, 5, 1.3)) for c in _mirror(33, -80, 16)])
    skin = Subtraction(skin, eye_slits, k=0.3)
    ear_openings = Union([RoundCone((s * 60, 0, -4), (s * 90, 0, -4), 3.5) for s in (1, -1)])
    skin = Subtraction(skin, ear_openings, k=1)
    features = {
        "lips": lips,
        "face_without_lips": face_without_lips,
        "nose": nose,
        "nostrils": nostrils,
        "mouth_slit": mouth_slit,
        "eye_slits": eye_slits,
    }
    return skin, features


def _jaw_envelope(body_top: np.ndarray, body_bot: np.ndarray) -> SDF:
    """A smooth envelope of the mandible, unmoved: its body's edges, chin and rami.

    Parameters
    ----------
    body_top, body_bot : (n, 3) ndarray
        The mandibular body's upper and lower edge arches (head frame, mm).

    Returns
    -------
    SDF
        The envelope (mm).
    """
    return Union(
        [RoundCone(body_top[i], body_top[i + 1], 7.0) for i in range(len(body_top) - 1)]
        + [RoundCone(body_bot[i], body_bot[i + 1], 7.5) for i in range(len(body_bot) - 1)]
        + [Ellipsoid((0, -79, -88), (16, 8, 12))]  # chin
        + [RoundCone((s * 46, -6, -76), (s * 48, -14, -20), 9.0) for s in (1, -1)]
        + [RoundCone((s * 44, -31, -64), (s * 46, -31, -12), 8.0) for s in (1, -1)],  # anterior rami
        k=8,
    )


def _bone_envelope(
    cranium: _Cranium,
    body_top: np.ndarray,
    body_bot: np.ndarray,
    warp: Callable[[np.ndarray], np.ndarray],
    pad: float,
) -> SDF:
    """The smooth envelope of the skeleton that the soft tissue covers: vault, face, jaw, tongue, eyes.

    Parameters
    ----------
    cranium : _Cranium
        The cranium's sub-solids (vault, brow, cheekbones, infraorbital rims).
    body_top, body_bot : (n, 3) ndarray
        The mandibular body's edge arches, unmoved (head frame, mm).
    warp : callable
        The mandible's displacement field, (N, 3) points -> (N, 3) mm: the jaw and tongue follow it.
    pad : float
        The warped solids' box pad (mm).

    Returns
    -------
    SDF
        The envelope (mm).
    """
    return Union(
        [
            cranium.vault_outer,
            cranium.brow,
            Ellipsoid((0, -56, -22), (46, 28, 26)),  # mid-face: maxilla
            cranium.zygoma,  # cheekbones
            cranium.orbit_floor,  # infraorbital rims
            Warped(_jaw_envelope(body_top, body_bot), warp, pad),
            Warped(Ellipsoid((0, -50, -70), (36, 30, 20)), warp, pad),  # tongue and floor of the mouth
            Union([Ellipsoid(c, (12, 12, 12)) for c in _mirror(33, -62, 16)]),  # eyeballs
        ],
        k=14,
    )


def _soft_tissue_depth(
    tissue_scale: float, warp: Callable[[np.ndarray], np.ndarray]
) -> Callable[[np.ndarray], np.ndarray]:
    """The soft-tissue depth field: the base depth plus the bumps, the chin's moved with the mandible.

    Parameters
    ----------
    tissue_scale : float
        The depth's factor (unitless).
    warp : callable
        The mandible's displacement field, (N, 3) points -> (N, 3) mm.

    Returns
    -------
    callable
        (N, 3) points in the head frame (mm) -> (N,) depths (mm).
    """
    bump_c, bump_a, bump_r2 = SOFT_TISSUE_BUMPS_MM[:, :3], SOFT_TISSUE_BUMPS_MM[:, 3], SOFT_TISSUE_BUMPS_MM[:, 4] ** 2

    def depth(p: np.ndarray) -> np.ndarray:
        s = np.clip((CHIN_TISSUE_TOP_Z_MM - p[:, 2:3]) / CHIN_TISSUE_BLEND_MM, 0.0, 1.0)
        q = p - warp(p) * (s * s * (3 - 2 * s))
        d2 = ((q[:, None, :] - bump_c[None, :, :]) ** 2).sum(-1)
        return tissue_scale * (BASE_SOFT_TISSUE_DEPTH_MM + (np.exp(-d2 / bump_r2) * bump_a).sum(1))

    return depth


def _nose() -> tuple[SDF, SDF]:
    """The external nose: dorsum, side walls, tip, alae and columella, with the nostrils carved out.

    Returns
    -------
    nose : SDF
        The nose (head frame, mm).
    nostrils : SDF
        The nostrils.
    """
    nose = Union(
        [
            RoundCone((0, -91, 10), (0, -112, -10), 5.0, 8.0),  # dorsum from the soft nasion
            Ellipsoid((0, -97, -6), (11, 12, 19)),  # side walls, from the cheeks to the dorsum
            Ellipsoid((0, -109, -14), (11, 10, 9)),  # tip
            Ellipsoid((14, -99, -21), (7, 9, 7)),  # alae
            Ellipsoid((-14, -99, -21), (7, 9, 7)),
            RoundCone((0, -107, -20), (0, -96, -28), 4.0),  # columella
        ],
        k=5,
    )
    nostrils = Union([Ellipsoid((s * 6.0, -103, -25.5), (2.8, 4.5, 2.5)) for s in (1, -1)])
    return Subtraction(nose, nostrils, k=1), nostrils


def _lips(warp: Callable[[np.ndarray], np.ndarray], pad: float) -> SDF:
    """The lips: the upper one in place, the lower one moved with most of the mandible's displacement.

    Parameters
    ----------
    warp : callable
        The mandible's displacement field, (N, 3) points -> (N, 3) mm.
    pad : float
        The warped solid's box pad (mm).

    Returns
    -------
    SDF
        The lips (head frame, mm).
    """
    lower = Warped(Union([Ellipsoid((0, -87.5, -56), (24, 9, 8))], k=0), lambda p: warp(p) * LOWER_LIP_JAW_SHARE, pad)
    return Union([Ellipsoid((0, -88, -42), (25, 9, 9)), lower], k=4)


def _sized(shape: AnatomyShape, parts: dict[str, SDF], features: dict[str, SDF], condyles: list[np.ndarray]) -> Anatomy:
    """The anatomy at the shape's size: parts, features and points scaled about the origin.

    Parameters
    ----------
    shape : AnatomyShape
        Its scale and its width, depth and height factors (unitless).
    parts, features : dict of str to SDF
        The parts and the skin's sub-shapes at the average size (head frame, mm).
    condyles : list of (3,) ndarray
        The condyles' centres, left then right, at the average size (mm).

    Returns
    -------
    Anatomy
        The parts, features and the points ``condyle_L``, ``condyle_R`` (mm), scaled.
    """
    f = shape.scale * np.array([shape.width, shape.depth, shape.height])
    if not np.allclose(f, 1.0):
        parts = {k: Scaled(v, f) for k, v in parts.items()}
        features = {k: Scaled(v, f) for k, v in features.items()}
    points = {"condyle_L": condyles[0] * f, "condyle_R": condyles[1] * f}
    return Anatomy(parts=parts, points=points, shape=shape, features=features)
