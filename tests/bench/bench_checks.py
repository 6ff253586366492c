"""The model's checks on every CT phantom preset and the real CTs at hand (on demand).

    python tests/bench/bench_checks.py [--presets normal,prognathic,...] [--out DIR] [--markdown]

Runs the CT route (``configs/ct.yaml``) on each phantom preset (the bundled grid, 1.6 × 1.6 × 2 mm)
and on the real CTs it finds — Debian's ``invesalius-examples`` (``Cranium.inv3``) and the real-data
folder's GE series (``$HEADMODEL_REAL_DATA``, else ``../shared/real_data`` beside the project) — and
prints each model's checks (``model.json``'s ``qc``): the status and value of every check, the
exit code, and how the mandible was found. Every preset and real CT must end with no failed check
(exit 0); the script exits 1 when one does not.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

ROOT = Path(__file__).resolve().parents[2]
PRESETS = ("normal", "prognathic", "retrognathic", "asymmetric", "thick-slices", "scaled-up", "scaled-down",
           "thick-soft-tissue", "rotated", "metal", "table", "holder", "no-vault", "no-chin", "jaw-cut", "low-dose",
           "trabecular", "neck", "coarse-neck", "edentulous", "edentulous-resorbed", "braces")  # fmt: skip
CRANIUM = Path("/usr/share/doc/invesalius-examples/examples/Cranium.inv3")
REAL_DATA = Path(os.environ.get("HEADMODEL_REAL_DATA", ROOT.parent / "shared" / "real_data"))


def _cases(presets: list[str], root: Path) -> dict[str, Path]:
    from stages.report.regress import ensure_phantom

    cases = {p: ensure_phantom(p, root / "phantoms") / "ct" for p in presets}
    if CRANIUM.is_file():
        cases["real: Cranium.inv3"] = CRANIUM
    ge = REAL_DATA / "ge_tilted_head_ct"
    if ge.is_dir():
        cases["real: GE tilted"] = ge
    return cases


def _run(ct: Path, out: Path, cache: Path) -> dict[str, Any]:
    from pipeline.config import load_run_file
    from pipeline.runner import StageCache, execute

    config = load_run_file(
        ROOT / "configs" / "ct.yaml", [f"inputs.ct={ct}", f"output={out}", "stages.render_model.enabled=false"]
    )
    result = execute(config, cache=StageCache(cache))
    index = json.loads((out / "model" / "model.json").read_text())
    log = (out / "log.txt").read_text()
    how = "rami" if "two rami" in log else ("erosion" if "erosion radius" in log else "none")
    return {"qc": index["qc"], "exit": 6 if result.qc_failed else 0, "mandible": how}


def _cell(check: dict[str, Any] | None) -> str:
    if check is None:
        return "–"
    v = check["value"]
    if isinstance(v, dict):
        v = v.get("max_mm", v)
        v = ", ".join(f"{k}: {len(x)}" for k, x in check["value"].items()) if isinstance(v, dict) else v
    elif isinstance(v, list):
        v = "/".join(f"{x:.2f}" if isinstance(x, float) else str(x) for x in v) if v else "none"
    elif isinstance(v, float):
        v = f"{v:g}"
    return f"{v} {check['status']}" if check["status"] != "pass" else str(v)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", default=",".join(PRESETS), help="comma-separated phantom presets")
    ap.add_argument("--out", type=Path, default=None, help="folder for the phantoms and runs (reused)")
    ap.add_argument("--markdown", action="store_true", help="also print the table in Markdown (docs/validation.md)")
    args = ap.parse_args()
    root = args.out or Path(tempfile.mkdtemp(prefix="bench-checks-"))
    results = {}
    for name, ct in _cases([p for p in args.presets.split(",") if p], root).items():
        slug = name.replace("real: ", "real-").replace(" ", "-").replace(".", "-")
        results[name] = _run(ct, root / "runs" / slug, root / "cache")
        qc = results[name]["qc"]
        bad = [f"{c['name']} ({c['status']})" for c in qc["checks"] if c["status"] in ("warn", "fail")]
        print(f"{name:22s} {qc['status']:5s} exit {results[name]['exit']}  mandible: {results[name]['mandible']:7s} "
              f"{', '.join(bad)}")  # fmt: skip
    names = list(dict.fromkeys(c["name"] for r in results.values() for c in r["qc"]["checks"]))
    if args.markdown:
        from stages.report.markdown import markdown_table

        header = ("check", *results)
        rows = [("status (exit)", *(f"{r['qc']['status']} ({r['exit']})" for r in results.values())),
                ("mandible found by", *(r["mandible"] for r in results.values()))]  # fmt: skip
        for n in names:
            rows.append(
                (n, *(_cell(next((c for c in r["qc"]["checks"] if c["name"] == n), None)) for r in results.values()))
            )
        print()
        print(markdown_table(header, rows, command="python tests/bench/bench_checks.py --markdown"))
    failed = [n for n, r in results.items() if r["qc"]["status"] == "fail"]
    print(
        f"\n{len(results) - len(failed)} of {len(results)} models pass their checks"
        + (f"; failed: {', '.join(failed)}" if failed else "")
    )
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
