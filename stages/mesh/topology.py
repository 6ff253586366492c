"""Topology checks and small repairs for triangle meshes (numpy/scipy, vectorised).

``mesh_report`` says whether a surface is closed (no boundary edges),
manifold (every edge in exactly two faces, every vertex a single fan),
consistently oriented (every directed edge used once) and outward-facing
(positive enclosed volume). The runner records the report in ``run.json``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from pipeline.data import Mesh

__all__ = [
    "MeshReport",
    "component_labels",
    "flip_faces",
    "keep_large_pieces",
    "mesh_report",
    "nonmanifold_vertex_ids",
    "orient_coherently",
    "signed_volume_mm3",
]


@dataclass(frozen=True)
class MeshReport:
    """Topology and size of a surface; ``ok`` = closed, manifold, oriented, outward."""

    n_vertices: int
    n_faces: int
    n_components: int
    boundary_edges: int
    nonmanifold_edges: int
    nonmanifold_vertices: int
    misoriented_edges: int
    unreferenced_vertices: int
    degenerate_faces: int
    volume_mm3: float
    area_mm2: float
    closed: bool
    manifold: bool
    outward: bool

    @property
    def ok(self) -> bool:
        return self.closed and self.manifold and self.misoriented_edges == 0 and self.outward

    def to_dict(self) -> dict[str, Any]:
        """The report as JSON-ready data (``run.json``), with ``ok``.

        Returns
        -------
        dict
            Every field, and ``ok``.
        """
        d = asdict(self)
        d["ok"] = self.ok
        return d


def _edges(faces: np.ndarray) -> np.ndarray:
    """(3M, 2) directed edges a->b of every face: all faces' first edges, then their second, then
    their third (edge k belongs to face k % M)."""
    return np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])


def edge_keys(faces: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every face's edges as directed pairs, undirected pairs and integer keys.

    One integer per edge: ``np.unique`` on the keys is ~10x ``np.unique(axis=0)`` on pairs.

    Parameters
    ----------
    faces : (M, 3) int ndarray
        Triangle vertex indices.
    n_vertices : int
        The number of vertices (the keys' base).

    Returns
    -------
    directed : (3M, 2) int64 ndarray
        Edges a->b: all faces' first edges, then their second, then their third (edge k belongs to
        face k % M).
    undirected : (3M, 2) int64 ndarray
        The same with the smaller vertex first.
    keys : (3M,) int64 ndarray
        ``a * n_vertices + b`` of the undirected edges.
    """
    e = _edges(np.asarray(faces, np.int64))
    und = np.sort(e, axis=1)
    return e, und, und[:, 0] * n_vertices + und[:, 1]


def component_labels(faces: np.ndarray, n_vertices: int) -> tuple[int, np.ndarray]:
    """Connected components over vertices joined by face edges.

    Parameters
    ----------
    faces : (M, 3) int ndarray
        Triangle vertex indices.
    n_vertices : int
        The number of vertices; a vertex no face uses is a component of its own.

    Returns
    -------
    count : int
        The number of components.
    labels : (N,) int ndarray
        The component of each vertex.

    Examples
    --------
    >>> import numpy as np
    >>> from pipeline.data import Mesh
    >>> tet = Mesh(np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], float),
    ...            np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))
    >>> component_labels(tet.faces, tet.n_vertices)[0]
    1
    """
    if len(faces) == 0:
        return 0, np.zeros(n_vertices, np.int64)
    e = _edges(faces)
    g = sp.coo_matrix((np.ones(len(e), np.int8), (e[:, 0], e[:, 1])), shape=(n_vertices, n_vertices))
    return connected_components(g, directed=False)  # type: ignore[no-any-return]


def signed_volume_mm3(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed enclosed volume: positive when faces are counter-clockwise seen from outside.

    Parameters
    ----------
    vertices : (N, 3) float64 ndarray
        Vertex positions (mm).
    faces : (M, 3) int ndarray
        Triangle vertex indices.

    Returns
    -------
    float
        The volume (mm³) by the divergence theorem; 0 without faces.

    Examples
    --------
    >>> import numpy as np
    >>> from pipeline.data import Mesh
    >>> tet = Mesh(np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], float),
    ...            np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))
    >>> round(signed_volume_mm3(tet.vertices_mm, tet.faces), 3)
    166.667
    """
    if len(faces) == 0:
        return 0.0
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _nonmanifold_vertices(faces: np.ndarray, n_vertices: int) -> int:
    """How many vertices' incident faces form more than one fan (edge-connected group)."""
    return len(nonmanifold_vertex_ids(faces, n_vertices))


