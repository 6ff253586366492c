"""Cephalostat geometry: where the point source, the subject and the film are (the paper's X-ray route).

Frame: the **cephalostat frame**, millimetres, with the LPS axes of the head
frame: origin half-way between the ear rods, x along the ear-rod axis to the
patient's left, y posterior, z up. A head held by ear rods with its
Frankfort plane horizontal has this frame as its head frame; the 3D
cephalometry re-derives the true Frankfort frame from Po and Or afterwards.

Standard cephalostat (the defaults): the lateral source lies ``L1`` from the
mid-sagittal plane on the patient's right (x = -L1), the film at x = L2 - L1;
the PA source lies behind the head (y = +L1), the film in front at
y = -(L2 - L1). The central ray of each view passes through the ear rods, so
the ear rods' image is the principal point. A sidecar may give any other
geometry (source, film point, film axes), e.g. the phantom's.

Pixels: (column, row), origin at the top-left pixel's centre; rows run down.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

__all__ = ["CephView", "rotation_x", "standard_view"]

View = Literal["lateral", "pa"]

# Standard cephalostat distances (the paper: 5 ft source to mid-sagittal plane, film 15 cm beyond).
DEFAULT_SOURCE_MIDSAGITTAL_MM = 1524.0
DEFAULT_SOURCE_FILM_MM = 1674.0


def rotation_x(theta_deg: float) -> np.ndarray:
    """Rotation about the ear-rod (x) axis by ``theta_deg`` (right-handed).

    Parameters
    ----------
    theta_deg : float
        The angle (deg).

    Returns
    -------
    (3, 3) float64 ndarray
        The rotation matrix.

    Examples
    --------
    >>> rotation_x(90.0).round(3)
    array([[ 1.,  0.,  0.],
           [ 0.,  0., -1.],
           [ 0.,  1.,  0.]])
    """
    t = np.radians(theta_deg)
    c, s = np.cos(t), np.sin(t)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


@dataclass(frozen=True)
class CephView:
    """One view's projection: source, film plane and pixel grid, in the cephalostat frame.

    Attributes
    ----------
    view : {'lateral', 'pa'}
        The view.
    source_mm : tuple of 3 float
        The point source (mm, cephalostat frame).
    film_point_mm : tuple of 3 float
        The film point imaged at ``center_px`` (mm).
    u, v : tuple of 3 float
        Unit film axes along increasing columns and rows.
    pixel_mm : tuple of 2 float
        (column, row) pixel spacing at the film, mm.
    center_px : tuple of 2 float
        (column, row) of ``film_point_mm``.

    Examples
    --------
    >>> v = standard_view("lateral", (0.1, 0.1), (1000.0, 800.0))
    >>> v.source_film_mm
    1674.0
    >>> v.project(np.array([[0.0, -50.0, 0.0]])).round(2)
    array([[1549.21,  800.  ]])
    """

    view: View
    source_mm: tuple[float, float, float]
    film_point_mm: tuple[float, float, float]
    u: tuple[float, float, float]
    v: tuple[float, float, float]
    pixel_mm: tuple[float, float]
    center_px: tuple[float, float]

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.u, self.v)
        return n / np.linalg.norm(n)

    @property
    def source_film_mm(self) -> float:
        """Distance of the source from the film plane (L2)."""
        return float(abs((np.subtract(self.film_point_mm, self.source_mm)) @ self.normal))

    def project(self, points_mm: np.ndarray, rotation: np.ndarray | None = None) -> np.ndarray:
        """Central projection of points to pixels.

        Parameters
        ----------
        points_mm : (N, 3) float ndarray
            Points in the cephalostat frame (mm).
        rotation : (3, 3) float ndarray, optional
            The head's rotation in this view about the ear rods (the PA θ of eq. 4): the subject point is
            ``rotation @ p``.

        Returns
        -------
        (N, 2) float64 ndarray
            (column, row) px.
        """
        p = np.asarray(points_mm, float).reshape(-1, 3)
        if rotation is not None:
            p = p @ np.asarray(rotation).T
        s, f0, n = np.asarray(self.source_mm), np.asarray(self.film_point_mm), self.normal
        d = p - s
        t = ((f0 - s) @ n) / (d @ n)
        hit = s + d * t[:, None] - f0
        col = self.center_px[0] + (hit @ np.asarray(self.u)) / self.pixel_mm[0]
        row = self.center_px[1] + (hit @ np.asarray(self.v)) / self.pixel_mm[1]
        return np.stack([col, row], axis=1)

    def film_mm(self, px: np.ndarray) -> np.ndarray:
        """Film points of pixels.

        Parameters
        ----------
        px : (N, 2) float ndarray
            (column, row) px.

        Returns
        -------
        (N, 3) float64 ndarray
            The points on the film plane (mm, cephalostat frame).
        """
        q = np.asarray(px, float).reshape(-1, 2)
        return (
            np.asarray(self.film_point_mm)
            + ((q[:, 0] - self.center_px[0]) * self.pixel_mm[0])[:, None] * np.asarray(self.u)
            + ((q[:, 1] - self.center_px[1]) * self.pixel_mm[1])[:, None] * np.asarray(self.v)
        )

    def point_at_depth(self, px: np.ndarray, axis: int, value_mm: np.ndarray | float) -> np.ndarray:
        """The points on the rays of pixels ``px`` whose coordinate ``axis`` equals ``value_mm``.

        This is the de-magnification of the paper's eqs. 3 and 5: a point at depth
        ``k`` from the source's reference plane is magnified by L2 / (L1 + k).

        Parameters
        ----------
        px : (N, 2) float ndarray
            (column, row) px.
        axis : int
            The cephalostat axis fixed (0: x, the lateral view's depth; 1: y, the PA view's).
        value_mm : float or (N,) float ndarray
            The coordinate on that axis (mm).

        Returns
        -------
        (N, 3) float64 ndarray
            The points (mm, cephalostat frame).

        Examples
        --------
        >>> v = standard_view("lateral", (0.1, 0.1), (1000.0, 800.0))
        >>> v.point_at_depth(v.project(np.array([[0.0, -50.0, 0.0]])), 0, 0.0).round(6)
        array([[  0., -50.,   0.]])
        """
        film = self.film_mm(px)
        s = np.asarray(self.source_mm)
        d = film - s
        t = (np.broadcast_to(np.asarray(value_mm, float), (len(film),)) - s[axis]) / d[:, axis]
        return s + d * t[:, None]

    def to_dict(self) -> dict[str, Any]:
        """The view as JSON-ready data (a cephalogram's ``geometry``).

        Returns
        -------
        dict
            ``view``, ``source_mm``, ``film_point_mm``, ``u``, ``v``, ``pixel_mm``, ``center_px`` as lists.
        """
        return {
            "view": self.view,
            "source_mm": list(self.source_mm),
            "film_point_mm": list(self.film_point_mm),
            "u": list(self.u),
            "v": list(self.v),
            "pixel_mm": list(self.pixel_mm),
            "center_px": list(self.center_px),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CephView:
        """Read back :meth:`to_dict`'s data (a cephalogram's ``geometry``).

        Parameters
        ----------
        d : dict
            ``view``, ``source_mm``, ``film_point_mm``, ``u``, ``v``, ``pixel_mm``, ``center_px``.

        Returns
        -------
        CephView
            The view.
        """
        return cls(
            d["view"],
            tuple(float(a) for a in d["source_mm"]),  # type: ignore[arg-type]
            tuple(float(a) for a in d["film_point_mm"]),  # type: ignore[arg-type]
            tuple(float(a) for a in d["u"]),  # type: ignore[arg-type]
            tuple(float(a) for a in d["v"]),  # type: ignore[arg-type]
            tuple(float(a) for a in d["pixel_mm"]),  # type: ignore[arg-type]
            tuple(float(a) for a in d["center_px"]),  # type: ignore[arg-type]
        )


def standard_view(
    view: View,
    pixel_mm: tuple[float, float],
    ear_rod_px: tuple[float, float],
    source_midsagittal_mm: float = DEFAULT_SOURCE_MIDSAGITTAL_MM,
    source_film_mm: float = DEFAULT_SOURCE_FILM_MM,
    face_toward: Literal["right", "left"] = "right",
) -> CephView:
    """A standard cephalostat view whose central ray passes through the ear rods.

    The lateral source lies L1 on the patient's right (x = -L1), its film at x = L2 - L1; the PA
    source behind the head (y = +L1), its film in front (y = -(L2 - L1)); rows run down (-z).
    PA images are displayed as if facing the patient: the patient's left (+x) toward increasing
    columns.

    Parameters
    ----------
    view : {'lateral', 'pa'}
        The view.
    pixel_mm : tuple of 2 float
        (column, row) pixel spacing at the film (mm).
    ear_rod_px : tuple of 2 float
        (column, row) of the ear rods' image, the principal point.
    source_midsagittal_mm : float, optional
        L1: source to mid-sagittal plane (mm).
    source_film_mm : float, optional
        L2: source to film (mm).
    face_toward : {'right', 'left'}, optional
        Lateral only: the side of the image the face is on (right: anterior = increasing columns).

    Returns
    -------
    CephView
        The view's projection.

    Raises
    ------
    ValueError
        L2 is not beyond L1.

    Examples
    --------
    >>> standard_view("pa", (0.1, 0.1), (1000.0, 1200.0)).source_mm
    (0.0, 1524.0, 0.0)
    """
    L1, L2 = source_midsagittal_mm, source_film_mm
    if L2 <= L1:
        raise ValueError(f"source-film distance {L2} mm must exceed source-mid-sagittal distance {L1} mm")
    if view == "lateral":
        src, film0 = (-L1, 0.0, 0.0), (L2 - L1, 0.0, 0.0)
        u = (0.0, -1.0, 0.0) if face_toward == "right" else (0.0, 1.0, 0.0)
    else:
        src, film0 = (0.0, L1, 0.0), (0.0, -(L2 - L1), 0.0)
        u = (1.0, 0.0, 0.0)
    return CephView(view, src, film0, u, (0.0, 0.0, -1.0), pixel_mm, ear_rod_px)
