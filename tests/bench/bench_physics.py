"""Benchmark: the mass-spring physics on a ~5 000-node skin (the bundled phantom, decimated to 10 k faces).

Run on demand (not part of the test suite)::

    python tests/bench/bench_physics.py [--model DIR] [--markdown]

``--model`` is a built model folder (``<run>/model``); by default the CT route
runs on the bundled phantom with ``decimate.target_faces=10000`` (cached).
Prints, each against a baseline measured in the same run:

* **real time**: wall time per simulated 1/30 s of a smile, implicit (one
  backward-Euler step per frame) on the region of interest and on the whole
  skin, and explicit (semi-implicit Euler at its stable step); the ratio to
  real time (< 1 is faster than real time);
* **sequence**: a 2 s smile at 30 fps, simulated and its 61 VTP frames
  written, and separately the PNG frames + GIF (target: ≤ 10 s);
* **inverse**: one estimation of all 29 muscles + the jaw from 409 noisy points
  (σ = 0.5 mm; target: ≤ 30 s), against the time of one forward static solve.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))


def _model(path: Path | None):
    from stages.io.model_files import read_model

    if path is not None:
        return read_model(path)
    from pipeline.config import load_run_file
    from pipeline.runner import execute

    out = Path(tempfile.mkdtemp()) / "run"
    cfg = load_run_file(ROOT / "configs" / "ct.yaml", [f"output={out}", "stages.decimate.target_faces=10000"])
    execute(cfg)
    return read_model(out / "model")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path)
    ap.add_argument("--markdown", action="store_true", help="also print the tables in Markdown (docs/validation.md)")
    args = ap.parse_args()
    from stages.io.simulation_files import WriteExpressionParams, write_expression
    from stages.physics.build import build_network
    from stages.physics.integrate import explicit_step, stable_step_s
    from stages.physics.loads import Loads
    from stages.simulate.expression import resolve_contractions, simulate_expression
    from tests.test_expression import marker_names, synthetic_targets

    model = _model(args.model)
    smile = {"preset": "smile", "duration_s": 2.0, "fps": 30}
    frame = 1 / 30
    print(f"model: skin {model.skin.n_vertices} vertices, {len(model.muscles)} muscles")
    result: dict = {"skin_vertices": model.skin.n_vertices, "muscles": len(model.muscles), "frame_s": frame}

    rows = []
    for label, margin in (("implicit, region of interest (30 mm)", 30.0), ("implicit, whole skin", None)):
        tr = simulate_expression(model, smile, active_margin_mm=margin)
        dyn = tr.info["wall_s"]["dynamics"]
        per = dyn / (len(tr.times_s) - 1)
        rows.append((label, tr.info["network"]["free_nodes_simulated"], per, tr))
        print(f"{label:40s} free nodes {rows[-1][1]:5d}  {per * 1000:6.1f} ms per 1/30 s  ratio to real time {per / frame:.2f}"
              f"  (CG iterations {tr.info['solver']['cg_iterations']}, factorisations {tr.info['solver']['factorisations']})")  # fmt: skip
    # explicit: time a few hundred stable steps and extrapolate to one frame
    sim = build_network(model, jaw_moves=False)
    net = sim.network
    c, _ = resolve_contractions(model, smile)
    loads = Loads(net.contraction_vector(c))
    h = stable_step_s(net, loads.contractions)
    x, v = net.x0_mm.copy(), np.zeros_like(net.x0_mm)
    t0 = time.perf_counter()
    n = 300
    for _ in range(n):
        x, v = explicit_step(net, x, v, loads, h)
    step_s = (time.perf_counter() - t0) / n
    per_exp = step_s * frame / h
    label = f"explicit (stable step {h:.2e} s)"
    print(f"{label:40s} free nodes {int(net.free.sum()):5d}  {per_exp * 1000:6.1f} ms per 1/30 s"
          f"  ratio to real time {per_exp / frame:.2f}  ({frame / h:.0f} steps per frame)")  # fmt: skip
    best = min(rows, key=lambda r: r[2])
    roi_off_mm = float(np.abs(rows[0][3].skin_mm[-1] - rows[1][3].skin_mm[-1]).max())
    print(f"fastest: {best[0]}, {per_exp / best[2]:.0f}x faster than explicit; ROI vs whole skin "
          f"{rows[1][2] / rows[0][2]:.2f}x; ROI final face differs from whole skin by "
          f"{roi_off_mm:.2f} mm at most")  # fmt: skip
    result.update(implicit=[r[:3] for r in rows], roi_off_mm=roi_off_mm,
                  explicit={"free_nodes": int(net.free.sum()), "step_s": h, "per_frame_s": per_exp})  # fmt: skip

    # the sequence, frames written
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        tr = simulate_expression(model, smile)
        t_sim = time.perf_counter() - t0
        t0 = time.perf_counter()
        write_expression(tr, model, params=WriteExpressionParams(render=False), out_dir=Path(d))
        t_vtp = time.perf_counter() - t0
        t0 = time.perf_counter()
        write_expression(tr, model, params=WriteExpressionParams(render=True), out_dir=Path(d) / "r")
        t_all = time.perf_counter() - t0
    print(f"2 s smile at 30 fps: simulate {t_sim:.1f} s + 61 VTP frames {t_vtp:.1f} s = {t_sim + t_vtp:.1f} s "
          f"(target 10 s: {'met' if t_sim + t_vtp <= 10 else 'NOT met'}); with PNG frames + GIF {t_sim + t_all:.1f} s")  # fmt: skip
    result["sequence"] = {"simulate_s": t_sim, "vtp_s": t_vtp, "with_renders_s": t_all}

    # one inverse estimation
    from stages.simulate.estimate import estimate_contractions

    muscles = [m.name for m in model.muscles]
    rng = np.random.default_rng(3)
    truth = rng.uniform(0.0, 0.8, len(muscles))
    jaw = float(rng.uniform(0, 6))
    t0 = time.perf_counter()
    targets = synthetic_targets(model, dict(zip(muscles, truth, strict=True)), jaw, muscles)
    t_fwd = time.perf_counter() - t0
    noisy = {k: p + rng.normal(0, 0.5, 3) for k, p in targets.items()}
    t0 = time.perf_counter()
    res = estimate_contractions(model, noisy, muscles=muscles, jaw=["opening_deg"])
    t_inv = time.perf_counter() - t0
    est = np.array([res.contractions[m] for m in muscles])
    n_points, c_rms = len(marker_names(model, muscles)), float(np.sqrt(np.mean((est - truth) ** 2)))
    print(f"inverse: {n_points} points, {len(muscles)} muscles + jaw: {t_inv:.1f} s "
          f"({res.iterations} Jacobians; one forward solve {t_fwd:.1f} s, ratio {t_inv / t_fwd:.1f}); "
          f"C_r RMS error {c_rms:.3f}, jaw {res.jaw['opening_deg']:.2f} vs {jaw:.2f} deg, "
          f"target 30 s: {'met' if t_inv <= 30 else 'NOT met'}")  # fmt: skip
    result["inverse"] = {"points": n_points, "muscles": len(muscles), "wall_s": t_inv, "jacobians": res.iterations,
                         "forward_s": t_fwd, "c_rms": c_rms, "jaw_deg": float(res.jaw["opening_deg"]),
                         "jaw_truth_deg": jaw}  # fmt: skip
    if args.markdown:
        print("\n" + markdown(result, args))


def _wall(s: float) -> str:
    """A wall time as users read it: ms below a second, else s."""
    return f"{s * 1000:.1f} ms" if s < 1 else f"{s:.2f} s"


def markdown(result: dict, args: argparse.Namespace) -> str:
    """The bench's table for docs/validation.md: wall time per frame of each integrator against real
    time, the smile sequence and one inverse estimation, headed by the command, machine, day and commit.

    ``result`` holds ``implicit`` ((label, free nodes, wall s per frame) per run), ``explicit``
    (``free_nodes``, ``step_s``, ``per_frame_s``), ``frame_s``, ``roi_off_mm``, ``sequence``
    (``simulate_s``, ``vtp_s``, ``with_renders_s``), ``inverse`` and the model's ``skin_vertices``
    and ``muscles``.
    """
    from stages.report.markdown import markdown_table

    command = "python tests/bench/bench_physics.py" + (" --model MODEL" if args.model is not None else "")
    frame = result["frame_s"]
    rows = [(f"{label}, per 1/30 s of a smile", free, _wall(per), f"{per / frame:.2f} × real time")
            for label, free, per in result["implicit"]]  # fmt: skip
    ex, best = result["explicit"], min(per for _l, _f, per in result["implicit"])
    rows.append((f"explicit at its stable step ({ex['step_s']:.2e} s, {frame / ex['step_s']:.0f} steps per frame)",
                 ex["free_nodes"], _wall(ex["per_frame_s"]),
                 f"{ex['per_frame_s'] / frame:.0f} × real time (the fastest implicit is "
                 f"{ex['per_frame_s'] / best:.0f} × faster)"))  # fmt: skip
    sq = result["sequence"]
    seq = sq["simulate_s"] + sq["vtp_s"]
    rows += [("2 s smile at 30 fps, simulated + 61 VTP frames written", None, _wall(seq),
              f"target ≤ 10 s: {'met' if seq <= 10 else 'not met'}"),
             ("... with the PNG frames and the GIF", None, _wall(sq["simulate_s"] + sq["with_renders_s"]), None)]  # fmt: skip
    inv = result["inverse"]
    rows.append((f"one estimation, {inv['muscles']} muscles + jaw from {inv['points']} noisy points (σ 0.5 mm)",
                 None, _wall(inv["wall_s"]),
                 f"{inv['wall_s'] / inv['forward_s']:.1f} forward solves; C_r RMS error {inv['c_rms']:.3f}; "
                 f"jaw {inv['jaw_deg']:.2f}° against {inv['jaw_truth_deg']:.2f}°; "
                 f"target ≤ 30 s: {'met' if inv['wall_s'] <= 30 else 'not met'}"))  # fmt: skip
    text = markdown_table(("", "free nodes", "wall", "ratio"), rows, command=command)
    return text + (f"\nModel: skin {result['skin_vertices']} vertices, {result['muscles']} muscles. The region of "
                   f"interest's last frame is within {result['roi_off_mm']:.2f} mm of the whole skin's.\n")  # fmt: skip


if __name__ == "__main__":
    main()
