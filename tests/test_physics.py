"""The mass-spring physics (stages/physics) on an analytic mirror-symmetric toy head.

Tolerances come from stages/report/targets.py (PHYSICS); each check is against
an exact property: rest is an equilibrium, forces are the energy's gradient
and the tangent its Hessian (finite differences), damped motion loses
energy, the two integrators and the static solve find the same equilibrium,
mirror-symmetric loads give a mirror-symmetric face.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from stages.physics.build import PhysicsParams, build_network
from stages.physics.integrate import (
    LinearSolver,
    SolveStats,
    energy,
    explicit_step,
    implicit_step,
    run_dynamics,
    stable_step_s,
    static_equilibrium,
)
from stages.physics.loads import Loads, jaw_transform
from stages.report.targets import PHYSICS
from tests.physics_toy import mirror_index, toy_head

PARAMS = PhysicsParams(open_mouth="never")


@pytest.fixture(scope="module")
def toy():
    model = toy_head()
    return model, build_network(model, PARAMS)


def test_toy_network_is_built(toy):
    model, sim = toy
    net = sim.network
    assert sim.n_skin == model.skin.n_vertices
    assert net.free[: sim.n_skin].all() and not net.free[sim.n_skin :].any()
    assert sim.report["floating_skin_vertices"] == 0
    assert set(net.muscles) == {"zyg_L", "zyg_R", "ring"}
    # the model's 10 mm springs, spread over the skin around each end: every skin grid vertex is supported
    assert sim.report["skin_vertices_filled_to_nearest_bone"] < 0.5 * sim.n_skin


def test_rest_is_equilibrium(toy):
    """No contraction, no gravity: the forces vanish and neither integrator moves anything."""
    _, sim = toy
    net = sim.network
    rest = Loads(np.zeros(len(net.muscles)))
    f = net.internal_forces(net.state(net.x0_mm, rest.contractions))
    assert np.abs(f).max() < 1e-12
    x, v = net.x0_mm.copy(), np.zeros_like(net.x0_mm)
    solver = LinearSolver(net, 1 / 0.01**2, 1 / 0.01, SolveStats())
    for _ in range(5):
        x, v = implicit_step(net, x, v, rest, 0.01, solver)
    assert np.abs(x - net.x0_mm).max() < PHYSICS.rest_drift_mm
    h = stable_step_s(net, rest.contractions)
    x, v = net.x0_mm.copy(), np.zeros_like(net.x0_mm)
    for _ in range(50):
        x, v = explicit_step(net, x, v, rest, h)
    assert np.abs(x - net.x0_mm).max() < PHYSICS.rest_drift_mm
    xs, _ = static_equilibrium(net, net.x0_mm, rest)
    assert np.abs(xs - net.x0_mm).max() < PHYSICS.rest_drift_mm


def test_forces_are_energy_gradient_and_tangent_its_hessian(toy):
    """Central differences of the energy give the forces; of the forces, the tangent (where it is exact)."""
    _, sim = toy
    net = sim.network
    rng = np.random.default_rng(0)
    c = net.contraction_vector({"zyg_L": 0.6, "ring": 0.3})
    x = net.x0_mm + rng.normal(0, 0.3, net.x0_mm.shape) * net.free[:, None]
    s = net.state(x, c)
    f = net.internal_forces(s)
    loads = Loads(c)
    zero = np.zeros_like(x)
    free = net.free_index[rng.choice(len(net.free_index), 12, replace=False)]
    eps = 1e-5
    for i in free:
        for a in range(3):
            d = np.zeros_like(x)
            d[i, a] = eps
            g = (energy(net, x + d, zero, loads) - energy(net, x - d, zero, loads)) / (2 * eps)
            assert abs(-g - f[i, a]) < 1e-6 * max(1.0, abs(f[i, a]))
    # the tangent: K v = −(f(x + εv) − f(x − εv)) / 2ε with the geometric term T/L taken with its
    # sign (the solvers clamp it at 0 under compression, by design, to keep K positive semi-definite)
    v = rng.normal(0, 1, x.shape) * net.free[:, None]
    fd = -(net.internal_forces(net.state(x + eps * v, c)) - net.internal_forces(net.state(x - eps * v, c))) / (2 * eps)
    exact = dataclasses.replace(s, geo=s.T / s.L)
    kv = net.tangent_apply(exact, v)
    assert np.abs(kv - fd).max() < 1e-5 * np.abs(fd).max()


def test_two_stage_stiffness(toy):
    """k1 below the switch contraction, k2 above it, linear in between (the paper's eq. 1)."""
    _, sim = toy
    net = sim.network
    rows = net.driver == net.muscles.index("zyg_L")
    sw = np.asarray(net.switch_cr)[rows]
    for c_val, expect in ((0.0, net.k1[rows]), (float(sw.max()) + net.switch_band + 0.01, net.k2[rows])):
        c = net.contraction_vector({"zyg_L": c_val})
        np.testing.assert_allclose(net.stiffness(c)[rows], expect)
    assert (net.k2[rows] > net.k1[rows]).all()


def test_damped_energy_decreases_and_integrators_agree(toy):
    """A contraction switched on at t = 0 and held: the energy never rises (damping) and the
    explicit, implicit and static answers agree within 0.1 mm."""
    _, sim = toy
    net = sim.network
    loads = Loads(net.contraction_vector({"zyg_L": 0.7, "zyg_R": 0.4, "ring": 0.5}))
    # implicit, one step per 1/30 s frame
    x, v = net.x0_mm.copy(), np.zeros_like(net.x0_mm)
    solver = LinearSolver(net, 900.0, 30.0, SolveStats(), rtol=1e-10)
    e = [energy(net, x, v, loads)]
    for _ in range(30):
        x, v = implicit_step(net, x, v, loads, 1 / 30, solver)
        e.append(energy(net, x, v, loads))
    assert np.all(np.diff(e) <= 1e-9 * abs(e[0]))
    x_imp = x
    # explicit at its stable step, for the same second
    h = stable_step_s(net, loads.contractions)
    x, v = net.x0_mm.copy(), np.zeros_like(net.x0_mm)
    e = [energy(net, x, v, loads)]
    steps = int(np.ceil(1.0 / h))
    for i in range(steps):
        x, v = explicit_step(net, x, v, loads, 1.0 / steps)
        if i % 50 == 0:
            e.append(energy(net, x, v, loads))
    assert np.all(np.diff(e) <= 1e-9 * abs(e[0]))
    x_exp = x
    x_st, st = static_equilibrium(net, net.x0_mm, loads, tol_mm=1e-5)
    assert st.converged
    moved = np.abs(x_st - net.x0_mm).max()
    assert moved > 2.0, "the contraction should visibly move the skin"
    assert np.abs(x_imp - x_st).max() < PHYSICS.integrator_agreement_mm
    assert np.abs(x_exp - x_st).max() < PHYSICS.integrator_agreement_mm
    assert np.abs(x_imp - x_exp).max() < PHYSICS.integrator_agreement_mm


def test_mirror_symmetric_contractions_give_a_symmetric_face(toy):
    model, sim = toy
    net = sim.network
    loads = Loads(net.contraction_vector({"zyg_L": 0.5, "zyg_R": 0.5, "ring": 0.3}))
    times = np.linspace(0, 0.5, 16)
    frames, _, _ = run_dynamics(net, lambda t: loads, times)
    x = frames[-1][: sim.n_skin]
    j = mirror_index(model.skin.vertices_mm)
    mirrored = x[j] * np.array([-1.0, 1.0, 1.0])
    assert np.abs(x - net.x0_mm[: sim.n_skin]).max() > 2.0
    assert np.abs(x - mirrored).max() < PHYSICS.symmetry_mm
    # and a one-sided contraction is not symmetric (the check can fail)
    one = Loads(net.contraction_vector({"zyg_L": 0.8}))
    x1, _ = static_equilibrium(net, net.x0_mm, one)
    assert np.abs(x1[: sim.n_skin] - x1[: sim.n_skin][j] * np.array([-1.0, 1.0, 1.0])).max() > 1.0


def test_radial_muscle_pulls_toward_its_origin(toy):
    model, sim = toy
    net = sim.network
    x, _ = static_equilibrium(net, net.x0_mm, Loads(net.contraction_vector({"zyg_L": 0.8})))
    mus = model.muscles[0]
    ins = np.array([sim.skin_node(v) for v in mus.insertion_vertices])
    origin = model.skull["cranium"].vertices_mm[list(mus.origin_vertices)].mean(axis=0)
    d0 = np.linalg.norm(net.x0_mm[ins].mean(axis=0) - origin)
    d1 = np.linalg.norm(x[ins].mean(axis=0) - origin)
    assert d1 < d0 - 2.0


def test_gravity_posture_is_relative_to_capture(toy):
    """The capture posture's gravity is in the shape: simulating it moves nothing; another sags."""
    from stages.physics.loads import gravity_lps

    model, sim = toy
    net = sim.network
    assert np.allclose(gravity_lps(model, "supine", "supine"), 0.0)
    g = gravity_lps(model, "upright", "supine")  # CT models are captured supine
    np.testing.assert_allclose(g, [0.0, -9806.65, -9806.65])
    x, _ = static_equilibrium(net, net.x0_mm, Loads(np.zeros(3), {}, g))
    sag = (x - net.x0_mm)[: sim.n_skin]
    assert sag[:, 2].mean() < 0 and sag[:, 1].mean() < 0  # down and forward, as the load says


def test_jaw_transform_hinges_on_the_condyles():
    from pipeline.data import ModelLandmark

    model = toy_head()
    lms = {
        "Co_L": ModelLandmark("Co_L", "cranium", 0, (50.0, -10.0, 0.0)),
        "Co_R": ModelLandmark("Co_R", "cranium", 0, (-50.0, -10.0, 0.0)),
    }
    model = type(model)(**{**model.__dict__, "landmarks": lms})
    T = jaw_transform(model, 20.0)
    co = np.array([[50.0, -10.0, 0.0, 1.0], [-50.0, -10.0, 0.0, 1.0]])
    np.testing.assert_allclose((co @ T.T)[:, :3], co[:, :3], atol=1e-9)
    chin = np.array([0.0, -80.0, -90.0, 1.0]) @ T.T
    assert chin[2] < -90.0 - 10 and chin[1] > -80.0 + 10  # down and back
    np.testing.assert_allclose(np.linalg.norm(chin[:3] - [0, -10, 0]), np.linalg.norm([0, -70, -90]), rtol=1e-9)


def test_camera_projection_jacobian():
    from stages.simulate.estimate import Camera

    cam = Camera((10.0, -600.0, 5.0), (0.0, 0.0, 0.0), 2500.0, (960.0, 540.0))
    rng = np.random.default_rng(1)
    p = rng.normal(0, 40, (6, 3)) + np.array([0.0, -80.0, 0.0])
    J = cam.project_jacobian(p)
    eps = 1e-4
    for a in range(3):
        d = np.zeros(3)
        d[a] = eps
        fd = (cam.project(p + d) - cam.project(p - d)) / (2 * eps)
        np.testing.assert_allclose(J[:, :, a], fd, rtol=1e-6, atol=1e-6)
    # the patient's left (+x) appears on the image right, up (+z) toward the image top
    c = cam.project(np.array([[0.0, -80.0, 0.0], [20.0, -80.0, 0.0], [0.0, -80.0, 20.0]]))
    assert c[1, 0] > c[0, 0] and c[2, 1] < c[0, 1]
