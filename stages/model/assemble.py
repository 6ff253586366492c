"""Assemble the layered :class:`HeadModel` from a route's surfaces.

At this version the model has its skin and skull layers; landmarks, muscles
and soft-tissue springs are added by the model-building stages of later
versions and are listed as missing in ``model.json`` until then.
"""

from __future__ import annotations

import logging
from typing import Any

from pipeline.data import HeadModel, Mesh
from pipeline.errors import StageError
from pipeline.stage import Params, stage

log = logging.getLogger("headmodel.stages.model.assemble")

SKULL_PARTS = ("cranium", "maxilla", "mandible", "teeth_upper", "teeth_lower", "skull")


class AssembleParams(Params):
    """No parameters yet."""


@stage(
    name="assemble_model",
    version="1",
    params=AssembleParams,
    consumes={"surfaces": "surfaces", "route": "plan.route"},
    produces=("head_model",),
)
def assemble_model(surfaces: dict[str, Mesh], route: dict[str, Any], params: AssembleParams) -> HeadModel:
    """Put the route's skin and skull surfaces into a HeadModel with its route and accuracy class."""
    if "skin" not in surfaces:
        raise StageError("assemble_model", None, "the route produced no skin surface")
    skull = {k: m for k, m in surfaces.items() if k in SKULL_PARTS}
    if not skull:
        raise StageError("assemble_model", None, "the route produced no skull surface")
    missing = ("landmarks", "muscles", "soft_tissue_springs")
    return HeadModel(
        skin=surfaces["skin"],
        skull=skull,
        route=str(route["name"]),
        accuracy_class=str(route["accuracy_class"]),
        missing=missing,
    )
