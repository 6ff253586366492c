"""Decimation of surfaces to target face counts, uniform or adaptive per region (the paper's CT route).

Backends (2.0 M -> 20 k faces, the same 0.04 mm error, on 2 cores):
``fast-simplification`` about 3 s (default), ``pymeshlab`` quadric edge collapse
30 s (best triangle quality), ``vtk`` vtkQuadricDecimation 23 s.
fast-simplification can stop short of the target at low aggressiveness, so the
face count is checked and the call repeated more aggressively if needed.

Adaptive decimation (the paper samples "with a spacing chosen per facial
region: dense at eyes and mouth, sparse on smooth cheeks"): faces are split
into a *detail* region and a *smooth* region — by curvature by default, or by
spheres around named landmarks (eyes, nose, lips, ears) when landmarks exist —
each region is decimated separately with its border fixed, to face counts that
give ``detail_density`` times more faces per area in the detail region, and
the two are joined along the untouched border, so the result has no cracks and
stays closed and manifold. The achieved density (faces/cm²) and the geometric
error (distance to the undecimated surface) per region go into ``run.json``.
"""

from __future__ import annotations

import logging
from typing import Any, Literal

import numpy as np
from pydantic import Field, model_validator

from pipeline.data import Landmarks, Mesh
from pipeline.errors import StageError
from pipeline.stage import Params, module_backend, stage
from pipeline.toolkit_logs import vtk_errors_raise
from stages.concurrency import map_threads, simplify, simplify_processes
from stages.mesh.geometry import face_areas
from stages.mesh.repair import repair_and_report
from stages.mesh.topology import MeshReport, compact, keep_large_pieces

__all__ = ["DecimateParams", "decimate", "decimate_mesh", "region_masks"]

log = logging.getLogger("headmodel.stages.ct.decimate")

#: fast-simplification may stop a little above the target face count: this relative overshoot is
#: accepted before it is called again, more aggressively
TARGET_SLACK = 0.05

# landmark groups whose neighbourhoods are "detail" on the skin (radius mm)
DETAIL_REGIONS: dict[str, tuple[tuple[str, ...], float]] = {
    "eyes": (("En_L", "En_R", "Ex_L", "Ex_R"), 14.0),
    "nose": (("Prn", "Al_L", "Al_R", "Sn", "N'"), 16.0),
    "lips": (("Ch_L", "Ch_R", "Ls", "Li", "Sto"), 14.0),
    "ears": (("Po_L", "Po_R"), 25.0),
}


#: the smaller parts' own face targets, while the run file gives no target_faces (they need fewer faces
#: for the same edge length as the skin and cranium)
PART_TARGET_FACES = {"mandible": 20000, "maxilla": 12000, "teeth_upper": 6000, "teeth_lower": 6000}


