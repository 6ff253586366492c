"""Named phantom variants (``headmodel phantom OUT --variant NAME``)."""

from __future__ import annotations

from typing import Any

from pipeline.errors import ConfigError, ConfigProblem
from sample_volumes.phantom import PhantomParams

__all__ = ["PRESETS", "preset_params"]

PRESETS: dict[str, dict[str, Any]] = {
    # the bundled default: the "normal" head at a grid small enough for the README run and CI
    "normal": {},
    "prognathic": {"prognathism_mm": 7.0},
    "retrognathic": {"prognathism_mm": -5.0},
    "asymmetric": {"asymmetry_mm": 4.0},
    "thick-slices": {"slice_mm": 5.0},
    "scaled-up": {"scale": 1.1},
    "scaled-down": {"scale": 0.9},
    "thick-soft-tissue": {"soft_tissue_scale": 1.3},
    "rotated": {"pose_deg": (4.0, -3.0, 5.0)},
    "metal": {"metal": True},
    "table": {"table": True},
    # a head-holder's side plates pressed against the temples (joined to the skin by partial volume)
    "holder": {"holder": True},
    "no-vault": {"z_to_mm": 70.0},
    "no-chin": {"z_from_mm": -80.0},
    # the field of view cut below the teeth: the mandible's body out of view, its two rami cut (as a
    # head CT for the skull base or the sinuses often is)
    "jaw-cut": {"z_from_mm": -60.0},
    "low-dose": {"noise_hu": 60.0},
    # a coarse scan of 3.2 mm voxels with the neck in view (a trauma or sinus CT): the joint spaces are
    # thinner than a voxel
    "coarse-neck": {"pixel_mm": 3.2, "slice_mm": 3.2, "neck_bones": True},
    # cancellous bone with marrow spaces (a real CT's diploe and jaws; thresholded, a sponge)
    "trabecular": {"trabecular_hu": 250.0},
    # the cervical spine and the hyoid in the field of view, as in nearly every head CT
    "neck": {"neck_bones": True},
    # no teeth (an edentulous patient): the mandible must be told from the skull without them; with the
    # neck's bones in view (as in nearly every head CT), whose rule then measures from the upper ridge
    "edentulous": {"edentulous": True, "neck_bones": True},
    # the same with resorbed ridges (8 mm of the mandible's height, 4.8 of the maxilla's), as a denture
    # wearer's years after the teeth were lost
    "edentulous-resorbed": {"edentulous": True, "neck_bones": True, "ridge_resorption_mm": 8.0},
    # fixed orthodontic braces on every tooth (pre-surgical orthodontics, as orthognathic patients have)
    "braces": {"braces": True},
}


def preset_params(name: str, seed: int = 0, **overrides: Any) -> PhantomParams:
    """Parameters of a named preset, with overrides (raises ConfigError on unknown names/keys)."""
    if name not in PRESETS:
        raise ConfigError(
            [ConfigProblem("--variant", f"unknown phantom variant '{name}' (known: {', '.join(PRESETS)})")]
        )
    data = {"name": name, "seed": seed, **PRESETS[name], **overrides}
    from pydantic import ValidationError

    from pipeline.config import problems_from_validation

    try:
        return PhantomParams.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(problems_from_validation(exc, prefix="phantom", model=PhantomParams)) from None