def nonmanifold_vertex_ids(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """The vertices whose incident faces form more than one fan (edge-connected group): pinches.

    Parameters
    ----------
    faces : (M, 3) int ndarray
        Triangle vertex indices.
    n_vertices : int
        The number of vertices.

    Returns
    -------
    (K,) int64 ndarray
        The pinched vertices, sorted.
    """
    m = len(faces)
    if m == 0:
        return np.zeros(0, np.int64)
    corner_vertex = faces.ravel()  # corner k = 3*f + i
    # corners of the same vertex in two faces sharing an edge at that vertex are one fan
    _, und, k = edge_keys(faces, n_vertices)
    face_of = np.tile(np.arange(m), 3)
    order = np.argsort(k, kind="stable")  # a 1-D key: 4x lexsort's speed
    ks = und[order]
    same = np.all(ks[1:] == ks[:-1], axis=1)
    i1, i2 = order[:-1][same], order[1:][same]
    f1, f2 = face_of[i1], face_of[i2]
    rows, cols = [], []
    for end in (0, 1):
        v = ks[:-1][same][:, end]
        c1 = 3 * f1 + np.argmax(faces[f1] == v[:, None], axis=1)
        c2 = 3 * f2 + np.argmax(faces[f2] == v[:, None], axis=1)
        rows.append(c1)
        cols.append(c2)
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    g = sp.coo_matrix((np.ones(len(r), np.int8), (r, c)), shape=(3 * m, 3 * m))
    _, fan = connected_components(g, directed=False)
    # distinct (vertex, fan) pairs as one integer each (np.unique(axis=0) is 10x slower)
    pairs = np.unique(corner_vertex.astype(np.int64) * (3 * m) + fan)
    fans_per_vertex = np.bincount(pairs // (3 * m), minlength=n_vertices)
    return np.flatnonzero(fans_per_vertex > 1)


def mesh_report(mesh: Mesh) -> MeshReport:
    """Check topology and orientation of ``mesh`` (see module docstring).

    Parameters
    ----------
    mesh : Mesh
        The surface (mm).

    Returns
    -------
    MeshReport
        Counts of vertices, faces, components (vertices no face uses not counted), boundary,
        non-manifold and misoriented edges, non-manifold, unreferenced vertices and degenerate faces,
        the signed volume (mm³) and area (mm²), and whether it is closed, manifold and outward.

    Examples
    --------
    >>> import numpy as np
    >>> from pipeline.data import Mesh
    >>> tet = Mesh(np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], float),
    ...            np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))
    >>> rep = mesh_report(tet)
    >>> rep.ok, rep.closed, round(rep.volume_mm3, 1)
    (True, True, 166.7)
    """
    v, f = mesh.vertices_mm, mesh.faces.astype(np.int64)
    n = len(v)
    ncomp, _ = component_labels(f, n)
    e, _, key = edge_keys(f, n)
    _, counts = np.unique(key, return_counts=True)
    _, dcounts = np.unique(e[:, 0] * n + e[:, 1], return_counts=True)
    a, b, c = (v[f[:, i]] for i in range(3)) if len(f) else (np.zeros((0, 3)),) * 3
    cross = np.cross(b - a, c - a)
    area2 = np.linalg.norm(cross, axis=1)
    used = np.zeros(n, bool)
    used[f.ravel()] = True
    vol = signed_volume_mm3(v, f)
    boundary = int(np.count_nonzero(counts == 1))
    nm_edges = int(np.count_nonzero(counts > 2))
    nm_verts = _nonmanifold_vertices(f, n)
    return MeshReport(
        n_vertices=n,
        n_faces=len(f),
        n_components=int(ncomp) - int(np.count_nonzero(~used)),
        boundary_edges=boundary,
        nonmanifold_edges=nm_edges,
        nonmanifold_vertices=nm_verts,
        misoriented_edges=int(np.count_nonzero(dcounts > 1)),
        unreferenced_vertices=int(np.count_nonzero(~used)),
        degenerate_faces=int(np.count_nonzero(area2 <= 1e-12)),
        volume_mm3=vol,
        area_mm2=float(area2.sum() / 2.0),
        closed=boundary == 0 and len(f) > 0,
        manifold=nm_edges == 0 and nm_verts == 0,
        outward=vol > 0,
    )


def flip_faces(mesh: Mesh) -> Mesh:
    """The same surface with every face's winding reversed.

    Parameters
    ----------
    mesh : Mesh
        The surface.

    Returns
    -------
    Mesh
        Same vertices, point and cell arrays and name; faces ``[c, b, a]`` for ``[a, b, c]``.

    Examples
    --------
    >>> import numpy as np
    >>> from pipeline.data import Mesh
    >>> tet = Mesh(np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], float),
    ...            np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))
    >>> mesh_report(flip_faces(tet)).outward
    False
    """
    return Mesh(mesh.vertices_mm, mesh.faces[:, ::-1], mesh.point_arrays, mesh.cell_arrays, mesh.name)


def compact(mesh: Mesh, keep_faces: np.ndarray) -> Mesh:
    """Keep the faces selected by a boolean mask and drop vertices no face uses.

    Parameters
    ----------
    mesh : Mesh
        The surface.
    keep_faces : (M,) bool ndarray
        The faces to keep.

    Returns
    -------
    Mesh
        The kept faces on the renumbered used vertices, with the point and cell arrays of what is kept
        and the same name.
    """
    f = mesh.faces[keep_faces]
    used = np.zeros(mesh.n_vertices, bool)
    used[f.ravel()] = True
    remap = np.full(mesh.n_vertices, -1, np.int64)
    remap[used] = np.arange(int(used.sum()))
    parrays = {k: a[used] for k, a in mesh.point_arrays.items()}
    carrays = {k: a[keep_faces] for k, a in mesh.cell_arrays.items()}
    return Mesh(mesh.vertices_mm[used], remap[f], parrays, carrays, mesh.name)


def keep_large_pieces(mesh: Mesh, min_fraction: float = 0.0, min_faces: int = 0) -> tuple[Mesh, int]:
    """Drop connected pieces smaller than ``min_fraction`` of the largest or ``min_faces`` faces.

    Parameters
    ----------
    mesh : Mesh
        The surface.
    min_fraction : float, optional
        Smallest piece kept, as a fraction of the largest piece's face count.
    min_faces : int, optional
        Smallest piece kept, in faces.

    Returns
    -------
    mesh : Mesh
        The cleaned mesh (``mesh`` itself when nothing is removed).
    removed : int
        The number of pieces removed.

    Examples
    --------
    >>> skin, n_removed = keep_large_pieces(skin, min_fraction=0.01)  # doctest: +SKIP
    """
    if mesh.n_faces == 0:
        return mesh, 0
    ncomp, lab = component_labels(mesh.faces, mesh.n_vertices)
    face_comp = lab[mesh.faces[:, 0]]
    sizes = np.bincount(face_comp, minlength=ncomp)
    present = sizes > 0
    limit = max(min_faces, min_fraction * sizes.max())
    keep_comp = sizes >= limit
    removed = int(np.count_nonzero(present & ~keep_comp))
    if removed == 0:
        return mesh, 0
    return compact(mesh, keep_comp[face_comp]), removed


def close_small_holes(mesh: Mesh, max_edges: int = 40) -> tuple[Mesh, int]:
    """Close boundary loops of up to ``max_edges`` edges with a fan around their centroid.

    Loops are found on the undirected boundary edges (so a face turned the wrong
    way beside a hole does not hide it); the new faces take the orientation most
    of the loop's neighbouring faces imply. A triangular hole gets one face; a larger one a new
    vertex at its centroid. Point and cell arrays are not kept.

    Parameters
    ----------
    mesh : Mesh
        The surface.
    max_edges : int, optional
        Largest hole closed, in boundary edges.

    Returns
    -------
    mesh : Mesh
        The mesh with the holes closed.
    closed : int
        The number of holes closed.

    Examples
    --------
    >>> import numpy as np
    >>> from pipeline.data import Mesh
    >>> tet = Mesh(np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], float),
    ...            np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))
    >>> opened = compact(tet, np.array([True, True, True, False]))
    >>> closed, n = close_small_holes(opened)
    >>> n, mesh_report(closed).ok
    (1, True)
    """
    f = mesh.faces.astype(np.int64)
    n = mesh.n_vertices
    e, und, key = edge_keys(f, n)
    uniq, counts = np.unique(key, return_counts=True)
    border = np.isin(key, uniq[counts == 1])
    if not border.any():
        return mesh, 0
    # the faces' directed boundary edges a->b; a hole face must run b->a along them
    directed = {(int(a), int(b)) for a, b in e[border]}
    nbrs: dict[int, list[int]] = {}
    for a, b in und[border]:
        nbrs.setdefault(int(a), []).append(int(b))
        nbrs.setdefault(int(b), []).append(int(a))
    verts = [mesh.vertices_mm]
    new_faces = []
    count = 0
    seen: set[int] = set()
    n_new = n
    for start in list(nbrs):
        if start in seen or len(nbrs[start]) != 2:
            continue
        loop = [start]
        seen.add(start)
        prev, cur = start, nbrs[start][0]
        while cur != start and cur not in seen and len(nbrs.get(cur, ())) == 2 and len(loop) <= max_edges:
            loop.append(cur)
            seen.add(cur)
            prev, cur = cur, next(x for x in nbrs[cur] if x != prev) if nbrs[cur][0] != nbrs[cur][1] else nbrs[cur][0]
        if cur != start or len(loop) > max_edges or len(loop) < 3:
            continue
        # orientation: the faces beside the hole mostly run loop[i] -> loop[i+1] or the reverse
        fwd = sum((loop[i], loop[(i + 1) % len(loop)]) in directed for i in range(len(loop)))
        if fwd > len(loop) / 2:
            loop = loop[::-1]
        if len(loop) == 3:
            new_faces.append(loop)
        else:
            c = mesh.vertices_mm[loop].mean(0)
            verts.append(c[None])
            for i in range(len(loop)):
                new_faces.append([loop[i], loop[(i + 1) % len(loop)], n_new])
            n_new += 1
        count += 1
    if not count:
        return mesh, 0
    v = np.vstack(verts)
    faces = np.vstack([f, np.array(new_faces, np.int64)])
    return Mesh(v, faces, name=mesh.name), count


def orient_coherently(mesh: Mesh) -> Mesh:
    """Turn faces so that every edge is used once in each direction (a closed manifold surface).

    Breadth-first over the faces of each piece from its first face: a neighbour
    that runs a shared edge the same way is flipped. Each piece then faces
    outward (positive enclosed volume). Non-manifold edges are skipped.

    Parameters
    ----------
    mesh : Mesh
        The surface.

    Returns
    -------
    Mesh
        The same vertices, arrays and name, faces re-wound.

    Examples
    --------
    >>> import numpy as np
    >>> from pipeline.data import Mesh
    >>> tet = Mesh(np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], float),
    ...            np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))
    >>> mixed = Mesh(tet.vertices_mm, np.vstack([tet.faces[:2], tet.faces[2:, ::-1]]))
    >>> mesh_report(orient_coherently(mixed)).ok
    True
    """
    from collections import deque

    f = mesh.faces.astype(np.int64).copy()
    n = mesh.n_vertices
    e = f[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2)  # (3M, 2): face i's edges are rows 3i..3i+2
    und = np.sort(e, axis=1)
    key = und[:, 0] * n + und[:, 1]
    order = np.argsort(key, kind="stable")
    ks = key[order]
    pair = np.full(len(e), -1, np.int64)
    same = ks[1:] == ks[:-1]
    # exactly two faces on an edge: link them
    two = same & np.r_[True, ~same[:-1]] & np.r_[~same[1:], True]
    i0, i1 = order[:-1][two], order[1:][two]
    pair[i0], pair[i1] = i1, i0
    flipped = np.zeros(len(f), bool)
    visited = np.zeros(len(f), bool)
    for seed in range(len(f)):
        if visited[seed]:
            continue
        visited[seed] = True
        queue = deque([seed])
        piece = [seed]
        while queue:
            fi = queue.popleft()
            for k in range(3):
                j = pair[3 * fi + k]
                if j < 0:
                    continue
                fj = j // 3
                if visited[fj]:
                    continue
                # fi's edge as fi now stands; fj (not yet visited) runs it the same way: flip fj
                a = e[3 * fi + k] if not flipped[fi] else e[3 * fi + k][::-1]
                flipped[fj] = bool(e[j][0] == a[0])
                visited[fj] = True
                queue.append(fj)
                piece.append(fj)
        piece_idx = np.array(piece)
        out_f = f[piece_idx].copy()
        out_f[flipped[piece_idx]] = out_f[flipped[piece_idx]][:, ::-1]
        if signed_volume_mm3(mesh.vertices_mm, out_f) < 0:
            flipped[piece_idx] = ~flipped[piece_idx]
    f[flipped] = f[flipped][:, ::-1]
    return Mesh(mesh.vertices_mm, f, mesh.point_arrays, mesh.cell_arrays, mesh.name)