class DecimateParams(Params):
    """Target face counts, adaptivity and the decimation backend.

    Which target a surface gets: its entry in ``surface_target_faces`` when it has one, else
    ``target_faces``. When neither is given, ``surface_target_faces`` holds the smaller parts' own
    targets (``PART_TARGET_FACES``); a ``target_faces`` given without ``surface_target_faces`` applies
    to every surface, the small parts too (a user's value wins over the built-in ones).
    """

    target_faces: int = Field(
        40000, gt=0, description="Faces per surface after decimation (every surface not in surface_target_faces)."
    )
    surface_target_faces: dict[str, int] = Field(
        default_factory=lambda: dict(PART_TARGET_FACES),
        description="Faces per surface by name (skin, cranium, mandible, ...), over target_faces. Default: "
        "mandible 20000, maxilla 12000, teeth 6000 per arch, unless target_faces is given: then none "
        "(target_faces applies to all).",
    )
    adaptive: Literal["off", "curvature", "landmarks"] = Field(
        "landmarks",
        description="Denser where the surface has detail: by curvature, or around named landmarks (eyes, nose, "
        "lips, ears) when the run has landmarks (else curvature).",
    )
    adaptive_surfaces: list[str] = Field(
        default_factory=lambda: ["skin"], description="Surfaces decimated adaptively; the others uniformly."
    )
    detail_density: float = Field(4.0, ge=1.0, le=50.0, description="Face density ratio detail / smooth region.")
    detail_fraction: float = Field(
        0.25, gt=0, lt=1, description="With curvature: the share of the area (most curved first) that is detail."
    )
    backend: Literal["auto", "fast-simplification", "pymeshlab", "vtk"] = Field(
        "auto", description="`auto`: the first available of fast-simplification, pymeshlab, vtk."
    )
    aggressiveness: float = Field(
        7.0, ge=0, le=10, description="fast-simplification `agg`: higher is faster and coarser."
    )

    @model_validator(mode="before")
    @classmethod
    def _given_target_wins(cls, data: Any) -> Any:
        if isinstance(data, dict) and "target_faces" in data and data.get("surface_target_faces") is None:
            return {**data, "surface_target_faces": {}}
        return data

    def target_for(self, name: str) -> int:
        """The face target of a surface.

        Parameters
        ----------
        name : str
            The surface's name (``skin``, ``cranium``, ``mandible``, ...).

        Returns
        -------
        int
            Its ``surface_target_faces`` entry, else ``target_faces``.

        Examples
        --------
        >>> DecimateParams().target_for("mandible"), DecimateParams(target_faces=9000).target_for("mandible")
        (20000, 9000)
        """
        return self.surface_target_faces.get(name, self.target_faces)


def _fast_simplification(mesh: Mesh, target: int, agg: float, preserve_border: bool = False) -> Mesh:
    for a in (agg, min(10.0, agg + 2), 10.0):
        # the C++ binding needs writable, contiguous arrays (ours are frozen); it is not thread-safe:
        # `simplify` runs it in a worker process or under its lock
        pts, faces = simplify(
            np.array(mesh.vertices_mm),
            np.array(mesh.faces),
            target_count=target,
            agg=a,
            preserve_border=preserve_border,
        )
        if len(faces) <= (1 + TARGET_SLACK) * target or preserve_border:
            break
        log.info(
            "%s: fast-simplification stopped at %d faces (target %d, agg %.1f); retrying",
            mesh.name,
            len(faces),
            target,
            a,
        )
    return Mesh(pts, faces, name=mesh.name)


def _pymeshlab(mesh: Mesh, target: int, preserve_border: bool = False) -> Mesh:
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(mesh.vertices_mm, mesh.faces))
    ms.meshing_decimation_quadric_edge_collapse(
        targetfacenum=target,
        preservenormal=True,
        preservetopology=True,
        planarquadric=True,
        preserveboundary=preserve_border,
    )
    m = ms.current_mesh()
    return Mesh(m.vertex_matrix(), m.face_matrix(), name=mesh.name)


def _vtk(mesh: Mesh, target: int, preserve_border: bool = False) -> Mesh:
    from vtkmodules.vtkFiltersCore import vtkQuadricDecimation

    f = vtkQuadricDecimation()
    f.SetInputData(mesh.to_vtk())
    f.SetTargetReduction(1.0 - target / mesh.n_faces)
    f.VolumePreservationOn()
    if preserve_border:
        f.BoundaryConstraintOn() if hasattr(f, "BoundaryConstraintOn") else None
    with vtk_errors_raise(f"decimating {mesh.name}"):
        f.Update()
    return Mesh.from_vtk(f.GetOutput(), mesh.name)


