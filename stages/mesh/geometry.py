"""Per-face and per-vertex geometry of triangle meshes (numpy, vectorised)."""

from __future__ import annotations

import numpy as np

from pipeline.data import Mesh

__all__ = ["face_areas", "face_normals", "grid_subsample", "vertex_normals"]


def face_normals(m: Mesh) -> np.ndarray:
    """Area-weighted face normals (M, 3): the cross product, length = 2 × area (mm²)."""
    v, f = m.vertices_mm, m.faces
    return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])


def face_areas(m: Mesh) -> np.ndarray:
    """Face areas (M,) in mm²."""
    return 0.5 * np.linalg.norm(face_normals(m), axis=1)


def vertex_normals(m: Mesh) -> np.ndarray:
    """Unit vertex normals (N, 3): area-weighted mean of the adjacent face normals."""
    fn = face_normals(m)
    nv = m.n_vertices
    idx = m.faces.ravel()
    w = np.repeat(fn, 3, axis=0)
    n = np.column_stack([np.bincount(idx, weights=w[:, k], minlength=nv) for k in range(3)])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.maximum(length, 1e-12)


def grid_subsample(points_mm: np.ndarray, cell_mm: float) -> np.ndarray:
    """Indices of one point per occupied cubic cell of side ``cell_mm`` (the first met), sorted."""
    if len(points_mm) == 0:
        return np.zeros(0, np.int64)
    keys = np.floor(np.asarray(points_mm) / cell_mm).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]  # one int per cell: 1-D unique is fast
    _, idx = np.unique(flat, return_index=True)
    return np.sort(idx)
