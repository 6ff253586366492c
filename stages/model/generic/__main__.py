"""``python -m stages.model.generic``: rebuild the generic model's package data."""

import logging

from stages.model.generic import build_generic

logging.basicConfig(level=logging.INFO)
g = build_generic()
print({k: m.n_faces for k, m in g.surfaces.items()}, len(g.landmarks.points), "landmarks")