def decimate_mesh(
    mesh: Mesh, target: int, backend: str = "fast-simplification", agg: float = 7.0, preserve_border: bool = False
) -> Mesh:
    """Decimate one surface to about ``target`` faces (no-op when already smaller).

    fast-simplification is called again, more aggressively, when it stops more than
    :data:`TARGET_SLACK` above the target (not with a fixed border). Without a fixed border, pieces of
    fewer than 4 faces that collapses detached are dropped.

    Parameters
    ----------
    mesh : Mesh
        The surface (mm).
    target : int
        The face count wanted.
    backend : {'fast-simplification', 'pymeshlab', 'vtk'}, optional
        The implementation.
    agg : float, optional
        fast-simplification's aggressiveness (0-10).
    preserve_border : bool, optional
        Keep boundary edges fixed (for regions decimated separately and welded).

    Returns
    -------
    Mesh
        The decimated surface, same name, without point or cell arrays (``mesh`` itself when it has at
        most ``target`` faces).

    Raises
    ------
    StageError
        An unknown backend.

    Examples
    --------
    >>> small = decimate_mesh(raw["mandible"], 20000)  # doctest: +SKIP
    >>> small.n_faces <= 21000  # doctest: +SKIP
    True
    """
    if mesh.n_faces <= target:
        return mesh
    if backend == "fast-simplification":
        out = _fast_simplification(mesh, target, agg, preserve_border)
    elif backend == "pymeshlab":
        out = _pymeshlab(mesh, target, preserve_border)
    elif backend == "vtk":
        out = _vtk(mesh, target, preserve_border)
    else:
        raise StageError("decimate", backend, f"unknown backend '{backend}'")
    if not preserve_border:
        # collapses can leave slivers detached from the surface
        out, _ = keep_large_pieces(out, min_faces=4)
    return out


def _vertex_curvature(m: Mesh, smoothing_passes: int = 30) -> np.ndarray:
    """|mean curvature| per vertex (1/mm), from VTK, diffused over the surface.

    ``smoothing_passes`` rounds of neighbour averaging (~ a few mm) turn the
    per-vertex values into a field whose threshold gives compact regions (nose,
    lips, eyes, ears), not a scatter of patches with long borders.
    """
    import scipy.sparse as sp
    from vtkmodules.util import numpy_support as ns
    from vtkmodules.vtkFiltersGeneral import vtkCurvatures

    c = vtkCurvatures()
    c.SetInputData(m.to_vtk())
    c.SetCurvatureTypeToMean()
    with vtk_errors_raise("curvature"):
        c.Update()
    k = np.abs(ns.vtk_to_numpy(c.GetOutput().GetPointData().GetArray("Mean_Curvature")).astype(float))
    k = np.nan_to_num(k, nan=0.0, posinf=0.0)
    k = np.minimum(k, np.percentile(k, 99))  # single spikes must not dominate the average
    f = m.faces
    rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
    cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
    A = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(m.n_vertices, m.n_vertices))
    A = sp.diags(1.0 / np.maximum(np.asarray(A.sum(1)).ravel(), 1)) @ A
    for _ in range(smoothing_passes):
        k = 0.5 * k + 0.5 * (A @ k)
    return k


