"""A mandibular setback on a built model: the bone moved, the post-operative face predicted.

    python docs/examples/setback.py runs/ct/model runs/setback --mm 5

A bilateral sagittal split: the tooth-bearing part of the mandible moves back by ``--mm`` in the
head frame; the soft tissue follows by the mass-spring model (``--solver fem`` for the finite-element
one, which meshes the soft tissue first). Writes ``OUT/simulation/surgery-setback/`` with
``postop_skin.vtp`` (point array ``displacement_mm``) and the landmarks before and after.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from stages.io.model_files import read_model
from stages.io.simulation_files import write_surgery
from stages.simulate.surgery import mesh_soft_tissue, simulate_surgery


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", type=Path, help="a model folder (<run>/model)")
    ap.add_argument("out", type=Path, help="where simulation/ goes")
    ap.add_argument("--mm", type=float, default=5.0, help="setback of the distal segment (mm)")
    ap.add_argument("--solver", choices=["mass-spring", "fem"], default="mass-spring")
    args = ap.parse_args()

    model = read_model(args.model)
    plan = {"name": "setback", "procedure": "mandibular_setback", "setback_mm": args.mm, "moves": [],
            "solver": args.solver}  # fmt: skip
    tets = mesh_soft_tissue(model, args.solver, plan)  # None for the mass-spring solver
    meshes, report = simulate_surgery(model, plan, tets)
    write_surgery(meshes, report, model, out_dir=args.out, render=False)
    rows = {r["name"]: r for r in report["landmarks"]}
    for name in ("Pog", "Pog'", "Li"):  # the bony chin, the soft chin, the lower lip: back is +y
        print(f"{name:5s} moved {rows[name]['move_head_mm'][1]:+.1f} mm back")


if __name__ == "__main__":
    main()
