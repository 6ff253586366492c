"""Rasterise the phantom's SDF parts onto a CT grid: labels and partial-volume HU.

Hierarchical evaluation, slab by slab: each part is evaluated at the centres
of cells of 8³ voxels; a cell whose distance to every level set that matters
(the surface, and for bone the cortical/cancellous depth, for skin the fat
layer) exceeds its half-diagonal keeps that value for all its voxels, the
others are split in eight and evaluated again, down to single voxels. Voxels
cut by a surface are then supersampled (``supersample``³ points) and their HU
is the mean over the sub-points: partial volume as a scanner's finite voxel
produces it.

Each part is evaluated on its own (its distances per slab, and its exact
sub-samples where its surface may cut a voxel), so a process keeps the
anatomy's parts per grid and pose and a variant that only adds parts (metal,
braces, a table, neck bones) or changes the imaging evaluates only its own
(``_PART_CACHE``); every voxel's value depends only on its own points, so the
result is the same, voxel for voxel, either way.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from sample_volumes.anatomy import Anatomy
from sample_volumes.sdf import SDF, Grid

__all__ = ["HU", "LABEL_OF", "Raster", "clear_raster_cache", "rasterize"]

# label values (pipeline.data.TISSUE_LABELS); earlier in this dict wins where parts overlap
LABEL_OF = {
    "metal": 8,
    "teeth_upper": 5,
    "teeth_lower": 6,
    "mandible": 4,
    "maxilla": 3,
    "cranium": 2,
    "neck_bones": 10,
    "air_cavity": 7,
    "skin": 1,
}
PRIORITY = list(LABEL_OF)
# parts with a cortex over cancellous bone, in the order their HU are written (later wins); neck_bones
# is an extra part, only in the 'neck' variant
CORTICAL_PARTS = ("neck_bones", "cranium", "maxilla", "mandible")
# Blended, warped and variably offset SDFs are not exact distances: their values change
# up to ~1.8 mm per mm (the soft-tissue depth field alone adds up to 0.8): margin on every bound.
LIPSCHITZ = 2.0


@dataclass(frozen=True)
class HU:
    """Hounsfield units per tissue (typical clinical values)."""

    air: float = -1000.0
    fat: float = -100.0
    soft: float = 40.0
    cancellous: float = 350.0
    cortical_cranium: float = 1400.0
    cortical_jaw: float = 1300.0
    enamel: float = 2500.0
    metal: float = 3500.0
    table: float = 300.0  # carbon-fibre head-rest: above the bone threshold on purpose
    # depth window (mm under the skin surface) of the subcutaneous fat layer
    fat_from_mm: float = 1.5
    fat_to_mm: float = 5.0


@dataclass
class Raster:
    """Labels (z, y, x) uint8 and HU (z, y, x) float32 on a grid."""

    labels_zyx: np.ndarray
    hu_zyx: np.ndarray
    grid: Grid


def _hu_at(d: dict[str, np.ndarray], cortical_mm: float, hu: HU) -> np.ndarray:
    """HU at points from the part distances there (all arrays (N,))."""
    n = len(next(iter(d.values())))
    out = np.full(n, hu.air, np.float32)
    skin = d["skin"]
    inside = skin < 0
    if "table" in d:
        out[(d["table"] < 0) & ~inside] = hu.table
    depth = -skin
    out[inside] = hu.soft
    out[inside & (depth > hu.fat_from_mm) & (depth < hu.fat_to_mm)] = hu.fat
    # later assignments override earlier ones: lowest priority first
    out[d["air_cavity"] < 0] = hu.air
    for part in CORTICAL_PARTS:
        if part not in d:
            continue
        cort = hu.cortical_cranium if part == "cranium" else hu.cortical_jaw
        m = d[part] < 0
        out[m] = np.where(d[part][m] > -cortical_mm, cort, hu.cancellous)
    for part in ("teeth_lower", "teeth_upper"):
        if part in d:  # none in an edentulous head
            out[d[part] < 0] = hu.enamel
    if "metal" in d:
        out[d["metal"] < 0] = hu.metal
    return out


def _labels_at(d: dict[str, np.ndarray]) -> np.ndarray:
    n = len(next(iter(d.values())))
    lab = np.zeros(n, np.uint8)
    for part in reversed(PRIORITY):
        if part in d:
            lab[d[part] < 0] = LABEL_OF[part]
    return lab


def _levels(part: str, cortical_mm: float, hu: HU) -> np.ndarray:
    """The distance values at which a part's HU or label changes."""
    if part == "skin":
        return np.array([0.0, -hu.fat_from_mm, -hu.fat_to_mm])
    if part in CORTICAL_PARTS:
        return np.array([0.0, -cortical_mm])
    return np.array([0.0])


def _near(d: np.ndarray, levels: np.ndarray, radius: float) -> np.ndarray:
    return np.min(np.abs(d[:, None] - levels[None, :]), axis=1) <= radius