def _clean_regions(
    m: Mesh, detail: np.ndarray, min_fraction: float = 0.01, area: np.ndarray | None = None
) -> np.ndarray:
    """Drop detail islands and fill smooth holes smaller than ``min_fraction`` of the area (``area``: the
    face areas (F,) mm², when the caller has them)."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    f = m.faces
    area = face_areas(m) if area is None else area
    # faces sharing an edge
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    fid = np.tile(np.arange(len(f)), 3)
    key = e[:, 0] * m.n_vertices + e[:, 1]
    order = np.argsort(key)
    same = key[order][1:] == key[order][:-1]
    a, b = fid[order][:-1][same], fid[order][1:][same]
    out = detail.copy()
    for flag in (True, False):
        keep = (out[a] == flag) & (out[b] == flag)
        g = sp.coo_matrix((np.ones(int(keep.sum())), (a[keep], b[keep])), shape=(len(f), len(f)))
        _, lab = connected_components(g, directed=False)
        sel = out == flag
        comp_area = np.bincount(lab[sel], weights=area[sel], minlength=lab.max() + 1)
        small = comp_area < min_fraction * area.sum()
        out[sel & small[lab]] = not flag
    return out


def region_masks(mesh: Mesh, params: DecimateParams, landmarks: Landmarks | None) -> tuple[np.ndarray, str]:
    """The detail region of a surface, per face; and how it was chosen.

    With ``adaptive == "landmarks"`` and landmarks near the surface, the detail region is the faces
    within :data:`DETAIL_REGIONS`' radii of the eye, nose, lip and ear landmarks; otherwise the most
    curved faces making ``detail_fraction`` of the area. Islands and holes smaller than 1 % of the
    area are merged into their surroundings.

    Parameters
    ----------
    mesh : Mesh
        The surface (LPS mm).
    params : DecimateParams
        ``adaptive`` and ``detail_fraction``.
    landmarks : Landmarks or None
        The run's landmarks (LPS mm), when it has them.

    Returns
    -------
    detail : (M,) bool ndarray
        True for the faces of the detail region.
    how : str
        ``landmarks: eyes, nose, ...`` or ``curvature (most curved 25% of the area)``.
    """
    if params.adaptive == "landmarks" and landmarks is not None:
        centres = mesh.vertices_mm[mesh.faces].mean(1)
        names = set(landmarks.names())
        detail = np.zeros(mesh.n_faces, bool)
        used = []
        for region, (group, radius) in DETAIL_REGIONS.items():
            pts = [landmarks[n].position_mm for n in group if n in names]
            if not pts:
                continue
            used.append(region)
            for p in pts:
                detail |= np.linalg.norm(centres - np.asarray(p), axis=1) < radius
        if used:
            return _clean_regions(mesh, detail), "landmarks: " + ", ".join(used)
    k = _vertex_curvature(mesh)[mesh.faces].mean(1)
    area = face_areas(mesh)
    order = np.argsort(-k)
    cum = np.cumsum(area[order]) / area.sum()
    detail = np.zeros(mesh.n_faces, bool)
    detail[order[cum <= params.detail_fraction]] = True
    detail = _clean_regions(mesh, detail, area=area)
    return detail, f"curvature (most curved {params.detail_fraction:.0%} of the area)"


def _weld(a: Mesh, b: Mesh, name: str) -> Mesh:
    """Join two meshes that share an untouched border (identical vertex positions)."""
    v = np.vstack([a.vertices_mm, b.vertices_mm])
    f = np.vstack([a.faces, b.faces + a.n_vertices])
    key = np.round(v, 6)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return compact(Mesh(v[first], inv.ravel()[f], name=name), np.ones(len(f), bool))


def adaptive_decimate(
    mesh: Mesh, target: int, detail: np.ndarray, density: float, backend: str, agg: float
) -> tuple[Mesh, dict[str, Any]]:
    """Decimate the detail and smooth regions separately (borders fixed) and weld them.

    The faces are shared out so that the detail region gets ``density`` times more faces per area
    and the total is ``target``. The caller repairs the few seam spots where both sides spanned
    the same two vertices (:func:`~stages.mesh.repair.repair_surface`).

    Parameters
    ----------
    mesh : Mesh
        The surface (mm).
    target : int
        The total face count wanted.
    detail : (M,) bool ndarray
        The detail region per face (:func:`region_masks`).
    density : float
        Detail / smooth face density ratio.
    backend : str
        The decimation backend (:func:`decimate_mesh`).
    agg : float
        fast-simplification's aggressiveness.

    Returns
    -------
    mesh : Mesh
        The welded surface.
    info : dict
        ``detail_area_cm2``, ``smooth_area_cm2``, ``detail_faces``, ``smooth_faces``.
    """
    area = face_areas(mesh)
    a_d, a_s = area[detail].sum(), area[~detail].sum()
    # faces split so that density_d = density * density_s and the total is the target
    n_s = target * a_s / (a_s + density * a_d)
    n_d = target - n_s
    parts = []
    for mask, n in ((detail, n_d), (~detail, n_s)):
        sub = compact(Mesh(mesh.vertices_mm, mesh.faces, name=mesh.name), mask)
        parts.append(decimate_mesh(sub, max(4, round(n)), backend, agg, preserve_border=True))
    # each side may have spanned the same two seam vertices with a new edge: the caller repairs
    # those few spots (repair_surface), in the main thread
    out = _weld(parts[0], parts[1], mesh.name)
    return out, {
        "detail_area_cm2": a_d / 100,
        "smooth_area_cm2": a_s / 100,
        "detail_faces": parts[0].n_faces,
        "smooth_faces": parts[1].n_faces,
    }


def _region_error(dec: Mesh, ref: Mesh, detail_ref: np.ndarray, n_samples: int = 20000) -> dict[str, float]:
    """How far the undecimated surface lies from the decimated one (mm), overall and per region.

    Measured from a sample of the reference's face centres to the decimated
    mesh (whose locator is cheap to build), so its cost does not grow with the
    raw surface's size.
    """
    from stages.mesh.distance import point_to_surface_mm

    rng = np.random.default_rng(0)
    idx = rng.choice(ref.n_faces, size=min(n_samples, ref.n_faces), replace=False)
    centres = ref.vertices_mm[ref.faces[idx]].mean(1)
    d = point_to_surface_mm(centres, dec)
    in_detail = detail_ref[idx]
    out = {"mean_mm": float(d.mean()), "p95_mm": float(np.percentile(d, 95)), "max_mm": float(d.max())}
    for tag, m in (("detail", in_detail), ("smooth", ~in_detail)):
        if m.any():
            out[f"{tag}_mean_mm"] = float(d[m].mean())
            out[f"{tag}_p95_mm"] = float(np.percentile(d[m], 95))
    return out


def _topology_safe(src: Mesh, target: int, rep: MeshReport, entry: dict[str, Any]) -> Mesh:
    """Decimate again where collapses opened a thin surface beyond repair (a vault of 4 mm slices at
    10 000 faces: 275 boundary edges left): pymeshlab's quadric collapse with topology preserved,
    at the target and then at twice it. Raises when even that leaves it open."""
    for t in (target, 2 * target):
        dec, now = repair_and_report(decimate_mesh(src, t, "pymeshlab"))
        if now.ok:
            log.warning(
                "%s: decimation to %d faces left %d boundary and %d non-manifold edges that repair could not "
                "mend; decimated again with topology preserved (pymeshlab) to %d faces",
                src.name, target, rep.boundary_edges, rep.nonmanifold_edges, dec.n_faces,
            )  # fmt: skip
            entry["topology_fallback"] = {"backend": "pymeshlab", "target": t, "boundary_edges": rep.boundary_edges}
            return dec
    raise StageError(
        "decimate",
        "pymeshlab",
        f"{src.name}: no closed manifold surface at {target} or {2 * target} faces (thin structure); "
        f"raise stages.decimate.surface_target_faces.{src.name}",
    )


@stage(
    name="decimate",
    version="5",
    params=DecimateParams,
    consumes={"surfaces": "surfaces_smooth", "landmarks": "landmarks?"},
    produces=("surfaces", "report.decimation"),
    backends=(
        module_backend("fast-simplification", "fast_simplification", "pip install fast-simplification"),
        module_backend("pymeshlab", "pymeshlab", "pip install pymeshlab"),
        module_backend("vtk", "vtkmodules.vtkFiltersCore", "pip install vtk"),
    ),
)
def decimate(
    surfaces: dict[str, Mesh],
    params: DecimateParams,
    landmarks: Landmarks | None = None,
    backend: str = "fast-simplification",
) -> tuple[dict[str, Mesh], dict[str, Any]]:
    """Decimate every surface to its target face count, adaptively where configured.

    Surfaces in ``adaptive_surfaces`` are decimated per region (:func:`adaptive_decimate`), the others
    uniformly (:func:`decimate_mesh`). Each result is cleaned of shreds and repaired to a closed,
    manifold, outward surface; one the repair cannot mend is decimated again by pymeshlab with
    topology preserved. Point arrays are carried over from the nearest undecimated vertex.

    Parameters
    ----------
    surfaces : dict of str to Mesh
        The smoothed surfaces (``surfaces_smooth``), LPS mm.
    params : DecimateParams
        Targets, adaptivity, backend choice and aggressiveness.
    landmarks : Landmarks, optional
        The run's landmarks (``landmarks``), for landmark-based adaptivity.
    backend : str, optional
        The backend the planner chose.

    Returns
    -------
    surfaces : dict of str to Mesh
        Name -> decimated mesh, in the input's order (LPS mm).
    report : dict
        Per surface: faces in, target and faces out, the regions and their densities (faces/cm²),
        the geometric error to the undecimated surface (mm; per region when adaptive) and any
        topology fallback.

    Raises
    ------
    StageError
        A surface stays open or non-manifold even when decimated with topology preserved at twice
        its target.

    Examples
    --------
    >>> from stages.ct.decimate import decimate
    >>> small, report = decimate(smooth, target_faces=20000, adaptive="curvature")  # doctest: +SKIP
    >>> report["skin"]["faces_out"], round(report["skin"]["error"]["p95_mm"], 2)  # doctest: +SKIP
    (19874, 0.11)
    """

    def one(name: str) -> tuple[Mesh, dict[str, Any]]:
        mesh = surfaces[name]
        target = params.target_for(name)
        entry: dict[str, Any] = {"faces_in": mesh.n_faces, "target": target}
        if params.adaptive != "off" and name in params.adaptive_surfaces and mesh.n_faces > target:
            detail, how = region_masks(mesh, params, landmarks)
            dec, info = adaptive_decimate(mesh, target, detail, params.detail_density, backend, params.aggressiveness)
            entry.update(info, regions=how)
            entry["detail_density_faces_per_cm2"] = info["detail_faces"] / max(info["detail_area_cm2"], 1e-9)
            entry["smooth_density_faces_per_cm2"] = info["smooth_faces"] / max(info["smooth_area_cm2"], 1e-9)
            entry["error"] = _region_error(dec, mesh, detail)
        else:
            dec = decimate_mesh(mesh, target, backend, params.aggressiveness)
            if dec is not mesh:
                entry["error"] = _region_error(dec, mesh, np.zeros(mesh.n_faces, bool))
        return dec, entry

    # the biggest surfaces first, so the threads finish together; fast-simplification (global state)
    # in forked processes, so that two surfaces decimate at once (2.85 -> 2.5 s at 512 x 512 x 300)
    names = sorted(surfaces, key=lambda k: -surfaces[k].n_faces)
    big = sum(surfaces[k].n_faces > params.target_for(k) and surfaces[k].n_faces > 100_000 for k in names)
    with simplify_processes(big if backend == "fast-simplification" else 0):
        results = dict(zip(names, map_threads(one, names), strict=True))
    out: dict[str, Mesh] = {}
    report: dict[str, Any] = {}
    for name in surfaces:
        dec, entry = results[name]
        # collapses on thin structures can pinch a vertex or an edge, or leave a shred behind:
        # drop shreds (< 0.2 % of the largest piece, and < 50 faces), mend what little is left.
        # In this (main) thread: pymeshlab corrupts memory when called from worker threads.
        dec, _ = keep_large_pieces(dec, min_fraction=0.002, min_faces=50)
        dec, rep = repair_and_report(dec)
        src = surfaces[name]
        if not rep.ok:
            dec = _topology_safe(src, params.target_for(name), rep, entry)
        if src.point_arrays and dec.n_vertices:  # colours, flags: from the nearest undecimated vertex
            from scipy.spatial import cKDTree

            _, j = cKDTree(src.vertices_mm).query(dec.vertices_mm)
            arrays = {k: np.asarray(a)[j] for k, a in src.point_arrays.items()}
            dec = Mesh(dec.vertices_mm, dec.faces, arrays, dec.cell_arrays, dec.name)
        entry["faces_out"] = dec.n_faces
        why = "surface_target_faces" if name in params.surface_target_faces else "target_faces"
        log.info(
            "%s: %d -> %d faces (target %d from %s; %s%s)",
            name,
            entry["faces_in"],
            dec.n_faces,
            entry["target"],
            why,
            backend,
            ", adaptive" if "regions" in entry else "",
        )
        out[name] = dec
        report[name] = entry
    return out, report
