"""A smile on a built model: the mass-spring physics of muscles and skin, frame by frame.

    python docs/examples/smile.py runs/ct/model runs/smile

Reads a model folder written by ``headmodel run`` (or ``ct_to_model.py``), ramps the smile's
muscle contractions in, and writes the frames (``frames.pvd`` for ParaView), the final skin and the
landmarks' tracks under ``OUT/simulation/expression-smile/``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from stages.io.model_files import read_model
from stages.io.simulation_files import write_expression
from stages.simulate.expression import simulate_expression


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", type=Path, help="a model folder (<run>/model)")
    ap.add_argument("out", type=Path, help="where simulation/ goes")
    ap.add_argument("--duration", type=float, default=2.0, help="seconds of motion")
    ap.add_argument("--fps", type=float, default=30.0, help="frames per second")
    args = ap.parse_args()

    model = read_model(args.model)
    motion = simulate_expression(model, {"preset": "smile", "duration_s": args.duration, "fps": args.fps})
    written = write_expression(motion, model, out_dir=args.out, render=False)
    corners = [motion.landmarks[n] for n in ("Ch_L", "Ch_R")]
    moved = np.linalg.norm(motion.skin_mm[-1][corners] - motion.skin_mm[0][corners], axis=1)
    print(f"mouth corners moved {moved[0]:.1f} / {moved[1]:.1f} mm; wrote {len(written['files'])} files")


if __name__ == "__main__":
    main()