def _hier_eval(
    sdf: SDF,
    to_world: Callable[[np.ndarray], np.ndarray],
    shape_zyx: tuple[int, int, int],
    z0: int,
    voxel_diag: float,
    levels: np.ndarray,
    top: int = 8,
    margin: float | None = None,
) -> np.ndarray:
    """Distances of one part at every voxel of a slab, exact where it matters.

    ``to_world`` maps continuous (x, y, z) voxel indices to head-frame points.
    Values are exact wherever they may lie within ``margin`` (default: one
    voxel diagonal, mm) of a level; elsewhere a voxel gets its cell centre's
    value, which is on the same side of every level. A single plane
    (``shape_zyx[0] == 1``) works too.
    """
    margin = voxel_diag if margin is None else margin
    nz, ny, nx = shape_zyx
    out = np.empty(nz * ny * nx)
    cz, cy, cx = np.meshgrid(np.arange(0, nz, top), np.arange(0, ny, top), np.arange(0, nx, top), indexing="ij")
    cells = np.stack([cx.ravel(), cy.ravel(), cz.ravel()], axis=1)  # cell corner (x, y, z), slab-local
    size = top
    while len(cells):
        centre = cells + (size - 1) / 2.0
        d = sdf.eval_bounded(to_world(centre + (0, 0, z0)))
        if size == 1:
            out[(cells[:, 2] * ny + cells[:, 1]) * nx + cells[:, 0]] = d
            break
        # a cell is resolved further if any of its voxels may lie within one voxel
        # diagonal of a level set: interpolation across a surface needs exact
        # values on both sides of it
        near = _near(d, levels, LIPSCHITZ * 0.5 * size * voxel_diag + margin)
        far = ~near
        if far.any():
            o = np.stack(np.meshgrid(*[np.arange(size)] * 3, indexing="ij"), -1).reshape(-1, 3)
            vox = cells[far][:, None, :] + o[None, :, :]
            val = np.broadcast_to(d[far][:, None], vox.shape[:2])
            ok = (vox[..., 0] < nx) & (vox[..., 1] < ny) & (vox[..., 2] < nz)
            v = vox[ok]
            out[(v[:, 2] * ny + v[:, 1]) * nx + v[:, 0]] = val[ok]
        half = size // 2
        kids = np.stack(np.meshgrid(*[np.arange(2)] * 3, indexing="ij"), -1).reshape(-1, 3) * half
        cells = (cells[near][:, None, :] + kids[None, :, :]).reshape(-1, 3)
        cells = cells[(cells[:, 0] < nx) & (cells[:, 1] < ny) & (cells[:, 2] < nz)]
        size = half
    return out


