"""An analytic, exactly mirror-symmetric 'head' for the physics tests.

Bone: a sphere of radius 60 mm; skin: a sphere of 70 mm on the same
latitude-longitude grid (every quad split into four triangles around its
centre, so the mesh maps onto itself under x -> -x). Each grid vertex of the
skin hangs on the bone vertex under it by a 10 mm soft-tissue spring. Two
radial muscles, mirror images, pull skin on the front (−y) toward bone
origins up and to the side; one sphincter rings the front pole.
"""

from __future__ import annotations

import numpy as np

from pipeline.data import HeadModel, Mesh, Muscle, SoftTissueSprings

N_LAT, N_LON = 14, 28  # N_LON even: longitudes map onto each other under x -> -x


def _sphere(radius: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Grid vertices (poles excluded, caps closed by fans) + quad centres; faces."""
    theta = np.linspace(0, np.pi, N_LAT + 2)[1:-1]  # polar angle from +z
    phi = (np.arange(N_LON) + 0.5) * 2 * np.pi / N_LON  # half-step offset: no vertex on x = 0 twice
    grid = np.array([[np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)] for t in theta for p in phi])
    v = [grid * radius]
    faces = []
    n_grid = len(grid)

    def gid(i: int, j: int) -> int:
        return i * N_LON + (j % N_LON)

    centres = []
    for i in range(N_LAT - 1):
        for j in range(N_LON):
            a, b, c, d = gid(i, j), gid(i, j + 1), gid(i + 1, j + 1), gid(i + 1, j)
            m = grid[[a, b, c, d]].mean(axis=0)
            centres.append(m / np.linalg.norm(m) * radius)
            k = n_grid + len(centres) - 1
            faces += [(a, d, k), (d, c, k), (c, b, k), (b, a, k)]
    v.append(np.array(centres))
    top, bottom = n_grid + len(centres), n_grid + len(centres) + 1
    v.append(np.array([[0, 0, radius], [0, 0, -radius]], float))
    for j in range(N_LON):
        faces.append((gid(0, j + 1), top, gid(0, j)))
        faces.append((gid(N_LAT - 1, j), bottom, gid(N_LAT - 1, j + 1)))
    verts = np.vstack(v)
    f = np.array(faces)
    # outward orientation
    n = np.cross(verts[f[:, 1]] - verts[f[:, 0]], verts[f[:, 2]] - verts[f[:, 0]])
    flip = np.einsum("ij,ij->i", n, verts[f].mean(axis=1)) < 0
    f[flip] = f[flip][:, ::-1]
    return verts, f, n_grid


def mirror_index(vertices: np.ndarray) -> np.ndarray:
    """For each vertex, the index of its mirror image under x -> −x."""
    from scipy.spatial import cKDTree

    m = vertices * np.array([-1.0, 1.0, 1.0])
    d, j = cKDTree(vertices).query(m)
    assert d.max() < 1e-9, "the toy mesh is not mirror-symmetric"
    return j


def toy_head(stiffness: float = 1.0) -> HeadModel:
    """The toy model (module docstring)."""
    sv, sf, n_grid = _sphere(70.0)
    bv, bf, _ = _sphere(60.0)
    skin = Mesh(sv, sf, {"region": np.zeros(len(sv), np.int32)}, {}, "skin")
    bone = Mesh(bv, bf, name="cranium")
    idx = np.arange(n_grid)
    springs = SoftTissueSprings(
        ("cranium",), np.zeros(n_grid), idx, idx, np.full(n_grid, 10.0), np.full(n_grid, stiffness)
    )
    mirror = mirror_index(sv)

    def near(points: np.ndarray, p: np.ndarray, r: float) -> tuple[int, ...]:
        return tuple(int(i) for i in np.flatnonzero(np.linalg.norm(points - p, axis=1) < r))

    ins_l = near(sv, np.array([30.0, -60.0, -15.0]), 12.0)
    org_l = near(bv, np.array([40.0, -35.0, 25.0]), 10.0)
    left = Muscle("zyg_L", "radial", "cranium", org_l, ins_l, 0.4, 0.3, 18.0, (12,))
    right = Muscle(
        "zyg_R", "radial", "cranium",
        tuple(int(mirror_index(bv)[i]) for i in org_l), tuple(int(mirror[i]) for i in ins_l), 0.4, 0.3, 18.0, (12,),
    )  # fmt: skip
    # a ring around the front pole, ordered by angle
    front = np.flatnonzero((sv[:, 1] < -60) & (np.abs(np.hypot(sv[:, 0], sv[:, 2]) - 22) < 6))
    ring = front[np.argsort(np.arctan2(sv[front, 2], sv[front, 0]))]
    ring_m = Muscle(
        "ring", "sphincter", "cranium", (0,), tuple(int(i) for i in ring), 0.5, 0.4, 14.0, (18,),
        centre_mm=(0.0, -70.0, 0.0),
    )  # fmt: skip
    frame = {"origin_mm": [0.0, 0.0, 0.0], "x": [1.0, 0.0, 0.0], "y": [0.0, 1.0, 0.0], "z": [0.0, 0.0, 1.0]}
    return HeadModel(
        skin=skin, skull={"cranium": bone}, route="ct", accuracy_class="high", landmarks={},
        muscles=(left, right, ring_m), springs=springs, regions={"cheeks": 1.0}, frame=frame,
    )  # fmt: skip
