"""What drives the network: muscle contractions, bone-part motions (the jaw), gravity.

Jaw (the paper: "rotation angles about each axis, translations along each
axis"): the opening is a rotation about the condylar axis, the line through
the two condylia (``Co_L``, ``Co_R``), positive opening the mouth; then extra
rotations about the head frame's x, y, z through the condylar midpoint, then
a translation along the head axes (x left, y posterior, z up). The mandible
and the lower teeth move together.

Gravity (eq. 1's m·g) acts in the head frame for a posture: ``upright``
(down is −z), ``supine`` (lying on the back, as in the CT scanner: down is
+y, posterior), ``prone`` (−y), ``none``. The captured shape is the
equilibrium in the posture it was captured in (a CT is supine, photos and
scans upright), so the load applied is the *difference* between the
simulated and the captured posture's gravity: simulating the capture
posture moves nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.data import HeadModel
from stages.physics.network import GRAVITY_MM_S2, Network

__all__ = [
    "JAW_PARTS",
    "Loads",
    "apply_rigid",
    "capture_posture",
    "frame_axes",
    "gravity_lps",
    "head_coords",
    "jaw_transform",
    "node_positions",
]

JAW_PARTS = ("mandible", "teeth_lower")

_DOWN = {"upright": (0.0, 0.0, -1.0), "supine": (0.0, 1.0, 0.0), "prone": (0.0, -1.0, 0.0), "none": (0.0, 0.0, 0.0)}


def frame_axes(model: HeadModel) -> tuple[np.ndarray, np.ndarray]:
    """The model's head frame as an origin and a rotation.

    Parameters
    ----------
    model : HeadModel
        The model; without a frame, LPS itself.

    Returns
    -------
    origin : (3,) float64 ndarray
        The head frame's origin (LPS mm).
    R : (3, 3) float64 ndarray
        Rows: the head axes x, y, z in LPS.
    """
    if model.frame is None:
        return np.zeros(3), np.eye(3)
    f = model.frame
    return np.asarray(f["origin_mm"], float), np.array([f["x"], f["y"], f["z"]], float)


def apply_rigid(T: np.ndarray, points_mm: np.ndarray) -> np.ndarray:
    """Points moved by a 4×4 rigid motion, or each by its own motion.

    Parameters
    ----------
    T : (4, 4) or (K, 4, 4) float ndarray
        The motion(s), homogeneous.
    points_mm : (K, 3) float ndarray
        Points (mm).

    Returns
    -------
    (K, 3) float64 ndarray
        The moved points (mm).

    Examples
    --------
    >>> T = np.eye(4); T[:3, 3] = [0.0, 0.0, 5.0]
    >>> apply_rigid(T, np.array([[1.0, 2.0, 3.0]]))
    array([[1., 2., 8.]])
    """
    p = np.asarray(points_mm, float)
    if T.ndim == 3:
        return np.einsum("kij,kj->ki", T[:, :3, :3], p) + T[:, :3, 3]
    return p @ T[:3, :3].T + T[:3, 3]


def head_coords(model: HeadModel, p_lps: np.ndarray) -> np.ndarray:
    """LPS points -> head-frame coordinates (x left, y posterior, z up).

    Parameters
    ----------
    model : HeadModel
        The model whose frame is used.
    p_lps : (..., 3) float ndarray
        Points in LPS (mm).

    Returns
    -------
    (..., 3) float64 ndarray
        The points in the head frame (mm).
    """
    o, R = frame_axes(model)
    return (np.asarray(p_lps) - o) @ R.T


def capture_posture(model: HeadModel) -> str:
    """The posture the model's shape was captured in: supine for CT, upright otherwise.

    Parameters
    ----------
    model : HeadModel
        The model (its ``route``).

    Returns
    -------
    {'supine', 'upright'}
        The posture.
    """
    return "supine" if model.route == "ct" else "upright"


def gravity_lps(model: HeadModel, posture: str, reference: str = "auto") -> np.ndarray:
    """The gravity load in LPS: g(posture) − g(reference posture).

    Parameters
    ----------
    model : HeadModel
        The model (its frame, and its route for the capture posture).
    posture : {'upright', 'supine', 'prone', 'none'}
        The simulated posture; ``none`` applies no gravity load.
    reference : str, optional
        The posture the shape is at rest in; ``auto``: :func:`capture_posture`.

    Returns
    -------
    (3,) float64 ndarray
        Acceleration (mm/s²), LPS.

    Raises
    ------
    ValueError
        An unknown posture.
    """
    ref = capture_posture(model) if reference == "auto" else reference
    if posture not in _DOWN or ref not in _DOWN:
        raise ValueError(f"posture must be one of {sorted(_DOWN)}")
    _, R = frame_axes(model)
    if posture == "none":
        return np.zeros(3)
    g_head = GRAVITY_MM_S2 * (np.asarray(_DOWN[posture]) - np.asarray(_DOWN[ref]))
    return g_head @ R  # head-frame vector -> LPS


def _rotation(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * K + (1 - np.cos(angle_rad)) * (K @ K)


def condylar_axis(model: HeadModel) -> tuple[np.ndarray, np.ndarray]:
    """The jaw's opening axis: through the condyles, toward the left one.

    From ``Co_L`` and ``Co_R`` when the model has them; else the top-back of the mandible (its
    highest 2 % of vertices in the head frame) with the head's x axis; else the head frame's origin
    and x axis.

    Parameters
    ----------
    model : HeadModel
        The model.

    Returns
    -------
    pivot : (3,) float64 ndarray
        A point on the axis (LPS mm): the condyles' midpoint.
    axis : (3,) float64 ndarray
        Unit direction toward the left condyle (LPS).
    """
    o, R = frame_axes(model)
    if "Co_L" in model.landmarks and "Co_R" in model.landmarks:
        a = np.asarray(model.landmarks["Co_L"].position_mm)
        b = np.asarray(model.landmarks["Co_R"].position_mm)
        return 0.5 * (a + b), (a - b) / np.linalg.norm(a - b)
    if "mandible" in model.skull:  # no condyle landmarks: the top-back of the mandible, head x axis
        v = model.skull["mandible"].vertices_mm
        h = (v - o) @ R.T
        top = v[h[:, 2] >= np.quantile(h[:, 2], 0.98)].mean(axis=0)
        return top, R[0]
    return o, R[0]


def jaw_transform(
    model: HeadModel,
    opening_deg: float = 0.0,
    rotation_deg: tuple[float, float, float] = (0.0, 0.0, 0.0),
    translation_mm: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> np.ndarray:
    """The mandible's rigid motion in LPS (see module docstring).

    Parameters
    ----------
    model : HeadModel
        The model (its condyles and head frame).
    opening_deg : float, optional
        Rotation about the condylar axis (deg; positive opens the mouth).
    rotation_deg : tuple of 3 float, optional
        Extra rotations about the head frame's x, y, z through the condylar midpoint (deg).
    translation_mm : tuple of 3 float, optional
        Translation along the head axes x (left), y (posterior), z (up) (mm).

    Returns
    -------
    (4, 4) float64 ndarray
        The homogeneous motion (LPS mm).

    Examples
    --------
    >>> T = jaw_transform(model, opening_deg=15.0)  # doctest: +SKIP
    >>> chin = apply_rigid(T, model.skull["mandible"].vertices_mm)  # doctest: +SKIP
    """
    _, R = frame_axes(model)
    pivot, axis = condylar_axis(model)
    # positive rotation about the left-pointing axis takes the chin down and back
    rot = _rotation(axis, np.radians(opening_deg))
    for i in range(3):
        if rotation_deg[i]:
            rot = _rotation(R[i], np.radians(rotation_deg[i])) @ rot
    T = np.eye(4)
    T[:3, :3] = rot
    T[:3, 3] = pivot - rot @ pivot + np.asarray(translation_mm, float) @ R
    return T


@dataclass(frozen=True)
class Loads:
    """Loads at one instant: contractions (M,), part name -> 4×4 rigid motion, gravity (3,) mm/s²."""

    contractions: np.ndarray
    part_motion: dict[str, np.ndarray] = field(default_factory=dict)
    gravity_mm_s2: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def scaled(self, f: float) -> Loads:
        """The loads a fraction ``f`` of the way from rest (rotations by angle, translations linearly).

        Each motion's rotation keeps its fixed point (the pivot) where it is.

        Parameters
        ----------
        f : float
            The fraction (0: rest, 1: these loads).

        Returns
        -------
        Loads
            Scaled contractions, motions and gravity.
        """
        motions = {}
        for part, T in self.part_motion.items():
            rv = Rotation.from_matrix(T[:3, :3]).as_rotvec()
            M = np.eye(4)
            M[:3, :3] = Rotation.from_rotvec(f * rv).as_matrix()
            # keep the motion's fixed point (the pivot) where it is: solve (I − R) p = t for p
            p = np.linalg.lstsq(np.eye(3) - T[:3, :3], T[:3, 3], rcond=None)[0] if np.any(rv) else np.zeros(3)
            t_rest = T[:3, 3] - (p - T[:3, :3] @ p)  # the translation beyond the rotation about p
            M[:3, 3] = p - M[:3, :3] @ p + f * t_rest
            motions[part] = M
        return Loads(f * self.contractions, motions, f * self.gravity_mm_s2)


def node_positions(net: Network, x: np.ndarray, loads: Loads) -> np.ndarray:
    """``x`` with every kinematic node placed by its part's motion (a copy).

    Kinematic nodes of a part without a motion are put back at rest.

    Parameters
    ----------
    net : Network
        The network.
    x : (N, 3) float ndarray
        Node positions (LPS mm).
    loads : Loads
        The loads whose part motions place the bone nodes.

    Returns
    -------
    (N, 3) float64 ndarray
        The positions, free nodes unchanged.
    """
    x = x.copy()
    kin = ~net.free
    x[kin] = net.x0_mm[kin]
    for part, T in loads.part_motion.items():
        if part not in net.parts:
            continue
        sel = net.node_part == net.parts.index(part)
        x[sel] = apply_rigid(T, net.x0_mm[sel])
    return x