# Per-part slab results kept for reuse: variants of one anatomy on one grid (the artefact variants, a
# test session) share every anatomy part's distances and sub-samples, and only the variant's own
# parts (metal, table, neck bones) are evaluated. Keyed by value (anatomy shape, part, grid, pose,
# supersampling, levels); only for grids up to MAX_CACHED_VOXELS (8 bytes per voxel and part).
_PART_CACHE: OrderedDict[tuple, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = OrderedDict()
_PART_CACHE_ENTRIES = 20  # two anatomies' or grids' parts (~30 MB each on the bundled grid)
MAX_CACHED_VOXELS = 4_000_000


def clear_raster_cache() -> None:
    """Forget the cached part rasters (:func:`rasterize` recomputes everything)."""
    _PART_CACHE.clear()


def _part_slab(
    sdf: SDF,
    idx_to_head: Callable[[np.ndarray], np.ndarray],
    shape_zyx: tuple[int, int, int],
    z0: int,
    voxel_diag: float,
    levels: np.ndarray,
    offs: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One part on one slab: distances at the voxels (N,), the slab-local indices of the voxels its
    surface may cut (C,) and its exact distances at their sub-samples (C, len(offs))."""
    d = _hier_eval(sdf, idx_to_head, shape_zyx, z0, voxel_diag, levels)
    if len(offs) == 1:
        return d, np.zeros(0, np.int64), np.zeros((0, 1))
    # voxels that the part's surface passes through get partial volume (internal boundaries such as
    # cortical/cancellous are left sharp: cheaper, and no surface is extracted from them)
    cut = np.nonzero(np.abs(d) <= LIPSCHITZ * 0.5 * voxel_diag)[0]
    _, ny, nx = shape_zyx
    zz, rem = np.divmod(cut, ny * nx)
    yy, xx = np.divmod(rem, nx)
    # chunks of nearby voxels: most SDF nodes then see all or none of a chunk's points inside their
    # boxes and skip the per-point masking
    order = np.lexsort((cut, xx // 16, yy // 16, zz // 8))
    sub = np.empty((len(cut), len(offs)))
    for chunk in np.array_split(order, max(1, len(order) // 4000)):
        if not len(chunk):
            continue
        ijk = np.stack([xx[chunk], yy[chunk], zz[chunk] + z0], axis=1).astype(np.float64)
        pts = idx_to_head((ijk[:, None, :] + offs[None, :, :]).reshape(-1, 3))
        sub[chunk] = sdf.eval_bounded(pts).reshape(len(chunk), len(offs))
    return d, cut, sub


def rasterize(
    anatomy: Anatomy,
    grid: Grid,
    *,
    to_head: np.ndarray | None = None,
    head_shift_mm: np.ndarray | None = None,
    hu: HU = HU(),
    supersample: int = 3,
    slab: int = 16,
    extra_parts: dict[str, SDF] | None = None,
) -> Raster:
    """Labels and HU of the anatomy on ``grid``.

    Parameters
    ----------
    to_head : (3, 3) rotation taking head-frame vectors to scanner LPS (head
        pose); identity when None.
    head_shift_mm : position of the head-frame origin in scanner LPS.
    extra_parts : more SDFs (``metal``) evaluated like the anatomy's parts.

    The anatomy's parts are evaluated once per anatomy shape, grid and pose in a
    process (see ``_PART_CACHE``); the result is the same as without the cache.
    """
    R = np.eye(3) if to_head is None else np.asarray(to_head, float)
    t = np.zeros(3) if head_shift_mm is None else np.asarray(head_shift_mm, float)
    parts = dict(anatomy.parts)
    if extra_parts:
        parts.update(extra_parts)
    nx, ny, nz = grid.size_xyz
    sp = np.asarray(grid.spacing_mm, float)
    org = np.asarray(grid.origin_mm, float)
    voxel_diag = float(np.linalg.norm(sp))
    cortical = anatomy.shape.cortical_mm
    levels = {k: _levels(k, cortical, hu) for k in parts}
    labels = np.zeros((nz, ny, nx), np.uint8)
    hu_out = np.zeros((nz, ny, nx), np.float32)

    def scan_to_head(p: np.ndarray) -> np.ndarray:
        return (p - t) @ R  # row-vector form of R^T (p - t)

    def idx_to_head(ijk: np.ndarray) -> np.ndarray:
        return scan_to_head(org + ijk * sp)

    s = supersample
    offs = (np.stack(np.meshgrid(*[np.arange(s)] * 3, indexing="ij"), -1).reshape(-1, 3) + 0.5) / s - 0.5
    slabs = [(z0, min(nz, z0 + slab)) for z0 in range(0, nz, slab)]

    def slab_of(name: str, sdf: SDF, z0: int, z1: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return _part_slab(sdf, idx_to_head, (z1 - z0, ny, nx), z0, voxel_diag, levels[name], offs)

    cached: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    if nx * ny * nz <= MAX_CACHED_VOXELS:
        for name, sdf in anatomy.parts.items():
            if name in (extra_parts or {}):  # replaced by the caller's own
                continue
            key = (anatomy.shape, name, grid, R.tobytes(), t.tobytes(), s, slab, levels[name].tobytes())
            if key not in _PART_CACHE:
                _PART_CACHE[key] = [slab_of(name, sdf, z0, z1) for z0, z1 in slabs]
                while len(_PART_CACHE) > _PART_CACHE_ENTRIES:
                    _PART_CACHE.popitem(last=False)
            _PART_CACHE.move_to_end(key)
            cached[name] = _PART_CACHE[key]
    for k, (z0, z1) in enumerate(slabs):
        # uncached parts (the variant's own; all of them on a large grid) slab by slab: memory for one slab
        per_slab = {
            name: cached[name][k] if name in cached else slab_of(name, sdf, z0, z1) for name, sdf in parts.items()
        }
        shape = (z1 - z0, ny, nx)
        dist = {name: per_slab[name][0] for name in parts}
        lab = _labels_at(dist)
        h = _hu_at(dist, cortical, hu)
        if s > 1:
            cuts = {name: per_slab[name][1] for name in parts}
            idx = np.unique(np.concatenate(list(cuts.values())))
            for chunk in np.array_split(idx, max(1, len(idx) // 20000)):
                if not len(chunk):
                    continue
                dsub = {}
                for name in parts:
                    # parts that do not cross this voxel keep their centre value
                    dd = np.repeat(dist[name][chunk], len(offs)).reshape(len(chunk), len(offs))
                    cut, sub = cuts[name], per_slab[name][2]
                    if len(cut):
                        pos = np.minimum(np.searchsorted(cut, chunk), len(cut) - 1)
                        hit = cut[pos] == chunk
                        dd[hit] = sub[pos[hit]]
                    dsub[name] = dd.ravel()
                h[chunk] = _hu_at(dsub, cortical, hu).reshape(len(chunk), -1).mean(1)
        labels[z0:z1] = lab.reshape(shape)
        hu_out[z0:z1] = h.reshape(shape)
    return Raster(labels, hu_out, grid)
