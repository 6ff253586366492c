"""Landmark files: 3D Slicer markups JSON (``.mrk.json``) and CSV (``name,x_mm,y_mm,z_mm``), LPS mm.

The markups file follows Slicer's schema v1.0.3 (a ``Fiducial`` node with one
control point per landmark, label = landmark name), so it opens in 3D Slicer
directly. CSV is ``name,x_mm,y_mm,z_mm`` with optional extra columns.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from pipeline.data import Landmark, Landmarks
from pipeline.errors import InputError

__all__ = ["read_landmarks", "write_landmarks_csv", "write_markups_json"]

MARKUPS_SCHEMA = (
    "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/Schema/"
    "markups-schema-v1.0.3.json#"
)


def write_markups_json(landmarks: Landmarks, path: str | Path, descriptions: dict[str, str] | None = None) -> Path:
    """Write a Slicer markups point list (LPS, mm).

    One ``Fiducial`` node with a control point per landmark (label = name), following Slicer's
    schema v1.0.3, so the file opens in 3D Slicer directly.

    Parameters
    ----------
    landmarks : Landmarks
        The landmarks (LPS mm).
    path : str or pathlib.Path
        The destination (``.mrk.json``).
    descriptions : dict of str to str, optional
        Landmark name -> description; default each landmark's ``source``.

    Returns
    -------
    pathlib.Path
        ``path``.

    Examples
    --------
    >>> write_markups_json(landmarks, "out/landmarks.mrk.json")  # doctest: +SKIP
    PosixPath('out/landmarks.mrk.json')
    """
    descriptions = descriptions or {}
    points = []
    for i, lm in enumerate(landmarks.points, 1):
        points.append(
            {
                "id": str(i),
                "label": lm.name,
                "description": descriptions.get(lm.name, lm.source),
                "associatedNodeID": "",
                "position": [float(v) for v in lm.position_mm],
                "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0],
                "selected": True,
                "locked": False,
                "visibility": True,
                "positionStatus": "defined",
            }
        )
    doc = {
        "@schema": MARKUPS_SCHEMA,
        "markups": [
            {
                "type": "Fiducial",
                "coordinateSystem": "LPS",
                "coordinateUnits": "mm",
                "locked": False,
                "labelFormat": "%N-%d",
                "controlPoints": points,
                "measurements": [],
                "display": {"visibility": True, "opacity": 1.0, "pointLabelsVisibility": True, "glyphScale": 2.0},
            }
        ],
    }
    p = Path(path)
    p.write_text(json.dumps(doc, indent=2))
    return p


def write_landmarks_csv(
    landmarks: Landmarks, path: str | Path, extra: dict[str, dict[str, object]] | None = None
) -> Path:
    """Write ``name,x_mm,y_mm,z_mm`` (+ extra columns per landmark name).

    Coordinates are written with 4 decimals (LPS mm).

    Parameters
    ----------
    landmarks : Landmarks
        The landmarks, written in their order.
    path : str or pathlib.Path
        The destination CSV.
    extra : dict of str to dict, optional
        Landmark name -> {column: value}; the columns (sorted) follow the coordinates, empty where a
        landmark has no value.

    Returns
    -------
    pathlib.Path
        ``path``.

    Examples
    --------
    >>> write_landmarks_csv(landmarks, "out/landmarks.csv", {"Me": {"confidence": 0.9}})  # doctest: +SKIP
    PosixPath('out/landmarks.csv')
    """
    extra = extra or {}
    cols = sorted({k for row in extra.values() for k in row})
    p = Path(path)
    with open(p, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["name", "x_mm", "y_mm", "z_mm", *cols])
        for lm in landmarks.points:
            row = extra.get(lm.name, {})
            w.writerow([lm.name, *(f"{v:.4f}" for v in lm.position_mm), *(row.get(c, "") for c in cols)])
    return p


# Slicer's legacy .fcsv: "# CoordinateSystem = LPS" since Slicer 4.11, "= 0" (RAS) or "= 1" (LPS)
# before; a file without the line is RAS, as Slicer reads it
_FCSV_SYSTEMS = {"RAS": "RAS", "0": "RAS", "LPS": "LPS", "1": "LPS"}
# the columns of a file without a "# columns" line (Slicer 4.6-4.10)
_FCSV_COLUMNS = "id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID"


def _read_fcsv(p: Path, source: str) -> list[Landmark]:
    """The points of a 3D Slicer markups fiducial file (``.fcsv``, legacy), in LPS."""
    system, columns = "RAS", _FCSV_COLUMNS.split(",")
    rows = []
    for line in p.read_text(errors="replace").splitlines():
        if line.startswith("#"):
            key, _, value = (t.strip() for t in line.lstrip("# ").partition("="))
            if key.lower() == "coordinatesystem":
                if value.upper() not in _FCSV_SYSTEMS:
                    raise ValueError(f"unknown CoordinateSystem '{value}' (Slicer writes LPS, RAS, 0 or 1)")
                system = _FCSV_SYSTEMS[value.upper()]
            elif key.lower() == "columns":
                columns = [c.strip() for c in value.split(",")]
        elif line.strip():
            rows.append(next(csv.reader([line])))
    col = {c: i for i, c in enumerate(columns)}
    if not {"x", "y", "z"} <= set(col):
        raise ValueError(f"its columns ({', '.join(columns)}) lack x, y, z")
    pts = []
    for k, r in enumerate(rows, 1):
        x, y, z = (float(r[col[a]]) for a in "xyz")
        if system == "RAS":
            x, y = -x, -y
        label = r[col["label"]].strip() if "label" in col and col["label"] < len(r) else ""
        pts.append(Landmark(label or f"F-{k}", (x, y, z), source, 1.0))
    return pts


def read_landmarks(path: str | Path, source: str = "user") -> Landmarks:
    """Read landmarks from a 3D Slicer markups file or a CSV.

    The file is a ``.mrk.json`` (or the legacy ``.fcsv``), or a CSV with name and x, y, z columns
    (``name,x_mm,y_mm,z_mm``, or ``label`` and ``x``, ``y``, ``z``; LPS).
    Markups in RAS are converted to LPS (x and y negated); markups points whose position is not
    ``defined`` are skipped; unnamed ``.fcsv`` points are named ``F-1``, ``F-2``, ... in file order.

    Parameters
    ----------
    path : str or pathlib.Path
        The landmark file.
    source : str, optional
        The ``source`` recorded on every landmark.

    Returns
    -------
    Landmarks
        The points in file order (LPS mm), confidence 1.

    Raises
    ------
    InputError
        The file is missing, malformed, in units other than mm, has no points or non-finite
        coordinates (the file named).

    Examples
    --------
    >>> lms = read_landmarks("data/s01/landmarks.mrk.json")  # doctest: +SKIP
    >>> lms["Me"].position_mm  # doctest: +SKIP
    (0.4, -78.2, -61.0)
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "the landmark file does not exist.", "Check inputs.landmarks.")
    pts: list[Landmark] = []
    if p.suffix.lower() == ".fcsv":
        try:
            pts = _read_fcsv(p, source)
        except (ValueError, IndexError, csv.Error) as exc:
            raise InputError(
                p, f"not a valid 3D Slicer fiducial file ({exc}).", "Export it again from Slicer (.mrk.json or .fcsv)."
            ) from None
    elif p.name.endswith(".json"):
        try:
            doc = json.loads(p.read_text())
            for node in doc["markups"]:
                units = node.get("coordinateUnits", "mm")  # a string, or one per axis
                if any(u != "mm" for u in ([units] if isinstance(units, str) else units)):
                    raise InputError(p, f"its points are in '{units}', not mm.", "Export them in mm from Slicer.")
                ras = str(node.get("coordinateSystem", "LPS")).upper() == "RAS"
                for cp in node.get("controlPoints", []):
                    if cp.get("positionStatus", "defined") != "defined":
                        continue
                    x, y, z = (float(v) for v in cp["position"])
                    if ras:
                        x, y = -x, -y
                    pts.append(Landmark(str(cp["label"]), (x, y, z), source, 1.0))
        except (ValueError, KeyError, TypeError) as exc:
            raise InputError(
                p, f"not a valid 3D Slicer markups file ({exc}).", "Export it again from Slicer."
            ) from None
    else:
        try:
            with open(p, newline="") as f:
                rows = list(csv.DictReader(f))
            for r in rows:
                keys = {k.strip().lower(): v for k, v in r.items() if k}
                name = keys.get("name") or keys.get("label")
                xs = [keys.get(a) or keys.get(a[0]) for a in ("x_mm", "y_mm", "z_mm")]
                if name is None or any(v in (None, "") for v in xs):
                    raise ValueError("needs columns name,x_mm,y_mm,z_mm")
                pts.append(Landmark(name, tuple(float(v) for v in xs), source, 1.0))  # type: ignore[arg-type]
        except (ValueError, csv.Error) as exc:
            raise InputError(p, f"not a landmark CSV ({exc}).", "Use columns name,x_mm,y_mm,z_mm (LPS).") from None
    if not pts:
        raise InputError(p, "the file holds no landmarks.", "Add at least one point.")
    if not np.isfinite(np.array([q.position_mm for q in pts])).all():
        raise InputError(p, "some landmark coordinates are not finite.", "Fix the file.")
    return Landmarks(tuple(pts))
