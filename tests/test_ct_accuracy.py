"""CT route accuracy against the phantom's ground truth, on every preset (issue 4).

Each preset is generated on the bundled grid (1.6 × 1.6 × 2.0 mm; 5 mm slices
for ``thick-slices``), run through read-free stages (segment, extract,
smooth, decimate with defaults), and compared with the exact labels (Dice)
and exact surfaces (symmetric surface distance, in voxels of the
geometric-mean voxel size). Targets and the documented exceptions live in
``stages/tolerances.py``.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.data import Mesh
from stages.ct.decimate import decimate
from stages.mesh.distance import point_to_surface_mm
from stages.mesh.topology import mesh_report
from stages.tolerances import accuracy_targets
from tests.conftest import ct_case, exact_truth_surface

PRESETS = ["normal", "prognathic", "asymmetric", "thick-slices", "metal", "table", "low-dose"]
LABELS = {"soft_tissue": 1, "cranium": 2, "maxilla": 3, "mandible": 4, "teeth_upper": 5, "teeth_lower": 6}


def _exact_surface(ph, part: str) -> Mesh:
    m = exact_truth_surface(ph.params.name, part)
    R = ph.params.head_rotation()
    return Mesh(m.vertices_mm @ R.T, m.faces, name=part)


@pytest.fixture(scope="module", params=[pytest.param(p, marks=pytest.mark.xdist_group(p)) for p in PRESETS])
def run(request: pytest.FixtureRequest):
    case = ct_case(request.param)
    # default decimation without landmarks: curvature-adaptive skin, the issue-4 setting
    surfaces, _ = case.derived("decimated", lambda: decimate(case.smooth))
    return case.preset, case.phantom, case.labels, surfaces


def test_label_dice(run) -> None:
    preset, ph, labels, _ = run
    a, b = labels.array_zyx(), ph.raster.labels_zyx
    targets = accuracy_targets(preset)
    for name, v in LABELS.items():
        x, y = a == v, b == v
        dice = 2 * (x & y).sum() / (x.sum() + y.sum())
        assert dice >= targets["dice"][name], (preset, name, round(float(dice), 3))


def test_surface_distance_and_closed_manifold_parts(run) -> None:
    preset, ph, _, surfaces = run
    g = ph.raster.grid
    voxel = float(np.prod(g.spacing_mm)) ** (1 / 3)
    lo = np.asarray(g.origin_mm) + 2
    hi = np.asarray(g.origin_mm) + (np.asarray(g.size_xyz) - 1) * np.asarray(g.spacing_mm) - 2
    targets = accuracy_targets(preset)
    assert {"skin", "cranium", "maxilla", "mandible", "teeth_upper", "teeth_lower"} <= set(surfaces)
    for name, mesh in surfaces.items():
        rep = mesh_report(mesh)
        assert rep.ok, (preset, name, rep)
        if name == "mandible":
            assert rep.n_components == 1, preset  # a separate, single closed surface
        truth = _exact_surface(ph, name)
        inside = np.all((truth.vertices_mm > lo) & (truth.vertices_mm < hi), axis=1)  # within the CT's view
        d = np.concatenate(
            [point_to_surface_mm(mesh.vertices_mm, truth), point_to_surface_mm(truth.vertices_mm[inside][::3], mesh)]
        )
        mean_vox, p95_vox = d.mean() / voxel, np.percentile(d, 95) / voxel
        mean_t, p95_t = targets["surface"][name]
        assert mean_vox <= mean_t and p95_vox <= p95_t, (preset, name, round(mean_vox, 3), round(p95_vox, 3))
