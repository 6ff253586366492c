"""Topology repair of nearly clean surfaces (pymeshlab): non-manifold edges and vertices, small holes, orientation."""

from __future__ import annotations

import logging

import numpy as np

from pipeline.data import Mesh
from stages.mesh.topology import (
    MeshReport,
    close_small_holes,
    compact,
    edge_keys,
    flip_faces,
    keep_large_pieces,
    mesh_report,
    nonmanifold_vertex_ids,
    orient_coherently,
)

__all__ = ["repair_and_report", "repair_surface"]

log = logging.getLogger("headmodel.stages.mesh.repair")


def repair_surface(mesh: Mesh, max_hole_edges: int = 40) -> Mesh:
    """Make a surface closed, manifold and coherently outward (a no-op when it already is).

    A closed surface with at most :data:`MAX_LOCAL_DEFECTS` non-manifold edges and vertices is mended
    in place: the faces round each pinch are cut out, the holes filled with fans and the faces
    oriented. Otherwise pymeshlab removes duplicate faces, splits non-manifold vertices, removes the
    faces that make edges non-manifold, closes the holes this leaves (up to ``max_hole_edges`` edges)
    and re-orients faces coherently and outward. Meant for the few defects a decimation
    seam or a collapse can leave, not for broken meshes. Point and cell arrays are not kept.

    Parameters
    ----------
    mesh : Mesh
        The surface (mm).
    max_hole_edges : int, optional
        Largest hole closed, in boundary edges.

    Returns
    -------
    Mesh
        The repaired surface, same name; ``mesh`` itself when it was already closed, manifold and outward.

    Examples
    --------
    >>> part = repair_surface(decimated["mandible"])  # doctest: +SKIP
    >>> mesh_report(part).ok  # doctest: +SKIP
    True
    """
    return repair_and_report(mesh, max_hole_edges)[0]


def repair_and_report(mesh: Mesh, max_hole_edges: int = 40) -> tuple[Mesh, MeshReport]:
    """:func:`repair_surface` and the topology report of what it returns (computed on the way).

    Parameters
    ----------
    mesh : Mesh
        The surface (mm).
    max_hole_edges : int, optional
        Largest hole closed, in boundary edges.

    Returns
    -------
    mesh : Mesh
        The repaired surface.
    report : MeshReport
        Its topology report (:func:`~stages.mesh.topology.mesh_report`).

    Examples
    --------
    >>> part, rep = repair_and_report(decimated["mandible"])  # doctest: +SKIP
    >>> rep.closed, rep.manifold  # doctest: +SKIP
    (True, True)
    """
    rep = mesh_report(mesh)
    if rep.ok:
        return mesh, rep
    if rep.boundary_edges == 0 and rep.nonmanifold_edges + rep.nonmanifold_vertices <= MAX_LOCAL_DEFECTS:
        out = _cut_and_fill(mesh, max_hole_edges)
        if out is not None:
            return out
    import pymeshlab

    from stages.concurrency import PYMESHLAB_LOCK

    with PYMESHLAB_LOCK:
        return _repair_locked(mesh, max_hole_edges, pymeshlab)


# A closed surface with at most this many non-manifold edges and vertices (a decimation's pinches:
# 2-22 on the 512-grid bench's parts) is mended in place, without pymeshlab, whose import alone took
# 1.17 s in a cold run; more than that is not a few pinches, and goes to pymeshlab's repair.
MAX_LOCAL_DEFECTS = 64


