"""Small array helpers shared by the CT stages."""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import SimpleITK as sitk

__all__ = ["block_sums", "bounding_box", "cell_factors", "index_box", "index_to_lps", "itk_ball", "lps_to_index"]


def itk_ball(radius_xyz: tuple[int, int, int] | list[int]) -> np.ndarray:
    """The structuring element of ITK's ``FlatStructuringElement::Ball`` (SimpleITK's ``sitkBall``).

    The ellipsoid of semi-axes r + 0.5 voxels. For scipy.ndimage morphology with SimpleITK's kernel:
    the same masks 2-7x faster on two cores (sitk.BinaryErode on a 4 M-voxel grid: 0.29 s at
    radius 1, 0.30 s at (3, 3, 2); scipy 0.04, 0.13 s).

    Parameters
    ----------
    radius_xyz : tuple or list of 3 int
        The radius per axis in voxels, in SimpleITK's (x, y, z) order.

    Returns
    -------
    (2 rz + 1, 2 ry + 1, 2 rx + 1) bool ndarray
        The kernel, indexed (z, y, x).

    Examples
    --------
    >>> int(itk_ball((1, 1, 1)).sum())
    19
    """
    rx, ry, rz = (int(v) for v in radius_xyz)
    z, y, x = np.ogrid[-rz : rz + 1, -ry : ry + 1, -rx : rx + 1]
    return (z / (rz + 0.5)) ** 2 + (y / (ry + 0.5)) ** 2 + (x / (rx + 0.5)) ** 2 <= 1.0


def cell_factors(spacing_mm: Sequence[float], cell_mm: float) -> list[int]:
    """Whole voxels per axis in a working cell of about ``cell_mm`` (at least 1).

    Parameters
    ----------
    spacing_mm : sequence of float
        Voxel spacing per axis (mm), (z, y, x) for numpy arrays, (x, y, z) for SimpleITK.
    cell_mm : float
        The cell's edge (mm).

    Returns
    -------
    list of int
        ``round(cell_mm / spacing)`` per axis, at least 1, in the order of ``spacing_mm``.

    Examples
    --------
    >>> cell_factors((2.0, 0.5, 0.5), 1.0)
    [1, 2, 2]
    """
    return [max(1, int(v)) for v in np.round(cell_mm / np.asarray(spacing_mm, float))]


