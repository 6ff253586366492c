"""The generic model's anatomy tables: muscles, skin regions, soft-tissue springs, expression presets.

The paper's muscle layer: 12 radial muscle kinds and 2 sphincters, bilateral, "placed by
anatomy; stiffnesses are empirical", attached by feature-point numbers. Here
every attachment is written against the landmark vocabulary
(``stages/model/landmarks.py``): an *anchor* is a weighted mean of landmarks
plus an offset in the head frame (x to the patient's left, y posterior, z
up; millimetres on the generic head, scaled with the patient's head by the
template fit), projected onto the named surface. Tables are given for the
left side; the right side is mirrored (x -> -x, ``_L`` -> ``_R``).

Sources and reasoning
---------------------
* Origins and insertions: standard anatomy (Gray's Anatomy, 42nd ed., ch.
  "Face"; the attachment descriptions are quoted per muscle below). The
  zygomatic bone and the frontal process of the maxilla belong to our
  ``cranium`` part (the CT route cuts the maxilla below the orbit floor).
  Risorius and the orbicularis muscles have no bony origin in life (fascia,
  modiolus, palpebral ligaments); as in Waters' (1987) vector model they are
  anchored to the nearest bone (ramus, incisive fossae, medial orbital
  margin) so the physics has a fixed end.
* Action units: FACS (Ekman, Friesen & Hager 2002), the muscles each AU is
  defined by.
* ``max_shortening`` (fraction of rest length at C_r = 1): facial muscles are
  short-fibred; ultrasound and marker studies report 15-35 % shortening in
  maximal voluntary expressions (zygomaticus major ~30 %, frontalis ~20 %);
  the sphincters close their ring by ~40 %.
* ``stiffness_n_per_mm``: empirical as in the paper; chosen so that a fully
  contracted zygomaticus major moves the mouth corner ~10-12 mm against the
  skin springs (the amplitude of a broad smile), the others in proportion to
  their cross-section (thin mimetic muscles 0.2-0.4, the buccinator and
  orbicularis oris, thicker sheets, 0.5-0.6).
* ``influence_radius_mm``: the zone of influence around the insertion over
  which a radial muscle's pull falls off (Waters' R_f); about half the
  muscle's insertion width plus the skin's coupling, 10-25 mm.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "EXPRESSIONS",
    "MUSCLES",
    "REGIONS",
    "SPRINGS",
    "Anchor",
    "MuscleSpec",
    "RegionSpec",
    "muscle_specs",
]


@dataclass(frozen=True)
class Anchor:
    """A point on a surface: Σ weights·landmarks + offset (head frame, generic mm), projected onto ``part``."""

    part: str
    landmarks: dict[str, float]
    offset_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def mirrored(self) -> Anchor:
        """The same anchor on the other side: landmark names ``_L`` <-> ``_R``, offset x negated.

        Returns
        -------
        Anchor
            The mirrored anchor.

        Examples
        --------
        >>> Anchor("cranium", {"Zy_L": 1.0}, (5.0, 0.0, 2.0)).mirrored()
        Anchor(part='cranium', landmarks={'Zy_R': 1.0}, offset_mm=(-5.0, 0.0, 2.0))
        """
        lm = {_mirror_name(k): w for k, w in self.landmarks.items()}
        o = self.offset_mm
        return Anchor(self.part, lm, (-o[0], o[1], o[2]))


def _mirror_name(name: str) -> str:
    if name.endswith("_L"):
        return name[:-2] + "_R"
    if name.endswith("_R"):
        return name[:-2] + "_L"
    return name


@dataclass(frozen=True)
class MuscleSpec:
    """One muscle of the table (left side, or a midline sphincter).

    kind ``radial``: origin anchor on bone, insertion anchor on the skin;
    ``sphincter``: an elliptic ring on the skin around ``ring_centre`` with
    semi-axes ``ring_axes_mm`` (head-frame x and z), the origin anchor its
    bony attachment. ``origin_fallback``: where the origin's landmarks are
    missing (teeth: an edentulous jaw), the same place from other landmarks
    of the same bone.
    """

    name: str
    kind: str
    origin: Anchor
    insertion: Anchor | None
    stiffness_n_per_mm: float
    max_shortening: float
    influence_radius_mm: float
    action_units: tuple[int, ...]
    anatomy: str
    bilateral: bool = True
    ring_centre: Anchor | None = None
    ring_axes_mm: tuple[float, float] = (0.0, 0.0)
    ring_points: int = 16
    insertion_radius_mm: float = 5.0
    origin_radius_mm: float = 4.0
    origin_fallback: Anchor | None = None

    def sides(self) -> list[MuscleSpec]:
        """The left and right copies (names ``<name>_L``/``_R``), or the midline muscle itself.

        The right copy's anchors (origin, its fallback, insertion, ring centre) are mirrored.

        Returns
        -------
        list of MuscleSpec
            ``[left, right]`` for a bilateral muscle, ``[self]`` otherwise.
        """
        if not self.bilateral:
            return [self]
        right = MuscleSpec(
            **{
                **self.__dict__,
                "name": self.name + "_R",
                "origin": self.origin.mirrored(),
                "origin_fallback": None if self.origin_fallback is None else self.origin_fallback.mirrored(),
                "insertion": None if self.insertion is None else self.insertion.mirrored(),
                "ring_centre": None if self.ring_centre is None else self.ring_centre.mirrored(),
            }
        )
        left = MuscleSpec(**{**self.__dict__, "name": self.name + "_L"})
        return [left, right]


def _a(part: str, offset: tuple[float, float, float] = (0.0, 0.0, 0.0), **weights: float) -> Anchor:
    # landmark names with primes/suffixes cannot be keywords: p -> ', and the side suffix is kept
    lm = {k.replace("_p", "'"): w for k, w in weights.items()}
    return Anchor(part, lm, offset)


MUSCLES: tuple[MuscleSpec, ...] = (
    MuscleSpec(
        "frontalis", "radial",
        _a("cranium", (24, 16, 40), G=1.0),
        _a("skin", (0, 0, 16), En_L=0.5, Ex_L=0.5),
        0.3, 0.20, 25.0, (1, 2),
        "galea aponeurotica over the frontal bone -> skin of the eyebrow",
    ),
    MuscleSpec(
        "corrugator_supercilii", "radial",
        _a("cranium", (9, 0, 9), N=1.0),
        _a("skin", (6, 0, 11), En_L=1.0),
        0.25, 0.25, 12.0, (4,),
        "medial end of the superciliary arch -> skin of the middle of the eyebrow",
    ),
    MuscleSpec(
        "procerus", "radial",
        _a("cranium", (3, 0, -9), N=1.0),
        _a("skin", (4, 0, -3), G_p=1.0),
        0.2, 0.25, 10.0, (4, 9),
        "fascia over the nasal bone -> skin between the eyebrows",
    ),
    MuscleSpec(
        "levator_labii_superioris_alaeque_nasi", "radial",
        _a("cranium", (10, 0, -12), N=1.0),
        _a("skin", (1, 0, -2), Al_L=1.0),
        0.25, 0.25, 10.0, (9,),
        "upper frontal process of the maxilla -> alar cartilage and the upper lip",
    ),
    MuscleSpec(
        "levator_labii_superioris", "radial",
        _a("cranium", (-8, -3, -6), Or_L=1.0),
        _a("skin", (0, 0, 3), Ls=0.5, Ch_L=0.5),
        0.3, 0.25, 12.0, (10,),
        "infraorbital margin above the infraorbital foramen -> muscle of the upper lip",
    ),
    MuscleSpec(
        "zygomaticus_minor", "radial",
        _a("cranium", (8, 0, -10), Or_L=1.0),
        _a("skin", (0, 0, 4), Ls=0.35, Ch_L=0.65),
        0.25, 0.25, 12.0, (11,),
        "lateral zygomatic bone behind the zygomaticomaxillary suture -> upper lip lateral part",
    ),
    MuscleSpec(
        "zygomaticus_major", "radial",
        _a("cranium", (22, 18, -12), Or_L=1.0),
        _a("skin", (3, 2, 0), Ch_L=1.0),
        0.4, 0.30, 18.0, (12,),
        "zygomatic bone in front of the zygomaticotemporal suture -> modiolus at the mouth corner",
    ),
    MuscleSpec(
        "levator_anguli_oris", "radial",
        _a("maxilla", (-8, -6, -22), Or_L=1.0),
        _a("skin", (2, 0, 3), Ch_L=1.0),
        0.3, 0.25, 12.0, (13,),
        "canine fossa below the infraorbital foramen -> modiolus",
    ),
    MuscleSpec(
        "risorius", "radial",
        _a("mandible", (-2, -40, 30), Go_L=1.0),
        _a("skin", (5, 3, 0), Ch_L=1.0),
        0.2, 0.25, 14.0, (20,),
        "parotid-masseteric fascia (anchored to the ramus) -> modiolus",
    ),
    MuscleSpec(
        "buccinator", "radial",
        _a("mandible", (7, 0, -8), L6_L=1.0),
        _a("skin", (3, 5, 0), Ch_L=1.0),
        0.5, 0.20, 16.0, (14,),
        "outer alveolar process at the molars and the pterygomandibular raphe -> modiolus",
        # without lower molars (edentulous): the mean of infradentale, gonion and the coronoid tip, moved to
        # the molar's place; on six head shapes with teeth 0.3-2.1 mm from the anchor the molar gives (the
        # origin patch's radius is 4 mm)
        origin_fallback=_a("mandible", (-4, -14, -8.5), Id=1.0, Go_L=1.0, Cor_L=1.0),
    ),
    MuscleSpec(
        "depressor_anguli_oris", "radial",
        _a("mandible", (20, 6, -8), Pog=1.0),
        _a("skin", (2, 0, -3), Ch_L=1.0),
        0.3, 0.25, 14.0, (15,),
        "oblique line of the mandible below the canine and premolars -> modiolus",
    ),
    MuscleSpec(
        "depressor_labii_inferioris", "radial",
        _a("mandible", (12, 4, 0), Pog=1.0),
        _a("skin", (0, 0, -3), Li=0.5, Ch_L=0.5),
        0.25, 0.25, 12.0, (16,),
        "oblique line between symphysis and mental foramen -> skin of the lower lip",
    ),
    MuscleSpec(
        "mentalis", "radial",
        _a("mandible", (5, 0, 3), B=1.0),
        _a("skin", (5, 0, 2), Pog_p=1.0),
        0.25, 0.25, 10.0, (17,),
        "incisive fossa of the mandible -> skin of the chin",
    ),
    MuscleSpec(
        "orbicularis_oculi", "sphincter",
        _a("cranium", (1, 0, 0), En_L=1.0),
        None,
        0.3, 0.40, 14.0, (6, 7),
        "medial palpebral ligament and the medial orbital margin -> a ring around the eye",
        ring_centre=_a("skin", (0, 0, 0), En_L=0.5, Ex_L=0.5),
        ring_axes_mm=(21.0, 15.0),
    ),
    MuscleSpec(
        "orbicularis_oris", "sphincter",
        _a("maxilla", (0, 0, 0), A=1.0),
        None,
        0.6, 0.40, 14.0, (18, 23, 24),
        "incisive fossae of maxilla and mandible, modioli -> a ring around the mouth",
        bilateral=False,
        ring_centre=_a("skin", (0, 0, 0), Ch_L=0.25, Ch_R=0.25, Ls=0.25, Li=0.25),
        ring_axes_mm=(22.0, 13.0),
        ring_points=20,
    ),
)  # fmt: skip


def muscle_specs() -> list[MuscleSpec]:
    """Every muscle of the model, left and right (29: 13 radial kinds × 2, 2 orbicularis oculi, 1 oris).

    Returns
    -------
    list of MuscleSpec
        In the order of :data:`MUSCLES`, each bilateral one as its left then right copy.

    Examples
    --------
    >>> specs = muscle_specs()
    >>> len(specs), specs[0].name
    (29, 'frontalis_L')
    """
    return [s for m in MUSCLES for s in m.sides()]


@dataclass(frozen=True)
class RegionSpec:
    """A skin region: its seed points (anchors on the skin) and its spring stiffness.

    Each skin vertex belongs to the region of its nearest seed, within
    ``reach_mm``; vertices no seed reaches are ``scalp_neck``. Stiffness is
    relative to the cheek's: thin eyelid skin is the softest, the nose (over
    cartilage) and the scalp (over the galea) the stiffest (the paper: "elastic
    coefficients vary by facial region to reproduce skin tension").
    """

    name: str
    seeds: tuple[Anchor, ...]
    stiffness_n_per_mm: float
    reach_mm: float = 40.0


def _both(part: str, offset: tuple[float, float, float], **w: float) -> tuple[Anchor, Anchor]:
    a = _a(part, offset, **w)
    return a, a.mirrored()


REGIONS: tuple[RegionSpec, ...] = (
    RegionSpec("forehead", (_a("skin", (0, 0, 22), G_p=1), *_both("skin", (30, 0, 20), G_p=1)), 1.5, 45.0),
    RegionSpec("eyelids", _both("skin", (0, 0, 0), En_L=0.5, Ex_L=0.5), 0.4, 14.0),
    RegionSpec("nose", (_a("skin", (0, 0, 0), Prn=1), _a("skin", (0, 0, 0), N_p=0.5, Prn=0.5),
                        *_both("skin", (0, 0, 0), Al_L=1)), 2.0, 14.0),
    RegionSpec("lips", (_a("skin", (0, 0, 0), Ls=1), _a("skin", (0, 0, 0), Li=1),
                        *_both("skin", (-3, 0, 0), Ch_L=1)), 0.8, 10.0),
    RegionSpec("cheeks", (*_both("skin", (0, 0, 0), Ch_L=0.4, Zy_L=0.6),
                          *_both("skin", (0, 0, 12), Ch_L=0.6, Ex_L=0.4)), 1.0, 40.0),
    RegionSpec("chin", (_a("skin", (0, 0, 0), Pog_p=1), _a("skin", (0, 0, 0), B_p=1),
                        *_both("skin", (18, 0, 0), Pog_p=1)), 1.2, 22.0),
    RegionSpec("jaw", _both("skin", (0, 0, 0), Go_p_L=1.0), 1.2, 30.0),
)  # fmt: skip

#: the region of skin no seed reaches, and its stiffness
OTHER_REGION = ("scalp_neck", 2.0)

#: each dental arch's incisor tip (lateral cephalogram): without it nothing measured that arch's teeth
INCISOR_TIPS = {"teeth_upper": "UIT", "teeth_lower": "LIT"}


@dataclass(frozen=True)
class SpringRules:
    """How soft-tissue springs are made (the paper's soft-tissue layer).

    From skull vertices sampled every ``sample_mm`` on the outer bone surface,
    a ray along the bone's outward normal; where it meets the skin within
    ``max_depth_mm`` before meeting bone again, a spring joins the bone vertex
    to the skin vertex nearest the hit. Its stiffness is the skin region's,
    scaled by ``depth_reference_mm`` / rest length (a column of tissue is
    softer the longer it is: springs in series).
    """

    sample_mm: float = 5.0
    max_depth_mm: float = 40.0
    depth_reference_mm: float = 10.0
    parts: tuple[str, ...] = ("cranium", "maxilla", "mandible")
    bone_clearance_mm: float = 1.0


SPRINGS = SpringRules()

#: Expression presets (the paper: "mostly cheek and forehead muscles"), as contraction
#: rates C_r in 0..1 of muscle *kinds* (both sides), after the FACS prototypes of the basic
#: emotions (Ekman & Friesen): smile AU6+12 (+13), anger AU4+5+7+23, sadness AU1+4+15
#: (+17), surprise AU1+2+5+26 (26 is the jaw drop, given in degrees).
EXPRESSIONS: dict[str, dict[str, object]] = {
    "smile": {"contractions": {"zygomaticus_major": 0.8, "orbicularis_oculi": 0.3, "levator_anguli_oris": 0.3,
                               "zygomaticus_minor": 0.2, "risorius": 0.2}, "jaw_opening_deg": 0.0},
    "anger": {"contractions": {"corrugator_supercilii": 0.8, "procerus": 0.6, "orbicularis_oculi": 0.4,
                               "orbicularis_oris": 0.6, "levator_labii_superioris": 0.2}, "jaw_opening_deg": 0.0},
    "sadness": {"contractions": {"frontalis": 0.4, "corrugator_supercilii": 0.5, "depressor_anguli_oris": 0.7,
                                 "mentalis": 0.4}, "jaw_opening_deg": 0.0},
    "surprise": {"contractions": {"frontalis": 0.9, "orbicularis_oculi": 0.0}, "jaw_opening_deg": 10.0},
}  # fmt: skip
