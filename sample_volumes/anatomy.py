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
from typing import Any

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


def build_anatomy(shape: AnatomyShape = AnatomyShape()) -> Anatomy:
    """The parts of the phantom for a shape (see module docstring).

    Built once per shape and shared (variants that differ only in imaging share their
    anatomy, and with it what is derived from it once, such as the truth landmarks):
    treat the result as read-only.
    """
    return _build_anatomy(shape)


@functools.lru_cache(maxsize=16)
def _build_anatomy(shape: AnatomyShape) -> Anatomy:
    pts: dict[str, np.ndarray] = {}

    # ---------------------------------------------------------------- cranium
    vault_outer = Ellipsoid((0, 10, 32), (70, 91, 90))
    vault = Shell(vault_outer, 6.5)
    # the vault stops at the skull base, which is higher in front than behind
    base_cut = HalfSpace((0, -0.25, -1), 22.0)
    vault = Intersection(vault, base_cut, k=2)
    base_plate = Ellipsoid((0, 12, -24), (58, 70, 9))
    sphenoid = Ellipsoid((0, -22, -2), (16, 16, 16))  # sphenoid body, carries the sella turcica
    # the sella turcica: a fossa ~6 mm deep between the tuberculum (front) and the
    # dorsum sellae (back), which rise above the sphenoid's roof
    sella_fossa = Ellipsoid((0, -22, 12.5), (6.5, 5.5, 5.0))
    sphenoid = Union(
        [sphenoid, Ellipsoid((0, -29.0, 13.5), (6, 2.5, 2.5)), Ellipsoid((0, -15.0, 14.5), (5, 2.2, 4.0))], k=1.5
    )
    foramen = RoundCone((0, 32, -45), (0, 32, -5), 15)
    brow = Ellipsoid((0, -64, 32), (55, 24, 20))  # frontal bone over the orbits: glabella, supraorbital rims
    orbits = Union([Ellipsoid(c, (17, 24, 16)) for c in _mirror(33, -66, 16)])
    nasal_bones = RoundCone((0, -78, 19), (0, -93, 0), 4.5, 3.5)
    zygoma = Union([Ellipsoid(c, (12, 12, 11)) for c in _mirror(50, -54, -6)], k=3)
    orbit_floor = Union([Ellipsoid(c, (18, 14, 6)) for c in _mirror(33, -68, -4)])  # infraorbital rims
    arches = Union([RoundCone((s * 50, -48, -4), (s * 58, -8, -1), 4.5) for s in (1, -1)])
    temporal = Union([Ellipsoid(c, (13, 20, 15)) for c in _mirror(54, 2, -4)])
    mastoid = Union([RoundCone((s * 52, 12, -4), (s * 50, 16, -26), 8, 6) for s in (1, -1)])
    condyle_c = [np.array((s * 50.0, -12.0, -9.0)) for s in (1, -1)]
    condyle_r = np.array((10.0, 5.0, 6.0))
    g = shape.joint_gap_mm
    fossae = Union([Ellipsoid(c + (0, 0, 1.0), condyle_r + g) for c in condyle_c])
    ear_canals = Union([RoundCone((s * 44, 0, -4), (s * 80, 0, -4), 4.0) for s in (1, -1)])
    cranium = Union(
        [vault, base_plate, sphenoid, brow, nasal_bones, zygoma, orbit_floor, arches, temporal, mastoid], k=6
    )
    # the inside of the vault above the skull base is the brain: nothing else may fill it
    brain = Intersection(Ellipsoid((0, 10, 32), (70 - 6.5, 91 - 6.5, 90 - 6.5)), HalfSpace((0, -0.25, -1), 8.0), k=3)
    brain = Subtraction(brain, Ellipsoid((0, -22, -2), (16, 16, 16)), k=3)
    cranium = Subtraction(cranium, brain, k=2)
    cranium = Subtraction(cranium, Union([orbits, foramen, fossae, ear_canals, sella_fossa]), k=1.5)
    nasal_cavity = Union(
        [
            Ellipsoid((0, -60, -12), (12, 28, 20)),  # behind the piriform aperture
            Ellipsoid((0, -84, -10), (10, 12, 15)),  # the aperture itself, open to the face
        ],
        k=4,
    )
    cranium = Subtraction(cranium, nasal_cavity, k=1.5)

    # ---------------------------------------------------------------- maxilla
    maxilla_block = Ellipsoid((0, -58, -27), (36, 24, 18))
    upper_arch, alveolar_up_r = _arch(26, -77, -36, -40), 7.0
    alveolar_up = Union(
        [RoundCone(upper_arch[i], upper_arch[i + 1], alveolar_up_r) for i in range(len(upper_arch) - 1)], k=3
    )
    palate = Ellipsoid((0, -50, -37), (22, 28, 4))
    ans = RoundCone((0, -78, -28), (0, -89, -29), 3.0, 1.2)  # anterior nasal spine
    maxilla = Union([maxilla_block, alveolar_up, palate, ans], k=4)
    sinuses = Union([Ellipsoid(c, (12, 14, 12)) for c in _mirror(20, -58, -20)])
    # the maxilla lies below the orbits and in front of the skull base
    maxilla = Intersection(maxilla, HalfSpace((0, 0, 1), -4.0), k=2)
    maxilla = Subtraction(maxilla, Union([sinuses, nasal_cavity, orbits], k=0), k=1.5)
    maxilla = Subtraction(maxilla, cranium, k=0)

    # ---------------------------------------------------------------- teeth
    occlusal_z = -52.0
    crown_r = np.array((4.2, 4.0, 5.5))

    def crowns(arch: np.ndarray, zc: float) -> SDF:
        return Union([Ellipsoid((p[0], p[1], zc), crown_r) for p in arch])

    up_teeth_arch = _arch(25, -78, -38, 0.0, n=14)
    teeth_upper = crowns(up_teeth_arch, occlusal_z + crown_r[2] - 1.0)  # 1 mm overbite
    low_teeth_arch = _arch(23, -75, -37, 0.0, n=14)
    teeth_lower_raw = crowns(low_teeth_arch, occlusal_z - crown_r[2])
    if shape.teeth:
        maxilla = Subtraction(
            maxilla, teeth_upper, k=0.8
        )  # rounded sockets: no crease sharper than the truth mesh can follow
    # a resorbed edentulous ridge: the alveolar process lower by the loss, in front of the rami (y < -36)
    resorb = 0.0 if shape.teeth else shape.ridge_resorption_mm
    ridge_front = HalfSpace((0, 1, 0), -36.0)
    if resorb > 0:
        up_crest_z = upper_arch[:, 2].min() - alveolar_up_r  # the upper alveolar arch's lowest point
        maxilla = Subtraction(
            maxilla, Intersection(HalfSpace((0, 0, 1), up_crest_z + 0.6 * resorb), ridge_front), k=1.5
        )

    # ---------------------------------------------------------------- mandible
    # the alveolar crest lies ~4.5 mm above the crowns' base (cervical line): crowns stand
    # ~6.5 mm clear of the bone, as in life, not wrapped in it
    body_top = _arch(44, -75, 2, -64, n=15)
    body_mid = _arch(45, -73, 2, -73, n=15)  # set back: the concavity of B point
    body_bot = _arch(46, -78, 2, -94, n=15)
    body_mid[:, 2] += np.abs(body_mid[:, 0]) / 45.0 * 6.0
    body_bot[:, 2] += np.abs(body_bot[:, 0]) / 46.0 * 12.0  # lower border rises toward the angle
    body_r = 5.5
    body = Union([Ribbon(body_top, body_mid, body_r), Ribbon(body_mid, body_bot, body_r)], k=2)
    chin = Ellipsoid((0, -80, -86), (14, 7, 9))
    rami = []
    for s in (1, -1):
        top = np.array([(s * 46, -33, -12), (s * 49, -14, -14)])
        bot = np.array([(s * 44, -30, -62), (s * 46, -2, -80)])
        ramus = Ribbon(top, bot, 4.0)
        notch = Ellipsoid((s * 48, -23, -6), (10, 7, 8))
        rami.append(Subtraction(ramus, notch, k=2))
    condyles = [Ellipsoid(c, condyle_r) for c in condyle_c]
    necks = [RoundCone(c - (0, 0, 4), c + (0, -2, -20), 5, 6) for c in condyle_c]
    mandible_raw = Union([body, chin, *rami, *condyles, *necks], k=4)
    if shape.teeth:
        mandible_raw = Subtraction(mandible_raw, teeth_lower_raw, k=0.8)
    if resorb > 0:
        low_crest_z = body_top[:, 2].max() + body_r  # the body's top ribbon's highest point
        mandible_raw = Subtraction(
            mandible_raw, Intersection(HalfSpace((0, 0, -1), -(low_crest_z - resorb)), ridge_front), k=1.5
        )
    warp = _mandible_warp(shape)
    pad = abs(shape.prognathism_mm) + abs(shape.asymmetry_mm) + 1
    mandible = Warped(mandible_raw, warp, pad)
    teeth_lower = Warped(teeth_lower_raw, warp, pad)
    # bones never interpenetrate: the cranium (temporal bone) and maxilla keep at least
    # the joint gap from the mandible wherever their simple solids would overlap it
    clearance = Offset(mandible, g)
    cranium = Subtraction(cranium, clearance, k=1.0)
    maxilla = Subtraction(maxilla, clearance, k=1.0)

    # ---------------------------------------------------------------- cavities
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
    solids = [cranium, maxilla, mandible] + ([teeth_upper, teeth_lower] if shape.teeth else [])
    air = Subtraction(Union([air, oral]), Union(solids), k=0)

    # ---------------------------------------------------------------- skin
    # The skin is an offset of a smooth envelope of the skeleton (not of the bones
    # themselves, whose ridges would show through) by a soft-tissue depth field,
    # plus nose, lips and neck.
    jaw_env = Union(
        [RoundCone(body_top[i], body_top[i + 1], 7.0) for i in range(len(body_top) - 1)]
        + [RoundCone(body_bot[i], body_bot[i + 1], 7.5) for i in range(len(body_bot) - 1)]
        + [Ellipsoid((0, -79, -88), (16, 8, 12))]  # chin
        + [RoundCone((s * 46, -6, -76), (s * 48, -14, -20), 9.0) for s in (1, -1)]
        + [RoundCone((s * 44, -31, -64), (s * 46, -31, -12), 8.0) for s in (1, -1)],  # anterior rami
        k=8,
    )
    bone_envelope = Union(
        [
            vault_outer,
            brow,
            Ellipsoid((0, -56, -22), (46, 28, 26)),  # mid-face: maxilla
            zygoma,  # cheekbones
            orbit_floor,  # infraorbital rims
            Warped(jaw_env, warp, pad),
            Warped(Ellipsoid((0, -50, -70), (36, 30, 20)), warp, pad),  # tongue and floor of the mouth
            Union([Ellipsoid(c, (12, 12, 12)) for c in _mirror(33, -62, 16)]),  # eyeballs
        ],
        k=14,
    )
    # soft-tissue depth: a base depth plus smooth local bumps (unnormalised
    # Gaussians, so the field has no plateaus or ridges between anchors)
    base_depth = 5.0
    bumps = np.array(
        [
            # (x, y, z, extra depth mm over the base, radius mm)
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
    bump_c, bump_a, bump_r2 = bumps[:, :3], bumps[:, 3], bumps[:, 4] ** 2
    st = shape.soft_tissue_scale

    def depth(p: np.ndarray) -> np.ndarray:
        # the chin's soft tissue follows the chin: below the mouth (z < -53), not above it
        # (z > -47), a smoothstep between; a hard switch at z = -50 would leave a 1.0-1.6 mm step
        # in the skin across the cheeks of every variant whose mandible moves
        s = np.clip((-47.0 - p[:, 2:3]) / 6.0, 0.0, 1.0)
        q = p - warp(p) * (s * s * (3 - 2 * s))
        d2 = ((q[:, None, :] - bump_c[None, :, :]) ** 2).sum(-1)
        return st * (base_depth + (np.exp(-d2 / bump_r2) * bump_a).sum(1))

    # the field peaks at a bump centre; 10 % margin for bumps that overlap off-centre
    max_depth = 1.1 * float(depth(bump_c).max()) + 1.0
    soft = Offset(bone_envelope, depth, max_thickness=max_depth)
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
    nose = Subtraction(nose, nostrils, k=1)
    lips = Warped(
        Union([Ellipsoid((0, -87.5, -56), (24, 9, 8))], k=0), lambda p: warp(p) * 0.9, pad
    )  # the lower lip rides on the lower incisors
    lips = Union([Ellipsoid((0, -88, -42), (25, 9, 9)), lips], k=4)
    neck = RoundCone((0, 18, -70), (0, 28, -240), 56, 58)
    face_without_lips = Union([soft, nose, neck], k=8)
    skin = Union([soft, nose, lips, neck], k=8)
    mouth_slit = Ellipsoid((0, -95, -48.5), (30, 4.5, 1.4))
    skin = Subtraction(skin, Warped(mouth_slit, lambda p: warp(p) * 0.5, pad), k=0.4)
    # palpebral fissures: closed eyes, but with the lid line and its corners
    eye_slits = Union([Ellipsoid(c, (14, 5, 1.3)) for c in _mirror(33, -80, 16)])
    skin = Subtraction(skin, eye_slits, k=0.3)
    skin = Subtraction(skin, Union([RoundCone((s * 60, 0, -4), (s * 90, 0, -4), 3.5) for s in (1, -1)]), k=1)

    parts: dict[str, SDF] = {
        "skin": skin,
        "cranium": cranium,
        "maxilla": maxilla,
        "mandible": mandible,
        "teeth_upper": teeth_upper,
        "teeth_lower": teeth_lower,
        "air_cavity": air,
    }
    if not shape.teeth:
        del parts["teeth_upper"], parts["teeth_lower"]
    f = shape.scale * np.array([shape.width, shape.depth, shape.height])
    if not np.allclose(f, 1.0):
        parts = {k: Scaled(v, f) for k, v in parts.items()}
    pts["condyle_L"], pts["condyle_R"] = condyle_c[0] * f, condyle_c[1] * f
    features = {
        "lips": lips,
        "face_without_lips": face_without_lips,
        "nose": nose,
        "nostrils": nostrils,
        "mouth_slit": mouth_slit,
        "eye_slits": eye_slits,
    }
    if not np.allclose(f, 1.0):
        features = {k: Scaled(v, f) for k, v in features.items()}
    return Anatomy(parts=parts, points=pts, shape=shape, features=features)