def block_sums(a: np.ndarray, factors: Sequence[int]) -> np.ndarray:
    """Integer sums of ``a`` over blocks of ``factors`` voxels (one per axis).

    Trailing voxels that fill no whole block are left out (pad ``a`` first to keep them). One strided
    add per offset within the block: 3-4x faster than summing a reshaped view, which converts every
    voxel to the sum's type first (0.19 vs 0.05 s for 26 M bool voxels in blocks of 1 x 2 x 2).

    Parameters
    ----------
    a : ndarray
        A bool or integer array (a (z, y, x) mask).
    factors : sequence of int
        Block size per axis of ``a``.

    Returns
    -------
    int32 ndarray
        Shape ``a.shape // factors``.

    Examples
    --------
    >>> block_sums(np.ones((2, 4, 4), bool), (1, 2, 2))[0]
    array([[4, 4],
           [4, 4]], dtype=int32)
    """
    n = [s // k for s, k in zip(a.shape, factors, strict=True)]
    sums = np.zeros(n, np.int32)
    for o in itertools.product(*(range(k) for k in factors)):
        sums += a[tuple(slice(i, i + m * k, k) for i, m, k in zip(o, n, factors, strict=True))]
    return sums


def bounding_box(mask: np.ndarray, margin: int = 2) -> tuple[slice, slice, slice] | None:
    """Index box around the True voxels of a (z, y, x) mask, grown by ``margin``.

    Expensive steps run on a part's box only with it.

    Parameters
    ----------
    mask : (Z, Y, X) bool ndarray
        The mask.
    margin : int, optional
        Voxels added on every side (clipped to the array).

    Returns
    -------
    tuple of 3 slice or None
        (z, y, x) slices; None when the mask is empty.
    """
    if not mask.any():
        return None
    out = []
    for ax in range(3):
        other = tuple(i for i in range(3) if i != ax)
        nz = np.nonzero(mask.any(axis=other))[0]
        out.append(slice(max(0, int(nz[0]) - margin), min(mask.shape[ax], int(nz[-1]) + margin + 1)))
    return out[0], out[1], out[2]


def index_box(bbox_xyz: tuple[int, ...], margin: int, shape_zyx: tuple[int, ...]) -> tuple[slice, slice, slice]:
    """A SimpleITK bounding box as (z, y, x) slices grown by ``margin`` voxels.

    Parameters
    ----------
    bbox_xyz : tuple of 6 int
        x, y, z start index, then x, y, z sizes (``LabelShapeStatisticsImageFilter.GetBoundingBox``).
    margin : int
        Voxels added on every side.
    shape_zyx : tuple of 3 int
        The array's shape, to clip to.

    Returns
    -------
    tuple of 3 slice
        (z, y, x) slices.
    """
    x0, y0, z0, nx, ny, nz = bbox_xyz
    lo, n = (z0, y0, x0), (nz, ny, nx)
    sl = [slice(max(0, lo[i] - margin), min(shape_zyx[i], lo[i] + n[i] + margin)) for i in range(3)]
    return sl[0], sl[1], sl[2]


def index_to_lps(image: sitk.Image, ijk: np.ndarray) -> np.ndarray:
    """Continuous voxel indices in (x, y, z) order -> LPS mm of ``image``'s grid.

    Parameters
    ----------
    image : SimpleITK.Image
        The grid (origin, spacing, direction).
    ijk : (N, 3) float ndarray
        Voxel indices, (x, y, z) order.

    Returns
    -------
    (N, 3) float64 ndarray
        Physical points, LPS mm.
    """
    origin = np.array(image.GetOrigin())
    spacing = np.array(image.GetSpacing())
    direction = np.array(image.GetDirection()).reshape(3, 3)
    return origin + (ijk * spacing) @ direction.T


def lps_to_index(image: sitk.Image, points_mm: np.ndarray) -> np.ndarray:
    """LPS mm -> continuous voxel indices in (x, y, z) order: :func:`index_to_lps` undone.

    The direction matrix is taken to be orthonormal.

    Parameters
    ----------
    image : SimpleITK.Image
        The grid.
    points_mm : (N, 3) float ndarray
        Physical points, LPS mm.

    Returns
    -------
    (N, 3) float64 ndarray
        Continuous voxel indices, (x, y, z) order.
    """
    origin = np.array(image.GetOrigin())
    spacing = np.array(image.GetSpacing())
    direction = np.array(image.GetDirection()).reshape(3, 3)
    return ((np.asarray(points_mm, float) - origin) @ direction) / spacing


def index_to_lps_axes(image: sitk.Image, zz: np.ndarray, yy: np.ndarray, xx: np.ndarray) -> np.ndarray:
    """:func:`index_to_lps` of integer voxel indices given per axis.

    Sums of three per-axis lookups instead of an (N, 3) product: for the millions of voxels of a
    mask, 2-3x cheaper and without the (N, 3) index array.

    Parameters
    ----------
    image : SimpleITK.Image
        The grid.
    zz, yy, xx : (N,) int ndarray
        The voxels' z, y and x indices (as ``np.nonzero`` of a (z, y, x) mask gives them).

    Returns
    -------
    (N, 3) float64 ndarray
        The voxel centres, LPS mm.
    """
    origin = np.array(image.GetOrigin())
    step = np.array(image.GetDirection()).reshape(3, 3) * np.array(image.GetSpacing())  # column j: axis j
    size = image.GetSize()
    out = np.empty((len(xx), 3))
    for k in range(3):
        lut = [step[k, j] * np.arange(size[j]) for j in range(3)]
        out[:, k] = origin[k] + lut[0][xx] + lut[1][yy] + lut[2][zz]
    return out