def _cut_and_fill(mesh: Mesh, max_hole_edges: int, rounds: int = 4) -> tuple[Mesh, MeshReport] | None:
    """Mend the few pinches of a closed surface: cut out the faces round each non-manifold edge's or
    vertex's end points (two sheets glued along an edge, a fan pinched at a vertex), fill each hole
    this leaves with a fan, orient. Two pinches side by side can leave a new pinch or a hole that is
    no simple loop: the next round cuts round those too. None when it is not closed, manifold and
    oriented after ``rounds``."""
    out = mesh
    cut = 0
    for _ in range(rounds):
        f = out.faces.astype(np.int64)
        n = out.n_vertices
        _, und, key = edge_keys(f, n)
        u, c = np.unique(key, return_counts=True)
        # ends of the non-manifold edges and of the holes the last fill could not close, and pinches
        bad = np.union1d(np.unique(und[np.isin(key, u[(c > 2) | (c == 1)])]), nonmanifold_vertex_ids(f, n))
        if not len(bad):
            break
        cut += len(bad)
        out = compact(out, ~np.isin(f, bad).any(axis=1))
        out, _ = keep_large_pieces(out, min_fraction=0.002, min_faces=50)
        out, _ = close_small_holes(out, max_hole_edges)
        rep = mesh_report(out)
        if rep.closed and rep.manifold and rep.misoriented_edges:  # the fill takes its neighbours' sense
            out = orient_coherently(out)
            rep = mesh_report(out)
        if rep.volume_mm3 < 0:
            out = flip_faces(out)
            rep = mesh_report(out)
        if rep.ok:
            log.info("%s: %d vertices round pinches cut out and the holes filled (%d -> %d faces)", mesh.name,
                     cut, mesh.n_faces, out.n_faces)  # fmt: skip
            return out, rep
    return None


def _pymeshlab_pass(mesh: Mesh, max_hole_edges: int, pymeshlab) -> Mesh:
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(np.array(mesh.vertices_mm), np.array(mesh.faces)))
    ms.meshing_remove_duplicate_faces()
    ms.meshing_remove_duplicate_vertices()
    for _ in range(2):
        ms.meshing_repair_non_manifold_edges(method=0)  # remove the faces of the smallest area
        ms.meshing_repair_non_manifold_vertices()
        ms.meshing_close_holes(maxholesize=max_hole_edges, newfaceselected=False)
    ms.meshing_re_orient_faces_coherently()
    ms.meshing_remove_unreferenced_vertices()
    m = ms.current_mesh()
    return Mesh(m.vertex_matrix(), m.face_matrix(), name=mesh.name)


def _cut_twists(mesh: Mesh) -> Mesh:
    """Remove the faces touching edges that two faces run the same way."""
    f = mesh.faces.astype(np.int64)
    n = mesh.n_vertices
    e, _, _ = edge_keys(f, n)
    key = e[:, 0] * n + e[:, 1]  # directed: two faces running an edge the same way
    u, c = np.unique(key, return_counts=True)
    bad = np.isin(key, u[c > 1]).reshape(3, -1).any(axis=0)  # edge k is face k % M's
    verts = np.unique(f[bad])
    drop = np.isin(f, verts).any(axis=1)
    return Mesh(mesh.vertices_mm, f[~drop], name=mesh.name)


def _repair_locked(mesh: Mesh, max_hole_edges: int, pymeshlab) -> tuple[Mesh, MeshReport]:
    out = mesh
    for _ in range(4):
        out = _pymeshlab_pass(out, max_hole_edges, pymeshlab)
        # splitting a pinched vertex can leave a shred of a few faces: not part of the surface;
        # MeshLab leaves some tiny holes open (its self-intersection guard): fan-fill those,
        # and orient once more (a hole beside a turned face keeps MeshLab from orienting it)
        out, _ = keep_large_pieces(out, min_fraction=0.002, min_faces=50)
        out, _ = close_small_holes(out, max_hole_edges)
        rep = mesh_report(out)
        if rep.closed and rep.manifold and rep.misoriented_edges:
            out = orient_coherently(out)
            rep = mesh_report(out)
        if rep.misoriented_edges:
            # a twist no orientation can undo (a hole fill that glued two sheets): cut out the
            # faces around it; the next pass closes the hole again
            out = _cut_twists(out)
            continue
        if rep.closed and rep.manifold and rep.misoriented_edges == 0:
            break
    rep = mesh_report(out)
    if rep.volume_mm3 < 0:
        out = flip_faces(out)
        rep = mesh_report(out)
    log.info(
        "%s repaired: closed=%s manifold=%s misoriented=%d (%d -> %d faces)",
        mesh.name,
        rep.closed,
        rep.manifold,
        rep.misoriented_edges,
        mesh.n_faces,
        out.n_faces,
    )
    return out, rep
